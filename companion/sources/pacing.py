"""Pacing for sources that are not paced by hardware (files, videos, simulators)."""

from __future__ import annotations

import time


class Pacer:
    """Spaces deliveries ``1 / rate_hz`` apart on ``clock``, without bursting to catch up.

    ``wait(timeout_s)`` sleeps until the next delivery is due and says whether it is (False:
    not within the timeout, having slept the timeout); ``mark(t_s)`` records a delivery at
    ``t_s``. After a stall the next delivery is one period after the late one, never a burst.
    """

    def __init__(self, rate_hz: float, clock=time.monotonic, sleep=time.sleep):
        if not rate_hz > 0:
            raise ValueError(f"pacing rate {rate_hz!r} Hz: must be positive")
        self.period_s = 1.0 / rate_hz
        self.clock, self.sleep = clock, sleep
        self.next_s: float | None = None

    def reset(self) -> None:
        self.next_s = None

    def wait(self, timeout_s: float) -> bool:
        if self.next_s is None:
            return True
        wait_s = self.next_s - self.clock()
        if wait_s > timeout_s:
            self.sleep(max(timeout_s, 0.0))
            return False
        if wait_s > 0:
            self.sleep(wait_s)
        return True

    def mark(self, t_s: float) -> None:
        self.next_s = t_s + self.period_s if self.next_s is None else max(self.next_s + self.period_s, t_s)
