"""The process: supervised stages, the heartbeat that never stops, sd_notify over a real unix
datagram socket, SIGTERM that stops a real `companion run` / `companion sitl` cleanly with its
log flushed, and the systemd unit in docs/deploy/."""

from __future__ import annotations

import configparser
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from companion.daemon import Daemon, SystemdNotifier
from companion.link import MavlinkLink
from companion.pipeline import Pipeline
from sitl.fake_autopilot import FakeAutopilot
from sitl.simple_world import SimpleDepthSource, SimpleRangeSource, SimpleWorld
from tests.test_daemon import free_port, sim_cfg

ROOT = Path(__file__).resolve().parents[1]


class NotifySocket:
    """What systemd listens on: a unix datagram socket; collects every notification."""

    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.got: list[tuple[float, str]] = []

    def pump(self, timeout_s, until=None):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                self.got.append((time.monotonic(), self.sock.recv(4096).decode()))
            except socket.timeout:
                pass
            if until is not None and until():
                return True
        return until() if until else True

    def messages(self):
        return [m for _, m in self.got]

    def close(self):
        self.sock.close()


class FlakyEnhancer:
    """Raises on every 10th frame: a bug in one stage."""

    def __init__(self):
        self.n = 0

    def enhance(self, frame):
        self.n += 1
        if self.n % 10 == 0:
            raise RuntimeError("enhancer bug")
        return frame

    def reset(self):
        pass


class DyingRange(SimpleRangeSource):
    """A laser whose driver throws after 25 readings (once per open)."""

    def __init__(self):
        super().__init__(SimpleWorld())
        self.opens = self.reads = 0

    def open(self):
        self.opens += 1
        self.reads = 0
        super().open()

    def read(self, timeout_s):
        self.reads += 1
        if self.reads == 25:
            raise OSError(121, "Remote I/O error")
        return super().read(timeout_s)


def test_a_failing_stage_is_restarted_and_never_stops_the_heartbeat(tmp_path):
    port = free_port()
    notify = NotifySocket(str(tmp_path / "notify"))
    rng = DyingRange()
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot") as fake:
        cfg = sim_cfg(port)
        daemon = Daemon(cfg, Pipeline(cfg, enhancer=FlakyEnhancer()), MavlinkLink(cfg.link),
                        SimpleDepthSource(SimpleWorld()), rng, notifier=SystemdNotifier(notify.sock.getsockname()))
        t = threading.Thread(target=daemon.run, args=(3.5,), daemon=True)
        t.start()
        notify.pump(5.0, until=lambda: not t.is_alive())
        t.join(2)
        beats = fake.messages("HEARTBEAT")
        ranges = fake.messages("DISTANCE_SENSOR")
        obstacles = fake.messages("OBSTACLE_DISTANCE")
    notify.close()
    assert not t.is_alive()
    errors = daemon.stats.errors
    assert errors["pipeline"] >= 5 and errors["range"] >= 2 and rng.opens >= 3
    # the heartbeat kept its 1 Hz while stages failed, and each stage came back
    gaps = [b[0] - a[0] for a, b in zip(beats, beats[1:])]
    assert len(beats) >= 3 and max(gaps) < 1.5
    assert len(ranges) > 30 and len(obstacles) > 40
    msgs = notify.messages()
    assert msgs[0] == "READY=1" and msgs[-1] == "STOPPING=1" and "WATCHDOG=1" in msgs


def test_the_systemd_watchdog_is_not_fed_when_a_stage_thread_is_dead(tmp_path):
    notify = NotifySocket(str(tmp_path / "notify"))
    port = free_port()
    cfg = sim_cfg(port)
    daemon = Daemon(cfg, Pipeline(cfg), MavlinkLink(cfg.link), SimpleDepthSource(SimpleWorld()),
                    notifier=SystemdNotifier(notify.sock.getsockname()))
    alive = threading.Thread(target=time.sleep, args=(0.5,))
    alive.start()
    daemon._threads = [alive]
    daemon._watchdog_once()
    dead = threading.Thread(target=lambda: None)
    dead.start()
    dead.join()
    daemon._threads.append(dead)
    daemon._watchdog_once()
    notify.pump(0.2)
    alive.join()
    notify.close()
    assert notify.messages() == ["WATCHDOG=1"]          # fed once, not after the thread died


def test_abstract_notify_socket_address():
    name = f"companion-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(1.0)
    try:
        SystemdNotifier("@" + name).notify("READY=1")
        assert s.recv(100) == b"READY=1"
    finally:
        s.close()
    SystemdNotifier(None).notify("READY=1")              # not under systemd: a no-op
    SystemdNotifier("/nonexistent/notify").notify("READY=1")   # systemd gone: no exception


def run_dirs(log_dir: Path):
    return sorted(p for p in log_dir.iterdir() if p.is_dir())


def start_companion(tmp_path, command, extra_env=None, extra_args=()):
    log_dir = tmp_path / "runs"
    args = [sys.executable, "-m", "companion", command, "--set", 'enhancer.name="none"',
            "--set", f'log.dir="{log_dir}"', "--quiet", "--duration", "60", *extra_args]
    if command == "run":
        args += ["--set", 'camera.source="sim"', "--set", 'rangefinder.source="sim"']
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    return proc, log_dir


def check_run_folder(log_dir: Path):
    from pymavlink import mavutil
    (run,) = run_dirs(log_dir)
    lines = (run / "events.jsonl").read_text().splitlines()
    events = [json.loads(x) for x in lines]
    assert events[0]["kind"] == "start" and events[-1]["kind"] == "stop"
    info = json.loads((run / "run.json").read_text())
    assert "stopped_utc" in info
    mlog = mavutil.mavlink_connection(str(run / "mavlink.tlog"))
    types = {}
    while (m := mlog.recv_match()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
    assert "BAD_DATA" not in types and types.get("OBSTACLE_DISTANCE", 0) > 5 and types.get("HEARTBEAT")
    return run, events, types


def test_sigterm_stops_companion_run_within_a_second_with_the_log_flushed(tmp_path):
    port = free_port()
    notify = NotifySocket(str(tmp_path / "notify"))
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot") as fake:
        proc, log_dir = start_companion(tmp_path, "run", {"NOTIFY_SOCKET": str(tmp_path / "notify")},
                                        ["--mavlink", f"udpout:127.0.0.1:{port}"])
        try:
            ok = notify.pump(20.0, until=lambda: "WATCHDOG=1" in notify.messages()
                             and fake.count("OBSTACLE_DISTANCE") > 20)
            assert ok, proc.stdout.read1().decode() if proc.poll() is not None else "no start"
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(10)
            exit_s = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
        out = proc.stdout.read().decode()
    notify.pump(0.2)
    notify.close()
    print(f"companion run: exit {rc} {exit_s * 1e3:.0f} ms after SIGTERM")
    assert rc == 0, out
    assert "Traceback" not in out and "obstacle_distance_sent" in out
    msgs = notify.messages()
    assert msgs[0] == "READY=1" and msgs[-1] == "STOPPING=1"
    check_run_folder(log_dir)
    assert exit_s < 1.0


def test_sigterm_stops_companion_sitl_cleanly(tmp_path):
    proc, log_dir = start_companion(tmp_path, "sitl")
    try:
        end = time.monotonic() + 20
        tlog = None
        while time.monotonic() < end:
            dirs = run_dirs(log_dir) if log_dir.exists() else []
            tlog = dirs[0] / "mavlink.tlog" if dirs else None
            if tlog is not None and tlog.exists() and tlog.stat().st_size > 20_000:
                break                                       # flushed once a second: it is running
            time.sleep(0.1)
        assert proc.poll() is None, proc.stdout.read().decode()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
        exit_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    out = proc.stdout.read().decode()
    print(f"companion sitl: exit {rc} {exit_s * 1e3:.0f} ms after SIGTERM")
    assert rc == 0 and "Traceback" not in out, out
    check_run_folder(log_dir)
    assert exit_s < 1.0


def test_the_systemd_unit_runs_unprivileged_with_restart_and_watchdog():
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(ROOT / "docs" / "deploy" / "companion.service")
    svc = unit["Service"]
    assert svc["Type"] == "notify"                      # READY=1 from the daemon
    assert svc["User"] not in ("root", "0") and svc.get("Group") not in (None, "root")
    assert svc["Restart"] in ("always", "on-failure") and float(svc["RestartSec"]) > 0
    assert float(svc["WatchdogSec"]) >= 2               # fed every watchdog tick while all stages live
    assert float(svc["TimeoutStopSec"]) >= 1            # SIGTERM stops it within 1 s
    assert svc["KillSignal"] == "SIGTERM" and svc["NoNewPrivileges"] == "yes"
    assert " run " in svc["ExecStart"] and "--config" in svc["ExecStart"]
    assert (ROOT / "docs" / "deploy.md").exists()
