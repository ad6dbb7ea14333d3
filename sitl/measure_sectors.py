"""Sector distances vs the truth along a scenario's approach path (no closed loop), per lux.

    python -m sitl.measure_sectors                         # yard approach-wall, 30/3/1/0.3 lux, zed and uvc
    python -m sitl.measure_sectors --scene corridor --lux 3 1 --camera uvc --frames 40 --json OUT
    python -m sitl.measure_sectors --phantoms              # also: where the near pixels of phantom frames lie
    python -m sitl.measure_sectors --path middlebury:train --lux 3 1   # the real pairs, darkened
    python -m sitl.measure_sectors --gate                  # also each estimator behind companion.motion_gate

The vehicle flies level along +x from ``--start-m`` to ``--end-m`` in front of the obstacle the
scenario flies toward (approach-wall: the yard's wall; corridor: its end wall; room: whatever is
ahead), the simulated ZED (``camera.sim_matcher``'s two paths: 'zed' the SDK model, 'uvc' the
companion's matcher) captures ``--frames`` frames on the way, and the geometry runs on the
camera's depth and on the simulator's exact depth of the same frame (ZED range conventions) with
the default obstacle settings. ``companion.sector_metrics`` compares the two: phantom rate, forward
distance bias and median |error| per band, dangerous sectors. Unlike ``sitl.scenarios``' closed
loop the path does not depend on what was sent, so two estimators are compared on the same frames.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from companion import geometry, sector_metrics
from companion.config import CameraConfig, Config

from .measure import CAMERA_PATHS

SCENE_HEIGHT_M = {"approach-wall": ("yard", 1.5), "corridor": ("corridor", 1.2), "room": ("room", 1.0)}
LUX = (30.0, 3.0, 1.0, 0.3)


def approach_frames(path: str = "approach-wall", lux: float = 3.0, camera: str = "zed", frames: int = 40,
                    start_m: float = 10.5, end_m: float = 2.0, seed: int = 0, resolution: str = "640x360"):
    """The simulated camera's frames along the approach: yields (SimDepthFrame, true distance ahead m)."""
    from .camera import StereoCamera, sim_depth_fn
    from .scenarios import _distance_ahead
    from .scene import get_scene
    from .vehicle import VehicleState
    from companion.frame import Mount
    scene_name, height = SCENE_HEIGHT_M[path]
    scene = get_scene(scene_name)
    c = CameraConfig(sim_matcher=camera)
    mount = Mount(c.mount_yaw_deg, c.mount_pitch_deg, c.mount_roll_deg, c.mount_x_m, c.mount_y_m, c.mount_z_m)
    cam = StereoCamera(scene, resolution, mount, depth_fn=sim_depth_fn(c))
    ahead = _distance_ahead(scene, (0.0, 0.0, -height))
    start_m = min(start_m, ahead - 0.2)
    rng = np.random.default_rng(seed)
    for i in range(frames):
        dist = start_m + (end_m - start_m) * i / max(frames - 1, 1)
        state = VehicleState(10.0 + i / 15.0, (ahead - dist, 0.0, -height))
        yield cam.capture(state, state.t_s, lux, rng, seq=i), dist


def middlebury_frames(split: str, lux: float, camera: str, draws: int = 2, seed: int = 0):
    """The real Middlebury 2014 pairs at 640x360 (``split``: train or test -- never choose anything on
    the test scenes), darkened to ``lux`` by the low-light model and matched by ``camera``'s path:
    yields (SimDepthFrame with the ground-truth depth as truth_m, None)."""
    from companion.commands.bench import middlebury_640x360
    from companion.datasets import find_set
    from companion.frame import Intrinsics, Mount
    from companion.stereo import StereoMatcher, disparity_to_depth, match_depth, unmatchable
    from companion.sources.uvc import matcher_params
    from .camera import SimDepthFrame
    from .dataset import MIDDLEBURY_TEST, MIDDLEBURY_TRAIN
    from .lowlight import degrade_pair
    scenes = MIDDLEBURY_TEST if split == "test" else MIDDLEBURY_TRAIN
    rng = np.random.default_rng(seed)
    uvc = StereoMatcher(matcher_params(CameraConfig())) if camera == "uvc" else None
    seq = 0
    for _scene, left, right, gt, sc, calib in middlebury_640x360(find_set("middlebury2014"), scenes):
        h = left.shape[0]
        f, doffs = calib["f"] * sc, calib["doffs"] * sc
        intr = Intrinsics(f, f, calib["cx"] * sc, h / 2.0 - 0.5, 640, h, calib["baseline_m"])
        fb = np.float32(f * calib["baseline_m"])
        truth = np.where(np.isfinite(gt) & (gt > 0), fb / (gt + np.float32(doffs)), np.nan).astype(np.float32)
        for _ in range(draws):
            dl, dr = degrade_pair(left, right, lux, rng)
            if uvc is not None:                    # UvcSource's matcher, with Middlebury's doffs
                disp = unmatchable(uvc.disparity(dl, dr), uvc.p.block_size)
                depth = disparity_to_depth(disp, f, calib["baseline_m"], doffs_px=doffs)
            else:
                depth = match_depth(dl, dr, f, calib["baseline_m"], doffs_px=doffs)
            yield SimDepthFrame(float(seq), depth, intr, Mount(), "middlebury", seq, dl, dr, None,
                                truth_m=truth, lux=float(lux)), None
            seq += 1


def sectors(depth_m: np.ndarray, frame, cfg, layout, **kw) -> np.ndarray:
    return geometry.obstacle_distances_cm(depth_m, frame.intrinsics, frame.mount, 0.0, 0.0, layout, cfg, **kw)


def true_sectors(frame, cfg, layout) -> np.ndarray:
    from .camera import true_zed_depth
    return sectors(true_zed_depth(frame.truth_m), frame, cfg, layout)


def phantom_pixels(frame, near_m: float = 1.0) -> dict:
    """Where a frame's depth is nearer than ``near_m`` while the truth is over twice as far: count,
    rows (top rows and the row range), and the disparity they imply (fx B / Z)."""
    z, t = frame.depth_m, frame.truth_m
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(z) & (z < near_m) & (t > 2 * z)
    bad |= np.isneginf(z) & (t > 2 * near_m)
    rows = np.nonzero(bad.any(axis=1))[0]
    k = frame.intrinsics
    zb = z[bad]
    disp = (k.fx * k.baseline_m / zb[np.isfinite(zb)]) if zb.size else np.array([])
    return {"pixels": int(bad.sum()), "rows": [int(rows.min()), int(rows.max())] if rows.size else None,
            "top_two_rows": int(bad[:2].sum()), "bottom_two_rows": int(bad[-2:].sum()),
            "neg_inf": int(np.isneginf(z[bad]).sum()),
            "disparity_px": [round(float(np.min(disp)), 2), round(float(np.max(disp)), 2)] if disp.size else None}


def measure(path: str, lux: float, camera: str, frames: int, estimators: dict, seed: int = 0,
            phantoms: bool = False, gate: bool = False) -> dict:
    """Metrics per estimator (name -> keyword arguments of obstacle_distances_cm, given the frame).

    With ``gate`` each estimator is also scored behind ``companion.motion_gate`` (as 'NAME+gate',
    the vehicle's speed from the path, level, no turn), and its cost is counted: ``held_real`` are
    the held elements whose measurement was a real obstacle (within the dangerous margin of a true
    obstacle), sent one frame later than without the gate."""
    from companion.motion_gate import MotionGate
    cfg = Config().obstacle
    layout = None
    scores = {}
    flashes = []
    gates = {name: MotionGate() for name in estimators} if gate else {}
    held = {name: {"held": 0, "held_real": 0} for name in gates}
    last = None
    source = (middlebury_frames(path.split(":")[1], lux, camera, seed=seed) if path.startswith("middlebury:")
              else approach_frames(path, lux, camera, frames, seed=seed))
    for frame, dist in source:
        if layout is None:
            layout = geometry.make_layout("fov", [(frame.intrinsics, frame.mount)])
            fwd = sector_metrics.forward_elements(layout.centres_deg())
            scores = {name: sector_metrics.SectorScore(cfg.max_distance_cm, fwd)
                      for name in list(estimators) + [f"{n}+gate" for n in gates]}
        true = true_sectors(frame, cfg, layout)
        speed_mps = (0.0 if last is None or dist is None or last[1] is None
                     else abs(last[1] - dist) / max(frame.t_s - last[0], 1e-6))
        last = (frame.t_s, dist)
        for name, kw in estimators.items():
            sent = sectors(frame.depth_m, frame, cfg, layout, **kw(frame))
            scores[name].add(sent, true)
            if name in gates:
                g = gates[name].step(sent, layout.centres_deg(), layout.increment_deg, cfg.max_distance_cm,
                                     frame.t_s, 0.0, speed_mps)
                scores[f"{name}+gate"].add(g.distances_cm, true)
                real = (true <= cfg.max_distance_cm) & (np.abs(sent.astype(np.int64) - true.astype(np.int64))
                                                         <= sector_metrics.dangerous_margin_cm(true))
                held[name]["held"] += int(g.held.sum())
                held[name]["held_real"] += int((g.held & real).sum())
            if phantoms and name == next(iter(estimators)):
                ph, _ = sector_metrics.phantom_mask(sent, true, cfg.max_distance_cm)
                if ph.any():
                    flashes.append({"seq": frame.seq, "ahead_m": None if dist is None else round(dist, 2), "phantom_sectors": int(ph.sum()),
                                    "nearest_cm": int(sent[ph].min()), **phantom_pixels(frame)})
    out = {"path": path, "lux": lux, "camera": camera, "frames": frames,
           "estimators": {name: s.result() for name, s in scores.items()}}
    for name, h in held.items():
        out["estimators"][f"{name}+gate"].update(h)
    if phantoms:
        out["phantom_frames"] = flashes
    return out


def _estimators() -> dict:
    """Today's exact nearest point, and the supported surface with the frame's own noise estimate."""
    # The opt-in estimator's noise is estimated from the frame's own image here: the daemon's sources do not
    # spend the 2-3 ms a frame on a value only this opt-in path reads.
    from companion.stereo import disparity_sigma_px
    return {"nearest": lambda f: {},
            "support": lambda f: {"sigma_d_px": disparity_sigma_px(f.left_grey, np.isfinite(f.depth_m))}}


def _fmt(v, pct=True):
    return "-" if v is None else (f"{100 * v:+.1f}%" if pct else str(v))


def print_row(r: dict) -> None:
    for name, e in r["estimators"].items():
        f = e["forward"]
        held = f"held {e['held']} (real {e['held_real']}), " if "held" in e else ""
        print(f"{r['path']:>13} {r['camera']:>4} {r['lux']:>5g} lux {name:>13}: phantom {_fmt(e['phantom_rate'])} "
              f"({e['phantoms']} in {e['phantom_frames']}/{e['frames']} frames), dangerous {e['dangerous']}, {held}"
              + ", ".join(f"fwd {b} m bias {_fmt(f[b]['bias'])} |err| {_fmt(f[b]['median_abs'])} "
                          f"missed {f[b]['missed']}/{f[b]['frames']}" for b in ("2-5", "5-10")))
    for fl in r.get("phantom_frames", []):
        print("      ", fl)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.measure_sectors", description=__doc__.splitlines()[0])
    ap.add_argument("--path", choices=sorted(SCENE_HEIGHT_M) + ["middlebury:train", "middlebury:test"],
                    default="approach-wall", help="middlebury:SPLIT = the real pairs, darkened (test: report only)")
    ap.add_argument("--lux", type=float, nargs="+", default=list(LUX))
    ap.add_argument("--camera", choices=CAMERA_PATHS, nargs="+", default=list(CAMERA_PATHS))
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--phantoms", action="store_true", help="list the phantom frames and their near pixels")
    ap.add_argument("--gate", action="store_true", help="also score each estimator behind companion.motion_gate")
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args(argv)
    results = []
    for cam in a.camera:
        for lux in a.lux:
            r = measure(a.path, lux, cam, a.frames, _estimators(), a.seed, a.phantoms, a.gate)
            print_row(r)
            sys.stdout.flush()
            results.append(r)
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
