"""The staleness watchdog, measured: after the camera stops, nothing claims free space later than
the budget (obstacle.stale_after_s), one all-unknown message follows, then silence.

Pure core in simulated time (exact), then the live daemon over UDP (measured over several
trials; the numbers are printed for docs/reliability.md).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from companion.config import load_config
from companion.daemon import Daemon
from companion.link import MavlinkLink
from companion.pipeline import MAV_STATE_CRITICAL, Pipeline
from sitl.fake_autopilot import FakeAutopilot
from sitl.simple_world import SimpleDepthSource, SimpleRangeSource, SimpleWorld
from tests.test_daemon import free_port, sim_cfg

UINT16_MAX = 65535


def informative(distances):
    return any(v != UINT16_MAX for v in distances)


def test_core_in_simulated_time_claims_nothing_after_the_budget():
    cfg = load_config(None, {"enhancer.name": "none"})
    budget, tick = cfg.obstacle.stale_after_s, 0.02
    worst = 0.0
    for trial, stop_s in enumerate((0.5, 0.77, 1.013, 1.5)):
        clock = {"t": 100.0}
        src = SimpleDepthSource(SimpleWorld(seed=trial), fps=30.0, clock=lambda: clock["t"],
                                sleep=lambda dt: clock.__setitem__("t", clock["t"] + dt))
        src.open()
        core = Pipeline(cfg)
        sent, last_capture = [], None
        while clock["t"] < 100.0 + stop_s + 1.0:
            if clock["t"] < 100.0 + stop_s:
                f = src.read(tick)
                if f is not None:
                    last_capture = f.t_s
                    r = core.on_frame(f, None, None, clock["t"] + 0.005)   # 5 ms of processing
                    if r.obstacle:
                        sent.append((clock["t"] + 0.005, r.obstacle))
            else:
                clock["t"] += tick
            u = core.on_tick(clock["t"])
            if u:
                sent.append((clock["t"], u))
        unknown = [(t, m) for t, m in sent if not informative(m["distances"])]
        assert len(unknown) == 1
        after = [t for t, m in sent if informative(m["distances"]) and t > last_capture]
        assert all(t - last_capture <= budget for t in after)
        delay = unknown[0][0] - last_capture
        assert budget < delay <= budget + tick + 1e-9
        assert core.system_status(clock["t"]) == MAV_STATE_CRITICAL
        worst = max(worst, delay)
    print(f"core: all-unknown {worst * 1e3:.1f} ms after the last capture at worst (budget {budget * 1e3:.0f} ms)")


class PausingCamera:
    """The simple world, pausing for ``pause_s`` every ``period_s`` (no frames, no error)."""

    name = "pausing"

    def __init__(self, warmup_s=1.0, period_s=1.0, pause_s=0.6, trials=5):
        self.inner = SimpleDepthSource(SimpleWorld(), fps=30.0)
        self.warmup_s, self.period_s, self.pause_s, self.trials = warmup_s, period_s, pause_s, trials
        self.t0 = None

    def open(self):
        self.inner.open()
        self.t0 = self.t0 or time.monotonic()

    def paused(self):
        t = time.monotonic() - self.t0 - self.warmup_s
        k = int(t // self.period_s) if t >= 0 else -1
        return 0 <= k < self.trials and t - k * self.period_s < self.pause_s

    def read(self, timeout_s):
        if self.paused():
            time.sleep(0.01)
            return None
        return self.inner.read(timeout_s)

    def close(self):
        pass


def test_live_staleness_worst_case_over_trials():
    port = free_port()
    cam = PausingCamera()
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="px4") as fake:
        cfg = sim_cfg(port)
        daemon = Daemon(cfg, Pipeline(cfg), MavlinkLink(cfg.link), cam, SimpleRangeSource(SimpleWorld()))
        total_s = cam.warmup_s + cam.trials * cam.period_s + 0.3
        t = threading.Thread(target=daemon.run, args=(total_s,), daemon=True)
        t.start()
        t.join(total_s + 5)
        obstacles = fake.messages("OBSTACLE_DISTANCE")
    assert not t.is_alive()
    budget = cfg.obstacle.stale_after_s
    # every informative message arrives within the budget of its own capture
    ages = [tr - m.time_usec * 1e-6 for tr, m in obstacles if informative(m.distances)]
    unknown = [(tr, m) for tr, m in obstacles if not informative(m.distances)]
    t_pause = [cam.t0 + cam.warmup_s + k * cam.period_s for k in range(cam.trials)]
    per_stop = [[x for x in unknown if a <= x[0] < a + cam.pause_s + 0.3] for a in t_pause]
    assert all(len(u) == 1 for u in per_stop)            # one per stop, never repeated
    # (another one outside the stops means the machine stalled a frame past the budget: right too)
    delays = []
    for (tr, m), in per_stop:
        before = [x for x in obstacles if x[0] < tr and informative(x[1].distances)]
        last_capture = before[-1][1].time_usec * 1e-6
        delays.append(tr - last_capture)
        # nothing informative between the stop and the all-unknown message arrives late
        later = [x for x in obstacles if last_capture < x[0] <= tr and informative(x[1].distances)]
        assert all(x[0] - x[1].time_usec * 1e-6 <= budget + 0.1 for x in later)
    print(f"live: informative messages arrive {np.median(ages) * 1e3:.1f} ms (median) / {max(ages) * 1e3:.1f} ms "
          f"(max) after capture; all-unknown after the last capture: "
          f"{', '.join(f'{d * 1e3:.0f}' for d in delays)} ms (worst {max(delays) * 1e3:.0f} ms, budget "
          f"{budget * 1e3:.0f} ms)")
    print(f"live: {len(unknown) - cam.trials} all-unknown messages outside the scripted stops")
    assert max(ages) <= budget + 0.1
    assert max(delays) < 0.5                             # inside both autopilots' 500 ms timeout
