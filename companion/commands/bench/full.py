"""The bench's ``full`` part: the real daemon over UDP to the scripted fake autopilot."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np

from ...errors import ModelError
from .common import PrerenderedSource, prerender, rss_mb, stats_ms


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def resolve_enhancer(name: str, weights_dir: str) -> tuple[str, str | None]:
    """(enhancer name to run, note). 'default' resolves through the model manifest; when no model is
    shipped yet the bench says so and runs 'none' instead of failing."""
    from ...config import EnhancerConfig
    from ...enhance import default_name
    if name != "default":
        return name, None
    try:
        return default_name(EnhancerConfig(weights_dir=weights_dir)), None
    except ModelError as exc:
        return "none", f"default enhancer unavailable ({exc}); ran 'none'"


class _GapMeter:
    """Rate and largest gap of one message type from (receive time) samples, fed incrementally."""

    def __init__(self):
        self.first = self.last = None
        self.n = 0
        self.max_gap_s = 0.0

    def add(self, t: float) -> None:
        if self.last is not None:
            if t <= self.last:
                return
            self.max_gap_s = max(self.max_gap_s, t - self.last)
        else:
            self.first = t
        self.last = t
        self.n += 1

    def result(self) -> dict:
        span = (self.last - self.first) if self.n > 1 else 0.0
        return {"count": self.n, "rate_hz": (self.n - 1) / span if span > 0 else None,
                "max_gap_ms": self.max_gap_s * 1e3 if self.n > 1 else None}


def bench_full(width: int, height: int, duration_s: float, warmup_s: float, enhancer: str,
               weights_dir: str, fps: float = 100.0, progress=None, hover: bool = False) -> dict:
    """Run the real daemon for ``warmup_s + duration_s`` and measure the last ``duration_s``. With
    ``hover`` the fake reports a position at 0 m/s (LOCAL_POSITION_NED), so the vehicle is known still
    and ``consensus`` runs its hover stage on every frame."""
    from sitl.fake_autopilot import FakeAutopilot, sine_pitch
    from ...config import load_config
    from ...daemon import Daemon, make_pipeline
    from ...link import MavlinkLink
    from ...sources import open_range_source

    port = _free_port()
    over = {"camera.source": "sim", "camera.resolution": "640x360", "rangefinder.source": "sim",
            "enhancer.name": enhancer, "log.enabled": False, "link.url": f"udpout:127.0.0.1:{port}",
            "obstacle.rate_cap_hz": min(100.0, fps), "camera.fps": int(min(100, fps))}
    if weights_dir:
        over["enhancer.weights_dir"] = weights_dir
    cfg = load_config(None, over)
    intr, depths, left, right = prerender(width, height, fps=fps)
    t_build = time.perf_counter()
    pipeline = make_pipeline(cfg)
    build_s = time.perf_counter() - t_build
    backend = getattr(getattr(pipeline.enhancer, "backend", None), "report", None)

    total_s = warmup_s + duration_s
    cap = int(total_s * fps * 1.5) + 1000                    # preallocated: recording never allocates
    stage_names = ("enhance", "fusion", "geometry", "encode", "send")
    stage = np.full((cap, len(stage_names)), np.nan)
    t_done = np.full(cap, np.nan)
    latency = np.full(cap, np.nan)
    latency_at = np.full(cap, np.nan)
    count = [0, 0]                                             # frames timed, messages timed

    clock = time.monotonic
    link = MavlinkLink(cfg.link, clock=clock)
    source = PrerenderedSource(intr, depths, left, right, fps=fps, clock=clock)
    daemon = Daemon(cfg, pipeline, link, source, open_range_source(cfg, clock, link=link), clock=clock)

    inner_on_frame = pipeline.on_frame

    def timed_on_frame(frame, attitude, rng, now_s):
        result = inner_on_frame(frame, attitude, rng, now_s)
        i = count[0]
        if i < cap and result.timings_ms:
            for j, name in enumerate(stage_names[:4]):
                stage[i, j] = result.timings_ms.get(name, np.nan)
            t_done[i] = now_s
            count[0] = i + 1
        return result
    pipeline.on_frame = timed_on_frame

    inner_send = daemon._send

    def timed_send(name, kwargs):
        t0 = time.perf_counter()
        ok = inner_send(name, kwargs)
        if name == "OBSTACLE_DISTANCE" and "time_usec" in kwargs and ok:
            now = clock()
            k = count[1]
            if k < cap:
                latency[k] = (now - kwargs["time_usec"] * 1e-6) * 1e3
                latency_at[k] = now
                i = count[0] - 1
                if 0 <= i < cap:
                    stage[i, 4] = (time.perf_counter() - t0) * 1e3
                count[1] = k + 1
        return ok
    daemon._send = timed_send

    meters = {"HEARTBEAT": _GapMeter(), "DISTANCE_SENSOR": _GapMeter(), "OBSTACLE_DISTANCE": _GapMeter()}
    rss: list[tuple[float, float]] = []
    # The fake keeps a bounded record of decoded messages (~1 KiB each) in this process: kept small so that
    # it is full within the warm-up and does not read as daemon memory growth. Read every 0.5 s, it covers
    # ~4 s at the ~130 messages/s it receives here.
    # A hovering vehicle's attitude is never still: the fake reports a +-0.5 degree pitch wobble, so the
    # attitude at each capture (interpolated) is new every frame and the geometry rebuilds its per-pixel
    # tables every frame, as in flight. (Level and constant, they were built once.)
    # The wobble's body rate peaks at 0.8 deg/s, under enhancer.still_rate_dps: with --hover it is still.
    position = (lambda _t: (0.0, 0.0, -1.5, 0.0, 0.0, 0.0)) if hover else None
    with FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour="ardupilot", record_max=500,
                       attitude=sine_pitch(math.radians(0.5), 4.0), position=position) as fake:
        runner = threading.Thread(target=daemon.run, args=(total_s,), name="bench-daemon", daemon=True)
        t0 = clock()
        runner.start()
        seen_until = -1.0
        measure_from = t0 + warmup_s
        marks = {}
        while runner.is_alive():
            time.sleep(0.5)
            now = clock()
            rss.append((now - t0, rss_mb()))
            if "frames" not in marks and now >= measure_from:
                marks.update(frames=daemon.stats.frames, obstacle=fake.count("OBSTACLE_DISTANCE"),
                             dropped=daemon._mailbox.dropped, t=now)
            for t_rx, msg in fake.messages():
                if t_rx <= seen_until or t_rx < measure_from:
                    continue
                mtype = msg.get_type()
                if mtype in meters and (mtype != "DISTANCE_SENSOR" or msg.orientation == 25):
                    meters[mtype].add(t_rx)
            recs = fake.messages()
            if recs:
                seen_until = max(seen_until, recs[-1][0])
            if progress is not None:
                progress(f"full path: {now - t0:5.1f} / {total_s:.0f} s, {daemon.stats.frames} frames")
        runner.join()
        t_end = clock()
        violations = fake.violations()
    summary = daemon.summary()
    n = count[0]
    mask = t_done[:n] >= measure_from
    lat = latency[:count[1]][latency_at[:count[1]] >= measure_from]
    # The rate at which frames went through the pipeline, from their own times: the polling loop's
    # clock runs up to 0.5 s past the daemon's end (and past its shutdown), which read as 95 frames/s
    # while every one of 100 frames/s was processed and sent.
    done = t_done[:n][mask]
    window_s = float(done[-1] - done[0]) if done.size >= 2 else max(1e-9, t_end - marks.get("t", t0))
    frames = done.size - 1 if done.size >= 2 else daemon.stats.frames - marks.get("frames", 0)
    t_rss = np.array([t for t, _ in rss])
    v_rss = np.array([v for _, v in rss])
    after = t_rss >= warmup_s
    growth, slope = float("nan"), float("nan")
    if after.sum() >= 4:
        vs, ts = v_rss[after], t_rss[after]
        k = max(1, len(vs) // 5)
        growth = float(np.median(vs[-k:]) - np.median(vs[:k]))
        slope = float(np.polyfit(ts, vs, 1)[0]) if np.ptp(ts) > 0 else float("nan")
    stages = {name: stats_ms(stage[:n][mask, j]) for j, name in enumerate(stage_names)}
    stages["frame_to_message"] = stats_ms(lat)
    return {
        "enhancer": enhancer, "backend": backend, "pipeline_build_s": build_s, "target_fps": fps,
        "hover": hover, "frames_still": summary["frames_still"], "frames": summary["frames"],
        "measured_s": window_s, "warmup_s": warmup_s,
        "fps": frames / window_s,
        "obstacle_distance_hz": meters["OBSTACLE_DISTANCE"].result()["rate_hz"],
        "frames_dropped": daemon._mailbox.dropped - marks.get("dropped", 0),
        "frames_late_at_source": source.late,
        "latency": stats_ms(lat), "stages": stages,
        "heartbeat": meters["HEARTBEAT"].result(), "distance_sensor": meters["DISTANCE_SENSOR"].result(),
        "rss_mb_start": float(v_rss[after][0]) if after.any() else None,
        "rss_mb_end": float(v_rss[-1]) if v_rss.size else None,
        "rss_growth_mb": growth, "rss_slope_mb_per_min": slope * 60.0,
        "rss_per_frame_bytes": slope * 2 ** 20 / max(1e-9, frames / window_s) if np.isfinite(slope) else None,
        "errors": summary["errors"], "violations": violations[:10],
        "tables_ahead": _tables_ahead(),
    }


def _tables_ahead() -> dict:
    """Where the geometry builds its tables ahead, with the worker's resident size when it is a process
    (not in the daemon's RSS above)."""
    from ... import geometry
    state = geometry.ahead_state()
    return {**state, "rss_mb": rss_mb(state["pid"]) if state["pid"] is not None else None}
