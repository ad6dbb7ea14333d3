"""What the link sends: message encoding, the rule before the sysid is known, and the heartbeat timer.

Until the vehicle's sysid is known (``cfg.sysid``, or learned: see streams.py) only
HEARTBEAT goes out, and only on udpout/tcp links where the other end may wait for
us to speak first (as sysid 1); every other ``send`` is held back (counted in
``tx_no_target``). HEARTBEAT goes at ``heartbeat_hz`` on a fixed schedule.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

from ..config import LinkConfig
from ..errors import LinkError
from .codec import link_mav, mavlink2
from .connection import Connection
from .status import Counters

__all__ = ["Sender", "MAV_STATE"]

MAV_STATE = {"boot": 1, "calibrating": 2, "standby": 3, "active": 4, "critical": 5, "emergency": 6,
             "poweroff": 7}


class Sender:
    """The send side of ``MavlinkLink``: its encoder, written through ``conn``.
    ``sysid()`` is the sysid to send as (0 = not known yet). Thread-safe."""

    def __init__(self, cfg: LinkConfig, conn: Connection, counters: Counters, sysid: Callable[[], int],
                 signing_key: bytes | None):
        self.cfg = cfg
        self._conn = conn
        self._counters = counters
        self._sysid = sysid
        # its own encoder: the send threads never share encoder or signing state with the parser
        self._mav = link_mav(cfg, signing_key)
        self.system_status = MAV_STATE["boot"]

    def send(self, name: str, **kwargs: Any) -> bool:
        encoder = getattr(self._mav, name.lower() + "_encode", None)
        if encoder is None:
            raise LinkError(f"unknown MAVLink message '{name}'")
        if self._sysid() == 0:
            self._counters.count("tx_no_target")
            return False
        return self._send_encoded(name, encoder, kwargs)

    def set_system_status(self, state: int | str) -> None:
        if isinstance(state, str):
            if state.lower() not in MAV_STATE:
                raise LinkError(f"unknown system status '{state}' (known: {', '.join(MAV_STATE)})")
            state = MAV_STATE[state.lower()]
        if not 0 <= int(state) <= 8:
            raise LinkError(f"system status {state} is not a MAV_STATE")
        self.system_status = int(state)

    def send_internal(self, name: str, **kwargs: Any) -> bool:
        """Send one of the link's own messages (lower-case name), whatever the sysid."""
        try:
            return self._send_encoded(name, getattr(self._mav, name + "_encode"), kwargs)
        except LinkError as exc:  # our own messages: a bug here must not kill a thread
            self._counters.note_error("encode", exc)
            return False

    def _send_encoded(self, name: str, encoder: Callable, kwargs: dict) -> bool:
        def pack() -> bytes:
            try:
                msg = encoder(**kwargs)
            except TypeError as exc:
                raise LinkError(f"{name.upper()}: {exc}") from exc
            self._mav.srcSystem = self._sysid() or 1
            try:
                buf = bytes(msg.pack(self._mav))
            except Exception as exc:  # struct.error: a field out of its type's range
                raise LinkError(f"{name.upper()}: a field is out of range ({exc})") from exc
            self._mav.seq = (self._mav.seq + 1) % 256
            return buf

        buf = self._conn.write(pack)
        if buf is None:
            return False
        self._counters.call_tap("tx", buf)
        return True

    def heartbeat_loop(self, stop: threading.Event) -> None:
        period = 1.0 / self.cfg.heartbeat_hz
        next_t = time.monotonic()
        while not stop.is_set():
            try:
                if self._sysid() or self._conn.kind in ("udpout", "tcp"):
                    self.send_internal("heartbeat", type=mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                       autopilot=mavlink2.MAV_AUTOPILOT_INVALID, base_mode=0,
                                       custom_mode=0, system_status=self.system_status)
            except Exception as exc:  # never let the heartbeat die
                self._counters.note_error("heartbeat", exc)
            # fixed schedule, no drift; after a long stall restart the schedule rather than burst
            next_t += period
            now = time.monotonic()
            if next_t < now:
                next_t = now + period
            stop.wait(next_t - now)
