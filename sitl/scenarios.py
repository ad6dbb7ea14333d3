"""Closed-loop scenarios in simulated time: photons -> companion core -> MAVLink bytes -> autopilot.

Each 20 ms physics step (simulated time, faster than real time and deterministic for a seed):
the LIDAR-Lite is read; at the camera rate the stereo camera is captured at the vehicle's pose
(ray cast, low-light sensor, SGBM); the companion core (``companion.pipeline.Pipeline``: enhancer,
laser fusion, geometry, message) turns it into OBSTACLE_DISTANCE / DISTANCE_SENSOR kwargs; these are
encoded to real MAVLink 2 bytes with pymavlink, decoded again and handed to
``sitl.autopilot_model.ProximityModel`` (ArduPilot's simple avoidance or PX4's collision
prevention, with its contract judge) after a processing + link latency; the mission's velocity
request goes through ``ProximityModel.limit_velocity`` and drives the vehicle model. The companion
also sends its 1 Hz HEARTBEAT, so the judge sees a complete companion.

Every flight starts on the pad (sitl.vehicle.Departure): standing on its landing gear, the vehicle
centre ``LANDED_CENTRE_HEIGHT_M`` above the ground, disarmed. The mission asks to arm once a second
from 1 s after the start (ArduPilot refuses while its proximity pre-arm check fails: anything within
0.6 m), climbs at 1 m/s to the scenario's height and only then flies its ``duration_s``. With no arm
within ``duration_s`` the run ends on the pad. The companion is told the landed state
(``Pipeline.on_landed_state``) once a second, as the autopilot's EXTENDED_SYS_STATE stream would.

Outcome (``run_scenario``): min clearance (vehicle centre to the nearest obstacle surface, floor and
ceiling excluded), collided (clearance under ``vehicle_radius_m``), stopped, violations; arm_refused
(refused attempts, the first refusal's text, seconds until armed or None), first_stop_x_m (along the
flight, where the vehicle first stopped), back_away_m (the largest distance it moved backwards).

Scenarios:
  approach-wall  yard: fly at 2 m/s toward a brick wall 12 m ahead; must stop at the margin.
  corridor       a 2.2 m wide dark corridor at 1.5 m/s toward its end wall (margin 0.5 m).
  screen         the study's protocol: a flat screen at 1 m to 7 m in 0.5 m steps, camera still;
                 mean depth of a 5x5 window on the screen over N frames against the true distance.
  dropout        approach-wall with the camera out for 0.8 s and the laser out for 1.5 s mid-flight.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from companion.config import Config
from companion.errors import ConfigError
from companion.frame import Attitude, Mount

from .camera import StereoCamera, sim_depth_fn
from .lidar import LidarFaults, LidarLite, to_range_sample
from .scene import Box, Plane, Scene, get_scene
from .vehicle import (LANDED_CENTRE_HEIGHT_M, LANDED_IN_AIR, LANDED_ON_GROUND, TAKEOFF_CLIMB_MPS, Departure,
                      FlightMetrics, VehicleModel, VehicleState)

PHYSICS_DT_S = 0.02
T0_S = 10.0                      # simulated boot time at the start (time_usec is never 0)


@dataclass(frozen=True)
class Scenario:
    name: str
    scene: str
    start_xy: tuple[float, float]
    height_m: float
    speed_mps: float
    duration_s: float
    light_lux: float
    params: dict = field(default_factory=dict)            # per flavour overrides
    camera_out: tuple[tuple[float, float], ...] = ()      # (t0, t1) seconds after the flight began
    laser_out: tuple[tuple[float, float], ...] = ()
    must_stop: bool = True


SCENARIOS = {
    "approach-wall": Scenario("approach-wall", "yard", (0.0, 0.0), 1.5, 2.0, 10.0, 1.0,
                              {"ardupilot": {"AVOID_MARGIN": 2.0}, "px4": {"CP_DIST": 2.0}}),
    "corridor": Scenario("corridor", "corridor", (0.0, 0.0), 1.2, 1.5, 22.0, 3.0,
                         {"ardupilot": {"AVOID_MARGIN": 0.5}, "px4": {"CP_DIST": 0.5}}),
    "dropout": Scenario("dropout", "yard", (0.0, 0.0), 1.5, 2.0, 10.0, 1.0,
                        {"ardupilot": {"AVOID_MARGIN": 2.0}, "px4": {"CP_DIST": 2.0}},
                        camera_out=((1.0, 1.8),), laser_out=((2.5, 4.0),)),
    "screen": Scenario("screen", "screen", (1.0, 0.0), 1.0, 0.0, 0.0, 3.0, must_stop=False),
}
SCENARIO_NAMES = tuple(SCENARIOS)


# ------------------------------------------------------------------------------------------ clearance
def surface_distance(prim, p: np.ndarray) -> float:
    """Distance (m) from point ``p`` (NED) to a primitive's surface (0 inside a solid)."""
    if isinstance(prim, Plane):
        rel = p - prim.point
        n = float(rel @ prim.normal)
        if prim.extent is None:
            return abs(n)
        du = max(abs(float(rel @ prim.axis_u)) - prim.extent[0], 0.0)
        dv = max(abs(float(rel @ prim.axis_v)) - prim.extent[1], 0.0)
        return math.sqrt(n * n + du * du + dv * dv)
    if isinstance(prim, Box):
        q = np.abs(prim.rot.T @ (p - prim.center)) - prim.half
        return float(np.linalg.norm(np.maximum(q, 0.0)))
    r = math.hypot(p[0] - prim.center[0], p[1] - prim.center[1]) - prim.radius
    dz = max(prim.z_top - p[2], p[2] - prim.z_bottom, 0.0)
    return math.hypot(max(r, 0.0), dz)


def obstacle_indices(scene: Scene) -> list[int]:
    """Everything but horizontal planes (floor, ground, ceiling) counts for clearance."""
    return [i for i, p in enumerate(scene.primitives) if not (isinstance(p, Plane) and abs(p.normal[2]) > 0.9)]


def clearance_m(scene: Scene, pos_ned, indices: list[int]) -> float:
    p = np.asarray(pos_ned, float)
    return min((surface_distance(scene.primitives[i], p) for i in indices), default=math.inf)


# ------------------------------------------------------------------------------------------- the loop
def _make_enhancer(name: str | None, cfg: Config):
    if name in (None, "", "none", "off"):
        return None
    from companion.enhance import make_enhancer
    return make_enhancer(name, cfg.enhancer)


def _ordered(items):
    return list(dict.fromkeys(items))


class _Link:
    """Companion -> autopilot through real MAVLink 2 bytes, with a delivery delay."""

    def __init__(self, model, sysid: int, compid: int, recorder=None) -> None:
        from companion.link import new_mav
        self.recorder = recorder
        self.wall0_s = time.time() - T0_S          # the .tlog's UNIX time line: start of run + sim time
        self.tx = new_mav(sysid, compid)
        self.rx = new_mav(255, 190)
        self.model = model
        self.queue: collections.deque = collections.deque()
        self.violations: list[str] = []
        self.sent = collections.Counter()
        self.next_hb_s = -math.inf

    def send(self, name: str, kwargs: dict, deliver_s: float) -> None:
        if name == "OBSTACLE_DISTANCE" and all(int(d) == 65535 for d in kwargs["distances"]):
            self.sent["OBSTACLE_DISTANCE_all_unknown"] += 1      # the staleness announcement
        msg = getattr(self.tx, f"{name.lower()}_encode")(**kwargs)
        raw = msg.pack(self.tx)
        self.queue.append((deliver_s, raw))
        self.sent[name] += 1
        if self.recorder is not None:
            self.recorder.tap("out", raw, self.wall0_s + deliver_s)
            if name != "HEARTBEAT":
                self.recorder.output(name, deliver_s, kwargs)

    def heartbeat(self, now_s: float, system_status: int) -> None:
        """The companion's 1 Hz HEARTBEAT (type 18 onboard controller, autopilot 8 invalid)."""
        if now_s >= self.next_hb_s - 1e-9:
            self.next_hb_s = now_s + 1.0
            self.send("HEARTBEAT", {"type": 18, "autopilot": 8, "base_mode": 0, "custom_mode": 0,
                                    "system_status": system_status}, now_s + 0.005)

    def deliver(self, now_s: float) -> None:
        while self.queue and self.queue[0][0] <= now_s:
            t, raw = self.queue.popleft()
            for msg in self.rx.parse_buffer(raw) or []:
                self.violations += self.model.handle(msg, t)


def run_scenario(name: str, light_lux: float | None = None, enhancer: str | None = "none",
                 autopilot: str = "ardupilot", seed: int = 0, duration_s: float | None = None,
                 cfg: Config | None = None, resolution: str = "640x360", fps: float = 15.0,
                 start_distance_m: float | None = None, params: dict | None = None,
                 latency_s: float = 0.06, vehicle_radius_m: float = 0.3, screen_frames: int = 10,
                 progress: Callable[[float, dict], None] | None = None, recorder=None) -> dict:
    """Fly one scenario in simulated time and return its outcome.

    ``light_lux``/``duration_s`` None = the scenario's defaults; ``enhancer`` a name accepted by
    ``companion.enhance.make_enhancer`` or 'none'; ``autopilot`` 'ardupilot' | 'px4';
    ``start_distance_m`` puts the vehicle this far from the obstacle ahead (approach-wall, dropout,
    corridor); ``params`` overrides autopilot parameters; ``latency_s`` = capture-to-autopilot delay;
    ``recorder`` (a companion.recorder.RunRecorder on the simulated clock) records the pipeline's
    inputs and outputs and a .tlog of every byte sent, so the run can be inspected and replayed.
    Returns at least scenario, light_lux, enhancer, min_clearance_m, collided, violations (plus
    stopped, final_clearance_m, passed, and per-scenario details).
    """
    if name not in SCENARIOS:
        raise ConfigError(f"scenario {name!r}: must be one of {', '.join(SCENARIO_NAMES)}")
    if autopilot not in ("ardupilot", "px4"):
        raise ConfigError(f"autopilot {autopilot!r}: must be ardupilot or px4")
    sc = SCENARIOS[name]
    lux = sc.light_lux if light_lux is None else float(light_lux)
    if not (math.isfinite(lux) and lux >= 0):
        raise ConfigError(f"--light {light_lux!r}: must be a number of lux >= 0")
    duration = sc.duration_s if duration_s is None else float(duration_s)
    if name != "screen" and not duration > 0:
        raise ConfigError(f"--duration {duration_s!r}: must be positive")
    cfg = cfg or Config()
    scene = get_scene(sc.scene)
    from companion.fusion import ScaleFusion
    from companion.pipeline import Pipeline
    from sitl.autopilot_model import ProximityModel

    model_params = dict(sc.params.get(autopilot, {}))
    model_params.update(params or {})
    model = ProximityModel(autopilot, model_params)
    fusion = ScaleFusion(cfg.fusion, cfg.rangefinder, cfg.camera) if cfg.fusion.enabled else None
    pipeline = Pipeline(cfg, _make_enhancer(enhancer, cfg), fusion)
    pipeline.set_autopilot(autopilot)
    c = cfg.camera
    cam = StereoCamera(scene, resolution, Mount(c.mount_yaw_deg, c.mount_pitch_deg, c.mount_roll_deg,
                                                c.mount_x_m, c.mount_y_m, c.mount_z_m),
                       depth_fn=sim_depth_fn(c))
    r = cfg.rangefinder
    lidar = LidarLite(scene, Mount(x_m=r.mount_x_m, y_m=r.mount_y_m, z_m=r.mount_z_m), r.orientation,
                      LidarFaults(), seed + 7919, r.model)
    rng = np.random.default_rng(seed)
    link = _Link(model, 1, cfg.link.compid, recorder)
    if name == "screen":
        return _screen(sc, scene, cam, pipeline, link, rng, lux, enhancer, autopilot, seed, screen_frames,
                       vehicle_radius_m)

    x0, y0 = sc.start_xy
    obstacles = obstacle_indices(scene)
    if start_distance_m is not None:
        ahead = _distance_ahead(scene, (x0, y0, -sc.height_m))
        x0 += ahead - float(start_distance_m)
    target = _primitive_ahead(scene, (x0, y0, -sc.height_m))      # the wall / end wall flown toward
    ground_z = ground_below_m(scene, (x0, y0, -sc.height_m))
    start = VehicleState(T0_S, (x0, y0, ground_z - LANDED_CENTRE_HEIGHT_M))     # on the pad
    vehicle = VehicleModel(start, climb_max_mps=TAKEOFF_CLIMB_MPS)
    departure = Departure(T0_S, sc.height_m)        # height above the ground
    metrics = FlightMetrics(start.pos_ned, start.yaw_rad)
    state = start
    min_clear = clearance_m(scene, state.pos_ned, obstacles)
    min_target = clearance_m(scene, state.pos_ned, [target])
    collided = False
    frames = 0
    valid_frac = []
    next_cam_s = T0_S
    next_landed_s = T0_S
    latest_range = None
    cam_period = 1.0 / fps
    wall0 = time.perf_counter()
    steps = int(round(duration / PHYSICS_DT_S))
    flight_k: int | None = None        # physics step at which the mission's forward flight began
    phase = LANDED_ON_GROUND
    k = 0
    while True:
        t = T0_S + k * PHYSICS_DT_S
        if t >= next_landed_s - 1e-9:  # the autopilot's EXTENDED_SYS_STATE at 1 Hz
            next_landed_s += 1.0
            if recorder is not None:
                recorder.input_landed(phase, t)
            pipeline.on_landed_state(phase, t)
        # Laser (50 Hz = physics rate).
        sample = to_range_sample(lidar.measure(state, t), r.min_cm, r.max_cm, r.orientation, r.sensor_id)
        if sample is not None:
            latest_range = sample
            if recorder is not None:
                recorder.input_range(sample, t, int(round(t * 1000)))
            ds = pipeline.on_range(sample, t, int(round(t * 1000)))
            if ds is not None:
                link.send("DISTANCE_SENSOR", ds, t + 0.005)
        # Camera.
        if t >= next_cam_s - 1e-9:
            next_cam_s += cam_period
            fly_t = None if flight_k is None else T0_S + flight_k * PHYSICS_DT_S
            if fly_t is None or not any(fly_t + a <= t < fly_t + b for a, b in sc.camera_out):
                frame = cam.capture(state, t, lux, rng, frames)
                frames += 1
                valid_frac.append(float(np.isfinite(frame.depth_m).mean()))
                att = Attitude(t, state.roll_rad, state.pitch_rad, state.yaw_rad)
                if recorder is not None:
                    recorder.input_frame(frame, att, latest_range, t + latency_s * 0.5, autopilot)
                res = pipeline.on_frame(frame, att, latest_range, t + latency_s * 0.5)
                if res.obstacle is not None:
                    link.send("OBSTACLE_DISTANCE", res.obstacle, t + latency_s)
        if recorder is not None:
            recorder.input_tick(t)
        tick = pipeline.on_tick(t)
        if tick is not None:
            link.send("OBSTACLE_DISTANCE", tick, t + 0.005)
        link.heartbeat(t, pipeline.system_status(t))
        link.deliver(t)
        # Autopilot: arm on the pad, take off, then the mission; its avoidance limits the velocity.
        model.vehicle_yaw_rad = state.yaw_rad
        phase = departure.update(t, model.prearm_failure(t))
        if flight_k is not None and k - flight_k >= steps:
            break
        if flight_k is None and not departure.armed and k >= steps:
            break                      # never armed within the scenario's duration: it stays on the pad
        if phase != LANDED_ON_GROUND:
            flying = phase == LANDED_IN_AIR
            if flying and flight_k is None:
                flight_k = k           # the outages are scripted relative to the start of the flight
                lidar.faults = dataclasses.replace(lidar.faults, outages=tuple((t + a, t + b) for a, b in sc.laser_out))
            vx, vy = model.limit_velocity(sc.speed_mps if flying else 0.0, 0.0, t)
            state = vehicle.step(PHYSICS_DT_S, vx, vy, -(ground_z - sc.height_m))
            phase = departure.reached(ground_z - state.pos_ned[2], t)
        else:                          # standing on the pad: the clock runs, nothing moves
            state = vehicle.state = dataclasses.replace(state, t_s=t + PHYSICS_DT_S)
        metrics.update(t, state.pos_ned, state.vel_ned, flight_k is not None)
        clear = clearance_m(scene, state.pos_ned, obstacles)
        min_clear = min(min_clear, clear)
        min_target = min(min_target, clearance_m(scene, state.pos_ned, [target]))
        if clear < vehicle_radius_m:
            collided = True
            break
        if progress is not None and k % 50 == 0:
            progress(t - T0_S, {"x_m": state.pos_ned[0], "clearance_m": clear})
        k += 1
    wall_s = time.perf_counter() - wall0
    speed = math.hypot(state.vel_ned[0], state.vel_ned[1])
    stopped = (not collided) and speed < 0.2
    violations = _ordered(link.violations)
    out = {"scenario": name, "light_lux": lux, "enhancer": enhancer or "none", "autopilot": autopilot,
           "autopilot_params": model_params, "seed": seed, "min_clearance_m": round(float(min_clear), 3), "collided": collided,
           "stopped": stopped, "final_clearance_m": round(float(clear), 3),
           "final_speed_mps": round(speed, 3), "violations": violations,
           "target": scene.primitives[target].name, "min_target_clearance_m": round(float(min_target), 3),
           "final_target_clearance_m": round(clearance_m(scene, state.pos_ned, [target]), 3),
           "distance_travelled_m": round(math.hypot(state.pos_ned[0] - x0, state.pos_ned[1] - y0), 3),
           "violation_count": len(link.violations), "sim_time_s": round(t - T0_S, 3),
           "arm_refused": departure.summary(), **metrics.summary(),
           "flight_time_s": 0.0 if flight_k is None else round((k - flight_k) * PHYSICS_DT_S, 3),
           "frames": frames, "mean_valid_depth_fraction": round(float(np.mean(valid_frac)), 4) if valid_frac else 0.0,
           "messages_sent": dict(link.sent), "wall_time_s": round(wall_s, 2), "resolution": resolution,
           "margin_m": model_params.get("AVOID_MARGIN", model_params.get("CP_DIST"))}
    out["passed"] = (not collided) and not violations and (stopped or not sc.must_stop) and departure.armed
    return out


def _primitive_ahead(scene: Scene, pos) -> int:
    from .raycast import cast
    _, ids = cast(scene, np.asarray(pos, float), np.array([[1.0, 0.0, 0.0]], np.float32))
    if ids[0] < 0:
        raise ConfigError("scenario: nothing ahead of the start position in this scene")
    return int(ids[0])


def _distance_ahead(scene: Scene, pos) -> float:
    return _distance_along(scene, pos, (1.0, 0.0, 0.0))


def ground_below_m(scene: Scene, pos) -> float:
    """NED z of the ground (whatever the scene has) straight under ``pos``."""
    return float(pos[2]) + _distance_along(scene, pos, (0.0, 0.0, 1.0))


def _distance_along(scene: Scene, pos, direction) -> float:
    from .raycast import cast
    t, ids = cast(scene, np.asarray(pos, float), np.array([direction], np.float32))
    if ids[0] < 0:
        raise ConfigError(f"scenario: nothing along {tuple(direction)} from the start position in this scene")
    return float(t[0])


def _screen(sc: Scenario, scene: Scene, cam: StereoCamera, pipeline, link, rng, lux, enhancer, autopilot,
            seed, frames_per_station: int, vehicle_radius_m: float) -> dict:
    """The study's protocol: stations 1..7 m in 0.5 m steps, window 5x5 at the screen's centre."""
    screen = scene.primitives[scene.index("screen")]
    sx, sz = float(screen.point[0]), float(screen.point[2])
    k = cam.intrinsics
    rows = []
    obstacles = obstacle_indices(scene)
    min_clear = math.inf
    t = T0_S
    seq = 0
    for i in range(13):
        d_m = 1.0 + 0.5 * i
        # Put the camera (not the vehicle centre) d_m in front of the screen, at the screen's height.
        state = VehicleState(t, (sx - d_m - cam.mount.x_m, 0.0, sz - cam.mount.z_m))
        min_clear = min(min_clear, clearance_m(scene, state.pos_ned, obstacles))
        r_wc, p_l, _ = cam.poses(state)
        # The pixel where the screen's centre projects (the study's window "known to lie on the screen").
        rel = r_wc.T @ (np.array([sx, 0.0, sz]) - p_l)
        u = int(round(k.fx * rel[0] / rel[2] + k.cx))
        v = int(round(k.fy * rel[1] / rel[2] + k.cy))
        means, valid = [], []
        enh_means = []
        for _ in range(frames_per_station):
            frame = cam.capture(state, t, lux, rng, seq)
            seq += 1
            win = frame.depth_m[v - 2:v + 3, u - 2:u + 3]
            ok = np.isfinite(win)
            valid.append(float(ok.mean()))
            if ok.any():
                means.append(float(win[ok].mean()))
            if pipeline.enhancer is not None:
                e = pipeline.enhancer.enhance(frame).depth_m[v - 2:v + 3, u - 2:u + 3]
                if np.isfinite(e).any():
                    enh_means.append(float(e[np.isfinite(e)].mean()))
            link.heartbeat(t, pipeline.system_status(t))
            if link.recorder is not None:
                link.recorder.input_frame(frame, Attitude(t, 0.0, 0.0, 0.0), None, t + 0.03, autopilot)
            res = pipeline.on_frame(frame, Attitude(t, 0.0, 0.0, 0.0), None, t + 0.03)
            if res.obstacle is not None:
                link.send("OBSTACLE_DISTANCE", res.obstacle, t + 0.06)
            t += 1.0 / 15.0
            link.deliver(t)
        truth = float(np.nanmean(frame.truth_m[v - 2:v + 3, u - 2:u + 3]))
        row = {"distance_m": d_m, "true_depth_m": round(truth, 4), "valid_fraction": round(float(np.mean(valid)), 3),
               "mean_depth_m": round(float(np.mean(means)), 4) if means else None}
        row["rel_error"] = round(abs(row["mean_depth_m"] - truth) / truth, 4) if means else None
        if enh_means:
            row["enhanced_mean_depth_m"] = round(float(np.mean(enh_means)), 4)
            row["enhanced_rel_error"] = round(abs(row["enhanced_mean_depth_m"] - truth) / truth, 4)
        rows.append(row)
    errs = [r["rel_error"] for r in rows if r["rel_error"] is not None]
    violations = _ordered(link.violations)
    return {"scenario": "screen", "light_lux": lux, "enhancer": enhancer or "none", "autopilot": autopilot,
            "seed": seed, "min_clearance_m": round(min_clear, 3), "collided": min_clear < vehicle_radius_m, "stopped": True,
            "violations": violations, "violation_count": len(link.violations), "stations": rows,
            "mean_rel_error": round(float(np.mean(errs)), 4) if errs else None,
            "stations_without_depth": sum(r["rel_error"] is None for r in rows),
            "frames_per_station": frames_per_station, "passed": not violations}
