"""Laser-corrected depth scale: the camera's depth is fixed against the LIDAR-Lite.

A pure core (time is passed in). Stereo depth from a ZED is often off by a near-constant factor (the
study measured 19.8 %); a laser rangefinder is a physical reference on board. The camera model here is

    Z_measured = scale * Z_true + offset_m        (per pixel, Z along the optical axis)

and the corrected depth is ``(Z_measured - offset_m) / scale``.

Downward laser (``rangefinder.orientation = 'down'``, the study's mounting). The laser range, the
vehicle attitude and the laser's position give a level ground plane through the laser's spot;
through the camera mount this becomes a plane ``n . X = d`` in the camera frame, so each pixel whose
ray points at the ground has a predicted depth ``Z_pred = d / (n . ray)``. Pixels that really see
the ground have ``Z_measured ~ scale * Z_pred + offset``; obstacles on the floor and walls are always
*closer* than the ground behind them, holes are NaN. The estimator finds the dominant mode of
``Z_measured / Z_pred`` (a histogram in log space), then fits the scale by iteratively reweighted
least squares with Tukey weights around it, on the pixels within the same ratio window around that
mode: the fit is then the same whatever scale error it corrects.

Slopes and attitude errors: a pure scale error leaves the *normal* of the camera's measured ground
unchanged, so the normal is re-fitted from the inlier pixels (in inverse depth, where a plane is
linear and stereo noise is homoscedastic) and the plane made to pass through the laser's spot
again; the scale is refitted against it, repeated until the normal settles. A turn under
``MIN_TILT_UPDATE_DEG`` from level is not taken (a few cm of depth offset mimics half a degree).
Finally scale and offset are fitted together (the offset only when the ground spans enough depth,
bounded by ``MAX_OFFSET_M``). The final plane gives ``ground_mask``: pixels whose corrected depth
lies on it, for the obstacle stage to ignore.

Forward laser (``'forward'``). The beam's hit point, from the laser's position and its range, projects
to one pixel through the camera mount; the median camera depth in a small window there over the
beam's true Z is a direct scale ratio (no offset).

Raw estimates are combined by a Kalman filter on (scale, offset) jointly, in information form. Each
fit contributes its information matrix (from the Tukey weights and the Z^2 noise model), which is
singular along scale-versus-offset when the ground spans little depth: such a frame then moves only
the depth predicted where the ground is, and the offset stays where the prior (scale 1 +- 0.35,
offset 0 +- 0.1 m) and earlier frames put it -- two scalar filters let scale and offset run off
together there. A fit's pixels are not independent and one frame's errors are correlated over the
whole ground, so its information is divided by an inflation learned from the frames' own scatter
(the innovation at the ground's weighted centre), and no frame counts for more than knowing the depth
there to FRAME_FLOOR (1 %). The first fit is combined with the prior at a quarter of its weight (fast
acquisition, low trust); a random-walk process noise is sized so that at nominal noise the filter is
a first-order lag of ``fusion.smoothing_s``. The confidence comes from the scale's variance. A fit
that jumps away from a confident estimate at the ground's centre by more than ``GATE`` (or four
standard deviations, whichever is larger) is refused as a disagreement.

Health states (``FusionResult.state``; ``reason`` says why in words):
- ``fused``    the laser is fresh and valid and the scale was (re)estimated on this frame;
- ``holding``  the laser is missing, stale, out of range, or the ground is not in view (or what the
               laser's plane calls ground behaves like a wall's base, close to a wall; or under
               MIN_GROUND_MEASURED of it has depth, in the dark): the last good
               estimate is applied while it is younger than ``fusion.hold_s``, confidence decaying;
- ``disagree`` the laser and the camera disagree wildly (scale beyond ``fusion.max_scale_error`` or a
               jump past the gate): the held estimate is used while young, else nothing;
- ``unfused``  no usable estimate (never had one, hold expired, fusion disabled), or the ground
               scatters from frame to frame by more than MAX_FRAME_SCATTER (in the dark it is
               mismatches, and reads short): depth passes through unchanged with scale 1.

While the estimate has not yet been confident (CONFIDENT over CONFIRM_FITS fits) it is applied only
where it brings depth nearer, min(measured, corrected), and the reason starts "acquiring".

Coordinates follow companion/frame.py: camera x right, y down, z forward; body FRD; mount yaw, pitch,
roll applied in that order; vehicle attitude aerospace roll/pitch (yaw is irrelevant to a level plane).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import CameraConfig, FusionConfig, RangefinderConfig
from ..frame import Attitude, DepthFrame, Intrinsics, Mount, RangeSample, body_from_camera, level_from_body

STATES = ("fused", "holding", "disagree", "unfused")

GATE = 0.08                 # relative jump from a confident filtered scale refused as a disagreement
CONFIDENT = 0.5             # the gate only applies once the filter is this confident, and a correction
                            # toward farther depth only once it has been, over CONFIRM_FITS fits
CONFIRM_FITS = 5            # 0.3 lux by the yard's wall: two wall-base fits made a "confident" 0.88,
                            # held for 2 s; in good light confidence takes 5 fits anyway
SIGMA_SCALE = 0.02          # nominal 1-sigma of one frame's scale estimate: sizes the process noise
SIGMA_OFFSET_M = 0.03       # ... and of its offset
SPREAD_TIME_S = 1.0         # time constant of the frame-to-frame scatter estimate
INFLATION_0 = 25.0          # a fit's pixels are not independent (matching windows overlap): its
                            # information is divided by this until the frames' own scatter is known
FRAME_FLOOR = 0.01          # one frame's depth at the ground's centre is never known better than 1 %:
                            # its errors are correlated over the whole ground (low light: +-1 % a frame)
PRIOR_SIGMA_SCALE = 0.35    # the prior the first estimate is combined with: scale 1 +- this ...
PRIOR_SIGMA_OFFSET_M = 0.1  # ... offset 0 +- this (a ground spanning little depth cannot tell them apart)
CONF_SIGMA = 0.04           # confidence = 1 - sigma(scale) / CONF_SIGMA (clipped)
MAX_OFFSET_M = 0.3          # |offset| bound; a larger constant error is not a "small offset"
FIT_SAMPLES = 4000          # measured pixels the robust fit subsamples to (plenty for 3 parameters)
MIN_GROUND_PX = 40          # fewer ground inliers than this: no estimate on this frame
OFFSET_MIN_SPREAD = 0.35    # fit an offset only when the inliers' Z_pred span (p90-p10)/median >= this
FORWARD_WINDOW_PX = 3       # half size of the window around the forward beam's pixel
NEAR_FIELD_MIN_M = 6.0      # ground pixels are used out to max(this, NEAR_FIELD_FACTOR x the nearest)
NEAR_FIELD_FACTOR = 3.0
MAX_GROUND_TILT_DEG = 12.0  # a fitted ground tilted more than this from level is not believed
MIN_TILT_UPDATE_DEG = 0.75  # smaller turns of the ground normal are not applied: a 5 cm depth offset
                            # mimics a 0.4-0.55 degree tilt (measured), slopes of 1 degree are exact
MIN_TILT_INLIERS_FRAC = 0.2 # ... and only with at least this fraction of FIT_SAMPLES as ground inliers
FLATNESS_SPAN_PX = 12       # ground-vs-wall test: log-depth change over +-this many image rows
REFINE_TILT_DEG = 0.1       # once on a slope, the normal is refined while it still turns by this
MAX_FRAME_SCATTER = 0.05   # frames' ground depth scattering more than this (RMS, relative, over
                            # SPREAD_TIME_S) is no calibration: measured 1.1-1.4 % at 3-300 lux, 10-20 %
                            # at 1 lux and below, where the ground read 8-10 % short and the correction
                            # would have put every obstacle that much farther
WALL_SLOPE = -0.25          # the fit's inliers' ln(measured / predicted) against ln(predicted) is 0 on
                            # ground and -1 on a wall (its depth does not grow with the prediction):
                            # a slope this steep, and significant, says the "ground" is a wall's base
MIN_GROUND_MEASURED = 0.01  # share of the near field's ground pixels with depth needed for a fit; over
                            # the yard flight (lowest / median): 3 lux 1.7 / 2.4 % (dark grass), 1 lux
                            # 0.2 / 0.4 %, 0.3 lux 0.0 / 0.2 %, mismatches that read 8-10 % short
RANGE_HISTORY = 16          # laser samples kept to interpolate to the frame's capture time


LEVEL_DOWN = np.array([0.0, 0.0, 1.0])       # the level ground's down-normal (levelled frame)
LEVEL_DOWN.setflags(write=False)


def ground_plane_camera(range_m: float, roll_rad: float, pitch_rad: float, laser_pos_b: np.ndarray,
                        mount: Mount, n_level: np.ndarray = LEVEL_DOWN) -> tuple[np.ndarray, float]:
    """Level ground seen by a downward laser, as ``(n_cam, d_m)`` with ``n_cam . X_cam = d_m``.

    ``n_cam`` is the unit down-normal in the camera frame, ``d_m`` the camera's height above the
    ground along it (positive when the camera is above the ground). ``n_level``: the ground's normal
    in the yaw-free levelled frame when it is not level (a slope found by an earlier fit); the plane
    still passes through the laser's spot.
    """
    n_b = level_from_body(roll_rad, pitch_rad).T @ n_level
    hit_b = laser_pos_b + range_m * np.array([0.0, 0.0, 1.0])
    cam_b = np.array([mount.x_m, mount.y_m, mount.z_m])
    r_bc = body_from_camera(mount)
    return r_bc.T @ n_b, float(n_b @ hit_b - n_b @ cam_b)


def predicted_ground_depth(n_cam: np.ndarray, d_m: float, xn: np.ndarray, yn: np.ndarray,
                           out: np.ndarray | None = None) -> np.ndarray:
    """Z of the plane ``n . X = d`` along normalised rays ``(xn, yn, 1)``; NaN where a ray misses it.
    ``out``: an optional float32 array of the result's shape to write into (the per-frame full image)."""
    denom = np.add(n_cam[0] * xn, n_cam[1] * yn)          # float64, as (n0 x + n1 y) + n2 always was
    denom += n_cam[2]
    z = np.empty(denom.shape, np.float32) if out is None else out
    np.copyto(z, denom, casting="same_kind")
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(np.float32(d_m), z, out=z)
    np.copyto(z, np.float32(np.nan), where=denom <= 1e-6)  # NaN denominators gave NaN already
    return z


def _confidence(var_scale: float) -> float:
    return float(min(1.0, max(0.0, 1.0 - math.sqrt(max(var_scale, 0.0)) / CONF_SIGMA)))


def _frame_divisor(raw: "_Raw", inflation: float) -> float:
    """What a fit's information is divided by: the learned inflation, or more where that would make the
    frame's depth at the ground's centre better known than FRAME_FLOOR."""
    return max(inflation, (FRAME_FLOOR * raw.ref_pred_m) ** 2 / max(raw.ref_var_m2, 1e-12))


def laser_hit_camera(range_m: float, laser_pos_b: np.ndarray, mount: Mount) -> np.ndarray:
    """Where a downward beam of ``range_m`` ends, in the camera frame (metres)."""
    hit_b = laser_pos_b + range_m * np.array([0.0, 0.0, 1.0])
    return body_from_camera(mount).T @ (hit_b - np.array([mount.x_m, mount.y_m, mount.z_m]))


def _too_flat_for_ground(zm: np.ndarray, zp: np.ndarray, k: int = 2, decide: np.ndarray | None = None) -> np.ndarray:
    """Pixels (of a 2-D strided grid) whose measured depth changes down the image far less than the
    ground's would: walls and the fronts of obstacles standing on the ground. Ground depth falls
    quickly row by row; a vertical surface's hardly does. The test compares d(ln Z)/d(row), which a
    scale error leaves unchanged, so it works before the scale is known. Without it the base of a wall
    inside the ground window pulled the scale toward the wall's (12 % off at 6 m from a wall, 3 lux).

    ``decide``: the cells whose verdict will be read (bool, the grid's shape); the others may come out
    False where they would not. The fit reads only measured cells, and in the dark bridging the gaps
    of the unmeasured ones was most of this test's cost."""
    flat = np.zeros(zm.shape, dtype=bool)
    if zm.shape[0] <= 2 * k:
        return flat
    lm, lp = _log_or_nan(zm), _log_or_nan(zp)
    g_m = lm[2 * k:] - lm[:-2 * k]
    g_p = lp[2 * k:] - lp[:-2 * k]
    # A 3-column median steadies the noisy low-light measurement.
    padded = np.concatenate([g_m[:, :1], g_m, g_m[:, -1:]], axis=1)     # np.pad's "edge", without its overhead
    g_m = _nanmedian3(padded[:, :-2], padded[:, 1:-1], padded[:, 2:])
    # Where a hole at r - k or r + k left no difference, the medians of the 3x3 neighbourhoods there
    # bridge it. Untested counted as ground: at 3 lux, 3 m from the yard's wall, the bricks' dark mortar
    # rows left every fourth row of the wall untested, and half the "ground" fitted was wall (raw scale
    # 0.86-0.94 with the scale right). Only the gaps: the 3x3 medians everywhere flagged true ground
    # selectively and moved the 3-lux fits by 1-3 % (measured on the 52 fusion flights).
    gap = ~np.isfinite(g_m)
    if decide is not None:                        # gap i is row i + k's; rows k and -k-1 also decide the edges
        wanted = decide[k:-k].copy()
        wanted[0] |= decide[:k].any(axis=0)
        wanted[-1] |= decide[-k:].any(axis=0)
        gap &= wanted
    if gap.any():
        need = np.zeros(lm.shape, dtype=bool)     # the rows r - k and r + k of each gap
        need[:-2 * k] |= gap
        need[2 * k:] |= gap
        lm_s = _nanmedian3x3(lm, need)
        g_m = np.where(gap, lm_s[2 * k:] - lm_s[:-2 * k], g_m)
    with np.errstate(invalid="ignore", divide="ignore"):
        flat[k:-k] = np.isfinite(g_m) & np.isfinite(g_p) & (np.abs(g_p) > 0.02) & (g_m / g_p < 0.5)
    # The first and last k rows have no centred window: they take the verdict of the nearest full one.
    # Left untested they counted as ground, and a wall ahead whose base fills the bottom rows (a low
    # image, or a wall close ahead) was fitted as ground read short: the correction then put it farther.
    flat[:k] = flat[k]
    flat[-k:] = flat[-k - 1]
    return flat


def _log_or_nan(z: np.ndarray) -> np.ndarray:
    """ln z where z is finite and positive, else NaN; the logarithm only where it is needed (in the
    dark most of the image has no depth, and np.log of NaN is not free)."""
    out = np.full(z.shape, np.nan, dtype=z.dtype)
    ok = np.isfinite(z) & (z > 0)
    out[ok] = np.log(z[ok])
    return out


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D array, bit for bit (NaN if any is NaN), from one partial sort: np.median's
    overhead was a third of the IRLS loops' time."""
    n = x.size
    if n == 0 or np.isnan(x).any():
        return float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


def _relative_spread(x: np.ndarray) -> float:
    """(p90 - p10) / max(median, 1e-6) of a 1-D array without NaN: np.percentile's linear
    interpolation and np.median's middle from one partial sort (np.percentile's overhead alone was a
    twentieth of a ground fit); the same to rounding."""
    n = x.size
    idx = [(q * (n - 1), math.floor(q * (n - 1))) for q in (0.1, 0.9)]
    kth = {k for _, lo in idx for k in (lo, min(lo + 1, n - 1))} | {n // 2, max(n // 2 - (n % 2 == 0), 0)}
    part = np.partition(x, sorted(kth))
    p10, p90 = (part[lo] + (part[min(lo + 1, n - 1)] - part[lo]) * (v - lo) for v, lo in idx)
    med = part[n // 2] if n % 2 else 0.5 * (part[n // 2 - 1] + part[n // 2])
    return float((p90 - p10) / max(float(med), 1e-6))


def _nanmedian3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """np.nanmedian of three arrays element by element (NaN where all three are): the median of
    three, or the mean of the two or the one that are not NaN. np.nanmedian takes 20x as long."""
    na, nb, nc = np.isnan(a), np.isnan(b), np.isnan(c)
    nan_count = na.view(np.uint8) + nb.view(np.uint8) + nc.view(np.uint8)
    some = nan_count < 3
    if np.count_nonzero(some) < some.size // 2:       # mostly empty (the dark): only where there is a value
        out = np.full(a.shape, np.nan, dtype=np.result_type(a, b, c))
        out[some] = _nanmedian3(a[some], b[some], c[some])
        return out
    with np.errstate(invalid="ignore"):                    # inf - inf: NaN, as np.nanmedian gives
        med = np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))
        total = np.where(na, 0.0, a) + np.where(nb, 0.0, b) + np.where(nc, 0.0, c)   # the NaNs as 0
    total[nan_count == 1] *= 0.5
    total[nan_count == 3] = np.nan
    return np.where(nan_count == 0, med, total)


def _nanmedian3x3(a: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Median of the finite values in each pixel's 3x3 neighbourhood of ``a`` (finite or NaN; NaN where
    there are none), computed only where ``where`` is True (NaN elsewhere). A sort of the nine
    neighbours: np.nanmedian costs four times as much here."""
    h, w = a.shape
    p = np.full((h + 2, w + 2), np.nan, dtype=a.dtype)
    p[1:-1, 1:-1] = a
    p = p.ravel()
    # A neighbourhood without a finite value is NaN by definition: in the dark that is most of them.
    some = cv2.dilate(np.isfinite(a).view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    idx = np.flatnonzero(some & where if where is not None else some)
    centre = (idx // w + 1) * (w + 2) + idx % w + 1          # the pixel in the padded image
    offsets = np.array([i * (w + 2) + j for i in (-1, 0, 1) for j in (-1, 0, 1)])
    nb = p[offsets[:, None] + centre[None, :]]              # 9 x N: the neighbours, one row each
    missing = np.isnan(nb)
    n = 9 - np.count_nonzero(missing, axis=0)
    nb[missing] = np.inf                                    # sorted last; only the first n are read
    st = _sort9(nb)
    lo = np.take_along_axis(st, np.maximum((n - 1) // 2, 0)[None, :], 0)[0]
    hi = np.take_along_axis(st, (n // 2)[None, :], 0)[0]
    out = np.full(h * w, np.nan, dtype=a.dtype)
    out[idx] = np.where(n > 0, 0.5 * (lo + hi), np.nan)
    return out.reshape(h, w)


# An optimal 9-input sorting network (25 comparators); tests/test_fusion.py checks it sorts every 0-1
# input, so it sorts every input. np.sort along a 9-wide axis spent 100 ns a row on overheads.
_SORT9 = ((0, 3), (1, 7), (2, 5), (4, 8), (0, 7), (2, 4), (3, 8), (5, 6), (0, 2), (1, 3), (4, 5), (7, 8),
          (1, 4), (3, 6), (5, 7), (0, 1), (2, 4), (3, 5), (6, 8), (2, 3), (4, 5), (6, 7), (1, 2), (3, 4), (5, 6))


def _sort9(v: np.ndarray) -> np.ndarray:
    """Each column of a 9 x N array sorted (no NaN: min and max would spread it), as a new array."""
    rows = list(v)
    for i, j in _SORT9:
        low = np.minimum(rows[i], rows[j])
        rows[j] = np.maximum(rows[i], rows[j])
        rows[i] = low
    return np.stack(rows)


def near_field_m(nearest_m: float) -> float:
    """How far out ground pixels are used, given the nearest ground (far ground is noisy, sigma ~ Z^2,
    and mixes with the bases of walls)."""
    return max(NEAR_FIELD_MIN_M, NEAR_FIELD_FACTOR * nearest_m)


def _near_ground_measured(zm: np.ndarray, zp: np.ndarray, min_depth_m: float, max_depth_m: float) -> float:
    """Share of the pixels the ground plane predicts within the fit's near field that have a measured
    depth (walls already taken out of ``zm``); 0 when the plane predicts no ground in range."""
    pred = np.isfinite(zp) & (zp > min_depth_m) & (zp < max_depth_m)
    if not pred.any():
        return 0.0
    near = pred & (zp <= near_field_m(float(np.min(zp[pred]))))
    return float(np.count_nonzero(near & np.isfinite(zm))) / float(np.count_nonzero(near))


def _wall_like(zm: np.ndarray, zp: np.ndarray, wts: np.ndarray) -> bool:
    """True when the fit's inliers behave like a wall, not ground: ln(zm / zp) falls with ln(zp) by a
    slope steeper than WALL_SLOPE, by more than four standard errors. A scale or a few centimetres
    of offset leave the slope near 0 (measured on the fusion flights: -0.11 at worst, 3 lux)."""
    m = wts > 0
    if np.count_nonzero(m) < MIN_GROUND_PX:
        return False
    w = wts[m] / wts[m].max()
    x, y = np.log(zp[m]), np.log(zm[m] / zp[m])
    sw = w.sum()
    xm, ym = float(w @ x) / sw, float(w @ y) / sw
    sxx = float(w @ (x - xm) ** 2)
    if sxx <= 0.0:
        return False
    b = float(w @ ((x - xm) * (y - ym))) / sxx
    resid2 = float(w @ (y - ym - b * (x - xm)) ** 2) / sw
    n_eff = sw * sw / float(w @ w)
    se = math.sqrt(resid2 / max(n_eff * sxx / sw, 1e-12))
    return b < WALL_SLOPE and b < -4.0 * se


def _weighted_normal(cols: list, w: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The weighted least-squares normal equations ``(A^T W A, A^T W y)`` of the columns ``cols``
    (None = a column of ones) from dot products: ``aw.T @ a`` on an n x 3 array took twice as long."""
    wc = [w if c is None else w * c for c in cols]
    k = len(cols)
    m, rhs = np.empty((k, k)), np.empty(k)
    for i in range(k):
        for j in range(i, k):
            m[i, j] = m[j, i] = float(wc[i].sum()) if cols[j] is None else float(wc[i] @ cols[j])
        rhs[i] = float(wc[i] @ y)
    return m, rhs


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with ``a @ x = b`` for the fits' 2x2 and 3x3 weighted normal equations (``a`` symmetric
    positive semi-definite), by Cramer's rule in Python floats: the same x as np.linalg.lstsq to
    rounding at a tenth of its cost (numpy's per-call overhead was a tenth of a ground fit). Where ``a``
    is close to singular (det / prod(diag) < 1e-9: ground points on nearly one line) the explicit
    inverse and lstsq's truncated SVD part ways, so lstsq answers there."""
    m, v = a.tolist(), b.tolist()
    if len(m) == 2:
        (p, q), (_, r) = m
        det, diag = p * r - q * q, p * r
        if diag > 0.0 and abs(det) > 1e-9 * diag:
            return np.array([(r * v[0] - q * v[1]) / det, (p * v[1] - q * v[0]) / det])
    elif len(m) == 3:
        (a0, a1, a2), (_, b1, b2), (_, _, c2) = m          # symmetric: the upper triangle
        co0, co1, co2 = b1 * c2 - b2 * b2, a2 * b2 - a1 * c2, a1 * b2 - a2 * b1   # cofactors of row 0
        det, diag = a0 * co0 + a1 * co1 + a2 * co2, a0 * b1 * c2
        if diag > 0.0 and abs(det) > 1e-9 * diag:
            co4, co5, co8 = a0 * c2 - a2 * a2, a1 * a2 - a0 * b2, a0 * b1 - a1 * a1
            return np.array([co0 * v[0] + co1 * v[1] + co2 * v[2], co1 * v[0] + co4 * v[1] + co5 * v[2],
                             co2 * v[0] + co5 * v[1] + co8 * v[2]]) / det
    return np.linalg.lstsq(a, b, rcond=None)[0]


def _histogram(x: np.ndarray, weights: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """np.histogram(x, bins=edges, weights=weights)[0] (bins [e_k, e_k+1), the last one closed; values
    outside dropped) by one binary search and np.bincount: np.histogram sorts the data when given
    edges, a sixth of the scale fit's time. The sums may differ from its in the last bit."""
    inside = (x >= edges[0]) & (x <= edges[-1])
    if not inside.all():
        x, weights = x[inside], weights[inside]
    idx = np.searchsorted(edges, x, side="right") - 1
    np.minimum(idx, edges.size - 2, out=idx)            # x == the last edge: the last bin
    return np.bincount(idx, weights=weights, minlength=edges.size - 1)


def _tukey_cost(zm: np.ndarray, zp: np.ndarray, raw: "_Raw", c: float) -> float:
    """Tukey biweight cost of the ground model over every measured pixel (those the plane misses
    count as full outliers), residuals normalised by the Z^2 stereo noise model."""
    ok = np.isfinite(zm) & (zm > 0)
    zpk = zp[ok]
    hit = np.isfinite(zpk)
    sig = np.maximum(zpk[hit], 1.0) ** 2
    u = (zm[ok][hit] - (raw.scale * zpk[hit] + raw.offset_m)) / sig / c
    rho = np.where(np.abs(u) < 1.0, 1.0 - (1.0 - u * u) ** 3, 1.0)
    return float(rho.sum() + np.count_nonzero(~hit))


def _plane_normal(zm: np.ndarray, xs: np.ndarray, ys: np.ndarray, wts: np.ndarray,
                  offset_m: float) -> np.ndarray | None:
    """Unit normal of the ground through the camera's own points.

    Fitted in inverse depth, where a plane is linear, ``1/Z = (n . (x, y, 1)) / d``, and stereo noise
    is homoscedastic (it is disparity noise): a fit on 3D points would be biased by the large noise
    along the grazing rays. Tukey-refined least squares on the inliers of the scale fit.
    """
    sel = wts > 0
    if np.count_nonzero(sel) < MIN_GROUND_PX:
        return None
    z = zm[sel] - offset_m
    keep = z > 0
    q = 1.0 / z[keep]
    x, y = xs[sel][keep], ys[sel][keep]
    w = np.ones(q.size)
    v = None
    for _ in range(4):
        v = _solve(*_weighted_normal([x, y, None], w, q))
        r = q - (v[0] * x + v[1] * y + v[2])
        mad = _median(np.abs(r[w > 0])) * 1.4826 + 1e-6
        u = r / (4.685 * mad)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if np.count_nonzero(w) < MIN_GROUND_PX:
            return None
    norm = float(np.linalg.norm(v))
    return v / norm if norm > 0 and np.all(np.isfinite(v)) else None


@dataclass(frozen=True)
class FusionResult:
    """What fusion made of one frame.

    ``frame`` carries the corrected depth (the input frame untouched when nothing was applied);
    ``scale``/``offset_m`` are what was applied (``(Z - offset_m) / scale``; 1 and 0 = nothing; while
    the reason says "acquiring", only where that is nearer than ``Z``);
    ``confidence`` in [0, 1]; ``state`` one of STATES; ``ground_mask`` bool HxW, True on pixels that lie
    on the predicted ground (all False when the ground is unknown); ``reason`` a short why.
    """

    frame: DepthFrame
    scale: float
    confidence: float
    state: str
    ground_mask: np.ndarray
    offset_m: float = 0.0
    reason: str = ""
    raw_scale: float | None = None      # this frame's own estimate, before smoothing (None: none)
    ground_px: int = 0                  # inliers of this frame's fit
    nearer_only: bool = False           # the correction was applied only where it brings depth nearer
    applied: bool = False               # a correction was applied (scale 1 and offset 0 can be one)

    def corrected(self, depth_m: np.ndarray) -> np.ndarray:
        """Another depth image of the same frame (the camera's own, before the enhancer) corrected as
        this result's was; the image itself when nothing was applied."""
        if not self.applied:
            return depth_m
        return correct_depth(depth_m, self.scale, self.offset_m, self.nearer_only)


def correct_depth(depth_m: np.ndarray, scale: float, offset_m: float, nearer_only: bool = False) -> np.ndarray:
    """(Z - offset) / scale, a new float32 array: inf stays inf, NaN stays NaN, a value at or below the
    offset becomes -inf (closer than measurable); with ``nearer_only`` never farther than Z."""
    depth = np.asarray(depth_m, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        out = np.subtract(depth, np.float32(offset_m))
        np.divide(out, np.float32(scale), out=out)
        if nearer_only:
            np.minimum(out, depth, out=out)           # NaN stays NaN
        np.copyto(out, depth, where=np.isinf(depth))
        np.copyto(out, np.float32(-np.inf), where=out <= 0)   # below the offset: closer than measurable
    return out


@dataclass
class _Estimate:
    scale: float
    offset_m: float
    confidence: float
    t_s: float                          # when it was last confirmed by a good raw estimate
    cov: np.ndarray | None = None       # 2x2 covariance of (scale, offset_m)
    inflation: float = INFLATION_0      # fit information / this = what one frame is worth (learned)
    fits: int = 1                       # frames' fits combined into it
    confirmed: bool = False             # CONFIDENT once, over at least CONFIRM_FITS fits

    @property
    def var_scale(self) -> float:
        return float(self.cov[0, 0]) if self.cov is not None else 0.0


@dataclass
class _Raw:
    scale: float
    offset_m: float
    inliers: int
    resid: float = 0.0                  # robust residual scale of the fit (per m^2 of depth)
    info: np.ndarray | None = None      # 2x2 information of (scale, offset) from the fit's weights
    info_vec: np.ndarray | None = None  # ... and its information vector (info @ x = info_vec at the fit)
    ref_pred_m: float = 0.0             # weight-centred predicted ground depth (best-determined point)
    ref_meas_m: float = 0.0             # ... the measured depth there
    ref_var_m2: float = 0.0             # ... and its variance from the fit


class ScaleFusion:
    """Depth-scale correction against the laser. ``update`` is pure apart from the filter state.

    ``ScaleFusion(fusion_cfg, rangefinder_cfg, camera_cfg=None)``; the camera mount and intrinsics
    come from each frame, ``camera_cfg`` only bounds the depths considered (min/max_depth_m).
    """

    def __init__(self, fusion_cfg: FusionConfig, rangefinder_cfg: RangefinderConfig,
                 camera_cfg: CameraConfig | None = None):
        self.cfg = fusion_cfg
        self.rcfg = rangefinder_cfg
        cam = camera_cfg or CameraConfig()
        self.min_depth_m, self.max_depth_m = cam.min_depth_m, cam.max_depth_m
        self.laser_pos_b = np.array([rangefinder_cfg.mount_x_m, rangefinder_cfg.mount_y_m,
                                     rangefinder_cfg.mount_z_m])
        self._est: _Estimate | None = None
        self._last_t_s: float | None = None
        self._ranges: deque[RangeSample] = deque(maxlen=RANGE_HISTORY)
        self._scatter2 = FRAME_FLOOR ** 2     # frame-to-frame relative scatter at the ground's centre, squared
        self._too_noisy = False               # the scatter gate is closed (hysteresis)
        self._rays_key = None
        self._rays: tuple[np.ndarray, np.ndarray] | None = None
        self.counts = {s: 0 for s in STATES}
        self.last_tilt_deg: float | None = None   # ground tilt from level found on the last frame (None: no fit)
        self._ground_problem: str | None = None     # why the last frame had no ground fit, if not "not in view"
        self._scratch_bufs: list[np.ndarray] | None = None
        # fusion.fit_hz: between two ground fits a frame reuses the last fit's outcome and slope.
        self._fit_t_s: float | None = None            # capture time of the last ground fit attempted
        self._fit_outcome: tuple[str, str] = ("unfused", "no estimate")   # (state, reason) it gave
        self._ground_n_level = LEVEL_DOWN                 # the ground normal it used (levelled frame)
        self._last_ground: tuple = (None, None)           # (predicted ground, estimate) of the last frame

    def reset(self) -> None:
        self._est, self._last_t_s = None, None
        self._last_ground = (None, None)
        self._scatter2 = FRAME_FLOOR ** 2
        self._too_noisy = False
        self._ranges.clear()
        self._fit_t_s = None

    # --- public -----------------------------------------------------------------------------
    def update(self, frame: DepthFrame, range_sample: RangeSample | None, attitude: Attitude | None,
               now_s: float) -> FusionResult:
        """Correct one frame. ``attitude`` is the vehicle's at ``frame.t_s`` (None: assumed level)."""
        depth = np.asarray(frame.depth_m, dtype=np.float32)
        h, w = depth.shape
        intr = frame.intrinsics
        if (intr.width, intr.height) != (w, h):
            intr = intr.scaled(w, h)
        no_ground = np.zeros((h, w), dtype=bool)
        self._last_ground = (None, None)
        if not self.cfg.enabled:
            return self._finish(frame, None, "unfused", "fusion disabled", no_ground, None, 0)

        if range_sample is not None:
            if self._ranges and range_sample.t_s == self._ranges[-1].t_s:
                self._ranges[-1] = range_sample       # same instant re-sent: the newest wins
            elif not self._ranges or range_sample.t_s > self._ranges[-1].t_s:
                self._ranges.append(range_sample)
        problem, range_m = self._laser_at(range_sample, frame.t_s, now_s)
        roll = attitude.roll_rad if attitude is not None else 0.0
        pitch = attitude.pitch_rad if attitude is not None else 0.0
        if attitude is not None and not (math.isfinite(roll) and math.isfinite(pitch)):
            problem, roll, pitch = problem or "attitude not finite", 0.0, 0.0

        raw, z_pred_full, inliers = None, None, 0
        self.last_tilt_deg = None
        self._ground_problem = None
        between_fits = fitted = False
        if problem is None:
            if self.rcfg.orientation == "down":
                between_fits = self._between_fits(frame.t_s)
                n_level = self._ground_n_level if between_fits else LEVEL_DOWN
                n_cam, d_m = ground_plane_camera(range_m, roll, pitch, self.laser_pos_b, frame.mount, n_level)
                if d_m > 0.0:
                    xn, yn = self._normalised_rays(intr, h, w)
                    # The plane through the laser's spot, every pixel: the fit reads its own grid from it,
                    # and it is the ground mask's unless the fit turns the plane.
                    z_pred_full = predicted_ground_depth(n_cam, d_m, xn, yn, out=self._scratch((h, w))[3])
                    if not between_fits:
                        hit_c = laser_hit_camera(range_m, self.laser_pos_b, frame.mount)
                        level_n = n_cam
                        raw, (n_cam, d_m) = self._fit_ground(depth, xn, yn, n_cam, d_m, hit_c, z_pred_full)
                        fitted = True
                        # The slope found, kept in the levelled frame for the frames until the next fit.
                        self._ground_n_level = LEVEL_DOWN if n_cam is level_n else (
                            level_from_body(roll, pitch) @ body_from_camera(frame.mount) @ n_cam)
                        if n_cam is not level_n:
                            z_pred_full = predicted_ground_depth(n_cam, d_m, xn, yn, out=z_pred_full)
                elif between_fits:
                    between_fits = False          # the plane is behind the camera now: say why, as a fit would
            else:
                raw = self._fit_forward(depth, frame.mount, intr, range_m)
            if raw is None and not between_fits:
                problem = (self._ground_problem or "ground not in view") if self.rcfg.orientation == "down" \
                    else "beam not measured"
            elif raw is not None:
                inliers = raw.inliers

        if between_fits:
            # No new evidence: the last fit's verdict stands, the estimate it left is applied (its
            # confidence decaying by age as always), and the filter does not step.
            state, reason = self._fit_outcome
        else:
            state, reason = self._advance(raw, problem, now_s)
            if fitted:                            # a failed fit counts too: it cost the same
                self._fit_t_s, self._fit_outcome = frame.t_s, (state, reason)
            else:
                self._fit_t_s = None              # a laser or attitude problem: the next good frame fits
        est = self._applied(now_s)
        if between_fits and est is None and state in ("fused", "holding"):
            state, reason = "unfused", "no estimate"     # the held estimate ran out since that fit
        scatter = math.sqrt(self._scatter2)
        # Hysteresis: once refused, the ground must settle to half the limit before it is trusted again.
        # Hovering near a wall at 3 lux its base gave consistent fits 10-30 % short that dipped just
        # under the limit and were applied (the SITL yard demo's last frame, scale 0.89).
        self._too_noisy = scatter > (0.5 if self._too_noisy else 1.0) * MAX_FRAME_SCATTER
        if est is not None and self._too_noisy:
            est, state = None, "unfused"
            reason = (f"camera's ground too noisy to calibrate against: frames scatter by {100 * scatter:.0f} % "
                      f"(limit {100 * MAX_FRAME_SCATTER:.0f} %)")
        # Until the filter has been confident (over CONFIRM_FITS fits) a correction only ever brings
        # depth nearer: the first fits of a dim ground (1 lux, mostly mismatches reading short) read
        # the scale 5 % low at confidence 0 and were applied in full; by the wall at 0.3 lux two
        # wall-base fits made a "confident" 0.88. A camera reading far is corrected from frame one.
        nearer_only = est is not None and not est.confirmed and self._reads_farther(est)
        if nearer_only:
            reason = (f"acquiring: corrected only where that brings depth nearer until confident "
                      f"(scale {est.scale:.3f}, confidence {est.confidence:.2f}, fits {est.fits})")
        mask = no_ground
        if z_pred_full is not None:
            mask = self._ground_mask(depth, z_pred_full, est)
        self._last_ground = (z_pred_full, est)
        return self._finish(frame, est, state, reason, mask, raw, inliers, nearer_only)

    def ground_mask_for(self, depth_m: np.ndarray) -> np.ndarray:
        """The last frame's ground mask for another depth image of that frame (the camera's own, before
        the enhancer): the same predicted ground and correction, tested against these depths."""
        z_pred, est = self._last_ground
        if z_pred is None or z_pred.shape != np.shape(depth_m):
            return np.zeros(np.shape(depth_m), dtype=bool)
        return self._ground_mask(np.asarray(depth_m, dtype=np.float32), z_pred, est)

    def _between_fits(self, t_s: float) -> bool:
        """True when this frame comes too soon after the last ground fit for ``fusion.fit_hz``. The
        10 % tolerance keeps a jittery camera at the rate itself fitting every frame."""
        hz = self.cfg.fit_hz
        if hz <= 0.0 or self._fit_t_s is None or self._est is None:
            return False
        dt = t_s - self._fit_t_s
        return 0.0 <= dt < 0.9 / hz

    # --- laser ------------------------------------------------------------------------------
    def _laser_at(self, sample: RangeSample | None, frame_t_s: float, now_s: float) -> tuple[str | None, float]:
        """(problem or None, range in metres at the frame's capture time)."""
        if sample is None:
            return "laser missing", 0.0
        if sample.range_cm is None:
            return "laser has no return", 0.0
        if not sample.valid:
            return f"laser out of range ({sample.range_cm} cm)", 0.0
        max_age = self.cfg.max_range_age_s
        if now_s - sample.t_s > max_age or abs(frame_t_s - sample.t_s) > max_age:
            return f"laser stale ({now_s - sample.t_s:.2f} s old)", 0.0
        # Interpolate between the two valid samples around the capture time (altitude changes fast
        # enough during a climb to matter at the 1 % level).
        good = [s for s in self._ranges if s.valid and abs(frame_t_s - s.t_s) <= max_age]
        before = [s for s in good if s.t_s <= frame_t_s]
        after = [s for s in good if s.t_s > frame_t_s]
        if before and after:
            a, b = before[-1], after[0]
            f = (frame_t_s - a.t_s) / (b.t_s - a.t_s)
            return None, (a.range_cm + f * (b.range_cm - a.range_cm)) / 100.0
        nearest = min(good or [sample], key=lambda s: abs(frame_t_s - s.t_s))
        return None, nearest.range_cm / 100.0

    # --- geometry ---------------------------------------------------------------------------
    def _normalised_rays(self, intr: Intrinsics, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        key = (intr, h, w)
        if key != self._rays_key:
            xn = ((np.arange(w, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx))[None, :]
            yn = ((np.arange(h, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy))[:, None]
            self._rays_key, self._rays = key, (xn, yn)
        return self._rays

    def _fit_ground(self, depth: np.ndarray, xn: np.ndarray, yn: np.ndarray, n_cam: np.ndarray, d_m: float,
                    hit_c: np.ndarray, z_level: np.ndarray) -> tuple[_Raw | None, tuple[np.ndarray, float]]:
        """Scale/offset from the ground, and the ground plane used (n_cam, d_m) in the camera frame.

        First with the level plane through the laser's spot; then, because a pure scale error leaves
        the *normal* of the measured ground unchanged, the normal is re-estimated from the camera's own
        ground points (slopes, attitude errors) and the plane made to pass through the laser's spot
        again; the scale is refitted against that plane. ``z_level``: the (n_cam, d_m) plane's depth at
        every pixel (predicted_ground_depth), which the subsampled grid reads.
        """
        # Subsample to about FIT_SAMPLES *measured* pixels: in the dark only a few per cent of the image
        # has depth, and a fixed stride left the fit a hundred ground points (the scale jittered by 5 %).
        stride = max(1, int(math.sqrt(np.count_nonzero(np.isfinite(depth)) / FIT_SAMPLES)))
        zm2 = depth[::stride, ::stride].astype(np.float64)
        col_x, row_y = xn[:, ::stride].astype(np.float64), yn[::stride, :].astype(np.float64)
        level = (n_cam, d_m)
        zp_level = z_level[::stride, ::stride]         # the values predicted_ground_depth gives on the grid
        zp_best = zp_level.ravel().astype(np.float64)
        # Taking walls out only lowers the share measured: when even the share before that is too low
        # (the dark), the flatness test, most of this frame's cost there, cannot change the verdict.
        upper = _near_ground_measured(zm2.ravel(), zp_best, self.min_depth_m, self.max_depth_m)
        if upper < MIN_GROUND_MEASURED:
            self._ground_problem = (f"ground barely measured: at most {100 * upper:.1f} % of it has depth "
                                   f"(at least {100 * MIN_GROUND_MEASURED:.0f} %)")
            return None, level
        flat = _too_flat_for_ground(zm2, zp_level, k=max(1, round(FLATNESS_SPAN_PX / stride)),
                                    decide=np.isfinite(zm2))    # a verdict on a hole is never read
        zm = np.where(flat, np.nan, zm2).ravel()
        plane = level
        # Pass 1 without an offset: on a slope, scale + offset would bend to absorb the tilt
        # (measured: offsets at their bound) before the normal has been corrected.
        measured = _near_ground_measured(zm, zp_best, self.min_depth_m, self.max_depth_m)
        if measured < MIN_GROUND_MEASURED:
            self._ground_problem = (f"ground barely measured: {100 * measured:.1f} % of it has depth "
                                   f"(at least {100 * MIN_GROUND_MEASURED:.0f} %)")
            return None, level
        # From here on only the grid cells with a measurement take part (every step below drops the
        # others first, keeping the order): in the dark that is a tenth of the grid, so the fits read
        # ten times fewer values and give the same numbers bit for bit.
        cells = np.flatnonzero(np.isfinite(zm))
        zm, zp_best = zm[cells], zp_best[cells]
        rows, cols = np.divmod(cells, zm2.shape[1])
        xs, ys = col_x[0, cols], row_y[rows, 0]            # the rays of those cells
        first = self._fit_scale(zm, zp_best, allow_offset=False)
        if first is None:
            return None, level
        # Turn the plane until the camera's own ground agrees with it (still without an offset, which
        # would otherwise soak up the rest of a slope), then fit scale and offset against it.
        best = first
        # A partial view of the ground (few inliers) cannot tell a slope from noise: stay level.
        for _ in range(4 if first[0].inliers >= MIN_TILT_INLIERS_FRAC * FIT_SAMPLES else 0):
            turned = self._tilted_plane(zm, xs, ys, best[1], 0.0, plane, level, hit_c)
            if turned is None:
                break
            zp_turned = predicted_ground_depth(*turned, xs, ys).astype(np.float64)
            fit = self._fit_scale(zm, zp_turned, allow_offset=False)
            if fit is None:
                break
            # Take the turn only if it lowers the robust cost at the level fit's noise scale: a real
            # slope does (more ground explained); noisy low-light depth lets the normal run away onto a
            # shrinking subset of pixels, which raises it.
            c = 4.685 * first[0].resid
            if _tukey_cost(zm, zp_turned, fit[0], c) >= _tukey_cost(zm, zp_best, best[0], c):
                break
            plane, best, zp_best = turned, fit, zp_turned
        zp_final = predicted_ground_depth(*plane, xs, ys).astype(np.float64)
        final = self._fit_scale(zm, zp_final)
        if final is not None:
            best, zp_best = final, zp_final
        self.last_tilt_deg = math.degrees(math.acos(min(1.0, float(plane[0] @ level[0]))))
        if _wall_like(zm, zp_best, best[1]):
            # Close to a wall only the bottom rows see ground and its base fills the rest: the fit read
            # 0.68-0.92 with the scale right 2.3 m from the yard's wall at 3 lux (the wall 9-47 % farther).
            self._ground_problem = "ground in view is the base of a wall (its depth does not fall with the rows)"
            return None, plane
        return best[0], plane

    def _tilted_plane(self, zm, xs, ys, wts, offset_m, plane, level, hit_c):
        """The ground re-fitted from the camera's points through the laser's spot, or None to keep
        ``plane`` (turn too small to be told from a depth offset, implausible tilt, or no fit)."""
        n_fit = _plane_normal(zm, xs, ys, wts, offset_m)
        if n_fit is None:
            return None
        if n_fit @ level[0] < 0:
            n_fit = -n_fit
        if math.degrees(math.acos(min(1.0, float(n_fit @ level[0])))) > MAX_GROUND_TILT_DEG:
            return None                       # not a ground we believe in: keep the level model
        # Leaving the level model needs a clear slope; once on one, refine in small steps.
        min_turn = MIN_TILT_UPDATE_DEG if plane is level else REFINE_TILT_DEG
        if math.degrees(math.acos(min(1.0, float(n_fit @ plane[0])))) < min_turn:
            return None
        d_m = float(n_fit @ hit_c)
        return (n_fit, d_m) if d_m > 0.0 else None

    def _fit_scale(self, zm_all: np.ndarray, zp_all: np.ndarray,
                   allow_offset: bool = True) -> tuple[_Raw, np.ndarray] | None:
        """Robust fit of zm = scale * zp + offset on the ground candidates; (raw, weights over all).

        Without ``allow_offset`` (or when the ground spans too little depth) the offset is held at the
        current estimate's. The raw result also carries the fit's information matrix for the filter.
        """
        ok = (np.isfinite(zm_all) & np.isfinite(zp_all) & (zm_all > self.min_depth_m)
              & (zm_all < self.max_depth_m) & (zp_all > self.min_depth_m) & (zp_all < self.max_depth_m))
        if np.count_nonzero(ok) < MIN_GROUND_PX:
            return None
        # Far ground is noisy (sigma ~ Z^2) and mixes with the bases of walls: keep the near field.
        ok &= zp_all <= near_field_m(float(np.min(zp_all[ok])))
        band = math.log(1.0 + self.cfg.max_scale_error) + 0.05
        with np.errstate(divide="ignore", invalid="ignore"):
            lr_all = np.log(zm_all / zp_all)
        adm = ok & (np.abs(lr_all) <= band)
        if np.count_nonzero(adm) < MIN_GROUND_PX:
            return None
        # Stereo noise grows with Z^2: weight far pixels down (sigma ~ Z^2, floored at 1 m).
        sig_all = np.maximum(zp_all, 1.0) ** 2
        # Mode of the ratio: ground dominates; obstacles (ratio < mode) and mismatches spread out.
        bins = np.arange(-band, band + 0.005, 0.005)
        hist = np.convolve(_histogram(lr_all[adm], 1.0 / sig_all[adm], bins), np.ones(5) / 5.0, mode="same")
        k = int(np.argmax(hist))
        l_mode = 0.5 * (bins[k] + bins[k + 1])
        scale = math.exp(l_mode)
        # The candidates: the same window around the mode whatever the scale. Centred on 1 it cut the
        # far tail of a camera reading 20 % long (ratios above 1.42 / 1.2 = 1.18) and kept it at 1.0.
        ok &= np.abs(lr_all - l_mode) <= band
        idx = np.flatnonzero(ok)
        if idx.size < MIN_GROUND_PX:
            return None
        zm, zp, sig = zm_all[idx], zp_all[idx], sig_all[idx]
        offset = self._est.offset_m if self._est is not None else 0.0
        # (The spread is only needed when an offset may be fitted: three partial sorts per fit.)
        fit_offset = False
        if allow_offset:
            fit_offset = _relative_spread(zp) >= OFFSET_MIN_SPREAD
        # IRLS, Tukey biweight on residuals normalised by the Z^2 noise model and a robust sigma.
        s_n = 0.03
        wts = np.ones_like(zm)
        sig2 = sig ** 2                                     # loop invariants, computed once
        for _ in range(8):
            prev = (scale, offset)
            r = (zm - (scale * zp + offset)) / sig
            used = wts > 0
            mad = _median(np.abs(r[used])) if used.any() else 0.0
            s_n = max(1.4826 * mad, 0.004)
            # Symmetric on purpose: a tighter cut below (obstacles are closer than the ground) biased
            # the scale by truncating the noise more than it removed obstacles.
            u = r / (4.685 * s_n)
            wts = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0) / sig2
            if np.count_nonzero(wts) < MIN_GROUND_PX:
                return None
            if fit_offset:
                sol = _solve(*_weighted_normal([zp, None], wts, zm))
                scale, offset = float(sol[0]), float(np.clip(sol[1], -MAX_OFFSET_M, MAX_OFFSET_M))
                if sol[1] != offset:  # offset hit its bound: refit the scale alone with it fixed
                    scale = float(np.sum(wts * zp * (zm - offset)) / np.sum(wts * zp * zp))
            else:
                scale = float(np.sum(wts * zp * (zm - offset)) / np.sum(wts * zp * zp))
            if not (math.isfinite(scale) and scale > 0):
                return None
            if abs(scale - prev[0]) < 1e-5 * scale and abs(offset - prev[1]) < 1e-5:
                break
        inl = int(np.count_nonzero(wts))
        full = np.zeros_like(zm_all)
        full[idx] = wts
        # Information of (scale, offset) under zm ~ N(scale zp + offset, (s_n sig)^2) with the Tukey
        # weights: singular along scale-vs-offset when the ground spans little depth, which is right.
        wn = wts / (s_n * s_n)
        sw, swz, swzz = float(np.sum(wn)), float(np.sum(wn * zp)), float(np.sum(wn * zp * zp))
        info = np.array([[swzz, swz], [swz, sw]])
        info_vec = np.array([float(np.sum(wn * zp * zm)), float(np.sum(wn * zm))])
        return _Raw(scale, offset, inl, s_n, info=info, info_vec=info_vec, ref_pred_m=swz / sw,
                    ref_meas_m=info_vec[1] / sw, ref_var_m2=1.0 / sw), full

    def _fit_forward(self, depth: np.ndarray, mount: Mount, intr: Intrinsics, range_m: float) -> _Raw | None:
        hit_b = self.laser_pos_b + range_m * np.array([1.0, 0.0, 0.0])
        cam_b = np.array([mount.x_m, mount.y_m, mount.z_m])
        x_c = body_from_camera(mount).T @ (hit_b - cam_b)
        if not x_c[2] > self.min_depth_m:
            return None
        u = intr.fx * x_c[0] / x_c[2] + intr.cx
        v = intr.fy * x_c[1] / x_c[2] + intr.cy
        h, w = depth.shape
        ui, vi = int(round(u)), int(round(v))
        k = FORWARD_WINDOW_PX
        if not (k <= ui < w - k and k <= vi < h - k):
            return None
        win = depth[vi - k:vi + k + 1, ui - k:ui + k + 1]
        vals = win[np.isfinite(win) & (win > 0)]
        if vals.size < (2 * k + 1) ** 2 // 3:
            return None
        z_meas = float(np.median(vals))
        spread = float(np.median(np.abs(vals - z_meas))) / z_meas
        if spread > 0.05:        # the window straddles an edge: the beam's surface is ambiguous
            return None
        # One depth measures the scale only (z_meas = scale * z, the offset is not observed): the
        # information is on the scale alone, from the window's scatter (floored at 0.2 %).
        z = float(x_c[2])
        var_m = max(1.4826 * spread * z_meas, 0.002 * z_meas) ** 2 / vals.size
        info = np.array([[z * z / var_m, 0.0], [0.0, 0.0]])
        return _Raw(z_meas / z, 0.0, int(vals.size), info=info, info_vec=np.array([z * z_meas / var_m, 0.0]),
                    ref_pred_m=z, ref_meas_m=z_meas, ref_var_m2=var_m)

    # --- filter and health ------------------------------------------------------------------
    def _advance(self, raw: _Raw | None, problem: str | None, now_s: float) -> tuple[str, str]:
        dt = 0.0 if self._last_t_s is None else max(0.0, now_s - self._last_t_s)
        self._last_t_s = now_s
        est = self._est
        if est is not None and now_s - est.t_s > self.cfg.hold_s:
            est = self._est = None           # held too long: forget it, re-acquire from scratch
        if raw is None:
            return ("holding" if est is not None else "unfused"), problem or "no estimate"
        if abs(raw.scale - 1.0) > self.cfg.max_scale_error:
            return "disagree", (f"laser and camera disagree: scale {raw.scale:.3f} beyond "
                                f"{self.cfg.max_scale_error:.2f}")
        if est is None:
            # The first fit is combined with a weak prior (scale 1, offset 0) and trusted like a quarter
            # of a frame: fast acquisition, the next frames outvote it, and the jump gate waits for a
            # confirmed value. Where the ground cannot separate scale from offset, the prior holds the
            # offset near 0 instead of letting it run off with the scale.
            prior = np.diag([PRIOR_SIGMA_SCALE ** -2, PRIOR_SIGMA_OFFSET_M ** -2])
            w = 0.25 / _frame_divisor(raw, INFLATION_0)
            info = prior + w * raw.info
            x = np.linalg.solve(info, prior @ np.array([1.0, 0.0]) + w * raw.info_vec)
            cov = np.linalg.inv(info)
            self._est = _Estimate(float(x[0]), float(np.clip(x[1], -MAX_OFFSET_M, MAX_OFFSET_M)), 0.0, now_s, cov)
            self._est.confidence = _confidence(self._est.var_scale)
            return "fused", "laser fresh"
        # Random-walk process noise sized so that at the nominal noise the steady gain is dt / tau,
        # i.e. the filter behaves like a first-order lag with time constant fusion.smoothing_s.
        k_dt = dt / self.cfg.smoothing_s
        p = est.cov + np.diag([SIGMA_SCALE ** 2, SIGMA_OFFSET_M ** 2]) * k_dt ** 2
        x = np.array([est.scale, est.offset_m])
        # Innovation where the fit is best determined: the measured depth at the ground's weighted
        # centre against the prediction there (one number, whatever the scale/offset conditioning).
        c_ref = np.array([raw.ref_pred_m, 1.0])
        pred = float(c_ref @ x)
        innov = raw.ref_meas_m - pred
        var_pred = float(c_ref @ p @ c_ref)
        var_meas = est.inflation * raw.ref_var_m2
        # How much the frames disagree with each other, refused jumps included (clipped, so that one
        # wild frame alone does not stop the fusion): in the dark the "ground" is mismatches.
        beta = 1.0 - math.exp(-dt / SPREAD_TIME_S) if dt > 0 else 0.0
        rel = min(abs(innov) / max(pred, 1e-6), 2.0 * MAX_FRAME_SCATTER)
        self._scatter2 += beta * (rel * rel - self._scatter2)
        gate = max(GATE, 4.0 * math.sqrt(var_pred + var_meas) / max(pred, 1e-6))
        if est.confidence >= CONFIDENT and abs(innov) > gate * pred:
            return "disagree", (f"scale jumped from {est.scale:.3f} to "
                                f"{est.scale * raw.ref_meas_m / max(pred, 1e-6):.3f}")
        # The frames' own scatter says what a fit is worth (low light: far less than its pixel count),
        # and no frame is worth more than FRAME_FLOOR at the ground's centre, however many pixels it has.
        observed = max(0.0, innov * innov - var_pred) / max(raw.ref_var_m2, 1e-12)
        est.inflation = max(1.0, est.inflation + beta * (observed - est.inflation))
        factor = _frame_divisor(raw, est.inflation)
        p_inv = np.linalg.inv(p)
        info = p_inv + raw.info / factor
        est.cov = np.linalg.inv(info)
        x = est.cov @ (p_inv @ x + raw.info_vec / factor)
        est.scale, est.offset_m = float(x[0]), float(np.clip(x[1], -MAX_OFFSET_M, MAX_OFFSET_M))
        est.confidence = _confidence(est.var_scale)
        est.fits += 1
        est.confirmed = est.confirmed or (est.confidence >= CONFIDENT and est.fits >= CONFIRM_FITS)
        est.t_s = now_s
        return "fused", "laser fresh"

    def _applied(self, now_s: float) -> _Estimate | None:
        """The estimate to apply now, with confidence decayed by its age (None: nothing)."""
        est = self._est
        if est is None:
            return None
        age = now_s - est.t_s
        if age > self.cfg.hold_s:
            return None
        decay = 1.0 if age <= 0 else max(0.0, 1.0 - age / max(self.cfg.hold_s, 1e-6))
        return _Estimate(est.scale, est.offset_m, est.confidence * decay, est.t_s, fits=est.fits,
                         confirmed=est.confirmed)

    def _reads_farther(self, est: _Estimate) -> bool:
        """Would applying ``est`` put any depth in the camera's range farther than measured?
        (Z - offset) / scale - Z is linear in Z, so the two ends of the range decide."""
        return any((z - est.offset_m) / est.scale > z * (1.0 + 1e-6) for z in (self.min_depth_m, self.max_depth_m))

    def _scratch(self, shape: tuple[int, int]) -> list[np.ndarray]:
        """Four float32 images reused from frame to frame: the predicted ground and the mask's passes."""
        if self._scratch_bufs is None or self._scratch_bufs[0].shape != shape:
            self._scratch_bufs = [np.empty(shape, np.float32) for _ in range(4)]
        return self._scratch_bufs

    def _ground_mask(self, depth: np.ndarray, z_pred: np.ndarray, est: _Estimate | None) -> np.ndarray:
        """|corrected depth - z_pred| <= 0.05 + 0.04 z_pred + 0.004 z_pred^2 (+ max_scale_error z_pred while
        uncorrected: the scale error itself widens the band). NaN compares False: unknown is never
        "ground". Written as in-place passes over ``_scratch``, in the order the expression evaluates."""
        scale, offset = (est.scale, est.offset_m) if est is not None else (1.0, 0.0)
        dev, tol, term, _ = self._scratch(depth.shape)
        with np.errstate(invalid="ignore"):
            np.subtract(depth, np.float32(offset), out=dev)
            np.divide(dev, np.float32(scale), out=dev)
            np.subtract(dev, z_pred, out=dev)
            np.abs(dev, out=dev)
            np.multiply(z_pred, np.float32(0.04), out=tol)
            np.add(tol, np.float32(0.05), out=tol)
            np.multiply(z_pred, np.float32(0.004), out=term)
            np.multiply(term, z_pred, out=term)
            np.add(tol, term, out=tol)
            if est is None:
                np.multiply(z_pred, np.float32(self.cfg.max_scale_error), out=term)
                np.add(tol, term, out=tol)
            return np.less_equal(dev, tol)

    def _finish(self, frame: DepthFrame, est: _Estimate | None, state: str, reason: str, mask: np.ndarray,
                raw: _Raw | None, inliers: int, nearer_only: bool = False) -> FusionResult:
        self.counts[state] += 1
        raw_scale = raw.scale if raw is not None else None
        if est is None:
            return FusionResult(frame, 1.0, 0.0, state, mask, 0.0, reason, raw_scale, inliers)
        out = correct_depth(frame.depth_m, est.scale, est.offset_m, nearer_only)
        return FusionResult(frame.with_depth(out), est.scale, float(est.confidence), state, mask,
                            est.offset_m, reason, raw_scale, inliers, nearer_only, applied=True)


__all__ = ["ScaleFusion", "FusionResult", "STATES", "correct_depth", "body_from_camera", "level_from_body",
           "ground_plane_camera", "predicted_ground_depth", "laser_hit_camera"]
