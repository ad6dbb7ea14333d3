"""The MAVLink link to the autopilot: a thin, threaded I/O shell.

``MavlinkLink(cfg, clock, tap)`` opens a connection string exactly as
pymavlink users write it, speaks MAVLink 2 only, sends HEARTBEAT from its
own timer and tracks what the autopilot tells us (heartbeat, ATTITUDE,
LOCAL_POSITION_NED's velocity, SYSTEM_TIME, TIMESYNC, DISTANCE_SENSOR); and, once
``watch_landed_state(callback)`` asked for it at 1 Hz, hands EXTENDED_SYS_STATE's landed_state to
``callback`` (``Pipeline.on_landed_state``, which keeps it and judges its age).

It is composed of the parts of this package, each with its own module doc:
    connection.py  the port: connection strings, transports, reopening with backoff
    streams.py     the receive side: vehicle identity, attitude history, time sync, stream requests
    send.py        encoding, the rule before the sysid is known, the heartbeat timer
    codec.py       pymavlink's MAVLink 2 encoder/parser and signing
    status.py      LinkStatus and the counters every part adds to
Three threads: heartbeat (send), receive (connection into streams) and housekeeping (streams).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

from ..config import LinkConfig
from ..errors import LinkError
from ..frame import Attitude, RangeSample
from .codec import load_signing_key, mavlink2
from .connection import Connection
from .send import Sender
from .status import Counters, LinkStatus
from .streams import Streams

__all__ = ["MavlinkLink"]

_LANDED_STATE_HZ = 1.0      # EXTENDED_SYS_STATE: whether the vehicle stands on the ground (issue 36)


class MavlinkLink:
    """MAVLink 2 link to one autopilot. Thread-safe; see the module doc.

    ``tap(direction, raw_bytes, wall_time_s)`` is called for every packet
    sent ('tx') and every valid packet received ('rx'); ``wall_time_s`` is
    ``time.time()`` (a .tlog wants wall time).
    """

    def __init__(self, cfg: LinkConfig, clock: Callable[[], float] = time.monotonic,
                 tap: Callable[[str, bytes, float], None] | None = None):
        self.cfg = cfg
        self._clock = clock
        self._counters = Counters(tap)
        self._conn = Connection(cfg.url, self._counters)   # refuses a bad string before anything opens
        self._signing_key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
        # the sender sends as the sysid the streams learn; the streams send through the sender
        self._sender = Sender(cfg, self._conn, self._counters, lambda: self._streams.our_sysid(),
                              self._signing_key)
        self._streams = Streams(cfg, clock, self._counters, self._sender.send_internal, self._signing_key)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # -- lifecycle ----------------------------------------------------------
    def open(self, retry: bool = False) -> "MavlinkLink":
        """Open the port and start the threads. With ``retry`` a port that
        cannot be opened yet is retried with backoff (as after a port error);
        without it the failure raises LinkError naming the url."""
        if self._threads:
            return self
        self._conn.open(retry)
        self._stop.clear()
        loops = (("heartbeat", self._sender.heartbeat_loop, ()),
                 ("rx", self._conn.receive_loop, (self._streams.ingest, self._streams.reset_parser)),
                 ("housekeeping", self._streams.housekeeping_loop, ()))
        for name, loop, args in loops:
            t = threading.Thread(target=loop, args=(self._stop, *args), name=f"link-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop the threads and close the port. Safe to call twice."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        self._conn.close()

    def __enter__(self) -> "MavlinkLink":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- public API ---------------------------------------------------------
    def send(self, name: str, **kwargs: Any) -> bool:
        """Encode and send one message, e.g. ``send('OBSTACLE_DISTANCE', **kw)``.

        Returns True when written. Never raises on I/O errors (they are
        counted); raises LinkError for an unknown message or bad fields,
        which are programming errors. Held back (False) until the vehicle's
        sysid is known.
        """
        return self._sender.send(name, **kwargs)

    def set_system_status(self, state: int | str) -> None:
        """Set the MAV_STATE our heartbeat carries: a MAV_STATE number or a
        name ('standby', 'active', 'critical', ...)."""
        self._sender.set_system_status(state)

    def request_interval(self, name: str, hz: float) -> None:
        """Ask the autopilot to stream a message at ``hz`` (re-asked after a
        reboot or a sysid change, retried until acknowledged)."""
        msg_id = getattr(mavlink2, "MAVLINK_MSG_ID_" + name.upper(), None)
        if msg_id is None:
            raise LinkError(f"unknown MAVLink message '{name}'")
        self._streams.request_interval(msg_id, hz)

    def on_message(self, name: str, callback: Callable[[Any, float], None]) -> None:
        """Call ``callback(msg, t_s)`` for every message of type ``name`` from
        the vehicle (``t_s`` = its companion-clock time per streams.py)."""
        self._streams.on_message(name, callback)

    def on_distance_sensor(self, callback: Callable[[RangeSample], None],
                           orientation: int | None = None) -> None:
        """Call ``callback(RangeSample)`` for each DISTANCE_SENSOR from the
        autopilot (optionally only one orientation, e.g. 25 = down).
        ``range_cm`` is None when signal_quality says invalid (1). ArduPilot
        also echoes its proximity sectors as orientations 0-7: a rangefinder
        source wants ``orientation=25``."""
        def adapt(msg: Any, t_s: float) -> None:
            if orientation is not None and msg.orientation != orientation:
                return
            invalid = msg.signal_quality == 1
            callback(RangeSample(t_s=t_s, range_cm=None if invalid else int(msg.current_distance),
                                 min_cm=int(msg.min_distance), max_cm=int(msg.max_distance),
                                 orientation=int(msg.orientation), signal_quality=int(msg.signal_quality),
                                 sensor_id=int(msg.id), covariance_cm2=int(msg.covariance),
                                 source="mavlink"))
        self.on_message("DISTANCE_SENSOR", adapt)

    def watch_landed_state(self, callback: Callable[[int, float], None] | None = None) -> None:
        """Ask for EXTENDED_SYS_STATE at 1 Hz (SET_MESSAGE_INTERVAL, like ATTITUDE); ``callback(
        landed_state, t_s)`` for each one (``Pipeline.on_landed_state``)."""
        self.request_interval("EXTENDED_SYS_STATE", _LANDED_STATE_HZ)
        if callback is not None:
            self.on_message("EXTENDED_SYS_STATE", lambda msg, t_s: callback(int(msg.landed_state), t_s))

    def wait_connected(self, timeout_s: float) -> bool:
        """Block (real time) until the autopilot's heartbeat has been heard."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.status().alive:
                return True
            time.sleep(0.01)
        return self.status().alive

    def attitude_at(self, t_s: float, max_gap_s: float = 0.2) -> Attitude | None:
        """Vehicle attitude at companion time ``t_s``, interpolated (see ``Streams.attitude_at``);
        None where the link cannot know it."""
        return self._streams.attitude_at(t_s, max_gap_s)

    def status(self) -> LinkStatus:
        now = self._clock()
        return LinkStatus(url=self.cfg.url, connected=self._conn.transport is not None, compid=self.cfg.compid,
                          system_status=self._sender.system_status, last_error=self._counters.last_error,
                          **self._streams.status_fields(now), **self._counters.snapshot())

    # -- what the tests reach into: the port, its lock, the parser, the receive path ----------
    @property
    def _transport(self):
        return self._conn.transport

    @property
    def _io_lock(self) -> threading.Lock:
        return self._conn.lock

    @property
    def _rx_mav(self):
        return self._streams.parser

    def _ingest(self, data: bytes, datagram: bool = False) -> None:
        self._streams.ingest(data, datagram)
