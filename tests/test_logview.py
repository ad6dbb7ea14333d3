"""``companion inspect`` on a .tlog written by pymavlink's own logger, on our run folders, and on
damaged files: clear one-line errors, warnings for a cut-off tail."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.cli import main
from companion.config import Config
from companion.errors import LogError
from companion.logs.plots import write_plots
from companion.logs.summary import format_summary, summarize
from companion.logs.tlog import load, read_tlog
from companion.recorder import RunRecorder

# A ground station's logger: pymavlink's mavutil with setup_logfile, receiving real MAVLink 2
# packets from another pymavlink connection over TCP on 127.0.0.1 (mavutil's UDP class never
# writes its logfile; its serial and TCP classes do). Run in a child process because mavutil
# switches its global dialect on the first MAVLink 2 packet it sees.
GCS_LOGGER = textwrap.dedent("""
    import socket, sys, time
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as m2
    path = sys.argv[1]
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM); s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]; s.close()
    rx = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}")
    rx.setup_logfile(path)
    tx = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}")
    us = m2.MAVLink(None, srcSystem=1, srcComponent=196)
    ap = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    def send(msg, enc):
        tx.write(msg.pack(enc))
        got = rx.recv_match(blocking=True, timeout=5)
        assert got is not None and got.get_type() == msg.get_type(), got
    send(m2.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3), ap)
    send(m2.MAVLink_heartbeat_message(18, 8, 0, 0, 3, 3), us)
    for k in range(40):
        if k == 20:
            time.sleep(0.7)   # the companion goes quiet: a gap the summary must show
            send(m2.MAVLink_heartbeat_message(18, 8, 0, 0, 5, 3), us)
        d = [65535] * 72
        d[:9] = [2001] * 9                      # observed free
        d[9:18] = [100 + k] * 9                 # an obstacle closing in... then receding
        send(m2.MAVLink_obstacle_distance_message(1000 * (k + 1), 4, d, 5, 30, 2000, 5.0, -42.5, 12), us)
        cur = 1 if k % 10 == 0 else 200 + k     # 1 cm = no valid return (below min 5 cm)
        send(m2.MAVLink_distance_sensor_message(10 * (k + 1), 5, 4000, cur, 0, 1, 25, 255), us)
    rx.logfile.close()
""")


@pytest.fixture(scope="module")
def gcs_tlog(tmp_path_factory):
    path = tmp_path_factory.mktemp("gcs") / "flight.tlog"
    subprocess.run([sys.executable, "-c", GCS_LOGGER, str(path)], check=True, timeout=60)
    return path


def test_inspect_a_tlog_from_pymavlinks_own_logger(gcs_tlog):
    log = read_tlog(gcs_tlog)
    assert log.warnings == [] and log.corrupt_bytes == 0
    s = summarize(log)
    msgs = {(m["type"], m["sysid"], m["compid"]): m for m in s["messages"]}
    assert msgs[("OBSTACLE_DISTANCE", 1, 196)]["count"] == 40
    assert msgs[("DISTANCE_SENSOR", 1, 196)]["count"] == 40
    assert msgs[("HEARTBEAT", 1, 196)]["count"] == 2 and msgs[("HEARTBEAT", 1, 1)]["count"] == 1
    assert msgs[("OBSTACLE_DISTANCE", 1, 196)]["rate_hz"] > 0

    sectors = s["obstacle_sectors"]
    assert len(sectors) == 72
    assert sectors[0]["angle_deg"] == -42.5 and sectors[9]["angle_deg"] == 2.5
    assert sectors[0]["free_share"] == 1.0 and sectors[0]["min_cm"] is None
    assert sectors[12]["min_cm"] == 100 and sectors[12]["median_cm"] == 119.5
    assert sectors[12]["unknown_share"] == 0.0 and sectors[40]["unknown_share"] == 1.0
    src = s["obstacle_sources"][0]
    assert src["nearest_cm"] == 100 and src["time_usec_zero"] == 0 and src["time_usec_not_increasing"] == 0

    (ds,) = s["distance_sensors"]
    assert (ds["id"], ds["orientation"], ds["count"]) == (1, 25, 40)
    valid = [200 + k for k in range(40) if k % 10]
    assert (ds["min_cm"], ds["max_cm"], ds["median_cm"]) == (min(valid), max(valid), float(np.median(valid)))
    assert ds["invalid_share"] == 0.1

    gaps = [(g["type"], g["compid"]) for g in s["gaps"]]
    assert ("OBSTACLE_DISTANCE", 196) in gaps and ("DISTANCE_SENSOR", 196) in gaps
    assert all(g["length_s"] >= 0.6 for g in s["gaps"] if not g["to_end"])
    health = [(h["compid"], h["from"], h["to"]) for h in s["health"]]
    assert health == [(196, None, "STANDBY"), (196, "STANDBY", "CRITICAL")]


def test_our_reader_agrees_with_pymavlinks_reader(gcs_tlog):
    code = textwrap.dedent("""
        import sys, collections
        from pymavlink import mavutil
        m = mavutil.mavlink_connection(sys.argv[1])
        c = collections.Counter()
        while (msg := m.recv_match()) is not None:
            c[msg.get_type()] += 1
        print(dict(c))
    """)
    out = subprocess.run([sys.executable, "-c", code, str(gcs_tlog)], capture_output=True, text=True,
                         check=True, timeout=60).stdout
    theirs = eval(out)  # a dict literal printed by the child
    ours = {}
    for t in read_tlog(gcs_tlog).types:
        ours[t] = ours.get(t, 0) + 1
    assert ours == theirs


def test_cli_prints_tables_json_and_plots(gcs_tlog, tmp_path, capsys):
    out_json = tmp_path / "s.json"
    plots = tmp_path / "plots"
    assert main(["inspect", str(gcs_tlog), "--json", str(out_json), "--plots", str(plots)]) == 0
    text = capsys.readouterr().out
    assert "Messages per type and component" in text and "OBSTACLE_DISTANCE" in text
    assert "Gaps longer than 0.5 s" in text and "STANDBY -> CRITICAL" in text
    data = json.loads(out_json.read_text())
    assert {"type", "sysid", "compid", "count", "rate_hz"} <= set(data["messages"][0])
    assert {"type", "sysid", "compid", "start_s", "length_s"} <= set(data["gaps"][0])
    assert {"index", "angle_deg", "min_cm", "median_cm", "unknown_share", "free_share"} <= \
        set(data["obstacle_sectors"][0])
    names = sorted(p.name for p in plots.iterdir())
    assert names == ["message_rates.png", "obstacle_heatmap.png", "obstacle_polar.png", "rangefinder.png"]
    for p in plots.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size < 200_000


def test_polar_moment_can_be_chosen(gcs_tlog, tmp_path):
    log = read_tlog(gcs_tlog)
    a = write_plots(log, tmp_path / "a", at_s=log.duration_s)  # the last message: 139 cm
    b = write_plots(log, tmp_path / "b")  # default: the nearest obstacle, 100 cm at the start
    pa = next(p for p in a if p.name == "obstacle_polar.png").read_bytes()
    pb = next(p for p in b if p.name == "obstacle_polar.png").read_bytes()
    assert pa != pb


def test_truncated_tail_is_summarised_with_a_warning(gcs_tlog, tmp_path):
    data = gcs_tlog.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[:-5])  # the last record (a DISTANCE_SENSOR) loses its CRC
    log = read_tlog(cut)
    assert len(log.types) == len(read_tlog(gcs_tlog).types) - 1
    assert log.truncated_tail_bytes > 0 and any("truncated" in w for w in log.warnings)
    assert "WARNING   truncated" in format_summary(summarize(log))
    with pytest.raises(LogError, match="truncated"):
        read_tlog(cut, strict=True)


def test_corrupt_stretch_is_skipped_and_counted(gcs_tlog, tmp_path):
    data = bytearray(gcs_tlog.read_bytes())
    full = read_tlog(gcs_tlog)
    mid = len(data) // 2
    data[mid:mid + 300] = bytes(np.random.default_rng(3).integers(0, 256, 300, dtype=np.uint8))
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(data))
    log = read_tlog(bad)
    assert 0 < log.corrupt_bytes < 1000 and log.corrupt_regions >= 1
    assert len(full.types) - 5 <= len(log.types) < len(full.types)  # only the damaged records are lost
    assert log.types[-1] == full.types[-1]  # reading went on after the damage
    assert any("corrupt" in w for w in log.warnings)


def test_mostly_garbage_is_an_error_that_says_how_much_was_readable(gcs_tlog, tmp_path):
    data = gcs_tlog.read_bytes()
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(data[:400] + bytes(np.random.default_rng(4).integers(0, 256, 20000, dtype=np.uint8)))
    with pytest.raises(LogError, match=r"corrupt: only \d+ of 20400 bytes"):
        read_tlog(junk)


@pytest.mark.parametrize("content, message", [
    (b"", "is empty"),
    (b"hello, this is a text file\n" * 40, "not a MAVLink telemetry log"),
    (b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8, "not a MAVLink telemetry log"),
])
def test_not_a_log_gives_one_line_and_no_traceback(tmp_path, capsys, content, message):
    path = tmp_path / "x.tlog"
    path.write_bytes(content)
    assert main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert err.startswith("companion inspect: error: ")


def test_missing_path_and_plain_folder_are_clear_errors(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        load(tmp_path / "nope.tlog")
    with pytest.raises(LogError, match="not a run folder"):
        load(tmp_path)


def _pack(msg, enc):
    return msg.pack(enc)


def test_run_folder_adds_events_health_latency_and_heartbeat_losses(tmp_path):
    """A run folder recorded by our recorder: 10 s, the autopilot's heartbeat stops at 6 s."""
    us = mavlink2.MAVLink(None, srcSystem=1, srcComponent=196)
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with RunRecorder.create(tmp_path, Config(), ["companion", "sitl"], mode="sitl", clock=lambda: 100.0) as rec:
        t_wall0 = rec.started_unix_s
        for k in range(200):  # 20 Hz for 10 s
            t = 100.0 + k * 0.05  # companion clock
            wall = t_wall0 + k * 0.05
            d = [65535] * 72
            d[30:40] = [500 - k] * 10
            fields = dict(time_usec=int(round((t - 0.04) * 1e6)), sensor_type=4, distances=d, increment=5,
                          min_distance=30, max_distance=2000, increment_f=5.0, angle_offset=-42.5, frame=12)
            rec.tap("out", _pack(mavlink2.MAVLink_obstacle_distance_message(**fields), us), wall + 0.002)
            rec.output("OBSTACLE_DISTANCE", t, fields)
            if k % 20 == 0:
                rec.tap("out", _pack(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), us), wall)
                if k < 120:
                    rec.tap("in", _pack(mavlink2.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3), ap), wall)
                rec.tap("out", _pack(mavlink2.MAVLink_timesync_message(0, k + 1), us), wall)
                rec.tap("in", _pack(mavlink2.MAVLink_timesync_message(7, k + 1), ap), wall + 0.003)
        rec.event("health", 100.0, system_status=4)
        rec.event("health", 105.0, system_status=5)
        for i in range(5):
            rec.event("timings", 100.0 + i, enhance=2.0 + i, geometry=1.0)
    log, run_dir = load(rec.path)
    s = summarize(log, run_dir)
    assert s["run"]["mode"] == "sitl"
    losses = [(h["compid"], h["to_end"]) for h in s["heartbeat_losses"]]
    assert losses == [(1, True)]
    assert s["latency"]["timesync_rtt"]["count"] == 10
    assert s["latency"]["timesync_rtt"]["median_ms"] == pytest.approx(3.0, abs=0.01)
    assert s["latency"]["capture_to_send"]["median_ms"] == pytest.approx(40.0, abs=0.01)
    assert s["latency"]["capture_to_tlog"]["median_ms"] == pytest.approx(42.0, abs=0.01)
    ev_health = [h for h in s["health"] if h["source"] == "events"]
    assert [h["system_status"] for h in ev_health] == [4, 5]
    assert ev_health[1]["t_s"] - ev_health[0]["t_s"] == pytest.approx(5.0)
    assert s["event_stats"]["timings"]["enhance"]["median"] == 4.0
    assert s["obstacle_sectors"][35]["min_cm"] == 500 - 199
    text = format_summary(s)
    assert "capture -> send" in text and "Event 'timings'" in text and "until end of log" in text


def test_a_crashed_run_folder_is_summarised_with_warnings(tmp_path):
    us = mavlink2.MAVLink(None, srcSystem=1, srcComponent=196)
    with RunRecorder.create(tmp_path, Config(), [], mode="crash") as rec:
        for k in range(10):
            rec.tap("out", _pack(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), us),
                    rec.started_unix_s + k)
        rec.event("health", 100.0, system_status=4)
    # What a power cut leaves: a torn last line, a tlog cut mid-record, no stop time.
    with open(rec.path / "events.jsonl", "a") as f:
        f.write('{"kind": "health", "t_s": 10')
    tlog = rec.path / "mavlink.tlog"
    tlog.write_bytes(tlog.read_bytes()[:-7])
    info = json.loads((rec.path / "run.json").read_text())
    del info["stopped_utc"]
    (rec.path / "run.json").write_text(json.dumps(info))
    log, run_dir = load(rec.path)
    s = summarize(log, run_dir)
    text = " | ".join(s["warnings"])
    assert "truncated" in text and "events.jsonl: 1 unreadable lines" in text and "did not end cleanly" in text
    assert s["messages"][0]["count"] == 9
    assert [h["system_status"] for h in s["health"] if h["source"] == "events"] == [4]
