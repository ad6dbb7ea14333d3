"""The companion's own stereo matcher (the uvc source): sub-pixel refinement and the texture test."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.commands.bench import middlebury_640x360, subpixel_bias
from companion.errors import SourceError
from companion.stereo import MatcherParams, StereoMatcher, noise_sigma, refine_subpixel, textured
from tests.conftest import need_set


def _reference_noise_sigma(img_u8: np.ndarray) -> float:
    """The estimator written the slow, obvious way (float filter, np.median)."""
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    resp = cv2.filter2D(img_u8.astype(np.float32), -1, k)[1:-1, 1:-1]
    return float(np.median(np.abs(resp))) * 1.4826 / 6.0


@pytest.mark.parametrize("shape", [(3, 3), (3, 4), (4, 4), (5, 9), (37, 64), (360, 640)])
def test_histogram_noise_sigma_equals_the_sorting_median(shape):
    rng = np.random.default_rng(sum(shape))
    for img in (rng.integers(0, 256, shape).astype(np.uint8), np.full(shape, 7, np.uint8),
                (rng.normal(100, 3, shape).clip(0, 255)).astype(np.uint8)):
        assert noise_sigma(img) == _reference_noise_sigma(img)


def _slanted_pair(h: int = 120, w: int = 320, d0: float = 3.0, d1: float = 9.0, seed: int = 0):
    """A textured plane whose disparity grows from d0 to d1 across the columns, so every fractional
    part of the disparity occurs; right(x - d(x)) = left(x), sampled from a 4x finer texture."""
    rng = np.random.default_rng(seed)
    fine = cv2.GaussianBlur(rng.uniform(0, 255, (h, 4 * (w + 16))).astype(np.float32), (0, 0), 4.0)
    fine = 255 * (fine - fine.min()) / np.ptp(fine)
    xs = np.arange(w, dtype=np.float32)
    disp = (d0 + (d1 - d0) * xs / (w - 1)).astype(np.float32)
    ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
    sample = lambda x: cv2.remap(fine, (4 * (x + 8))[None, :].repeat(h, 0).astype(np.float32), ys,
                                 cv2.INTER_CUBIC)
    left = sample(xs)
    # The right pixel at column u sees the scene point whose left column is u + d there: solve by a
    # fixed-point on the (smooth) disparity ramp.
    u = xs.copy()
    for _ in range(20):
        u = xs + np.interp(u, xs, disp)
    right = sample(u)
    return left.clip(0, 255).astype(np.uint8), right.clip(0, 255).astype(np.uint8), np.tile(disp, (h, 1))


def test_refinement_removes_the_pull_toward_whole_pixels_on_a_synthetic_slope():
    left, right, truth = _slanted_pair()
    inner = (slice(10, -10), slice(60, -60))
    out = {}
    for sub in ("sgbm", "lk"):
        d = StereoMatcher(MatcherParams(subpixel=sub, texture_excess=0.0)).disparity(left, right)[inner]
        t = truth[inner]
        ok = np.isfinite(d) & (np.abs(d - t) < 2)
        assert ok.mean() > 0.8
        out[sub] = subpixel_bias(t[ok] % 1.0, (d - t)[ok])
    assert out["sgbm"] > 0.05                      # OpenCV's parabola fit locks onto whole pixels ...
    assert out["lk"] < 0.03 and out["lk"] < out["sgbm"] / 3    # ... the refinement does not


def test_refinement_keeps_holes_bounds_the_step_and_leaves_flat_images_alone():
    left, right, _truth = _slanted_pair(seed=3)
    d = StereoMatcher(MatcherParams(subpixel="sgbm", texture_excess=0.0)).disparity(left, right)
    d[:, :40] = np.nan
    d[50:60, 100:140] = np.nan
    r = refine_subpixel(d, left, right)
    assert r.dtype == np.float32 and r.shape == d.shape
    assert np.array_equal(np.isnan(r), np.isnan(d))
    fin = np.isfinite(d)
    assert np.max(np.abs(r[fin] - d[fin])) <= 0.5 + 1e-6
    assert np.any(r[fin] != d[fin])
    flat = np.full_like(left, 90)
    np.testing.assert_array_equal(refine_subpixel(d, flat, flat), d)
    # Zero disparity (infinitely far) stays zero, a small positive one never crosses to <= 0.
    z = d.copy()
    z[:, 200:] = 0.0
    z[:, 180:200] = 0.05
    rz = refine_subpixel(z, left, right)
    assert np.all(rz[:, 200:] == 0.0)
    assert np.all(rz[:, 180:200] > 0.0)
    empty = np.full_like(d, np.nan)
    assert np.isnan(refine_subpixel(empty, left, right)).all()


def test_refinement_removes_the_bias_on_real_middlebury_pairs():
    """The real TRAIN pairs at 640x360: OpenCV's sub-pixel bias (0.1-0.2 px) is removed and the
    per-pixel error of good matches stays within 10 % of OpenCV's."""
    scenes = list(middlebury_640x360(need_set("middlebury2014")))[:4]
    assert len(scenes) == 4
    res = {}
    for sub in ("sgbm", "lk"):
        m = StereoMatcher(MatcherParams(subpixel=sub))
        frac, err = [], []
        for _scene, left, right, gt, _s, _calib in scenes:
            d = m.disparity(left, right)
            ok = np.isfinite(gt) & np.isfinite(d) & (np.abs(d - gt) < 2)
            frac.append(gt[ok] % 1.0)
            err.append((d - gt)[ok])
        f, e = np.concatenate(frac), np.concatenate(err)
        res[sub] = (subpixel_bias(f, e), float(np.median(np.abs(e))))
    assert res["sgbm"][0] > 0.08
    assert res["lk"][0] < 0.04
    assert res["lk"][1] < 1.1 * res["sgbm"][1]


def test_texture_test_removes_matches_made_on_noise():
    """A dark flat wall under sensor noise: SGBM 'matches' the noise; the texture test refuses it,
    while a textured patch on the same wall keeps its matches."""
    rng = np.random.default_rng(5)
    h, w = 120, 320
    left, right, _ = _slanted_pair(h, w, 6.0, 6.0, seed=9)
    base = np.full((h, w), 20.0, np.float32)
    patch = (slice(30, 90), slice(120, 260))
    lf, rf = base.copy(), base.copy()
    lf[patch] = 20 + left[patch] / 4.0
    rf[patch] = 20 + right[patch] / 4.0
    noisy = lambda a: (a + rng.normal(0, 2.0, a.shape)).clip(0, 255).astype(np.uint8)
    L, R = noisy(lf), noisy(rf)
    off = StereoMatcher(MatcherParams(texture_excess=0.0)).disparity(L, R)
    on = StereoMatcher(MatcherParams()).disparity(L, R)
    flat = np.ones((h, w), bool)
    flat[25:95, 110:270] = False
    flat[:, :70] = False                         # the band without a right partner
    assert np.isfinite(off[flat]).mean() > 0.2   # matches on pure noise ...
    assert np.isfinite(on[flat]).mean() < 0.02   # ... refused
    inner = (slice(40, 80), slice(140, 240))
    assert np.isfinite(on[inner]).mean() > 0.8
    assert textured(L)[inner].mean() > 0.9 and textured(L)[flat].mean() < 0.05


def test_bad_matcher_settings_are_named():
    with pytest.raises(SourceError, match="camera.subpixel = 'cubic'"):
        StereoMatcher(MatcherParams(subpixel="cubic"))
    with pytest.raises(SourceError, match="texture_window = 4"):
        StereoMatcher(MatcherParams(texture_window=4))


def _reference_disparity(p: MatcherParams, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The matcher's chain written the plain way: SGBM with its own speckle filter, holes as NaN,
    the texture test, then the refinement computing its images itself."""
    from companion.stereo import local_mean_var
    area = p.block_size * p.block_size
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=p.num_disparities, blockSize=p.block_size, P1=8 * area, P2=32 * area,
        disp12MaxDiff=p.disp12_max_diff, preFilterCap=63, uniquenessRatio=p.uniqueness_ratio,
        speckleWindowSize=p.speckle_window_size, speckleRange=p.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    raw = sgbm.compute(left, right)
    disp = raw.astype(np.float32) / np.float32(16.0)
    disp[raw < 0] = np.nan
    if p.texture_excess > 0:
        disp[~textured(left, p.texture_window, p.texture_excess, local_mean_var(left, p.texture_window))] = np.nan
    return refine_subpixel(disp, left, right) if p.subpixel == "lk" else disp


@pytest.mark.parametrize("override", [{}, {"subpixel": "sgbm", "texture_excess": 0.0}, {"texture_window": 7},
                                      {"speckle_window_size": 0}])
def test_matcher_equals_the_plain_chain_on_real_pairs_in_the_dark(override):
    """The matcher runs SGBM's speckle filter itself, beside the image statistics, and hands the
    refinement its images: the disparities must be exactly those of the plain chain."""
    from sitl.lowlight import degrade_pair
    p = MatcherParams(**override)
    m = StereoMatcher(p)
    rng = np.random.default_rng(3)
    scenes = list(middlebury_640x360(need_set("middlebury2014")))[:3]
    assert len(scenes) == 3
    for _scene, left, right, *_ in scenes:
        for lux in (None, 3.0, 0.3):
            L, R = (left, right) if lux is None else degrade_pair(left, right, lux, rng)
            got, want = m.disparity(L, R), _reference_disparity(p, L, R)
            assert got.dtype == np.float32
            assert np.array_equal(np.isnan(got), np.isnan(want))
            np.testing.assert_array_equal(got, want)


# --- the rows the matcher cannot match are NaN (issue 36) ---------------------------------------
@pytest.mark.parametrize("which", ["uvc", "sim"])
def test_depth_is_nan_where_the_matching_window_hangs_over_the_image(which):
    """A textured pair shifted 20 px: OpenCV matches its top and bottom two rows too (block 5), on a
    window half made of the replicated edge row; the depth sources give NaN there, and keep the rest."""
    from companion.stereo import match_depth, zed_params
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((120, 400)) * 255).astype(np.float32), (0, 0), 1.0)
    left = np.clip(tex, 0, 255).astype(np.uint8)
    right = np.roll(left, -20, axis=1)
    if which == "uvc":
        m = StereoMatcher(MatcherParams(subpixel="sgbm", texture_excess=0.0))
        assert np.isfinite(m.disparity(left, right)[:2]).sum() > 500       # OpenCV's own output
        z = m.depth(left, right, 264.0, 0.12)
    else:
        z = match_depth(left, right, 264.0, 0.12, zed_params(texture_excess=0.0))
    assert np.isnan(z[:2]).all() and np.isnan(z[-2:]).all()
    inner = z[2:-2, 100:350]
    assert np.isfinite(inner).mean() > 0.95 and np.nanmedian(inner) == pytest.approx(264.0 * 0.12 / 20, rel=0.01)
