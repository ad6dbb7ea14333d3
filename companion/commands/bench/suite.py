"""The whole bench: the chosen parts in turn, with the environment and the headline numbers."""

from __future__ import annotations

import os
import time
from pathlib import Path

from ...datasets import find_set
from ...errors import ConfigError, DataError
from .common import environment, host_speed
from .full import bench_full, resolve_enhancer
from .model import bench_model
from .stages import bench_fusion, bench_geometry, bench_uvc


RESOLUTIONS = {"640x360": (640, 360), "vga": (640, 480), "hd720": (1280, 720)}
PARTS = ("full", "model", "geometry", "uvc", "fusion")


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
