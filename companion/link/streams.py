"""What the autopilot tells the link: the receive side, its clocks, and the streams asked of it.

Handles HEARTBEAT (which vehicle, ArduPilot or PX4, reboots), ATTITUDE, LOCAL_POSITION_NED's
velocity, SYSTEM_TIME, TIMESYNC, DISTANCE_SENSOR and COMMAND_ACK; asks for the streams it wants
with SET_MESSAGE_INTERVAL until each is acknowledged (again after a reboot), and keeps TIMESYNC going.

Timestamps: every received message is stamped with the companion's clock
(``clock()``, monotonic seconds) at receipt. Messages that carry the
autopilot's ``time_boot_ms`` (ATTITUDE, LOCAL_POSITION_NED, DISTANCE_SENSOR) are mapped onto the
companion clock as ``time_boot_ms / 1000 - timesync_offset_s`` once TIMESYNC
has an estimate: this removes the queueing and scheduling jitter of the
link, which receipt time minus half the round trip cannot. The mapped time
is never later than the receipt time and never more than 1 s earlier (a
sign that the offset is stale, e.g. after a reboot); outside that, and
before the first TIMESYNC reply, receipt time minus half the round trip is
used. ``attitude_at(t_s)`` interpolates in that history.

Identity: sysid = ``cfg.sysid``, or (0) learned from the first autopilot
heartbeat: type != GCS, autopilot != INVALID, component 1. A learned sysid is
replaced by another vehicle's only after the first has been silent for
``link_timeout_s``. What goes out before it is known: see send.py.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import math
import threading
from dataclasses import dataclass, field
from typing import Any, Callable

from ..config import LinkConfig
from ..frame import Attitude
from .codec import link_mav, mavlink2
from .status import Counters

__all__ = ["Streams", "AUTOPILOT_KINDS", "AUTOPILOT_COMPID"]

AUTOPILOT_KINDS = {mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", mavlink2.MAV_AUTOPILOT_PX4: "px4"}
AUTOPILOT_COMPID = 1
_SYSTEM_TIME_HZ = 1.0
_TIMESYNC_PERIOD_S = 1.0
_REQUEST_RETRY_S = 1.0
_ATTITUDE_WATCHDOG_S = 2.0
_HEARTBEAT_GAP_S = 1.8       # autopilots beat at 1 Hz: a longer gap means it was silent or rebooted
_REJECTED_RETRY_S = 5.0
_ECHO_MAX_AGE_S = 2.0
_REBOOT_BACKSTEP_MS = 100    # time_boot_ms stepping back by more than this = the autopilot rebooted
_HISTORY_S = 5.0
_VELOCITY_WINDOW_S = 0.25    # a frame's speed: the fastest LOCAL_POSITION_NED within this of its time


@dataclass
class _Pending:
    hz: float
    acked: bool = False
    last_request_s: float = -math.inf
    requests: int = 0


@dataclass
class _State:
    target_sysid: int = 0
    autopilot_code: int | None = None
    vehicle_type: int | None = None
    autopilot_status: int | None = None
    last_heartbeat_s: float | None = None
    heartbeats: int = 0
    time_boot_ms: int | None = None
    time_unix_usec: int | None = None
    offset_ns: float | None = None
    rtt_ns: float | None = None
    ts_samples: collections.deque = field(default_factory=lambda: collections.deque(maxlen=8))
    ts_pending: collections.OrderedDict = field(default_factory=collections.OrderedDict)
    last_attitude_rx_s: float | None = None
    echo: dict = field(default_factory=dict)   # orientation 0-7 -> (cm, companion time)
    attitude_count: int = 0
    reboots: int = 0


class Streams:
    """The receive side of ``MavlinkLink``: its parser, what it knows of the vehicle, and the
    streams it asks for. ``send(name, **fields)`` sends our own messages (requests, TIMESYNC);
    ``counters`` takes the counts and the tap. Thread-safe."""

    def __init__(self, cfg: LinkConfig, clock: Callable[[], float], counters: Counters,
                 send: Callable[..., bool], signing_key: bytes | None):
        self.cfg = cfg
        self._clock = clock
        self._counters = counters
        self._send = send
        # its own parser: the receive thread never shares parser or signing state with the encoder
        self.parser = link_mav(cfg, signing_key)
        self._state_lock = threading.Lock()
        self._st = _State()
        self._history: collections.deque[Attitude] = collections.deque(
            maxlen=max(16, int(_HISTORY_S * cfg.attitude_hz * 2)))
        self._wanted: dict[int, _Pending] = {
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: _Pending(cfg.attitude_hz),
            mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: _Pending(_SYSTEM_TIME_HZ)}
        if cfg.velocity_hz > 0:
            self._wanted[mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = _Pending(cfg.velocity_hz)
        self._speeds: collections.deque[tuple[float, float]] = collections.deque(   # (t_s, speed_mps)
            maxlen=max(16, int(_HISTORY_S * max(cfg.velocity_hz, 1.0) * 2)))
        self._subscribers: dict[str, list[Callable]] = collections.defaultdict(list)
        self._outstanding: tuple[int, float] | None = None   # (msg id, sent at) awaiting its ACK
        self._ts_next_s = 0.0

    def our_sysid(self) -> int:
        """The sysid we send as: ``cfg.sysid``, else the vehicle's (0 = not known yet)."""
        return self.cfg.sysid or self._st.target_sysid

    # -- what the link's users ask for ---------------------------------------------
    def request_interval(self, msg_id: int, hz: float) -> None:
        with self._state_lock:
            self._wanted[msg_id] = _Pending(float(hz))

    def on_message(self, name: str, callback: Callable[[Any, float], None]) -> None:
        self._subscribers[name.upper()].append(callback)

    def attitude_at(self, t_s: float, max_gap_s: float = 0.2) -> Attitude | None:
        """Vehicle attitude at companion time ``t_s``, interpolated linearly
        between the two samples around it (yaw through the short way).

        No extrapolation: after the newest sample the newest is held for at
        most ``max_gap_s``; before the oldest, or across a gap wider than
        2 * max_gap_s, None (the caller must not pretend to know).

        Its body rate is the larger of the two samples' and its speed the
        fastest LOCAL_POSITION_NED within 0.25 s of ``t_s``: None where the
        autopilot sent none, so "still" is never guessed.
        """
        with self._state_lock:
            hist = list(self._history)
            speeds = [v for t, v in self._speeds if abs(t - t_s) <= _VELOCITY_WINDOW_S]
        speed = max(speeds) if speeds else None
        if not hist:
            return None
        times = [a.t_s for a in hist]
        i = bisect.bisect_left(times, t_s)
        if i == len(hist):
            last = hist[-1]
            return Attitude(t_s, last.roll_rad, last.pitch_rad, last.yaw_rad, last.rate_rad_s, speed) \
                if t_s - last.t_s <= max_gap_s else None
        if times[i] == t_s:
            return dataclasses.replace(hist[i], speed_mps=speed)
        if i == 0:
            return None
        a, b = hist[i - 1], hist[i]
        if b.t_s - a.t_s > 2 * max_gap_s:
            return None
        w = (t_s - a.t_s) / (b.t_s - a.t_s)
        dyaw = math.remainder(b.yaw_rad - a.yaw_rad, 2 * math.pi)
        yaw = math.remainder(a.yaw_rad + w * dyaw, 2 * math.pi)
        rate = None if a.rate_rad_s is None or b.rate_rad_s is None else max(a.rate_rad_s, b.rate_rad_s)
        return Attitude(t_s, a.roll_rad + w * (b.roll_rad - a.roll_rad),
                        a.pitch_rad + w * (b.pitch_rad - a.pitch_rad), yaw, rate, speed)

    def status_fields(self, now: float) -> dict[str, Any]:
        """The ``LinkStatus`` fields this side knows, at companion time ``now``."""
        with self._state_lock:
            st = self._st
            hb_age = None if st.last_heartbeat_s is None else now - st.last_heartbeat_s
            acked = tuple(mavlink2.mavlink_map[mid].msgname for mid, p in self._wanted.items()
                          if p.acked and mid in mavlink2.mavlink_map)
            return dict(
                alive=hb_age is not None and hb_age < self.cfg.link_timeout_s,
                autopilot=AUTOPILOT_KINDS.get(st.autopilot_code), autopilot_code=st.autopilot_code,
                vehicle_type=st.vehicle_type, target_sysid=st.target_sysid,
                target_compid=AUTOPILOT_COMPID, sysid=self.our_sysid(),
                heartbeat_age_s=hb_age, autopilot_heartbeats=st.heartbeats,
                autopilot_system_status=st.autopilot_status,
                attitude=self._history[-1] if self._history else None,
                attitude_age_s=None if st.last_attitude_rx_s is None else now - st.last_attitude_rx_s,
                attitude_count=st.attitude_count, time_boot_ms=st.time_boot_ms,
                time_unix_usec=st.time_unix_usec,
                timesync_offset_s=None if st.offset_ns is None else st.offset_ns * 1e-9,
                timesync_rtt_s=None if st.rtt_ns is None else st.rtt_ns * 1e-9,
                timesync_samples=len(st.ts_samples), intervals_acked=acked,
                proximity_echo_cm=tuple(st.echo[k][0] if k in st.echo and now - st.echo[k][1] < _ECHO_MAX_AGE_S
                                        else None for k in range(8)),
                reboots=st.reboots)

    # -- stream requests and TIMESYNC (the housekeeping thread) -------------------
    def housekeeping_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                self._housekeeping(self._clock())
            except Exception as exc:
                self._counters.note_error("housekeeping", exc)
            stop.wait(0.05)

    def _housekeeping(self, now: float) -> None:
        with self._state_lock:
            target = self._st.target_sysid if not self.cfg.sysid else self.cfg.sysid
            alive = (self._st.last_heartbeat_s is not None
                     and now - self._st.last_heartbeat_s < self.cfg.link_timeout_s)
            if not alive or not self._st.target_sysid:
                return
            att_rx = self._st.last_attitude_rx_s
            att_p = self._wanted.get(mavlink2.MAVLINK_MSG_ID_ATTITUDE)
            if (att_p is not None and att_p.acked and
                    (att_rx is None or now - att_rx > _ATTITUDE_WATCHDOG_S)
                    and now - att_p.last_request_s > _ATTITUDE_WATCHDOG_S):
                att_p.acked = False  # asked and acknowledged, yet nothing comes: ask again
            # One request in flight at a time: COMMAND_ACK does not say which message it
            # answers, so this is what lets an ACK be matched to its request.
            due = []
            if self._outstanding is not None and now - self._outstanding[1] >= _REQUEST_RETRY_S:
                self._outstanding = None          # lost request or lost ACK: free the slot
            if self._outstanding is None:
                for mid, p in self._wanted.items():
                    if not p.acked and now - p.last_request_s >= _REQUEST_RETRY_S:
                        p.last_request_s = now
                        p.requests += 1
                        self._outstanding = (mid, now)
                        due.append((mid, p.hz))
                        break
            send_ts = now >= self._ts_next_s
            if send_ts:
                self._ts_next_s = now + _TIMESYNC_PERIOD_S
                ts1 = int(now * 1e9)
                self._st.ts_pending[ts1] = now
                while len(self._st.ts_pending) > 16:
                    self._st.ts_pending.popitem(last=False)
        for mid, hz in due:
            self._send("command_long", target_system=target, target_component=AUTOPILOT_COMPID,
                       command=mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, confirmation=0,
                       param1=float(mid), param2=1e6 / hz, param3=0, param4=0, param5=0,
                       param6=0, param7=0)
        if send_ts:
            self._send("timesync", tc1=0, ts1=ts1)

    # -- receiving (the receive thread) ---------------------------------------------
    def reset_parser(self) -> None:
        """Forget any partial packet (all of the parser's framing state)."""
        mav = self.parser
        mav.buf, mav.buf_index = bytearray(), 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def ingest(self, data: bytes, datagram: bool = False) -> None:
        """Parse received bytes and handle every message in them. Never raises: bad
        input is counted in rx_errors (the fuzz tests feed this directly).

        ``datagram``: ``data`` is one whole UDP datagram. No packet spans two datagrams,
        so a partial packet left at its end is dropped (and counted) rather than allowed
        to swallow the start of the next datagram."""
        if not data:
            return
        self._counters.count("rx_bytes", len(data))
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception as exc:  # a parser confused beyond robust mode: start afresh
            self._counters.count("rx_errors")
            self._counters.note_error("parse", exc)
            self.reset_parser()
            return
        if datagram and len(self.parser.buf) > self.parser.buf_index:
            self._counters.count("rx_errors")
            self.reset_parser()
        for msg in msgs:
            self._on_msg(msg, self._clock())

    def _on_msg(self, msg: Any, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._counters.count("rx_errors")
            return
        self._counters.count("rx")
        self._counters.call_tap("rx", bytes(msg.get_msgbuf()))
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.our_sysid(), self.cfg.compid):
            return  # our own packet looped back
        try:
            t_s = self._handle(mtype, msg, src, now)
        except Exception as exc:
            self._counters.count("callback_errors")
            self._counters.note_error(f"handling {mtype}", exc)
            return
        if t_s is None:
            return
        for cb in list(self._subscribers.get(mtype, ())):
            try:
                cb(msg, t_s)
            except Exception as exc:
                self._counters.count("callback_errors")
                self._counters.note_error(f"{mtype} callback", exc)

    def _handle(self, mtype: str, msg: Any, src: tuple[int, int], now: float) -> float | None:
        """Update state; return the message's companion time when it is from the
        vehicle (subscribers are called), None otherwise."""
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, src, now)
        elif mtype == "TIMESYNC":
            self._on_timesync(msg, now)
            return None
        with self._state_lock:
            target = self.cfg.sysid or self._st.target_sysid
        if src[0] != target:
            return None
        if mtype == "COMMAND_ACK":
            if msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                with self._state_lock:
                    pending = self._wanted.get(self._outstanding[0]) if self._outstanding else None
                    self._outstanding = None
                    if pending is not None:
                        if msg.result == mavlink2.MAV_RESULT_ACCEPTED:
                            pending.acked = True
                        else:  # refused: ask again, but not every second
                            pending.last_request_s = now + _REJECTED_RETRY_S - _REQUEST_RETRY_S
            return now
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None and src[1] == AUTOPILOT_COMPID:
            self._note_boot_ms(int(boot_ms), now)
        if mtype == "ATTITUDE":
            if not all(math.isfinite(v) for v in (msg.roll, msg.pitch, msg.yaw)):
                self._counters.count("rx_errors")   # a NaN attitude would tilt every depth ray into nonsense
                return None
            t_s = self._map_boot_ms(msg.time_boot_ms, now)
            with self._state_lock:
                if self._history and t_s <= self._history[-1].t_s:
                    t_s = self._history[-1].t_s + 1e-6  # keep the history ordered
                rates = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
                rate = math.hypot(*rates) if all(math.isfinite(v) for v in rates) else None
                self._history.append(Attitude(t_s, float(msg.roll), float(msg.pitch), float(msg.yaw), rate))
                self._st.last_attitude_rx_s = now
                self._st.attitude_count += 1
            return t_s
        if mtype == "LOCAL_POSITION_NED":
            v = (msg.vx, msg.vy, msg.vz)
            t_s = self._map_boot_ms(msg.time_boot_ms, now)
            if all(math.isfinite(x) for x in v):   # no estimate = no sample: never "still"
                with self._state_lock:
                    self._speeds.append((t_s, math.hypot(*v)))
            return t_s
        if mtype == "SYSTEM_TIME":
            with self._state_lock:
                self._st.time_unix_usec = int(msg.time_unix_usec) or None
            return now
        if mtype == "DISTANCE_SENSOR":
            if msg.orientation <= 7 and src[1] == AUTOPILOT_COMPID:
                with self._state_lock:
                    self._st.echo[int(msg.orientation)] = (int(msg.current_distance), now)
            return self._map_boot_ms(msg.time_boot_ms, now)
        return now

    def _on_heartbeat(self, msg: Any, src: tuple[int, int], now: float) -> None:
        if (msg.type == mavlink2.MAV_TYPE_GCS or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
                or src[1] != AUTOPILOT_COMPID):
            return  # a GCS, another companion, a gimbal: not the autopilot
        with self._state_lock:
            st = self._st
            alive = st.last_heartbeat_s is not None and now - st.last_heartbeat_s < self.cfg.link_timeout_s
            if self.cfg.sysid and src[0] != self.cfg.sysid:
                return
            if st.target_sysid and src[0] != st.target_sysid:
                if alive:
                    return  # another vehicle on the link while ours still talks: ignore it
                self._forget_vehicle()
            gap = None if st.last_heartbeat_s is None else now - st.last_heartbeat_s
            if not st.target_sysid or (gap is not None and gap > _HEARTBEAT_GAP_S):
                # new vehicle, or it was silent (perhaps rebooted): ask for the streams again
                self._reset_requests()
                st.ts_samples.clear()
                st.offset_ns = None
            st.target_sysid = src[0]
            st.autopilot_code = int(msg.autopilot)
            st.vehicle_type = int(msg.type)
            st.autopilot_status = int(msg.system_status)
            st.last_heartbeat_s = now
            st.heartbeats += 1

    def _forget_vehicle(self) -> None:
        st = self._st
        st.target_sysid = 0
        st.time_boot_ms = None
        st.ts_samples.clear()
        st.offset_ns = st.rtt_ns = None
        self._reset_requests()

    def _reset_requests(self) -> None:
        self._outstanding = None
        for p in self._wanted.values():
            p.acked = False
            p.last_request_s = -math.inf

    def _note_boot_ms(self, boot_ms: int, now: float) -> None:
        with self._state_lock:
            last = self._st.time_boot_ms
            if last is not None and boot_ms + _REBOOT_BACKSTEP_MS < last:
                # the autopilot's clock went back: it rebooted and forgot our requests
                self._st.reboots += 1
                self._reset_requests()
                self._st.ts_samples.clear()
                self._st.offset_ns = None
            self._st.time_boot_ms = boot_ms

    def _map_boot_ms(self, boot_ms: int, now: float) -> float:
        with self._state_lock:
            off, rtt = self._st.offset_ns, self._st.rtt_ns
        fallback = now - (0.5 * rtt * 1e-9 if rtt is not None else 0.0)
        if off is None:
            return fallback
        mapped = boot_ms * 1e-3 - off * 1e-9
        if mapped > now + 0.002 or mapped < now - 1.0:
            return fallback  # offset stale (reboot not yet seen) or clocks disagree
        return min(mapped, now)

    def _on_timesync(self, msg: Any, now: float) -> None:
        now_ns = int(now * 1e9)
        if msg.tc1 == 0:
            # a request from the autopilot (or anyone): answer as a MAVLink node should
            self._send("timesync", tc1=now_ns, ts1=int(msg.ts1))
            return
        with self._state_lock:
            sent = self._st.ts_pending.pop(int(msg.ts1), None)
            if sent is None:
                return  # a reply to someone else's request
            rtt_ns = now_ns - int(msg.ts1)
            offset_ns = int(msg.tc1) - (int(msg.ts1) + now_ns) / 2.0
            self._st.ts_samples.append((rtt_ns, offset_ns))
            # the sample with the shortest round trip carries the least asymmetry
            best = min(self._st.ts_samples)
            self._st.rtt_ns, self._st.offset_ns = float(rtt_ns), float(best[1])
