"""What the link reports: the ``LinkStatus`` snapshot and the counters every part of the link adds to."""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Callable

from ..frame import Attitude

__all__ = ["LinkStatus", "Counters", "COUNTERS"]

COUNTERS = ("tx", "rx", "tx_bytes", "rx_bytes", "rx_errors", "send_errors", "tx_no_target", "port_errors",
            "reconnects", "callback_errors")


@dataclass(frozen=True)
class LinkStatus:
    """A consistent snapshot of the link. Times are companion-clock seconds."""

    url: str
    connected: bool                       # the port or socket is open
    alive: bool                           # autopilot heartbeat age < link_timeout_s
    autopilot: str | None                 # 'ardupilot' | 'px4' | None (unknown or not heard)
    autopilot_code: int | None            # MAV_AUTOPILOT of the vehicle heartbeat
    vehicle_type: int | None              # MAV_TYPE of the vehicle heartbeat
    target_sysid: int                     # the vehicle's sysid (0 = not known yet)
    target_compid: int                    # the autopilot's component (1)
    sysid: int                            # what we send as (0 = not known yet)
    compid: int
    heartbeat_age_s: float | None
    autopilot_heartbeats: int
    autopilot_system_status: int | None
    attitude: Attitude | None             # latest, stamped per companion.link.streams
    attitude_age_s: float | None
    attitude_count: int
    time_boot_ms: int | None              # latest autopilot boot time seen
    time_unix_usec: int | None            # from SYSTEM_TIME
    timesync_offset_s: float | None       # autopilot boot clock minus companion clock
    timesync_rtt_s: float | None
    timesync_samples: int
    intervals_acked: tuple[str, ...]      # message names whose SET_MESSAGE_INTERVAL was accepted
    proximity_echo_cm: tuple[int | None, ...]  # ArduPilot's sectors 0-7 echoed as DISTANCE_SENSOR
                                          # orientation 0-7 (None = not echoed in the last 2 s)
    reboots: int                          # autopilot reboots detected
    system_status: int                    # the MAV_STATE our heartbeat carries
    tx: int
    rx: int
    tx_bytes: int
    rx_bytes: int
    rx_errors: int                        # bad packets (CRC, framing, signature)
    send_errors: int                      # writes that failed
    tx_no_target: int                     # sends held back before the sysid was known
    port_errors: int                      # reads that failed (port lost)
    reconnects: int                       # successful reopen after a port error
    callback_errors: int                  # exceptions raised by tap or callbacks
    last_error: str


class Counters:
    """The link's counters (``COUNTERS``), its last error, and the tap every packet goes to.

    ``tap(direction, raw_bytes, wall_time_s)``: ``wall_time_s`` is ``time.time()`` (a .tlog
    wants wall time); a tap that raises is counted, never passed on."""

    def __init__(self, tap: Callable[[str, bytes, float], None] | None = None):
        self._tap = tap
        self._lock = threading.Lock()
        self._counts: collections.Counter = collections.Counter()
        self.last_error = ""

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def note_error(self, where: str, exc: BaseException) -> None:
        self.last_error = f"{where}: {exc}"

    def call_tap(self, direction: str, buf: bytes) -> None:
        if self._tap is None:
            return
        try:
            self._tap(direction, buf, time.time())
        except Exception as exc:  # a recorder bug must not cut the link
            self.count("callback_errors")
            self.note_error("tap", exc)

    def snapshot(self) -> dict[str, int]:
        """Every counter by name (0 where nothing was counted)."""
        with self._lock:
            return {name: self._counts.get(name, 0) for name in COUNTERS}
