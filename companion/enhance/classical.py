"""Classical enhancers: the baselines every learned model has to beat.

All work on one DepthFrame and return a new one; NaN stays "unknown", the sources' -inf / +inf
(too close / too far) pass through untouched, and every filled pixel carries a confidence (pixels
below ``EnhancerConfig.confidence_min`` come back NaN).

- ``none``        the input, unchanged.
- ``fill-guided`` hole filling by normalised convolution at growing scales, then a joint bilateral
                  filter in inverse depth whose range weights come from the grey image (edge-aware),
                  with outliers against the local median removed first.
- ``temporal``    a per-pixel running mean over up to N frames (inverse depth) of the measurements
                  that agree with it; one that disagrees replaces it at once; short holes bridged;
                  reset on a size change, a time jump or ``reset()``.
- ``photometric`` the study's first approach done soundly: the SAME denoising and CLAHE applied to
                  both images (so left/right correspondence is kept), then SGBM again.
- ``consensus``   each measurement averaged with the neighbours within 10 % or 1.5 px of disparity
                  of it (outliers left as measured), and a hole filled only where its 5x5
                  neighbourhood is measured and flat and no depth edge is near, with the nearest
                  value there; while the vehicle is known still, ``temporal`` first; and, where
                  the attitude says which way is down, the holes left on the ground filled from
                  the ground plane the measurements show.
"""

from __future__ import annotations

import functools
import math
import cv2
import numpy as np

from companion.config import EnhancerConfig
from companion.errors import ConfigError
from companion.enhance.ground import CONFIDENCE as GROUND_CONFIDENCE, fit_ground, ground_step
from companion.frame import DepthFrame
from companion.stereo import match_depth, zed_params


_TINY = float(np.finfo(np.float32).smallest_subnormal)   # cv2.inRange(d, _TINY, _FLT_MAX): finite and > 0
_FLT_MAX = float(np.finfo(np.float32).max)


@functools.lru_cache(maxsize=8)
def _ones(shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
    """A read-only array of ones, the source of masked copies (cv2.copyTo), made once per size."""
    a = np.ones(shape, dtype)
    a.flags.writeable = False
    return a


def finite_mask(depth_m: np.ndarray) -> np.ndarray:
    """True where the depth is a real measurement (finite and > 0)."""
    return np.isfinite(depth_m) & (depth_m > 0)


def finish(frame: DepthFrame, depth_m: np.ndarray, confidence: np.ndarray, cfg: EnhancerConfig) -> DepthFrame:
    """Apply the confidence threshold and put the input's +-inf back; returns the new frame."""
    out = depth_m.astype(np.float32, copy=True)
    conf = np.clip(np.nan_to_num(confidence.astype(np.float32), nan=0.0), 0.0, 1.0)
    out[(conf < cfg.confidence_min) | ~np.isfinite(out) | (out <= 0)] = np.nan
    inf = np.isinf(frame.depth_m)
    out[inf] = frame.depth_m[inf]
    conf[~np.isfinite(out)] = 0.0
    conf[inf] = 1.0
    return frame.with_depth(out, conf)


class NoEnhancer:
    """``none``: the raw depth, as measured."""

    name = "none"

    def __init__(self, cfg: EnhancerConfig | None = None) -> None:
        self.cfg = cfg or EnhancerConfig()

    def enhance(self, frame: DepthFrame) -> DepthFrame:
        return frame

    def reset(self) -> None:
        pass


def normalized_fill(q: np.ndarray, m: np.ndarray, sizes=(5, 11, 21, 41),
                    weights=(1.0, 0.85, 0.65, 0.45)) -> tuple[np.ndarray, np.ndarray]:
    """Fill holes of q (float32 HxW, 0 where m == 0) by box-filtered normalised convolution.

    Each hole pixel takes the mean of valid neighbours at the smallest window holding at least 10 %
    valid pixels; its confidence is that window's weight (smaller window = more support).
    Returns (filled q, confidence); measured pixels keep their value and confidence 1.
    """
    out = np.where(m, q, 0).astype(np.float32)
    conf = m.astype(np.float32)
    todo = ~m
    mf = m.astype(np.float32)
    qm = (q * mf).astype(np.float32)
    for size, w in zip(sizes, weights):
        if not todo.any():
            break
        num = cv2.boxFilter(qm, -1, (size, size), normalize=True, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(mf, -1, (size, size), normalize=True, borderType=cv2.BORDER_CONSTANT)
        ok = todo & (den >= 0.10)
        out[ok] = num[ok] / den[ok]
        conf[ok] = w * np.minimum(1.0, den[ok] / 0.25)
        todo &= ~ok
    return out, conf


def joint_bilateral(q: np.ndarray, valid: np.ndarray, grey: np.ndarray, radius: int = 2, step: int = 2,
                    sigma_grey: float = 12.0, sigma_rel: float = 0.08) -> np.ndarray:
    """Edge-aware smoothing of q: weights from grey similarity and from q's own relative agreement."""
    h, w = q.shape
    pad = radius * step
    qp = cv2.copyMakeBorder(q, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
    vp = cv2.copyMakeBorder(valid.astype(np.float32), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    gp = cv2.copyMakeBorder(grey.astype(np.float32), pad, pad, pad, pad, cv2.BORDER_REPLICATE)
    g0 = grey.astype(np.float32)
    num = np.zeros_like(q)
    den = np.zeros_like(q)
    inv_g = -1.0 / (2 * sigma_grey ** 2)
    inv_r = -1.0 / (2 * sigma_rel ** 2)
    qsafe = np.maximum(q, 1e-6)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            ys, xs = pad + dy * step, pad + dx * step
            qn = qp[ys:ys + h, xs:xs + w]
            vn = vp[ys:ys + h, xs:xs + w]
            gn = gp[ys:ys + h, xs:xs + w]
            spatial = math.exp(-(dx * dx + dy * dy) / (2.0 * radius * radius))
            wgt = spatial * vn * np.exp(inv_g * (gn - g0) ** 2) * np.exp(inv_r * ((qn - q) / qsafe) ** 2)
            num += wgt * qn
            den += wgt
    return np.where(den > 1e-6, num / np.maximum(den, 1e-6), q).astype(np.float32)


def remove_outliers(q: np.ndarray, m: np.ndarray, size: int = 7, rel: float = 0.15) -> np.ndarray:
    """Mask of measurements kept: those within ``rel`` of the median of valid neighbours.

    The median is taken on the 8-bit-quantised log of q over valid pixels only (cv2.medianBlur).
    """
    if not m.any():
        return m
    logq = np.log(np.where(m, q, 1.0))
    lo, hi = float(logq[m].min()), float(logq[m].max())
    span = max(hi - lo, 1e-6)
    code = np.where(m, 1 + np.round((logq - lo) / span * 253), 0).astype(np.uint8)
    med = cv2.medianBlur(code, size).astype(np.float32)
    med_logq = lo + (med - 1) / 253 * span
    keep = m & (med > 0) & (np.abs(logq - med_logq) <= math.log1p(rel) + span / 253)
    # Isolated valid pixels whose neighbourhood median is a hole are kept only if support exists.
    return keep


class FillGuided:
    """``fill-guided``: outlier removal, normalised-convolution hole filling, grey-guided bilateral filter."""

    name = "fill-guided"

    def __init__(self, cfg: EnhancerConfig | None = None) -> None:
        self.cfg = cfg or EnhancerConfig()

    def enhance(self, frame: DepthFrame) -> DepthFrame:
        d = frame.depth_m
        m = finite_mask(d)
        q = np.where(m, 1.0 / np.where(m, d, 1.0), 0.0).astype(np.float32)
        m = remove_outliers(q, m)
        q = np.where(m, q, 0.0).astype(np.float32)
        filled, conf = normalized_fill(q, m)
        has = conf > 0
        if frame.left_grey is not None:
            filled = joint_bilateral(filled, has, frame.left_grey)
        with np.errstate(divide="ignore"):
            depth = np.where(has, 1.0 / np.maximum(filled, 1e-6), np.nan).astype(np.float32)
        return finish(frame, depth, conf, self.cfg)

    def reset(self) -> None:
        pass


class Temporal:
    """``temporal``: a recursive per-pixel filter over the last N frames, in inverse depth.

    A measurement that agrees with the pixel's running estimate (within ``rel``) is averaged into
    it (up to N frames: noise falls as 1/sqrt(n)); one that disagrees replaces it at once, so a new
    obstacle is never delayed. Each missing frame takes one off a pixel's count of agreeing frames,
    and a hole keeps the running estimate while that count is still at least two: a pixel needs three
    agreeing frames before a one-frame hole is bridged, and is bridged for at most N - 2 frames
    (stale by that much when the camera moves). O(1) per frame.
    """

    name = "temporal"

    def __init__(self, cfg: EnhancerConfig | None = None, max_gap_s: float = 0.5, rel: float = 0.05) -> None:
        self.cfg = cfg or EnhancerConfig()
        self.max_gap_s = max_gap_s
        self.rel = rel
        self.reset()

    def reset(self) -> None:
        self._q: np.ndarray | None = None      # running inverse depth (meaningful where _n > 0)
        self._n: np.ndarray | None = None      # agreeing frames behind it (uint8, decays in holes)
        self._last_t: float | None = None

    def enhance(self, frame: DepthFrame) -> DepthFrame:
        depth, conf, _measured = self.step(frame)
        return frame.with_depth(depth, conf)

    def _tables(self, n_max: int) -> tuple[np.ndarray, np.ndarray]:
        """Per count of agreeing frames k (0..255): a hole's confidence, and 255 where it is kept."""
        key = (n_max, self.cfg.confidence_min)
        if getattr(self, "_lut_key", None) != key:
            k = np.arange(256, dtype=np.float32)
            conf = np.clip(np.where(k >= 1, k / np.float32(n_max) + 0.5 * (k >= 2), 0.0).astype(np.float32), 0, 1)
            keep = (k >= 1) & ~(conf < self.cfg.confidence_min)
            self._luts, self._lut_key = (conf, np.where(keep, 255, 0).astype(np.uint8)), key
        return self._luts

    def _update(self, d: np.ndarray, mu8: np.ndarray, n_max: int) -> np.ndarray:
        """One frame into the running estimate, in whole-image OpenCV passes (the per-pixel numpy
        version took 9.5 ms at 640x360, this ~1.5 ms, to the bit the same). Returns 1 / the estimate."""
        qs, ns = self._q, self._n
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.float32(1.0) / d
            diff = cv2.absdiff(q, qs)
        tol = qs * np.float32(self.rel)
        agree = cv2.compare(diff, tol, cv2.CMP_LE)               # NaN never compares: no estimate, no agree
        cv2.bitwise_and(agree, mu8, dst=agree)
        cv2.bitwise_and(agree, cv2.compare(ns, 0, cv2.CMP_GT), dst=agree)
        new = cv2.bitwise_and(mu8, cv2.bitwise_not(agree))
        ns_a = cv2.min(cv2.add(ns, 1), n_max)                    # >= 1: the old max(., 1) changes nothing
        with np.errstate(invalid="ignore", over="ignore"):
            upd = q - qs
            upd /= ns_a.astype(np.float32)
            upd += qs
        cv2.subtract(ns, 1, dst=ns)                               # every pixel ages ...
        cv2.copyTo(ns_a, agree, ns)                               # ... an agreeing one counts up,
        cv2.copyTo(_ones(ns.shape, np.uint8), new, ns)       # a new one starts again
        cv2.copyTo(upd, agree, qs)
        cv2.copyTo(q, new, qs)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.float32(1.0) / qs

    def step(self, frame: DepthFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame: (depth, confidence, measured: uint8 255 where the input measured). The depth
        is what ``finish`` would return (confidence below ``confidence_min`` NaN, +-inf passed)."""
        d = np.ascontiguousarray(frame.depth_m, dtype=np.float32)
        if (self._q is not None and self._q.shape != d.shape) or (
                self._last_t is not None and not (0.0 <= frame.t_s - self._last_t <= self.max_gap_s)):
            self.reset()
        self._last_t = frame.t_s
        n_max = int(self.cfg.temporal_frames)
        mu8 = cv2.inRange(d, _TINY, _FLT_MAX)                  # 255 = measured (finite, > 0)
        if self._q is None:
            with np.errstate(divide="ignore", invalid="ignore"):
                q = np.float32(1.0) / d
            self._q = np.full(d.shape, np.nan, np.float32)
            cv2.copyTo(q, mu8, self._q)
            self._n = cv2.min(mu8, 1)                           # agreeing frames behind the estimate
            depth = np.full(d.shape, np.nan, np.float32)
            cv2.copyTo(d, mu8, depth)
        else:
            depth = self._update(d, mu8, n_max)
        # confidence: 1 measured; a hole with k agreeing frames behind it k / N + 0.5 (k >= 2), else
        # nothing (so a hole is bridged from three agreeing frames on, for at most N - 2 frames). Per k
        # from a table: the threshold is then applied exactly as ``finish`` applies it.
        conf_lut, valid_lut = self._tables(n_max)
        conf = cv2.LUT(self._n, conf_lut)
        valid = cv2.LUT(self._n, valid_lut)
        cv2.copyTo(_ones(d.shape), mu8, conf)
        cv2.bitwise_or(valid, mu8, dst=valid)
        cv2.bitwise_and(valid, cv2.inRange(depth, _TINY, _FLT_MAX), dst=valid)
        out = np.full(d.shape, np.nan, np.float32)
        cv2.copyTo(depth, valid, out)
        conf_out = np.zeros(d.shape, np.float32)
        cv2.copyTo(conf, valid, conf_out)
        inf = cv2.compare(cv2.absdiff(d, 0.0), math.inf, cv2.CMP_EQ)   # too close / too far pass through
        cv2.copyTo(d, inf, out)
        cv2.copyTo(_ones(d.shape), inf, conf_out)
        return out, conf_out, mu8



class Photometric:
    """``photometric``: denoise + CLAHE, identical on both images, then SGBM again.

    The disparity search range comes from the frame's own valid depth (1st–99th percentile, with a
    margin), or from the camera's 0.3–20 m when the frame has none. Needs ``left_grey``/``right_grey``.
    """

    name = "photometric"

    def __init__(self, cfg: EnhancerConfig | None = None, min_depth_m: float = 0.3,
                 max_depth_m: float = 20.0) -> None:
        self.cfg = cfg or EnhancerConfig()
        self.min_depth_m = min_depth_m
        self.max_depth_m = max_depth_m
        self._clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))

    def reset(self) -> None:
        pass

    def improve(self, image_u8: np.ndarray, noise_h: float) -> np.ndarray:
        """The one photometric transform, applied identically to left and right."""
        den = cv2.fastNlMeansDenoising(image_u8, None, h=noise_h, templateWindowSize=5, searchWindowSize=13)
        return self._clahe.apply(den)

    def enhance(self, frame: DepthFrame) -> DepthFrame:
        if frame.left_grey is None or frame.right_grey is None:
            raise ConfigError("enhancer 'photometric' needs the left and right images, and this depth "
                              "source does not provide them (choose another enhancer.name)")
        k = frame.intrinsics
        fb = k.fx * k.baseline_m
        m = finite_mask(frame.depth_m)
        if m.sum() > 100:
            disp = fb / frame.depth_m[m]
            lo, hi = np.percentile(disp, [1, 99])
            lo, hi = max(0.0, lo * 0.8 - 4), hi * 1.2 + 4
        else:
            lo, hi = fb / self.max_depth_m, fb / self.min_depth_m
        min_disp = int(math.floor(lo))
        num = int(min(256, math.ceil((hi - min_disp) / 16.0) * 16))
        # Noise strength from the left image's high-frequency content (MAD of a Laplacian).
        lap = cv2.Laplacian(frame.left_grey, cv2.CV_32F)
        sigma = float(np.median(np.abs(lap - np.median(lap)))) * 1.4826 / math.sqrt(20.0)
        h = float(np.clip(1.2 * sigma, 3.0, 30.0))
        left, right = self.improve(frame.left_grey, h), self.improve(frame.right_grey, h)
        params = zed_params(num_disparities=max(16, num), min_disparity=min_disp, min_depth_m=0.05,
                            max_depth_m=1000.0)
        depth = match_depth(left, right, k.fx, k.baseline_m, params)
        ok = finite_mask(depth)
        depth[~ok] = np.nan
        return finish(frame, depth, ok.astype(np.float32), self.cfg)


class Consensus:
    """``consensus``: smooth what agrees, fill only what is surrounded and away from depth edges.

    0. Only while the vehicle is known still (``frame.still``, set by the pipeline from its
       speed and body rate; ``enhancer.hover``): ``temporal`` first, over the last
       ``temporal_frames`` frames. Moving or unknown, it is reset and skipped.
    1. Each measurement takes the mean, in inverse depth, of the measurements of its 15x15 px that
       lie within ``rel`` of its own value or ``smooth_px`` of disparity (at range the matcher's
       noise is a fraction of a pixel, far more than ``rel``): all of them where the whole window
       agrees (a box filter), else itself and those among 32 sampled neighbours (the odd offsets in a checkerboard). Noise
       on a surface averages out, and a value on the other side of an edge (a thin pole before a
       wall, a mismatch) never enters the mean, so a measurement without agreeing neighbours is left
       exactly as measured. At range (``smooth_px`` at least ``plane_share`` of the pixel's
       disparity) a box-averaged pixel takes the value at its own position of the least-squares
       plane through the window's measurements: there the tolerance admits a span of depths, and on
       an oblique surface the measurements of a 3-lux window lie lopsided around the pixel, so their
       mean is the depth at their centroid, not at the pixel. With the sector guard on (``enhancer.guard``, the
       default) the mean is taken as it is; with the guard off it may only move a measurement
       nearer, never farther, because then nothing else keeps a sector from reading farther than
       the camera measured it (docs/models.md).
    2. A hole (NaN) is filled only where at least ``fill_min`` of its 5x5 neighbours are measured
       and the farthest of them is within ``fill_spread`` (inverse depth) or ``fill_spread_px`` of
       disparity of the nearest — a small gap inside one surface; the pixel tolerance is the
       matcher's sub-pixel noise, which dominates at range — and with the NEAREST of them; and not
       within ``EDGE_PX`` // 2 px of a depth edge (measurements in the 41x41 px around it spread by
       more than ``edge_spread`` and ``edge_spread_px``), where the low-light matcher's gross
       errors sit: foreground fattened over the background, a repeated pattern matched at the
       wrong period.
    3. Where the frame knows which way is down (``frame.down``, from the vehicle's attitude;
       ``enhancer.ground``), a hole still left takes the depth of the ground plane fitted to the
       frame's measurements, where ground is measured on all four sides of it within 20 px and
       nothing standing on the ground is near, and so does a depth within 1 px of disparity of
       that ground (the plane is less noisy than any one measurement; with the guard off only where
       the plane is nearer); and, where ground is measured around it in the same way, a depth beyond
       that ground by more than 5 % and 0.5 px of disparity takes the ground's
       (companion/enhance/ground.py). At 3 lux the matcher leaves most of a lawn or a floor
       unmeasured, and what it reads beyond the ground is a mismatch.
    Parameters were chosen on the training scenes (docs/models.md), step 3's on validation draws.
    """

    name = "consensus"
    SMOOTH_HALF_PX = 7            # 15x15 px
    FILL_PX = 5
    EDGE_PX = 41                  # = 15 + 2 * 13: tested from 15x15 extremes

    def __init__(self, cfg: EnhancerConfig | None = None, rel: float = 0.10, fill_min: int = 12,
                 fill_spread: float = 0.03, fill_spread_px: float = 0.5, edge_spread: float = 0.15,
                 edge_spread_px: float = 2.0, smooth_px: float = 1.5, plane_share: float = 0.25) -> None:
        self.cfg = cfg or EnhancerConfig()
        self.rel = rel
        self.smooth_px = smooth_px
        self.plane_share = plane_share      # math.inf: never
        self.fill_min = fill_min
        self.fill_spread = fill_spread
        self.edge_spread = edge_spread
        self.fill_spread_px = fill_spread_px
        self.edge_spread_px = edge_spread_px
        self._offsets: tuple[int, np.ndarray] | None = None      # (padded width, flat offsets)
        self._temporal = Temporal(self.cfg)                       # the hover stage (enhancer.hover)

    def reset(self) -> None:
        self._temporal.reset()

    def _flat_offsets(self, width_padded: int) -> np.ndarray:
        """Flat-index offsets, in a padded image of this width, of the neighbours the mean reads: the
        odd offsets of the 15x15 px in a checkerboard (32; all 64 measured the same on the training
        scenes, at twice the time)."""
        if self._offsets is None or self._offsets[0] != width_padded:
            steps = range(-self.SMOOTH_HALF_PX, self.SMOOTH_HALF_PX + 1, 2)
            self._offsets = (width_padded, np.array([dy * width_padded + dx for i, dy in enumerate(steps)
                                                     for j, dx in enumerate(steps) if (i + j) % 2 == 0]))
        return self._offsets[1]

    def _smooth(self, q: np.ndarray, ys: np.ndarray, xs: np.ndarray, nearer_only: bool,
                q_px: float) -> tuple[np.ndarray, np.ndarray]:
        """Range-restricted mean at the measured pixels (ys, xs); returns (new q, changed mask)."""
        r = self.SMOOTH_HALF_PX
        qp = cv2.copyMakeBorder(q, r, r, r, r, cv2.BORDER_CONSTANT, value=0.0)   # holes and border are 0:
        wp = qp.shape[1]                                                           # never within rel of a value
        flat = qp.reshape(-1)
        base = (ys + r) * wp + (xs + r)
        qc = flat[base]
        qn = flat[base[:, None] + self._flat_offsets(wp)[None, :]]          # (N, 32)
        diff = qn - qc[:, None]
        np.abs(diff, out=diff)
        tol = np.maximum(qc * np.float32(self.rel), np.float32(q_px))
        ok = diff <= tol[:, None]
        ok &= qn > 0          # a hole (0) is within px of a value at range: it must never count
        qn *= ok
        num = qn.sum(axis=1) + qc
        cnt = np.count_nonzero(ok, axis=1)
        mean = num / (cnt + 1).astype(np.float32)
        if nearer_only:
            mean = np.maximum(mean, qc)
        return mean, cnt > 0

    def _plane_at_range(self, q: np.ndarray, mu8: np.ndarray, n_meas: np.ndarray, box_mean: np.ndarray,
                        q_hi: np.ndarray, q_lo: np.ndarray, where: np.ndarray) -> None:
        """In place: at the pixels ``where``, ``box_mean`` becomes the value at the pixel of the
        least-squares plane (in inverse depth) through its 15x15 px's measurements, kept within their
        range; the mean stays where the fit is ill-posed (fewer than 4, or collinear).

        Chosen on 124 sets of 8 + 8 room/corridor views drawn like the test's (docs/models.md): 10-20 m
        AbsRel 0.1389 against 0.1445; outdoors (100 park sets) it costs 0.0005-0.0006 at 2-20 m."""
        pts = cv2.findNonZero(where)
        if pts is None:
            return
        r = self.SMOOTH_HALF_PX
        h, w = q.shape
        x0, y0, bw, bh = cv2.boundingRect(pts)
        xa, ya, xb, yb = max(x0 - r, 0), max(y0 - r, 0), min(x0 + bw + r, w), min(y0 + bh + r, h)
        pts = pts.reshape(-1, 2)
        xs, ys = pts[:, 0], pts[:, 1]
        lx, ly = xs - xa, ys - ya                 # in the region: windows cut at its edge are never read
        ramp = np.arange(-r, r + 1, dtype=np.float32)
        ones = np.ones(2 * r + 1, np.float32)
        m_roi, q_roi = mu8[ya:yb, xa:xb], np.ascontiguousarray(q[ya:yb, xa:xb])

        def window_sum(src, kx, ky, scale=1.0):   # sum over the window of src x kx(dx) x ky(dy)
            out = cv2.sepFilter2D(src, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_CONSTANT)
            return out[ly, lx] * np.float32(scale)

        u = 1.0 / 255.0                           # mu8 is 0/255
        n = n_meas[ys, xs] * np.float32(u)
        su, sv = window_sum(m_roi, ramp, ones, u), window_sum(m_roi, ones, ramp, u)
        mean = box_mean[ys, xs]
        cu, cv_ = su / n, sv / n                  # the measurements' centroid, relative to the pixel
        suu = window_sum(m_roi, ramp * ramp, ones, u) - n * cu * cu
        svv = window_sum(m_roi, ones, ramp * ramp, u) - n * cv_ * cv_
        suv = window_sum(m_roi, ramp, ramp, u) - n * cu * cv_
        squ = window_sum(q_roi, ramp, ones) - cu * mean * n
        sqv = window_sum(q_roi, ones, ramp) - cv_ * mean * n
        det = suu * svv - suv * suv
        good = (det > 1.0) & (n >= 4)
        det[~good] = 1.0
        gu = (svv * squ - suv * sqv) / det        # the plane's slopes, inverse depth per px
        gv = (suu * sqv - suv * squ) / det
        plane = np.clip(mean - gu * cu - gv * cv_, q_lo[ys, xs], q_hi[ys, xs])
        box_mean[ys[good], xs[good]] = plane[good]

    def enhance(self, frame: DepthFrame) -> DepthFrame:
        bridged = None
        depth_in = frame.depth_m          # the camera's, before the hover stage bridges any hole
        if frame.still and self.cfg.hover:
            # Hovering: average over frames first (``temporal``). Its bridged holes enter as
            # measurements, and keep their own (lower) confidence in the output.
            depth, t_conf, measured = self._temporal.step(frame)
            if not self.cfg.guard:    # then nothing else keeps a sector from reading farther than measured
                cv2.copyTo(cv2.min(depth, frame.depth_m), measured, depth)
            bridged = cv2.bitwise_and(cv2.inRange(depth, _TINY, _FLT_MAX), cv2.bitwise_not(measured))
            frame = frame.with_depth(depth, t_conf)
        else:
            self._temporal.reset()    # moving or unknown: nothing carried over from a hover
        out = self._spatial(frame)
        if bridged is not None:
            cv2.copyTo(cv2.min(out.confidence, t_conf), bridged, out.confidence)
        if self.cfg.ground and frame.down is not None and GROUND_CONFIDENCE >= self.cfg.confidence_min:
            out = self._ground_fill(out, cv2.compare(depth_in, depth_in, cv2.CMP_NE))   # NaN in the input
        return out

    def _ground_fill(self, out: DepthFrame, holes: np.ndarray) -> DepthFrame:
        """3. Where the frame knows which way is down (``frame.down``: the pipeline's attitude), the
        holes still left on the ground and the ground's own measurements take the depth of the
        frame's ground plane, and what lies beyond the ground comes back to it
        (companion/enhance/ground.py)."""
        # Fitted to the measurements only: a fill of step 2 is its nearest neighbour's value, which on
        # the ground is the row below's, nearer.
        plane = fit_ground(out.depth_m, out.intrinsics, out.down, cv2.compare(out.confidence, 1.0, cv2.CMP_GE))
        if plane is None:
            return out
        cv2.bitwise_and(holes, cv2.compare(out.depth_m, out.depth_m, cv2.CMP_NE), dst=holes)
        fill, over, z_ground = ground_step(out.depth_m, holes, plane, out.intrinsics)
        ground = cv2.bitwise_or(fill, over)                  # both take the ground's depth
        if not self.cfg.guard:      # then nothing else keeps a sector from reading farther than measured
            cv2.bitwise_and(ground, cv2.bitwise_not(cv2.compare(z_ground, out.depth_m, cv2.CMP_GT)), dst=ground)
        if not cv2.countNonZero(ground):
            return out
        depth, conf = out.depth_m.copy(), out.confidence.copy()
        cv2.copyTo(z_ground, ground, depth)
        conf[ground > 0] = GROUND_CONFIDENCE                 # the plane's value, not the camera's
        return out.with_depth(depth, conf)

    def _spatial(self, frame: DepthFrame) -> DepthFrame:
        d = np.ascontiguousarray(frame.depth_m, dtype=np.float32)
        shape = d.shape
        # cv2 masks (0/255) and masked copies throughout: numpy's masked assignment branches per
        # pixel (~5 ns each on scattered masks).
        mu8 = cv2.inRange(d, 1e-30, float(np.finfo(np.float32).max))        # 255 = measured
        if not cv2.countNonZero(mu8):
            return finish(frame, np.full(shape, np.nan, np.float32), np.zeros(shape, np.float32), self.cfg)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.float32(1.0) / d
        q = np.zeros(shape, np.float32)
        cv2.copyTo(r, mu8, q)                                   # inverse depth, holes 0
        q_meas = np.full(shape, np.inf, np.float32)           # inverse depth, holes +inf (for minima)
        cv2.copyTo(q, mu8, q_meas)
        # Where every measurement of the 15x15 px agrees with the pixel (the usual case on a lit
        # surface), the mean of all of them is a box filter; only the rest, near edges and
        # outliers, need the per-neighbour test (cost per measured pixel: 90 ms a frame if all did).
        k = (2 * self.SMOOTH_HALF_PX + 1,) * 2
        win = np.ones(k, np.uint8)
        q_hi, q_lo = cv2.dilate(q, win), cv2.erode(q_meas, win)   # nearest and farthest measured around
        fb = frame.intrinsics.fx * frame.intrinsics.baseline_m       # disparity px = fb * q
        q_px = self.smooth_px / fb if self.smooth_px > 0 and fb > 0 else 0.0    # smooth_px in inverse depth
        tol = cv2.max(q * np.float32(self.rel), q_px)
        uniform = cv2.compare(q_hi, q + tol, cv2.CMP_LE)
        cv2.bitwise_and(uniform, cv2.compare(q_lo, q - tol, cv2.CMP_GE), dst=uniform)
        cv2.bitwise_and(uniform, mu8, dst=uniform)
        n_meas = cv2.boxFilter(mu8, cv2.CV_32F, k, normalize=False, borderType=cv2.BORDER_CONSTANT)   # 255 each
        cv2.bitwise_and(uniform, cv2.compare(n_meas, 255.0 * 1.5, cv2.CMP_GE), dst=uniform)   # not alone
        box_mean = cv2.divide(cv2.boxFilter(q, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT), n_meas,
                              scale=255.0)
        if math.isfinite(self.plane_share) and q_px > 0:
            at_range = cv2.compare(q * np.float32(self.plane_share), float(q_px), cv2.CMP_LE)
            cv2.bitwise_and(at_range, uniform, dst=at_range)
            self._plane_at_range(q, mu8, n_meas, box_mean, q_hi, q_lo, at_range)
        if not self.cfg.guard:
            box_mean = cv2.max(box_mean, q)
        out_q = q.copy()
        cv2.copyTo(box_mean, uniform, out_q)
        keep = cv2.bitwise_and(mu8, cv2.bitwise_not(uniform))   # measured, not averaged (yet)
        edge_pts = cv2.findNonZero(keep)
        if edge_pts is not None:
            pts = edge_pts.reshape(-1, 2)                         # (N, 2) x, y
            xs, ys = pts[:, 0].astype(np.intp), pts[:, 1].astype(np.intp)
            mean, changed = self._smooth(q, ys, xs, nearer_only=not self.cfg.guard, q_px=q_px)
            moved = ys[changed] * shape[1] + xs[changed]          # flat indices of the smoothed ones
            out_q.reshape(-1)[moved] = mean[changed]
            keep.reshape(-1)[moved] = 0
        # Fills: a hole (NaN, not +-inf) with >= fill_min of its 5x5 neighbours measured and the
        # farthest of them within fill_spread of the nearest takes the nearest (largest q). In
        # r = 1/d a +-inf or negative neighbour is 0 or below, so it blocks the fill (a hole
        # beside "too far" or "too close" stays unknown); NaN and 0 m become +inf, ignored.
        f = (self.FILL_PX, self.FILL_PX)
        kernel = np.ones(f, np.uint8)
        cnt = cv2.boxFilter(mu8, cv2.CV_32F, f, normalize=False, borderType=cv2.BORDER_CONSTANT)
        q_near = cv2.dilate(q, kernel)
        cv2.patchNaNs(r, math.inf)
        q_far = cv2.erode(r, kernel)
        fill = cv2.compare(cnt, 255.0 * self.fill_min, cv2.CMP_GE)
        flat = cv2.compare(q_far, q_near * np.float32(1.0 - self.fill_spread), cv2.CMP_GE)
        fb = frame.intrinsics.fx * frame.intrinsics.baseline_m       # disparity px = fb * q
        if self.fill_spread_px > 0 and fb > 0:
            cv2.bitwise_or(flat, cv2.compare(q_far, q_near - np.float32(self.fill_spread_px / fb), cv2.CMP_GE), dst=flat)
        cv2.bitwise_and(fill, flat, dst=fill)
        cv2.bitwise_and(fill, cv2.compare(d, d, cv2.CMP_NE), dst=fill)        # only NaN holes
        # ... and none near a depth edge: the measurements of the 41x41 px around within edge_spread.
        # Only the candidates are tested, each from nine 15x15 extremes 13 px apart (exact: a 15x15
        # window clipped back into the image still covers the 41x41 window's part inside it).
        cand = cv2.findNonZero(fill)
        if cand is not None:
            pts = cand.reshape(-1, 2)
            h, w = shape
            step = (self.EDGE_PX - k[0]) // 2
            near = np.zeros(len(pts), np.float32)
            far = np.full(len(pts), np.inf, np.float32)
            cols = [np.clip(pts[:, 0] + dx, 0, w - 1) for dx in (-step, 0, step)]
            for dy in (-step, 0, step):
                yy = np.clip(pts[:, 1] + dy, 0, h - 1)
                for xx in cols:
                    np.maximum(near, q_hi[yy, xx], out=near)
                    np.minimum(far, q_lo[yy, xx], out=far)
            no_edge = far * np.float32(1.0 + self.edge_spread) >= near
            if self.edge_spread_px > 0 and fb > 0:
                no_edge |= far >= near - np.float32(self.edge_spread_px / fb)
            off = pts[~no_edge]
            fill[off[:, 1], off[:, 0]] = 0
        cv2.copyTo(q_near, fill, out_q)
        # Confidence: 1 measured, 0.5 (fill_min neighbours) .. 1 (all 25) for a fill.
        n_win = float(f[0] * f[1])
        fill_conf = cnt * np.float32(0.5 / (255.0 * (n_win - self.fill_min))) + np.float32(
            0.5 - 0.5 * self.fill_min / (n_win - self.fill_min))
        cv2.bitwise_and(fill, cv2.compare(fill_conf, float(self.cfg.confidence_min), cv2.CMP_GE), dst=fill)
        conf = np.zeros(shape, np.float32)
        cv2.copyTo(fill_conf, fill, conf)
        inf = cv2.compare(cv2.absdiff(d, 0.0), math.inf, cv2.CMP_EQ)
        cv2.copyTo(_ones(shape), cv2.bitwise_or(mu8, inf), conf)
        with np.errstate(divide="ignore"):
            r = np.float32(1.0) / out_q
        depth = np.full(shape, np.nan, np.float32)
        cv2.copyTo(r, fill, depth)
        cv2.copyTo(r, mu8, depth)
        cv2.copyTo(d, keep, depth)                              # no agreeing neighbour: exactly as measured
        if not self.cfg.guard:
            cv2.copyTo(cv2.min(depth, d), mu8, depth)           # min: 1/(1/d) may round an ulp farther
        cv2.copyTo(d, inf, depth)                               # too close / too far pass through
        return frame.with_depth(depth, conf)
