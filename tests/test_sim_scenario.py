"""Closed loop in simulated time: low-light stereo -> companion core -> MAVLink bytes -> autopilot model.

Small images (320x180) and short flights keep this fast; the physics and the protocol are the same
as at 640x360.
"""

import pytest

from companion.errors import ConfigError
from sitl.scenarios import SCENARIO_NAMES, run_scenario

FAST = {"resolution": "320x180", "start_distance_m": 6.0, "duration_s": 5.0}


def test_approach_wall_stops_before_the_wall_ardupilot():
    out = run_scenario("approach-wall", light_lux=30.0, enhancer="none", autopilot="ardupilot", seed=0, **FAST)
    for key in ("scenario", "light_lux", "enhancer", "min_clearance_m", "collided", "violations"):
        assert key in out
    assert not out["collided"]
    assert out["violations"] == []
    # Flying at 2 m/s from 6 m, it would hit the wall after 3 s; it must stop short of it, and not
    # absurdly early (the margin is 2 m, measured to the camera's view of the wall).
    assert 1.5 < out["min_clearance_m"] < 4.5
    assert out["final_speed_mps"] < 0.5
    assert out["messages_sent"]["OBSTACLE_DISTANCE"] >= 60 and out["messages_sent"]["HEARTBEAT"] >= 5


def test_blind_camera_outcome_depends_on_the_autopilot():
    # In total darkness SGBM finds nothing: every sector is 'unknown'. ArduPilot does not avoid
    # without obstacles and flies into the wall; PX4 (CP_GO_NO_DATA = 0) refuses to move.
    ap = run_scenario("approach-wall", light_lux=0.0, autopilot="ardupilot", seed=1, **FAST)
    assert ap["collided"] and ap["mean_valid_depth_fraction"] < 0.01
    px4 = run_scenario("approach-wall", light_lux=0.0, autopilot="px4", seed=1,
                       **{**FAST, "duration_s": 2.0})
    assert not px4["collided"] and px4["distance_travelled_m"] < 0.05
    assert px4["violations"] == []


def test_camera_and_laser_dropout_mid_flight():
    # Camera out 1.0-1.8 s, laser out 2.5-4.0 s: the core must announce the stale depth once
    # (all unknown), never resend stale data as fresh, and the flight still ends short of the wall.
    out = run_scenario("dropout", light_lux=30.0, seed=2, resolution="320x180", start_distance_m=9.0,
                       duration_s=6.0)
    assert out["messages_sent"].get("OBSTACLE_DISTANCE_all_unknown", 0) >= 1
    assert out["violations"] == [] and not out["collided"]
    assert out["min_target_clearance_m"] > 1.5
    # 15 Hz over the whole run (pad, take-off and the 6 s flight) minus the 0.8 s outage.
    assert out["arm_refused"]["armed_after_s"] == pytest.approx(1.0) and out["flight_time_s"] == pytest.approx(6.0)
    assert abs(out["frames"] - 15 * (out["sim_time_s"] - 0.8)) <= 2


def test_unknown_scenario_and_bad_light_are_refused():
    assert set(SCENARIO_NAMES) == {"approach-wall", "corridor", "screen", "dropout"}
    with pytest.raises(ConfigError, match="scenario"):
        run_scenario("loop-the-loop")
    with pytest.raises(ConfigError, match="light"):
        run_scenario("approach-wall", light_lux=-1.0)


def test_scenario_is_deterministic_for_a_seed():
    kw = dict(light_lux=10.0, seed=5, resolution="160x90", start_distance_m=5.0, duration_s=1.5)
    a, b = run_scenario("approach-wall", **kw), run_scenario("approach-wall", **kw)
    for d in (a, b):
        d.pop("wall_time_s")
    assert a == b


def test_a_recorded_scenario_inspects_and_replays_identically(tmp_path):
    """`companion sitl --scenario` writes a run folder on the simulated clock like any other run."""
    import json
    from companion import cli
    from companion.logs.summary import summarize
    from companion.logs.tlog import load
    from companion.logs.replay import check, replay_run
    runs = tmp_path / "runs"
    rc = cli.main(["sitl", "--scenario", "dropout", "--duration", "2.5", "--light", "30",
                   "--set", f'log.dir="{runs}"', "--set", 'camera.resolution="640x360"'])
    assert rc == 0
    (run,) = runs.iterdir()
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    outcome = next(e for e in events if e["kind"] == "scenario_outcome")
    assert outcome["scenario"] == "dropout" and outcome["collided"] is False
    s = summarize(*load(run))
    counts = {m["type"]: m["count"] for m in s["messages"]}
    assert counts["OBSTACLE_DISTANCE"] > 20 and counts["DISTANCE_SENSOR"] > 100 and counts["HEARTBEAT"] >= 2
    od = next(m for m in s["messages"] if m["type"] == "OBSTACLE_DISTANCE")
    # 15 Hz on the simulated clock (the wall clock runs 3-5x slower). ArduPilot's pre-arm check passes
    # at the first attempt on the yard's pad (its wall's bricks no longer repeat: docs/simulation.md,
    # "Non-periodic bricks"); the 2.5 s count from the take-off, so the run is longer than that.
    assert outcome["arm_refused"]["armed_after_s"] == 1.0 and outcome["arm_refused"]["count"] == 0
    assert abs(od["rate_hz"] - outcome["frames"] / outcome["sim_time_s"]) < 2.0
    assert outcome["frames"] <= 15 * outcome["sim_time_s"] + 1
    result = replay_run(run)
    assert result.frames_replayed == outcome["frames"] and result.holes == []
    _against, reports = check(result, set(), {})
    assert all(r.ok for r in reports), [(r.kind, r.missing, r.extra, r.differences[:3]) for r in reports]


def test_sitl_param_sets_the_fake_autopilots_parameters_and_a_bad_one_is_named(tmp_path):
    """`companion sitl --param NAME=VALUE`: the autopilot's own parameter names, over the scenario's;
    a name the model does not know, or a malformed pair, is one line naming it, not a traceback."""
    import json
    import subprocess
    import sys
    out = tmp_path / "o.json"
    base = [sys.executable, "-m", "companion", "sitl", "--scenario", "approach-wall", "--duration", "0.1",
            "--no-log", "--json", str(out)]
    ok = subprocess.run(base + ["--param", "PRX_FILT=1", "--param", "avoid_backup_spd=0"], capture_output=True,
                        text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    params = json.loads(out.read_text())["autopilot_params"]
    assert params["PRX_FILT"] == 1.0 and params["AVOID_BACKUP_SPD"] == 0.0 and params["AVOID_MARGIN"] == 2.0
    for bad, named in ((["--param", "PRX_FLIT=1"], "PRX_FLIT"), (["--param", "PRX_FILT"], "'PRX_FILT'")):
        proc = subprocess.run(base + bad, capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0 and named in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
