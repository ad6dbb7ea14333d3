"""``companion sitl``: the companion against a simulated world, no hardware.

Without ``--mavlink`` a scripted fake autopilot (sitl.fake_autopilot) listens
on a free UDP port on 127.0.0.1 and the companion sends to it with real
pymavlink encoding; the fake judges every message against what ArduPilot or
PX4 would do with it. With ``--mavlink URL`` the companion talks to any
endpoint instead (an ArduPilot/PX4 SITL, MAVProxy, a Pixhawk).

By default the fake autopilot flies straight at the yard's wall in real time
and the companion watches the rendered low-light world from wherever the
autopilot says the vehicle is; the summary ends with the flight's outcome.
``--world simple`` runs the analytic scene at the camera's full rate instead.

With ``--scenario NAME`` a closed-loop scenario runs in simulated time
(sitl.scenarios) and prints its outcome.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
from pathlib import Path

from ..daemon import build, open_recorder, status_line
from ..errors import ConfigError
from .common import add_common_arguments, config_from_args


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.split("\n\n", 1)[1].replace("``", "'")
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    add_common_arguments(p)
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="flavour of the built-in fake autopilot (default ardupilot)")
    p.add_argument("--scenario", metavar="NAME", help="closed-loop scenario: approach-wall, corridor, screen, "
                   "dropout")
    p.add_argument("--world", choices=("simple", "room", "corridor", "yard", "screen"),
                   help="simulated world for the real-time run. yard (the default with the built-in fake), "
                        "corridor, room, screen: a rendered scene seen by a low-light ZED (ray-cast, sensor "
                        "noise, SGBM; about 4 frames/s on a laptop CPU) from wherever the autopilot's "
                        "LOCAL_POSITION_NED puts the vehicle; the fake flies straight at a wall and its "
                        "avoidance must stop it. simple (the default with --mavlink): an analytic moving "
                        "scene at the camera's full rate")
    p.add_argument("--light", type=float, metavar="LUX", help="scene illumination (camera.sim_light_lux) "
                   "for --world or --scenario")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulation")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter of the built-in fake autopilot, by the autopilot's own name "
                        "(e.g. PRX_FILT=1 or AVOID_BACKUP_SPD=0 for ArduPilot, CP_DIST=1.5 for PX4); "
                        "repeatable; over the world's or scenario's own settings")
    p.add_argument("--check", action="store_true",
                   help="exit 1 on a contract violation or (with --scenario) a collision")
    p.add_argument("--json", metavar="OUT", help="write the outcome as JSON")
    p.add_argument("--quiet", action="store_true", help="no live status line")


def _enhancer_label(cfg) -> str:
    """The enhancer's name as users should read it: 'default' resolved to what it stands for."""
    if cfg.enhancer.name != "default":
        return cfg.enhancer.name
    from ..enhance import default_name
    return default_name(cfg.enhancer)


def _write_json(path: str | None, data: dict) -> None:
    if path:
        Path(path).write_text(json.dumps(data, indent=2, default=str) + "\n")


def _params(pairs: list[str]) -> dict[str, float]:
    """--param NAME=VALUE pairs -> {NAME: float}; the autopilot model rejects a name it does not know."""
    out: dict[str, float] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip().upper()] = float(value)
        except ValueError:
            raise ConfigError(f"--param {pair!r}: use NAME=VALUE with a number, e.g. --param PRX_FILT=1") from None
    return out


def run(args) -> int:
    params = _params(args.param)
    if args.scenario:
        return _run_scenario(args, params)
    duration_s = 20.0 if args.duration is None else args.duration
    if duration_s <= 0:
        raise ConfigError(f"--duration {duration_s}: must be positive")
    fake = None
    base = {"camera.source": "sim", "rangefinder.source": "sim"}
    # Default: fly the yard toward its wall with the built-in fake; against an external endpoint
    # (a Pixhawk on the bench has no position to fly by) the analytic scene.
    chosen = args.world or ("simple" if args.mavlink else "yard")
    world = None if chosen == "simple" else chosen
    if world:
        # A rendered world is flown in real time: the vehicle is wherever the autopilot's
        # LOCAL_POSITION_NED and ATTITUDE put it (the fake's flight, or a real SITL's with --mavlink).
        # Rendering and matching take 0.1-0.25 s a frame on a laptop CPU: 4 frames/s, and a
        # staleness budget that a 4 Hz camera keeps (still inside the autopilots' 500 ms).
        base.update({"camera.sim_scene": world, "camera.sim_pose": "telemetry", "camera.fps": 4,
                     "obstacle.stale_after_s": 0.45})
    if args.light is not None:
        base["camera.sim_light_lux"] = args.light
    if not args.mavlink:
        from sitl.fake_autopilot import FakeAutopilot
        port = _free_udp_port()
        flight = _world_flight(world, args.autopilot, duration_s) if world else {}
        flight["params"] = {**flight.get("params", {}), **params}
        fake = FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour=args.autopilot, **flight)
        fake.start()
        base["link.url"] = f"udpout:127.0.0.1:{port}"
    cfg = config_from_args(args, base)
    recorder = open_recorder(cfg, sys.argv, "sitl")
    daemon = build(cfg, recorder=recorder, mode="sitl")
    if not args.quiet:
        daemon.status_line = status_line
    print(f"companion sitl: {cfg.link.url} -> "
          f"{'fake ' + args.autopilot + ' autopilot' if fake else 'external endpoint'}, "
          f"enhancer {_enhancer_label(cfg)}, {duration_s:g} s")
    try:
        daemon.run(duration_s)
    finally:
        judged = fake.stop() if fake is not None else None
    print()
    summary = {"companion": daemon.summary()}
    if fake is not None:
        summary["autopilot"] = fake.summary()
    if recorder is not None:
        summary["run_dir"] = str(recorder.path)
    _print_summary(summary)
    _write_json(args.json, summary)
    violations = summary.get("autopilot", {}).get("violations", [])
    del judged
    flight = summary.get("autopilot", {}).get("flight") or {}
    return 1 if args.check and (violations or flight.get("collided")) else 0


# Real-time flights in the rendered worlds with the built-in fake autopilot: (flight position NED,
# forward speed m/s, avoidance margin m). Each that flies starts on the pad under that position,
# arms, climbs to it and flies straight ahead at a wall (the closed-loop scenarios' starting
# points); the fake's avoidance must stop it at the margin. The screen is the study's bench
# protocol: the vehicle hovers there from the start, as before.
WORLD_FLIGHTS = {
    "yard": ((0.0, 0.0, -1.5), 1.0, 2.0),        # brick wall 12 m ahead (approach-wall)
    "corridor": ((0.0, 0.0, -1.2), 1.0, 0.5),    # end wall 25 m ahead (corridor)
    "room": ((0.0, 0.0, -1.0), 0.5, 1.0),        # far wall 7 m ahead
    "screen": ((1.0, 0.0, -1.0), 0.0, 0.5),      # hovering 1 m before the study's screen
}


def _world_flight(world: str, autopilot: str, duration_s: float) -> dict:
    """FakeAutopilot arguments for flying ``world``: mission, start, avoidance margin, clearance."""
    from sitl.fake_autopilot import Leg
    from sitl.scenarios import clearance_m, ground_below_m, obstacle_indices
    from sitl.scene import get_scene
    from sitl.vehicle import LANDED_CENTRE_HEIGHT_M
    (x, y, z), speed_mps, margin_m = WORLD_FLIGHTS[world]
    scene = get_scene(world)
    indices = obstacle_indices(scene)
    param = {"ardupilot": "AVOID_MARGIN", "px4": "CP_DIST"}[autopilot]
    out = {"mission": [Leg(duration_s + 5.0, speed_mps, 0.0, 0.0)], "start_ned": (x, y, z),
           "params": {param: margin_m}, "clearance": lambda pos: clearance_m(scene, pos, indices)}
    if speed_mps > 0:
        ground_z = ground_below_m(scene, (x, y, z))
        out.update(start_ned=(x, y, ground_z - LANDED_CENTRE_HEIGHT_M), takeoff_height_m=ground_z - z)
    return out


def _print_summary(summary: dict) -> None:
    c = summary["companion"]
    print("companion:")
    for k, v in c.items():
        print(f"  {k:24s} {v}")
    a = summary.get("autopilot")
    if a:
        print("fake autopilot:")
        for k, v in a.items():
            if k == "violations":
                continue
            print(f"  {k:24s} {v}")
        v = a.get("violations", [])
        print(f"  {'violations':24s} {len(v)}" + "".join(f"\n    - {x}" for x in v[:20]))
    f = (a or {}).get("flight")
    if f:
        clear = f["min_clearance_m"]
        print(f"flight: {_arming_words(f.get('arm_refused'))}, {'COLLIDED' if f['collided'] else 'no collision'}, "
              f"{'stopped' if f['stopped'] else 'moving'} at ({f['pos_ned'][0]:.1f}, {f['pos_ned'][1]:.1f}) m, "
              f"min clearance {'-' if clear is None else f'{clear:.2f}'} m, {_stop_words(f)}")
    if "run_dir" in summary:
        print(f"run recorded in {summary['run_dir']}")


def _arming_words(refused: dict | None) -> str:
    """'armed after 1.0 s' / 'armed after 3.0 s (2 refused, last: PreArm: ...)' / 'NEVER ARMED (...)'."""
    if refused is None:
        return "armed"
    last = refused.get("last_text") or refused["first_text"]
    why = f" ({refused['count']} refused, last: {last})" if refused["count"] else ""
    if refused["armed_after_s"] is None:
        return "NEVER ARMED" + why
    return f"armed after {refused['armed_after_s']:.1f} s" + why


def _stop_words(outcome: dict) -> str:
    x = outcome.get("first_stop_x_m")
    first = "no stop in flight" if x is None else f"first stop {x:.2f} m along"
    return f"{first}, backed away {outcome.get('back_away_m', 0.0):.2f} m"


class _SimClock:
    """The scenario's simulated time as a clock for the recorder (advanced by its progress calls)."""

    def __init__(self) -> None:
        from sitl.scenarios import T0_S
        self.t0_s = self.t_s = T0_S

    def __call__(self) -> float:
        return self.t_s

    def progress(self, elapsed_s: float, _info: dict) -> None:
        self.t_s = self.t0_s + elapsed_s


def _run_scenario(args, params: dict[str, float]) -> int:
    from sitl.scenarios import run_scenario
    cfg = config_from_args(args, {"camera.source": "sim", "rangefinder.source": "sim"})
    # Recorded on the simulated clock (the scenario sets it): inspect and replay work on it as on any run.
    sim_clock = _SimClock()
    recorder = open_recorder(cfg, sys.argv, "sitl", clock=sim_clock)
    outcome = None
    try:
        outcome = run_scenario(args.scenario, light_lux=args.light, enhancer=_enhancer_label(cfg),
                               autopilot=args.autopilot, seed=args.seed, duration_s=args.duration, cfg=cfg,
                               params=params or None, recorder=recorder, progress=sim_clock.progress)
    except Exception as exc:
        if recorder is not None:
            recorder.event("error", sim_clock(), stage="scenario", error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        if recorder is not None:
            if outcome is not None:
                recorder.event("scenario_outcome", sim_clock(), **outcome)
            recorder.close()
    if recorder is not None:
        outcome["run_dir"] = str(recorder.path)
    line = (f"scenario {outcome['scenario']}: {'COLLIDED' if outcome['collided'] else 'no collision'}, "
            f"min clearance {outcome['min_clearance_m']:.2f} m, light {outcome['light_lux']} lux, "
            f"enhancer {outcome['enhancer']}, {len(outcome['violations'])} contract violations")
    if "arm_refused" in outcome:
        line += f"; {_arming_words(outcome['arm_refused'])}, {_stop_words(outcome)}"
    print(line)
    if "run_dir" in outcome:
        print(f"run recorded in {outcome['run_dir']}")
    _write_json(args.json, outcome)
    if args.check and (outcome["collided"] or outcome["violations"]):
        return 1
    return 0
