"""`companion sitl` in a rendered world: the vehicle is where the autopilot's telemetry says (its local
frame starting on the pad), the fake arms on the pad, takes off and flies at the wall in real time
over UDP, and its avoidance, fed by our OBSTACLE_DISTANCE from low-light stereo, must stop it at the
margin; ArduPilot's pre-arm proximity check must pass on the pad."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from companion.config import load_config
from companion.errors import ConfigError
from companion import sources
from sitl.sources import TELEMETRY_MAX_AGE_S, SimRangeSource, SimWorld
from sitl.vehicle import TelemetryPose


def _msg(kind: str, **fields):
    return SimpleNamespace(get_type=lambda: kind, **fields)


def test_no_telemetry_no_frame_and_no_laser():
    """Until the autopilot says where the vehicle is, and once it stops saying, nothing is made up."""
    world = SimWorld("room", lux=300.0, pose=TelemetryPose())
    assert world.capture(1.0, 0) is None and world.laser(1.0) is None
    world.pose.handle(_msg("LOCAL_POSITION_NED", x=1.0, y=0.0, z=-1.0, vx=0.0, vy=0.0, vz=0.0), 1.0)
    assert world.capture(1.0, 0) is None                   # position without attitude: still unknown
    world.pose.handle(_msg("ATTITUDE", roll=0.0, pitch=0.0, yaw=0.0), 1.0)
    frame = world.capture(1.1, 0)
    assert frame is not None and frame.depth_m.shape == (360, 640)
    reading = world.laser(1.1)
    # 1 m above the pad (the local frame's origin): the centre 1.2 m above the floor, the laser 1.15 m
    assert reading is not None and 105 <= reading.distance_cm <= 125
    assert world.capture(1.0 + TELEMETRY_MAX_AGE_S + 0.01, 1) is None    # telemetry went quiet
    rng = SimRangeSource(world, clock=lambda: 1.0 + TELEMETRY_MAX_AGE_S + 0.01)
    rng.open()
    assert rng.read(0.1) is None


def test_the_laser_is_not_held_back_by_a_render():
    """The laser measures while the camera renders (it used to share the camera's lock)."""
    world = SimWorld("room", lux=3.0)
    with world._lock:                                       # as if a capture were in progress
        assert world.laser(0.5) is not None


def test_telemetry_pose_needs_a_rendered_world():
    cfg = load_config(None, {"camera.source": "sim", "camera.sim_pose": "telemetry"})
    with pytest.raises(ConfigError, match="camera.sim_pose"):
        sources.make_world(cfg)


def test_sim_matcher_uvc_gives_the_uvc_matchers_depth():
    """camera.sim_matcher = uvc: the simulated camera's depth is the companion's uvc matcher run on the
    rendered pair with the config's settings, exactly; 'zed' keeps the SDK model's (a different depth)."""
    from companion.sources.uvc import matcher_params
    from companion.stereo import StereoMatcher
    depths = {}
    for m in ("zed", "uvc"):
        cfg = load_config(None, {"camera.source": "sim", "camera.sim_scene": "yard", "camera.sim_matcher": m,
                                 "camera.sim_light_lux": 30.0})
        frame = sources.make_world(cfg).capture(0.5, 0)
        depths[m] = frame.depth_m
        if m == "uvc":
            k = frame.intrinsics
            ref = StereoMatcher(matcher_params(cfg.camera)).depth(frame.left_grey, frame.right_grey, k.fx,
                                                                  k.baseline_m)
            np.testing.assert_array_equal(frame.depth_m, ref)
    assert np.isfinite(depths["uvc"]).mean() > 0.2
    both = np.isfinite(depths["zed"]) & np.isfinite(depths["uvc"])
    assert both.mean() > 0.2 and np.any(depths["zed"][both] != depths["uvc"][both])


def test_the_link_feeds_the_world_and_asks_for_position():
    cfg = load_config(None, {"camera.source": "sim", "camera.sim_scene": "room",
                             "camera.sim_pose": "telemetry"})
    world = sources.make_world(cfg)

    class Link:
        def __init__(self):
            self.subscribed, self.requested = {}, {}

        def on_message(self, name, cb):
            self.subscribed[name] = cb

        def request_interval(self, name, hz):
            self.requested[name] = hz

    link = Link()
    sources.follow_autopilot(world, link)
    assert set(link.subscribed) == {"LOCAL_POSITION_NED", "ATTITUDE"} and link.requested["LOCAL_POSITION_NED"] > 0
    link.subscribed["LOCAL_POSITION_NED"](_msg("LOCAL_POSITION_NED", x=2.0, y=0.5, z=-1.2, vx=0.3, vy=0.0,
                                               vz=0.0), 5.0)
    link.subscribed["ATTITUDE"](_msg("ATTITUDE", roll=0.0, pitch=-0.05, yaw=0.1), 5.0)
    s = world.state_at(5.1)
    # the local frame starts on the pad: the vehicle centre is LANDED_CENTRE_HEIGHT_M (0.2 m) higher in the world
    assert s.pos_ned == pytest.approx((2.0, 0.5, -1.4)) and s.pitch_rad == -0.05 and s.yaw_rad == 0.1


def _sitl(tmp_path, *args) -> tuple[dict, str]:
    out = tmp_path / "sitl.json"
    proc = subprocess.run([sys.executable, "-m", "companion", "sitl", "--duration", "15", "--quiet", "--check",
                           "--no-log", "--json", str(out), *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads(out.read_text()), proc.stdout


def test_sitl_on_the_yard_pad_ardupilot_arms_and_stops_at_the_brick_wall(tmp_path):
    """The default `companion sitl` (issue 36): the vehicle stands on the pad 12 m before the brick
    wall, its camera 0.2 m up, at 3 lux. The laser and the pad rule take the ground out, and the wall's
    bricks each have their own tone (a tiled wall was aliased to 0.55 m from the pad, and ArduPilot
    refused to arm: docs/simulation.md, "Non-periodic bricks"), so ArduPilot's pre-arm check passes
    as soon as the first message has arrived; it takes off and its avoidance holds it off the wall."""
    summary, stdout = _sitl(tmp_path)
    flight = summary["autopilot"]["flight"]
    print(flight)
    assert flight["armed"] and flight["landed_state"] == 2
    refused = flight["arm_refused"]
    # In real time the first attempt may come before the companion's first message ("PreArm: PRX1:
    # No Data"); the ground ahead is never refused on (the pad rule, with the laser's median and the
    # depth before the fusion's pad-made scale: tests/test_landed.py).
    assert refused["armed_after_s"] is not None and refused["armed_after_s"] <= 4.0
    for text in (refused["first_text"], refused["last_text"]):
        assert text is None or not text.startswith("PreArm: Proximity "), text
    assert not flight["collided"] and flight["min_clearance_m"] > 1.2
    assert flight["pos_ned"][0] > 5.0                                           # it flew toward the wall
    assert summary["autopilot"]["violations"] == []
    assert summary["companion"]["frames"] > 20 and summary["companion"]["errors"] == {}
    assert "flight: armed after" in stdout


def test_sitl_px4_takes_off_from_the_yard_and_stops_at_the_wall(tmp_path):
    """Real daemon, real UDP, rendered stereo at 30 lux: the fake PX4 (no proximity pre-arm check)
    arms on the pad, climbs to 1.5 m and flies at 1 m/s toward the brick wall 12 m ahead; collision
    prevention (CP_DIST 2 m) must hold it off the wall (the stop at the margin itself is judged in
    simulated time, tests/test_sim_scenario.py)."""
    summary, stdout = _sitl(tmp_path, "--autopilot", "px4", "--light", "30")
    flight = summary["autopilot"]["flight"]
    print(flight, summary["autopilot"]["messages"])
    assert flight["armed"] and flight["landed_state"] == 2
    assert flight["pos_ned"][2] == pytest.approx(-1.5, abs=0.1)
    assert not flight["collided"]
    # It flies toward the wall and never closer than the margin allows. How far it gets in 15 s
    # varies with real-time frame timing: PX4 holds wherever a 4 Hz camera leaves the bins ahead
    # unknown (CP_GO_NO_DATA = 0): 9.3 m and 3.0 m were seen in two runs.
    assert 1.0 < flight["pos_ned"][0] < 12.0 - 1.2
    assert flight["min_clearance_m"] > 1.2
    assert summary["autopilot"]["violations"] == []
    assert summary["companion"]["frames"] > 20
    assert summary["companion"]["errors"] == {}
    assert "flight: armed after" in stdout and "no collision" in stdout
