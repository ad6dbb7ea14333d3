"""What the bench measures on and with: the host, summary statistics, pre-rendered simulated frames."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import numpy as np


def environment() -> dict:
    """What the numbers were measured on: CPU, cores, threads, load, versions, git commit."""
    import cv2
    import torch
    from ...enhance.fast import cpu_has_bf16, cpu_info
    from ...realtime import allocator_state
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


def bench_intrinsics(width: int, height: int):
    from sitl.simple_world import ZED_640x360
    from ...frame import Intrinsics
    k = ZED_640x360
    s = width / 640.0
    return Intrinsics(fx=k.fx * s, fy=k.fy * s, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width,
                      height=height, baseline_m=k.baseline_m)


def prerender(width: int, height: int, n: int = 32, fps: float = 100.0):
    """``n`` simple-world depth frames (float32 HxW metres) and one textured grey pair (uint8)."""
    from sitl.simple_world import SimpleWorld
    from ...enhance.fast import check_frame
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
        from ...frame import Mount
        self.intrinsics, self.depths, self.left, self.right = intrinsics, depths, left, right
        self.period_s, self.clock, self.sleep = 1.0 / fps, clock, sleep
        self.mount = mount or Mount(x_m=0.1)
        self.seq, self._next_s = 0, None
        self.late = 0          # frames delivered more than one period late (the reader was busy)

    def open(self) -> None:
        self._next_s = self.clock()

    def read(self, timeout_s: float):
        from ...frame import DepthFrame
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
