"""The whole daemon over real UDP against the scripted fake autopilot."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from companion.config import load_config
from companion.daemon import Daemon, build
from companion.frame import DepthFrame
from companion.link import MavlinkLink
from companion.pipeline import Pipeline
from sitl.fake_autopilot import FakeAutopilot, constant
from sitl.simple_world import SimpleDepthSource, SimpleRangeSource, SimpleWorld

UINT16_MAX = 65535


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sim_cfg(port: int, **extra):
    over = {"camera.source": "sim", "rangefinder.source": "sim", "enhancer.name": "none",
            "log.enabled": False, "link.url": f"udpout:127.0.0.1:{port}"}
    over.update(extra)
    return load_config(None, over)


class StoppingSource:
    """A camera that delivers ``n`` frames of the simple world, then hangs (no more frames)."""

    name = "stopping"

    def __init__(self, n: int, fps: float = 30.0):
        self.inner = SimpleDepthSource(SimpleWorld(), fps=fps)
        self.n = n
        self.delivered = 0
        self.last_t_s = None

    def open(self):
        self.inner.open()

    def read(self, timeout_s):
        if self.delivered >= self.n:
            time.sleep(timeout_s)
            return None
        f = self.inner.read(timeout_s)
        if f is not None:
            self.delivered += 1
            self.last_t_s = f.t_s
        return f

    def close(self):
        pass


class FaultySource:
    """A camera that raises on every other read and sometimes returns a broken frame."""

    name = "faulty"

    def __init__(self):
        self.inner = SimpleDepthSource(SimpleWorld(), fps=30.0)
        self.calls = 0

    def open(self):
        self.inner.open()

    def read(self, timeout_s):
        self.calls += 1
        if self.calls % 7 == 0:
            raise OSError(5, "USB camera hiccup")
        f = self.inner.read(timeout_s)
        if f is not None and self.calls % 5 == 0:
            return DepthFrame(f.t_s, f.depth_m.astype(np.float64), f.intrinsics, f.mount, f.source, f.seq)
        return f

    def close(self):
        pass


def run_daemon(daemon: Daemon, seconds: float) -> None:
    t = threading.Thread(target=daemon.run, args=(seconds,), daemon=True)
    t.start()
    t.join(seconds + 5)
    assert not t.is_alive()


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_end_to_end_rates_identity_and_contract(flavour):
    port = free_port()
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour=flavour, sysid=7) as fake:
        daemon = build(sim_cfg(port))
        t0 = time.monotonic()
        run_daemon(daemon, 4.0)
        elapsed = time.monotonic() - t0
        obstacles = fake.messages("OBSTACLE_DISTANCE")
        ranges = fake.messages("DISTANCE_SENSOR")
        beats = [m for _, m in fake.messages("HEARTBEAT")]
        violations = fake.violations()
    assert violations == []
    # Identity: sysid learned from the vehicle (7), our component id, MAVLink 2 framing.
    for _, m in obstacles + ranges:
        assert m.get_srcSystem() == 7 and m.get_srcComponent() == 196
    assert beats and all(b.type == 18 and b.autopilot == 8 for b in beats)
    assert beats[-1].system_status == 4  # ACTIVE while depth is fresh
    # Rates measured from the first message to the last (after the sysid was learned).
    span = obstacles[-1][0] - obstacles[0][0]
    assert len(obstacles) / span >= 15.0, (len(obstacles), span)
    rspan = ranges[-1][0] - ranges[0][0]
    assert len(ranges) / rspan >= 20.0
    assert 2 <= len(beats) <= elapsed + 2
    # Layout chosen from the heartbeat: PX4 gets 5-degree elements over 360 degrees.
    last = obstacles[-1][1]
    if flavour == "px4":
        assert last.increment_f == 5.0 and last.angle_offset % 5 == 0
    else:
        assert 0 < last.increment_f < 2.0   # 72 elements over the camera's field of view
    assert last.frame == 12
    # Something in view between 1 and 10 m, never 0, and time_usec moves.
    d = np.array(last.distances)
    seen = d[d <= last.max_distance]
    assert seen.size and 100 <= seen.min() <= 1000 and (d > 0).all()
    stamps = [m.time_usec for _, m in obstacles]
    assert len(set(stamps)) == len(stamps)


def test_camera_stops_then_one_unknown_message_silence_and_critical():
    port = free_port()
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="px4") as fake:
        cfg = sim_cfg(port)
        link = MavlinkLink(cfg.link)
        src = StoppingSource(n=60)
        rng = SimpleRangeSource(SimpleWorld())
        daemon = Daemon(cfg, Pipeline(cfg), link, src, rng)
        run_daemon(daemon, 4.5)
        obstacles = fake.messages("OBSTACLE_DISTANCE")
        beats = [(t, m) for t, m in fake.messages("HEARTBEAT")]
    last_capture_us = int(round(src.last_t_s * 1e6))
    informative = [(t, m) for t, m in obstacles if any(v != UINT16_MAX for v in m.distances)]
    unknown = [(t, m) for t, m in obstacles if all(v == UINT16_MAX for v in m.distances)]
    assert len(unknown) == 1, "exactly one all-unknown message when depth goes stale"
    assert unknown[0][0] >= informative[-1][0]
    assert informative[-1][1].time_usec <= last_capture_us      # nothing stale re-sent as fresh
    # The all-unknown message goes out within the budget (+ one watchdog tick) of the last frame.
    assert unknown[0][1].time_usec - last_capture_us <= (cfg.obstacle.stale_after_s + 0.05) * 1e6
    assert beats[-1][1].system_status == 5                       # CRITICAL: depth is stale
    assert fake.messages("DISTANCE_SENSOR"), "the laser keeps flowing without the camera"


def test_faulty_camera_degrades_but_never_kills_the_daemon():
    port = free_port()
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot") as fake:
        cfg = sim_cfg(port)
        daemon = Daemon(cfg, Pipeline(cfg), MavlinkLink(cfg.link), FaultySource(), None)
        run_daemon(daemon, 3.0)
        n_obstacles = fake.count("OBSTACLE_DISTANCE")
        n_beats = fake.count("HEARTBEAT")
        violations = fake.violations()
    assert daemon.stats.errors["camera"] >= 2          # the hiccups were counted ...
    assert daemon.stats.frames_refused >= 2            # ... the float64 frames refused ...
    assert n_obstacles > 10 and n_beats >= 2           # ... and it kept flying
    assert violations == []
