"""Data for training and evaluating enhancers: Middlebury 2014 scenes and simulator datasets (the
samples the simulator renders, and its darkened Middlebury samples, are in sitl/training_views.py).

A *sample* is what an enhancer sees plus the truth it is scored against:
``Sample(frame: DepthFrame, gt_depth_m: float32 HxW (NaN = no ground truth), name)``.

Middlebury 2014 (``<scene>/im0.png, im1.png, disp0GT.pfm, calib.txt``): true depth is
``Z_mm = baseline * f / (d + doffs)``. The right image is resampled once, before any noise, so that
``x_right = x_left - D`` with ``D = f * B / Z`` (it is shifted left by ``doffs``): every frame then
follows the one convention the rest of the companion uses (no ``doffs``), and the photometric
enhancer can re-match it without knowing the scene. Images run at native size; the intrinsics are
the scene's own (never the ZED's).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from companion.errors import DataError
from companion.frame import DepthFrame, Intrinsics

# Never train, tune or pick a model on these (shared/data/README.md).
MIDDLEBURY_TEST = ("Motorcycle", "MotorcycleE", "Piano", "PianoL", "Vintage")
MIDDLEBURY_TRAIN = ("Adirondack", "ArtL", "Jadeplant", "Pipes", "Playroom", "Playtable", "PlaytableP",
                    "Recycle", "Shelves", "Teddy")


@dataclass(frozen=True)
class Scene:
    """One clean Middlebury scene, right image already aligned to ``D = f B / Z``."""

    name: str
    left_u8: np.ndarray         # uint8 HxW grey, well lit
    right_u8: np.ndarray        # uint8 HxW grey, shifted by doffs
    gt_depth_m: np.ndarray      # float32 HxW, NaN where no ground truth
    intrinsics: Intrinsics
    min_disparity: int          # SGBM search range for this scene, px (D units)
    num_disparities: int        # multiple of 16


@dataclass(frozen=True)
class Sample:
    frame: DepthFrame
    gt_depth_m: np.ndarray
    name: str


def read_pfm(path: Path) -> np.ndarray:
    """A grey PFM as float32 HxW, top row first."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise DataError(f"cannot read '{path}': {exc.strerror}") from exc
    m = re.match(rb"(P[fF])\s+(\d+)\s+(\d+)\s+(\S+)\s", data)
    if not m:
        raise DataError(f"'{path}' is not a PFM file (bad header)")
    kind, w, h, scale = m.group(1), int(m.group(2)), int(m.group(3)), float(m.group(4))
    chans = 3 if kind == b"PF" else 1
    n = w * h * chans
    body = data[m.end():]
    if len(body) < 4 * n:
        raise DataError(f"'{path}': PFM body holds {len(body)} bytes, header says {4 * n}")
    arr = np.frombuffer(body[:4 * n], dtype="<f4" if scale < 0 else ">f4").reshape(h, w, chans)
    return np.ascontiguousarray(arr[::-1, :, 0]).astype(np.float32)


def read_calib(path: Path) -> dict[str, float | list[float]]:
    """Middlebury calib.txt -> {'cam0': [9 floats], 'doffs': .., 'baseline': .., ...}."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise DataError(f"cannot read '{path}': {exc.strerror}") from exc
    out: dict[str, float | list[float]] = {}
    for line in text.splitlines():
        key, sep, val = line.partition("=")
        if not sep:
            continue
        key, val = key.strip(), val.strip()
        try:
            if val.startswith("["):
                out[key] = [float(x) for x in re.split(r"[\s;]+", val.strip("[]").strip())]
            else:
                out[key] = float(val)
        except ValueError as exc:
            raise DataError(f"'{path}': bad value for '{key}': {val!r}") from exc
    for key in ("cam0", "doffs", "baseline"):
        if key not in out:
            raise DataError(f"'{path}': missing '{key}'")
    return out


def _imread_grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DataError(f"cannot read image '{path}'")
    return img


def is_middlebury_scene(path: Path) -> bool:
    return all((Path(path) / f).is_file() for f in ("im0.png", "im1.png", "disp0GT.pfm", "calib.txt"))


def load_scene(folder: str | Path) -> Scene:
    """Read one scene folder in the Middlebury 2014 layout."""
    folder = Path(folder)
    if not is_middlebury_scene(folder):
        raise DataError(f"'{folder}' is not a Middlebury 2014 scene (needs im0.png, im1.png, disp0GT.pfm, "
                        "calib.txt)")
    calib = read_calib(folder / "calib.txt")
    cam0 = calib["cam0"]
    f, cx, cy = float(cam0[0]), float(cam0[2]), float(cam0[5])
    doffs, baseline_m = float(calib["doffs"]), float(calib["baseline"]) / 1000.0
    left = _imread_grey(folder / "im0.png")
    right = _imread_grey(folder / "im1.png")
    disp = read_pfm(folder / "disp0GT.pfm")
    if disp.shape != left.shape or right.shape != left.shape:
        raise DataError(f"'{folder}': image and disparity sizes differ ({left.shape}, {right.shape}, "
                        f"{disp.shape})")
    h, w = left.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        gt = (f * baseline_m / (disp + doffs)).astype(np.float32)
    gt[~np.isfinite(disp) | ~np.isfinite(gt) | (gt <= 0)] = np.nan
    # Shift the right image left by doffs (sub-pixel, on the clean image): x_r' = x_l - (d + doffs).
    xs = np.arange(w, dtype=np.float32)[None, :] + np.float32(doffs)
    map_x = np.repeat(xs, h, axis=0)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    right_shifted = cv2.remap(right, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)
    ndisp = float(calib.get("ndisp", 64.0))
    vmin = float(calib.get("vmin", 0.0))
    min_disp = int(math.floor(doffs + max(0.0, vmin) * 0.5))
    num = int(math.ceil((ndisp + doffs - min_disp + 2) / 16.0) * 16)
    intr = Intrinsics(fx=f, fy=f, cx=cx, cy=cy, width=w, height=h, baseline_m=baseline_m)
    return Scene(folder.name, left, right_shifted, gt, intr, min_disp, num)


def downscale_scene(scene: Scene, k: int) -> Scene:
    """The scene at 1/k of its size (images by area, ground truth by nearest pixel; focal length and
    disparity range scaled). Middlebury's fx x baseline is ~180 px m, the ZED's at 640x360 30: at 1/3-1/4
    size the same scenes have ZED-like disparities, which is what a pixel tolerance acts on."""
    if k == 1:
        return scene
    h, w = scene.left_u8.shape
    size = (w // k, h // k)
    if min(size) < 16:
        raise DataError(f"scene '{scene.name}' is {w}x{h}: too small to downscale by {k}")
    it = scene.intrinsics
    intr = Intrinsics(fx=it.fx / k, fy=it.fy / k, cx=(it.cx + 0.5) / k - 0.5, cy=(it.cy + 0.5) / k - 0.5,
                      width=size[0], height=size[1], baseline_m=it.baseline_m)
    return Scene(scene.name, cv2.resize(scene.left_u8, size, interpolation=cv2.INTER_AREA),
                 cv2.resize(scene.right_u8, size, interpolation=cv2.INTER_AREA),
                 cv2.resize(scene.gt_depth_m, size, interpolation=cv2.INTER_NEAREST), intr,
                 int(math.floor(scene.min_disparity / k)),
                 int(math.ceil((scene.num_disparities / k + 2) / 16.0) * 16))


def scene_folders(root: str | Path, names: tuple[str, ...] | None = None,
                  exclude: tuple[str, ...] = ()) -> list[Path]:
    """Scene folders under ``root`` (or ``root`` itself if it is a scene), sorted, filtered by name."""
    root = Path(root)
    if is_middlebury_scene(root):
        found = [root]
    elif root.is_dir():
        found = sorted(p for p in root.iterdir() if p.is_dir() and is_middlebury_scene(p))
    else:
        raise DataError(f"data folder '{root}' does not exist")
    if names is not None:
        found = [p for p in found if p.name in names]
    return [p for p in found if p.name not in exclude]


# ----------------------------------------------------------------------------------------------
# Simulator datasets (``companion dataset generate``): a folder of .npz files.

_SIM_KEYS = ("depth_m", "gt_depth_m")


def is_sim_dataset(root: str | Path) -> bool:
    root = Path(root)
    return root.is_dir() and any(root.glob("*.npz"))


def _first_key(z, names: tuple[str, ...], path: Path):
    for n in names:
        if n in z.files:
            return z[n]
    return None


def load_sim_samples(root: str | Path, limit: int | None = None) -> list[Sample]:
    """Read a simulator dataset: each .npz holds at least a matched depth and its true depth.

    Keys as ``sitl.dataset`` writes them (first found wins): input depth ``raw_depth_m`` (or
    ``depth_m``); truth ``truth_m`` (or ``gt_depth_m``; its +-inf become NaN = no truth); images
    ``left_u8``/``right_u8``; intrinsics ``intrinsics`` = [fx, fy, cx, cy, W, H, B] or
    ``fx``, ``fy``, ``cx``, ``cy``, ``baseline_m``.
    """
    root = Path(root)
    files = sorted(root.glob("*.npz"))
    if not files:
        raise DataError(f"'{root}' holds no .npz simulator pairs")
    out = []
    for i, path in enumerate(files[:limit] if limit else files):
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DataError(f"cannot read simulator pair '{path}': {exc}") from exc
        depth = _first_key(z, ("raw_depth_m", "depth_m", "input_depth_m", "stereo_depth_m"), path)
        gt = _first_key(z, ("truth_m", "gt_depth_m", "true_depth_m", "target_depth_m"), path)
        if depth is None or gt is None:
            raise DataError(f"simulator pair '{path}' lacks an input depth or a true depth "
                            f"(keys: {', '.join(z.files)})")
        left = _first_key(z, ("left_u8", "left", "left_grey"), path)
        right = _first_key(z, ("right_u8", "right", "right_grey"), path)
        h, w = depth.shape
        if "intrinsics" in z.files:
            k = [float(v) for v in np.asarray(z["intrinsics"]).ravel()]
            intr = Intrinsics(k[0], k[1], k[2], k[3], int(k[4]), int(k[5]), k[6] if len(k) > 6 else 0.12)
        elif "fx" in z.files:
            intr = Intrinsics(float(z["fx"]), float(z["fy"]) if "fy" in z.files else float(z["fx"]),
                              float(z["cx"]), float(z["cy"]), w, h,
                              float(z["baseline_m"]) if "baseline_m" in z.files else 0.12)
        else:
            raise DataError(f"simulator pair '{path}' lacks intrinsics (keys: {', '.join(z.files)})")
        d = np.asarray(depth, np.float32).copy()
        d[~np.isfinite(d)] = np.nan
        g = np.asarray(gt, np.float32).copy()
        g[~np.isfinite(g) | (g <= 0)] = np.nan
        frame = DepthFrame(t_s=float(i) / 30.0, depth_m=d, intrinsics=intr, source=f"sim:{path.name}", seq=i,
                           left_grey=None if left is None else np.asarray(left, np.uint8),
                           right_grey=None if right is None else np.asarray(right, np.uint8))
        out.append(Sample(frame, g, path.stem))
    return out
