"""Laser-corrected depth scale: the camera's depth is fixed against the LIDAR-Lite.

A pure core (time is passed in). Stereo depth from a ZED is often off by a near-constant factor (the
study measured 19.8 %); a laser rangefinder is a physical reference on board. The camera model here is

    Z_measured = scale * Z_true + offset_m        (per pixel, Z along the optical axis)

and the corrected depth is ``(Z_measured - offset_m) / scale``.

Downward laser (``rangefinder.orientation = 'down'``, the study's mounting). The laser range, the
vehicle attitude and the laser's position give the ground plane (assumed level) in the body frame;
through the camera mount this becomes a plane ``n . X = d`` in the camera frame, so each pixel whose
ray points at the ground has a predicted depth ``Z_pred = d / (n . ray)``. Pixels that really see
the ground have ``Z_measured ~ scale * Z_pred + offset``; obstacles on the floor and walls are always
*closer* than the ground behind them, holes are NaN. The estimator finds the dominant mode of
``Z_measured / Z_pred`` (a histogram in log space), then fits scale and offset by iteratively
reweighted least squares with Tukey weights around it; the offset is only fitted when the ground
pixels span enough depth, and is bounded. The same prediction gives ``ground_mask``: pixels whose
corrected depth lies on the predicted ground, for the obstacle stage to ignore.

Forward laser (``'forward'``). The beam's hit point, from the laser's position and its range, projects
to one pixel through the camera mount; the median camera depth in a small window there over the
beam's true Z is a direct scale ratio (no offset).

Raw estimates are smoothed with a first-order filter (time constant ``fusion.smoothing_s``, weighted
by the estimate's quality); the first good estimate is taken directly. An estimate that jumps away
from a confident filtered value by more than ``GATE`` is refused as a disagreement.

Health states (``FusionResult.state``; ``reason`` says why in words):
- ``fused``    the laser is fresh and valid and the scale was (re)estimated on this frame;
- ``holding``  the laser is missing, stale, out of range or the ground is not in view: the last good
               estimate is applied while it is younger than ``fusion.hold_s``, confidence decaying;
- ``disagree`` the laser and the camera disagree wildly (scale beyond ``fusion.max_scale_error`` or a
               jump past the gate): the held estimate is used while young, else nothing;
- ``unfused``  no usable estimate (never had one, hold expired, fusion disabled): depth passes through
               unchanged with scale 1.

Coordinates follow companion/frame.py: camera x right, y down, z forward; body FRD; mount yaw, pitch,
roll applied in that order; vehicle attitude aerospace roll/pitch (yaw is irrelevant to a level plane).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .config import CameraConfig, FusionConfig, RangefinderConfig
from .frame import Attitude, DepthFrame, Intrinsics, Mount, RangeSample

STATES = ("fused", "holding", "disagree", "unfused")

GATE = 0.08                 # relative jump from a confident filtered scale refused as a disagreement
CONFIDENT = 0.5             # the gate only applies once the filter is this confident
MAX_OFFSET_M = 0.3          # |offset| bound; a larger constant error is not a "small offset"
FIT_SAMPLES = 12000         # pixels used by the robust fit (strided subsample)
MIN_GROUND_PX = 40          # fewer ground inliers than this: no estimate on this frame
OFFSET_MIN_SPREAD = 0.35    # fit an offset only when the inliers' Z_pred span (p90-p10)/median >= this
FORWARD_WINDOW_PX = 3       # half size of the window around the forward beam's pixel
NEAR_FIELD_MIN_M = 6.0      # ground pixels are used out to max(this, NEAR_FIELD_FACTOR x the nearest)
NEAR_FIELD_FACTOR = 3.0
RANGE_HISTORY = 16          # laser samples kept to interpolate to the frame's capture time


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Camera optical axes expressed in the body frame for a zero mount: x_cam = right (body y),
# y_cam = down (body z), z_cam = forward (body x).
_CAM_TO_BODY_ZERO = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def body_from_camera(mount: Mount) -> np.ndarray:
    """3x3 rotation taking camera-frame vectors to the body (FRD) frame."""
    r = (rot_z(math.radians(mount.yaw_deg)) @ rot_y(math.radians(mount.pitch_deg))
         @ rot_x(math.radians(mount.roll_deg)))
    return r @ _CAM_TO_BODY_ZERO


def level_from_body(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """3x3 rotation taking body vectors to a yaw-free level frame (x forward, z down)."""
    return rot_y(pitch_rad) @ rot_x(roll_rad)


def ground_plane_camera(range_m: float, roll_rad: float, pitch_rad: float, laser_pos_b: np.ndarray,
                        mount: Mount) -> tuple[np.ndarray, float]:
    """Level ground seen by a downward laser, as ``(n_cam, d_m)`` with ``n_cam . X_cam = d_m``.

    ``n_cam`` is the unit down-normal in the camera frame, ``d_m`` the camera's height above the
    ground along it (positive when the camera is above the ground).
    """
    n_b = level_from_body(roll_rad, pitch_rad).T @ np.array([0.0, 0.0, 1.0])
    hit_b = laser_pos_b + range_m * np.array([0.0, 0.0, 1.0])
    cam_b = np.array([mount.x_m, mount.y_m, mount.z_m])
    r_bc = body_from_camera(mount)
    return r_bc.T @ n_b, float(n_b @ hit_b - n_b @ cam_b)


def predicted_ground_depth(n_cam: np.ndarray, d_m: float, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """Z of the plane ``n . X = d`` along normalised rays ``(xn, yn, 1)``; NaN where a ray misses it."""
    denom = n_cam[0] * xn + n_cam[1] * yn + n_cam[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.float32(d_m) / denom.astype(np.float32)
    z[~(denom > 1e-6)] = np.nan
    return z


@dataclass(frozen=True)
class FusionResult:
    """What fusion made of one frame.

    ``frame`` carries the corrected depth (the input frame untouched when nothing was applied);
    ``scale``/``offset_m`` are what was applied (``(Z - offset_m) / scale``; 1 and 0 = nothing);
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


@dataclass
class _Estimate:
    scale: float
    offset_m: float
    confidence: float
    t_s: float                          # when it was last confirmed by a good raw estimate


@dataclass
class _Raw:
    scale: float
    offset_m: float
    quality: float                      # (0, 1]
    inliers: int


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
        self._rays_key = None
        self._rays: tuple[np.ndarray, np.ndarray] | None = None
        self.counts = {s: 0 for s in STATES}

    def reset(self) -> None:
        self._est, self._last_t_s = None, None
        self._ranges.clear()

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
        if problem is None:
            if self.rcfg.orientation == "down":
                z_pred_full = self._ground_depth(frame.mount, intr, range_m, roll, pitch, h, w)
                raw = self._fit_ground(depth, z_pred_full)
            else:
                raw = self._fit_forward(depth, frame.mount, intr, range_m)
            if raw is None:
                problem = "ground not in view" if self.rcfg.orientation == "down" else "beam not measured"
            else:
                inliers = raw.inliers

        state, reason = self._advance(raw, problem, now_s)
        est = self._applied(now_s)
        mask = no_ground
        if z_pred_full is not None:
            mask = self._ground_mask(depth, z_pred_full, est)
        return self._finish(frame, est, state, reason, mask, raw, inliers)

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

    def _ground_depth(self, mount: Mount, intr: Intrinsics, range_m: float, roll: float, pitch: float,
                      h: int, w: int) -> np.ndarray | None:
        n_cam, d_m = ground_plane_camera(range_m, roll, pitch, self.laser_pos_b, mount)
        if not d_m > 0.0:
            return None
        xn, yn = self._normalised_rays(intr, h, w)
        return predicted_ground_depth(n_cam, d_m, xn, yn)

    def _fit_ground(self, depth: np.ndarray, z_pred: np.ndarray | None) -> _Raw | None:
        if z_pred is None:
            return None
        h, w = depth.shape
        stride = max(1, int(math.sqrt(h * w / FIT_SAMPLES)))
        zm = depth[::stride, ::stride].ravel()
        zp = z_pred[::stride, ::stride].ravel()
        ok = (np.isfinite(zm) & np.isfinite(zp) & (zm > self.min_depth_m) & (zm < self.max_depth_m)
              & (zp > self.min_depth_m) & (zp < self.max_depth_m))
        zm, zp = zm[ok].astype(np.float64), zp[ok].astype(np.float64)
        if zm.size < MIN_GROUND_PX:
            return None
        # Far ground is noisy (sigma ~ Z^2) and mixes with the bases of walls: keep the near field.
        near = zp <= max(NEAR_FIELD_MIN_M, NEAR_FIELD_FACTOR * float(np.min(zp)))
        zm, zp = zm[near], zp[near]
        # Stereo noise grows with Z^2: weight far pixels down (sigma ~ Z^2, floored at 1 m).
        sig = np.maximum(zp, 1.0) ** 2
        lr = np.log(zm / zp)
        band = math.log(1.0 + self.cfg.max_scale_error) + 0.05
        keep = np.abs(lr) <= band
        if keep.sum() < MIN_GROUND_PX:
            return None
        zm, zp, sig, lr = zm[keep], zp[keep], sig[keep], lr[keep]
        # Mode of the ratio: ground dominates; obstacles (ratio < mode) and mismatches spread out.
        bins = np.arange(-band, band + 0.005, 0.005)
        hist, edges = np.histogram(lr, bins=bins, weights=1.0 / sig)
        hist = np.convolve(hist, np.ones(5) / 5.0, mode="same")
        k = int(np.argmax(hist))
        scale = math.exp(0.5 * (edges[k] + edges[k + 1]))
        offset = 0.0
        spread_px = (np.percentile(zp, 90) - np.percentile(zp, 10)) / max(np.median(zp), 1e-6)
        fit_offset = spread_px >= OFFSET_MIN_SPREAD
        # IRLS, Tukey biweight on residuals normalised by the Z^2 noise model and a robust sigma.
        s_n = 0.03
        wts = np.ones_like(zm)
        for _ in range(8):
            r = (zm - (scale * zp + offset)) / sig
            mad = float(np.median(np.abs(r[wts > 0]))) if np.any(wts > 0) else 0.0
            s_n = max(1.4826 * mad, 0.004)
            # Symmetric on purpose: a tighter cut below (obstacles are closer than the ground) biased
            # the scale by truncating the noise more than it removed obstacles.
            u = r / (4.685 * s_n)
            wts = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0) / sig ** 2
            if np.count_nonzero(wts) < MIN_GROUND_PX:
                return None
            if fit_offset:
                a = np.stack([zp, np.ones_like(zp)], axis=1)
                aw = a * wts[:, None]
                sol = np.linalg.lstsq(aw.T @ a, aw.T @ zm, rcond=None)[0]
                scale, offset = float(sol[0]), float(np.clip(sol[1], -MAX_OFFSET_M, MAX_OFFSET_M))
                if sol[1] != offset:  # offset hit its bound: refit the scale alone with it fixed
                    scale = float(np.sum(wts * zp * (zm - offset)) / np.sum(wts * zp * zp))
            else:
                scale = float(np.sum(wts * zp * zm) / np.sum(wts * zp * zp))
            if not (math.isfinite(scale) and scale > 0):
                return None
        inl = int(np.count_nonzero(wts))
        # Quality: enough inliers, and a tight fit (s_n is the residual scale per metre^2 of depth).
        n_q = min(1.0, inl / 400.0)
        spread_q = min(1.0, max(0.2, 0.02 / s_n))
        return _Raw(scale, offset, max(0.05, n_q * spread_q), inl)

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
        q = (vals.size / win.size) * (1.0 - spread / 0.05)
        return _Raw(z_meas / float(x_c[2]), 0.0, max(0.05, q), int(vals.size))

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
        if est is not None and est.confidence >= CONFIDENT and abs(raw.scale / est.scale - 1.0) > GATE:
            return "disagree", f"scale jumped from {est.scale:.3f} to {raw.scale:.3f}"
        if est is None:
            # Taken directly (fast acquisition) but with low confidence, so that the jump gate only
            # protects an estimate that several frames have confirmed.
            self._est = _Estimate(raw.scale, raw.offset_m, raw.quality * 0.25, now_s)
        else:
            alpha = (1.0 - math.exp(-dt / self.cfg.smoothing_s)) * raw.quality if dt > 0 else 0.0
            est.scale += alpha * (raw.scale - est.scale)
            est.offset_m += alpha * (raw.offset_m - est.offset_m)
            beta = 1.0 - math.exp(-dt / self.cfg.smoothing_s) if dt > 0 else 0.0
            est.confidence += beta * (raw.quality - est.confidence)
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
        return _Estimate(est.scale, est.offset_m, est.confidence * decay, est.t_s)

    def _ground_mask(self, depth: np.ndarray, z_pred: np.ndarray, est: _Estimate | None) -> np.ndarray:
        scale, offset = (est.scale, est.offset_m) if est is not None else (1.0, 0.0)
        with np.errstate(invalid="ignore"):
            z = (depth - np.float32(offset)) / np.float32(scale)
            tol = np.float32(0.05) + np.float32(0.04) * z_pred + np.float32(0.004) * z_pred * z_pred
            if est is None:   # uncorrected: the scale error itself widens the band
                tol = tol + np.float32(self.cfg.max_scale_error) * z_pred
            return np.abs(z - z_pred) <= tol    # NaN compares False: unknown is never "ground"

    def _finish(self, frame: DepthFrame, est: _Estimate | None, state: str, reason: str, mask: np.ndarray,
                raw: _Raw | None, inliers: int) -> FusionResult:
        self.counts[state] += 1
        raw_scale = raw.scale if raw is not None else None
        if est is None:
            return FusionResult(frame, 1.0, 0.0, state, mask, 0.0, reason, raw_scale, inliers)
        depth = np.asarray(frame.depth_m, dtype=np.float32)
        with np.errstate(invalid="ignore"):
            # inf stays inf, NaN stays NaN; finite values are corrected.
            out = ((depth - np.float32(est.offset_m)) / np.float32(est.scale)).astype(np.float32)
        inf = np.isinf(depth)
        out[inf] = depth[inf]
        out[np.isfinite(out) & (out <= 0)] = -np.inf   # below the offset: closer than measurable
        return FusionResult(frame.with_depth(out), est.scale, float(est.confidence), state, mask,
                            est.offset_m, reason, raw_scale, inliers)


__all__ = ["ScaleFusion", "FusionResult", "STATES", "body_from_camera", "level_from_body",
           "ground_plane_camera", "predicted_ground_depth"]
