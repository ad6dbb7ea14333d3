"""``companion replay``: a recorded run re-run through the real pipeline gives the same messages;
differences are reported field by field; reference files, ignored fields, tolerances, --bless."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.config import Config, replace
from companion.errors import ConfigError, LogError
from companion.frame import Attitude, DepthFrame, RangeSample
from companion.recorder import RunRecorder, read_jsonl
from companion.logs.replay import REFERENCE_NAME, check, compare_messages, make_pipeline, parse_tolerance, replay_run
from sitl.simple_world import ZED_640x360, SimpleWorld

INTR = ZED_640x360.scaled(160, 90)
FIXTURE = Path(__file__).parent / "data" / "run-short"


def _cfg(**log) -> Config:
    return replace(Config(), enhancer={"name": "none"}, camera={"source": "sim"},
                   rangefinder={"source": "sim"}, log={"disk_budget_mb": 20.0, **log})


def record_run(base: Path, cfg: Config, n_frames: int = 30, stale_after: int | None = None,
               frame_queue: int = 64, intrinsics=INTR) -> Path:
    """Drive the real pipeline the way the daemon does, recording every call and message.

    ``stale_after``: frames stop after this many, ticks go on, so the watchdog's one
    all-unknown message is part of the run.
    """
    world = SimpleWorld(intrinsics, seed=3)
    pipe = make_pipeline(cfg)
    with RunRecorder.create(base, cfg, ["companion", "test"], mode="test", frame_queue=frame_queue) as rec:
        latest = None
        for i in range(n_frames):
            t = 0.5 + i / 30.0
            for j in range(2):  # the laser runs faster than the camera
                ts = t + j / 60.0 - 0.02
                sample = RangeSample(ts, world.range_cm(ts, 2 * i + j), 5, 4000, source="sim")
                now = ts + 0.001
                boot_ms = int(ts * 1000) + 1
                rec.input_range(sample, now, boot_ms)
                kw = pipe.on_range(sample, now, boot_ms)
                if kw is not None:
                    rec.output("DISTANCE_SENSOR", now, kw)
                latest = sample
            if stale_after is None or i < stale_after:
                frame = DepthFrame(t, world.camera_depth_m(t, i), intrinsics, source="sim", seq=i)
                att = Attitude(t, 0.02 * np.sin(i / 5), 0.05 * np.cos(i / 7))
                now = t + 0.015
                pipe.set_autopilot("ardupilot")     # as the daemon does before every frame
                rec.input_frame(frame, att, latest, now, "ardupilot")
                res = pipe.on_frame(frame, att, latest, now)
                if res.obstacle is not None:
                    rec.output("OBSTACLE_DISTANCE", now, res.obstacle)
            tick = t + 0.02
            rec.input_tick(tick)
            kw = pipe.on_tick(tick)
            if kw is not None:
                rec.output("OBSTACLE_DISTANCE", tick, kw)
    return rec.path


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    return record_run(tmp_path_factory.mktemp("runs"), _cfg(), n_frames=30, stale_after=24)


def _copy(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / run.name
    shutil.copytree(run, dst)
    return dst


def test_replay_reproduces_the_recorded_messages_exactly(recorded):
    result = replay_run(recorded)
    assert result.warnings == [] and result.holes == [] and result.start_frame == 0
    assert result.frames_replayed == 24
    sent = [r for r in read_jsonl(recorded / "pipeline.jsonl")[0] if r["k"] == "out"]
    n_obst = sum(1 for r in sent if r["msg"] == "OBSTACLE_DISTANCE")
    assert len(result.outputs["OBSTACLE_DISTANCE"]) == n_obst > 20
    assert len(result.outputs["DISTANCE_SENSOR"]) == 60
    # The watchdog's all-unknown message is reproduced too.
    assert result.outputs["OBSTACLE_DISTANCE"][-1]["distances"] == [65535] * 72
    assert result.outputs == result.recorded
    against, reports = check(result, set(), {})
    assert against.startswith("the messages recorded") and all(r.ok for r in reports)


def test_cli_replay_records_its_own_run_and_exits_zero(recorded, tmp_path, capsys):
    assert main(["replay", str(recorded), "--log-dir", str(tmp_path / "replays")]) == 0
    out = capsys.readouterr().out
    assert "OBSTACLE_DISTANCE" in out and "identical" in out and "DIFFERENT" not in out
    (replay_dir,) = (tmp_path / "replays").iterdir()
    assert replay_dir.name.endswith("-replay")
    # The replay's own folder can be inspected: its .tlog holds the replayed messages.
    assert main(["inspect", str(replay_dir), "--json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    counts = {m["type"]: m["count"] for m in s["messages"]}
    assert counts == {"OBSTACLE_DISTANCE": len(replay_run(recorded).outputs["OBSTACLE_DISTANCE"]),
                      "DISTANCE_SENSOR": 60}


def test_a_changed_configuration_is_reported_field_by_field(recorded, tmp_path, capsys):
    run = _copy(recorded, tmp_path)
    info = json.loads((run / "run.json").read_text())
    info["config"]["obstacle"]["max_distance_cm"] = 1500
    (run / "run.json").write_text(json.dumps(info))
    assert main(["replay", str(run), "--no-log"]) == 1
    out = capsys.readouterr().out
    assert "OBSTACLE_DISTANCE" in out and "DIFFERENT" in out
    assert "first at #0" in out and "max_distance" in out
    assert "expected 2000, replayed 1500" in out


def test_bless_then_regress_with_ignored_fields_and_tolerance(recorded, tmp_path, capsys):
    run = _copy(recorded, tmp_path)
    assert main(["replay", str(run), "--no-log", "--bless", "--ignore", "time_usec"]) == 0
    ref = json.loads((run / REFERENCE_NAME).read_text())
    assert ref["ignore"] == ["time_usec"] and ref["start_frame"] == 0
    assert len(ref["outputs"]["DISTANCE_SENSOR"]) == 60
    capsys.readouterr()

    # Damage the reference: one sector 3 cm off, every time_usec shifted (an ignored field).
    k = next(i for i, m in enumerate(ref["outputs"]["OBSTACLE_DISTANCE"])
             if any(d < 2000 for d in m["distances"]))
    j = next(j for j, d in enumerate(ref["outputs"]["OBSTACLE_DISTANCE"][k]["distances"]) if d < 2000)
    ref["outputs"]["OBSTACLE_DISTANCE"][k]["distances"][j] += 3
    for m in ref["outputs"]["OBSTACLE_DISTANCE"]:
        m["time_usec"] += 7
    (run / REFERENCE_NAME).write_text(json.dumps(ref))

    assert main(["replay", str(run), "--no-log"]) == 1
    out = capsys.readouterr().out
    assert f"first at #{k}" in out and f"#{k} distances[{j}]" in out and "time_usec" not in out
    assert "against   reference.json" in out
    assert main(["replay", str(run), "--no-log", "--tolerance", "distances=2"]) == 1
    assert main(["replay", str(run), "--no-log", "--tolerance", "distances=3"]) == 0
    capsys.readouterr()
    # Re-blessing is the explicit way back to a clean reference.
    assert main(["replay", str(run), "--no-log", "--bless"]) == 0
    assert main(["replay", str(run), "--no-log"]) == 0


def test_a_rotated_run_replays_from_the_oldest_kept_frame(tmp_path):
    # 1 MB budget, ~60 KB per frame: the first chunks are rotated out.
    run = record_run(tmp_path, _cfg(disk_budget_mb=1.0), n_frames=60)
    info = json.loads((run / "run.json").read_text())
    assert info["stats"]["chunks_removed"] >= 1
    result = replay_run(run)
    assert result.start_frame > 0 and result.frames_skipped == result.start_frame
    assert any("rotated out" in w and "oldest kept frame" in w for w in result.warnings)
    assert result.frames_replayed == 60 - result.start_frame
    # DISTANCE_SENSOR does not depend on frames: still all reproduced.
    assert result.outputs["DISTANCE_SENSOR"] == result.recorded["DISTANCE_SENSOR"]
    assert len(result.outputs["OBSTACLE_DISTANCE"]) == len(result.recorded["OBSTACLE_DISTANCE"])


def test_compare_reports_counts_and_first_difference():
    a = [{"x": 1, "d": [1, 2, 3]}, {"x": 2, "d": [1, 2, 3]}, {"x": 3, "d": [1, 2, 3]}]
    b = [{"x": 1, "d": [1, 2, 3]}, {"x": 2, "d": [1, 9, 3]}]
    rep = compare_messages("K", a, b, set(), {})
    assert not rep.ok and (rep.expected_count, rep.actual_count, rep.compared) == (3, 2, 2)
    assert rep.first_differing == 1 and rep.fields == {"d": 1}
    assert (rep.differences[0].field, rep.differences[0].expected, rep.differences[0].actual) == ("d[1]", 2, 9)
    assert compare_messages("K", a[:2], b, set(), {"d": 7}).ok
    assert compare_messages("K", a[:2], b, {"d"}, {}).ok


def test_bad_inputs_are_clear_errors(tmp_path):
    with pytest.raises(LogError, match="not a run folder"):
        replay_run(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"config": {"obstacle": {"nope": 1}}}))
    with pytest.raises(LogError, match="recorded configuration"):
        replay_run(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"config": {}}))
    with pytest.raises(LogError, match="no pipeline calls"):
        replay_run(tmp_path)
    with pytest.raises(ConfigError, match="--tolerance"):
        parse_tolerance(["distances=lots"])
    assert parse_tolerance(["2", "time_usec=10"]) == {"*": 2.0, "time_usec": 10.0}


def test_checked_in_run_still_gives_its_blessed_messages():
    """The regression test: a short recorded run and its blessed reference (tests/data/run-short).

    A deliberate change of the pipeline's output is re-blessed with
    ``companion replay tests/data/run-short --no-log --bless``.
    """
    result = replay_run(FIXTURE)
    against, reports = check(result, set(), {})
    assert against.startswith(REFERENCE_NAME)
    bad = [r for r in reports if not r.ok]
    assert not bad, "\n".join(f"{r.kind}: {r.differing_messages} differ, first #{r.first_differing}: "
                              f"{r.differences[:3]}" for r in bad)


def test_a_lost_frame_is_one_missing_message_not_a_shifted_run(recorded, tmp_path, capsys):
    import zipfile
    run = _copy(recorded, tmp_path)
    (chunk,) = (run / "frames").glob("chunk-*.npz")
    kept = tmp_path / "kept.npz"
    with zipfile.ZipFile(chunk) as src, zipfile.ZipFile(kept, "w") as dst:
        for item in src.infolist():
            if not item.filename.startswith("5_"):
                dst.writestr(item, src.read(item))
    kept.replace(chunk)
    result = replay_run(run)
    assert result.holes == [5] and any("#5" in w for w in result.warnings)
    frame5 = next(r for r in read_jsonl(run / "pipeline.jsonl")[0] if r["k"] == "frame" and r["n"] == 5)
    lost = next(i for i, m in enumerate(result.recorded["OBSTACLE_DISTANCE"])
                if m["time_usec"] == int(round(frame5["t_s"] * 1e6)))
    _against, (obst, dist) = check(result, set(), {})
    assert obst.missing == [lost] and obst.extra == [] and obst.compared == obst.expected_count - 1
    assert dist.ok
    assert main(["replay", str(run), "--no-log"]) == 1
    assert f"1 expected messages not replayed: #{lost}" in capsys.readouterr().out


def test_messages_are_paired_by_timestamp_when_unique():
    exp = [{"time_usec": t, "v": t} for t in (1, 2, 3, 4)]
    act = [{"time_usec": t, "v": t} for t in (1, 3, 4, 5)]
    rep = compare_messages("OBSTACLE_DISTANCE", exp, act, set(), {})
    assert rep.missing == [1] and rep.extra == [3] and rep.differing_messages == 0 and not rep.ok
    # Ignoring the key falls back to order: then everything after the gap differs.
    rep = compare_messages("OBSTACLE_DISTANCE", exp, act, {"time_usec"}, {})
    assert rep.missing == [] and rep.first_differing == 1 and rep.differing_messages == 3


def test_a_companion_sitl_run_replays_identically(tmp_path):
    """The whole chain: the real daemon, link and fake autopilot record a run; replay matches it.

    A stateful enhancer (temporal) makes any lost or reordered frame visible.
    """
    import subprocess
    import sys
    runs = tmp_path / "runs"
    subprocess.run([sys.executable, "-m", "companion", "sitl", "--duration", "1.5", "--world", "simple", "--quiet", "--enhancer",
                    "temporal", "--set", f'log.dir="{runs}"'], check=True, timeout=120, capture_output=True)
    (run,) = runs.iterdir()
    info = json.loads((run / "run.json").read_text())
    assert info["mode"] == "sitl" and info["stats"]["frames_dropped"] == 0 and info["stats"]["write_errors"] == 0
    result = replay_run(run)
    assert result.frames_replayed > 10 and result.holes == []
    _against, reports = check(result, set(), {})
    assert all(r.ok for r in reports), [(r.kind, r.missing, r.extra, r.differences[:3]) for r in reports]
    assert len(result.outputs["DISTANCE_SENSOR"]) > 20


def test_a_hovering_sitl_run_averages_over_frames_and_replays_identically(tmp_path):
    """Hovering before the screen (the fake's LOCAL_POSITION_NED says 0 m/s): consensus's hover stage runs,
    and the recorded attitudes (with speed and body rate) make replay decide it the same way."""
    import subprocess
    import sys
    runs, out = tmp_path / "runs", tmp_path / "summary.json"
    subprocess.run([sys.executable, "-m", "companion", "sitl", "--duration", "4", "--world", "screen", "--quiet",
                    "--enhancer", "consensus", "--json", str(out), "--set", f'log.dir="{runs}"'],
                   check=True, timeout=180, capture_output=True)
    summary = json.loads(out.read_text())["companion"]
    assert summary["frames"] >= 8 and summary["frames_still"] >= summary["frames"] - 3   # once the velocity is heard
    (run,) = runs.iterdir()
    pipe = [json.loads(line) for line in (run / "pipeline.jsonl").read_text().splitlines()]
    speeds = [r["attitude"]["speed_mps"] for r in pipe if r.get("k") == "frame" and r.get("attitude")]
    assert speeds and max(s for s in speeds if s is not None) < 0.01
    result = replay_run(run)
    _against, reports = check(result, set(), {})
    assert result.frames_replayed == summary["frames"]
    assert all(r.ok for r in reports), [(r.kind, r.missing, r.extra, r.differences[:3]) for r in reports]


def test_a_run_recorded_before_the_sector_guard_replays_without_it(tmp_path):
    """Runs recorded before enhancer.guard existed sent the enhancer's own sectors; replayed, they get the
    same (guard off), while a run that recorded the key keeps what it recorded."""
    from companion.logs.replay import recorded_config
    old = {"config": {"enhancer": {"name": "ours", "device": "auto"}}}
    assert recorded_config(old, tmp_path).enhancer.guard is False
    new = {"config": {"enhancer": {"name": "ours", "guard": True}}}
    assert recorded_config(new, tmp_path).enhancer.guard is True
    assert recorded_config({"config": {}}, tmp_path).enhancer.guard is True    # no enhancer section: defaults
    assert recorded_config(old, tmp_path).enhancer.hover is False               # nor before the hover stage
    assert recorded_config({"config": {"enhancer": {"name": "consensus", "guard": True, "hover": True}}},
                           tmp_path).enhancer.hover is True


def test_a_run_with_the_default_enhancer_replays_the_one_it_ran():
    """'default' is the manifest's choice at the time (none until 2026-12-17, consensus since): a replay
    runs the enhancer the run resolved it to, recorded in run.json's model, not today's default."""
    from companion.logs.replay import recorded_config
    then = {"config": {"enhancer": {"name": "default", "guard": True}}, "model": {"name": "default", "resolved": "none"}}
    assert recorded_config(then, Path(".")).enhancer.name == "none"
    named = {"config": {"enhancer": {"name": "ours"}}, "model": {"name": "ours", "resolved": "ours"}}
    assert recorded_config(named, Path(".")).enhancer.name == "ours"
    unknown = {"config": {"enhancer": {"name": "default"}}}                 # no model record: as configured
    assert recorded_config(unknown, Path(".")).enhancer.name == "default"


def test_a_run_recorded_at_another_commit_says_so(recorded, tmp_path):
    """Replay runs today's code: a run recorded at another commit is replayed, with a warning naming both
    commits (the messages may differ for that reason alone)."""
    from companion.recorder import git_commit
    run = _copy(recorded, tmp_path)
    info = json.loads((run / "run.json").read_text())
    assert info["version"]["git"] == git_commit() is not None     # recorded by this code: no warning
    info["version"]["git"] = "0123456789abcdef0123456789abcdef01234567"
    (run / "run.json").write_text(json.dumps(info))
    result = replay_run(run)
    assert any(w.startswith("recorded with commit 0123456789ab, replayed with " + git_commit()[:12])
               for w in result.warnings)
    assert result.outputs == result.recorded      # the same code underneath: the messages still agree


def test_the_commit_is_found_in_a_submodule_and_a_worktree(tmp_path):
    """A builder who vendors the companion as a git submodule, or checks it out with `git worktree`,
    has a .git *file*; runs still record the commit (replay's "recorded at another commit" relies on it)."""
    from companion.recorder import git_commit
    store = tmp_path / "store"                        # a main repository's .git, with a worktree 'wt'
    (store / "refs" / "heads").mkdir(parents=True)
    (store / "refs" / "heads" / "main").write_text("1" * 40 + "\n")
    (store / "packed-refs").write_text("# pack-refs with: peeled\n" + "2" * 40 + " refs/heads/feature\n")
    wt = store / "worktrees" / "wt"
    wt.mkdir(parents=True)
    (wt / "commondir").write_text("../..\n")
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    (checkout / ".git").write_text(f"gitdir: {wt}\n")
    (wt / "HEAD").write_text("ref: refs/heads/main\n")
    assert git_commit(checkout) == "1" * 40           # a loose branch, in the common folder
    (wt / "HEAD").write_text("ref: refs/heads/feature\n")
    assert git_commit(checkout) == "2" * 40           # a packed one
    sub = tmp_path / "parent" / "companion"           # a submodule: a relative gitdir, its HEAD detached
    (tmp_path / "parent" / ".git" / "modules" / "companion").mkdir(parents=True)
    (tmp_path / "parent" / ".git" / "modules" / "companion" / "HEAD").write_text("3" * 40 + "\n")
    sub.mkdir()
    (sub / ".git").write_text("gitdir: ../.git/modules/companion\n")
    assert git_commit(sub) == "3" * 40
    (sub / ".git").write_text("not a gitdir line\n")
    assert git_commit(sub) is None
    assert git_commit(tmp_path / "nowhere") is None
