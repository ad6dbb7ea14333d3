"""MAVLink 2 encoding, decoding and signing: what the link keeps pymavlink for.

MAVLink 2 always: OBSTACLE_DISTANCE's ``increment_f``, ``angle_offset`` and
``frame`` are MAVLink 2 extension fields -- MAVLink 1 framing silently drops
them and the autopilot then reads the wrong angles in the wrong frame. We
encode with ``pymavlink.dialects.v20`` directly, and we also set
``MAVLINK20=1`` before pymavlink is first imported here, because pymavlink's
``mavutil`` picks its v1 or v2 module from that variable at import time (and
otherwise only switches after it happens to receive a v2 packet): any other
part of the process that reads or writes through ``mavutil`` (the .tlog
tools) then uses MAVLink 2 too. The other modules of this package take
pymavlink from here.
"""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before any pymavlink import: see the module doc

from pymavlink.dialects.v20 import all as mavlink2  # noqa: E402

from ..config import LinkConfig  # noqa: E402
from ..errors import ConfigError, LinkError  # noqa: E402

__all__ = ["mavlink2", "new_mav", "link_mav", "SigningKeyError", "load_signing_key"]


def new_mav(sysid: int, compid: int) -> "mavlink2.MAVLink":
    """A MAVLink 2 encoder/decoder (robust parsing: bad bytes become BAD_DATA)."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    return mav


class SigningKeyError(LinkError, ConfigError):
    """A signing key file that cannot be used (unreadable, not private, wrong size)."""


def load_signing_key(path: str) -> bytes:
    """The 32-byte key of ``link.signing_key_file`` (raw or hex); refuses a file others can read."""
    p = Path(path)
    try:
        raw = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as exc:
        raise SigningKeyError(f"link.signing_key_file '{p}' cannot be read: {exc.strerror}") from exc
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(f"link.signing_key_file '{p}' is readable by others: chmod 600 it")
    text = raw.strip()
    if len(raw) == 32:
        return raw
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except ValueError as exc:
            raise SigningKeyError(f"link.signing_key_file '{p}': 64 characters but not hex") from exc
    raise SigningKeyError(f"link.signing_key_file '{p}': expected 32 raw bytes or 64 hex characters, "
                          f"got {len(raw)} bytes")


def link_mav(cfg: LinkConfig, key: bytes | None) -> "mavlink2.MAVLink":
    """An encoder or parser of the link's own: as ``cfg``'s sysid (1 until known) and compid,
    signing what it encodes and checking what it parses with ``key`` (neither when None)."""
    mav = new_mav(cfg.sysid or 1, cfg.compid)
    if key is None:
        return mav
    sig = mav.signing
    sig.secret_key = key
    sig.sign_outgoing = True
    sig.link_id = 0
    # 10 us units since 2015-01-01, as the MAVLink signing spec says
    sig.timestamp = int(max(0.0, time.time() - 1420070400) * 100_000)
    accept = cfg.accept_unsigned
    sig.allow_unsigned_callback = lambda _mav, _msg_id: accept
    return mav
