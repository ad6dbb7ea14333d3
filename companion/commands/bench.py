"""``companion bench``: is the per-frame path fast enough for the camera? Measured, not estimated.

Parts (docs/performance.md has the method and the latest figures):

full      the real daemon (``daemon.make_pipeline`` + ``Daemon`` + ``MavlinkLink``) over UDP on
          127.0.0.1 to the scripted fake autopilot, fed by a source that delivers pre-rendered
          simple-world frames at ``--fps`` (default 100), the fake reporting a slowly wobbling attitude
          as a hovering vehicle does: frames/s, frame-to-message latency (frame
          delivery -> OBSTACLE_DISTANCE written to the socket), per-stage times, RSS over the run, and the
          HEARTBEAT / DISTANCE_SENSOR rates and largest gaps as the fake autopilot receives them.
model     the study's depth model (``paper-depth``) at the bench resolution: plain eager fp32 and the
          backend ``companion.enhance.fast`` picks, side by side in this process (alternating calls),
          speed-up and the largest depth difference in cm; and the fp32 ceiling: the model's GFLOP, the
          CPU's measured sgemm peak, hence the largest speed-up a direct fp32 convolution could reach.
geometry  ``geometry.obstacle_distances_cm`` over every pixel with the attitude unchanged (per-pixel tables
          reused) and with a new attitude every frame (tables rebuilt, as in flight), and, in the same
          run, the common companion script's band loop (``geometry.band_loop_distances_cm``).
uvc       the uvc source's own stereo matcher (``companion.stereo``, configured as ``UvcSource`` does)
          at 640x360 on the Middlebury TRAIN scenes: frames/s, coverage and error against ground truth.
          The scenes are ``--middlebury DIR``, else the middlebury2014 set through the data resolver
          (companion/datasets.py); without them this part reports the fetch command and the rest runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

from ..datasets import find_set
from ..errors import ConfigError, DataError, ModelError

RESOLUTIONS = {"640x360": (640, 360), "vga": (640, 480), "hd720": (1280, 720)}
PARTS = ("full", "model", "geometry", "uvc", "fusion")


# --- environment ---------------------------------------------------------------------------------
def environment() -> dict:
    """What the numbers were measured on: CPU, cores, threads, load, versions, git commit."""
    import cv2
    import torch
    from ..enhance.fast import cpu_has_bf16, cpu_info
    from ..realtime import allocator_state
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                    text=True, cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    return {"cpu": cpu_info()[0], "cores": os.cpu_count(), "bf16_hardware": cpu_has_bf16(),
            "torch_threads": torch.get_num_threads(), "opencv_threads": cv2.getNumThreads(),
            "torch": torch.__version__, "opencv": cv2.__version__, "cuda": torch.cuda.is_available(),
            "git_commit": commit, "git_dirty": dirty, "load_1min_start": round(os.getloadavg()[0], 2),
            "allocator": allocator_state()}


def host_speed(repeats: int = 7) -> dict:
    """A fixed workload timed, fastest and median of ``repeats``: 20 numpy passes over a 640x360 float32
    image (memory and vector units) and 100,000 turns of a Python loop (the interpreter). Taken at the
    start and at the end of a run, it shows what the load average cannot on a shared virtual machine:
    a host whose cores were slower for a while (on the AMD EPYC the same code ran up to 2x slower at
    load 0.4). Compare it between runs; within a run a large change means the figures straddle one."""
    a = np.random.default_rng(0).random((360, 640), dtype=np.float32)
    b = np.empty_like(a)
    vec, py = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(10):
            np.multiply(a, 1.0001, out=b)
            np.sqrt(b, out=b)
        t1 = time.perf_counter()
        acc = 0
        for i in range(100_000):
            acc += i
        t2 = time.perf_counter()
        vec.append((t1 - t0) * 1e3)
        py.append((t2 - t1) * 1e3)
    return {"numpy_ms": {"min": min(vec), "p50": float(np.median(vec))},
            "python_ms": {"min": min(py), "p50": float(np.median(py))}}


def rss_mb(pid: int | str = "self") -> float:
    """Resident set size of this process (or of ``pid``) in MiB (Linux /proc; NaN elsewhere)."""
    try:
        with open(f"/proc/{pid}/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError, IndexError):
        return float("nan")


def stats_ms(values) -> dict:
    """median, p99, spread (IQR and min..max) of a list of milliseconds."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "iqr_ms": None, "min_ms": None, "max_ms": None}
    q1, q3 = np.percentile(a, [25, 75])
    return {"n": int(a.size), "p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "iqr_ms": float(q3 - q1), "min_ms": float(a.min()), "max_ms": float(a.max())}


# --- simulated frames ----------------------------------------------------------------------------
def bench_intrinsics(width: int, height: int):
    from sitl.simple_world import ZED_640x360
    from ..frame import Intrinsics
    k = ZED_640x360
    s = width / 640.0
    return Intrinsics(fx=k.fx * s, fy=k.fy * s, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width,
                      height=height, baseline_m=k.baseline_m)


def prerender(width: int, height: int, n: int = 32, fps: float = 100.0):
    """``n`` simple-world depth frames (float32 HxW metres) and one textured grey pair (uint8)."""
    from sitl.simple_world import SimpleWorld
    from ..enhance.fast import check_frame
    world = SimpleWorld(bench_intrinsics(width, height))
    depths = [world.camera_depth_m(i / fps, i) for i in range(n)]
    _, left, right = check_frame(height, width)
    return world.intrinsics, depths, left, right


class PrerenderedSource:
    """Depth source protocol over pre-rendered frames, paced at ``fps`` by ``clock``.

    Rendering costs nothing during the run, so the bench measures the daemon, not the simulator.
    ``t_s`` is the delivery time: latency counts from the moment a frame exists.
    """

    name = "bench-prerendered"

    def __init__(self, intrinsics, depths, left=None, right=None, fps: float = 100.0, clock=time.monotonic,
                 mount=None, sleep=time.sleep):
        from ..frame import Mount
        self.intrinsics, self.depths, self.left, self.right = intrinsics, depths, left, right
        self.period_s, self.clock, self.sleep = 1.0 / fps, clock, sleep
        self.mount = mount or Mount(x_m=0.1)
        self.seq, self._next_s = 0, None
        self.late = 0          # frames delivered more than one period late (the reader was busy)

    def open(self) -> None:
        self._next_s = self.clock()

    def read(self, timeout_s: float):
        from ..frame import DepthFrame
        wait = self._next_s - self.clock()
        if wait > timeout_s:
            self.sleep(timeout_s)
            return None
        if wait > 0:
            self.sleep(wait)
        t_s = self.clock()
        if t_s - self._next_s > self.period_s:
            self.late += 1
        self._next_s = max(self._next_s + self.period_s, t_s - self.period_s)
        self.seq += 1
        return DepthFrame(t_s=t_s, depth_m=self.depths[self.seq % len(self.depths)], intrinsics=self.intrinsics,
                          mount=self.mount, source=self.name, seq=self.seq, left_grey=self.left,
                          right_grey=self.right)

    def close(self) -> None:
        pass


# --- part 1: the full path -----------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def resolve_enhancer(name: str, weights_dir: str) -> tuple[str, str | None]:
    """(enhancer name to run, note). 'default' resolves through the model manifest; when no model is
    shipped yet the bench says so and runs 'none' instead of failing."""
    from ..config import EnhancerConfig
    from ..enhance import default_name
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
    from ..config import load_config
    from .. import geometry
    from ..daemon import Daemon, make_pipeline
    from ..link import MavlinkLink
    from ..sources import open_range_source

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
    from .. import geometry
    state = geometry.ahead_state()
    return {**state, "rss_mb": rss_mb(state["pid"]) if state["pid"] is not None else None}


# --- part 2: the depth model ---------------------------------------------------------------------
def load_paper_depth(weights_dir: str):
    """(model, weights note): the shipped paper-depth weights, or seeded untrained ones when none ship."""
    import torch
    from torch import nn
    from ..config import EnhancerConfig
    from ..enhance import weights_folder
    from ..enhance.models import PaperDepth
    from ..enhance.weights import load_weights, read_manifest
    model = PaperDepth()
    folder = weights_folder(EnhancerConfig(weights_dir=weights_dir))
    try:
        entry = read_manifest(folder)["models"].get("paper-depth")
    except ModelError:
        entry = None
    if entry is not None:
        load_weights(model, "paper-depth", folder / entry["file"], entry.get("sha256"))
        return model.eval(), f"{folder / entry['file']}"
    # Untrained but with non-trivial batch-norm statistics, so folding is exercised for real.
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=gen) * 0.4 - 0.2)
                m.running_var.copy_(torch.rand(m.num_features, generator=gen) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=gen) * 0.2 - 0.1)
    return model.eval(), f"no paper-depth weights in '{folder}': seeded untrained weights (speed is the same)"


def conv_flop(model, height: int, width: int) -> float:
    """Floating-point operations (2 per multiply-add) of one forward pass of ``model``'s Conv2d layers on
    an ``height`` x ``width`` input, for networks whose convolutions keep the spatial size (the study's)."""
    from torch import nn
    flop = 0.0
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            if m.stride != (1, 1):
                raise ValueError("conv_flop: only stride-1, size-keeping convolutions are counted")
            kh, kw = m.kernel_size
            flop += 2.0 * m.in_channels * m.out_channels * kh * kw * height * width / m.groups
    return flop


def fp32_peak_gflops(size: int = 1024, budget_s: float = 0.6) -> dict:
    """This CPU's attainable float32 rate with torch's threads: the best of repeated ``size`` x ``size``
    matrix products (MKL's sgemm, which runs close to the FMA units' peak). A convolution computed
    directly cannot run faster, so it bounds what any fp32 backend can gain over eager."""
    import torch
    a = torch.randn(size, size)
    b = torch.randn(size, size)
    out = torch.empty(size, size)
    for _ in range(3):
        torch.mm(a, b, out=out)
    best, runs, t_end = float("inf"), 0, time.perf_counter() + budget_s
    while runs < 5 or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        best = min(best, time.perf_counter() - t0)
        runs += 1
    return {"gflops": 2.0 * size ** 3 / best / 1e9, "size": size, "runs": runs, "threads": torch.get_num_threads()}


def roofline(model, height: int, width: int, eager_ms: float, fast_ms: float) -> dict:
    """What the CPU's fp32 peak allows: the model's work, the rate eager and the fast backend reach, and
    the largest speed-up over eager that a direct fp32 convolution could reach even at the peak.

    The peak is a best case (the fastest of many products), so the times given should be best cases
    too (each one's fastest call): on a host whose speed varies, a median taken in a slow spell against
    a peak caught in a fast one would overstate the bound."""
    gflop = conv_flop(model, height, width) / 1e9
    peak = fp32_peak_gflops()
    floor_ms = gflop / peak["gflops"] * 1e3
    return {"model_gflop": gflop, "peak_gflops": peak["gflops"], "peak": peak, "floor_ms": floor_ms,
            "eager_gflops": gflop / eager_ms * 1e3, "fast_gflops": gflop / fast_ms * 1e3,
            "fast_share_of_peak": floor_ms / fast_ms, "speedup_bound": eager_ms / floor_ms}


def bench_model(width: int, height: int, weights_dir: str, repeats: int = 30) -> dict:
    """Eager fp32 vs the chosen fast backend for paper-depth, alternating calls in this process."""
    import torch
    from ..enhance import fast
    model, note = load_paper_depth(weights_dir)
    device = torch.device("cpu")
    t = time.perf_counter()
    chosen = fast.accelerate("paper-depth", model, device, size=(height, width))
    select_s = time.perf_counter() - t
    eager = fast.build_backend("eager", "paper-depth", model, device)
    intr, depths, left, right = prerender(width, height, n=8)
    frames = [fast.check_frame(height, width)[0], *depths]
    errs = {}
    for name in fast.candidates("paper-depth", device):
        b = chosen if name == chosen.name else fast.build_backend(name, "paper-depth", model, device)
        worst = 0.0
        for d in frames:
            inputs = fast.model_inputs("paper-depth", d)
            worst = max(worst, fast.max_error_cm(fast.depth_of("paper-depth", eager(*inputs), inputs),
                                                 fast.depth_of("paper-depth", b(*inputs), inputs)))
        errs[name] = worst
    inputs = fast.model_inputs("paper-depth", depths[0])
    for _ in range(3):
        eager(*inputs)
        chosen(*inputs)
    te, tf, ce, cf = [], [], [], []
    for _ in range(repeats):                 # alternating: both see the same machine load
        c0, t0 = time.process_time(), time.perf_counter()
        eager(*inputs)
        c1, t1 = time.process_time(), time.perf_counter()
        chosen(*inputs)
        c2, t2 = time.process_time(), time.perf_counter()
        te.append((t1 - t0) * 1e3)
        tf.append((t2 - t1) * 1e3)
        ce.append((c1 - c0) * 1e3)           # CPU time of all threads: far less sensitive to load
        cf.append((c2 - c1) * 1e3)
    se, sf = stats_ms(te), stats_ms(tf)
    # The whole enhance() call (inputs, model, confidence, threshold) both ways, for the record.
    from ..config import EnhancerConfig
    from ..enhance import LearnedEnhancer
    from ..frame import DepthFrame, Mount
    cfg_e = EnhancerConfig(device="cpu", backend="eager")
    enh_e = LearnedEnhancer("paper-depth", cfg_e, model=model)
    enh_f = LearnedEnhancer("paper-depth", EnhancerConfig(device="cpu", backend=chosen.name), model=model)
    frame = DepthFrame(0.0, depths[0], intr, Mount())
    ee, ef = [], []
    for _ in range(max(5, repeats // 3)):
        t0 = time.perf_counter()
        enh_e.enhance(frame)
        t1 = time.perf_counter()
        enh_f.enhance(frame)
        t2 = time.perf_counter()
        ee.append((t1 - t0) * 1e3)
        ef.append((t2 - t1) * 1e3)
    return {"weights": note, "backend": chosen.name, "selection": chosen.report, "selection_s": select_s,
            "eager": se, "fast": sf, "speedup": se["p50_ms"] / sf["p50_ms"],
            "roofline": roofline(model, height, width, se["min_ms"], sf["min_ms"]),
            "eager_cpu": stats_ms(ce), "fast_cpu": stats_ms(cf), "speedup_cpu_time": float(np.median(ce) / np.median(cf)),
            "max_error_cm": errs[chosen.name], "max_error_cm_by_backend": errs,
            "error_frames": len(frames), "enhance_eager": stats_ms(ee), "enhance_fast": stats_ms(ef),
            "enhance_speedup": float(np.median(ee) / np.median(ef))}


# --- part 3: geometry ----------------------------------------------------------------------------
def bench_geometry(width: int, height: int, repeats: int = 200) -> dict:
    from ..config import ObstacleConfig
    from ..frame import Mount
    from .. import geometry
    intr, depths, _, _ = prerender(width, height, n=4)
    cfg = ObstacleConfig()
    mount = Mount(x_m=0.1)
    layout = geometry.make_layout("fov", [(intr, mount)])
    roll, pitch = 0.02, -0.05
    for d in depths:
        geometry.obstacle_distances_cm(d, intr, mount, roll, pitch, layout, cfg)
        geometry.band_loop_distances_cm(d, intr, pitch, cfg)
    # Cached: the same attitude every frame (the per-pixel tables are reused). New attitude: roll
    # changes by 0.001 degrees each frame, as it does in flight, so the tables (bearing, range per
    # metre, band limit per pixel) are rebuilt every frame.
    tg, tn, tb = [], [], []
    for i in range(repeats):
        d = depths[i % len(depths)]
        t0 = time.perf_counter()
        geometry.obstacle_distances_cm(d, intr, mount, roll, pitch, layout, cfg)
        t1 = time.perf_counter()
        geometry.obstacle_distances_cm(d, intr, mount, roll + 1.7e-5 * (i + 1), pitch, layout, cfg)
        t2 = time.perf_counter()
        geometry.band_loop_distances_cm(d, intr, pitch, cfg)
        t3 = time.perf_counter()
        tg.append((t1 - t0) * 1e3)
        tn.append((t2 - t1) * 1e3)
        tb.append((t3 - t2) * 1e3)
    return {"pixels": width * height, "geometry": stats_ms(tg), "geometry_new_attitude": stats_ms(tn),
            "band_loop": stats_ms(tb)}


# --- part 4: the uvc source's stereo matcher -----------------------------------------------------
def _fit_640x360(img: np.ndarray, scale: float, interpolation) -> np.ndarray:
    import cv2
    h, w = img.shape[:2]
    out = cv2.resize(img, (640, int(round(h * scale))), interpolation=interpolation)
    rows = out.shape[0]
    if rows >= 360:
        top = (rows - 360) // 2
        return out[top:top + 360]
    pad = np.zeros((360 - rows,) + out.shape[1:], out.dtype)
    if out.dtype.kind == "f":
        pad[:] = np.inf
    return np.concatenate([out, pad])


def middlebury_640x360(root: Path, scenes=None):
    """Yield (scene, left_u8, right_u8, gt_disp_px at 640 width (inf unknown), scale, calib) for ``scenes``
    (default: the TRAIN scenes; the bench never measures on the test split)."""
    import cv2
    from sitl.dataset import MIDDLEBURY_TRAIN, read_middlebury_calib, read_pfm
    for scene in (MIDDLEBURY_TRAIN if scenes is None else scenes):
        folder = root / scene
        if not (folder / "im0.png").is_file():
            continue
        calib = read_middlebury_calib(folder / "calib.txt")
        left = cv2.imread(str(folder / "im0.png"), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(folder / "im1.png"), cv2.IMREAD_GRAYSCALE)
        gt = read_pfm(folder / "disp0GT.pfm").astype(np.float32)
        s = 640.0 / left.shape[1]
        gt = np.where(np.isfinite(gt), gt * s, np.inf).astype(np.float32)
        yield (scene, _fit_640x360(left, s, cv2.INTER_AREA), _fit_640x360(right, s, cv2.INTER_AREA),
               _fit_640x360(gt, s, cv2.INTER_NEAREST), s, calib)


def uvc_params(**override):
    """MatcherParams exactly as UvcSource builds them from the default camera config."""
    import dataclasses
    from ..config import CameraConfig
    from ..sources.uvc import matcher_params
    cam = dataclasses.replace(CameraConfig(), **override)
    return cam, matcher_params(cam)


def subpixel_bias(frac: np.ndarray, signed_px: np.ndarray, bins: int = 5) -> float:
    """Pixel locking: the largest |median disparity error| over bins of the true disparity's fractional
    part (0 for an unbiased matcher; OpenCV's parabola fit gives 0.1-0.2 px)."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    meds = [np.median(signed_px[(frac >= a) & (frac < b)]) for a, b in zip(edges[:-1], edges[1:])
            if np.any((frac >= a) & (frac < b))]
    return float(max(abs(m) for m in meds)) if meds else float("nan")


def bench_uvc(root: Path, repeats: int = 20, variants=(("default", {}), ("subpixel=sgbm", {"subpixel": "sgbm"}),
                                                         ("no texture test", {"subpixel": "sgbm", "texture_excess": 0.0}),
                                                         ("bm", {"stereo_matcher": "bm"}),
                                                         ("match_scale=2", {"match_scale": 2}))) -> dict:
    import cv2
    from ..stereo import StereoMatcher
    scenes = list(middlebury_640x360(root))
    if not scenes:
        return {"error": f"no Middlebury TRAIN scenes under '{root}' (--middlebury DIR)"}
    out = {"scenes": [s[0] for s in scenes], "size": "640x360", "variants": {}}
    for label, override in variants:
        cam, params = uvc_params(**override)
        matcher = StereoMatcher(params)
        k = cam.match_scale
        times, cover, epe, bad2, in_range, frac, signed = [], [], [], [], [], [], []
        for scene, left, right, gt, _s, _calib in scenes:
            def match():
                if k == 1:
                    return matcher.disparity(left, right)
                dl = cv2.resize(left, (640 // k, 360 // k), interpolation=cv2.INTER_AREA)
                dr = cv2.resize(right, (640 // k, 360 // k), interpolation=cv2.INTER_AREA)
                return cv2.resize(matcher.disparity(dl, dr), (640, 360), interpolation=cv2.INTER_NEAREST) * k
            disp = match()
            for _ in range(max(1, repeats // len(scenes))):
                t0 = time.perf_counter()
                match()
                times.append((time.perf_counter() - t0) * 1e3)
            has = np.isfinite(gt) & (gt > 0)
            got = has & np.isfinite(disp) & (disp > 0)
            cover.append(got.sum() / max(1, has.sum()))
            err = np.abs(disp[got] - gt[got])
            inl = err < 2.0
            frac.append(gt[got][inl] % 1.0)
            signed.append((disp[got] - gt[got])[inl])
            epe.append(float(err.mean()) if err.size else float("nan"))
            bad2.append(float((err > 2.0).mean()) if err.size else float("nan"))
            in_range.append(float((gt[has] < params.num_disparities).mean()))
        st = stats_ms(times)
        bias = subpixel_bias(np.concatenate(frac), np.concatenate(signed))
        out["variants"][label] = {"matcher": params.matcher, "num_disparities": params.num_disparities,
                                  "block_size": params.block_size, "match_scale": k,
                                  "time": st, "fps": 1000.0 / st["p50_ms"],
                                  "coverage": float(np.mean(cover)), "epe_px": float(np.nanmean(epe)),
                                  "bad2": float(np.nanmean(bad2)),
                                  "inlier_median_px": float(np.median(np.abs(np.concatenate(signed)))),
                                  "subpixel_bias_px": bias,
                                  "gt_within_search_range": float(np.mean(in_range))}
    return out


# --- part 5: the fusion with the ground in view ----------------------------------------------------
FUSION_LUX = (300.0, 3.0, 0.3)


FIT_HZ_SHOWN = 40.0


def _restamped(inputs, fps: float, t0_s: float = 0.0):
    """The same frames, laser samples and attitudes, timed as a camera running at ``fps`` from ``t0_s``."""
    import dataclasses
    for i, (frame, sample, attitude, now_s, truth) in enumerate(inputs):
        t = t0_s + i / fps
        yield (dataclasses.replace(frame, t_s=t), dataclasses.replace(sample, t_s=t),
               dataclasses.replace(attitude, t_s=t), t + (now_s - frame.t_s), truth)


def _await_table_process(shape: tuple[int, int], timeout_s: float = 10.0) -> None:
    """Start the geometry's table process for ``shape`` (as make_pipeline does) and wait up to
    ``timeout_s`` for it: in flight it has been running since start-up, so its own start (0.3 s of a
    core) is not the path's cost."""
    from .. import geometry
    geometry.start_table_process(shape)
    deadline = time.monotonic() + timeout_s
    while geometry.ahead_state()["where"] == "thread" and time.monotonic() < deadline:
        time.sleep(0.05)


def bench_fusion(width: int, height: int, lux_levels=FUSION_LUX, frames: int = 16, passes: int = 3,
                 fps: float = 100.0, fit_hz: float = FIT_HZ_SHOWN) -> dict:
    """``ScaleFusion.update`` on the fusion measurements' yard flight (sitl.measure.fusion_inputs: the
    simulated ZED, depth 10 % long, the laser pointing down), where the ground is in view and fitted on
    every frame: what the fusion costs in flight. The full-path part's frames (a wall close ahead) are
    rarely fitted. Then the same frames timed as a ``fps`` camera with ``fusion.fit_hz = fit_hz``
    (the ground fitted on about one frame in three at 100 frames/s): mean, median and p99 per frame.
    And the whole ``Pipeline.on_frame`` on them (the default enhancer ``none``, the fusion fitting every
    frame, the geometry with its tables built beside it, the message encoded): the per-frame path in
    flight with the ground in view, which the full part's scene does not show.
    Rendering is not timed; each pass starts a fresh filter."""
    from sitl.measure import fusion_inputs
    from .. import geometry
    from ..config import CameraConfig, FusionConfig, RangefinderConfig, load_config
    from ..daemon import make_pipeline
    from ..fusion import ScaleFusion
    out = {"scene": "yard flight (sitl.measure.fusion_inputs), camera scale 1.10", "frames": frames,
           "passes": passes, "rated": {"fps": fps, "fit_hz": fit_hz}, "lux": {}}

    def timed(inputs, cfg):
        times, fitted = [], 0
        for _ in range(passes):
            fusion = ScaleFusion(cfg, RangefinderConfig(), CameraConfig())
            for frame, sample, attitude, now_s, _truth in inputs:
                t0 = time.perf_counter()
                res = fusion.update(frame, sample, attitude, now_s)
                times.append((time.perf_counter() - t0) * 1e3)
                fitted += res.raw_scale is not None
        return {**stats_ms(times), "mean_ms": float(np.mean(times)), "fitted_share": fitted / (frames * passes)}

    def path(inputs):
        # Built as the daemon builds it; the laser is the simulated one whose samples the flight carries.
        cfg, times = load_config(None, {"rangefinder.source": "sim", "fusion.fit_hz": 0.0}), []
        _await_table_process((height, width))
        for _ in range(passes):
            geometry.clear_cache()
            pipe = make_pipeline(cfg)
            for frame, sample, attitude, now_s, _truth in inputs:
                t0 = time.perf_counter()
                res = pipe.on_frame(frame, attitude, sample, now_s)
                times.append((time.perf_counter() - t0) * 1e3)
                if res.refused:
                    raise RuntimeError(f"bench fusion: the pipeline refused a frame: {res.refused}")
        st = stats_ms(times)
        return {**st, "fps": 1000.0 / st["p50_ms"]}
    for lux in lux_levels:
        inputs = list(fusion_inputs(1.10, 0.0, lux, frames, 15.0, f"{width}x{height}", seed=0))
        every = timed(inputs, FusionConfig(fit_hz=0.0))
        rated = timed(list(_restamped(inputs, fps)), FusionConfig(fit_hz=fit_hz))
        # Capture times from 1 s: the pipeline refuses a frame stamped 0 (not a real clock).
        whole = path(list(_restamped(inputs, 15.0, t0_s=1.0)))
        out["lux"][f"{lux:g}"] = {**every, "rated": rated, "path": whole,
                                  "measured_share": float(np.mean([np.isfinite(f.depth_m).mean()
                                                                   for f, *_ in inputs]))}
    return out


# --- report --------------------------------------------------------------------------------------
def _f(v, fmt="{:.2f}"):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def flat_summary(res: dict) -> dict:
    """The headline keys (docs/performance.md) next to the detailed sections."""
    full, model, geo, uvc, fus = (res.get(k) or {} for k in PARTS)
    default_uvc = (uvc.get("variants") or {}).get("default", {})
    return {
        "cpu": res["env"]["cpu"], "resolution": res["resolution"],
        "fps": full.get("fps"), "latency_p50_ms": (full.get("latency") or {}).get("p50_ms"),
        "latency_p99_ms": (full.get("latency") or {}).get("p99_ms"),
        "model_speedup": model.get("speedup"), "model_max_error_cm": model.get("max_error_cm"),
        "model_speedup_bound_fp32": (model.get("roofline") or {}).get("speedup_bound"),
        "geometry_p50_ms": (geo.get("geometry") or {}).get("p50_ms"),
        "geometry_new_attitude_p50_ms": (geo.get("geometry_new_attitude") or {}).get("p50_ms"),
        "band_loop_p50_ms": (geo.get("band_loop") or {}).get("p50_ms"),
        "uvc_match_fps": default_uvc.get("fps"),
        "rss_growth_mb": full.get("rss_growth_mb"),
        "fusion_ground_p50_ms": {lux: v["p50_ms"] for lux, v in (fus.get("lux") or {}).items()} or None,
        "fusion_fit_rate_mean_ms": {lux: v["rated"]["mean_ms"] for lux, v in (fus.get("lux") or {}).items()
                                    if v.get("rated")} or None,
        "path_ground_fitted_p50_ms": {lux: v["path"]["p50_ms"] for lux, v in (fus.get("lux") or {}).items()
                                      if v.get("path")} or None,
        "stages": {k: {"p50_ms": v["p50_ms"], "p99_ms": v["p99_ms"]} for k, v in (full.get("stages") or {}).items()},
    }


def _ahead_line(ahead: dict | None) -> str:
    if not ahead:
        return "  geometry tables built ahead: -"
    if ahead["where"] == "process":
        return (f"  geometry tables built ahead in process {ahead['pid']} (its RSS "
                f"{_f(ahead['rss_mb'], '{:.0f}')} MiB, not in the daemon's below)")
    return f"  geometry tables built ahead: {ahead['where']}"


def table(res: dict) -> str:
    env, s = res["env"], res["summary"]
    lines = [f"companion bench  {res['resolution']}  CPU {env['cpu']} ({env['cores']} cores, torch threads "
             f"{env['torch_threads']}, bf16 hardware {env['bf16_hardware']})  commit {env['git_commit']}"
             f"{' (dirty)' if env['git_dirty'] else ''}  load {env['load_1min_start']} -> {env.get('load_1min_end')}",
             f"allocator: {env.get('allocator')}"]
    hs0, hs1 = env.get("host_speed_start"), env.get("host_speed_end")
    if hs0 and hs1:
        lines.append(f"host speed (fixed workload, median ms; lower is faster): numpy {hs0['numpy_ms']['p50']:.2f} -> "
                     f"{hs1['numpy_ms']['p50']:.2f}, python {hs0['python_ms']['p50']:.2f} -> {hs1['python_ms']['p50']:.2f}")
        slow = max(hs1[k]["p50"] / hs0[k]["p50"] for k in ("numpy_ms", "python_ms"))
        fast = min(hs1[k]["p50"] / hs0[k]["p50"] for k in ("numpy_ms", "python_ms"))
        if slow > 1.25 or fast < 0.8:
            lines.append("WARNING: the host's own speed changed by more than 25 % during the run (the fixed "
                         "workload above): its figures straddle a faster and a slower spell")
    lines.append("")
    load = env["load_1min_start"]      # before the bench itself loads the CPU
    if env["cores"] and load > env["cores"] / 2:
        lines += [f"WARNING: load average {load:.1f} on {env['cores']} cores before the bench started: other "
                  f"processes shared the CPU, so these times are not representative (docs/performance.md)", ""]
    full = res.get("full")
    if full:
        lines += [f"full path (real daemon, UDP to fake autopilot, enhancer '{full['enhancer']}'"
                  f"{', backend ' + full['backend']['chosen'] if full.get('backend') else ''}"
                  f"{', hovering: ' + str(full['frames_still']) + ' of ' + str(full['frames']) + ' frames still' if full.get('hover') else ''}), "
                  f"{full['measured_s']:.1f} s after {full['warmup_s']:.0f} s warm-up:",
                  f"  frames/s {_f(full['fps'], '{:.1f}')} (source {full['target_fps']:.0f}), OBSTACLE_DISTANCE "
                  f"{_f(full['obstacle_distance_hz'], '{:.1f}')} Hz, dropped {full['frames_dropped']}",
                  f"  HEARTBEAT {_f(full['heartbeat']['rate_hz'])} Hz (max gap {_f(full['heartbeat']['max_gap_ms'], '{:.0f}')}"
                  f" ms), DISTANCE_SENSOR {_f(full['distance_sensor']['rate_hz'], '{:.1f}')} Hz (max gap "
                  f"{_f(full['distance_sensor']['max_gap_ms'], '{:.0f}')} ms)",
                  _ahead_line(full.get("tables_ahead")),
                  f"  RSS {_f(full['rss_mb_start'], '{:.1f}')} -> {_f(full['rss_mb_end'], '{:.1f}')} MiB, growth "
                  f"{_f(full['rss_growth_mb'])} MiB ({_f(full['rss_per_frame_bytes'], '{:.1f}')} B/frame)",
                  "", f"  {'stage':18s} {'p50 ms':>8s} {'p99 ms':>8s} {'IQR ms':>8s} {'max ms':>8s}"]
        for name, st in full["stages"].items():
            lines.append(f"  {name:18s} {_f(st['p50_ms']):>8s} {_f(st['p99_ms']):>8s} {_f(st['iqr_ms']):>8s} "
                         f"{_f(st['max_ms']):>8s}")
        if full.get("note"):
            lines.append(f"  note: {full['note']}")
        lines.append("")
    m = res.get("model")
    if m:
        lines += [f"paper-depth at {res['resolution']} ({m['weights']}):",
                  f"  eager fp32 {_f(m['eager']['p50_ms'])} ms (p99 {_f(m['eager']['p99_ms'])}), "
                  f"{m['backend']} {_f(m['fast']['p50_ms'])} ms (p99 {_f(m['fast']['p99_ms'])}): x{_f(m['speedup'])}, "
                  f"max depth difference {_f(m['max_error_cm'], '{:.3f}')} cm over {m['error_frames']} frames",
                  f"  CPU time per call (all threads): eager {_f(m['eager_cpu']['p50_ms'])} ms, {m['backend']} "
                  f"{_f(m['fast_cpu']['p50_ms'])} ms: x{_f(m['speedup_cpu_time'])}; other backends' largest "
                  f"difference: " + ", ".join(f"{k} {v:.3f} cm" for k, v in m["max_error_cm_by_backend"].items()),
                  f"  whole enhance(): eager {_f(m['enhance_eager']['p50_ms'])} ms, {m['backend']} "
                  f"{_f(m['enhance_fast']['p50_ms'])} ms: x{_f(m['enhance_speedup'])}"]
        r = m.get("roofline")
        if r:
            lines.append(f"  fp32 ceiling: {_f(r['model_gflop'], '{:.3f}')} GFLOP a frame; this CPU's sgemm peak "
                         f"{_f(r['peak_gflops'], '{:.1f}')} GFLOP/s ({r['peak']['threads']} threads) -> at least "
                         f"{_f(r['floor_ms'])} ms for any direct fp32 convolution, so at most x{_f(r['speedup_bound'])} "
                         f"over eager's fastest call ({_f(r['eager_gflops'], '{:.1f}')} GFLOP/s); {m['backend']}'s "
                         f"fastest runs at {_f(r['fast_gflops'], '{:.1f}')} GFLOP/s, "
                         f"{100 * r['fast_share_of_peak']:.0f} % of that peak")
        lines.append("")
    g = res.get("geometry")
    if g:
        lines += [f"geometry over {g['pixels']} pixels: {_f(g['geometry']['p50_ms'])} ms median "
                  f"(p99 {_f(g['geometry']['p99_ms'])}) with the attitude unchanged; "
                  f"{_f(g['geometry_new_attitude']['p50_ms'])} ms (p99 {_f(g['geometry_new_attitude']['p99_ms'])}) "
                  f"with a new attitude every frame, as in flight; band loop {_f(g['band_loop']['p50_ms'])} ms "
                  f"(p99 {_f(g['band_loop']['p99_ms'])})", ""]
    u = res.get("uvc")
    if u:
        if "error" in u:
            lines += [f"uvc matcher: {u['error']}", ""]
        else:
            lines.append(f"uvc stereo matcher at 640x360, Middlebury TRAIN ({len(u['scenes'])} scenes):")
            for label, v in u["variants"].items():
                lines.append(f"  {label:14s} {v['matcher']} {v['num_disparities']} disp, block {v['block_size']}: "
                             f"{_f(v['fps'], '{:.1f}')} fps ({_f(v['time']['p50_ms'])} ms), coverage "
                             f"{100 * v['coverage']:.1f} %, EPE {_f(v['epe_px'])} px, bad-2px {100 * v['bad2']:.1f} %, "
                             f"inliers' median error {_f(v['inlier_median_px'], '{:.3f}')} px, sub-pixel bias "
                             f"{_f(v['subpixel_bias_px'], '{:.3f}')} px")
            lines.append("  (inliers: errors under 2 px; sub-pixel bias: the largest median error over bins of the "
                         "true disparity's fractional part)")
            lines.append(f"  (ground truth within the search range: "
                         f"{100 * u['variants']['default']['gt_within_search_range']:.0f} % of pixels)")
            lines.append("")
    fus = res.get("fusion")
    if fus:
        lines.append(f"fusion with the ground in view ({fus['scene']}, {fus['frames']} frames x {fus['passes']}):")
        rated = fus.get("rated") or {}
        for lux, v in fus["lux"].items():
            lines.append(f"  {lux:>5s} lux: {_f(v['p50_ms'])} ms median (p99 {_f(v['p99_ms'])}), ground fitted on "
                         f"{100 * v['fitted_share']:.0f} % of frames, {100 * v['measured_share']:.0f} % of pixels with depth")
            if v.get("rated"):
                r = v["rated"]
                lines.append(f"             at {_f(rated.get('fps'), '{:.0f}')} frames/s with fusion.fit_hz = "
                             f"{_f(rated.get('fit_hz'), '{:g}')}: {_f(r['mean_ms'])} ms mean, {_f(r['p50_ms'])} "
                             f"median (p99 {_f(r['p99_ms'])}), fitted on {100 * r['fitted_share']:.0f} % of frames")
            if v.get("path"):
                w = v["path"]
                lines.append(f"             whole Pipeline.on_frame (fusion.fit_hz = 0): {_f(w['p50_ms'])} ms median "
                             f"(p99 {_f(w['p99_ms'])}), {_f(w['fps'], '{:.0f}')} frames/s")
        lines.append("")
    lines.append("headline: " + ", ".join(f"{k} {_f(v) if isinstance(v, float) else v}" for k, v in s.items()
                                         if k not in ("stages", "cpu")))
    return "\n".join(lines)


def run_bench(resolution: str = "640x360", duration_s: float = 20.0, warmup_s: float = 3.0,
              parts=PARTS, enhancer: str = "default", weights_dir: str = "", fps: float = 100.0,
              repeats: int = 30, middlebury: Path | None = None, progress=None, hover: bool = False) -> dict:
    if resolution not in RESOLUTIONS:
        raise ConfigError(f"--resolution {resolution!r}: one of {', '.join(RESOLUTIONS)}")
    bad = [p for p in parts if p not in PARTS]
    if bad:
        raise ConfigError(f"--parts {','.join(bad)}: choose from {', '.join(PARTS)}")
    width, height = RESOLUTIONS[resolution]
    uvc_root, uvc_error = None, None
    if "uvc" in parts:
        try:
            uvc_root = Path(middlebury) if middlebury else find_set("middlebury2014")
        except DataError as exc:
            if tuple(parts) == ("uvc",):
                raise                    # nothing else to measure: the one line is the answer
            uvc_error = str(exc)         # the other parts need no real data: measure them, say what is missing
    res: dict = {"resolution": resolution, "env": environment(), "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                                           time.gmtime())}
    res["env"]["host_speed_start"] = host_speed()
    if "full" in parts:
        name, note = resolve_enhancer(enhancer, weights_dir)
        res["full"] = bench_full(width, height, duration_s, warmup_s, name, weights_dir, fps, progress,
                                 hover=hover)
        if note:
            res["full"]["note"] = note
    if "model" in parts:
        res["model"] = bench_model(width, height, weights_dir, repeats)
    if "geometry" in parts:
        res["geometry"] = bench_geometry(width, height, repeats=max(20, repeats * 5))
    if "uvc" in parts:
        res["uvc"] = bench_uvc(uvc_root, repeats=max(10, repeats)) if uvc_root else {"error": uvc_error}
    if "fusion" in parts:
        res["fusion"] = bench_fusion(width, height)
    res["env"]["load_1min_end"] = round(os.getloadavg()[0], 2)
    res["env"]["host_speed_end"] = host_speed()
    res["summary"] = flat_summary(res)
    return res


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Measure the per-frame path: the real daemon at 100 frames/s over UDP (frames/s, latency, "
                     "per-stage times, memory, heartbeat and DISTANCE_SENSOR rates), the depth model against "
                     "plain fp32, obstacle geometry against the band loop, and the uvc stereo matcher on "
                     "Middlebury. Method: docs/performance.md.")
    p.add_argument("--json", metavar="OUT", help="write every number to this JSON file")
    p.add_argument("--resolution", default="640x360", choices=list(RESOLUTIONS), help="frame size (default 640x360)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S",
                   help="seconds of full-path measurement after the warm-up (default 20; 600 for the 10-minute "
                        "memory run)")
    p.add_argument("--warmup", type=float, default=3.0, metavar="S", help="unmeasured seconds first (default 3)")
    p.add_argument("--fps", type=float, default=100.0, help="frames/s the simulated camera delivers (default 100)")
    p.add_argument("--enhancer", default="default", help="enhancer for the full path (default: the shipped default)")
    p.add_argument("--hover", action="store_true",
                   help="full path with the vehicle hovering: the fake sends LOCAL_POSITION_NED at 0 m/s, so "
                        "consensus runs its hover stage (enhancer.hover)")
    p.add_argument("--weights-dir", default="", metavar="DIR", help="model weights folder (default: models/)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    p.add_argument("--repeats", type=int, default=30, help="timed repeats for model/geometry/uvc (default 30)")
    p.add_argument("--middlebury", metavar="DIR",
                   help="Middlebury 2014 folder for the uvc matcher quality (TRAIN scenes only; default: the "
                        "middlebury2014 data set, `companion data fetch --set middlebury2014`)")
    p.add_argument("--threads", type=int, default=0, metavar="N",
                   help="torch intra-op threads (default: torch's own choice, one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def run(args) -> int:
    import sys
    parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    if args.duration <= 0 or args.warmup < 0:
        raise ConfigError("--duration must be > 0 and --warmup >= 0")

    def progress(text):
        print(f"\r{text}   ", end="", file=sys.stderr, flush=True)
    res = run_bench(args.resolution, args.duration, args.warmup, parts, args.enhancer, args.weights_dir,
                    args.fps, args.repeats, args.middlebury, None if args.quiet else progress,
                    hover=args.hover)
    if not args.quiet:
        print(file=sys.stderr)
    print(table(res))
    if args.json:
        try:
            out = {**res["summary"], **{k: v for k, v in res.items() if k != "summary"}}
            Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
        except OSError as exc:
            raise ConfigError(f"--json '{args.json}' cannot be written: {exc.strerror}") from exc
    return 0
