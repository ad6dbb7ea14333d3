"""The bench's ``model`` part: the study's depth model, eager fp32 against the fast backend, and the fp32 ceiling."""

from __future__ import annotations

import time

import numpy as np

from ...errors import ModelError
from .common import prerender, stats_ms


def load_paper_depth(weights_dir: str):
    """(model, weights note): the shipped paper-depth weights, or seeded untrained ones when none ship."""
    import torch
    from torch import nn
    from ...config import EnhancerConfig
    from ...enhance import weights_folder
    from ...enhance.models import PaperDepth
    from ...enhance.weights import load_weights, read_manifest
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
    from ...enhance import fast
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
    from ...config import EnhancerConfig
    from ...enhance import LearnedEnhancer
    from ...frame import DepthFrame, Mount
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
