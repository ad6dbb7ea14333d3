"""The MAVLink link to the autopilot (``MavlinkLink``, see link.py) and the pieces others reuse:
connection strings and transports (``parse_url``, ``open_transport``: the fake autopilot's too) and
pymavlink's MAVLink 2 module and codec (``mavlink2``, ``new_mav``)."""

from __future__ import annotations

from .codec import SigningKeyError, mavlink2, new_mav  # first: sets MAVLINK20 before pymavlink loads
from .connection import open_transport, parse_url
from .link import MavlinkLink
from .send import MAV_STATE
from .status import LinkStatus
from .streams import AUTOPILOT_KINDS

__all__ = ["MavlinkLink", "LinkStatus", "mavlink2", "open_transport", "new_mav", "parse_url",
           "AUTOPILOT_KINDS", "MAV_STATE", "SigningKeyError"]
