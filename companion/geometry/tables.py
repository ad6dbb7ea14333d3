"""The per-pixel tables of one (camera, mount, attitude, layout, band), built block by block.

The same code builds them in the call (companion/geometry/distances.py), ahead on a thread
(companion/geometry/ahead.py) and in the table process (companion/geometry/proc.py), always on the rows
and blocks of :func:`row_halves` and :func:`row_blocks`: that is what keeps the three bit-identical.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import ObstacleConfig
from ..frame import Intrinsics, Mount, body_from_mount, level_from_body, rot_z
from .sectors import COUNT, SectorLayout


@dataclass(frozen=True)
class Tables:
    base: np.ndarray       # float32 HxW: (row + 1) * nbins - min_cm; rows 0 and 73 lie outside
    k100: np.ndarray       # float32 HxW: horizontal cm per metre of Z
    r_band: np.ndarray     # float32 HxW: largest range (cm) at which the ray is still in the band
    nbins: int             # bins per row: min..max cm, then max + 1 (free)
    slot: tuple | None = None   # (TableProcess, slot) when the arrays are a table process's shared slot


BLOCK_ROWS = 90           # rows per block: a block's temporaries fit a 2 MB L2 cache


class Scratch:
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


# Two threads, each on half the rows: OpenCV releases the GIL (a 640x360 frame: 2.4 ->
# 2.0 ms on the 2-core AMD host, whose cores slow each other down; more on dedicated cores). Small
# images stay on one.
PARTS = 2 if (os.cpu_count() or 1) >= 2 else 1
PARALLEL_MIN_PX = 65536


def row_halves(h: int, w: int) -> list[tuple[int, int]]:
    """The row ranges the threads take (see PARTS)."""
    return [(0, h // 2), (h // 2, h)] if PARTS > 1 and h * w >= PARALLEL_MIN_PX else [(0, h)]


def row_blocks(row0: int, row1: int):
    """The (r0, r1) row blocks of rows row0..row1: tables built ahead and in the call are built on the
    same blocks, which is what keeps them bit-identical."""
    for r0 in range(row0, row1, BLOCK_ROWS):
        yield r0, min(r0 + BLOCK_ROWS, row1)


def bins_per_element(cfg: ObstacleConfig) -> int:
    """Histogram bins per element: min..max cm, then max + 1 (free)."""
    return cfg.max_distance_cm - cfg.min_distance_cm + 2


def build_tables(builder: TableBuilder, scratch: Scratch, t: Tables, halves: list[tuple[int, int]]) -> None:
    """All of ``t``'s rows, on the blocks the call builds them on (``halves``: the call's split)."""
    for r0, r1 in halves:
        for b0, b1 in row_blocks(r0, r1):
            builder.block(scratch, b0, b1, t)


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


def phase_is_accurate() -> bool:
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


class TableBuilder:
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
        self.fast_bearing = phase_is_accurate()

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

    def _elements_phase(self, w: Scratch, n: int, xn: np.ndarray, yn: np.ndarray, k100: np.ndarray) -> np.ndarray:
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

    def _elements_polynomial(self, w: Scratch, n: int, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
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

    def block(self, w: Scratch, r0: int, r1: int, t: Tables) -> None:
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
