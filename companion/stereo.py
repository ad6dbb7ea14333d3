"""Stereo matching: rectified 8-bit pair -> depth. The one matcher of the project: the uvc source, the
simulated camera, the enhancers and eval all match with it.

Depth is Z along the optical axis, ``Z = fx * B / (d + doffs)`` (``doffs`` the principal-point offset
between the cameras: Middlebury's, 0 for rectified camera images), float32 HxW metres, in ZED conventions:

- NaN   no match (occluded, untextured, refused by the uniqueness / left-right / speckle checks, or in
        the left band where the right image has no partner);
- -inf  closer than ``min_depth_m`` (reachable only inside the disparity range: 64 disparities with
        fx B = 31.7 px m, the simulated ZED at 640x360, reach 0.50 m; nearer, there is no true match);
- +inf  farther than ``max_depth_m`` (including zero disparity).

Two configurations: ``MatcherParams()``, the uvc source's (sub-pixel refinement, below), and
``zed_params()``, the simulator's model of the ZED SDK (OpenCV's own sub-pixel value, the range scaled
with the image), which the simulated camera and the enhancers' re-matching use.

Two OpenCV matchers: ``sgbm`` (semi-global, 3-way mode: dense, the default) and ``bm`` (block
matching: faster, sparser, needs texture).

Sub-pixel refinement (``subpixel = "lk"``, the default). OpenCV's matchers interpolate the sub-pixel
disparity with a parabola through aggregated costs, which pulls estimates toward whole pixels
("pixel locking"): on the simulated ZED at 3 lux the error swings by +-0.2 px with the fractional part
of the true disparity. At 6-10 m the disparity is only 3-5 px, so that is 4-6 % of depth, correlated
over whole surfaces -- an error no per-frame scale correction can remove; on the real Middlebury pairs
it is -0.09..+0.15 px. One Gauss-Newton step of a windowed 1-D Lucas-Kanade fit on the brightness-
normalised images themselves (``refine_subpixel``) removes the bias;
``subpixel = "sgbm"`` keeps OpenCV's value. Numbers: docs/hardware.md.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import SourceError
from .workers import helper


@dataclass(frozen=True)
class MatcherParams:
    """Matcher settings; ``num_disparities`` a multiple of 16, ``block_size`` odd."""

    matcher: str = "sgbm"
    num_disparities: int = 64
    block_size: int = 5
    uniqueness_ratio: int = 15            # 10 and 100 px made phantom obstacles in the dark (docs/hardware.md)
    speckle_window_size: int = 300
    speckle_range: int = 2
    disp12_max_diff: int = 1
    min_depth_m: float = 0.3
    max_depth_m: float = 20.0
    subpixel: str = "lk"                  # 'lk': refine_subpixel after matching; 'sgbm': OpenCV's own
    texture_excess: float = 1.0           # keep matches where local variance > (1 + this) x noise variance
    texture_window: int = 9               # ... over this window (px, odd); 0 excess disables the test
    min_disparity: int = 0                # px; the search covers min .. min + num_disparities - 1

    def check(self) -> "MatcherParams":
        if self.matcher not in ("sgbm", "bm"):
            raise SourceError(f"camera.stereo_matcher = {self.matcher!r}: must be 'sgbm' or 'bm'")
        if self.subpixel not in ("lk", "sgbm"):
            raise SourceError(f"camera.subpixel = {self.subpixel!r}: must be 'lk' or 'sgbm'")
        if self.texture_window < 3 or self.texture_window % 2 == 0:
            raise SourceError(f"stereo texture_window = {self.texture_window}: must be odd and at least 3")
        if self.num_disparities < 16 or self.num_disparities % 16:
            raise SourceError(f"camera.num_disparities = {self.num_disparities}: must be a multiple of 16")
        if self.block_size < 3 or self.block_size % 2 == 0:
            raise SourceError(f"camera.block_size = {self.block_size}: must be odd and at least 3")
        if self.matcher == "bm" and self.block_size < 5:
            raise SourceError(f"camera.block_size = {self.block_size}: block matching needs at least 5")
        return self


class StereoMatcher:
    """``depth(left_u8, right_u8, fx_px, baseline_m) -> depth_m`` (float32 HxW, see module doc)."""

    def __init__(self, params: MatcherParams | None = None):
        self.p = (params or MatcherParams()).check()
        self._grid_xy: tuple[np.ndarray, np.ndarray] | None = None   # pixel coordinates for the warp
        p = self.p
        self._speckle_filter = False
        if p.matcher == "sgbm":
            area = p.block_size * p.block_size
            # SGBM's last step, its speckle filter, is single-threaded (~2-3 ms at 640x360 here): it is
            # run here instead (the same cv2.filterSpeckles call with the same arguments, so the same
            # disparities), beside the image statistics, which need only the images.
            self._speckle_filter = p.speckle_window_size > 0
            self._m = cv2.StereoSGBM_create(
                minDisparity=p.min_disparity, numDisparities=p.num_disparities, blockSize=p.block_size,
                P1=8 * area, P2=32 * area, disp12MaxDiff=p.disp12_max_diff, preFilterCap=63,
                uniquenessRatio=p.uniqueness_ratio, speckleWindowSize=0,
                speckleRange=p.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        else:
            self._m = cv2.StereoBM_create(numDisparities=p.num_disparities, blockSize=p.block_size)
            self._m.setMinDisparity(p.min_disparity)
            self._m.setUniquenessRatio(p.uniqueness_ratio)
            self._m.setSpeckleWindowSize(p.speckle_window_size)
            self._m.setSpeckleRange(p.speckle_range)
            self._m.setDisp12MaxDiff(p.disp12_max_diff)
            self._m.setTextureThreshold(10)

    def disparity(self, left_u8: np.ndarray, right_u8: np.ndarray) -> np.ndarray:
        """Left disparity in pixels (float32 HxW), NaN where nothing matched (OpenCV's matcher, the
        texture test and the refinement; :meth:`depth` also drops the rows the matcher cannot match)."""
        if left_u8.shape != right_u8.shape or left_u8.ndim != 2 or left_u8.dtype != np.uint8:
            raise SourceError(f"stereo pair must be two uint8 HxW images of one size, got "
                              f"{left_u8.dtype} {left_u8.shape} and {right_u8.dtype} {right_u8.shape}")
        raw = self._m.compute(left_u8, right_u8)          # int16, disparity x 16; < min_disparity = no match
        p = self.p
        speckles = None
        if self._speckle_filter:   # as SGBM does it: rejected speckles become (minDisparity - 1) x 16
            speckles = helper("stereo").submit(cv2.filterSpeckles, raw, 16 * (p.min_disparity - 1),
                                               p.speckle_window_size, 16 * p.speckle_range)
        try:
            # The texture test and the refinement's normalisation share the left image's local statistics.
            stats = local_mean_var(left_u8, p.texture_window) if p.texture_excess > 0 else None
            # in the dark SGBM "matches" sensor noise on flat surfaces
            keep = textured(left_u8, p.texture_window, p.texture_excess, stats) if stats is not None else None
            images = (refine_images(left_u8, right_u8, stats if p.texture_window == REFINE_NORM_PX else None)
                      if p.subpixel == "lk" else None)
        finally:
            if speckles is not None:
                raw = speckles.result()[0]                 # waited for even if this thread raised
        disp = np.multiply(raw, np.float32(1.0 / 16.0), dtype=np.float32)
        _put(disp, np.nan, raw < 16 * p.min_disparity)
        if keep is not None:
            _put(disp, np.nan, ~keep)
        if images is not None:
            disp = refine_subpixel(disp, left_u8, right_u8, grid=self._grid(disp.shape), images=images)
        return disp

    def _grid(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        if self._grid_xy is None or self._grid_xy[0].shape != shape:
            h, w = shape
            self._grid_xy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        return self._grid_xy

    def depth(self, left_u8: np.ndarray, right_u8: np.ndarray, fx_px: float, baseline_m: float,
              doffs_px: float = 0.0) -> np.ndarray:
        # after the refinement, so that disparity() stays the plain chain's (tests/test_stereo.py)
        disp = unmatchable(self.disparity(left_u8, right_u8), self.p.block_size)
        return disparity_to_depth(disp, fx_px, baseline_m, self.p, doffs_px)


def disparity_to_depth(disp_px: np.ndarray, fx_px: float, baseline_m: float, params: MatcherParams | None = None,
                       doffs_px: float = 0.0) -> np.ndarray:
    """Disparity (px, NaN unmatched) -> depth in ZED conventions (float32 HxW, see module doc), with
    ``params``' depth range."""
    p = params or MatcherParams()
    d = disp_px if doffs_px == 0 else disp_px + np.float32(doffs_px)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(fx_px * baseline_m) / d
    _put(depth, np.inf, d <= 0)               # zero (or negative) disparity: at infinity
    _put(depth, np.inf, depth > p.max_depth_m)
    _put(depth, -np.inf, depth < p.min_depth_m)
    _put(depth, np.nan, np.isnan(disp_px))
    return depth


def zed_params(width: int = 640, height: int = 360, **overrides) -> MatcherParams:
    """The simulator's ZED SDK model at ``width`` x ``height``: OpenCV's sub-pixel value (no refinement),
    64 disparities at 640 px wide, 128 at 1280, and the speckle window (smallest kept blob) 300 px at
    640x360, scaled with the image area. ``overrides``: other MatcherParams fields.

    The strict uniqueness, large speckle window and texture test are what keeps SGBM from inventing
    near obstacles out of noise in the dark (docs/simulation.md); the SDK's confidence thresholds play
    the same role."""
    kw = dict(subpixel="sgbm", num_disparities=max(16, int(round(64 * width / 640 / 16)) * 16),
              block_size=5 if width <= 800 else 7,
              speckle_window_size=max(50, int(round(300 * width * height / (640 * 360)))))
    kw.update(overrides)
    return MatcherParams(**kw)


@functools.lru_cache(maxsize=32)
def _matcher(params: MatcherParams) -> StereoMatcher:
    return StereoMatcher(params)


def match_depth(left_u8: np.ndarray, right_u8: np.ndarray, fx_px: float, baseline_m: float,
                params: MatcherParams | None = None, doffs_px: float = 0.0) -> np.ndarray:
    """One pair -> depth_m (see module doc) with ``params`` (default ``zed_params()``), on a matcher
    kept per setting. ``fx_px`` in pixels, ``baseline_m`` in metres."""
    return _matcher(params or zed_params()).depth(left_u8, right_u8, fx_px, baseline_m, doffs_px)


def unmatchable(disp_px: np.ndarray, block_size: int) -> np.ndarray:
    """NaN, in place, in the top and bottom ``block_size // 2`` rows: their matching window hangs over
    the image edge, which OpenCV fills by replicating the edge row -- a texture the scene does not
    have, so what matches there is not a measurement (issue 36 saw phantom pixels in the top two rows).

    The disparity range's last value (63 px: 0.50 m, the simulated ZED's reach) is kept: a surface at
    or just inside the reach matches there (a pair shifted 64 px reads 0.503 m for 0.495 m), and
    making it NaN would blind the camera to what is nearest; the phantoms measured at 0.50-0.56 m were
    mis-matches on the brick wall's periodic texture at 56-63 px, not this edge (docs/geometry.md)."""
    m = block_size // 2
    if m:
        disp_px[:m] = np.nan
        disp_px[disp_px.shape[0] - m:] = np.nan
    return disp_px


def _put(dst: np.ndarray, src, mask: np.ndarray) -> np.ndarray:
    """dst[mask] = src (an array of dst's shape, or a scalar), in place, through OpenCV's masked copy:
    numpy's masked assignment branches per pixel and took 1-1.5 ms per 640x360 image here."""
    if np.ndim(src) == 0:
        src = np.full(dst.shape, src, dtype=dst.dtype)
    cv2.copyTo(src, mask.view(np.uint8), dst)
    return dst


_NOISE_KERNEL = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def noise_sigma(img_u8: np.ndarray) -> float:
    """Robust estimate of the image's white-noise sigma (DN) from the median |Laplacian-like| response.

    The 3x3 kernel [1 -2 1; -2 4 -2; 1 -2 1] cancels smooth image content; for white noise its
    response has sigma = 6 * sigma_n. The median (not the mean) keeps textured edges from dominating.
    On 8-bit images the responses are integers, so the median comes from a histogram (exact, and
    several times faster than sorting).
    """
    img = np.asarray(img_u8)
    if img.dtype != np.uint8:
        resp = cv2.filter2D(img.astype(np.float32), -1, _NOISE_KERNEL)[1:-1, 1:-1]
        return float(np.median(np.abs(resp))) * 1.4826 / 6.0
    resp16 = cv2.filter2D(img, cv2.CV_16S, _NOISE_KERNEL)[1:-1, 1:-1]
    n = resp16.size
    if n == 0:
        return 0.0
    # |response| saturated at 255 in 8 bits: OpenCV's 256-bin histogram is 3x faster than np.bincount,
    # and the clipping cannot move a median below 255 (above it, the full histogram is taken).
    cum = np.cumsum(cv2.calcHist([cv2.convertScaleAbs(resp16)], [0], None, [256], [0, 256]).ravel())
    if cum[-2] < n // 2 + 1:
        cum = np.cumsum(np.bincount(np.abs(resp16).ravel()))
    lo = int(np.searchsorted(cum, (n - 1) // 2 + 1))      # value of the ((n-1)//2)-th smallest
    hi = int(np.searchsorted(cum, n // 2 + 1))            # ... and of the (n//2)-th (same when n is odd)
    return (lo + hi) / 2.0 * 1.4826 / 6.0


def local_mean_var(img_u8: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean, variance) of the image over a window x window box, float32 HxW each."""
    f = img_u8.astype(np.float32)
    mean = cv2.boxFilter(f, -1, (window, window))
    sq = cv2.boxFilter(np.multiply(f, f, out=f), -1, (window, window))
    return mean, np.subtract(sq, np.multiply(mean, mean), out=sq)


def textured(img_u8: np.ndarray, window: int = 9, excess: float = 1.0,
             mean_var: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """bool HxW: local variance (window x window) above (1 + excess) x the noise variance.
    ``mean_var``: local_mean_var(img_u8, window) when the caller has it already."""
    var = (mean_var or local_mean_var(img_u8, window))[1]
    sn = max(noise_sigma(img_u8), 0.3)                # quantisation floor: 8-bit steps
    return var > (1.0 + excess) * sn * sn


# The disparity noise of a frame, for the geometry's supported-surface estimate (docs/geometry.md):
# sigma_d^2 = floor^2 + (gain * sigma_n / s)^2, with sigma_n the image noise (noise_sigma) and s the
# rms horizontal image signal over the matched pixels (the horizontal gradient's rms less its noise
# part, sigma_n^2 / 2 for a central difference). Fitted on the simulated ZED's yard approach at
# 30-0.5 lux, both matchers (MAD of the true disparity error per frame; sitl.measure_sectors).
SIGMA_D_FLOOR_PX = 0.22         # the matchers' own error in good light (sub-pixel fit, edges)
SIGMA_D_GAIN = 0.33
SIGMA_D_MIN_MATCHED = 0.05      # fewer matched pixels than this: what matched is mostly noise matches


def disparity_sigma_px(left_u8: np.ndarray, matched: np.ndarray) -> float | None:
    """The frame's disparity noise in px (see SIGMA_D_* above); None where it is not known: fewer than
    SIGMA_D_MIN_MATCHED of the pixels matched (at 0.3 lux on the simulated ZED 1 % match, a third of
    them more than 3 px wrong, a spread no noise model describes). ``matched``: bool HxW."""
    m = np.asarray(matched, dtype=bool)
    if m.mean() < SIGMA_D_MIN_MATCHED:
        return None
    img = np.asarray(left_u8, dtype=np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    sn = max(noise_sigma(left_u8), 0.3)                      # quantisation floor, as in textured()
    signal2 = max(float(np.mean(np.square(gx[m]))) - 0.5 * sn * sn, 1e-3)
    return float(math.hypot(SIGMA_D_FLOOR_PX, SIGMA_D_GAIN * sn / math.sqrt(signal2)))


REFINE_WINDOW_PX = 11       # Lucas-Kanade window; 7 is noisier per pixel, the bias removal is the same
REFINE_NORM_PX = 9          # window of the local brightness normalisation
REFINE_MAX_STEP_PX = 0.5    # the integer match is right to +-0.5 px; a larger step is noise, not a fix
REFINE_INTERP = cv2.INTER_CUBIC  # linear interpolation blurs most at half-pixel shifts: a bias of its own


def _normalised(img_u8: np.ndarray, size: int, mean_var=None) -> np.ndarray:
    """(I - local mean) / local std: the two cameras' gain and offset differences cancel (as in ZNCC)."""
    mean, var = mean_var or local_mean_var(img_u8, size)
    # OpenCV's passes give numpy's values bit for bit here (var >= 1: no division by zero) at 3x the speed.
    return cv2.divide(cv2.subtract(img_u8, mean, dtype=cv2.CV_32F), cv2.sqrt(cv2.max(var, 1.0)))


def refine_images(left_u8: np.ndarray, right_u8: np.ndarray,
                  left_mean_var=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the refinement needs from the images alone: the brightness-normalised left and right
    images and the right one's horizontal gradient (float32 HxW each). ``left_mean_var``:
    local_mean_var(left_u8, REFINE_NORM_PX) when the caller has it."""
    right = _normalised(right_u8, REFINE_NORM_PX)
    return (_normalised(left_u8, REFINE_NORM_PX, left_mean_var), right,
            cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3, scale=0.125))


def refine_subpixel(disp_px: np.ndarray, left_u8: np.ndarray, right_u8: np.ndarray,
                    window_px: int = REFINE_WINDOW_PX, max_step_px: float = REFINE_MAX_STEP_PX,
                    grid: tuple[np.ndarray, np.ndarray] | None = None,
                    images: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Sub-pixel disparity from the images: one Gauss-Newton step of windowed 1-D Lucas-Kanade.

    On brightness-normalised images ``L``, ``R`` with ``L(x) = R(x - d)``, the right image warped by the
    current disparity, ``Rw``, and its horizontal gradient there, ``G``, the step that minimises
    ``sum (L - R(x - d - s))^2`` over a window is ``s = -sum(G (L - Rw)) / sum(G^2)``. Only matched
    pixels enter the sums (holes do not pull their neighbours), the step is bounded by ``max_step_px``,
    windows without gradient keep the matcher's value and holes stay NaN. float32 HxW in and out.
    ``grid``: the pixel coordinates (xs, ys) for the warp; ``images``: refine_images(left_u8, right_u8)
    when the caller has them.
    """
    ok = np.isfinite(disp_px)
    if not ok.any():
        return disp_px
    xs, ys = grid if grid is not None else np.meshgrid(np.arange(disp_px.shape[1], dtype=np.float32),
                                                       np.arange(disp_px.shape[0], dtype=np.float32))
    left, right, grad = images if images is not None else refine_images(left_u8, right_u8)
    # Holes are warped from an inner column (OpenCV's border handling at column 0 is slow): their
    # values are never used, their gradient is zeroed below.
    map_x = cv2.patchNaNs(cv2.subtract(xs, disp_px), 8.0)
    warped = cv2.remap(right, map_x, ys, REFINE_INTERP, borderMode=cv2.BORDER_REPLICATE)
    g = cv2.remap(grad, map_x, ys, REFINE_INTERP, borderMode=cv2.BORDER_REPLICATE)
    _put(g, 0.0, ~ok)                         # only matched pixels enter the sums
    size = (window_px, window_px)
    num = cv2.boxFilter(cv2.multiply(g, cv2.subtract(left, warped)), -1, size, normalize=False)
    den = cv2.boxFilter(cv2.multiply(g, g), -1, size, normalize=False)
    step = cv2.divide(num, cv2.max(den, 1e-6), scale=-1.0)
    _put(step, 0.0, den <= 1e-6)              # no gradient in the window: nothing to fit
    np.clip(step, -max_step_px, max_step_px, out=step)
    out = disp_px + step                      # NaN stays NaN
    # A match stays a match on the same side of zero: zero disparity (at infinity) is left alone and a
    # positive one never becomes <= 0 (which would read as "too close" or "infinitely far").
    pos = disp_px > 0
    cv2.max(out, 1.0 / 16.0, dst=out)         # (OpenCV may turn NaN into 1/16: holes are restored next)
    _put(out, disp_px, ~pos)                  # holes, zero and negative disparities as they came
    return out


__all__ = ["MatcherParams", "StereoMatcher", "zed_params", "match_depth", "disparity_to_depth", "unmatchable",
           "disparity_sigma_px", "refine_subpixel", "refine_images", "noise_sigma", "textured", "local_mean_var"]
