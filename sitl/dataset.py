"""Paired training data: simulated low-light depth with exact ground truth, and real Middlebury pairs.

``companion dataset generate --out DIR --frames N --seed S`` writes ``DIR/sample_00000.npz`` ... and
``DIR/index.json``. Each sample is one pose in one built-in scene at one light level:

    raw_depth_m   float32 HxW  SGBM depth of the low-light pair, ZED conventions (NaN / -inf / +inf)
    left_u8       uint8 HxW    low-light left image (what the matcher saw)
    right_u8      uint8 HxW    low-light right image
    truth_m       float32 HxW  exact ray-cast depth Z, ZED range conventions (-inf < 0.3 m, +inf > 20 m)
    lit_depth_m   float32 HxW  SGBM depth of the same pose under ``lit_lux`` (the camera's best case)
    intrinsics    float64 [fx, fy, cx, cy, width, height, baseline_m]
    lux           float64      illumination of the low-light pair
    scene         str          scene name
    pose          float64 [x, y, z, roll, pitch, yaw]  vehicle pose (NED m, rad); camera mount zero

Deterministic for a seed: sample i uses ``numpy.random.default_rng([seed, i])`` only, so a dataset
of N frames is the first N of any longer one. Light levels are log-uniform in ``lux_range``.

``load_middlebury_pairs(dir, lux, seed)`` gives the same kind of pairs from the real Middlebury 2014
scenes: the real images are degraded by the same sensor model (one shared exposure), matched with
the scene's own calibration (Z = baseline * f / (d + doffs)), and the true depth comes from disp0GT.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import cv2
import numpy as np

from companion.errors import ConfigError, DataError
from companion.stereo import MatcherParams, match_depth, zed_params

from .camera import StereoCamera, true_zed_depth
from .lowlight import SensorParams, degrade_pair
from .scene import get_scene
from .vehicle import VehicleState

# Free space per built-in scene: x, y ranges (NED m), yaw range (deg), camera height range (m).
POSE_RANGES = {"room": ((-0.5, 2.5), (-2.0, 2.0), (-50, 50), (0.6, 1.8)),
               "corridor": ((-1.5, 18.0), (-0.5, 0.5), (-25, 25), (0.6, 1.8)),
               "yard": ((-2.0, 8.0), (-3.0, 3.0), (-45, 45), (0.6, 2.5)),
               "screen": ((1.0, 7.0), (-0.3, 0.3), (-10, 10), (0.8, 1.2)),
               "park": ((-3.0, 5.0), (-3.0, 3.0), (-50, 50), (0.8, 3.0)),
               "street": ((-3.0, 5.0), (-2.5, 2.5), (-50, 50), (0.8, 3.0))}

MIDDLEBURY_TRAIN = ("Adirondack", "ArtL", "Jadeplant", "Pipes", "Playroom", "Playtable", "PlaytableP",
                    "Recycle", "Shelves", "Teddy")
MIDDLEBURY_TEST = ("Motorcycle", "MotorcycleE", "Piano", "PianoL", "Vintage")


def sample_pose(scene: str, rng: np.random.Generator) -> VehicleState:
    (x0, x1), (y0, y1), (w0, w1), (h0, h1) = POSE_RANGES[scene]
    return VehicleState(0.0, (rng.uniform(x0, x1), rng.uniform(y0, y1), -rng.uniform(h0, h1)), (0.0, 0.0, 0.0),
                        math.radians(rng.uniform(-5, 5)), math.radians(rng.uniform(-8, 8)),
                        math.radians(rng.uniform(w0, w1)))


def make_sample(index: int, seed: int, scenes: tuple[str, ...], lux_range: tuple[float, float],
                resolution: str, lit_lux: float, cameras: dict) -> dict:
    """One sample (see module doc), deterministic in (seed, index)."""
    rng = np.random.default_rng([seed, index])
    scene = scenes[int(rng.integers(len(scenes)))]
    lux = float(math.exp(rng.uniform(math.log(lux_range[0]), math.log(lux_range[1]))))
    state = sample_pose(scene, rng)
    cam = cameras.get(scene)
    if cam is None:
        cam = cameras[scene] = StereoCamera(get_scene(scene), resolution)
    truth, al, ar, _ = cam.render(state)
    left, right, _ = cam.expose(al, ar, lux, rng)
    lit_l, lit_r, _ = cam.expose(al, ar, lit_lux, rng)
    k = cam.intrinsics
    return {"raw_depth_m": cam.depth_from_pair(left, right), "left_u8": left, "right_u8": right,
            "truth_m": true_zed_depth(truth), "lit_depth_m": cam.depth_from_pair(lit_l, lit_r),
            "intrinsics": np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height, k.baseline_m]),
            "lux": np.float64(lux), "scene": np.str_(scene),
            "pose": np.array([*state.pos_ned, state.roll_rad, state.pitch_rad, state.yaw_rad])}


def generate(out_dir: str | Path, frames: int, seed: int = 0,
             scenes: tuple[str, ...] = ("room", "corridor", "yard", "screen"),
             lux_range: tuple[float, float] = (0.1, 30.0), resolution: str = "640x360", lit_lux: float = 300.0,
             progress: bool = True) -> Path:
    """Write ``frames`` samples and ``index.json`` into ``out_dir``; returns the folder."""
    if frames < 1:
        raise ConfigError(f"--frames {frames}: must be at least 1")
    if not (0 < lux_range[0] <= lux_range[1]):
        raise ConfigError(f"lux range {lux_range}: must be positive and increasing")
    for s in scenes:
        if s not in POSE_RANGES:
            raise ConfigError(f"scene {s!r}: dataset poses are defined for {', '.join(POSE_RANGES)}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"dataset folder '{out}' cannot be created: {exc.strerror}") from exc
    from tqdm import tqdm
    cameras: dict = {}
    index = []
    for i in tqdm(range(frames), desc="dataset", unit="frame", disable=not progress):
        s = make_sample(i, seed, tuple(scenes), lux_range, resolution, lit_lux, cameras)
        name = f"sample_{i:05d}.npz"
        np.savez_compressed(out / name, **s)
        index.append({"file": name, "scene": str(s["scene"]), "lux": float(s["lux"])})
    meta = {"frames": frames, "seed": seed, "scenes": list(scenes), "lux_range": list(lux_range),
            "resolution": resolution, "lit_lux": lit_lux, "samples": index}
    (out / "index.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out


def load_sample(path: str | Path) -> dict:
    """Read one sample written by :func:`generate` (arrays as stored, ``scene`` as str)."""
    try:
        with np.load(path) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise DataError(f"dataset sample '{path}' cannot be read: {exc}") from exc
    d["scene"] = str(d["scene"])
    return d


# ------------------------------------------------------------------------------------ Middlebury 2014
def read_pfm(path: str | Path) -> np.ndarray:
    """A PFM image as float32 HxW (or HxWx3): header Pf/PF, 'W H', scale (< 0 little-endian), rows
    stored bottom-to-top (flipped here so row 0 is the top)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise DataError(f"PFM file '{p}' cannot be read: {exc.strerror}") from exc
    m = re.match(rb"(P[fF])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", raw)
    if m is None:
        raise DataError(f"PFM file '{p}': bad header")
    channels = 3 if m.group(1) == b"PF" else 1
    w, h, scale = int(m.group(2)), int(m.group(3)), float(m.group(4))
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    count = w * h * channels
    data = np.frombuffer(raw, dtype, count=count, offset=m.end()) if len(raw) - m.end() >= count * 4 else None
    if data is None:
        raise DataError(f"PFM file '{p}': truncated ({w}x{h}x{channels} floats expected)")
    img = data.reshape(h, w, channels) if channels == 3 else data.reshape(h, w)
    return np.ascontiguousarray(img[::-1]).astype(np.float32)


def read_middlebury_calib(path: str | Path) -> dict:
    """calib.txt -> {'f', 'cx', 'cy', 'doffs', 'baseline_m', 'width', 'height', 'ndisp'}."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise DataError(f"Middlebury calibration '{p}' cannot be read: {exc.strerror}") from exc
    kv = dict(line.split("=", 1) for line in text.split("\n") if "=" in line)
    try:
        cam0 = [float(x) for x in re.findall(r"[-+0-9.eE]+", kv["cam0"])]
        return {"f": cam0[0], "cx": cam0[2], "cy": cam0[5], "doffs": float(kv["doffs"]),
                "baseline_m": float(kv["baseline"]) / 1000.0, "width": int(kv["width"]),
                "height": int(kv["height"]), "ndisp": int(kv["ndisp"])}
    except (KeyError, IndexError, ValueError) as exc:
        raise DataError(f"Middlebury calibration '{p}': missing or bad field ({exc})") from exc


def middlebury_scenes(root: str | Path, split: str = "train") -> tuple[str, ...]:
    """The scenes of a split ('train', 'test', 'all') present under ``root``."""
    chosen = {"train": MIDDLEBURY_TRAIN, "test": MIDDLEBURY_TEST, "all": MIDDLEBURY_TRAIN + MIDDLEBURY_TEST}.get(split)
    if chosen is None:
        raise ConfigError(f"split {split!r}: train, test or all")
    return tuple(s for s in chosen if (Path(root) / s).is_dir())


def load_middlebury_pairs(dir: str | Path, lux: float, seed: int = 0, scenes: tuple[str, ...] | None = None,
                          split: str = "train", params: SensorParams | None = None,
                          stereo: MatcherParams | None = None) -> list[dict]:
    """Real Middlebury 2014 scenes made into low-light pairs.

    ``dir``: the middlebury2014 folder; ``split``: 'train' (default: the fixed train/validation
    scenes), 'test' or 'all'; ``scenes`` overrides the split. Per scene (sorted by name), with
    ``rng = default_rng([seed, k])`` for the k-th scene listed:

        scene, lux, raw_depth_m (SGBM on the degraded pair, ZED conventions), left_u8, right_u8
        (degraded grey), lit_depth_m (SGBM on the original images), truth_m (from disp0GT: metres,
        NaN where no ground truth), nocc_mask (bool, non-occluded with ground truth), fx, cx, cy,
        baseline_m, doffs_px
    """
    root = Path(dir)
    if scenes is None:
        scenes = middlebury_scenes(root, split)
    if not scenes:
        raise DataError(f"Middlebury folder '{root}': none of the requested scenes is there")
    out = []
    for k, name in enumerate(sorted(scenes)):
        d = root / name
        calib = read_middlebury_calib(d / "calib.txt")
        im0, im1 = cv2.imread(str(d / "im0.png")), cv2.imread(str(d / "im1.png"))
        if im0 is None or im1 is None:
            raise DataError(f"Middlebury scene '{d}': im0.png / im1.png missing or unreadable")
        disp = read_pfm(d / "disp0GT.pfm")
        mask = cv2.imread(str(d / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
        f, b, doffs = calib["f"], calib["baseline_m"], calib["doffs"]
        with np.errstate(divide="ignore", invalid="ignore"):
            truth = (b * f / (disp + doffs)).astype(np.float32)
        truth[~np.isfinite(disp)] = np.nan
        nd = int(math.ceil(calib["ndisp"] / 16.0)) * 16
        sp = stereo or zed_params(num_disparities=nd, max_depth_m=40.0)
        rng = np.random.default_rng([seed, k])
        left, right = degrade_pair(im0, im1, lux, rng, params)
        grey0, grey1 = cv2.cvtColor(im0, cv2.COLOR_BGR2GRAY), cv2.cvtColor(im1, cv2.COLOR_BGR2GRAY)
        out.append({"scene": name, "lux": float(lux),
                    "raw_depth_m": match_depth(left, right, f, b, sp, doffs_px=doffs),
                    "left_u8": left, "right_u8": right,
                    "lit_depth_m": match_depth(grey0, grey1, f, b, sp, doffs_px=doffs),
                    "truth_m": truth,
                    "nocc_mask": (mask == 255) & np.isfinite(truth) if mask is not None else np.isfinite(truth),
                    "fx": f, "cx": calib["cx"], "cy": calib["cy"], "baseline_m": b, "doffs_px": doffs})
    return out


# ------------------------------------------------------------------------------------------------ CLI
