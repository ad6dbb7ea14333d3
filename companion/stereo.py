"""Stereo matching for the companion's own sources (the UVC camera): rectified 8-bit pair -> depth.

Lives in companion/ because a live source must not depend on the simulator (sitl/stereo.py has the
simulator's matcher with the same conventions). Depth is Z along the optical axis,
``Z = fx * B / d``, float32 HxW metres, in ZED conventions:

- NaN   no match (occluded, untextured, refused by the uniqueness / left-right / speckle checks, or in
        the left band where the right image has no partner);
- -inf  closer than ``min_depth_m``;
- +inf  farther than ``max_depth_m`` (including zero disparity).

Two OpenCV matchers: ``sgbm`` (semi-global, 3-way mode: dense, the default) and ``bm`` (block
matching: faster, sparser, needs texture).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import SourceError


@dataclass(frozen=True)
class MatcherParams:
    """Matcher settings; ``num_disparities`` a multiple of 16, ``block_size`` odd."""

    matcher: str = "sgbm"
    num_disparities: int = 64
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    min_depth_m: float = 0.3
    max_depth_m: float = 20.0

    def check(self) -> "MatcherParams":
        if self.matcher not in ("sgbm", "bm"):
            raise SourceError(f"camera.stereo_matcher = {self.matcher!r}: must be 'sgbm' or 'bm'")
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
        p = self.p
        if p.matcher == "sgbm":
            area = p.block_size * p.block_size
            self._m = cv2.StereoSGBM_create(
                minDisparity=0, numDisparities=p.num_disparities, blockSize=p.block_size,
                P1=8 * area, P2=32 * area, disp12MaxDiff=p.disp12_max_diff, preFilterCap=63,
                uniquenessRatio=p.uniqueness_ratio, speckleWindowSize=p.speckle_window_size,
                speckleRange=p.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        else:
            self._m = cv2.StereoBM_create(numDisparities=p.num_disparities, blockSize=p.block_size)
            self._m.setUniquenessRatio(p.uniqueness_ratio)
            self._m.setSpeckleWindowSize(p.speckle_window_size)
            self._m.setSpeckleRange(p.speckle_range)
            self._m.setDisp12MaxDiff(p.disp12_max_diff)
            self._m.setTextureThreshold(10)

    def disparity(self, left_u8: np.ndarray, right_u8: np.ndarray) -> np.ndarray:
        """Left disparity in pixels (float32 HxW), NaN where nothing matched."""
        if left_u8.shape != right_u8.shape or left_u8.ndim != 2 or left_u8.dtype != np.uint8:
            raise SourceError(f"stereo pair must be two uint8 HxW images of one size, got "
                              f"{left_u8.dtype} {left_u8.shape} and {right_u8.dtype} {right_u8.shape}")
        raw = self._m.compute(left_u8, right_u8)          # int16, disparity x 16; < 0 = no match
        disp = raw.astype(np.float32) * np.float32(1.0 / 16.0)
        disp[raw < 0] = np.nan
        return disp

    def depth(self, left_u8: np.ndarray, right_u8: np.ndarray, fx_px: float, baseline_m: float) -> np.ndarray:
        disp = self.disparity(left_u8, right_u8)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(fx_px * baseline_m) / disp
        depth[disp == 0] = np.inf
        depth[depth > self.p.max_depth_m] = np.inf
        depth[depth < self.p.min_depth_m] = -np.inf
        depth[np.isnan(disp)] = np.nan
        return depth


__all__ = ["MatcherParams", "StereoMatcher"]
