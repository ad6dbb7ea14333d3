"""One frame's scale (and offset) from the ground the downward laser's spot lies on, or from the forward
beam's pixel; the ground plane and its predicted depth (companion/fusion/__init__.py has the model)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frame import Intrinsics, Mount, body_from_camera, level_from_body
from .robust import histogram, log_or_nan, median, nanmedian3, nanmedian3x3, relative_spread, solve, weighted_normal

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
WALL_SLOPE = -0.25          # the fit's inliers' ln(measured / predicted) against ln(predicted) is 0 on
                            # ground and -1 on a wall (its depth does not grow with the prediction):
                            # a slope this steep, and significant, says the "ground" is a wall's base
MIN_GROUND_MEASURED = 0.01  # share of the near field's ground pixels with depth needed for a fit; over
                            # the yard flight (lowest / median): 3 lux 1.7 / 2.4 % (dark grass), 1 lux
                            # 0.2 / 0.4 %, 0.3 lux 0.0 / 0.2 %, mismatches that read 8-10 % short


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
    lm, lp = log_or_nan(zm), log_or_nan(zp)
    g_m = lm[2 * k:] - lm[:-2 * k]
    g_p = lp[2 * k:] - lp[:-2 * k]
    # A 3-column median steadies the noisy low-light measurement.
    padded = np.concatenate([g_m[:, :1], g_m, g_m[:, -1:]], axis=1)     # np.pad's "edge", without its overhead
    g_m = nanmedian3(padded[:, :-2], padded[:, 1:-1], padded[:, 2:])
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
        lm_s = nanmedian3x3(lm, need)
        g_m = np.where(gap, lm_s[2 * k:] - lm_s[:-2 * k], g_m)
    with np.errstate(invalid="ignore", divide="ignore"):
        flat[k:-k] = np.isfinite(g_m) & np.isfinite(g_p) & (np.abs(g_p) > 0.02) & (g_m / g_p < 0.5)
    # The first and last k rows have no centred window: they take the verdict of the nearest full one.
    # Left untested they counted as ground, and a wall ahead whose base fills the bottom rows (a low
    # image, or a wall close ahead) was fitted as ground read short: the correction then put it farther.
    flat[:k] = flat[k]
    flat[-k:] = flat[-k - 1]
    return flat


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


def _tukey_cost(zm: np.ndarray, zp: np.ndarray, raw: "FrameFit", c: float) -> float:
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
        v = solve(*weighted_normal([x, y, None], w, q))
        r = q - (v[0] * x + v[1] * y + v[2])
        mad = median(np.abs(r[w > 0])) * 1.4826 + 1e-6
        u = r / (4.685 * mad)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if np.count_nonzero(w) < MIN_GROUND_PX:
            return None
    norm = float(np.linalg.norm(v))
    return v / norm if norm > 0 and np.all(np.isfinite(v)) else None

@dataclass
class FrameFit:
    """One frame's own estimate of (scale, offset), with what the scale filter weighs it by."""

    scale: float
    offset_m: float
    inliers: int
    resid: float = 0.0                  # robust residual scale of the fit (per m^2 of depth)
    info: np.ndarray | None = None      # 2x2 information of (scale, offset) from the fit's weights
    info_vec: np.ndarray | None = None  # ... and its information vector (info @ x = info_vec at the fit)
    ref_pred_m: float = 0.0             # weight-centred predicted ground depth (best-determined point)
    ref_meas_m: float = 0.0             # ... the measured depth there
    ref_var_m2: float = 0.0             # ... and its variance from the fit


class GroundFit:
    """The fits of one frame's depth against the laser: :meth:`fit` (the ground under a downward laser)
    and :meth:`fit_forward` (a forward beam's spot). Holds only the camera rays of the last image size;
    ``problem`` and ``tilt_deg`` say what the last :meth:`fit` found."""

    def __init__(self, min_depth_m: float, max_depth_m: float, max_scale_error: float, laser_pos_b: np.ndarray):
        self.min_depth_m, self.max_depth_m = min_depth_m, max_depth_m
        self.max_scale_error = max_scale_error
        self.laser_pos_b = laser_pos_b
        self._rays_key = None
        self._rays: tuple[np.ndarray, np.ndarray] | None = None
        self.tilt_deg: float | None = None      # ground tilt from level of the last fit (None: no fit)
        self.problem: str | None = None         # why the last fit found no ground, if not "not in view"

    def rays(self, intr: Intrinsics, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        """The normalised rays (x / z of each column, y / z of each row) of an h x w image, float32."""
        key = (intr, h, w)
        if key != self._rays_key:
            xn = ((np.arange(w, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx))[None, :]
            yn = ((np.arange(h, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy))[:, None]
            self._rays_key, self._rays = key, (xn, yn)
        return self._rays

    def fit(self, depth: np.ndarray, xn: np.ndarray, yn: np.ndarray, n_cam: np.ndarray, d_m: float, hit_c: np.ndarray,
            z_level: np.ndarray, offset_m: float) -> tuple[FrameFit | None, tuple[np.ndarray, float]]:
        """Scale/offset from the ground, and the ground plane used (n_cam, d_m) in the camera frame.

        First with the level plane through the laser's spot; then, because a pure scale error leaves
        the *normal* of the measured ground unchanged, the normal is re-estimated from the camera's own
        ground points (slopes, attitude errors) and the plane made to pass through the laser's spot
        again; the scale is refitted against that plane. ``z_level``: the (n_cam, d_m) plane's depth at
        every pixel (predicted_ground_depth), which the subsampled grid reads. ``offset_m``: the current
        estimate's offset, held where the fit does not fit one.
        """
        self.tilt_deg = self.problem = None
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
            self.problem = (f"ground barely measured: at most {100 * upper:.1f} % of it has depth "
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
            self.problem = (f"ground barely measured: {100 * measured:.1f} % of it has depth "
                                   f"(at least {100 * MIN_GROUND_MEASURED:.0f} %)")
            return None, level
        # From here on only the grid cells with a measurement take part (every step below drops the
        # others first, keeping the order): in the dark that is a tenth of the grid, so the fits read
        # ten times fewer values and give the same numbers bit for bit.
        cells = np.flatnonzero(np.isfinite(zm))
        zm, zp_best = zm[cells], zp_best[cells]
        rows, cols = np.divmod(cells, zm2.shape[1])
        xs, ys = col_x[0, cols], row_y[rows, 0]            # the rays of those cells
        first = self._fit_scale(zm, zp_best, offset_m, allow_offset=False)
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
            fit = self._fit_scale(zm, zp_turned, offset_m, allow_offset=False)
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
        final = self._fit_scale(zm, zp_final, offset_m)
        if final is not None:
            best, zp_best = final, zp_final
        self.tilt_deg = math.degrees(math.acos(min(1.0, float(plane[0] @ level[0]))))
        if _wall_like(zm, zp_best, best[1]):
            # Close to a wall only the bottom rows see ground and its base fills the rest: the fit read
            # 0.68-0.92 with the scale right 2.3 m from the yard's wall at 3 lux (the wall 9-47 % farther).
            self.problem = "ground in view is the base of a wall (its depth does not fall with the rows)"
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

    def _fit_scale(self, zm_all: np.ndarray, zp_all: np.ndarray, offset_m: float,
                   allow_offset: bool = True) -> tuple[FrameFit, np.ndarray] | None:
        """Robust fit of zm = scale * zp + offset on the ground candidates; (raw, weights over all).

        Without ``allow_offset`` (or when the ground spans too little depth) the offset is held at
        ``offset_m``, the current estimate's. The raw result also carries the fit's information matrix for the filter.
        """
        ok = (np.isfinite(zm_all) & np.isfinite(zp_all) & (zm_all > self.min_depth_m)
              & (zm_all < self.max_depth_m) & (zp_all > self.min_depth_m) & (zp_all < self.max_depth_m))
        if np.count_nonzero(ok) < MIN_GROUND_PX:
            return None
        # Far ground is noisy (sigma ~ Z^2) and mixes with the bases of walls: keep the near field.
        ok &= zp_all <= near_field_m(float(np.min(zp_all[ok])))
        band = math.log(1.0 + self.max_scale_error) + 0.05
        with np.errstate(divide="ignore", invalid="ignore"):
            lr_all = np.log(zm_all / zp_all)
        adm = ok & (np.abs(lr_all) <= band)
        if np.count_nonzero(adm) < MIN_GROUND_PX:
            return None
        # Stereo noise grows with Z^2: weight far pixels down (sigma ~ Z^2, floored at 1 m).
        sig_all = np.maximum(zp_all, 1.0) ** 2
        # Mode of the ratio: ground dominates; obstacles (ratio < mode) and mismatches spread out.
        bins = np.arange(-band, band + 0.005, 0.005)
        hist = np.convolve(histogram(lr_all[adm], 1.0 / sig_all[adm], bins), np.ones(5) / 5.0, mode="same")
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
        offset = offset_m
        # (The spread is only needed when an offset may be fitted: three partial sorts per fit.)
        fit_offset = False
        if allow_offset:
            fit_offset = relative_spread(zp) >= OFFSET_MIN_SPREAD
        # IRLS, Tukey biweight on residuals normalised by the Z^2 noise model and a robust sigma.
        s_n = 0.03
        wts = np.ones_like(zm)
        sig2 = sig ** 2                                     # loop invariants, computed once
        for _ in range(8):
            prev = (scale, offset)
            r = (zm - (scale * zp + offset)) / sig
            used = wts > 0
            mad = median(np.abs(r[used])) if used.any() else 0.0
            s_n = max(1.4826 * mad, 0.004)
            # Symmetric on purpose: a tighter cut below (obstacles are closer than the ground) biased
            # the scale by truncating the noise more than it removed obstacles.
            u = r / (4.685 * s_n)
            wts = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0) / sig2
            if np.count_nonzero(wts) < MIN_GROUND_PX:
                return None
            if fit_offset:
                sol = solve(*weighted_normal([zp, None], wts, zm))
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
        return FrameFit(scale, offset, inl, s_n, info=info, info_vec=info_vec, ref_pred_m=swz / sw,
                    ref_meas_m=info_vec[1] / sw, ref_var_m2=1.0 / sw), full

    def fit_forward(self, depth: np.ndarray, mount: Mount, intr: Intrinsics, range_m: float) -> FrameFit | None:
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
        return FrameFit(z_meas / z, 0.0, int(vals.size), info=info, info_vec=np.array([z * z_meas / var_m, 0.0]),
                    ref_pred_m=z, ref_meas_m=z_meas, ref_var_m2=var_m)
