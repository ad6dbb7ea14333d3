"""``companion inspect``: what did the companion see, what did it send, when did it go stale?

Works on our run folders (``mavlink.tlog`` + ``events.jsonl`` + ``pipeline.jsonl`` + ``run.json``)
and on any ``.tlog`` a ground station wrote (MAVProxy, Mission Planner, QGroundControl,
pymavlink's ``setup_logfile``).

The reader parses telemetry-log records itself (8-byte big-endian UNIX time in
microseconds, then one MAVLink 1 or 2 packet) and checks every packet's CRC with
pymavlink's decoder, so corrupt stretches are skipped and counted instead of
derailing the rest: each record must have a plausible timestamp, a MAVLink
magic byte, its full length, and a valid CRC (for message ids the dialect does
not know, which cannot be checked, the next record must also line up).

Structure: ``read_tlog`` (bytes -> records), ``summarize`` (records -> a plain
dict, the ``--json`` output), ``format_summary`` (dict -> text), ``write_plots``
(records -> PNGs). All times in the summary are seconds from the first record.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import LogError
from ..recorder import (EVENTS_NAME, PIPELINE_NAME, TLOG_NAME, is_run_dir, packet_length, read_jsonl,
                       read_run_info)

UINT16_MAX = 65535
# Telemetry times before 2000 or after 2100 are not UNIX microseconds. A companion
# without a real-time clock may start near 1970, so the floor is 0 for the first record
# but the CRC must then hold; later records must stay within 3 days of the previous one
# (the same window pymavlink uses to resynchronise).
MAX_UNIX_US = 4_102_444_800_000_000            # 2100-01-01
MAX_STEP_US = 3 * 24 * 3600 * 1_000_000
MIN_READABLE_SHARE = 0.5                       # below this a log counts as corrupt, not damaged
KEPT_TYPES = ("OBSTACLE_DISTANCE", "DISTANCE_SENSOR", "HEARTBEAT", "TIMESYNC")
MAV_STATE = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL",
             6: "EMERGENCY", 7: "POWEROFF", 8: "FLIGHT_TERMINATION"}
COMPANION_COMPIDS = (191, 196)                 # ONBOARD_COMPUTER, OBSTACLE_AVOIDANCE


# --- reading ----------------------------------------------------------------------------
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


# --- small statistics helpers --------------------------------------------------------------
def _pct(a, q) -> float | None:
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, q)) if a.size else None


def _stats_ms(values_s) -> dict:
    v = np.asarray(values_s, dtype=float) * 1e3
    if not v.size:
        return {"count": 0}
    return {"count": int(v.size), "median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)),
            "max_ms": float(v.max())}


def _rate(times, log_span_s: float | None = None) -> float:
    """Messages per second over the stream's own span; a short burst (under 5 messages or 1 s)
    is averaged over the whole log instead, so two packets 1 ms apart do not read as 1000 Hz."""
    n = len(times)
    span = float(times[-1] - times[0]) if n else 0.0
    if n >= 5 and span >= 1.0:
        return (n - 1) / span
    if log_span_s:
        return n / log_span_s
    return (n - 1) / span if n >= 2 and span > 0 else 0.0


def _round(x, nd=3):
    return None if x is None else round(float(x), nd)


# --- analysis ----------------------------------------------------------------------------------
def summarize(log: Tlog | None, run_dir: Path | None = None, gap_s: float = 0.5,
              heartbeat_timeout_s: float = 2.0) -> dict:
    """Everything ``companion inspect`` reports, as plain JSON-able data."""
    out: dict = {"warnings": []}
    t0 = log.t0 if log is not None else None
    run_info = None
    if run_dir is not None:
        run_info = read_run_info(run_dir)
        out["run"] = _run_summary(run_dir, run_info)
        if t0 is None:
            t0 = run_info.get("started_unix_s", 0.0)
    if log is not None:
        out["file"] = {"path": str(log.path), "bytes": log.size_bytes, "records": len(log.types),
                       "readable_bytes": log.readable_bytes, "corrupt_bytes": log.corrupt_bytes,
                       "truncated_tail_bytes": log.truncated_tail_bytes, "t0_unix_s": log.t0,
                       "duration_s": _round(log.duration_s)}
        out["warnings"] += log.warnings
        out["messages"] = _messages(log)
        out["gaps"] = _gaps(log, gap_s)
        out["heartbeat_losses"] = _heartbeat_losses(log, heartbeat_timeout_s)
        obstacle = _obstacle(log)
        out["obstacle_sources"] = obstacle
        out["obstacle_sectors"] = obstacle[0]["sectors"] if obstacle else []
        out["distance_sensors"] = _distance_sensors(log)
        out["latency"] = {"timesync_rtt": _timesync_rtt(log)}
        out["health"] = _heartbeat_health(log)
    else:
        out.update(messages=[], gaps=[], heartbeat_losses=[], obstacle_sources=[], obstacle_sectors=[],
                   distance_sensors=[], latency={}, health=[])
    if run_dir is not None:
        _add_run_records(out, run_dir, run_info, log, t0)
    return out


def _rel(log: Tlog, t: float) -> float:
    return round(t - log.t0, 3)


def _streams(log: Tlog) -> dict[tuple[str, int, int], np.ndarray]:
    idx: dict[tuple[str, int, int], list[int]] = defaultdict(list)
    for k, (typ, s, c) in enumerate(zip(log.types, log.sysid.tolist(), log.compid.tolist())):
        idx[(typ, s, c)].append(k)
    return {key: log.t_unix_s[np.asarray(v)] for key, v in idx.items()}


def _messages(log: Tlog) -> list[dict]:
    rows = []
    for (typ, s, c), t in sorted(_streams(log).items(), key=lambda kv: (kv[0][1], kv[0][2], kv[0][0])):
        rows.append({"type": typ, "sysid": s, "compid": c, "count": int(t.size),
                     "rate_hz": _round(_rate(t, log.duration_s), 2), "first_s": _rel(log, t[0]), "last_s": _rel(log, t[-1])})
    return rows


def _gaps(log: Tlog, gap_s: float) -> list[dict]:
    """Silences in streams of 2 Hz or more (also until the end of the log).

    A silence counts when it is longer than ``gap_s`` and than twice the stream's usual
    longest interval (its 90th percentile): a stream that comes in bursts, like ArduPilot's
    proximity echo, is not reported between its bursts.
    """
    gaps = []
    end = log.t_unix_s[-1]
    for (typ, s, c), t in _streams(log).items():
        if t.size < 5 or _rate(t) < 2.0:
            continue  # slow streams (HEARTBEAT, SYS_STATUS...): see heartbeat losses
        dt = np.diff(t)
        limit = max(gap_s, 2.0 * float(np.percentile(dt, 90)))
        for k in np.nonzero(dt > limit)[0]:
            gaps.append({"type": typ, "sysid": s, "compid": c, "start_s": _rel(log, t[k]),
                         "length_s": _round(dt[k]), "to_end": False})
        if end - t[-1] > limit:
            gaps.append({"type": typ, "sysid": s, "compid": c, "start_s": _rel(log, t[-1]),
                         "length_s": _round(end - t[-1]), "to_end": True})
    return sorted(gaps, key=lambda g: (g["start_s"], g["type"]))


def _heartbeat_losses(log: Tlog, timeout_s: float) -> list[dict]:
    by_comp: dict[tuple[int, int], list[float]] = defaultdict(list)
    for t, s, c, _f in log.kept["HEARTBEAT"]:
        by_comp[(s, c)].append(t)
    end = log.t_unix_s[-1]
    losses = []
    for (s, c), ts in by_comp.items():
        ts = np.asarray(ts)
        dt = np.diff(ts)
        for k in np.nonzero(dt > timeout_s)[0]:
            losses.append({"sysid": s, "compid": c, "start_s": _rel(log, ts[k]), "length_s": _round(dt[k]),
                           "to_end": False})
        if end - ts[-1] > timeout_s:
            losses.append({"sysid": s, "compid": c, "start_s": _rel(log, ts[-1]),
                           "length_s": _round(end - ts[-1]), "to_end": True})
    return sorted(losses, key=lambda g: g["start_s"])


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


def _increment_deg(f: dict) -> float:
    inc_f = f.get("increment_f", 0.0) or 0.0
    return float(inc_f) if inc_f != 0 else float(f.get("increment", 0))


def _obstacle(log: Tlog) -> list[dict]:
    sources = Counter((s, c) for _t, s, c, _f in log.kept["OBSTACLE_DISTANCE"])
    out = []
    for (s, c), count in sources.most_common():
        t, d, last, maxd = obstacle_matrix(log, s, c)
        inc = _increment_deg(last)
        offset = float(last.get("angle_offset", 0.0))
        unknown = d == UINT16_MAX
        free = (~unknown) & (d > maxd[:, None])
        invalid = (d == 0)
        obstacle = ~(unknown | free | invalid)
        sectors = []
        for j in range(d.shape[1]):
            seen = d[obstacle[:, j], j]
            sectors.append({"index": j, "angle_deg": _round(((offset + j * inc + 180.0) % 360.0) - 180.0, 2),
                            "min_cm": int(seen.min()) if seen.size else None,
                            "median_cm": float(np.median(seen)) if seen.size else None,
                            "unknown_share": _round(unknown[:, j].mean()), "free_share": _round(free[:, j].mean()),
                            "zero_share": _round(invalid[:, j].mean())})
        tu = np.array([f["time_usec"] for _t, s2, c2, f in log.kept["OBSTACLE_DISTANCE"] if (s2, c2) == (s, c)],
                      dtype=np.int64)
        layouts = Counter((_increment_deg(f), float(f.get("angle_offset", 0.0)), int(f.get("frame", 0)))
                          for _t, s2, c2, f in log.kept["OBSTACLE_DISTANCE"] if (s2, c2) == (s, c))
        all_unknown = unknown.all(axis=1)
        nearest = np.where(obstacle, d, np.iinfo(np.int64).max).min(axis=1)
        k = int(np.argmin(nearest))
        out.append({
            "sysid": s, "compid": c, "count": count, "rate_hz": _round(_rate(t, log.duration_s), 2),
            "increment_deg": inc, "angle_offset_deg": offset, "frame": int(last.get("frame", 0)),
            "min_distance_cm": int(last["min_distance"]), "max_distance_cm": int(last["max_distance"]),
            "layouts_seen": len(layouts), "all_unknown_messages": int(all_unknown.sum()),
            "time_usec_zero": int((tu == 0).sum()), "time_usec_not_increasing": int((np.diff(tu) <= 0).sum()),
            "nearest_cm": int(nearest[k]) if obstacle.any() else None,
            "nearest_at_s": _rel(log, t[k]) if obstacle.any() else None,
            "nearest_angle_deg": sectors[int(np.argmin(np.where(obstacle[k], d[k], np.iinfo(np.int64).max)))]
            ["angle_deg"] if obstacle.any() else None,
            "sectors": sectors})
    return out


def _distance_sensors(log: Tlog) -> list[dict]:
    groups: dict[tuple, list] = defaultdict(list)
    for t, s, c, f in log.kept["DISTANCE_SENSOR"]:
        groups[(s, c, int(f["id"]), int(f["orientation"]))].append((t, f))
    rows = []
    for (s, c, sid, orient), items in sorted(groups.items()):
        t = np.array([x[0] for x in items])
        cur = np.array([x[1]["current_distance"] for x in items], dtype=np.int64)
        lo = np.array([x[1]["min_distance"] for x in items], dtype=np.int64)
        hi = np.array([x[1]["max_distance"] for x in items], dtype=np.int64)
        quality = np.array([x[1].get("signal_quality", 0) for x in items], dtype=np.int64)
        boot = np.array([x[1]["time_boot_ms"] for x in items], dtype=np.int64)
        valid = (cur >= lo) & (cur <= hi) & (quality != 1)
        v = cur[valid]
        rows.append({"sysid": s, "compid": c, "id": sid, "orientation": orient, "count": int(t.size),
                     "rate_hz": _round(_rate(t, log.duration_s), 2), "min_cm": int(v.min()) if v.size else None,
                     "median_cm": float(np.median(v)) if v.size else None,
                     "max_cm": int(v.max()) if v.size else None,
                     "invalid_share": _round(1.0 - valid.mean()),
                     "time_boot_ms_not_increasing": int((np.diff(boot) <= 0).sum())})
    return rows


def _timesync_rtt(log: Tlog) -> dict:
    """Round trips of TIMESYNC requests answered within the same log (both directions logged)."""
    requests: dict[int, tuple[float, int, int]] = {}
    rtts = []
    for t, s, c, f in log.kept["TIMESYNC"]:
        if f["tc1"] == 0:
            requests[f["ts1"]] = (t, s, c)
        elif f["ts1"] in requests:
            t_req, s_req, c_req = requests.pop(f["ts1"])
            if (s_req, c_req) != (s, c) and 0 <= t - t_req < 10.0:
                rtts.append(t - t_req)
    return _stats_ms(rtts)


def _heartbeat_health(log: Tlog) -> list[dict]:
    last: dict[tuple[int, int], int] = {}
    changes = []
    for t, s, c, f in log.kept["HEARTBEAT"]:
        if c not in COMPANION_COMPIDS:
            continue
        st = int(f["system_status"])
        if last.get((s, c)) != st:
            changes.append({"t_s": _rel(log, t), "source": "heartbeat", "sysid": s, "compid": c,
                            "from": MAV_STATE.get(last.get((s, c)), None) if (s, c) in last else None,
                            "to": MAV_STATE.get(st, str(st))})
            last[(s, c)] = st
    return changes


def _run_summary(run_dir: Path, info: dict) -> dict:
    cfg = info.get("config", {})
    ver = info.get("version", {})
    return {"path": str(run_dir), "mode": info.get("mode"), "started_utc": info.get("started_utc"),
            "stopped_utc": info.get("stopped_utc"), "version": ver.get("companion"), "git": ver.get("git"),
            "enhancer": cfg.get("enhancer", {}).get("name"), "layout": cfg.get("obstacle", {}).get("layout"),
            "recorder_stats": info.get("stats"), "last_write_error": info.get("last_write_error")}


def _add_run_records(out: dict, run_dir: Path, info: dict, log: Tlog | None, t0: float) -> None:
    """Facts only our own run folders have: companion events, pipeline calls, capture latency."""
    clock_to_unix = info.get("started_unix_s", 0.0) - info.get("started_clock_s", 0.0)
    events, bad_e = read_jsonl(run_dir / EVENTS_NAME)
    pipe, bad_p = read_jsonl(run_dir / PIPELINE_NAME)
    for name, bad in ((EVENTS_NAME, bad_e), (PIPELINE_NAME, bad_p)):
        if bad:
            out["warnings"].append(f"{name}: {bad} unreadable lines skipped (a torn last line after a crash?)")
    if info.get("stopped_utc") is None:
        out["warnings"].append("run.json has no stop time: the run did not end cleanly (crash or power cut)")

    def rel(t_clock):
        return round(t_clock + clock_to_unix - t0, 3) if isinstance(t_clock, (int, float)) else None

    kinds = Counter(e.get("kind") for e in events)
    out["events"] = {"count": len(events), "by_kind": dict(kinds)}
    health = [{"t_s": rel(e.get("t_s")), "source": "events",
               **{k: v for k, v in e.items() if k not in ("kind", "t_s")}}
              for e in events if e.get("kind") == "health"]
    out["health"] = sorted(out.get("health", []) + health, key=lambda h: (h["t_s"] is None, h["t_s"] or 0))
    out["errors"] = [{"t_s": rel(e.get("t_s")), **{k: v for k, v in e.items() if k not in ("kind", "t_s")}}
                     for e in events if e.get("kind") == "error"][:50]
    # Numeric fields of repeated events (stage timings, fusion scale...): median / p95 / max.
    numeric: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for e in events:
        for k, v in e.items():
            if k != "t_s" and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                numeric[e.get("kind")][k].append(float(v))
    out["event_stats"] = {kind: {k: {"count": len(v), "median": float(np.median(v)),
                                     "p95": float(np.percentile(v, 95)), "max": float(max(v))}
                                 for k, v in fields.items()}
                          for kind, fields in numeric.items() if kinds[kind] >= 3}
    counts = Counter(r.get("k") for r in pipe)
    frames = [r for r in pipe if r.get("k") == "frame"]
    outs = Counter(r.get("msg") for r in pipe if r.get("k") == "out")
    out["pipeline"] = {"frames": len(frames), "frames_stored": sum(1 for r in frames if r.get("stored")),
                       "range_calls": counts.get("range", 0), "ticks": counts.get("tick", 0),
                       "attitudes": counts.get("attitude", 0), "outputs": dict(outs)}
    # Capture -> send: OBSTACLE_DISTANCE carries the capture time (time_usec, companion clock);
    # the all-unknown stale message carries the send time instead and is left out.
    lat = [r["t_s"] - r["fields"]["time_usec"] * 1e-6 for r in pipe
           if r.get("k") == "out" and r.get("msg") == "OBSTACLE_DISTANCE"
           and any(x != UINT16_MAX for x in r["fields"].get("distances", []))]
    out.setdefault("latency", {})["capture_to_send"] = _stats_ms([x for x in lat if 0 <= x < 10])
    if log is not None and log.kept["OBSTACLE_DISTANCE"]:
        lat_tlog = [t - (f["time_usec"] * 1e-6 + clock_to_unix) for t, _s, _c, f in log.kept["OBSTACLE_DISTANCE"]
                    if any(x != UINT16_MAX for x in f["distances"])]
        out["latency"]["capture_to_tlog"] = _stats_ms([x for x in lat_tlog if 0 <= x < 10])


# --- text ----------------------------------------------------------------------------------------
def _table(headers: list[str], rows: list[list], indent: str = "  ") -> list[str]:
    def cell(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e-2 and v != 0 else f"{v:.2f}".rstrip("0").rstrip(".")
        return str(v)
    text = [[cell(v) for v in r] for r in rows]
    widths = [max([len(h)] + [len(r[k]) for r in text]) for k, h in enumerate(headers)]
    # Numbers right-aligned, words left-aligned.
    numeric = [all(isinstance(r[k], (int, float)) or r[k] is None or str(r[k]).endswith("%")
                             for r in rows) for k in range(len(headers))]
    def line(cells):
        return indent + "  ".join(c.rjust(w) if num else c.ljust(w)
                                  for c, w, num in zip(cells, widths, numeric)).rstrip()
    return [line(headers)] + [line(r) for r in text]


def format_summary(s: dict, gap_s: float = 0.5, heartbeat_timeout_s: float = 2.0) -> str:
    """The summary as the text tables ``companion inspect`` prints."""
    L: list[str] = []
    f = s.get("file")
    if f:
        share = f["readable_bytes"] / f["bytes"] if f["bytes"] else 0
        import datetime as _dt
        start = _dt.datetime.fromtimestamp(f["t0_unix_s"], _dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
        L.append(f"log       {f['path']}: {f['bytes']} bytes, {f['records']} packets, {share:.1%} readable")
        L.append(f"span      {start}, {f['duration_s']:.1f} s")
    r = s.get("run")
    if r:
        L.append(f"run       {r['path']}: mode {r['mode']}, companion {r['version']}"
                 f"{' (git ' + r['git'][:10] + ')' if r.get('git') else ''}, enhancer {r['enhancer']}, "
                 f"layout {r['layout']}")
        st = r.get("recorder_stats") or {}
        if st:
            L.append(f"recorder  {st.get('frames_stored', 0)} frames stored, {st.get('frames_dropped', 0)} dropped "
                     f"(queue full), {st.get('chunks_removed', 0)} chunks rotated out, "
                     f"{st.get('records_dropped', 0)} records dropped"
                     + (f", {st['frames_stored_raw']} stored uncompressed (writer behind)"
                        if st.get("frames_stored_raw") else "")
                     + (f", {st['write_errors']} WRITE ERRORS (last: {r.get('last_write_error')})"
                        if st.get("write_errors") else ""))
    for w in s.get("warnings", []):
        L.append(f"WARNING   {w}")
    if s.get("messages"):
        L += ["", "Messages per type and component"]
        L += _table(["type", "sysid", "compid", "count", "rate_hz", "first_s", "last_s"],
                    [[m["type"], m["sysid"], m["compid"], m["count"], m["rate_hz"], m["first_s"], m["last_s"]]
                     for m in s["messages"]])
    L += ["", f"Gaps longer than {gap_s:g} s (streams of 2 Hz or more)"]
    L += (_table(["type", "sysid", "compid", "start_s", "length_s", "note"],
                 [[g["type"], g["sysid"], g["compid"], g["start_s"], g["length_s"],
                   "until end of log" if g["to_end"] else ""] for g in s["gaps"]])
          if s.get("gaps") else ["  none"])
    L += ["", f"Heartbeat losses (no HEARTBEAT for more than {heartbeat_timeout_s:g} s)"]
    L += (_table(["sysid", "compid", "start_s", "length_s", "note"],
                 [[h["sysid"], h["compid"], h["start_s"], h["length_s"], "until end of log" if h["to_end"] else ""]
                  for h in s["heartbeat_losses"]]) if s.get("heartbeat_losses") else ["  none"])
    for o in s.get("obstacle_sources", []):
        L += ["", f"OBSTACLE_DISTANCE from {o['sysid']}/{o['compid']}: {o['count']} messages at {o['rate_hz']} Hz, "
                  f"increment {o['increment_deg']:g} deg, offset {o['angle_offset_deg']:g} deg, frame {o['frame']}, "
                  f"min {o['min_distance_cm']} cm, max {o['max_distance_cm']} cm"]
        near = (f"{o['nearest_cm']} cm at {o['nearest_at_s']} s, {o['nearest_angle_deg']} deg"
                if o["nearest_cm"] is not None else "no obstacle ever reported")
        L.append(f"  nearest {near}; {o['all_unknown_messages']} all-unknown messages; "
                 f"time_usec zero {o['time_usec_zero']}, not increasing {o['time_usec_not_increasing']}"
                 + (f"; {o['layouts_seen']} different layouts" if o["layouts_seen"] > 1 else ""))
        observed = [x for x in o["sectors"] if x["unknown_share"] < 1.0]
        never = len(o["sectors"]) - len(observed)
        if observed:
            L += _table(["sector", "angle_deg", "min_cm", "median_cm", "unknown", "free", "zero"],
                        [[x["index"], x["angle_deg"], x["min_cm"], x["median_cm"], f"{x['unknown_share']:.0%}",
                          f"{x['free_share']:.0%}", f"{x['zero_share']:.0%}"] for x in observed])
        if never:
            L.append(f"  {never} sectors always unknown (65535): outside the field of view")
    if s.get("distance_sensors"):
        L += ["", "DISTANCE_SENSOR (orientation 25 down, 0 forward; ArduPilot echoes proximity as 0-7)"]
        L += _table(["sysid", "compid", "id", "orient", "count", "rate_hz", "min_cm", "median_cm", "max_cm",
                     "invalid", "boot_ms_stuck"],
                    [[d["sysid"], d["compid"], d["id"], d["orientation"], d["count"], d["rate_hz"], d["min_cm"],
                      d["median_cm"], d["max_cm"], f"{d['invalid_share']:.0%}", d["time_boot_ms_not_increasing"]]
                     for d in s["distance_sensors"]])
    lat = {k: v for k, v in s.get("latency", {}).items() if v.get("count")}
    L += ["", "Latencies"]
    names = {"timesync_rtt": "TIMESYNC round trip", "capture_to_send": "capture -> send (pipeline.jsonl)",
             "capture_to_tlog": "capture -> tlog write"}
    L += (_table(["what", "count", "median_ms", "p95_ms", "max_ms"],
                 [[names.get(k, k), v["count"], v["median_ms"], v["p95_ms"], v["max_ms"]] for k, v in lat.items()])
          if lat else ["  none known (no TIMESYNC pairs; not one of our run folders)"])
    for kind, fields in (s.get("event_stats") or {}).items():
        L += ["", f"Event '{kind}' (numeric fields)"]
        L += _table(["field", "count", "median", "p95", "max"],
                    [[k, v["count"], v["median"], v["p95"], v["max"]] for k, v in fields.items()])
    L += ["", "Health changes"]
    if s.get("health"):
        rows = []
        for h in s["health"]:
            what = (f"{h['sysid']}/{h['compid']} {h['from'] or '-'} -> {h['to']}" if h["source"] == "heartbeat"
                    else ", ".join(f"{k}={v}" + (f" ({MAV_STATE[v]})" if k == "system_status" and v in MAV_STATE
                                                  else "")
                                   for k, v in h.items() if k not in ("t_s", "source")))
            rows.append([h["t_s"], h["source"], what])
        L += _table(["t_s", "source", "change"], rows)
    else:
        L.append("  none")
    if s.get("errors"):
        L += ["", f"Errors ({len(s['errors'])} shown)"]
        L += [f"  {e['t_s']} s  {e.get('stage', '')}: {e.get('error', '')}" for e in s["errors"]]
    if s.get("pipeline"):
        p = s["pipeline"]
        L += ["", f"Pipeline calls: {p['frames']} frames ({p['frames_stored']} stored for replay), "
                  f"{p['range_calls']} range samples, {p['ticks']} ticks; outputs "
                  + (", ".join(f"{k} {v}" for k, v in p["outputs"].items()) or "none")]
    return "\n".join(L)


# --- figures -------------------------------------------------------------------------------------
def write_plots(log: Tlog, out_dir: str | Path, at_s: float | None = None, dpi: int = 90) -> list[Path]:
    """Write the figures that have data into out_dir; returns the paths written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create plot folder '{out}': {exc.strerror}") from exc
    written: list[Path] = []
    sources = Counter((s, c) for _t, s, c, _f in log.kept["OBSTACLE_DISTANCE"])
    if sources:
        (s, c), _n = sources.most_common(1)[0]
        t, d, last, maxd = obstacle_matrix(log, s, c)
        written.append(_plot_heatmap(plt, log, t, d, maxd, last, out / "obstacle_heatmap.png", dpi, s, c))
        written.append(_plot_polar(plt, log, t, d, maxd, last, out / "obstacle_polar.png", dpi, at_s, s, c))
    if log.kept["DISTANCE_SENSOR"]:
        written.append(_plot_range(plt, log, out / "rangefinder.png", dpi))
    written.append(_plot_rates(plt, log, out / "message_rates.png", dpi))
    return written


def _angles(last: dict, n: int) -> np.ndarray:
    return float(last.get("angle_offset", 0.0)) + np.arange(n) * _increment_deg(last)


def _plot_heatmap(plt, log, t, d, maxd, last, path, dpi, s, c):
    rel = t - log.t0
    m = d.astype(float) / 100.0
    unknown = d == UINT16_MAX
    free = (~unknown) & (d > maxd[:, None])
    max_m = float(last["max_distance"]) / 100.0
    m[free] = max_m * 1.05                      # drawn in the 'over' colour
    m[unknown | (d == 0)] = np.nan              # drawn grey
    # Columns of at least one message interval, at most 1500 of them; each keeps the nearest
    # reading that fell into it (binning never hides an obstacle).
    span = float(rel[-1] - rel[0])
    med_dt = float(np.median(np.diff(rel))) if len(rel) > 1 else 1.0
    bin_s = max(span / 1500.0, med_dt, 1e-3)
    cols = int(span // bin_s) + 1
    edges = rel[0] + np.arange(cols + 1) * bin_s
    which = np.minimum(((rel - rel[0]) // bin_s).astype(int), cols - 1)
    grid = np.full((cols, m.shape[1]), np.nan)
    np.fmin.at(grid, which, m)                  # fmin ignores NaN: unknown only if all were unknown
    has = np.bincount(which, minlength=cols) > 0
    # A column without a message inherits the previous one, unless the silence it belongs to
    # lasts longer than a gap (0.5 s): only real silences are drawn as "no message".
    empty = np.zeros(cols, bool)
    k = 0
    while k < cols:
        if has[k]:
            k += 1
            continue
        j = k
        while j < cols and not has[j]:
            j += 1
        if (j - k + 1) * bin_s > 0.5 or k == 0:
            empty[k:j] = True
        else:
            grid[k:j] = grid[k - 1]
        k = j
    ang = _angles(last, m.shape[1])
    # Only the observed sectors' band of angles is interesting; others are always unknown.
    seen = ~np.isnan(grid).all(axis=0)
    lo, hi = (np.nonzero(seen)[0][[0, -1]] if seen.any() else (0, m.shape[1] - 1))
    lo, hi = max(lo - 2, 0), min(hi + 2, m.shape[1] - 1)
    cmap = plt.get_cmap("inferno").with_extremes(bad="0.8", over="#bfe3ff")
    fig, ax = plt.subplots(figsize=(8, 3.8))
    inc = _increment_deg(last)
    from matplotlib.colors import LogNorm
    min_m = max(float(last["min_distance"]) / 100.0, 0.05)
    im = ax.imshow(grid[:, lo:hi + 1].T, aspect="auto", origin="lower", cmap=cmap,
                   norm=LogNorm(vmin=min_m, vmax=max_m), interpolation="nearest",
                   extent=(edges[0], edges[-1], ang[lo] - inc / 2, ang[hi] + inc / 2))
    # Silences (no message for longer than a gap) are hatched, not grey: silence is not
    # the same as "unknown" on the wire.
    k = 0
    while k < cols:
        if empty[k]:
            j = k
            while j + 1 < cols and empty[j + 1]:
                j += 1
            ax.axvspan(edges[k], edges[j + 1], facecolor="white", hatch="//", edgecolor="0.5", lw=0)
            k = j + 1
        else:
            k += 1
    cb = fig.colorbar(im, ax=ax, extend="max")
    ticks = [x for x in (0.3, 0.5, 1, 2, 3, 5, 10, 20, 50, 100, 200) if min_m <= x <= max_m]
    cb.set_ticks(ticks, labels=[f"{x:g}" for x in ticks])
    cb.minorticks_off()
    cb.set_label("nearest obstacle (m, log scale)")
    from matplotlib.patches import Patch
    ax.legend(handles=[Patch(color="0.8", label="unknown"), Patch(color="#bfe3ff", label="free"),
                       Patch(facecolor="white", hatch="//", edgecolor="0.5", label="no message")],
              loc="upper left", bbox_to_anchor=(0, -0.18), ncol=3, fontsize=8, frameon=False)
    ax.set_xlabel("time (s from log start)")
    ax.set_ylabel("sector angle (deg, + right)")
    ax.set_title(f"OBSTACLE_DISTANCE {s}/{c}: distance per sector over time")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _plot_polar(plt, log, t, d, maxd, last, path, dpi, at_s, s, c):
    rel = t - log.t0
    obstacle = (d != UINT16_MAX) & (d <= maxd[:, None]) & (d != 0)
    if at_s is None:
        # Default moment: the nearest obstacle of the whole log.
        near = np.where(obstacle, d, np.iinfo(np.int64).max).min(axis=1)
        k = int(np.argmin(near)) if obstacle.any() else len(rel) - 1
    else:
        k = int(np.argmin(np.abs(rel - at_s)))
    row = d[k]
    max_m = float(maxd[k]) / 100.0
    ang = np.radians(_angles(last, len(row)))
    width = np.radians(abs(_increment_deg(last)) or 5.0)
    unk = row == UINT16_MAX
    free = (~unk) & (row > maxd[k])
    obs = ~(unk | free) & (row != 0)
    # Radius: enough to show this moment's obstacles well; free space is drawn to the edge.
    r_max = min(max_m, max(2.0, 1.3 * float(row[obs].max()) / 100.0)) if obs.any() else max_m
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)                  # clockwise: + angles to the right, as MAVLink
    from matplotlib.patches import Patch
    ax.bar(0, r_max, width=2 * np.pi, color="0.88", edgecolor="none")   # not covered / unknown
    ax.bar(ang[free], np.full(free.sum(), r_max), width=width, color="#bfe3ff", edgecolor="none")
    ax.bar(ang[obs], row[obs] / 100.0, width=width, color="#d62728", edgecolor="none")
    ax.set_ylim(0, r_max)
    ax.set_thetagrids(range(0, 360, 45), ["0 fwd", "45", "90 right", "135", "180", "-135", "-90 left", "-45"])
    ax.set_title(f"OBSTACLE_DISTANCE {s}/{c} at {rel[k]:.2f} s (radius {r_max:.1f} m)", pad=14)
    ax.legend(handles=[Patch(color="#d62728", label="obstacle"), Patch(color="#bfe3ff", label=f"free (< {max_m:g} m)"),
                       Patch(color="0.88", label="unknown / not covered")],
              loc="lower left", bbox_to_anchor=(-0.12, -0.14), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _plot_range(plt, log, path, dpi):
    groups: dict[tuple, list] = defaultdict(list)
    for t, s, c, f in log.kept["DISTANCE_SENSOR"]:
        groups[(s, c, f["id"], f["orientation"])].append((t - log.t0, f))
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for key, items in sorted(groups.items(), key=lambda kv: -len(kv[1]))[:6]:
        tt = np.array([x[0] for x in items])
        cur = np.array([x[1]["current_distance"] for x in items], dtype=float)
        lo = np.array([x[1]["min_distance"] for x in items])
        hi = np.array([x[1]["max_distance"] for x in items])
        q = np.array([x[1].get("signal_quality", 0) for x in items])
        bad = (cur < lo) | (cur > hi) | (q == 1)
        y = np.where(bad, np.nan, cur / 100.0)
        line, = ax.plot(tt, y, lw=1, label=f"{key[0]}/{key[1]} id {key[2]} orient {key[3]}")
        if bad.any():
            ax.plot(tt[bad], np.zeros(bad.sum()), "|", color=line.get_color(), ms=6)
    ax.set_xlabel("time (s from log start)")
    ax.set_ylabel("distance (m); ticks at 0 = invalid")
    ax.set_title("DISTANCE_SENSOR over time")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _plot_rates(plt, log, path, dpi):
    rel = log.t_unix_s - log.t0
    span = max(float(rel[-1]), 1e-3)
    bin_s = max(1.0, span / 300.0)
    edges = np.arange(0.0, span + bin_s, bin_s)
    if len(edges) < 2:
        edges = np.array([0.0, bin_s])
    by_stream: dict[str, list[float]] = defaultdict(list)
    for t, typ, sy, co in zip(rel.tolist(), log.types, log.sysid.tolist(), log.compid.tolist()):
        by_stream[f"{typ} {sy}/{co}"].append(t)
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for name, ts in sorted(by_stream.items(), key=lambda kv: -len(kv[1]))[:8]:
        h, _ = np.histogram(ts, bins=edges)
        ax.step(edges, np.append(h, h[-1]) / bin_s, where="post", lw=1, label=name)
    ax.set_xlabel("time (s from log start)")
    ax.set_ylabel(f"messages per second ({bin_s:g} s bins)")
    ax.set_title("Message rates per type and component (the 8 busiest)")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


# --- command line --------------------------------------------------------------------------------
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


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Summarise a run folder or any MAVLink telemetry log (.tlog): messages and rates per "
                     "component, gaps, heartbeat losses, OBSTACLE_DISTANCE per sector, DISTANCE_SENSOR, "
                     "latencies and health changes. See docs/logs.md.")
    p.add_argument("path", metavar="PATH", help="a run folder (runs/<time>-<mode>) or a .tlog file")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--json", metavar="OUT", help="write the summary as JSON to OUT ('-' = stdout)")
    p.add_argument("--at", type=float, metavar="S", help="moment of the polar figure, seconds from log start "
                   "(default: the nearest obstacle)")
    p.add_argument("--gap", type=float, default=0.5, metavar="S", help="report silences longer than S (0.5)")
    p.add_argument("--heartbeat-timeout", type=float, default=2.0, metavar="S",
                   help="a heartbeat silence longer than S counts as a loss (2.0)")
    p.add_argument("--strict", action="store_true", help="fail on any damage instead of warning")


def run(args) -> int:
    try:
        return _run(args)
    except BrokenPipeError:  # `companion inspect ... | head`: the reader left, not an error
        sys.stdout = open(os.devnull, "w")
        return 0


def _json_safe(x):
    """NaN / inf become null: the output must be strict JSON for other tools."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return _json_safe(x.item())
    return x


def _run(args) -> int:
    log, run_dir = load(args.path, args.strict)
    summary = _json_safe(summarize(log, run_dir, args.gap, args.heartbeat_timeout))
    if args.json == "-":
        json.dump(summary, sys.stdout, indent=1, allow_nan=False, default=str)
        print()
    else:
        print(format_summary(summary, args.gap, args.heartbeat_timeout))
        if args.json:
            try:
                Path(args.json).write_text(json.dumps(summary, indent=1, allow_nan=False, default=str) + "\n",
                                           encoding="utf-8")
            except OSError as exc:
                raise LogError(f"cannot write '{args.json}': {exc.strerror}") from exc
            print(f"\njson      {args.json}")
    if args.plots:
        if log is None:
            raise LogError(f"'{args.path}' has no MAVLink packets to plot (empty {TLOG_NAME})")
        for path in write_plots(log, args.plots, args.at):
            print(f"figure    {path}", file=sys.stderr if args.json == "-" else sys.stdout)
    return 0
