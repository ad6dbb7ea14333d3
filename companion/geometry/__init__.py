"""Obstacle geometry: a depth image becomes the 72 distances of OBSTACLE_DISTANCE.

A pure function of (depth frame, camera intrinsics, camera mount, vehicle
roll/pitch at capture time). Frames and formulas (docs/geometry.md has the
derivations):

- Pixel (u, v) with optical-axis depth Z is the point
  ``Z * ((u - cx)/fx, (v - cy)/fy, 1)`` in the camera optical frame
  (x right, y down, z forward), i.e. ``Z * (1, a_u, b_v)`` in camera FRD.
- The mount rotates it into body FRD: ``R_mount = Rz(yaw) Ry(pitch) Rx(roll)``.
- The vehicle's roll and pitch level it: ``R_level = Ry(pitch) Rx(roll)``.
  The levelled frame keeps the vehicle's heading (x forward, y right) but its
  z is straight down, so "height" means height above or below the camera.
- bearing = atan2(y, x) of the levelled point (clockwise, 0 = ahead);
  horizontal range = hypot(x, y); height = -z (up positive).

Obstacle points are selected by a height band in the levelled frame
(``band_low_m .. band_high_m`` relative to the camera), never by image row.
Each element is the minimum horizontal range over *all* its points.

Values follow docs/autopilot-contract.md exactly:
  65535            not observed (fewer than ``min_points`` informative pixels,
                   or outside every camera's field of view)
  max_distance + 1 observed and free
  min..max         the nearest obstacle, too-close returns clamped to min; never 0

Per-pixel classification (Z = depth_m, r = horizontal range, h = height):
  Z > 0, floor(r) <= max, h in the band        obstacle at r (clamped up to min)
  Z = -inf (ZED "too close")                   obstacle at min_distance
  Z > 0 with floor(r) > max, or Z = +inf, on
  a ray that stays in the band out to max + 1  free evidence (max + 1)
  anything else (NaN, 0, negative, floor or
  ceiling points, excluded pixels)             ignored: says nothing
A sector with at least ``min_points`` obstacle-or-free pixels is observed.
The band test is done as a per-ray range limit (h = r * slope), so all three
cases are one comparison per pixel, and shortening any depth can only lower
an element — the property tests check exactly that.

Speed: everything that depends only on (intrinsics, mount, roll, pitch,
layout, band) is a per-pixel table (built once per attitude, a few kept);
the per-frame work is a handful of cv2 operations into preallocated arrays
and one histogram over (element, cm) keys (``cv2.calcHist``, reading only the
pixels taken), which gives the exact per-element minimum in whole
centimetres and the point count in one pass.
"""

from __future__ import annotations

import atexit
import logging
import math
import os
import threading
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import ObstacleConfig
from ..errors import ConfigError, SourceError
from ..frame import Intrinsics, Mount, body_from_mount, level_from_body, rot_z
from ..workers import helper

log = logging.getLogger("companion.geometry")

__all__ = [
    "UNKNOWN_CM", "SectorLayout", "make_layout", "resolve_layout_kind", "obstacle_distances_cm",
    "merge_distances", "guard_distances", "camera_span_deg", "band_loop_distances_cm", "band_loop_layout",
    "clear_cache", "prepare_tables", "prepare_tables_async", "use_table_process", "start_table_process",
    "ahead_state", "supported_distances_cm", "support_px", "range_sigma_cm",
]

UNKNOWN_CM = 65535           # UINT16_MAX: not observed
COUNT = 72                   # OBSTACLE_DISTANCE always carries 72 elements
PX4_INCREMENT_DEG = 5.0      # PX4's internal bin size; see the contract


@dataclass(frozen=True)
class SectorLayout:
    """Where the 72 elements point, in body FRD, clockwise, 0 = straight ahead.

    Element j is centred at ``angle_offset_deg + j * increment_deg`` and covers
    ``[centre - increment/2, centre + increment/2)``.
    """

    kind: str                 # 'fov' or 'px4'
    increment_deg: float
    angle_offset_deg: float   # centre of element 0
    count: int = COUNT

    def __post_init__(self) -> None:
        if self.kind not in ("fov", "px4"):
            raise ValueError(f"SectorLayout kind {self.kind!r}: must be 'fov' or 'px4'")
        if self.count != COUNT:
            raise ValueError(f"SectorLayout count {self.count}: OBSTACLE_DISTANCE has {COUNT} elements")
        if not (math.isfinite(self.increment_deg) and self.increment_deg > 0.0
                and self.increment_deg * self.count <= 360.0 + 1e-9):
            raise ValueError(f"SectorLayout increment_deg {self.increment_deg!r}: must be > 0 and "
                             f"cover at most 360 degrees in {self.count} elements")
        if not math.isfinite(self.angle_offset_deg):
            raise ValueError("SectorLayout angle_offset_deg must be finite")

    @property
    def start_deg(self) -> float:
        """Left edge of element 0."""
        return self.angle_offset_deg - self.increment_deg / 2.0

    def centres_deg(self) -> np.ndarray:
        """float64[72]: centre bearing of each element, wrapped to (-180, 180]."""
        return _wrap180(self.angle_offset_deg + self.increment_deg * np.arange(self.count))

    def element_of(self, bearing_deg) -> np.ndarray:
        """int[...]: element index of each bearing, -1 where outside the layout."""
        rel = np.mod(np.asarray(bearing_deg, dtype=np.float64) - self.start_deg, 360.0)
        idx = np.floor(rel / self.increment_deg).astype(np.int64)
        if self.kind == "px4":
            return idx % self.count
        return np.where(idx < self.count, idx, -1)


def _wrap180(deg):
    """Wrap degrees to (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(deg, dtype=np.float64), 360.0)


def camera_span_deg(intrinsics: Intrinsics, mount: Mount) -> tuple[float, float]:
    """(left, right) body-frame bearing of the image's outer pixel edges, degrees.

    Taken along the principal row (v = cy) with the vehicle level; ``right -
    left`` equals ``intrinsics.hfov_deg`` for a centred principal point and a
    level camera. ``left`` is wrapped to (-180, 180]; ``right > left``.
    """
    r = body_from_mount(mount)
    bearings = []
    for u in (-0.5, intrinsics.width - 0.5):
        d = r @ np.array([1.0, (u - intrinsics.cx) / intrinsics.fx, 0.0])
        bearings.append(math.degrees(math.atan2(d[1], d[0])))
    left = float(_wrap180(bearings[0]))
    width = (bearings[1] - bearings[0]) % 360.0
    return left, left + width


def _covering_arc(arcs: list[tuple[float, float]]) -> tuple[float, float]:
    """Smallest arc (start, width) that covers every (start, width) arc on the circle."""
    best = None
    for s, _ in arcs:
        extent = max(((s2 - s) % 360.0) + w2 for s2, w2 in arcs)
        if best is None or extent < best[1]:
            best = (s, extent)
    start, width = best
    return (start, 360.0) if width >= 360.0 else (start, width)


def make_layout(kind: str, cameras: list[tuple[Intrinsics, Mount]]) -> SectorLayout:
    """The element layout for one message covering all ``cameras``.

    ``fov``: 72 elements spread over the cameras' combined horizontal field of
    view (finest resolution; for ArduPilot). ``increment = span / 72`` and
    ``angle_offset`` is the centre of element 0 (not the left edge).
    ``px4``: 5-degree elements centred on multiples of 5 degrees, element 0
    straight ahead, full 360 degrees (65535 outside the cameras' view).
    """
    if kind not in ("fov", "px4"):
        raise ConfigError(f"obstacle layout {kind!r}: must be 'fov' or 'px4' "
                          "(resolve 'auto' from the autopilot first)")
    if kind == "px4":
        return SectorLayout("px4", PX4_INCREMENT_DEG, 0.0)
    if not cameras:
        raise ConfigError("obstacle layout 'fov' needs at least one camera")
    arcs = []
    for intr, mount in cameras:
        left, right = camera_span_deg(intr, mount)
        arcs.append((left, right - left))
    start, width = _covering_arc(arcs)
    inc = width / COUNT
    return SectorLayout("fov", inc, float(_wrap180(start + inc / 2.0)))


def resolve_layout_kind(configured: str, autopilot: str | None) -> str:
    """'fov' or 'px4' from the config value ('auto'|'fov'|'px4') and the autopilot kind.

    PX4 always gets 'px4': its reader mishandles elements narrower than 5
    degrees in BODY_FRD (it reads past the array), whatever the config says.
    'auto' gives 'fov' for ArduPilot and 'px4' for an autopilot not yet heard,
    the layout both autopilots read correctly. Same rule as Pipeline.layout_kind.
    """
    if configured not in ("auto", "fov", "px4"):
        raise ConfigError(f"config key 'obstacle.layout' = {configured!r}: must be auto, fov or px4")
    if autopilot == "px4":
        return "px4"
    if configured == "auto":
        return "fov" if autopilot == "ardupilot" else "px4"
    return configured


# --- cached per-pixel tables -------------------------------------------------------------
@dataclass(frozen=True)
class _Tables:
    base: np.ndarray       # float32 HxW: (row + 1) * nbins - min_cm; rows 0 and 73 lie outside
    k100: np.ndarray       # float32 HxW: horizontal cm per metre of Z
    r_band: np.ndarray     # float32 HxW: largest range (cm) at which the ray is still in the band
    nbins: int             # bins per row: min..max cm, then max + 1 (free)
    slot: tuple | None = None   # (TableProcess, slot) when the arrays are a table process's shared slot


_BLOCK_ROWS = 90           # rows per block: a block's temporaries fit a 2 MB L2 cache


class _Scratch:
    """One thread's temporaries for a block of rows: small enough to stay in the CPU cache across the
    dozen passes over a block."""

    def __init__(self, blk: tuple[int, int]):
        f32 = lambda: np.empty(blk, np.float32)            # noqa: E731
        self.fa, self.fb, self.fc, self.fd = f32(), f32(), f32(), f32()
        self.fe, self.ff = f32(), f32()
        self.u8 = np.empty(blk, np.uint8)
        self.m1, self.m2 = np.empty(blk, np.uint8), np.empty(blk, np.uint8)
        self.flag = np.empty(blk, np.bool_)
        self.r_floor = np.full(blk, np.finfo(np.float32).tiny, np.float32)   # range > 0
        self.hist = np.empty((0, 1), np.float32)           # this thread's (element, cm) histogram

    def histogram(self, nbins: int) -> np.ndarray:
        if self.hist.shape[0] != nbins:
            self.hist = np.empty((nbins, 1), np.float32)
        return self.hist


class _Workspace:
    """Scratch arrays for one image size, reused every frame.

    The image is processed in blocks of rows, and its two halves by two threads (``_PARTS``), each
    with its own block temporaries; nothing is allocated per frame (a fresh 1 MB array costs a page
    fault per 4 KiB). Guarded by ``_LOCK``.
    """

    def __init__(self, shape: tuple[int, int]):
        self.shape = shape
        blk = (min(_BLOCK_ROWS, shape[0]), shape[1])
        self.parts = [_Scratch(blk) for _ in range(_PARTS)]
        self.keys = np.empty(shape, np.float32)
        self.take = np.empty(shape, np.uint8)
        self.spare: list[_Tables] = []                     # evicted tables, buffers to reuse
        self.ahead: _Scratch | None = None                 # prepare_tables' block temporaries

    def new_tables(self, nbins: int) -> _Tables:
        if self.spare:
            t = self.spare.pop()
            return _Tables(t.base, t.k100, t.r_band, nbins)
        return _Tables(*(np.empty(self.shape, np.float32) for _ in range(3)), nbins)


# Two threads, each on half the rows: OpenCV releases the GIL (a 640x360 frame: 2.4 ->
# 2.0 ms on the 2-core AMD host, whose cores slow each other down; more on dedicated cores). Small
# images stay on one.
_PARTS = 2 if (os.cpu_count() or 1) >= 2 else 1
_PARALLEL_MIN_PX = 65536


_LOCK = threading.Lock()
_CACHE: "OrderedDict[tuple, _Tables]" = OrderedDict()
_CACHE_SIZE = 4
_WORK: "OrderedDict[tuple[int, int], _Workspace]" = OrderedDict()   # a few image sizes
_WORK_SIZE = 3
_ROWS = COUNT + 2          # row 0: left of the layout, rows 1..72: elements, row 73: right of it


def clear_cache() -> None:
    """Forget the cached per-pixel tables and scratch arrays (tests; a new calibration)."""
    with _LOCK:
        for t in _CACHE.values():
            _release(t)
        _CACHE.clear()
        _WORK.clear()


def _release(t: _Tables) -> None:
    """A dropped table's shared slot goes back to its process (caller holds _LOCK)."""
    if t.slot is not None:
        t.slot[0].release(t.slot[1])


def _table_key(intrinsics: Intrinsics, mount: Mount, roll_rad: float, pitch_rad: float, layout: SectorLayout,
               cfg: ObstacleConfig) -> tuple:
    return (intrinsics, mount, float(roll_rad), float(pitch_rad), layout, cfg.band_low_m, cfg.band_high_m,
            cfg.min_distance_cm, cfg.max_distance_cm)


def _workspace(shape: tuple[int, int]) -> _Workspace:
    """The scratch arrays for this image size (caller holds _LOCK)."""
    w = _WORK.get(shape)
    if w is None:
        w = _WORK[shape] = _Workspace(shape)
        if len(_WORK) > _WORK_SIZE:          # e.g. evaluation over data sets of many sizes
            _WORK.popitem(last=False)
    else:
        _WORK.move_to_end(shape)
    return w


def _keep(w: _Workspace, key: tuple, t: _Tables) -> None:
    """Cache new tables, the oldest making way (caller holds _LOCK)."""
    _CACHE[key] = t
    if len(_CACHE) > _CACHE_SIZE:
        _, old = _CACHE.popitem(last=False)
        if old.slot is not None:
            _release(old)
        elif old.k100.shape == w.shape:
            w.spare.append(old)


def _halves(h: int, w: int) -> list[tuple[int, int]]:
    """The row ranges the threads take (see _PARTS)."""
    return [(0, h // 2), (h // 2, h)] if _PARTS > 1 and h * w >= _PARALLEL_MIN_PX else [(0, h)]


def _blocks(row0: int, row1: int):
    """The (r0, r1) row blocks of rows row0..row1: tables built ahead and in the call are built on the
    same blocks, which is what keeps them bit-identical."""
    for r0 in range(row0, row1, _BLOCK_ROWS):
        yield r0, min(r0 + _BLOCK_ROWS, row1)


def _nbins(cfg: ObstacleConfig) -> int:
    """Histogram bins per element: min..max cm, then max + 1 (free)."""
    return cfg.max_distance_cm - cfg.min_distance_cm + 2


def _outer(row_coef: np.ndarray, col_coef: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out[v, u] = row_coef[v] + col_coef[u]`` in float32."""
    return np.add(row_coef[:, None], col_coef[None, :], out=out)


def _inverse(x: float) -> float:
    return math.inf if x == 0.0 else 1.0 / x


_F = np.float32
_ATAN_P = (_F(8.05374449538e-2), _F(1.38776856032e-1), _F(1.99777106478e-1), _F(3.33329491539e-1))
_NEAR_BOUNDARY = 1e-3      # element coordinates this close to a whole number get the exact arctan2


def _approx_arctan2(y: np.ndarray, x: np.ndarray, out: np.ndarray, t: np.ndarray, u: np.ndarray,
                    m1: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """arctan2(y, x) in float32 to ~3e-7 rad (Cephes' atanf polynomial after reduction to [0, 1] and
    around pi/4), from whole-array passes; selections by OpenCV's masked copy, as numpy's masked
    operations branch per pixel. t, u: float32 scratch; m1, m2: uint8 scratch; all of y's shape."""
    np.abs(x, out=t)
    np.abs(y, out=u)
    cv2.compare(u, t, cv2.CMP_GT, dst=m1)                # |y| > |x|: the angle is pi/2 - atan(|x| / |y|)
    np.maximum(t, u, out=out)
    np.minimum(t, u, out=t)
    np.maximum(out, _F(1e-30), out=out)
    np.divide(t, out, out=t)                             # q = min / max, in [0, 1]
    cv2.compare(t, 0.41421356, cv2.CMP_GT, dst=m2)       # q > tan(pi/8): atan q = pi/4 + atan((q-1)/(q+1))
    np.subtract(t, _F(1.0), out=u)
    np.add(t, _F(1.0), out=out)
    np.divide(u, out, out=u)
    cv2.copyTo(u, m2, t)
    np.multiply(t, t, out=u)
    np.multiply(u, _ATAN_P[0], out=out)
    out -= _ATAN_P[1]
    out *= u
    out += _ATAN_P[2]
    out *= u
    out -= _ATAN_P[3]
    out *= u
    out *= t
    out += t
    np.add(out, _F(math.pi / 4), out=u)
    cv2.copyTo(u, m2, out)
    np.subtract(_F(math.pi / 2), out, out=u)
    cv2.copyTo(u, m1, out)
    cv2.compare(x, 0.0, cv2.CMP_LT, dst=m1)
    np.subtract(_F(math.pi), out, out=u)
    cv2.copyTo(u, m1, out)
    cv2.compare(y, 0.0, cv2.CMP_LT, dst=m1)
    np.negative(out, out=u)
    cv2.copyTo(u, m1, out)
    return out


# cv2.phase (OpenCV's SIMD atan2) is within 1.67e-4 rad with this machine's OpenCV 5.1 (measured
# over 4e7 directions). Pixels closer than the margin to an element boundary take np.arctan2's element
# instead; the margin covers the phase's error plus float32 rounding of f (< 1e-5 elements). Another
# build (NEON on a Jetson) may differ, so the phase is checked once against float64 arctan2 and the
# polynomial is used if it is off by more than _PHASE_ERROR_RAD anywhere on the check grid.
_PHASE_ERROR_RAD = 1.75e-4
_PHASE_MARGIN_RAD = 1.5 * _PHASE_ERROR_RAD
_PHASE_OK: bool | None = None


def _phase_is_accurate() -> bool:
    global _PHASE_OK
    if _PHASE_OK is None:
        th = np.linspace(-math.pi, math.pi, 200_003)
        mag = np.exp(np.linspace(-4.0, 8.0, th.size))[::-1]
        x, y = (mag * np.cos(th)).astype(np.float32), (mag * np.sin(th)).astype(np.float32)
        got = cv2.phase(x.reshape(1, -1), y.reshape(1, -1)).ravel().astype(np.float64)
        exact = np.arctan2(y.astype(np.float64), x.astype(np.float64))
        err = np.abs((got - exact + math.pi) % (2 * math.pi) - math.pi)
        _PHASE_OK = bool(np.all(np.isfinite(got)) and err.max() <= _PHASE_ERROR_RAD)
    return _PHASE_OK


class _TableBuilder:
    """Per-pixel tables for one (camera, mount, attitude, layout, band), built block by block."""

    def __init__(self, intr: Intrinsics, mount: Mount, roll_rad: float, pitch_rad: float,
                 layout: SectorLayout, cfg: ObstacleConfig, nbins: int):
        # Rotate the levelled frame so the layout's middle is straight ahead: atan2 in
        # (-180, 180] then needs no wrap-around, and f = bearing / increment + 36 is the
        # fractional element index (inside the layout iff 0 <= f < 72).
        mid_deg = layout.start_deg + layout.increment_deg * layout.count / 2.0
        m = rot_z(-math.radians(mid_deg)) @ level_from_body(roll_rad, pitch_rad) @ body_from_mount(mount)
        # The levelled direction per metre of Z is m @ (1, a_u, b_v): each component is
        # an outer sum of a row term and a column term (exact; no per-pixel matrix product).
        a = (np.arange(intr.width, dtype=np.float64) - intr.cx) / intr.fx
        b = (np.arange(intr.height, dtype=np.float64) - intr.cy) / intr.fy
        f32 = np.float32
        # Stored negated (exact): cv2.phase of the negated direction is bearing + pi in [0, 2 pi),
        # continuous across the layout, so f = phase * scale + (36 - pi * scale) needs no wrap.
        self.xn = ((-100.0 * m[0, 2] * b).astype(f32), (-100.0 * (m[0, 0] + m[0, 1] * a)).astype(f32))
        self.yn = ((-100.0 * m[1, 2] * b).astype(f32), (-100.0 * (m[1, 0] + m[1, 1] * a)).astype(f32))
        # The band as a range limit along each ray: height h = Z * up and range r = Z * k,
        # so low <= h <= high  <=>  r <= k / s with s = max(up / high, up / low) >= 0
        # (the band holds 0); up / high and up / low are outer sums themselves.
        with np.errstate(invalid="ignore", over="ignore"):
            inv_hi, inv_lo = _inverse(cfg.band_high_m), _inverse(cfg.band_low_m)
            self.u_hi = ((-m[2, 2] * inv_hi * b).astype(f32), (-(m[2, 0] + m[2, 1] * a) * inv_hi).astype(f32))
            self.u_lo = ((-m[2, 2] * inv_lo * b).astype(f32), (-(m[2, 0] + m[2, 1] * a) * inv_lo).astype(f32))
        self.scale = math.degrees(1.0) / layout.increment_deg
        self.px4 = layout.kind == "px4"
        self.nbins, self.lo_cm = nbins, cfg.min_distance_cm
        self.phase_off = _F(COUNT / 2.0 - math.pi * self.scale)
        self.margin = _F(_PHASE_MARGIN_RAD * self.scale)    # element units
        self.fast_bearing = _phase_is_accurate()

    def _coordinate(self, bearing_rad: np.ndarray, out: np.ndarray) -> np.ndarray:
        """f = bearing / increment + 36 in float32, one rounding per step (no FMA: reproducible)."""
        np.multiply(bearing_rad, _F(self.scale), out=out)
        out += _F(COUNT / 2.0)
        return out

    def _elements(self, f: np.ndarray) -> np.ndarray:
        """The element coordinate f made an element index, in place: rows -1 and 72 are outside."""
        if self.px4:  # full circle: a bearing exactly 180 degrees from mid is element 0
            np.subtract(f, _F(COUNT), out=f, where=f >= COUNT)
        return np.floor(np.clip(f, -0.5, COUNT + 0.5, out=f), out=f)

    def _exact_elements(self, y100: np.ndarray, x100: np.ndarray) -> np.ndarray:
        """The elements from numpy's arctan2: the definition both fast bearings reproduce bit for bit."""
        a = np.arctan2(y100, x100)
        return self._elements(self._coordinate(a, a))

    def _elements_phase(self, w: _Scratch, n: int, xn: np.ndarray, yn: np.ndarray, k100: np.ndarray) -> np.ndarray:
        """Element index per pixel (floored, -1 and 72 outside) from cv2.phase of the negated direction:
        bearing + pi in [0, 2 pi), one SIMD pass, within _PHASE_ERROR_RAD."""
        f = cv2.phase(xn, yn, angle=w.fc[:n])
        f *= self.scale
        f += self.phase_off
        e = np.floor(f, out=w.fd[:n])
        np.subtract(f, e, out=f)                         # fraction of the element coordinate, [0, 1)
        # Pixels within the phase's error of a boundary (|fraction - 1/2| > 1/2 - margin), and rays
        # with no bearing (straight up or down: phase(0, 0) = 0), get np.arctan2's element.
        cv2.absdiff(f, 0.5, dst=f)
        near = np.flatnonzero(np.greater(f, _F(0.5) - self.margin, out=w.flag[:n]))   # bool: fast path
        if cv2.minMaxLoc(k100)[0] == 0.0:
            near = np.union1d(near, np.flatnonzero(k100.ravel() == 0.0))
        np.clip(e, -1.0, float(COUNT), out=e)
        if near.size:
            e.ravel()[near] = self._exact_elements(-yn.ravel()[near], -xn.ravel()[near])
        return e

    def _elements_polynomial(self, w: _Scratch, n: int, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
        """The same from a float32 polynomial (for an OpenCV whose phase fails the accuracy check):
        np.arctan2 where f lies within _NEAR_BOUNDARY of a whole number (the polynomial is off by
        < 2e-5 there). xn and yn are overwritten."""
        x100 = np.negative(xn, out=xn)
        y100 = np.negative(yn, out=yn)
        a = _approx_arctan2(y100, x100, w.fc[:n], w.fe[:n], w.ff[:n], w.m1[:n], w.m2[:n])
        f = self._coordinate(a, w.fd[:n])
        np.subtract(f, np.rint(f, out=w.fe[:n]), out=w.fe[:n])
        near = np.flatnonzero(np.abs(w.fe[:n], out=w.fe[:n]) < _NEAR_BOUNDARY)
        if near.size:
            a.ravel()[near] = np.arctan2(y100.ravel()[near], x100.ravel()[near])
        return self._elements(self._coordinate(a, w.fd[:n]))

    def block(self, w: _Scratch, r0: int, r1: int, t: _Tables) -> None:
        n = r1 - r0
        k100, r_band, base = t.k100[r0:r1], t.r_band[r0:r1], t.base[r0:r1]
        xn = _outer(self.xn[0][r0:r1], self.xn[1], w.fa[:n])       # minus the levelled direction
        yn = _outer(self.yn[0][r0:r1], self.yn[1], w.fb[:n])
        # numpy, not cv2.magnitude / cv2.addWeighted: those round differently in their SIMD body and
        # scalar tail, and where the tail falls depends on OpenCV's thread split, so the tables
        # differed by an ulp from run to run (and a floor() at a whole number with them).
        np.multiply(xn, xn, out=k100)
        k100 += np.multiply(yn, yn, out=w.fe[:n])
        np.sqrt(k100, out=k100)
        # Only whole parts of the element coordinate f = bearing / increment + 36 are used; np.arctan2
        # (scalar libm without AVX-512) was most of the table's cost, so a fast bearing decides every
        # pixel far from a boundary and np.arctan2 the rest: the same tables bit for bit.
        if self.fast_bearing:
            e = self._elements_phase(w, n, xn, yn, k100)
        else:
            e = self._elements_polynomial(w, n, xn, yn)
        cv2.addWeighted(e, float(self.nbins), e, 0.0, float(self.nbins - self.lo_cm), dst=base)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u_hi = _outer(self.u_hi[0][r0:r1], self.u_hi[1], w.fa[:n])
            u_lo = _outer(self.u_lo[0][r0:r1], self.u_lo[1], w.fb[:n])
            s = np.fmax(u_hi, u_lo, out=w.fa[:n])
            np.divide(k100, s, out=r_band)              # s = 0: a level ray, no limit
            np.abs(r_band, out=r_band)                  # s = -0.0 (exactly level) gave -inf


def _check_inputs(depth_m: np.ndarray, intr: Intrinsics, exclude_mask) -> np.ndarray:
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2:
        raise SourceError(f"depth_m must be a 2-D array, got {type(depth_m).__name__} "
                          f"{getattr(depth_m, 'shape', '')}")
    if depth_m.shape != (intr.height, intr.width):
        raise SourceError(f"depth_m shape {depth_m.shape} does not match intrinsics "
                          f"{intr.height}x{intr.width}")
    if depth_m.dtype != np.float32 and not np.issubdtype(depth_m.dtype, np.floating):
        raise SourceError(f"depth_m dtype {depth_m.dtype}: expected float32 metres")
    if exclude_mask is not None:
        if not isinstance(exclude_mask, np.ndarray) or exclude_mask.shape != depth_m.shape:
            raise SourceError(f"exclude_mask shape {getattr(exclude_mask, 'shape', None)} does not "
                              f"match depth {depth_m.shape}")
        if exclude_mask.dtype != np.bool_:
            raise SourceError(f"exclude_mask dtype {exclude_mask.dtype}: expected bool")
    return np.ascontiguousarray(depth_m, dtype=np.float32)


def _rows_histogram(w: _Workspace, sc: _Scratch, t: _Tables, builder: "_TableBuilder | None", z: np.ndarray,
                    excl: np.ndarray | None, row0: int, row1: int, lo_cm: int, hi_cm: int) -> np.ndarray:
    """The (element, cm) histogram of rows row0..row1 (building their tables first if ``builder``)."""
    for r0, r1 in _blocks(row0, row1):
        n = r1 - r0
        if builder is not None:
            builder.block(sc, r0, r1, t)
        zb = z[r0:r1]
        # cv2 does the elementwise work (2-4x faster than numpy here).
        r_cm = cv2.multiply(zb, t.k100[r0:r1], dst=sc.fd[:n])          # horizontal range, cm
        # Ranges beyond max (and +inf) become max + 1 first: such a point is taken
        # (as free evidence) exactly when its ray is still in the band at max + 1, so
        # a ray that can prove free space turns into an obstacle, never into nothing,
        # when its depth shortens (monotone by construction). cv2.min (3x numpy's speed)
        # may turn NaN into max + 1 (SIMD min's operand order is the platform's), so NaN
        # pixels are dropped by their own mask, never by the clamp.
        cv2.min(r_cm, float(hi_cm + 1), dst=r_cm)
        take = cv2.inRange(r_cm, sc.r_floor[:n], t.r_band[r0:r1], dst=w.take[r0:r1])  # 0 < r <= limit
        cv2.bitwise_and(take, cv2.compare(zb, zb, cv2.CMP_EQ, dst=sc.u8[:n]), dst=take)  # not NaN
        too_close = cv2.compare(zb, -math.inf, cv2.CMP_EQ, dst=sc.u8[:n])  # -inf, at its bearing
        cv2.bitwise_or(take, too_close, dst=take)
        if excl is not None:
            cv2.bitwise_and(take, cv2.compare(excl[r0:r1], 0, cv2.CMP_EQ, dst=sc.u8[:n]), dst=take)
        # Whole cm, floored toward the vehicle; too close (-inf) -> min; beyond max
        # (and +inf) -> max + 1 = free. Keys are exact whole numbers in float32.
        cv2.max(r_cm, float(lo_cm), dst=r_cm)     # only taken pixels count: finite or -inf here
        np.floor(r_cm, out=r_cm)
        cv2.add(r_cm, t.base[r0:r1], dst=w.keys[r0:r1])
    # The keys are whole numbers, so bins [k, k + 1) count each key exactly (in float32, exact below
    # 2**24 pixels); calcHist reads only the taken pixels (np.bincount over intp keys took twice as long).
    n = _ROWS * t.nbins
    return cv2.calcHist([w.keys[row0:row1]], [0], w.take[row0:row1], [n], [0, n], hist=sc.histogram(n)).ravel()


def obstacle_distances_cm(depth_m: np.ndarray, intrinsics: Intrinsics, mount: Mount,
                          roll_rad: float, pitch_rad: float, layout: SectorLayout,
                          cfg: ObstacleConfig, exclude_mask: np.ndarray | None = None,
                          sigma_d_px: float | None = None) -> np.ndarray:
    """The 72 OBSTACLE_DISTANCE values for one camera's depth image.

    depth_m: float32 HxW, Z along the optical axis in metres (NaN invalid,
        -inf too close, +inf too far; 0 and negatives are invalid).
    intrinsics, mount: the camera; HxW must match the intrinsics.
    roll_rad, pitch_rad: vehicle attitude at capture time (MAVLink ATTITUDE).
    layout: from :func:`make_layout`; elements outside this camera's view are 65535.
    cfg: min/max distance (cm), height band (m), min_points.
    exclude_mask: optional bool HxW, True = drop the pixel (e.g. ground from fusion).
    sigma_d_px: the depth's disparity noise (px, stereo.disparity_sigma_px). None or 0: each
        element is the exact nearest point (clean depth); > 0: the nearest *supported surface*
        (:func:`supported_distances_cm`), so that a handful of mis-matched or noise-tail pixels is
        not the distance sent.
    Returns uint16[72]: values in [min, max] ∪ {max + 1, 65535}.
    Safe to call from several threads (calls are serialised: they share scratch arrays).

    Example::

        layout = make_layout("fov", [(intr, mount)])
        d = obstacle_distances_cm(depth_m, intr, mount, att.roll_rad, att.pitch_rad, layout, cfg)
    """
    z = _check_inputs(depth_m, intrinsics, exclude_mask)
    lo_cm, hi_cm = cfg.min_distance_cm, cfg.max_distance_cm
    nbins = _nbins(cfg)
    excl = np.ascontiguousarray(exclude_mask).view(np.uint8) if exclude_mask is not None else None
    key = _table_key(intrinsics, mount, roll_rad, pitch_rad, layout, cfg)
    with _LOCK:
        w = _workspace(z.shape)
        t = _CACHE.get(key)
        builder = None
        if t is None:
            t = w.new_tables(nbins)
            builder = _TableBuilder(intrinsics, mount, roll_rad, pitch_rad, layout, cfg, nbins)
        else:
            _CACHE.move_to_end(key)
        halves = _halves(*z.shape)
        if len(halves) == 2:
            (a0, a1), (b0, b1) = halves
            other = helper("geometry").submit(_rows_histogram, w, w.parts[1], t, builder, z, excl, b0, b1,
                                              lo_cm, hi_cm)
            try:
                counts = _rows_histogram(w, w.parts[0], t, builder, z, excl, a0, a1, lo_cm, hi_cm)
            finally:
                rest = other.result()      # waited for even if this half raised: the scratch is reused
            counts += rest
        else:
            counts = _rows_histogram(w, w.parts[0], t, builder, z, excl, 0, z.shape[0], lo_cm, hi_cm)
        if builder is not None:
            _keep(w, key, t)
        counts = counts.reshape(_ROWS, nbins)[1:COUNT + 1]      # the scratch's: read before the lock goes
        n_points = counts.sum(axis=1)
        if sigma_d_px:
            first = supported_distances_cm(counts, sigma_d_px, intrinsics, layout, lo_cm) - lo_cm
        else:
            first = np.argmax(counts > 0, axis=1)
    out = np.where(n_points >= cfg.min_points, first + lo_cm, UNKNOWN_CM)
    return out.astype(np.uint16)


# --- the nearest supported surface (issue 36) ---------------------------------------------
# An obstacle is sent when it covers, with half its pixels matched, at least a 3 cm x 30 cm patch
# (a thin pole over a third of the band) or the element's width by 30 cm. Smaller one-frame clusters
# -- mis-match streaks a few rows high on a periodic texture, the noise tail of a far wall -- are not.
SUPPORT_WIDTH_M = 0.03
SUPPORT_HEIGHT_M = 0.3
SUPPORT_FILL = 0.5
SUPPORT_MIN_PX = 10            # far away a 3 x 30 cm patch is a few pixels: never fewer than this
SUPPORT_WINDOW_SIGMA = 2.0     # a surface's pixels are counted within +-2 sigma_Z of its range
MODE_SIGMA = 4.0              # the surface's mode is looked for up to 4 sigma_Z past the nearest supported bin
TAIL_SIGMA = 2.5              # ... and what lies nearer than its 2.5 sigma must be its own tail; if not,
CAP_SIGMA = 2.0               # never farther than 2 sigma_Z past the nearest supported bin
SHIFT_WINDOW_SIGMA = 2.0      # ... found by mean-shift with a +-2 sigma_Z window
_MEAN_SHIFT_STEPS = 8
REPORT_QUANTILE = 0.1           # the near edge: 10 % of the surface's pixels within +-2 sigma_Z of its mode
DISPARITY_BIAS_PX = 0.1         # less a disparity-bias margin (pixel locking), never more than sigma_d itself


def range_sigma_cm(range_cm: np.ndarray, sigma_d_px: float, intrinsics: Intrinsics) -> np.ndarray:
    """One pixel's horizontal-range noise (cm) at ``range_cm``: ``sigma_Z = Z^2 sigma_d / (f B)``, with the
    range taken for Z (the range is Z times at least 1, so this is the larger of the two)."""
    r = np.asarray(range_cm, dtype=np.float64)
    return r * r * (float(sigma_d_px) / (100.0 * intrinsics.fx * intrinsics.baseline_m))


def support_px(range_cm: np.ndarray, intrinsics: Intrinsics, layout: SectorLayout) -> np.ndarray:
    """Pixels a surface at ``range_cm`` needs in one element to be sent (SUPPORT_* above)."""
    r_m = np.maximum(np.asarray(range_cm, dtype=np.float64), 1.0) / 100.0
    width_px = intrinsics.fx * np.minimum(SUPPORT_WIDTH_M / r_m, math.radians(layout.increment_deg))
    return np.maximum(SUPPORT_FILL * width_px * (intrinsics.fy * SUPPORT_HEIGHT_M / r_m), SUPPORT_MIN_PX)


def supported_distances_cm(counts: np.ndarray, sigma_d_px: float, intrinsics: Intrinsics,
                           layout: SectorLayout, lo_cm: int) -> np.ndarray:
    """Per element, the range of its nearest surface with support, from the (element, cm) histogram.

    counts: float [72, nbins]: pixels per whole cm from ``lo_cm`` (bin 0, also the too-close pixels) to
    max (bin nbins - 2), then the free evidence (last bin). A bin starts a surface when the pixels within
    +-2 sigma_Z of it (:func:`range_sigma_cm`) reach :func:`support_px`; from the nearest such bin a
    mean-shift (harmonic means, +-2 sigma_Z) finds the surface's mode, at most 4 sigma_Z farther (2 when
    the pixels nearer than the mode's 2.5 sigma_Z have a support of their own: a pole is not averaged
    into the wall behind it); the result is the 10 % quantile of the pixels within +-2 sigma_Z of the
    mode (its near edge), less one sigma of the mean and a min(0.1 px, sigma_d) disparity-bias margin.
    Elements with obstacle pixels but no supported surface get 65535 (observed something, cannot say
    what: never free); elements with none get max + 1 (free). Measured in docs/geometry.md: fewer
    phantoms and a nearer-to-true wall on the yard, but real low or sparse obstacles read farther in
    cluttered scenes -- the pipeline does not use it yet.
    """
    c = np.ascontiguousarray(counts, dtype=np.float32)
    n_el, nbins = c.shape
    nb = nbins - 1                                        # obstacle bins
    r = lo_cm + np.arange(nb, dtype=np.float64)
    half = np.floor(SUPPORT_WINDOW_SIGMA * range_sigma_cm(r, sigma_d_px, intrinsics)).astype(np.int64)
    lo_i = np.maximum(np.arange(nb) - half, 0)
    hi_i = np.minimum(np.arange(nb) + half + 1, nb)
    # Row-wise running sums (c0[:, i] = pixels in bins < i) from OpenCV's integral image, in float64
    # (exact counts): 4-6x numpy's cumsum along rows here. Means are harmonic (c1: sum of 1/range),
    # since the noise is in disparity.
    obst = c[:, :nb]
    c0 = np.diff(cv2.integral(obst, sdepth=cv2.CV_64F), axis=0)
    c1 = np.diff(cv2.integral(cv2.multiply(obst, (1.0 / r).astype(np.float32)[None, :].repeat(n_el, 0)),
                              sdepth=cv2.CV_64F), axis=0)
    supported = (np.take(c0, hi_i, axis=1) - np.take(c0, lo_i, axis=1)) >= support_px(r, intrinsics, layout)
    has = supported.any(axis=1)
    b = np.argmax(supported, axis=1)                      # nearest supported bin (0 where none)
    rows = np.arange(n_el)
    cap = np.minimum(b + np.floor(CAP_SIGMA / SUPPORT_WINDOW_SIGMA * half[b]).astype(np.int64), nb - 1)
    far = np.minimum(b + np.floor(MODE_SIGMA / SUPPORT_WINDOW_SIGMA * half[b]).astype(np.int64), nb - 1)
    # The surface's range: mean-shift from the nearest supported bin toward the mode of its pixels.
    sh = np.floor(SHIFT_WINDOW_SIGMA * range_sigma_cm(r, sigma_d_px, intrinsics)).astype(np.int64)
    s_lo, s_hi = np.maximum(np.arange(nb) - sh, 0), np.minimum(np.arange(nb) + sh + 1, nb)
    mode = b.copy()
    for _ in range(_MEAN_SHIFT_STEPS):        # mean-shift: robust to the count's one-pixel steps
        n = c0[rows, s_hi[mode]] - c0[rows, s_lo[mode]]
        inv = c1[rows, s_hi[mode]] - c1[rows, s_lo[mode]]
        mean = np.where(n > 0, n / np.where(n > 0, inv, 1.0), r[mode])
        mode = np.clip(np.floor(mean - lo_cm + 0.5).astype(np.int64), b, far)
    # The mode is the nearest surface's only if what lies nearer than its 2.5 sigma is its own tail
    # (fewer pixels than a surface needs); else something nearer has support of its own that the
    # noise merges into the mode: stay within 2 sigma of the nearest supported bin.
    tail_end = np.maximum(mode - np.floor(TAIL_SIGMA * range_sigma_cm(r[mode], sigma_d_px, intrinsics)).astype(np.int64), 0)
    nearer = c0[rows, np.maximum(tail_end, lo_i[b])] - c0[rows, lo_i[b]]
    own = nearer < support_px(r[b], intrinsics, layout)
    centre = np.where(own, mode, np.minimum(mode, cap))
    a, z = s_lo[centre], s_hi[centre]
    n = c0[rows, z] - c0[rows, a]
    inv = c1[rows, z] - c1[rows, a]
    mean = np.where(n > 0, n / np.where(n > 0, inv, 1.0), r[centre])
    # Reported: a low quantile of the surface's pixels within +-2 sigma_Z of its mode, not its mean: an
    # element sees a slanted wall over a span of ranges and needs its near edge, and in the dark the
    # matchers' disparities lock low, so the mean of a far wall lies beyond it (tuned on the yard and
    # corridor approaches: dangerous sectors must not rise; docs/geometry.md), less one sigma of the mean.
    target = c0[rows, a] + REPORT_QUANTILE * n
    q = np.argmax(c0[:, 1:] >= target[:, None], axis=1)
    q = np.where(n > 0, np.clip(q, a, np.maximum(z - 1, a)), centre)
    n = np.maximum(n, 1.0)
    mean = np.minimum(np.minimum(r[q], mean), np.where(own, far, cap) + lo_cm)
    near = mean - range_sigma_cm(mean, sigma_d_px, intrinsics) / np.sqrt(n)
    fb_cm = 100.0 * intrinsics.fx * intrinsics.baseline_m
    near = np.floor(fb_cm / (fb_cm / np.maximum(near, 1.0) + min(DISPARITY_BIAS_PX, float(sigma_d_px))))
    out = np.clip(near, lo_cm, lo_cm + nb - 1).astype(np.int64)
    obstacle_pixels = c0[:, nb] > 0
    out = np.where(has, out, np.where(obstacle_pixels, UNKNOWN_CM, lo_cm + nb))
    return out


_AHEAD_LOCK = threading.Lock()     # one build ahead at a time: they share the workspace's ``ahead`` scratch


def prepare_tables(intrinsics: Intrinsics, mount: Mount, roll_rad: float, pitch_rad: float,
                   layout: SectorLayout, cfg: ObstacleConfig) -> bool:
    """Build and cache the per-pixel tables a later :func:`obstacle_distances_cm` call with the same
    camera, attitude, layout and band will use; True if built, False if they were cached already.

    In flight the attitude is new on most frames, and the build is half the geometry's cost: done
    ahead, beside other work, it leaves the call only the per-frame histogram. The tables are the same
    bit for bit as those the call builds itself (the same rows in the same blocks), so calling this or
    not never changes a result. Safe to call from any thread.
    """
    key = _table_key(intrinsics, mount, roll_rad, pitch_rad, layout, cfg)
    shape = (intrinsics.height, intrinsics.width)
    nbins = _nbins(cfg)
    with _AHEAD_LOCK:
        with _LOCK:
            if key in _CACHE:
                return False
            w = _workspace(shape)
            t = w.new_tables(nbins)
            if w.ahead is None:
                w.ahead = _Scratch((min(_BLOCK_ROWS, shape[0]), shape[1]))
        _build(_TableBuilder(intrinsics, mount, roll_rad, pitch_rad, layout, cfg, nbins), w.ahead, t,
               _halves(*shape))
    with _LOCK:
        if key in _CACHE:                    # the call came first and built its own
            w.spare.append(t)
            return False
        _keep(w, key, t)
    return True


def _build(builder: _TableBuilder, scratch: _Scratch, t: _Tables, halves: list[tuple[int, int]]) -> None:
    """All of ``t``'s rows, on the blocks the call builds them on (``halves``: the call's split)."""
    for r0, r1 in halves:
        for b0, b1 in _blocks(r0, r1):
            builder.block(scratch, b0, b1, t)


# The table process (companion/geometry/proc.py): one per process, started with the pipeline
# (start_table_process) or by the first build ahead.
_PROC_LOCK = threading.Lock()
_PROC = None                # TableProcess, or None
_PROC_WANTED = True         # use_table_process(False): build ahead on the thread instead
_PROC_SLOTS = _CACHE_SIZE + 2   # shared slots (12 bytes a pixel each): a full cache of them, one in flight
AHEAD_WAIT_S = 0.5          # a build ahead not back by then is given up on (the call builds its own)


def use_table_process(enabled: bool) -> None:
    """Build tables ahead in a process of their own (the default) or on a thread of this one."""
    global _PROC, _PROC_WANTED
    with _PROC_LOCK:
        _PROC_WANTED = enabled
        proc, _PROC = _PROC, None
    if proc is not None:
        proc.close()


def start_table_process(shape: tuple[int, int]) -> None:
    """Start the table process for images of ``shape`` (height, width) now, so that it is ready by the
    first frame (its start-up, 0.3 s of a core, then does not land on the first frames). Does nothing
    on one core, when turned off, or when one runs already."""
    if _PARTS >= 2:
        _table_process(shape)


def _table_process(shape: tuple[int, int]):
    """The running table process for images of ``shape``, starting it if need be; None: build on the
    thread (turned off, one core, another image size, not ready yet, or it could not start or died)."""
    global _PROC, _PROC_WANTED
    with _PROC_LOCK:
        if not _PROC_WANTED:
            return None
        if _PROC is None:
            from .proc import TableProcess
            try:
                _PROC = TableProcess(shape, _PROC_SLOTS)
            except OSError as e:
                log.warning("geometry table process could not start (%s): tables are built on a thread", e)
                _PROC_WANTED = False
                return None
        proc = _PROC
    return proc if proc.shape == shape and proc.ready.is_set() and not proc.dead else None


def ahead_state() -> dict:
    """Where tables are built ahead now: {"where": "process" | "thread" | "none", "pid"} (the worker's
    pid when it is a process)."""
    if _PARTS < 2:
        return {"where": "none", "pid": None}
    with _PROC_LOCK:
        proc = _PROC
    if proc is None or proc.dead or not proc.ready.is_set():
        return {"where": "thread", "pid": None}
    return {"where": "process", "pid": proc.pid}


def _close_process() -> None:
    with _PROC_LOCK:
        proc = _PROC
    if proc is not None:
        proc.close()


def _forget_process_in_child() -> None:
    """A forked child shares the parent's worker pipes and slots: it must not use them (it starts its
    own worker), nor keep tables in slots the parent's worker will overwrite. Only this thread runs in
    the child, so the cache is edited without its lock."""
    global _PROC, _PROC_LOCK
    _PROC, _PROC_LOCK = None, threading.Lock()
    for key in [k for k, t in _CACHE.items() if t.slot is not None]:
        del _CACHE[key]


atexit.register(_close_process)
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_process_in_child)


def _install(proc, key: tuple, shape: tuple[int, int], nbins: int, done: Future, outer: Future) -> None:
    """The table process's reply: cache the slot's tables (or give the slot back), then tell the waiter."""
    installed = False
    try:
        ok, slot, err = done.result()
        with _LOCK:
            if ok and key not in _CACHE:
                base, k100, r_band = proc.tables[slot]
                _keep(_workspace(shape), key, _Tables(base, k100, r_band, nbins, slot=(proc, slot)))
                installed = True
            elif slot is not None:
                proc.release(slot)
        if not ok:
            log.debug("geometry table process: %s", err)
    except Exception:  # noqa: BLE001 - never leave the waiter hanging; the call builds its own tables
        log.exception("geometry table process reply")
    finally:
        outer.set_result(installed)


def _prepare_quietly(*args) -> bool:
    try:
        return prepare_tables(*args)
    except Exception:  # noqa: BLE001 - only ahead of time: obstacle_distances_cm reports bad inputs itself
        return False


def prepare_tables_async(intrinsics: Intrinsics, mount: Mount, roll_rad: float, pitch_rad: float,
                         layout: SectorLayout, cfg: ObstacleConfig) -> "Future[bool] | None":
    """:func:`prepare_tables` beside the caller's other work (the pipeline's enhancer and fusion): in the
    table process (companion/geometry/proc.py) once it runs, else on the geometry's table thread. Wait
    on the future before the call; True once the tables are cached. None on one core, where there is
    nothing to run it beside. Never raises: a failed build is simply not cached."""
    if _PARTS < 2:
        return None
    shape = (intrinsics.height, intrinsics.width)
    proc = _table_process(shape)
    if proc is not None:
        key = _table_key(intrinsics, mount, roll_rad, pitch_rad, layout, cfg)
        with _LOCK:
            cached = key in _CACHE
        if cached:
            outer: Future = Future()
            outer.set_result(False)
            return outer
        done = proc.submit((intrinsics, mount, float(roll_rad), float(pitch_rad), layout, cfg, _halves(*shape)))
        if done is not None:
            outer = Future()
            done.add_done_callback(lambda d: _install(proc, key, shape, _nbins(cfg), d, outer))
            return outer
    return helper("geometry-tables").submit(_prepare_quietly, intrinsics, mount, roll_rad, pitch_rad, layout, cfg)


def merge_distances(arrays: list[np.ndarray], cfg: ObstacleConfig) -> np.ndarray:
    """One message from several cameras' uint16[72] arrays in the same layout.

    Per element: the nearest obstacle any camera sees; else free if any camera
    observed it free; else 65535. With the contract's values (obstacle <= max
    < max + 1 < 65535) that is exactly the element-wise minimum.
    """
    if not arrays:
        return np.full(COUNT, UNKNOWN_CM, dtype=np.uint16)
    stack = np.stack([np.asarray(a) for a in arrays])
    if stack.shape[1:] != (COUNT,):
        raise ValueError(f"merge_distances: arrays must be [{COUNT}], got {stack.shape[1:]}")
    ok = (((stack >= cfg.min_distance_cm) & (stack <= cfg.max_distance_cm + 1))
          | (stack == UNKNOWN_CM))
    if not ok.all():
        bad = stack[~ok][0]
        raise ValueError(f"merge_distances: value {int(bad)} is not a contract value "
                         f"([{cfg.min_distance_cm}, {cfg.max_distance_cm}], max + 1 or 65535)")
    return stack.min(axis=0).astype(np.uint16)


def guard_distances(enhanced_cm: np.ndarray, camera_cm: np.ndarray) -> np.ndarray:
    """What an enhancer's distances may tell the autopilot, given the camera's own (uint16[72] each,
    the same frame, layout and correction): an element the camera's depth does not observe stays
    unobserved, and an observed one may only come nearer. An enhancer fills and smooths where it has no
    measurement; a filled surface can make a sector look observed, or farther than the obstacle the
    camera missed, which is the error that flies a vehicle into a wall (on PX4 an unobserved sector
    blocks motion; an observed one allows it up to its distance). Nearer readings pass: an obstacle the
    enhancer found in a sector the camera sees. With the contract's values that is the element-wise
    minimum, except where the camera's element is 65535."""
    enhanced, camera = np.asarray(enhanced_cm), np.asarray(camera_cm)
    if enhanced.shape != (COUNT,) or camera.shape != (COUNT,):
        raise ValueError(f"guard_distances: arrays must be [{COUNT}], got {enhanced.shape} and {camera.shape}")
    return np.where(camera == UNKNOWN_CM, UNKNOWN_CM, np.minimum(enhanced, camera)).astype(np.uint16)


# --- the method we do NOT use ------------------------------------------------------------
def band_loop_layout(intrinsics: Intrinsics, mount: Mount = Mount()) -> SectorLayout:
    """The layout the common companion script sends: ``angle_offset`` at the LEFT EDGE.

    ``angle_offset = yaw - hfov/2`` and ``increment_f = hfov/72`` (the known
    half-element error). For benchmarks only.
    """
    hfov = intrinsics.hfov_deg
    return SectorLayout("fov", hfov / COUNT, mount.yaw_deg - hfov / 2.0)


def band_loop_distances_cm(depth_m: np.ndarray, intrinsics: Intrinsics, pitch_rad: float,
                           cfg: ObstacleConfig, rows: int = 10,
                           line_height_ratio: float = 0.5) -> np.ndarray:
    """The common companion-script shortcut — the method this project does NOT use.

    A faithful reimplementation of the widely copied ``distances_from_depth_image``
    loop (e.g. ArduPilot's d4xx_to_mavlink.py) for issue 7's benchmark:
    element i reads ONE pixel column ``int(i * W / 72)`` (a linear pixel-to-angle
    map), takes the minimum raw depth Z (optical-axis depth, not horizontal
    range) over a ``rows``-tall band around one image row, shifted by
    ``sin(pitch/2) / sin(vfov/2) * H`` for pitch, in a Python loop; values
    strictly inside (min, max) become cm, everything else 65535 — so free
    space is reported as unknown, which blocks PX4. Pair with
    :func:`band_loop_layout` for the angles it claims.

    Its faults: 71/72 of the columns are never looked at; a pitched vehicle sees
    the floor once the band moves onto it; a low obstacle under the band is
    missed; NaN poisons a whole element (np.min of NaN is NaN, which then fails
    the range test and reads as unknown).
    Returns uint16[72].
    """
    h, w = depth_m.shape
    out = np.full(COUNT, UNKNOWN_CM, dtype=np.uint16)
    centre = h * line_height_ratio
    centre += math.sin(pitch_rad / 2.0) / math.sin(math.radians(intrinsics.vfov_deg) / 2.0) * h
    centre = max(0.0, min(centre, float(h)))
    upper = min(float(h), max(1.0, centre + rows / 2.0))
    lower = min(float(h - 1), max(0.0, centre - rows / 2.0))
    min_m, max_m = cfg.min_distance_cm / 100.0, cfg.max_distance_cm / 100.0
    step = w / COUNT
    for i in range(COUNT):
        column = depth_m[int(lower):int(upper), int(i * step)]
        if column.size == 0:
            continue
        dist_m = float(np.min(column))
        if min_m < dist_m < max_m:
            out[i] = int(dist_m * 100)
    return out
