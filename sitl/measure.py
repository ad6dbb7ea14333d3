"""Measurements for docs/simulation.md: simulator speed, simulated vs real ZED depth, wall stops.

    python -m sitl.measure fps        # frames per second at 640x360 (median of repeats)
    python -m sitl.measure zed        # statistics of the real ZED 2i sample vs simulated depth
    python -m sitl.measure wall       # approach-wall stopping distances at 0.1, 0.3, 3, 30 lux [--camera uvc]
    python -m sitl.measure fusion     # laser-scale fusion vs a camera scaled 10-20 % wrong (docs/hardware.md)
    python -m sitl.measure floor      # what any ground-referenced scale correction inherits from the camera
    python -m sitl.measure fitrate    # fusion at 100 frames/s: ground fitted every frame vs fusion.fit_hz 40
    python -m sitl.measure all --json OUT

``depth_stats`` is the yardstick for the comparison: hole fraction, the left band the matcher
cannot see, hole structure (connected components), edge behaviour (holes and "flying" in-between
values next to depth discontinuities) and noise growth with distance (robust high-pass residual per
depth bin, fitted as sigma = a * z^p, and the disparity noise it implies).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import statistics
import sys
import time

import cv2
import numpy as np

ZED_SAMPLE = str(Path(__file__).resolve().parents[2] / "shared" / "data" / "zed2i_depth_sample" / "zed_depth.npy")


def depth_stats(depth_m: np.ndarray, fx: float, baseline_m: float = 0.12) -> dict:
    """Statistics of one depth map (float HxW metres; NaN/inf = no depth)."""
    d = depth_m.astype(np.float32)
    valid = np.isfinite(d) & (d > 0)
    h, w = d.shape
    out = {"hole_fraction": round(float(1 - valid.mean()), 4)}
    col_holes = 1 - valid.mean(axis=0)
    band = 0
    while band < w and col_holes[band] > 0.9:
        band += 1
    out["left_band_px"] = band
    out["left_band_fraction_of_width"] = round(band / w, 4)
    holes = (~valid).astype(np.uint8)
    holes[:, :band] = 0
    n, _, st, _ = cv2.connectedComponentsWithStats(holes, connectivity=8)
    areas = st[1:, 4] if n > 1 else np.array([0])
    mpx = h * w / 1e6
    out["hole_components_per_mpx"] = round((n - 1) / mpx, 1)
    out["hole_pixels_in_blobs_over_0.1pct"] = round(float(areas[areas > 0.001 * h * w].sum() / max(areas.sum(), 1)), 3)
    # Fill holes for neighbourhood statistics with a large median of valid pixels only.
    filled = np.where(valid, d, np.nan)
    med = cv2.medianBlur(np.nan_to_num(filled, nan=0.0).astype(np.float32), 5)
    lo = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), np.ones((7, 7), np.uint8))
    hi = cv2.dilate(np.where(valid, d, 0).astype(np.float32), np.ones((7, 7), np.uint8))
    spread = np.where(np.isfinite(lo) & (hi > 0), (hi - lo) / np.maximum(lo, 1e-3), 0)
    edge = spread > 0.15                                    # a depth step of 15 % within 7x7
    near_edge = cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    near_edge[:, :band + 4] = False
    away = ~near_edge
    away[:, :band + 4] = False
    out["edge_pixel_fraction"] = round(float(edge.mean()), 4)
    out["holes_near_edges"] = round(float((~valid & near_edge).sum() / max(near_edge.sum(), 1)), 4)
    out["holes_away_from_edges"] = round(float((~valid & away).sum() / max(away.sum(), 1)), 4)
    inter = valid & edge & (d > lo * 1.03) & (d < hi * 0.97)
    out["flying_pixels_at_edges"] = round(float(inter.sum() / max((valid & edge).sum(), 1)), 4)
    # Noise: residual from a smooth local surface (normalised Gaussian, sigma 2 px) on smooth areas;
    # robust sigma = IQR / 1.349 per depth bin (SGBM's 1/16 px steps make a median-based MAD zero).
    w_valid = valid.astype(np.float32)
    num = cv2.GaussianBlur(np.where(valid, d, 0).astype(np.float32), (0, 0), 2.0)
    den = cv2.GaussianBlur(w_valid, (0, 0), 2.0)
    surf = np.where(den > 0.5, num / np.maximum(den, 1e-6), np.nan)
    smooth = valid & ~near_edge & np.isfinite(surf)
    rows = noise_rows(d[smooth], (d - surf)[smooth], fx, baseline_m)
    out["noise_by_depth"] = rows
    out["noise_exponent_p"] = _exponent(rows)
    out["depth_range_m"] = [round(float(np.percentile(d[valid], 1)), 2), round(float(np.percentile(d[valid], 99)), 2)] \
        if valid.any() else None
    return out


def noise_rows(z: np.ndarray, resid: np.ndarray, fx: float, baseline_m: float) -> list[dict]:
    """Robust sigma of ``resid`` (m) per depth bin of ``z`` (m), and the disparity noise it implies."""
    rows = []
    edges_m = [0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 20.0]
    for a, b in zip(edges_m[:-1], edges_m[1:]):
        sel = (z >= a) & (z < b)
        if sel.sum() < 2000:
            continue
        q25, q75 = np.percentile(resid[sel], [25, 75])
        sigma = float(q75 - q25) / 1.349
        zc = float(np.median(z[sel]))
        rows.append({"z_m": round(zc, 2), "sigma_mm": round(sigma * 1000, 2),
                     "sigma_disp_px": round(sigma * fx * baseline_m / (zc * zc), 3), "pixels": int(sel.sum())})
    return rows


def _exponent(rows: list[dict]) -> float | None:
    fit = [(math.log(r["z_m"]), math.log(r["sigma_mm"])) for r in rows if r["sigma_mm"] > 0]
    if len(fit) < 2:
        return None
    xs, ys = zip(*fit)
    return round(float(np.polyfit(xs, ys, 1)[0]), 2)


def measure_fps(resolution: str = "640x360", scene: str = "room", lux: float = 3.0, repeats: int = 20,
                texture_filter: str | None = None) -> dict:
    """Render + sensor + SGBM per frame; ``texture_filter`` None = the scene's own (the scenarios and
    datasets), or the one given (sitl.sources.REALTIME_TEXTURE_FILTER: what plain `companion sitl` renders)."""
    import dataclasses
    from .camera import StereoCamera
    from .scene import get_scene
    from .vehicle import VehicleState
    seen = get_scene(scene)
    if texture_filter is not None:
        seen = dataclasses.replace(seen, texture_filter=texture_filter)
    cam = StereoCamera(seen, resolution)
    rng = np.random.default_rng(0)
    st = VehicleState(0.0, (0.5, 0.0, -1.2))
    cam.capture(st, 0.0, lux, rng)                          # warm caches
    parts = {"render_ms": [], "sensor_ms": [], "sgbm_ms": [], "total_ms": []}
    cpu0 = time.process_time()
    for i in range(repeats):
        st = VehicleState(0.0, (0.5 + 0.05 * i, 0.1, -1.2), yaw_rad=0.02 * i)
        t0 = time.perf_counter()
        truth, al, ar, _ = cam.render(st)
        t1 = time.perf_counter()
        left, right, _ = cam.expose(al, ar, lux, rng)
        t2 = time.perf_counter()
        cam.depth_from_pair(left, right)
        t3 = time.perf_counter()
        for k, v in (("render_ms", t1 - t0), ("sensor_ms", t2 - t1), ("sgbm_ms", t3 - t2), ("total_ms", t3 - t0)):
            parts[k].append(v * 1000)
    cpu_ms = (time.process_time() - cpu0) * 1000 / repeats   # all threads; not inflated by others' load
    out = {k: round(statistics.median(v), 1) for k, v in parts.items()}
    out["cpu_ms_per_frame"] = round(cpu_ms, 1)
    out["total_ms_iqr"] = [round(float(np.percentile(parts["total_ms"], q)), 1) for q in (25, 75)]
    out["fps"] = round(1000.0 / out["total_ms"], 2)
    out.update({"resolution": resolution, "scene": scene, "texture_filter": seen.texture_filter, "lux": lux,
                "repeats": repeats})
    try:
        out["load_average_1min"] = round(float(open("/proc/loadavg").read().split()[0]), 2)
    except OSError:
        pass
    return out


def measure_zed(lux_levels=(300.0, 3.0, 0.3), seed: int = 0) -> dict:
    from .camera import StereoCamera
    from .scene import get_scene
    from .vehicle import VehicleState
    real = np.load(ZED_SAMPLE).astype(np.float32) / 1000.0
    out = {"real_zed2i_hd720_ultra": depth_stats(real, 528.0)}
    # A similar indoor view: the room from its back corner toward the far corner, depths ~1-7 m.
    cam = StereoCamera(get_scene("room"), "hd720")
    st = VehicleState(0.0, (0.0, -1.5, -1.3), yaw_rad=math.radians(25), pitch_rad=math.radians(-10))
    rng = np.random.default_rng(seed)
    for lux in lux_levels:
        f = cam.capture(st, 0.0, lux, rng)
        out[f"sim_hd720_sgbm_{lux:g}lux"] = depth_stats(f.depth_m, cam.intrinsics.fx)
        ok = np.isfinite(f.depth_m) & np.isfinite(f.truth_m)
        rel = np.abs(f.depth_m[ok] - f.truth_m[ok]) / f.truth_m[ok]
        err_rows = noise_rows(f.truth_m[ok], (f.depth_m - f.truth_m)[ok], cam.intrinsics.fx, 0.12)
        out[f"sim_hd720_sgbm_{lux:g}lux"]["vs_truth"] = {
            "median_rel_error": round(float(np.median(rel)), 4), "rel_error_over_5pct": round(float((rel > 0.05).mean()), 4),
            "error_by_depth": err_rows, "error_exponent_p": _exponent(err_rows)}
    out["sim_truth"] = depth_stats(f.truth_m, cam.intrinsics.fx)
    # The product's default size: the real sample resampled (nearest) to 640x360, the simulator at 640x360.
    small = cv2.resize(real, (640, 360), interpolation=cv2.INTER_NEAREST)
    out["real_zed2i_as_640x360"] = depth_stats(small, 264.0)
    cam = StereoCamera(get_scene("room"), "640x360")
    for lux in (300.0, 30.0, 3.0, 0.3):
        f = cam.capture(st, 0.0, lux, rng)
        out[f"sim_640x360_sgbm_{lux:g}lux"] = depth_stats(f.depth_m, cam.intrinsics.fx)
        ok = np.isfinite(f.depth_m) & np.isfinite(f.truth_m)
        err_rows = noise_rows(f.truth_m[ok], (f.depth_m - f.truth_m)[ok], cam.intrinsics.fx, 0.12)
        out[f"sim_640x360_sgbm_{lux:g}lux"]["vs_truth"] = {"error_by_depth": err_rows,
                                                           "error_exponent_p": _exponent(err_rows)}
    return out


def measure_wall(lux_levels=(0.1, 0.3, 3.0, 30.0), autopilot: str = "ardupilot", seed: int = 0,
                 camera: str = "zed") -> list[dict]:
    """approach-wall, enhancer off; ``camera`` 'zed' = the SDK-model depth, 'uvc' = the companion's matcher."""
    from companion.config import Config, replace
    from .scenarios import run_scenario
    cfg = replace(Config(), camera={"sim_matcher": camera})
    keep = ("light_lux", "autopilot", "min_target_clearance_m", "final_target_clearance_m", "min_clearance_m",
            "final_speed_mps", "collided", "stopped", "distance_travelled_m",
            "violation_count", "mean_valid_depth_fraction", "frames", "wall_time_s", "margin_m")
    rows = []
    for lux in lux_levels:
        o = run_scenario("approach-wall", light_lux=lux, enhancer="none", autopilot=autopilot, seed=seed, cfg=cfg)
        rows.append({"camera": camera, **{k: o[k] for k in keep}})
    return rows


def depth_ratio(depth_m: np.ndarray, truth_m: np.ndarray) -> float:
    """Median of measured / true depth over pixels valid in both, within 10 m (the laser-checked ground)."""
    ok = np.isfinite(depth_m) & np.isfinite(truth_m) & (truth_m < 10.0)
    return float(np.median(depth_m[ok] / truth_m[ok]))


CAMERA_PATHS = ("zed", "uvc")


def yard_flight_state(t_s: float):
    """The fusion measurements' flight over the yard toward its wall: 1.5 m/s forward, climbing 0.2 m/s
    from 1.8 m, wobbling +-3 deg in roll and +-2 deg in pitch about -4 deg."""
    from .vehicle import VehicleState
    return VehicleState(t_s, (1.5 * t_s, 0.0, -(1.8 + 0.2 * t_s)), (1.5, 0.0, -0.2),
                        math.radians(3.0 * math.sin(t_s)), math.radians(-4.0 + 2.0 * math.sin(2.0 * t_s)))


def _yard_camera(scene, resolution: str, camera: str):
    """The simulated ZED of the fusion measurements (pitched 15 deg down), depth from ``camera``'s path."""
    from companion.config import CameraConfig
    from companion.frame import Mount
    from .camera import StereoCamera, sim_depth_fn
    return StereoCamera(scene, resolution, mount=Mount(pitch_deg=-15.0, x_m=0.1),
                        depth_fn=sim_depth_fn(CameraConfig(sim_matcher=camera)))


def fusion_inputs(scale: float, offset_m: float, lux: float, frames: int = 60, fps: float = 15.0,
                  resolution: str = "640x360", seed: int = 0, faults=None, camera: str = "zed"):
    """What ``fusion_frames`` feeds the fusion, per frame: (DepthFrame with the mis-scaled camera depth,
    RangeSample, Attitude, now_s, the true depth). Also what ``companion bench --parts fusion`` times."""
    from companion.frame import Attitude, Mount
    from .lidar import LidarFaults, LidarLite, to_range_sample
    from .scene import get_scene
    if camera not in CAMERA_PATHS:
        raise ValueError(f"camera {camera!r}: one of {', '.join(CAMERA_PATHS)}")
    scene = get_scene("yard")
    cam = _yard_camera(scene, resolution, camera)
    laser = LidarLite(scene, mount=Mount(z_m=0.05), faults=faults or LidarFaults(), seed=seed + 1)
    rng = np.random.default_rng(seed)
    for i in range(frames):
        t = i / fps
        state = yard_flight_state(t)
        frame = cam.capture(state, t, lux, rng, seq=i)
        depth = frame.depth_m.copy()
        fin = np.isfinite(depth)
        depth[fin] = scale * depth[fin] + offset_m
        yield (frame.with_depth(depth), to_range_sample(laser.measure(state, t)),
               Attitude(t, state.roll_rad, state.pitch_rad), t + 0.01, frame.truth_m)


def fusion_frames(scale: float, offset_m: float, lux: float, frames: int = 60, fps: float = 15.0,
                  resolution: str = "640x360", seed: int = 0, faults=None, camera: str = "zed"):
    """Fly over the yard toward its wall (1.5 m/s, climbing 0.2 m/s, wobbling) with the simulated
    camera's depth made ``scale * Z + offset_m`` and the simulated LIDAR-Lite pointing down; yields
    (FusionResult, the mis-scaled camera depth, the true depth) per frame.

    ``camera``: 'zed' = the simulated ZED's own depth (the SDK model: SGBM with OpenCV's sub-pixel
    fit); 'uvc' = the same rendered low-light pair matched by the companion's uvc matcher with the
    default camera settings, as UvcSource does (texture test, Lucas-Kanade sub-pixel refinement). The
    scale error stands for a wrong baseline or focal length in the calibration, so it is applied to
    the depth after matching in both cases."""
    from companion.config import CameraConfig, FusionConfig, RangefinderConfig
    from companion.fusion import ScaleFusion
    fusion = ScaleFusion(FusionConfig(), RangefinderConfig(), CameraConfig())
    for frame, sample, attitude, now_s, truth in fusion_inputs(scale, offset_m, lux, frames, fps, resolution,
                                                                seed, faults, camera):
        yield fusion.update(frame, sample, attitude, now_s), frame.depth_m, truth


def fusion_flight(scale: float, offset_m: float, lux: float, frames: int = 60, fps: float = 15.0,
                  resolution: str = "640x360", seed: int = 0, camera: str = "zed") -> dict:
    """One fusion_frames flight summarised: fused and unfused error per frame (median depth ratio)."""
    fused, unfused = [], []
    for res, depth, truth in fusion_frames(scale, offset_m, lux, frames, fps, resolution, seed, camera=camera):
        fused.append(depth_ratio(res.frame.depth_m, truth))
        unfused.append(depth_ratio(depth, truth))
    farther = [(r - 1.0) * 100.0 for r in fused]      # > 0: the fused depth reads farther than the truth
    err = [abs(f) for f in farther]
    two_s = int(round(2.0 * fps))
    return {"camera": camera, "scale": scale, "offset_m": offset_m, "lux": lux, "frames": frames,
            "fused_err_pct_mean": round(float(np.mean(err)), 2),
            "fused_err_pct_max_first_2s": round(max(err[:two_s]), 2),
            "fused_err_pct_max_after_2s": round(max(err[two_s:]), 2) if frames > two_s else None,
            "within_2pct_from_s": next((round(i / fps, 2) for i in range(frames) if max(err[i:]) < 2.0), None),
            # The dangerous side on its own: the most the fused depth reads farther than the truth.
            "fused_farther_pct_max_after_2s": round(max(0.0, max(farther[two_s:])), 2) if frames > two_s else None,
            "fused_signed_pct_mean_after_2s": round(float(np.mean(farther[two_s:])), 2) if frames > two_s else None,
            "unfused_err_pct_mean": round(float(np.mean([abs(r - 1.0) * 100.0 for r in unfused])), 2)}


def measure_fusion(lux_levels=(300.0, 3.0), frames: int = 60, cameras=CAMERA_PATHS) -> list[dict]:
    """The issue's target: scale errors of 10, 15, 20 % either way, with and without a 4 cm offset,
    and the sensor's own floor (scale 1, no offset), for each camera path."""
    rows = []
    for camera in cameras:
        for lux in lux_levels:
            for scale in (1.0, 1.10, 1.15, 1.20, 0.90, 0.85, 0.80):
                for off in ((0.0,) if scale == 1.0 else (0.0, 0.04)):
                    rows.append(fusion_flight(scale, off, lux, frames, camera=camera))
                    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


FIT_RATE_CASES = ((300.0, 1.20, 0.0), (300.0, 0.85, 0.0), (3.0, 1.20, 0.04), (3.0, 0.85, 0.0), (3.0, 1.10, 0.0),
                  (1.0, 0.90, 0.0))


def fit_rate_flight(scale: float, offset_m: float, lux: float, fps: float = 100.0, fit_hz: float = 40.0,
                    seconds: float = 4.0, resolution: str = "640x360", seed: int = 0, camera: str = "zed") -> dict:
    """The fusion flight at ``fps`` with the ground fitted on every frame and with ``fusion.fit_hz``,
    on the same rendered frames: error, fusion time and dangerous sectors (the 72 sectors of the fused
    depth, ground mask applied, against those of the true depth) for each."""
    import dataclasses
    from companion.config import CameraConfig, FusionConfig, ObstacleConfig, RangefinderConfig
    from companion.evaluation.metrics import SectorSums
    from companion.fusion import ScaleFusion
    from companion.geometry import make_layout, obstacle_distances_cm
    frames = int(round(seconds * fps))
    inputs = list(fusion_inputs(scale, offset_m, lux, frames, fps, resolution, seed, None, camera))
    ocfg = ObstacleConfig()
    layout = make_layout("fov", [(inputs[0][0].intrinsics, inputs[0][0].mount)])
    truth_cm = [obstacle_distances_cm(truth, f.intrinsics, f.mount, a.roll_rad, a.pitch_rad, layout, ocfg)
                for f, _, a, _, truth in inputs]
    two_s = int(round(2.0 * fps))
    row = {"camera": camera, "scale": scale, "offset_m": offset_m, "lux": lux, "fps": fps, "frames": frames}
    for label, hz in (("every_frame", 0.0), (f"fit_hz_{fit_hz:g}", fit_hz)):
        fusion = ScaleFusion(dataclasses.replace(FusionConfig(), fit_hz=hz), RangefinderConfig(), CameraConfig())
        farther, ms, fits, scales, sectors = [], [], 0, [], SectorSums()
        for (frame, sample, att, now_s, truth), t_cm in zip(inputs, truth_cm):
            t0 = time.perf_counter()
            res = fusion.update(frame, sample, att, now_s)
            ms.append((time.perf_counter() - t0) * 1e3)
            fits += res.raw_scale is not None
            scales.append(res.scale)
            farther.append((depth_ratio(res.frame.depth_m, truth) - 1.0) * 100.0)
            p_cm = obstacle_distances_cm(res.frame.depth_m, frame.intrinsics, frame.mount, att.roll_rad,
                                         att.pitch_rad, layout, ocfg, exclude_mask=res.ground_mask)
            sectors.add(p_cm, t_cm, ocfg.max_distance_cm)
        err = [abs(f) for f in farther]
        late = frames > two_s
        row[label] = {"fits": fits, "fusion_ms_mean": round(float(np.mean(ms)), 2),
                      "fusion_ms_p50": round(float(np.median(ms)), 2),
                      "fusion_ms_p99": round(float(np.percentile(ms, 99)), 2),
                      "err_pct_max_after_2s": round(max(err[two_s:]), 2) if late else None,
                      "farther_pct_max_after_2s": round(max(0.0, max(farther[two_s:])), 2) if late else None,
                      "within_2pct_from_s": next((round(i / fps, 2) for i in range(frames) if max(err[i:]) < 2.0),
                                                 None),
                      "scale_std_after_2s": round(float(np.std(scales[two_s:])), 5) if late else None,
                      "dangerous_sectors": sectors.dangerous, "truth_obstacle_sectors": sectors.truth_obstacle}
    return row


def measure_fit_rate(cases=FIT_RATE_CASES, fps: float = 100.0, fit_hz: float = 40.0) -> list[dict]:
    rows = []
    for lux, scale, off in cases:
        rows.append(fit_rate_flight(scale, off, lux, fps, fit_hz))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def true_ground(cam, state, truth_m: np.ndarray, tol_m: float = 0.02) -> np.ndarray:
    """bool HxW: the pixels of ``cam`` at ``state`` whose exact depth lands on the level ground (world
    height within ``tol_m`` of 0, NED z = 0)."""
    k = cam.intrinsics
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    rot, pos, _ = cam.poses(state)
    down = (rot[2, 0] * (u - k.cx) / k.fx + rot[2, 1] * (v - k.cy) / k.fy + rot[2, 2])   # world z per unit Z
    with np.errstate(invalid="ignore"):
        return np.isfinite(truth_m) & (np.abs(pos[2] + down * truth_m) < tol_m)


def fusion_floor(lux: float, camera: str = "uvc", frames: int = 60, fps: float = 15.0,
                 resolution: str = "640x360", seed: int = 0) -> dict:
    """What any correction that takes its scale from the ground inherits from the camera itself.

    The fusion flight with no scale error (the same rendered pairs and noise as ``fusion_flight``). Per
    frame, the pixels that truly see the ground (from the exact depth and pose: world height within
    2 cm of 0) inside the fusion's near field (out to max(6 m, 3 x the nearest)) give the camera's
    ratio there, median(measured / true depth); the target's error is median(measured / true) over
    every pixel within 10 m. Three corrections are scored with that error: none (the camera's own,
    as the scale is right), an oracle that applies each frame's exact ground ratio, and one that
    applies the mean of the last 2 s of them (a perfect fit behind a 2-s filter). No fusion code is
    involved: this bounds what a ground-referenced fusion could do on this camera."""
    from companion.fusion import near_field_m
    from .scene import get_scene
    scene = get_scene("yard")
    cam = _yard_camera(scene, resolution, camera)
    rng = np.random.default_rng(seed)
    image, ground = [], []
    for i in range(frames):
        t = i / fps
        state = yard_flight_state(t)
        frame = cam.capture(state, t, lux, rng, seq=i)
        truth = frame.truth_m.astype(np.float64)
        on_ground = true_ground(cam, state, truth)
        near_m = near_field_m(float(np.min(truth[on_ground]))) if on_ground.any() else 0.0
        ok = on_ground & (truth <= near_m) & np.isfinite(frame.depth_m) & (frame.depth_m > 0)
        image.append(depth_ratio(frame.depth_m, frame.truth_m))
        ground.append(float(np.median(frame.depth_m[ok] / truth[ok])) if np.count_nonzero(ok) >= 20 else math.nan)
    image_r, ground_r = np.array(image), np.array(ground)
    window = int(round(2.0 * fps))
    smoothed = np.full(frames, math.nan)
    for i in range(frames):
        recent = ground_r[max(0, i - window + 1):i + 1]
        if np.isfinite(recent).any():
            smoothed[i] = np.nanmean(recent)
    late = np.arange(frames) >= window

    def summary(err):
        return {"mean_pct": round(float(np.nanmean(err)), 2),
                "max_after_2s_pct": round(float(np.nanmax(err[late])), 2) if late.any() else None}
    return {"camera": camera, "lux": lux, "frames": frames,
            "ground_frames": int(np.count_nonzero(np.isfinite(ground_r))),
            "no_correction": summary(np.abs(image_r - 1.0) * 100.0),
            "frame_oracle": summary(np.abs(image_r / ground_r - 1.0) * 100.0),
            "oracle_2s_mean": summary(np.abs(image_r / smoothed - 1.0) * 100.0)}


def measure_floor(lux_levels=(300.0, 3.0), frames: int = 60, cameras=CAMERA_PATHS) -> list[dict]:
    rows = []
    for camera in cameras:
        for lux in lux_levels:
            rows.append(fusion_floor(lux, camera, frames))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.measure")
    ap.add_argument("what", choices=("fps", "zed", "wall", "fusion", "floor", "fitrate", "all"))
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--autopilot", default="ardupilot", choices=("ardupilot", "px4"))
    ap.add_argument("--camera", action="append", choices=CAMERA_PATHS,
                    help="fusion, floor: camera path(s) to measure (default: both); wall: one (default zed)")
    a = ap.parse_args(argv)
    res: dict = {}
    if a.what in ("fps", "all"):
        res["fps"] = measure_fps()
        from .sources import REALTIME_TEXTURE_FILTER
        res["fps_realtime"] = measure_fps(texture_filter=REALTIME_TEXTURE_FILTER)
    if a.what in ("zed", "all"):
        res["zed"] = measure_zed()
    if a.what in ("wall", "all"):
        res["wall"] = measure_wall(autopilot=a.autopilot, camera=(a.camera or ["zed"])[0])
    if a.what in ("fusion", "all"):
        res["fusion"] = measure_fusion(cameras=tuple(a.camera or CAMERA_PATHS))
    if a.what in ("floor", "all"):
        res["floor"] = measure_floor(cameras=tuple(a.camera or CAMERA_PATHS))
    if a.what in ("fitrate", "all"):
        res["fitrate"] = measure_fit_rate()
    text = json.dumps(res, indent=1)
    print(text)
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
