"""Camera faults: errors, hangs, frames of the wrong shape or dtype, all-NaN / all-inf frames,
timestamps that repeat, jump back or lie in the future.

The frame is refused, health degrades (the heartbeat's system_status), the source is reopened
with backoff, and the autopilot is never told "clear" from bad data: the assertions are on what
the fake autopilot received.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from companion.config import load_config
from companion.daemon import Daemon
from companion.frame import DepthFrame
from companion.link import MavlinkLink
from companion.pipeline import Pipeline
from sitl.fake_autopilot import FakeAutopilot
from sitl.simple_world import SimpleDepthSource, SimpleRangeSource, SimpleWorld
from tests.test_daemon import free_port, sim_cfg

UINT16_MAX = 65535
CRITICAL, ACTIVE = 5, 4

# (phase, seconds): every bad phase is longer than the staleness budget plus a heartbeat period
SCRIPT = [("good", 1.0), ("nan", 0.6), ("good", 0.5), ("inf", 0.6), ("good", 0.5), ("shape", 0.6),
          ("good", 0.5), ("stamps", 0.6), ("good", 0.5), ("raise", 0.8), ("good", 0.6), ("hang", 1.6),
          ("good", 0.8)]


class ScriptedCamera:
    """The simple world, broken on a schedule (phases from the first open, across reopens)."""

    name = "scripted"

    def __init__(self):
        self.inner = SimpleDepthSource(SimpleWorld(), fps=30.0)
        self.t0 = None
        self.opens = 0
        self.bad_stamps_us: set[int] = set()   # capture times of bad frames delivered
        self.delivered: dict[str, int] = {}
        self._last_good = None

    def phase(self):
        t = time.monotonic() - self.t0
        start = 0.0
        for name, dur in SCRIPT:
            if t < start + dur:
                return name, start
            start += dur
        return "good", start

    def open(self):
        self.opens += 1
        if self.t0 is None:
            self.t0 = time.monotonic()
        self.inner.open()

    def read(self, timeout_s):
        name, _ = self.phase()
        if name == "raise":
            raise OSError(5, "camera USB error")
        if name == "hang":
            time.sleep(timeout_s)
            return None
        f = self.inner.read(timeout_s)
        if f is None:
            return None
        self.delivered[name] = self.delivered.get(name, 0) + 1
        if name == "good":
            self._last_good = f
            return f
        bad = self._corrupt(name, f)
        if not (name == "stamps" and bad.t_s == self._last_good.t_s):   # a repeat was sent once, rightly
            self.bad_stamps_us.add(int(round(bad.t_s * 1e6)))
        return bad

    def _corrupt(self, name, f):
        n = self.delivered[name]
        d = f.depth_m
        if name == "nan":
            depth = np.full_like(d, np.nan)
        elif name == "inf":
            depth = np.full_like(d, np.inf)             # ZED "farther than I see", everywhere
        elif name == "shape":
            depth = [d.T.copy(), d[::2, ::2].copy(), d.astype(np.float64), np.where(d > 0, -np.inf, np.nan)
                     .astype(np.float32)][n % 4]
        else:                                            # stamps: repeated, backwards, future
            t = [self._last_good.t_s, self._last_good.t_s - 5.0, f.t_s + 100.0][n % 3]
            return DepthFrame(t, d, f.intrinsics, f.mount, f.source, f.seq)
        return DepthFrame(f.t_s, depth, f.intrinsics, f.mount, f.source, f.seq)

    def close(self):
        pass


def windows(kind, margin_s):
    """Absolute (from t0) windows of each phase named ``kind``, trimmed by the budget and a margin."""
    out, start = [], 0.0
    for name, dur in SCRIPT:
        if name == kind:
            out.append((start + margin_s, start + dur))
        start += dur
    return out


def test_bad_frames_are_refused_health_degrades_and_nothing_is_claimed_clear():
    port = free_port()
    cfg = sim_cfg(port)
    cam = ScriptedCamera()
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot") as fake:
        daemon = Daemon(cfg, Pipeline(cfg), MavlinkLink(cfg.link), cam, SimpleRangeSource(SimpleWorld()))
        total_s = sum(d for _, d in SCRIPT) + 0.3
        t = threading.Thread(target=daemon.run, args=(total_s,), daemon=True)
        t.start()
        carried = []            # what our heartbeat carries, sampled at 50 Hz (it goes out at 1 Hz)
        while t.is_alive():
            carried.append((time.monotonic(), daemon.link.status().system_status))
            time.sleep(0.02)
        t.join(total_s + 5)
        obstacles = fake.messages("OBSTACLE_DISTANCE")
        beats = fake.messages("HEARTBEAT")
        ranges = fake.messages("DISTANCE_SENSOR")
        violations = fake.violations()
    assert not t.is_alive()
    t0 = cam.t0
    print(f"delivered {cam.delivered}, refused {daemon.stats.frames_refused}, opens {cam.opens}, "
          f"errors {dict(daemon.stats.errors)}")
    # 1. nothing computed from a bad frame ever reached the autopilot
    sent_stamps = {m.time_usec for _, m in obstacles}
    assert not sent_stamps & cam.bad_stamps_us
    bad_delivered = sum(n for k, n in cam.delivered.items() if k != "good")
    assert daemon.stats.frames_refused >= bad_delivered - 2     # (two stamps frames may equal a good one)
    # 2. inside every bad phase (once the budget is over): no informative message, no "free"
    budget = cfg.obstacle.stale_after_s
    for kind in ("nan", "inf", "shape", "stamps", "raise", "hang"):
        for a, b in windows(kind, budget + 0.2):
            inside = [m for tr, m in obstacles if a <= tr - t0 < b]
            assert all(all(v == UINT16_MAX for v in m.distances) for m in inside), kind
            assert len(inside) <= 1, kind                       # the one all-unknown message at most
            # 3. health degrades: the heartbeat carries CRITICAL while the camera is bad
            statuses = [st for tr, st in carried if a <= tr - t0 < b]
            assert statuses and set(statuses) == {CRITICAL}, (kind, statuses)
    hang = windows("hang", budget + 0.2)[0]
    assert CRITICAL in [m.system_status for tr, m in beats if hang[0] <= tr - t0 < hang[1]]
    assert beats[-1][1].system_status == ACTIVE and carried[-1][1] == ACTIVE   # and recovers
    # 4. the source was reopened after the errors and after the hang, with backoff
    assert daemon.stats.errors["camera"] >= 2
    assert 3 <= cam.opens <= 12, cam.opens
    # 5. everything else kept going, and fresh frames flow again at the end
    assert len(ranges) > 10 * (total_s - 1)                     # the laser never waited (50 Hz)
    last_good_start = windows("good", 0)[-1][0]
    assert len([1 for tr, _ in obstacles if tr - t0 >= last_good_start + 0.2]) >= 5
    assert daemon.stats.errors.get("pipeline", 0) == 0
    assert violations == [], violations[:5]


@pytest.fixture
def core():
    return Pipeline(load_config(None, {"enhancer.name": "none"}))


def frame_at(t_s, depth):
    src = SimpleDepthSource(SimpleWorld(), fps=30.0, clock=lambda: t_s)
    src.open()
    f = src.read(0.1)
    return DepthFrame(t_s, depth if depth is not None else f.depth_m, f.intrinsics, f.mount, "test", 0)


@pytest.mark.parametrize("fill", [np.nan, np.inf, -np.inf])
def test_a_frame_without_finite_depth_is_refused(core, fill):
    good = frame_at(10.0, None)
    assert core.on_frame(good, None, None, 10.01).obstacle is not None
    bad = frame_at(10.05, np.full_like(good.depth_m, fill))
    result = core.on_frame(bad, None, None, 10.06)
    assert result.refused and "finite" in result.refused and result.obstacle is None


def test_mostly_sky_with_some_ground_is_a_real_frame(core):
    """+inf is "farther than the camera sees": real above the horizon, so it is allowed with
    something finite in the frame; only a frame with nothing finite is a failure signature."""
    good = frame_at(10.0, None)
    d = good.depth_m.copy()
    d[: d.shape[0] * 3 // 4] = np.inf
    result = core.on_frame(frame_at(10.0, d), None, None, 10.01)
    assert result.refused is None and result.obstacle is not None


def test_a_future_stamp_is_refused_and_does_not_block_later_frames(core):
    assert core.on_frame(frame_at(10.0, None), None, None, 10.01).obstacle is not None
    future = core.on_frame(frame_at(110.0, None), None, None, 10.04)
    assert future.refused and "future" in future.refused
    assert not core.depth_fresh(10.5)           # the lie did not keep the depth "fresh"
    assert core.on_frame(frame_at(10.07, None), None, None, 10.08).obstacle is not None
