"""Reading MAVLink telemetry logs: our run folders' ``mavlink.tlog`` and any ground station's ``.tlog``.

The reader parses telemetry-log records itself (8-byte big-endian UNIX time in
microseconds, then one MAVLink 1 or 2 packet) and checks every packet's CRC with
pymavlink's decoder, so corrupt stretches are skipped and counted instead of
derailing the rest: each record must have a plausible timestamp, a MAVLink
magic byte, its full length, and a valid CRC (for message ids the dialect does
not know, which cannot be checked, the next record must also line up).
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import LogError
from ..recorder import TLOG_NAME, is_run_dir, packet_length


UINT16_MAX = 65535
# Telemetry times before 2000 or after 2100 are not UNIX microseconds. A companion
# without a real-time clock may start near 1970, so the floor is 0 for the first record
# but the CRC must then hold; later records must stay within 3 days of the previous one
# (the same window pymavlink uses to resynchronise).
MAX_UNIX_US = 4_102_444_800_000_000            # 2100-01-01
MAX_STEP_US = 3 * 24 * 3600 * 1_000_000
MIN_READABLE_SHARE = 0.5                       # below this a log counts as corrupt, not damaged
KEPT_TYPES = ("OBSTACLE_DISTANCE", "DISTANCE_SENSOR", "HEARTBEAT", "TIMESYNC")


@dataclass
class Tlog:
    """All records of one telemetry log. ``t_unix_s`` etc. are parallel arrays, one entry per packet."""

    path: Path
    size_bytes: int
    t_unix_s: np.ndarray                     # float64 [N]
    types: list[str]                         # [N]
    sysid: np.ndarray                        # int [N]
    compid: np.ndarray                       # int [N]
    kept: dict[str, list[tuple[float, int, int, dict]]]  # type -> (t_unix_s, sysid, compid, fields)
    readable_bytes: int = 0
    corrupt_bytes: int = 0
    corrupt_regions: int = 0
    truncated_tail_bytes: int = 0
    unknown_ids: Counter = field(default_factory=Counter)
    warnings: list[str] = field(default_factory=list)

    @property
    def t0(self) -> float:
        return float(self.t_unix_s[0]) if len(self.t_unix_s) else 0.0

    @property
    def duration_s(self) -> float:
        return float(self.t_unix_s[-1] - self.t_unix_s[0]) if len(self.t_unix_s) else 0.0


def _decoder():
    from pymavlink.dialects.v20 import ardupilotmega as dialect
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    return mav, dialect


def read_tlog(path: str | Path, strict: bool = False) -> Tlog:
    """Parse a .tlog. Raises LogError for a missing, empty, non-log or mostly corrupt file.

    A truncated tail (a power cut mid-write) or short corrupt stretches are
    skipped with a warning in ``Tlog.warnings``; ``strict`` makes any damage an error.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise LogError(f"'{path}': no such file") from exc
    except IsADirectoryError as exc:
        raise LogError(f"'{path}' is a folder without {TLOG_NAME} or run.json: not a run folder") from exc
    except OSError as exc:
        raise LogError(f"'{path}' cannot be read: {exc.strerror}") from exc
    if not data:
        raise LogError(f"'{path}' is empty: not a MAVLink telemetry log")
    mav, dialect = _decoder()
    mav_error = dialect.MAVError
    unknown_cls = dialect.MAVLink_unknown
    n_total = len(data)
    times, types, sysids, compids = [], [], [], []
    kept: dict[str, list] = {k: [] for k in KEPT_TYPES}
    unknown = Counter()
    readable = corrupt = regions = truncated = 0
    last_us: int | None = None

    def plausible(t_us: int) -> bool:
        if last_us is None:
            return 0 < t_us < MAX_UNIX_US
        return abs(t_us - last_us) <= MAX_STEP_US

    def try_record(i: int):
        """(length, (t_us, msg, header)) of a valid record at i; (None, 'short') if cut off by
        the end of the file; (None, None) if no valid record starts at i."""
        remaining = n_total - i
        if remaining < 8:
            return None, "short"
        t_us = int.from_bytes(data[i:i + 8], "big")
        if not plausible(t_us):
            return None, None
        if remaining < 8 + 3:
            return None, ("short" if remaining == 8 or data[i + 8] in (0xFD, 0xFE) else None)
        n = packet_length(data, i + 8)
        if n is None:
            return None, None
        if i + 8 + n > n_total:
            return None, "short"
        pkt = data[i + 8:i + 8 + n]
        try:
            msg = mav.decode(bytearray(pkt))
        except (mav_error, struct.error, ValueError, IndexError, TypeError):
            return None, None
        header = _header(pkt)
        if isinstance(msg, unknown_cls):
            # No CRC extra for unknown ids: accept only if the next record lines up too.
            j = i + 8 + n
            if last_us is None or (j < n_total and not _lines_up(data, j, t_us)):
                return None, None
        return 8 + n, (t_us, msg, header)

    i = 0
    while i < n_total:
        length, got = try_record(i)
        if length is not None:
            t_us, msg, (sysid, compid, msgid) = got
            last_us = t_us
            t_s = t_us * 1e-6
            mtype = msg.get_type()
            if isinstance(msg, unknown_cls):
                mtype = f"UNKNOWN_{msgid}"
                unknown[msgid] += 1
            times.append(t_s)
            types.append(mtype)
            sysids.append(sysid)
            compids.append(compid)
            if mtype in kept:
                kept[mtype].append((t_s, sysid, compid, _fields(msg)))
            readable += length
            i += length
            continue
        if got == "short" and readable > 0:
            truncated = n_total - i
            break
        # Corrupt: skip to the next position where a valid record starts.
        j = _resync(data, i + 1, try_record)
        corrupt += j - i
        regions += 1
        i = j
    log = Tlog(path, n_total, np.asarray(times, dtype=np.float64), types,
               np.asarray(sysids, dtype=np.int64), np.asarray(compids, dtype=np.int64), kept,
               readable, corrupt, regions, truncated, unknown)
    if not times:
        hint = (" (a DataFlash .bin/.log from the autopilot's SD card is another format: open it with "
                "mavlogdump.py or a ground station)" if path.suffix.lower() in (".bin", ".log") else "")
        raise LogError(f"'{path}' is not a MAVLink telemetry log (.tlog): no valid record in "
                       f"{n_total} bytes{hint}")
    share = readable / n_total
    if corrupt and share < MIN_READABLE_SHARE:
        raise LogError(f"'{path}' is corrupt: only {readable} of {n_total} bytes ({share:.0%}) are valid "
                       f"records ({len(times)} packets, {regions} corrupt stretches)")
    if truncated:
        log.warnings.append(f"truncated: the last {truncated} bytes are a cut-off record "
                            f"({len(times)} complete records kept)")
    if corrupt:
        log.warnings.append(f"corrupt: {corrupt} bytes in {regions} stretches skipped "
                            f"({share:.1%} of the file readable)")
    if strict and log.warnings:
        raise LogError(f"'{path}': " + "; ".join(log.warnings))
    return log


def _lines_up(data: bytes, j: int, t_us: int) -> bool:
    """Whether a plausible record header starts at j (used for unknown message ids)."""
    if j + 11 > len(data):
        return False
    t2 = int.from_bytes(data[j:j + 8], "big")
    return abs(t2 - t_us) <= MAX_STEP_US and data[j + 8] in (0xFD, 0xFE)


def _resync(data: bytes, start: int, try_record) -> int:
    """The first index >= start where a valid record begins (or len(data))."""
    n = len(data)
    p = start + 8
    while p < n:
        a, b = data.find(b"\xfd", p), data.find(b"\xfe", p)
        cands = [x for x in (a, b) if x >= 0]
        if not cands:
            return n
        p = min(cands)
        length, got = try_record(p - 8)
        if length is not None or got == "short":
            return p - 8
        p += 1
    return n


def _header(pkt: bytes) -> tuple[int, int, int]:
    """(sysid, compid, msgid) from a packet's header (also for ids the dialect does not know)."""
    if pkt[0] == 0xFD:
        return pkt[5], pkt[6], pkt[7] | pkt[8] << 8 | pkt[9] << 16
    return pkt[3], pkt[4], pkt[5]


def _fields(msg) -> dict:
    d = msg.to_dict()
    d.pop("mavpackettype", None)
    return d


def load(path: str | Path, strict: bool = False) -> tuple[Tlog | None, Path | None]:
    """(tlog or None, run folder or None) for a run folder or a .tlog file."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"'{p}': no such file or folder")
    if p.is_dir():
        if is_run_dir(p):
            tlog = p / TLOG_NAME
            log = read_tlog(tlog, strict) if tlog.exists() and tlog.stat().st_size > 0 else None
            return log, p
        if (p / TLOG_NAME).exists():
            return read_tlog(p / TLOG_NAME, strict), None
        raise LogError(f"'{p}' is a folder but not a run folder (no run.json or {TLOG_NAME})")
    return read_tlog(p, strict), None


def obstacle_matrix(log: Tlog, sysid: int | None = None, compid: int | None = None):
    """(times_unix_s [M], distances uint16 [M, 72], last fields) of one OBSTACLE_DISTANCE source."""
    rows = [(t, f) for t, s, c, f in log.kept["OBSTACLE_DISTANCE"]
            if (sysid is None or s == sysid) and (compid is None or c == compid)]
    if not rows:
        return np.zeros(0), np.zeros((0, 72), np.int64), None, np.zeros(0, np.int64)
    t = np.array([r[0] for r in rows])
    d = np.array([r[1]["distances"] for r in rows], dtype=np.int64)
    maxd = np.array([r[1]["max_distance"] for r in rows], dtype=np.int64)
    return t, d, rows[-1][1], maxd


def increment_deg(f: dict) -> float:
    """One OBSTACLE_DISTANCE's sector width in degrees (``increment_f``, else ``increment``)."""
    inc_f = f.get("increment_f", 0.0) or 0.0
    return float(inc_f) if inc_f != 0 else float(f.get("increment", 0))
