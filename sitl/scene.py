"""Scenes: textured planes, boxes and cylinders, read from TOML/JSON files or built in.

World frame: local NED, as MAVLink's LOCAL_POSITION_NED — x north (forward at yaw 0), y east (right),
z down, metres. The ground is usually the plane z = 0; a point 1.5 m above it has z = -1.5.

A primitive's surface colour is ``reflectance * (1 + contrast * n(u, v))`` clipped to [0, 1], where
n is the texture's zero-mean pattern in [-1, 1] and (u, v) are metres along the surface; so
``reflectance`` is the mean albedo, and a 'flat' texture is a uniform surface (which stereo cannot
match — the real camera leaves holes there too).

Scene file (TOML; JSON with the same keys also works)::

    name = "room"
    background = 0.02                  # albedo of rays that hit nothing (night sky)
    texture_filter = "anisotropic"     # optional, default "isotropic"; "anisotropic" keeps the texture of
                                       # surfaces seen at a grazing angle (docs/simulation.md, "Sim v2")
    [[primitive]]
    kind = "plane"                     # plane | box | cylinder
    name = "floor"
    point = [0, 0, 0]
    normal = [0, 0, -1]
    extent = [5, 5]                    # optional half sizes along the plane's (u, v) axes; none = infinite
    reflectance = 0.3
    texture = { kind = "noise", size_m = 2.0, contrast = 0.6, seed = 1 }
    [[primitive]]
    kind = "box"                       # centre, size = full sizes, yaw_deg about z
    center = [4, 0, -1]
    size = [0.6, 2, 2]
    [[primitive]]
    kind = "cylinder"                  # vertical: centre x, y; z_top < z_bottom (z is down)
    center = [3, 1]
    radius = 0.1
    z_top = -2.5
    z_bottom = 0

Texture kinds: ``noise`` (1/f^beta, seed, beta), ``checker``, ``bricks``, ``stripes``, ``flat``,
``image`` (``path`` to a real 8-bit image, e.g. one from the real data sets of docs/data.md, tiled ``size_m`` wide; a
relative path is relative to the scene file). Every tile repeats every ``size_m``; ``periodic = false``
(``noise`` and ``image``) makes the pattern never repeat, as grass or concrete does not; for ``bricks`` it
gives every brick of the wall its own tone, as fired bricks have (the mortar grid stays regular).
"""

from __future__ import annotations

import json
import math
from companion._compat import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from companion.errors import DataError

SCENE_DIR = Path(__file__).resolve().parent / "scenes"
TEX_PX = 256            # texture tile side, texels
MIP_LEVELS = 6          # pre-blurred copies for distant surfaces (anti-aliasing)
# isotropic: one lookup, filtered for the footprint's long axis (the default; the real-time loop);
# anisotropic: several along it, each filtered for its short axis (sitl/raycast.py; the built-in scenes)
TEXTURE_FILTERS = ("isotropic", "anisotropic")
# periodic = false: the second copy's scale and rotation (incommensurate with the first)
_GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0
_COS, _SIN = np.float32(math.cos(0.61)), np.float32(math.sin(0.61))     # 35 degrees: no axis shared
_HALF_SQRT2 = np.float32(math.sqrt(0.5))                                  # keeps the pattern's variance


# --------------------------------------------------------------------------------------------- textures
@dataclass
class Texture:
    """A pattern in [-1, 1], ``size_m`` metres per tile, with blurred levels for distance.

    The tile repeats every ``size_m``. With ``periodic`` False a ``noise`` or ``image`` texture adds a
    second copy, rotated and at 1/1.618 the scale: two incommensurate periods never line up, so the
    sum does not repeat and a matcher cannot lock onto the next tile (docs/simulation.md, "Limits").
    Non-periodic ``bricks`` keep the tile's mortar grid (``levels`` then hold the grid alone) and
    draw each brick's tone from a hash of its row and column on the whole wall."""

    kind: str
    size_m: float
    contrast: float
    levels: list[np.ndarray] = field(repr=False)
    periodic: bool = True
    brick_rows: int = 0           # non-periodic bricks: courses per tile
    seed: int = 0

    def sample(self, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Pattern value at surface coordinates (metres), filtered for a pixel footprint (metres)."""
        if self.kind == "flat" or u_m.size == 0:
            return np.zeros(u_m.shape, np.float32)
        u, v, footprint = u_m.reshape(-1), v_m.reshape(-1), footprint_m.reshape(-1)
        scale = TEX_PX / self.size_m
        out = self._lookup(u * np.float32(scale), v * np.float32(scale), footprint * scale)
        if self.brick_rows:
            out = out + self._brick_tones(u, v, footprint, out)
        elif not self.periodic:
            a = np.float32(scale / _GOLDEN)
            out = (out + self._lookup((_COS * u - _SIN * v) * a + np.float32(37.3),
                                      (_SIN * u + _COS * v) * a + np.float32(91.7), footprint * a)) * _HALF_SQRT2
        return out.reshape(u_m.shape)

    def _brick_tones(self, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray, grid: np.ndarray) -> np.ndarray:
        """Each brick's own tone (the periodic tile's jitter, +-0.3), on the brick part of a pixel.

        The brick is found as the tile draws it: course = floor(v / course height), column =
        floor(u / brick width + half a brick on odd courses). The mortar grid's filtered value ``grid`` gives
        the share of the pixel that is brick; a pixel wider than about a course averages many tones,
        so the tone fades out between half a course and one and a half."""
        course_m = self.size_m / self.brick_rows
        course = np.floor(v_m / np.float32(course_m)).astype(np.int64)
        column = np.floor(u_m / np.float32(2.0 * course_m) + 0.5 * (course & 1)).astype(np.int64)
        h = (course * 0x9E3779B1 + column * 0x85EBCA77 + self.seed * 0xC2B2AE3D) & 0xFFFFFFFF
        for mult in (0x2C1B3C6D, 0x297A2D39):          # integer mixing: neighbouring bricks uncorrelated
            h ^= h >> 15
            h = (h * mult) & 0xFFFFFFFF
        h ^= h >> 15
        jitter = (h.astype(np.float64) * (0.6 / 2.0 ** 32) - 0.3).astype(np.float32)
        brick_share = np.clip((grid + 1.0) / (1.0 + _BRICK), 0.0, 1.0)
        fade = np.clip(1.5 - footprint_m / np.float32(course_m), 0.0, 1.0)
        return (jitter * brick_share * fade).astype(np.float32)

    def _lookup(self, x_tex: np.ndarray, y_tex: np.ndarray, footprint_tex: np.ndarray) -> np.ndarray:
        """Bilinear lookup at texel coordinates (1-D), in the blurred level that fits the footprint."""
        x = np.mod(x_tex, TEX_PX).astype(np.float32)
        y = np.mod(y_tex, TEX_PX).astype(np.float32)
        level = np.clip(np.floor(np.log2(np.maximum(footprint_tex, 1e-6))) + 1, 0, MIP_LEVELS - 1).astype(np.int8)
        out = np.empty(x.size, np.float32)
        levels_used = np.unique(level)
        for k in levels_used:                        # bilinear lookup in the level for this distance
            sel = slice(None) if len(levels_used) == 1 else np.flatnonzero(level == k)
            out[sel] = _remap_wrap(self.levels[k], x[sel], y[sel])
        return out


def _remap_wrap(tile: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a periodic tile at texel coordinates (1-D arrays), via cv2.remap."""
    n = x.size
    cols = 1024                                  # remap maps must stay under 32767 rows and columns
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    res = cv2.remap(tile, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return res.reshape(-1)[:n]


_BRICK = 0.4            # a brick's mean pattern value (mortar is -1)


def _pattern(spec: dict, where: str, base_dir: Path | None = None) -> np.ndarray:
    kind = spec.get("kind", "noise")
    n = TEX_PX
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) / n
    if kind == "noise":
        rng = np.random.default_rng(int(spec.get("seed", 0)))
        beta = float(spec.get("beta", 1.0))
        f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n)))
        f[0, 0] = 1.0
        spectrum = np.fft.fft2(rng.standard_normal((n, n))) / f ** beta
        spectrum[0, 0] = 0.0
        p = np.real(np.fft.ifft2(spectrum))
        return p / (3.0 * p.std())                   # about +-1 at 3 sigma
    if kind == "checker":
        k = int(spec.get("squares", 8))
        return np.where((np.floor(xx * k) + np.floor(yy * k)) % 2 == 0, 1.0, -1.0)
    if kind == "stripes":
        k = int(spec.get("stripes", 8))
        return np.sin(2 * np.pi * k * xx)
    if kind == "bricks":
        rows = int(spec.get("rows", 8))
        row = np.floor(yy * rows)
        shifted = xx * rows / 2 + 0.5 * (row % 2)
        mortar = (np.abs(yy * rows - np.round(yy * rows)) < 0.06) | (np.abs(shifted - np.round(shifted)) < 0.03)
        if spec.get("periodic", True) is False:
            return np.where(mortar, -1.0, _BRICK)        # the grid alone; Texture adds each brick's tone
        rng = np.random.default_rng(int(spec.get("seed", 0)))
        jitter = rng.uniform(-0.3, 0.3, (rows, rows + 1))[row.astype(int) % rows,
                                                        np.floor(shifted).astype(int) % (rows + 1)]
        return np.where(mortar, -1.0, _BRICK + jitter)
    if kind == "flat":
        return np.zeros((n, n))
    if kind == "image":
        path = spec.get("path")
        if not path:
            raise DataError(f"{where}: texture kind 'image' needs a 'path'")
        p = Path(path)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p                       # relative to the scene file
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DataError(f"{where}: texture image '{path}' cannot be read")
        g = cv2.resize(img, (n, n), interpolation=cv2.INTER_AREA).astype(np.float32)
        return (g - g.mean()) / max(3.0 * g.std(), 1e-3)
    raise DataError(f"{where}: texture kind {kind!r} unknown (noise, checker, stripes, bricks, flat, image)")


def make_texture(spec: dict | None, where: str = "texture", base_dir: Path | None = None) -> Texture:
    spec = dict(spec or {"kind": "flat"})
    size_m = float(spec.get("size_m", 1.0))
    if not size_m > 0:
        raise DataError(f"{where}: size_m = {size_m}: must be > 0")
    kind = spec.get("kind", "noise")
    base = np.clip(_pattern(spec, where, base_dir), -1.0, 1.0).astype(np.float32)   # an unknown kind says so first
    periodic = spec.get("periodic", True)
    if not isinstance(periodic, bool):
        raise DataError(f"{where}: periodic = {periodic!r}: must be true or false")
    if not periodic and kind not in ("noise", "image", "bricks"):
        raise DataError(f"{where}: periodic = false is for kind 'noise', 'image' or 'bricks', not {kind!r}")
    levels = [base]
    for k in range(1, MIP_LEVELS):
        sigma = 0.5 * 2 ** k
        pad = int(min(TEX_PX // 2, math.ceil(3 * sigma)))      # wrap so the blurred tile still tiles
        wide = np.pad(base, pad, mode="wrap")
        levels.append(np.ascontiguousarray(cv2.GaussianBlur(wide, (0, 0), sigma)[pad:-pad, pad:-pad]))
    rows = int(spec.get("rows", 8)) if kind == "bricks" and not periodic else 0
    if rows and rows % 2:
        raise DataError(f"{where}: rows = {rows}: non-periodic bricks need an even number of courses per tile")
    return Texture(kind, size_m, float(spec.get("contrast", 0.6)), levels, periodic, rows,
                   int(spec.get("seed", 0)))


# ------------------------------------------------------------------------------------------- primitives
def _vec(d: dict, key: str, n: int, where: str, default=None) -> np.ndarray:
    v = d.get(key, default)
    if v is None:
        raise DataError(f"{where}: missing '{key}'")
    try:
        a = np.asarray(v, dtype=np.float64).reshape(n)
    except (ValueError, TypeError) as exc:
        raise DataError(f"{where}: '{key}' = {v!r}: must be {n} numbers") from exc
    if not np.all(np.isfinite(a)):
        raise DataError(f"{where}: '{key}' = {v!r}: must be finite")
    return a


@dataclass
class Primitive:
    kind: str
    name: str
    reflectance: float
    texture: Texture


@dataclass
class Plane(Primitive):
    point: np.ndarray = None
    normal: np.ndarray = None
    axis_u: np.ndarray = None
    axis_v: np.ndarray = None
    extent: np.ndarray | None = None     # half sizes along u, v; None = infinite


@dataclass
class Box(Primitive):
    center: np.ndarray = None
    half: np.ndarray = None
    rot: np.ndarray = None               # world_from_box (yaw about z)


@dataclass
class Cylinder(Primitive):
    center: np.ndarray = None            # x, y
    radius: float = 0.0
    z_top: float = 0.0
    z_bottom: float = 0.0


def _plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two in-plane unit axes; v points 'down' (towards +z) for vertical planes."""
    n = normal / np.linalg.norm(normal)
    ref = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    v = ref - n * (ref @ n)
    v /= np.linalg.norm(v)
    u = np.cross(v, n)
    return u, v


def make_primitive(d: dict, index: int, base_dir: Path | None = None) -> Primitive:
    kind = d.get("kind")
    name = str(d.get("name", f"{kind}{index}"))
    where = f"primitive {index} ({name})"
    refl = float(d.get("reflectance", 0.5))
    if not 0.0 <= refl <= 1.0:
        raise DataError(f"{where}: reflectance = {refl}: must be from 0 to 1")
    tex = make_texture(d.get("texture"), f"{where} texture", base_dir)
    if kind == "plane":
        n = _vec(d, "normal", 3, where)
        if np.linalg.norm(n) < 1e-9:
            raise DataError(f"{where}: normal must not be zero")
        n = n / np.linalg.norm(n)
        u, v = _plane_axes(n)
        ext = d.get("extent")
        return Plane(kind, name, refl, tex, _vec(d, "point", 3, where), n, u, v,
                     None if ext is None else _vec(d, "extent", 2, where))
    if kind == "box":
        size = _vec(d, "size", 3, where)
        if np.any(size <= 0):
            raise DataError(f"{where}: size must be positive")
        yaw = math.radians(float(d.get("yaw_deg", 0.0)))
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Box(kind, name, refl, tex, _vec(d, "center", 3, where), size / 2.0, rot)
    if kind == "cylinder":
        r = float(d.get("radius", 0.0))
        zt, zb = float(d.get("z_top", -2.0)), float(d.get("z_bottom", 0.0))
        if r <= 0 or zt >= zb:
            raise DataError(f"{where}: needs radius > 0 and z_top < z_bottom (z is down)")
        return Cylinder(kind, name, refl, tex, _vec(d, "center", 2, where), r, zt, zb)
    raise DataError(f"{where}: kind {kind!r} unknown (plane, box, cylinder)")


@dataclass
class Scene:
    name: str
    primitives: list[Primitive]
    background: float = 0.02
    source: str = ""
    texture_filter: str = "isotropic"      # or "anisotropic" (sitl/raycast.py, docs/simulation.md "Sim v2")

    def index(self, name: str) -> int:
        for i, p in enumerate(self.primitives):
            if p.name == name:
                return i
        raise DataError(f"scene '{self.name}' has no primitive named {name!r}")


def scene_from_dict(data: dict, source: str = "<dict>", base_dir: Path | None = None) -> Scene:
    """Build a scene from a dict with the file's keys; relative image paths resolve against ``base_dir``."""
    prims = data.get("primitive")
    if not isinstance(prims, list) or not prims:
        raise DataError(f"scene {source}: needs a non-empty [[primitive]] list")
    try:
        built = [make_primitive(p, i, base_dir) for i, p in enumerate(prims)]
    except DataError as exc:
        raise DataError(f"scene {source}: {exc}") from exc
    texture_filter = data.get("texture_filter", "isotropic")
    if texture_filter not in TEXTURE_FILTERS:
        raise DataError(f"scene {source}: texture_filter = {texture_filter!r}: must be one of "
                        f"{', '.join(TEXTURE_FILTERS)}")
    return Scene(str(data.get("name", Path(source).stem)), built, float(data.get("background", 0.02)), source,
                 texture_filter)


def load_scene(path: str | Path) -> Scene:
    """Read a scene from a .toml or .json file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise DataError(f"scene file '{p}' cannot be read: {exc.strerror}") from exc
    try:
        data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"scene file '{p}' is not valid {p.suffix[1:].upper()}: {exc}") from exc
    return scene_from_dict(data, str(p), p.resolve().parent)


def builtin_names() -> list[str]:
    return sorted(p.stem for p in SCENE_DIR.glob("*.toml"))


def get_scene(name_or_path: str) -> Scene:
    """A built-in scene by name (room, corridor, yard, park, screen) or a scene file path."""
    p = SCENE_DIR / f"{name_or_path}.toml"
    if p.exists():
        return load_scene(p)
    if Path(name_or_path).suffix in (".toml", ".json"):
        return load_scene(name_or_path)
    raise DataError(f"scene {name_or_path!r}: not a built-in ({', '.join(builtin_names())}) nor a scene file")
