"""The scale filter: one frame's fit after another combined into the estimate of (scale, offset), a
Kalman filter in information form (companion/fusion/__init__.py has the model)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import FusionConfig
from .ground import MAX_OFFSET_M, FrameFit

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
MAX_FRAME_SCATTER = 0.05   # frames' ground depth scattering more than this (RMS, relative, over
                            # SPREAD_TIME_S) is no calibration: measured 1.1-1.4 % at 3-300 lux, 10-20 %
                            # at 1 lux and below, where the ground read 8-10 % short and the correction
                            # would have put every obstacle that much farther


def _confidence(var_scale: float) -> float:
    return float(min(1.0, max(0.0, 1.0 - math.sqrt(max(var_scale, 0.0)) / CONF_SIGMA)))


def _frame_divisor(raw: FrameFit, inflation: float) -> float:
    """What a fit's information is divided by: the learned inflation, or more where that would make the
    frame's depth at the ground's centre better known than FRAME_FLOOR."""
    return max(inflation, (FRAME_FLOOR * raw.ref_pred_m) ** 2 / max(raw.ref_var_m2, 1e-12))


@dataclass
class Estimate:
    """The filtered (scale, offset) and what it is worth."""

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


class ScaleFilter:
    """The estimate of (scale, offset) from frame after frame of fits, and the frames' scatter. Each frame
    :meth:`advance` moves time on; :meth:`combine` then takes that frame's fit, if it has one."""

    def __init__(self, cfg: FusionConfig):
        self.cfg = cfg
        self.est: Estimate | None = None
        self.last_t_s: float | None = None
        self.scatter2 = FRAME_FLOOR ** 2     # frame-to-frame relative scatter at the ground's centre, squared

    def reset(self) -> None:
        self.est, self.last_t_s = None, None
        self.scatter2 = FRAME_FLOOR ** 2

    @property
    def scatter(self) -> float:
        """The frames' relative scatter at the ground's centre (RMS over SPREAD_TIME_S)."""
        return math.sqrt(self.scatter2)

    def advance(self, now_s: float) -> float:
        """Time moves on to ``now_s``: the seconds since the last frame; an estimate held longer than
        ``fusion.hold_s`` is forgotten."""
        dt = 0.0 if self.last_t_s is None else max(0.0, now_s - self.last_t_s)
        self.last_t_s = now_s
        if self.est is not None and now_s - self.est.t_s > self.cfg.hold_s:
            self.est = None           # held too long: forget it, re-acquire from scratch
        return dt

    def combine(self, raw: FrameFit, dt: float, now_s: float) -> str | None:
        """Combine this frame's fit (``dt`` after the last frame) into the estimate; None when taken, else
        why it was refused (a jump from a confident estimate)."""
        est = self.est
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
            self.est = Estimate(float(x[0]), float(np.clip(x[1], -MAX_OFFSET_M, MAX_OFFSET_M)), 0.0, now_s, cov)
            self.est.confidence = _confidence(self.est.var_scale)
            return None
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
        self.scatter2 += beta * (rel * rel - self.scatter2)
        gate = max(GATE, 4.0 * math.sqrt(var_pred + var_meas) / max(pred, 1e-6))
        if est.confidence >= CONFIDENT and abs(innov) > gate * pred:
            return (f"scale jumped from {est.scale:.3f} to "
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
        return None

    def applied(self, now_s: float) -> Estimate | None:
        """The estimate to apply now, with confidence decayed by its age (None: nothing)."""
        est = self.est
        if est is None:
            return None
        age = now_s - est.t_s
        if age > self.cfg.hold_s:
            return None
        decay = 1.0 if age <= 0 else max(0.0, 1.0 - age / max(self.cfg.hold_s, 1e-6))
        return Estimate(est.scale, est.offset_m, est.confidence * decay, est.t_s, fits=est.fits,
                        confirmed=est.confirmed)
