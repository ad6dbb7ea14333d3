"""The ground on the pad (issue 36): crafted depth frames through the pure core, its message
through real pymavlink bytes into the ArduPilot model's pre-arm check. Time passed in."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import load_config
from companion.frame import DepthFrame, Intrinsics, Mount, RangeSample
from companion.fusion import ScaleFusion
from companion.link import new_mav
from companion.pipeline import Pipeline, pad_ground_mask
from sitl.autopilot_model import ProximityModel

UNSEEN = 65535
INTR = Intrinsics(fx=264.0, fy=264.0, cx=319.5, cy=179.5, width=640, height=360)
LASER_Z_M = 0.05                   # rangefinder.mount_z_m: the laser 5 cm under the camera


def scene_depth(camera_height_m: float, box: tuple[float, float, float] | None = None, seed: int = 0,
                noise: float = 0.01) -> np.ndarray:
    """Z depth of a level camera ``camera_height_m`` above level ground, as a ZED reports it (1 %
    noise, NaN above the horizon, +inf beyond 20 m, -inf nearer than 0.3 m); ``box`` = (distance,
    half width, height) of a box standing on the ground straight ahead, its face square to the camera."""
    v, u = np.mgrid[0:INTR.height, 0:INTR.width].astype(np.float64)
    xn, yn = (u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy
    with np.errstate(divide="ignore"):
        z = np.where(yn > 0, camera_height_m / yn, np.nan)
    if box is not None:
        dist, half_w, height = box
        face = (np.abs(xn * dist) <= half_w) & (yn * dist <= camera_height_m) & (-yn * dist <= height - camera_height_m)
        z = np.where(face & ~(z < dist), dist, z)
    z = z * (1.0 + noise * np.random.default_rng(seed).standard_normal(z.shape))
    z = np.where(z > 20.0, np.inf, z)
    z = np.where(z < 0.3, -np.inf, z)
    return z.astype(np.float32)


def laser(t_s: float, camera_height_m: float) -> RangeSample:
    return RangeSample(t_s, int(round((camera_height_m - LASER_Z_M) * 100)), 5, 4000, 25, 100)


def core(fusion: bool = True) -> Pipeline:
    cfg = load_config(None, {"enhancer.name": "none", "rangefinder.source": "sim"})
    p = Pipeline(cfg, None, ScaleFusion(cfg.fusion, cfg.rangefinder, cfg.camera) if fusion else None)
    p.set_autopilot("ardupilot")
    return p


def through_the_wire(obstacle: dict):
    """The OBSTACLE_DISTANCE kwargs as ArduPilot receives them: pymavlink bytes, decoded."""
    mav = new_mav(1, 196)
    return new_mav(0, 0).parse_buffer(bytes(mav.obstacle_distance_encode(**obstacle).pack(mav)))[0]


def fly(p: Pipeline, camera_height_m: float, frames: int = 4, box=None, with_laser: bool = True, t0: float = 10.0):
    out = None
    for i in range(frames):
        t = t0 + i / 15
        f = DepthFrame(t_s=t, depth_m=scene_depth(camera_height_m, box, seed=i), intrinsics=INTR, mount=Mount(), seq=i)
        out = p.on_frame(f, None, laser(t, camera_height_m) if with_laser else None, t + 0.01)
    return out


def nearest_cm(distances) -> int:
    return int(min(distances))


def test_the_pad_ground_is_not_an_obstacle_and_ardupilot_arms():
    """Camera 0.2 m above the pad: the whole ground is inside the obstacle band (-0.3 m)."""
    # Without the laser nothing says where the ground is: it reads as an obstacle under 0.6 m, and
    # ArduPilot refuses to arm -- the coin toss seen on a real ArduCopter (0.50-0.61 m).
    blind = fly(core(), 0.2, with_laser=False)
    assert nearest_cm(blind.distances_cm) <= 60
    m = ProximityModel("ardupilot")
    m.handle(through_the_wire(blind.obstacle), blind.t_s)
    assert m.prearm_failure(blind.t_s).startswith("PreArm: Proximity ")
    # With the laser the pad's ground is known: nothing is reported nearer than the true obstacles
    # (there are none), and the model arms. With the fusion's ground mask alone (no pad rule) the far
    # ground at grazing angles still leaks through; the pad rule takes it all.
    for fusion in (True, False):
        res = fly(core(fusion), 0.2)
        observed = res.distances_cm[res.distances_cm != UNSEEN]
        assert (observed == 2001).all(), observed             # no obstacle anywhere; free where the band sees far
        m = ProximityModel("ardupilot")
        m.handle(through_the_wire(res.obstacle), res.t_s)
        assert m.prearm_failure(res.t_s) is None
        assert all(s is None for s in m.sectors(res.t_s))


def test_a_box_on_the_ground_1_m_ahead_is_reported_while_landed():
    res = fly(core(), 0.2, box=(1.0, 0.3, 0.4))
    ahead = res.distances_cm[34:38]               # the fov layout's elements around straight ahead
    assert ahead.min() == pytest.approx(97, abs=4), res.distances_cm    # the nearest of 1 % noise
    assert (res.distances_cm[res.distances_cm < 2001] >= 92).all()
    m = ProximityModel("ardupilot")
    m.handle(through_the_wire(res.obstacle), res.t_s)
    assert m.sectors(res.t_s)[0].distance_m == pytest.approx(0.97, abs=0.04)
    assert m.prearm_failure(res.t_s) is None                  # 1 m is not within 0.6 m: it arms


def test_in_the_air_the_pad_rule_is_off_and_nothing_changes():
    p = core()
    assert p.pad_height_m(laser(10.0, 1.5), 0.0, 0.0, Mount(), 10.0) is None
    assert p.pad_height_m(laser(10.0, 0.2), 0.0, 0.0, Mount(), 10.0) == pytest.approx(0.2)
    # the same frames through a pipeline and through the fusion + geometry alone: identical
    res = fly(p, 1.5, box=(3.0, 0.5, 2.0))
    from companion import geometry
    cfg = p.cfg
    fusion = ScaleFusion(cfg.fusion, cfg.rangefinder, cfg.camera)
    ref = None
    for i in range(4):
        t = 10.0 + i / 15
        f = DepthFrame(t_s=t, depth_m=scene_depth(1.5, (3.0, 0.5, 2.0), seed=i), intrinsics=INTR, mount=Mount(), seq=i)
        fused = fusion.update(f, laser(t, 1.5), None, t + 0.01)
        ref = geometry.obstacle_distances_cm(fused.frame.depth_m, INTR, Mount(), 0.0, 0.0, p.layout_for(f),
                                             cfg.obstacle, exclude_mask=fused.ground_mask)
    np.testing.assert_array_equal(res.distances_cm, ref)
    assert res.distances_cm[34:38].min() == pytest.approx(300, abs=20)      # the nearest of 1 % noise


def test_landed_state_extends_the_rule_to_a_taller_pad_and_expires():
    """Camera 0.45 m up (tall gear): beyond |band_low_m| + 0.1 m the laser alone does not say
    'on the pad'; EXTENDED_SYS_STATE ON_GROUND does, while it is fresh (3 s)."""
    p = core()
    assert p.pad_height_m(laser(10.0, 0.45), 0.0, 0.0, Mount(), 10.0) is None
    p.on_landed_state(1, 9.5)
    assert p.pad_height_m(laser(10.0, 0.45), 0.0, 0.0, Mount(), 10.0) == pytest.approx(0.45)
    assert p.pad_height_m(laser(13.0, 0.45), 0.0, 0.0, Mount(), 13.0) is None       # 3.5 s old: not believed
    p.on_landed_state(2, 13.0)                                                       # in the air
    assert p.pad_height_m(laser(13.1, 0.45), 0.0, 0.0, Mount(), 13.1) is None
    # no laser, or a stale one: the ground's height is not known, nothing is taken out
    p.on_landed_state(1, 14.0)
    assert p.pad_height_m(None, 0.0, 0.0, Mount(), 14.0) is None
    assert p.pad_height_m(laser(13.5, 0.45), 0.0, 0.0, Mount(), 14.0) is None


def test_standing_on_the_ground_the_pad_height_is_the_lasers_median_not_one_noisy_sample():
    """Under 1 m a LIDAR-Lite sample is off by up to +-9 cm. ON_GROUND, the pad's height is the median
    of the last second, so one high sample (0.29 m for a true 0.20 m) does not lift the ground plane
    and turn the ground ahead into a 0.5-0.8 m obstacle; in the air (or without the landed state)
    the newest sample is used, as the vehicle may be climbing."""
    p = core()
    rng = np.random.default_rng(3)
    for i in range(50):                                                      # 1 s of samples at 50 Hz
        t = 9.0 + i / 50
        cm = int(round((0.20 - LASER_Z_M) * 100 + rng.normal(0.0, 2.0)))
        p.on_range(RangeSample(t, cm, 5, 4000, 25, 100), t, int(t * 1000))
    high = RangeSample(10.0, 24, 5, 4000, 25, 100)                           # 0.29 m camera height
    p.on_range(high, 10.0, 10000)
    assert p.pad_height_m(high, 0.0, 0.0, Mount(), 10.0) == pytest.approx(0.29, abs=0.005)   # not landed
    p.on_landed_state(1, 9.8)
    assert p.pad_height_m(high, 0.0, 0.0, Mount(), 10.0) == pytest.approx(0.20, abs=0.01)    # the median
    p.on_landed_state(2, 9.9)                                                                 # in the air
    assert p.pad_height_m(high, 0.0, 0.0, Mount(), 10.0) == pytest.approx(0.29, abs=0.005)   # the newest


def test_pad_mask_takes_ground_and_too_close_ground_but_not_what_stands_on_it():
    z = scene_depth(0.2, box=(1.0, 0.3, 0.4), noise=0.0)
    mask = pad_ground_mask(z, INTR, Mount(), 0.0, 0.0, 0.2, 0.3)
    assert mask[np.isneginf(z)].all()                         # the ground under the nose, nearer than 0.3 m
    face = np.isfinite(z) & (np.abs(z - 1.0) < 1e-6)
    v = np.arange(INTR.height)[:, None] * np.ones((1, INTR.width))
    above_ground = face & ((v - INTR.cy) / INTR.fy * 1.0 < 0.2 - 0.06)   # face pixels 6 cm above the ground
    assert above_ground.sum() > 1000 and not mask[above_ground].any()
    assert not mask[np.isnan(z)].any()


def test_the_daemon_hears_extended_sys_state_records_it_and_replays_it(tmp_path):
    """The onboard path: the daemon asks the autopilot for EXTENDED_SYS_STATE over real UDP, gives
    ON_GROUND (the fake stands on its pad, disarmed) to the pipeline's pad rule, records each one as
    an input, and `companion replay` repeats them in order: identical messages."""
    import json
    from companion.daemon import build, open_recorder
    from companion.logs.replay import check, replay_run
    from sitl.fake_autopilot import FakeAutopilot, Leg
    from tests.test_daemon import free_port, run_daemon, sim_cfg
    port = free_port()
    cfg = sim_cfg(port, **{"log.enabled": True, "log.dir": str(tmp_path)})
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot", takeoff_height_m=1.5,
                       mission=[Leg(10.0, 1.0)], mission_autostart=False) as fake:
        recorder = open_recorder(cfg, ["test"], "run")
        daemon = build(cfg, recorder=recorder)
        run_daemon(daemon, 3.5)
        asked = [m for _, m in fake.messages("COMMAND_LONG") if m.command == 511 and int(m.param1) == 245]
    assert asked and asked[0].param2 == pytest.approx(1e6)      # MAV_CMD_SET_MESSAGE_INTERVAL, 1 Hz
    (run,) = tmp_path.iterdir()
    records = [json.loads(x) for x in (run / "pipeline.jsonl").read_text().splitlines()]
    landed = [r for r in records if r["k"] == "landed"]
    assert len(landed) >= 2 and {r["landed_state"] for r in landed} == {1}    # MAV_LANDED_STATE_ON_GROUND
    result = replay_run(run)
    assert result.frames_replayed > 20
    _against, reports = check(result, set(), {})
    assert all(r.ok for r in reports), [(r.kind, r.missing, r.extra, r.differences[:3]) for r in reports]
