"""The rangefinder on the Pixhawk: read the autopilot's DISTANCE_SENSOR stream over the link.

When the LIDAR-Lite is wired to the autopilot (ArduPilot RNGFND1_TYPE = 8 PulsedLightI2C, PX4
SENS_EN_LL40LS = 2), the autopilot owns the sensor and streams DISTANCE_SENSOR; the companion asks for
it at ``rangefinder.rate_hz`` (MAV_CMD_SET_MESSAGE_INTERVAL for message 132, re-asked by the link
after a reboot) and consumes it. It must NOT send DISTANCE_SENSOR back: the autopilot would then see
two rangefinders (``forward_to_autopilot = False`` tells the daemon so).

Only samples with the configured orientation (25 down / 0 forward) are taken. ArduPilot echoes its
proximity sectors as DISTANCE_SENSOR with orientation 0-7 and ids from 10 up
(PROXIMITY_SENSOR_ID_START); rangefinder instances have ids 0-9, so ids of 10 or more are dropped —
otherwise the echo of our own OBSTACLE_DISTANCE would pose as a forward laser.
"""

from __future__ import annotations

import queue

from ..config import RangefinderConfig
from ..errors import SourceError
from ..frame import RangeSample

PROXIMITY_ID_START = 10
QUEUE_LEN = 64


class MavlinkRangeSource:
    """Range source: ``open()``, ``read(timeout_s) -> RangeSample | None``, ``close()``.

    ``link``: a ``companion.link.MavlinkLink`` (``request_interval``, ``on_distance_sensor``).
    """

    name = "mavlink"
    forward_to_autopilot = False

    def __init__(self, link, cfg: RangefinderConfig):
        self.link, self.cfg = link, cfg
        self.orientation = 25 if cfg.orientation == "down" else 0
        self._q: queue.Queue[RangeSample] = queue.Queue(maxsize=QUEUE_LEN)
        self._open = False
        self._subscribed = False
        self.dropped = 0
        self.ignored = 0

    def open(self) -> None:
        if self.link is None:
            raise SourceError("rangefinder.source = 'mavlink' needs the MAVLink link to the autopilot "
                              "(link.url)")
        self.link.request_interval("DISTANCE_SENSOR", self.cfg.rate_hz)
        if not self._subscribed:     # the link has no unsubscribe: subscribe once, gate on _open
            self.link.on_distance_sensor(self._on_sample, orientation=self.orientation)
            self._subscribed = True
        self._open = True

    def close(self) -> None:
        self._open = False

    def _on_sample(self, sample: RangeSample) -> None:
        """Link thread: keep the newest QUEUE_LEN samples."""
        if not self._open:
            return
        if sample.sensor_id >= PROXIMITY_ID_START:
            self.ignored += 1
            return
        # The autopilot's own min/max stand; a reading outside them is kept but not valid.
        while True:
            try:
                self._q.put_nowait(sample)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def read(self, timeout_s: float) -> RangeSample | None:
        if not self._open:
            raise SourceError("mavlink rangefinder: read() before open()")
        try:
            return self._q.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None


__all__ = ["MavlinkRangeSource"]
