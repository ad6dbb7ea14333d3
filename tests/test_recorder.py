"""The run recorder: folder layout, a .tlog pymavlink reads, exact frames, durability, the disk budget."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.config import Config, replace
from companion.errors import LogError
from companion.frame import Attitude, DepthFrame, Intrinsics, RangeSample
from companion.recorder import (MB, NullRecorder, RunRecorder, load_frame_arrays, read_jsonl, read_run_info,
                                rebuild_frame, split_packets)

INTR = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
T_WALL = 1_765_000_000.0


def _depth(rng, h=48, w=64) -> np.ndarray:
    d = (rng.random((h, w), dtype=np.float32) * 12.0 + 0.3).astype(np.float32)
    d[0, :5] = [np.nan, np.inf, -np.inf, 0.0, -0.0]
    return d


def _packets():
    us = mavlink2.MAVLink(None, srcSystem=1, srcComponent=196)
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    dist = [65535] * 72
    dist[:18] = [2001] * 9 + [150] * 9
    return [
        ("out", mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(us)),
        ("in", mavlink2.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3).pack(ap)),
        ("out", mavlink2.MAVLink_obstacle_distance_message(1_000_000, 4, dist, 5, 30, 2000, 5.0, -42.5, 12).pack(us)),
        ("out", mavlink2.MAVLink_distance_sensor_message(1234, 5, 4000, 321, 0, 1, 25, 255).pack(us)),
        ("in", mavlink2.MAVLink_attitude_message(1000, 0.1, -0.05, 1.0, 0, 0, 0).pack(ap)),
    ]


def test_run_folder_round_trip(tmp_path):
    cfg = replace(Config(), log={"disk_budget_mb": 50.0})
    rng = np.random.default_rng(1)
    depths = [_depth(rng) for _ in range(6)]
    grey = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    with RunRecorder.create(tmp_path, cfg, ["companion", "sitl", "--duration", "1"], mode="sitl",
                            frame_queue=16) as rec:
        assert rec.path.parent == tmp_path and rec.path.name.endswith("-sitl")
        for k, (direction, pkt) in enumerate(_packets()):
            rec.tap(direction, pkt, T_WALL + 0.01 * k)
        for i, d in enumerate(depths):
            frame = DepthFrame(0.1 * i, d, INTR, seq=i, source="test", left_grey=grey if i == 0 else None)
            att = Attitude(0.1 * i, 0.01 * i, -0.02, 0.5, rate_rad_s=0.01, speed_mps=None if i % 2 else 0.1)
            rng_sample = RangeSample(0.1 * i - 0.01, 150 + i, 5, 4000)
            rec.input_frame(frame, att, rng_sample, now_s=0.1 * i + 0.02, autopilot="ardupilot")
            rec.input_range(rng_sample, now_s=0.1 * i + 0.021, time_boot_ms=100 * i + 1)
            rec.output("OBSTACLE_DISTANCE", 0.1 * i + 0.03, {"time_usec": int(i * 1e5), "distances":
                                                               np.full(72, 65535, np.uint16)})
        rec.input_tick(0.75)
        rec.event("health", 0.5, system_status=4)
        rec.event("timings", 0.5, enhance_ms=1.25)
    path = rec.path

    info = read_run_info(path)
    assert info["mode"] == "sitl" and info["argv"][1] == "sitl"
    assert info["config"]["log"]["disk_budget_mb"] == 50.0
    assert info["version"]["companion"] and info["stopped_utc"]
    assert info["stats"]["frames_stored"] == 6 and info["stats"]["tlog_packets"] == 5

    # The .tlog is read back by pymavlink's own log reader, with our timestamps.
    mlog = mavutil.mavlink_connection(str(path / "mavlink.tlog"))
    got = []
    while (m := mlog.recv_match()) is not None:
        got.append((m.get_type(), m.get_srcComponent(), round(m._timestamp - T_WALL, 3)))
    assert got == [("HEARTBEAT", 196, 0.0), ("HEARTBEAT", 1, 0.01), ("OBSTACLE_DISTANCE", 196, 0.02),
                   ("DISTANCE_SENSOR", 196, 0.03), ("ATTITUDE", 1, 0.04)]

    events, bad = read_jsonl(path / "events.jsonl")
    assert bad == 0
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "stop" and "health" in kinds
    assert next(e for e in events if e["kind"] == "timings")["enhance_ms"] == 1.25

    pipe, bad = read_jsonl(path / "pipeline.jsonl")
    assert bad == 0
    assert [r["k"] for r in pipe[:3]] == ["frame", "range", "out"] and pipe[-1] == {"k": "tick", "now_s": 0.75}
    frames = [r for r in pipe if r["k"] == "frame"]
    assert [r["n"] for r in frames] == list(range(6)) and all(r["stored"] for r in frames)
    assert frames[3]["attitude"] == {"t_s": 0.30000000000000004, "roll_rad": 0.03, "pitch_rad": -0.02,
                                     "yaw_rad": 0.5, "rate_rad_s": 0.01, "speed_mps": None}
    assert frames[2]["attitude"]["speed_mps"] == 0.1       # what decides enhancer.hover, for replay
    assert frames[2]["range"]["range_cm"] == 152 and frames[2]["autopilot"] == "ardupilot"
    outs = [r for r in pipe if r["k"] == "out"]
    assert outs[0]["fields"]["distances"] == [65535] * 72

    # Frames come back bit for bit, NaN and infinities included.
    arrays = {}
    for chunk in sorted((path / "frames").glob("chunk-*.npz")):
        arrays.update(load_frame_arrays(chunk))
    assert sorted(arrays) == list(range(6))
    for i, d in enumerate(depths):
        back = arrays[i]["depth_m"]
        assert back.dtype == np.float32 and back.shape == d.shape
        assert np.array_equal(back.view(np.uint32), d.view(np.uint32))
    assert np.array_equal(arrays[0]["left_grey"], grey) and "left_grey" not in arrays[1]
    # The camera's intrinsics and mount are written with the first frame and on change only.
    assert "intrinsics" in frames[0] and "intrinsics" not in frames[4]
    frame = rebuild_frame(frames[4], arrays[4], {"intrinsics": frames[0]["intrinsics"],
                                                 "mount": frames[0]["mount"]})
    assert frame.intrinsics == INTR and frame.t_s == 0.4 and frame.seq == 4 and frame.source == "test"


def test_tap_splits_concatenated_packets_and_counts_garbage(tmp_path):
    pkts = [p for _d, p in _packets()]
    got, bad = split_packets(b"\x00\x01" + pkts[0] + pkts[2] + b"xyz")
    assert got == [pkts[0], pkts[2]] and bad == 5
    with RunRecorder.create(tmp_path, Config(), ["companion", "run"]) as rec:
        rec.tap("out", pkts[0] + pkts[3], T_WALL)
    assert rec.path.name.endswith("-run")
    mlog = mavutil.mavlink_connection(str(rec.path / "mavlink.tlog"))
    types = []
    while (m := mlog.recv_match()) is not None:
        types.append(m.get_type())
    assert types == ["HEARTBEAT", "DISTANCE_SENSOR"]


def test_run_folders_in_the_same_second_do_not_collide(tmp_path):
    a = RunRecorder.create(tmp_path, Config(), [], mode="x")
    b = RunRecorder.create(tmp_path, Config(), [], mode="x")
    a.close()
    b.close()
    assert a.path != b.path and a.path.exists() and b.path.exists()


def test_events_reach_the_disk_without_close(tmp_path):
    """A crash loses at most about a second: records are flushed while the run goes on."""
    rec = RunRecorder.create(tmp_path, Config(), [], mode="crash")
    rec.event("health", 1.0, system_status=5)
    rec.tap("out", _packets()[0][1], T_WALL)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        text = (rec.path / "events.jsonl").read_text()
        if '"system_status":5' in text and (rec.path / "mavlink.tlog").stat().st_size > 0:
            break
        time.sleep(0.1)
    assert '"system_status":5' in (rec.path / "events.jsonl").read_text()
    assert (rec.path / "mavlink.tlog").stat().st_size == 8 + len(_packets()[0][1])
    assert read_run_info(rec.path).get("stopped_utc") is None  # not closed yet: looks like a crash
    rec.close()


def test_disk_budget_holds_and_the_oldest_chunks_go(tmp_path):
    budget_mb = 1.0
    cfg = replace(Config(), log={"disk_budget_mb": budget_mb, "depth_every_n": 10})
    rng = np.random.default_rng(2)
    n_frames = 120  # ~16 KB of incompressible depth each: about twice the budget
    with RunRecorder.create(tmp_path, cfg, [], mode="budget", frame_queue=n_frames) as rec:
        for i in range(n_frames):
            rec.input_frame(DepthFrame(0.01 * i, rng.random((64, 64), dtype=np.float32), INTR.scaled(64, 64),
                                       seq=i), now_s=0.01 * i)
    frames_dir = rec.path / "frames"
    total = sum(p.stat().st_size for p in frames_dir.iterdir())
    assert total <= budget_mb * MB
    assert rec.stats["frames_stored"] + rec.stats["frames_dropped"] == n_frames
    assert rec.stats["frames_stored"] * 64 * 64 * 4 > budget_mb * MB  # more was written than kept
    assert rec.stats["chunks_removed"] >= 1
    chunks = sorted(frames_dir.glob("chunk-*.npz"))
    assert chunks and chunks[0].name != "chunk-000000.npz"  # the oldest went first
    kept = {}
    for c in chunks:
        kept.update(load_frame_arrays(c))
    stored = [r["n"] for r in read_jsonl(rec.path / "pipeline.jsonl")[0] if r["stored"]]
    assert max(kept) == max(stored)  # the newest frame survives
    assert min(kept) > 0
    assert sorted(kept) == [n for n in stored if n >= min(kept)]  # contiguous from the oldest kept
    previews = sorted(frames_dir.glob("preview-*.png"))
    assert previews and all(int(p.stem.split("-")[1]) % 10 == 0 for p in previews)


def test_broken_chunk_and_missing_run_json_are_log_errors(tmp_path):
    bad = tmp_path / "chunk-000000.npz"
    bad.write_bytes(b"PK\x03\x04 cut short by a power loss")
    with pytest.raises(LogError, match="chunk-000000.npz"):
        load_frame_arrays(bad)
    with pytest.raises(LogError, match="not a run folder"):
        read_run_info(tmp_path)
    (tmp_path / "run.json").write_text("{not json")
    with pytest.raises(LogError, match="run.json"):
        read_run_info(tmp_path)


def test_null_recorder_accepts_every_call():
    r = NullRecorder()
    r.tap("out", b"\xfd", 0.0)
    r.event("x", 0.0, a=1)
    r.input_frame(DepthFrame(0.0, np.zeros((2, 2), np.float32), INTR.scaled(2, 2)))
    r.input_range(RangeSample(0.0, None, 5, 4000), 0.0, 1)
    r.input_tick(0.0)
    r.input_attitude(Attitude(0.0, 0.0, 0.0))
    r.output("DISTANCE_SENSOR", 0.0, {})
    r.close()
    assert r.path is None


def test_run_json_is_valid_json_with_the_whole_config(tmp_path):
    cfg = replace(Config(), obstacle={"layout": "px4"})
    with RunRecorder.create(tmp_path, cfg, ["companion", "run"]) as rec:
        pass
    data = json.loads((rec.path / "run.json").read_text())
    assert data["config"]["obstacle"]["layout"] == "px4"
    assert set(data["config"]) == {"link", "camera", "rangefinder", "enhancer", "fusion", "obstacle", "log"}


def test_frames_stored_raw_when_behind_read_back_the_same(tmp_path):
    from companion.recorder.frames import FrameStore as _FrameStore
    stats = {k: 0 for k in ("frames_stored", "frames_stored_raw", "frames_over_budget", "frame_files_removed",
                            "chunks_removed")}
    store = _FrameStore(tmp_path, 10 * MB, 0, stats)
    rng = np.random.default_rng(5)
    a, b = _depth(rng), _depth(rng)
    store.add(0, {"depth_m": a}, 0.0, compress=True)
    store.add(1, {"depth_m": b, "confidence": b / 20}, 0.1, compress=False)
    store.close_chunk()
    back = load_frame_arrays(tmp_path / "chunk-000000.npz")
    assert np.array_equal(back[0]["depth_m"].view(np.uint32), a.view(np.uint32))
    assert np.array_equal(back[1]["depth_m"].view(np.uint32), b.view(np.uint32))
    assert np.array_equal(back[1]["confidence"].view(np.uint32), (b / 20).view(np.uint32))
    assert stats["frames_stored"] == 2 and stats["frames_stored_raw"] == 1


def test_a_new_camera_geometry_is_recorded_when_it_changes(tmp_path):
    other = INTR.scaled(32, 24)
    with RunRecorder.create(tmp_path, Config(), [], mode="cam") as rec:
        for i, intr in enumerate((INTR, INTR, other, other)):
            rec.input_frame(DepthFrame(0.1 * i, np.zeros((intr.height, intr.width), np.float32), intr), now_s=0.1 * i)
    frames = [r for r in read_jsonl(rec.path / "pipeline.jsonl")[0] if r["k"] == "frame"]
    assert ["intrinsics" in r for r in frames] == [True, False, True, False]
    assert frames[2]["intrinsics"]["width"] == 32
