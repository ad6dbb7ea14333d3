"""The bench's per-stage parts: ``geometry``, the ``uvc`` source's stereo matcher on Middlebury, and the
``fusion`` with the ground in view."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .common import prerender, stats_ms


def bench_geometry(width: int, height: int, repeats: int = 200) -> dict:
    from ...config import ObstacleConfig
    from ...frame import Mount
    from ... import geometry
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
    from ...config import CameraConfig
    from ...sources.uvc import matcher_params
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
    from ...stereo import StereoMatcher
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
    from ... import geometry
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
    from ... import geometry
    from ...config import CameraConfig, FusionConfig, RangefinderConfig, load_config
    from ...daemon import make_pipeline
    from ...fusion import ScaleFusion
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
