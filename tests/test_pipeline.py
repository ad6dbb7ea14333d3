"""The pure core: time passed in, no I/O."""

from dataclasses import replace

import numpy as np
import pytest

from companion.config import load_config
from companion.frame import DepthFrame, RangeSample
from companion.pipeline import MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_STANDBY, Pipeline
from sitl.simple_world import ZED_640x360, SimpleWorld

UINT16_MAX = 65535
WORLD = SimpleWorld()


def frame(t_s, seq=1, depth=None):
    d = WORLD.camera_depth_m(t_s, seq) if depth is None else depth
    return DepthFrame(t_s=t_s, depth_m=d, intrinsics=ZED_640x360, seq=seq)


@pytest.fixture
def core():
    return Pipeline(load_config(None, {"enhancer.name": "none", "rangefinder.source": "none"}))


def test_a_jittery_30fps_camera_under_a_30hz_cap_sends_every_frame(core):
    rng = np.random.default_rng(1)
    t = 10.0
    sent = 0
    for i in range(90):
        t += 1 / 30 + rng.uniform(-0.004, 0.004)
        r = core.on_frame(frame(t, i), None, None, now_s=t + 0.005)
        sent += r.obstacle is not None
    assert sent == 90


def test_the_cap_holds_the_average_rate():
    core = Pipeline(load_config(None, {"obstacle.rate_cap_hz": 10.0}))
    sent = sum(core.on_frame(frame(1 + i / 100, i), None, None, 1 + i / 100).obstacle is not None
               for i in range(300))
    assert 29 <= sent <= 32        # 3 s at 10 Hz (+ the bucket's depth)


def test_refused_frames_never_produce_a_message(core):
    good = frame(5.0)
    assert core.on_frame(good, None, None, 5.01).obstacle is not None
    same_time = core.on_frame(frame(5.0, 2), None, None, 5.02)
    assert same_time.obstacle is None and "does not advance" in same_time.refused
    wrong_dtype = core.on_frame(frame(5.1, 3, good.depth_m.astype(np.float64)), None, None, 5.11)
    assert "float32" in wrong_dtype.refused
    wrong_shape = core.on_frame(frame(5.2, 4, good.depth_m[:100]), None, None, 5.21)
    assert "shape" in wrong_shape.refused
    assert core.frames_refused == 3


def test_a_frame_already_stale_when_processed_is_not_sent(core):
    r = core.on_frame(frame(1.0), None, None, now_s=1.0 + 0.25)
    assert r.obstacle is None and r.distances_cm is not None


def test_staleness_one_unknown_then_silence_and_health(core):
    assert core.system_status(0.0) == MAV_STATE_STANDBY
    core.on_frame(frame(1.0), None, None, 1.01)
    assert core.system_status(1.1) == MAV_STATE_ACTIVE
    assert core.on_tick(1.1) is None
    unknown = core.on_tick(1.25)
    assert unknown is not None and set(unknown["distances"]) == {UINT16_MAX}
    assert unknown["time_usec"] == 1_250_000
    assert core.on_tick(1.3) is None and core.on_tick(5.0) is None       # then silence
    assert core.system_status(1.3) == MAV_STATE_CRITICAL
    core.on_frame(frame(6.0, 2), None, None, 6.01)                        # fresh depth again
    assert core.system_status(6.02) == MAV_STATE_ACTIVE
    assert core.on_tick(6.3) is not None                                  # and it can go stale again


def test_range_path(core):
    down = RangeSample(t_s=2.0, range_cm=120, min_cm=5, max_cm=4000, orientation=25)
    kw = core.on_range(down, 2.0, time_boot_ms=2000)
    assert kw["current_distance"] == 120 and kw["orientation"] == 25 and kw["time_boot_ms"] == 2000
    assert core.on_range(down, 2.01, time_boot_ms=2010) is None            # the same sample is not news
    catching_up = RangeSample(t_s=2.0004, range_cm=121, min_cm=5, max_cm=4000, orientation=25)
    assert core.on_range(catching_up, 2.0005, time_boot_ms=2000)["time_boot_ms"] == 2001
    forward = RangeSample(t_s=2.1, range_cm=300, min_cm=5, max_cm=4000, orientation=0)
    assert core.on_range(forward, 2.1, time_boot_ms=2100) is None          # never into the proximity instance


def test_layout_follows_the_autopilot_unless_configured():
    auto = Pipeline(load_config(None))
    assert auto.layout_kind == "px4"          # unknown autopilot: the layout both read right
    auto.set_autopilot("ardupilot")
    assert auto.layout_kind == "fov"
    auto.set_autopilot("px4")
    assert auto.layout_kind == "px4"
    pinned = Pipeline(load_config(None, {"obstacle.layout": "px4"}))
    assert pinned.layout_kind == "px4"
    unsafe = Pipeline(load_config(None, {"obstacle.layout": "fov"}))
    assert unsafe.layout_kind == "fov"
    unsafe.set_autopilot("px4")          # PX4 would read past narrow elements: refused
    assert unsafe.layout_kind == "px4" and unsafe.layout_overridden


def test_a_lost_laser_makes_the_heartbeat_critical_and_a_pixhawk_laser_is_not_echoed():
    core = Pipeline(load_config(None, {"rangefinder.source": "sim"}))
    core.on_frame(frame(1.0), None, None, 1.01)
    assert core.system_status(1.02) == MAV_STATE_CRITICAL            # no laser sample yet
    core.on_range(RangeSample(t_s=1.0, range_cm=100, min_cm=5, max_cm=4000), 1.02, 1020)
    assert core.system_status(1.05) == MAV_STATE_ACTIVE
    core.on_range(RangeSample(t_s=1.05, range_cm=1, min_cm=5, max_cm=4000), 1.06, 1060)  # no return
    core.on_frame(frame(1.5, 2), None, None, 1.51)
    assert core.system_status(1.52) == MAV_STATE_CRITICAL            # last valid sample 0.52 s ago
    pixhawk = Pipeline(load_config(None, {"rangefinder.source": "mavlink"}))
    assert pixhawk.on_range(RangeSample(t_s=1.0, range_cm=100, min_cm=5, max_cm=4000), 1.0, 1000) is None
    assert pixhawk.range_fresh(1.1)


def test_a_zero_capture_time_is_refused_not_raised(core):
    assert "positive" in core.on_frame(frame(0.0), None, None, 0.01).refused


def test_time_usec_never_steps_back_after_the_unknown_message(core):
    core.on_frame(frame(1.0), None, None, 1.01)
    unknown = core.on_tick(1.25)
    late = core.on_frame(frame(1.245, 2), None, None, 1.26)   # captured before, processed after
    assert late.obstacle["time_usec"] > unknown["time_usec"]


def test_a_build_ahead_that_never_comes_back_costs_at_most_the_wait(core, monkeypatch):
    """A stuck table build (a hung worker) must not stall the frame path: after geometry.AHEAD_WAIT_S the
    geometry call builds its own tables and the message is the one a fresh call gives."""
    import threading
    from concurrent.futures import Future
    from companion import geometry
    monkeypatch.setattr(geometry, "prepare_tables_async", lambda *a, **k: Future())   # never completes
    monkeypatch.setattr(geometry, "AHEAD_WAIT_S", 0.05)
    geometry.clear_cache()
    done = []
    worker = threading.Thread(target=lambda: done.append(core.on_frame(frame(10.0), None, None, now_s=10.005)),
                              daemon=True)
    worker.start()
    worker.join(timeout=10.0)
    assert done, "the frame waited on the stuck build"
    r = done[0]
    assert r.obstacle is not None
    geometry.clear_cache()
    fresh = Pipeline(load_config(None, {"enhancer.name": "none", "rangefinder.source": "none"}))
    monkeypatch.undo()
    assert list(fresh.on_frame(frame(10.0), None, None, now_s=10.005).obstacle["distances"]) == \
        list(r.obstacle["distances"])


class _Painter:
    """An enhancer that returns a fixed depth image: what any enhancer may do, fill and move readings."""

    name = "painter"

    def __init__(self, depth_m):
        self.depth_m = depth_m

    def enhance(self, f):
        return f.with_depth(self.depth_m)

    def reset(self):
        pass


def _guard_scene():
    h, w = ZED_640x360.height, ZED_640x360.width
    camera = np.full((h, w), np.nan, np.float32)
    camera[150:210, 100:200] = 4.0          # an obstacle the camera measured
    camera[150:210, 400:460] = 6.0          # another one
    enhanced = camera.copy()
    enhanced[150:210, 250:350] = 3.0        # a surface filled where the camera measured nothing
    enhanced[150:210, 100:200] = 5.0        # the first obstacle read farther
    enhanced[150:210, 420:440] = 2.0        # something nearer inside the second
    return camera, enhanced


@pytest.mark.parametrize("guard", [True, False])
def test_an_enhancer_may_only_bring_nearer_what_the_camera_observes(guard):
    from companion import geometry
    camera, enhanced = _guard_scene()
    cfg = load_config(None, {"enhancer.name": "none", "rangefinder.source": "none", "enhancer.guard": guard})
    core = Pipeline(cfg, enhancer=_Painter(enhanced))
    f = frame(10.0, depth=camera)
    layout = core.layout_for(f)
    own = geometry.obstacle_distances_cm(camera, ZED_640x360, f.mount, 0.0, 0.0, layout, cfg.obstacle).astype(int)
    enh = geometry.obstacle_distances_cm(enhanced, ZED_640x360, f.mount, 0.0, 0.0, layout, cfg.obstacle).astype(int)
    sent = core.on_frame(f, None, None, now_s=10.005).distances_cm.astype(int)
    filled = (own == UINT16_MAX) & (enh != UINT16_MAX)
    farther = (own != UINT16_MAX) & (enh > own)
    nearer = (own != UINT16_MAX) & (enh < own)
    assert filled.any() and farther.any() and nearer.any()       # the scene has all three cases
    if not guard:
        assert list(sent) == list(enh)
        return
    assert (sent[filled] == UINT16_MAX).all()                     # unobserved by the camera: stays unknown
    assert (sent[farther] == own[farther]).all()                  # observed: never farther than the camera's
    assert (sent[nearer] == enh[nearer]).all()                    # a nearer obstacle passes
    assert list(sent) == list(geometry.guard_distances(enh, own))


def test_the_guard_compares_against_the_camera_depth_corrected_and_without_its_ground():
    """With the laser fusion on, the camera's own distances are taken from its depth corrected by the same
    scale and with its own ground mask: an enhancer that changes nothing then sends exactly what the camera
    alone sends, frame by frame, where a guard against the uncorrected depth would not (this camera reads
    15 % short, so its raw readings are nearer than the corrected ones)."""
    from companion import geometry
    from companion.daemon import make_pipeline
    from sitl.measure import fusion_inputs
    cfg = load_config(None, {"enhancer.name": "none", "rangefinder.source": "sim"})
    alone = make_pipeline(cfg)
    painted = make_pipeline(cfg)
    painted.enhancer, painted._guarded = _Painter(None), True
    naive_differs = corrected_any = False
    for fr, sample, att, now_s, _t in fusion_inputs(0.85, 0.0, 300.0, 24, 15.0, "640x360", seed=0):
        # The flight starts at t = 0, which the core refuses as a broken clock: one second later.
        fr, att, now_s = replace(fr, t_s=fr.t_s + 1.0), replace(att, t_s=att.t_s + 1.0), now_s + 1.0
        sample = replace(sample, t_s=sample.t_s + 1.0) if sample is not None else None
        painted.enhancer.depth_m = fr.depth_m.copy()
        ra = alone.on_frame(fr, att, sample, now_s)
        rb = painted.on_frame(fr, att, sample, now_s)
        assert list(ra.distances_cm) == list(rb.distances_cm)
        if ra.scale != 1.0:
            corrected_any = True
            layout = alone.layout_for(fr)
            raw_cm = geometry.obstacle_distances_cm(fr.depth_m, fr.intrinsics, fr.mount, att.roll_rad, att.pitch_rad,
                                                    layout, cfg.obstacle)
            naive_differs |= list(geometry.guard_distances(ra.distances_cm, raw_cm)) != list(ra.distances_cm)
    assert corrected_any and naive_differs


def test_fusion_ground_reject_false_keeps_the_ground_pixels():
    """fusion.ground_reject = false: the ground the fusion finds is not taken out of the obstacles (it
    was ignored until 2026-12-17); the ground then reads as obstacles, nearer than with the mask."""
    from companion.daemon import make_pipeline
    from sitl.measure import fusion_inputs
    cores = {rej: make_pipeline(load_config(None, {"enhancer.name": "none", "rangefinder.source": "sim",
                                                   "fusion.ground_reject": rej})) for rej in (True, False)}
    nearer = 0
    for fr, sample, att, now_s, _t in fusion_inputs(1.10, 0.0, 300.0, 6, 15.0, "640x360", seed=0):
        fr, att, now_s = replace(fr, t_s=fr.t_s + 1.0), replace(att, t_s=att.t_s + 1.0), now_s + 1.0
        sample = replace(sample, t_s=sample.t_s + 1.0) if sample is not None else None
        kept = cores[False].on_frame(fr, att, sample, now_s).distances_cm.astype(int)
        masked = cores[True].on_frame(fr, att, sample, now_s).distances_cm.astype(int)
        assert (kept <= masked).all()               # more obstacle pixels can only lower an element
        nearer += int((kept < masked).sum())
    assert nearer > 0


class _Recorder:
    """An enhancer that changes nothing and notes what the pipeline told it."""

    name = "recorder"

    def __init__(self):
        self.still = []
        self.down = []

    def enhance(self, f):
        self.still.append(f.still)
        self.down.append(f.down)
        return f

    def reset(self):
        pass


def test_the_enhancer_is_told_still_only_when_speed_and_rate_say_so():
    from companion.frame import Attitude
    from companion.pipeline import is_still
    cfg = load_config(None, {"enhancer.name": "none", "rangefinder.source": "none"})
    e = cfg.enhancer
    assert e.still_speed_mps == 0.2 and e.still_rate_dps == 3.0
    hover = Attitude(1.0, 0.0, 0.0, 0.0, rate_rad_s=0.01, speed_mps=0.05)
    assert is_still(hover, e)
    assert not is_still(None, e)                                          # no attitude: unknown
    assert not is_still(replace(hover, speed_mps=None), e)                # no velocity heard: unknown
    assert not is_still(replace(hover, rate_rad_s=None), e)
    assert not is_still(replace(hover, speed_mps=0.25), e)                # drifting
    assert not is_still(replace(hover, rate_rad_s=np.radians(4.0)), e)    # yawing
    assert not is_still(hover, replace(e, hover=False))
    rec = _Recorder()
    core = Pipeline(cfg, enhancer=rec)
    r1 = core.on_frame(frame(10.0, 1), hover, None, now_s=10.005)
    r2 = core.on_frame(frame(10.1, 2), replace(hover, speed_mps=1.0), None, now_s=10.105)
    r3 = core.on_frame(frame(10.2, 3), None, None, now_s=10.205)
    assert rec.still == [True, False, False]
    assert (r1.still, r2.still, r3.still) == (True, False, False)


def test_the_enhancer_is_told_which_way_is_down_from_the_attitude_and_the_mount():
    from companion.frame import Attitude, Mount
    cfg = load_config(None, {"enhancer.name": "none", "rangefinder.source": "none"})
    rec = _Recorder()
    core = Pipeline(cfg, enhancer=rec)
    core.on_frame(frame(10.0, 1), Attitude(10.0, 0.0, 0.0), None, now_s=10.005)
    core.on_frame(frame(10.1, 2), Attitude(10.1, 0.0, np.radians(-20.0)), None, now_s=10.105)   # nose down
    core.on_frame(frame(10.2, 3), None, None, now_s=10.205)
    tilted = replace(frame(10.3, 4), mount=Mount(pitch_deg=-20.0))                              # camera tilted down
    core.on_frame(tilted, Attitude(10.3, 0.0, 0.0), None, now_s=10.305)
    level, nose_down, unknown, mount_down = rec.down
    np.testing.assert_allclose(level, (0.0, 1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(nose_down, (0.0, np.cos(np.radians(20)), np.sin(np.radians(20))), atol=1e-12)
    assert unknown is None                      # no attitude: nothing may assume which way is down
    np.testing.assert_allclose(mount_down, nose_down, atol=1e-12)
