"""One camera's depth image becomes the 72 distances: the per-frame histogram over the cached tables,
and the nearest supported surface (issue 36) for noisy depth."""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..config import ObstacleConfig
from ..errors import SourceError
from ..frame import Intrinsics, Mount
from ..workers import helper
from .cache import CACHE, LOCK, Workspace, keep, table_key, workspace
from .sectors import COUNT, UNKNOWN_CM, SectorLayout
from .tables import Scratch, TableBuilder, Tables, bins_per_element, row_blocks, row_halves

_ROWS = COUNT + 2          # row 0: left of the layout, rows 1..72: elements, row 73: right of it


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


def _rows_histogram(w: Workspace, sc: Scratch, t: Tables, builder: "TableBuilder | None", z: np.ndarray,
                    excl: np.ndarray | None, row0: int, row1: int, lo_cm: int, hi_cm: int) -> np.ndarray:
    """The (element, cm) histogram of rows row0..row1 (building their tables first if ``builder``)."""
    for r0, r1 in row_blocks(row0, row1):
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
    nbins = bins_per_element(cfg)
    excl = np.ascontiguousarray(exclude_mask).view(np.uint8) if exclude_mask is not None else None
    key = table_key(intrinsics, mount, roll_rad, pitch_rad, layout, cfg)
    with LOCK:
        w = workspace(z.shape)
        t = CACHE.get(key)
        builder = None
        if t is None:
            t = w.new_tables(nbins)
            builder = TableBuilder(intrinsics, mount, roll_rad, pitch_rad, layout, cfg, nbins)
        else:
            CACHE.move_to_end(key)
        halves = row_halves(*z.shape)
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
            keep(w, key, t)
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
