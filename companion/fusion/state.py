"""ScaleFusion: the health states over the ground fit and the scale filter, and the corrected depth."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..config import CameraConfig, FusionConfig, RangefinderConfig
from ..frame import Attitude, DepthFrame, RangeSample, body_from_camera, level_from_body
from .ground import LEVEL_DOWN, FrameFit, GroundFit, ground_plane_camera, laser_hit_camera, predicted_ground_depth
from .scale import MAX_FRAME_SCATTER, Estimate, ScaleFilter

STATES = ("fused", "holding", "disagree", "unfused")
RANGE_HISTORY = 16          # laser samples kept to interpolate to the frame's capture time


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


class ScaleFusion:
    """Depth-scale correction against the laser. ``update`` is pure apart from the filter state.

    ``ScaleFusion(fusion_cfg, rangefinder_cfg, camera_cfg=None)``; the camera mount and intrinsics
    come from each frame, ``camera_cfg`` only bounds the depths considered (min/max_depth_m). Each frame
    the ground fit (``ground``, a :class:`GroundFit`) measures the scale, the scale filter (``filter``, a
    :class:`ScaleFilter`) combines it, and this class decides the health state and what is applied.
    """

    def __init__(self, fusion_cfg: FusionConfig, rangefinder_cfg: RangefinderConfig,
                 camera_cfg: CameraConfig | None = None):
        self.cfg = fusion_cfg
        self.rcfg = rangefinder_cfg
        cam = camera_cfg or CameraConfig()
        self.min_depth_m, self.max_depth_m = cam.min_depth_m, cam.max_depth_m
        self.laser_pos_b = np.array([rangefinder_cfg.mount_x_m, rangefinder_cfg.mount_y_m,
                                     rangefinder_cfg.mount_z_m])
        self.ground = GroundFit(self.min_depth_m, self.max_depth_m, fusion_cfg.max_scale_error, self.laser_pos_b)
        self.filter = ScaleFilter(fusion_cfg)
        self._ranges: deque[RangeSample] = deque(maxlen=RANGE_HISTORY)
        self._too_noisy = False               # the scatter gate is closed (hysteresis)
        self.counts = {s: 0 for s in STATES}
        self.last_tilt_deg: float | None = None   # ground tilt from level found on the last frame (None: no fit)
        self._scratch_bufs: list[np.ndarray] | None = None
        # fusion.fit_hz: between two ground fits a frame reuses the last fit's outcome and slope.
        self._fit_t_s: float | None = None            # capture time of the last ground fit attempted
        self._fit_outcome: tuple[str, str] = ("unfused", "no estimate")   # (state, reason) it gave
        self._ground_n_level = LEVEL_DOWN                 # the ground normal it used (levelled frame)
        self._last_ground: tuple = (None, None)           # (predicted ground, estimate) of the last frame

    def reset(self) -> None:
        self.filter.reset()
        self._last_ground = (None, None)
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
        self.last_tilt_deg = ground_problem = None
        between_fits = fitted = False
        if problem is None:
            if self.rcfg.orientation == "down":
                between_fits = self._between_fits(frame.t_s)
                n_level = self._ground_n_level if between_fits else LEVEL_DOWN
                n_cam, d_m = ground_plane_camera(range_m, roll, pitch, self.laser_pos_b, frame.mount, n_level)
                if d_m > 0.0:
                    xn, yn = self.ground.rays(intr, h, w)
                    # The plane through the laser's spot, every pixel: the fit reads its own grid from it,
                    # and it is the ground mask's unless the fit turns the plane.
                    z_pred_full = predicted_ground_depth(n_cam, d_m, xn, yn, out=self._scratch((h, w))[3])
                    if not between_fits:
                        hit_c = laser_hit_camera(range_m, self.laser_pos_b, frame.mount)
                        level_n = n_cam
                        held = self.filter.est
                        raw, (n_cam, d_m) = self.ground.fit(depth, xn, yn, n_cam, d_m, hit_c, z_pred_full,
                                                            held.offset_m if held is not None else 0.0)
                        self.last_tilt_deg, ground_problem = self.ground.tilt_deg, self.ground.problem
                        fitted = True
                        # The slope found, kept in the levelled frame for the frames until the next fit.
                        self._ground_n_level = LEVEL_DOWN if n_cam is level_n else (
                            level_from_body(roll, pitch) @ body_from_camera(frame.mount) @ n_cam)
                        if n_cam is not level_n:
                            z_pred_full = predicted_ground_depth(n_cam, d_m, xn, yn, out=z_pred_full)
                elif between_fits:
                    between_fits = False          # the plane is behind the camera now: say why, as a fit would
            else:
                raw = self.ground.fit_forward(depth, frame.mount, intr, range_m)
            if raw is None and not between_fits:
                problem = (ground_problem or "ground not in view") if self.rcfg.orientation == "down" \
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
        est = self.filter.applied(now_s)
        if between_fits and est is None and state in ("fused", "holding"):
            state, reason = "unfused", "no estimate"     # the held estimate ran out since that fit
        scatter = self.filter.scatter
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
        if hz <= 0.0 or self._fit_t_s is None or self.filter.est is None:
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

    # --- filter and health ------------------------------------------------------------------
    def _advance(self, raw: FrameFit | None, problem: str | None, now_s: float) -> tuple[str, str]:
        """The filter's step on this frame's fit (None: ``problem`` says why there is none): (state, reason)."""
        dt = self.filter.advance(now_s)
        if raw is None:
            return ("holding" if self.filter.est is not None else "unfused"), problem or "no estimate"
        if abs(raw.scale - 1.0) > self.cfg.max_scale_error:
            return "disagree", (f"laser and camera disagree: scale {raw.scale:.3f} beyond "
                                f"{self.cfg.max_scale_error:.2f}")
        refused = self.filter.combine(raw, dt, now_s)
        if refused is not None:
            return "disagree", refused
        return "fused", "laser fresh"

    def _reads_farther(self, est: Estimate) -> bool:
        """Would applying ``est`` put any depth in the camera's range farther than measured?
        (Z - offset) / scale - Z is linear in Z, so the two ends of the range decide."""
        return any((z - est.offset_m) / est.scale > z * (1.0 + 1e-6) for z in (self.min_depth_m, self.max_depth_m))

    def _scratch(self, shape: tuple[int, int]) -> list[np.ndarray]:
        """Four float32 images reused from frame to frame: the predicted ground and the mask's passes."""
        if self._scratch_bufs is None or self._scratch_bufs[0].shape != shape:
            self._scratch_bufs = [np.empty(shape, np.float32) for _ in range(4)]
        return self._scratch_bufs

    def _ground_mask(self, depth: np.ndarray, z_pred: np.ndarray, est: Estimate | None) -> np.ndarray:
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

    def _finish(self, frame: DepthFrame, est: Estimate | None, state: str, reason: str, mask: np.ndarray,
                raw: FrameFit | None, inliers: int, nearer_only: bool = False) -> FusionResult:
        self.counts[state] += 1
        raw_scale = raw.scale if raw is not None else None
        if est is None:
            return FusionResult(frame, 1.0, 0.0, state, mask, 0.0, reason, raw_scale, inliers)
        out = correct_depth(frame.depth_m, est.scale, est.offset_m, nearer_only)
        return FusionResult(frame.with_depth(out), est.scale, float(est.confidence), state, mask,
                            est.offset_m, reason, raw_scale, inliers, nearer_only, applied=True)
