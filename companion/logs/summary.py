"""What a run or a telemetry log shows: ``summarize`` (records -> a plain dict, ``companion inspect --json``)
and ``format_summary`` (that dict -> text). All times are seconds from the first record.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from ..recorder import EVENTS_NAME, PIPELINE_NAME, read_jsonl, read_run_info
from .tlog import UINT16_MAX, Tlog, increment_deg, obstacle_matrix


MAV_STATE = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL",
             6: "EMERGENCY", 7: "POWEROFF", 8: "FLIGHT_TERMINATION"}
COMPANION_COMPIDS = (191, 196)                 # ONBOARD_COMPUTER, OBSTACLE_AVOIDANCE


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


def _obstacle(log: Tlog) -> list[dict]:
    sources = Counter((s, c) for _t, s, c, _f in log.kept["OBSTACLE_DISTANCE"])
    out = []
    for (s, c), count in sources.most_common():
        t, d, last, maxd = obstacle_matrix(log, s, c)
        inc = increment_deg(last)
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
        layouts = Counter((increment_deg(f), float(f.get("angle_offset", 0.0)), int(f.get("frame", 0)))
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
