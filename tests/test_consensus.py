"""The `consensus` enhancer: smoothing among agreeing measurements (never farther when the sector guard
is off), fills only inside flat, well-measured neighbourhoods away from depth edges, unknown kept
unknown."""

import dataclasses
import math
import numpy as np
import pytest

from companion.config import EnhancerConfig
from companion.enhance import make_enhancer
from companion.enhance.classical import Consensus
from companion.frame import DepthFrame, Intrinsics
from tests.conftest import need_set

H, W = 60, 80
INTR = Intrinsics(100.0, 100.0, W / 2 - 0.5, H / 2 - 0.5, W, H, 0.12)
# Disparity 24 px at 5 m: 1.5 px is 6 %, so the relative tolerance (10 %) decides.
INTR_NEAR = Intrinsics(1000.0, 1000.0, W / 2 - 0.5, H / 2 - 0.5, W, H, 0.12)


def run(depth, intr=INTR, **cfg) -> DepthFrame:
    frame = DepthFrame(t_s=0.0, depth_m=depth.astype(np.float32), intrinsics=intr)
    return Consensus(dataclasses.replace(EnhancerConfig(), **cfg)).enhance(frame)


def test_registered_by_name():
    assert isinstance(make_enhancer("consensus", EnhancerConfig()), Consensus)


def test_noise_on_a_plane_averages_out_without_bias():
    rng = np.random.default_rng(0)
    depth = (4.0 * (1 + rng.normal(0, 0.02, (H, W)))).astype(np.float32)
    out = run(depth)
    assert np.isfinite(out.depth_m).all()
    err_in = np.abs(depth - 4.0).mean()
    err_out = np.abs(out.depth_m - 4.0).mean()
    assert err_out < 0.3 * err_in                # 65 samples: noise falls ~8x
    assert abs(float(np.median(out.depth_m)) - 4.0) < 0.01
    assert (out.depth_m > depth).any()           # the plain mean: half the pixels move farther
    assert (out.confidence == 1.0).all()


def test_without_the_sector_guard_nothing_moves_farther():
    rng = np.random.default_rng(0)
    depth = (4.0 * (1 + rng.normal(0, 0.02, (H, W)))).astype(np.float32)
    out = run(depth, guard=False)
    assert (out.depth_m <= depth).all()          # nothing else would keep a sector from reading farther
    assert np.abs(out.depth_m - 4.0).mean() < np.abs(depth - 4.0).mean()


def test_the_mean_leaves_out_values_beyond_rel_of_the_pixel_itself():
    depth = np.full((H, W), 5.0, np.float32)
    depth[:, 40:] = 4.0                          # 25 % nearer in inverse depth: never averaged in
    depth[10, 10] = 5.2                          # within 10 % of its neighbours: pulled to their mean
    depth[30, 36] = 5.2                          # the same, 4 px from the 4 m surface
    out = run(depth, INTR_NEAR)
    assert np.allclose(out.depth_m[:, 41:], 4.0, rtol=1e-6)
    assert np.allclose(out.depth_m[:, 20:28], 5.0, rtol=1e-6)   # beyond 7 px of both
    # every measurement of its 15x15 px agrees: the mean of all 225
    assert out.depth_m[10, 10] == pytest.approx(1 / ((224 / 5.0 + 1 / 5.2) / 225), rel=1e-5)
    # beside the edge: the mean of itself and its sampled neighbours at 5 m; a single 4 m one in it
    # would put it below 5 m
    assert 5.0 < out.depth_m[30, 36] < 5.1


def test_a_thin_pole_before_a_wall_keeps_its_measured_depth():
    depth = np.full((H, W), 6.0, np.float32)
    depth[:, 40:42] = 1.5                        # 2 px wide: a minority in every window around it
    out = run(depth)
    assert np.allclose(out.depth_m[:, 40:42], 1.5, rtol=1e-6)   # its own mean: 1/(1/1.5) rounds
    # the wall beside it is not pulled nearer by the pole either (it disagrees, so it is not averaged in)
    assert np.allclose(out.depth_m[:, :38], 6.0, rtol=1e-5)


def test_a_measurement_that_disagrees_is_left_exactly_as_measured():
    depth = np.full((H, W), 3.0, np.float32)
    depth[30, 40] = 3.9                          # 23 % off in inverse depth: not part of the consensus
    out = run(depth, INTR_NEAR)
    assert out.depth_m[30, 40] == np.float32(3.9)


def test_at_range_the_smoothing_tolerance_is_the_matchers_disparity_noise():
    """fx * baseline = 12 px m: 10 m is 1.2 px of disparity, 12 m 1.0 px. They agree within 1.5 px, so
    they average; a hole (disparity 0, also within 1.5 px of 1.2) never counts, or the mean would drift
    toward infinity."""
    rng = np.random.default_rng(2)
    depth = np.where(rng.random((H, W)) < 0.5, 10.0, 12.0).astype(np.float32)   # 18 % apart, within 0.2 px
    depth[:, 60:] = 4.0                           # an edge: the pixels within 7 px of it take the per-neighbour mean
    holes = rng.random((H, W)) < 0.5
    depth[holes] = np.nan
    out = run(depth)
    for cols in (slice(10, 45), slice(53, 60)):   # far from the edge (box mean), beside it (per neighbour)
        inner = out.depth_m[10:50, cols][~holes[10:50, cols]]
        assert (inner > 10.05).all() and (inner < 11.95).all()   # every one averaged across the 18 %
        assert abs(float(np.median(inner)) - 1 / ((1 / 10 + 1 / 12) / 2)) < 0.3   # the mean, not pulled far
    near = np.full((H, W), 10.0, np.float32)
    near[:, 40:] = 4.0                            # 3.0 vs 1.2 px: beyond 1.5 px of each other
    out = run(near)
    assert np.allclose(out.depth_m[:, 41:], 4.0, rtol=1e-6) and np.allclose(out.depth_m[:, :39], 10.0, rtol=1e-6)


def test_at_range_an_oblique_surface_measured_on_one_side_keeps_its_depth():
    """fx * baseline = 12 px m; disparity rises 0.06 px a column (a wall seen at an angle: 2.5 px,
    4.8 m, on the left; 4.9 px, 2.45 m, at column 40; at range, 1.5 px being over a quarter of it).
    Beside a hole the window's measurements lie on one side of the pixel, and their mean is the depth
    at their centroid; the plane through them gives the depth at the pixel."""
    x = np.arange(W, dtype=np.float32)
    disparity_px = 2.5 + 0.06 * x
    depth = np.broadcast_to(12.0 / disparity_px, (H, W)).astype(np.float32).copy()
    truth = depth.copy()
    depth[:, 41:] = np.nan                        # right of column 40: unmeasured
    out = run(depth)
    assert out.depth_m[30, 40] == pytest.approx(truth[30, 40], rel=1e-4)
    assert np.allclose(out.depth_m[10:50, 10:41], truth[10:50, 10:41], rtol=1e-4)
    frame = DepthFrame(t_s=0.0, depth_m=depth, intrinsics=INTR)
    mean = Consensus(EnhancerConfig(), plane_share=math.inf).enhance(frame).depth_m
    # the mean of columns 33-40 is the depth of column 36.5: 0.21 px less disparity, 4.5 % farther
    assert mean[30, 40] > 1.04 * truth[30, 40]


def test_a_small_hole_in_a_flat_surface_takes_the_nearest_neighbour():
    depth = np.full((H, W), 5.0, np.float32)
    depth[:, : W // 2] = np.linspace(5.0, 5.05, W // 2, dtype=np.float32)[None, :]
    depth[30, 20] = np.nan
    out = run(depth)
    near = np.nanmin(depth[28:33, 18:23])
    assert out.depth_m[30, 20] == pytest.approx(near, rel=1e-6)
    assert 0.5 <= out.confidence[30, 20] < 1.0


def test_holes_at_an_edge_or_without_support_stay_unknown():
    depth = np.full((H, W), 2.0, np.float32)
    depth[:, 40:] = 4.0
    depth[20:23, 39:42] = np.nan                 # a gap on the 2 m / 4 m edge: neighbours disagree
    depth[40:50, 10:20] = np.nan                 # a 10x10 hole: its centre has no measured neighbour
    out = run(depth)
    assert np.isnan(out.depth_m[21, 40])
    assert np.isnan(out.depth_m[45, 15])
    assert out.confidence[45, 15] == 0.0
    assert np.isfinite(out.depth_m[40, 10])      # its rim is bordered by enough of the surface


def test_infinities_pass_through_and_block_fills_beside_them():
    depth = np.full((H, W), 3.0, np.float32)
    depth[10, 10] = -np.inf                       # too close
    depth[10, 12] = np.nan                        # a hole beside it
    depth[40, 40] = np.inf                        # too far
    out = run(depth)
    assert out.depth_m[10, 10] == -np.inf and out.depth_m[40, 40] == np.inf
    assert out.confidence[10, 10] == 1.0
    assert np.isnan(out.depth_m[10, 12])


def test_nothing_measured_gives_nothing():
    depth = np.full((H, W), np.nan, np.float32)
    depth[0, 0] = np.inf
    out = run(depth)
    assert np.isnan(out.depth_m[1:, :]).all() and out.depth_m[0, 0] == np.inf
    assert out.depth_m.dtype == np.float32 and out.confidence.max() <= 1.0


def test_confidence_min_drops_weakly_supported_fills():
    depth = np.full((H, W), 5.0, np.float32)
    depth[20:24, 20:24] = np.nan
    # In its 5x5 window a corner of the gap sees 16 measurements (confidence 0.65), an edge pixel
    # 13 (0.54), an inner one 9 (< 12: never filled).
    loose, strict = run(depth), run(depth, confidence_min=0.6)
    gap_loose, gap_strict = loose.depth_m[20:24, 20:24], strict.depth_m[20:24, 20:24]
    assert np.isfinite(gap_loose).sum() == 12 and np.isnan(gap_loose[1:3, 1:3]).all()
    assert np.isfinite(gap_strict).sum() == 4 and np.isfinite(gap_strict[[0, 0, 3, 3], [0, 3, 0, 3]]).all()
    assert loose.confidence[20, 20] == pytest.approx(0.5 + 0.5 * 4 / 13)


def test_holes_near_a_depth_edge_stay_unknown():
    depth = np.full((H, W), 6.0, np.float32)
    depth[:, 60:] = 2.0                          # a foreground object
    depth[30, 45] = np.nan                       # 15 px from its edge: where fattening and mismatches sit
    depth[30, 10] = np.nan                       # 50 px from it
    out = run(depth)
    assert np.isnan(out.depth_m[30, 45]) and out.confidence[30, 45] == 0.0
    assert out.depth_m[30, 10] == pytest.approx(6.0)


def test_at_range_the_fill_tolerance_is_the_matchers_disparity_noise():
    # fx * baseline = 12 px m: 14-16 m is 0.86-0.75 px of disparity, 13 % apart in inverse depth but
    # 0.11 px; the 10 m object 15 px away is 0.45 px nearer, no depth edge at the matcher's scale.
    rng = np.random.default_rng(1)
    depth = rng.uniform(14.0, 16.0, (H, W)).astype(np.float32)
    depth[:, 60:] = 10.0
    depth[30, 45] = np.nan
    out = run(depth)
    assert 14.0 <= out.depth_m[30, 45] <= 16.0
    no_px = Consensus(EnhancerConfig(), fill_spread_px=0.0).enhance(
        DepthFrame(t_s=0.0, depth_m=depth, intrinsics=INTR))
    assert np.isnan(no_px.depth_m[30, 45])         # 3 % in inverse depth alone: too strict at range
    blind = Consensus(EnhancerConfig()).enhance(
        DepthFrame(t_s=0.0, depth_m=depth, intrinsics=dataclasses.replace(INTR, baseline_m=0.0)))
    assert np.isnan(blind.depth_m[30, 45])         # no baseline, no disparity: the relative tests only


def test_on_a_real_low_light_scene_it_is_more_accurate_and_covers_more():
    from companion.commands.eval.scoring import scene_sequences
    from companion.evaluation.metrics import band_metrics
    (name, seq), = scene_sequences(str(need_set("middlebury2014")), "scenes:Adirondack", 3.0, 1, 0, 0)
    sample = seq[0]
    raw = sample.frame.depth_m
    m = np.isfinite(raw) & (raw > 0)
    b_raw = band_metrics(raw, sample.gt_depth_m)
    for guard in (True, False):
        out = Consensus(EnhancerConfig(guard=guard)).enhance(sample.frame)
        b_out = band_metrics(out.depth_m, sample.gt_depth_m)
        for band in ("0-2", "2-5.5"):
            assert b_out[band].covered > b_raw[band].covered
        assert b_out["0-2"].result()["absrel"] < b_raw["0-2"].result()["absrel"]
        if not guard:
            assert (out.depth_m[m] <= raw[m]).all()


def test_invariants_on_random_frames_of_any_size():
    """Random sizes (down to 1x1), holes, too-close/too-far and zero pixels, with and without a baseline,
    some frames a ground seen from a random height and attitude (step 3's ground fills): the infinities
    pass through, nothing comes out at or below 0 m, confidence stays in [0, 1], and with the guard off
    no measurement moves farther."""
    from companion.enhance.ground import CONFIDENCE
    rng = np.random.default_rng(0)
    ground_filled = 0
    for i in range(150):
        h, w = int(rng.integers(1, 40)), int(rng.integers(1, 60))
        if i % 3:
            depth = rng.uniform(0.2, 30.0, (h, w)).astype(np.float32)
            down = None if i % 3 == 1 else tuple(rng.normal(0, 1, 3) / 3 + np.array([0, 1, 0]))
        else:                                    # a ground under a camera pitched and rolled at random
            h, w = int(rng.integers(1, 160)), int(rng.integers(1, 200))
            n = np.array([0, 1, 0]) + rng.normal(0, 0.2, 3)
            n /= np.linalg.norm(n)
            down = tuple(n)
            v, u = np.mgrid[0:h, 0:w]
            q = (n[0] * (u - w / 2) + n[1] * (v - h / 2)) / 100.0 + n[2]
            with np.errstate(divide="ignore"):
                depth = np.where(q > 0.01, rng.uniform(0.3, 10.0) / q, np.nan).astype(np.float32)
            depth *= (1 + rng.normal(0, 0.01, (h, w))).astype(np.float32)
        rare = 0.05 if i % 3 else 0.0002         # a too close within 20 px blocks every ground fill
        depth[rng.random((h, w)) < rng.random()] = np.nan
        depth[rng.random((h, w)) < rare] = np.inf
        depth[rng.random((h, w)) < rare] = -np.inf
        depth[rng.random((h, w)) < rare / 2.5] = 0.0
        intr = Intrinsics(100.0, 100.0, w / 2, h / 2, w, h, float(rng.choice([0.0, 0.12])))
        measured = np.isfinite(depth) & (depth > 0)
        for guard in (True, False):
            out = Consensus(EnhancerConfig(guard=guard)).enhance(
                DepthFrame(t_s=0.0, depth_m=depth, intrinsics=intr, down=down))
            assert out.depth_m.shape == depth.shape and out.depth_m.dtype == np.float32
            assert np.array_equal(out.depth_m[np.isinf(depth)], depth[np.isinf(depth)])
            assert not (np.isfinite(out.depth_m) & (out.depth_m <= 0)).any()
            assert ((out.confidence >= 0) & (out.confidence <= 1)).all()
            if not guard:
                assert (out.depth_m[measured] <= depth[measured]).all()
            ground_filled += bool(np.isclose(out.confidence, CONFIDENCE).any())
    assert ground_filled >= 10                   # the ground step did run on some of them


# --- the hover stage (enhancer.hover): temporal first, only while the vehicle is known still -----------

def _noisy_plane(rng, holes=None, sigma=0.01):
    depth = (4.0 * (1 + rng.normal(0, sigma, (H, W)))).astype(np.float32)
    if holes is not None:
        depth[holes] = np.nan
    return depth


def _frame(depth, t_s, still):
    return DepthFrame(t_s=t_s, depth_m=depth, intrinsics=INTR, still=still)


def test_hovering_averages_over_frames_and_moving_is_exactly_the_single_frame_result():
    rng = np.random.default_rng(3)
    frames = [_noisy_plane(rng) for _ in range(5)]
    hover, plain = Consensus(EnhancerConfig()), Consensus(EnhancerConfig())
    for i, d in enumerate(frames):
        out_h = hover.enhance(_frame(d, 1.0 + i / 30, still=True))
        out_p = plain.enhance(_frame(d, 1.0 + i / 30, still=False))
    err_h, err_p = np.abs(out_h.depth_m - 4.0).mean(), np.abs(out_p.depth_m - 4.0).mean()
    assert err_h < 0.7 * err_p                    # 5 frames agreeing (within 5 %): the noise falls further
    # the first moving frame carries nothing over from the hover
    d = _noisy_plane(rng)
    moved = hover.enhance(_frame(d, 1.2, still=False)).depth_m
    fresh = Consensus(EnhancerConfig()).enhance(_frame(d, 1.2, still=False)).depth_m
    assert np.array_equal(moved, fresh, equal_nan=True)


def test_without_the_guard_hovering_never_moves_a_measurement_farther_either():
    rng = np.random.default_rng(6)
    e = Consensus(EnhancerConfig(guard=False))
    for i in range(6):
        d = _noisy_plane(rng, sigma=0.02)
        out = e.enhance(_frame(d, 1.0 + i / 30, still=True)).depth_m
        assert (out <= d).all()                   # the running mean of earlier frames may be farther


def test_hover_off_ignores_still():
    rng = np.random.default_rng(4)
    a, b = Consensus(EnhancerConfig(hover=False)), Consensus(EnhancerConfig())
    for i in range(3):
        d = _noisy_plane(rng)
        out_a = a.enhance(_frame(d, 1.0 + i / 30, still=True)).depth_m
        out_b = b.enhance(_frame(d, 1.0 + i / 30, still=False)).depth_m
        assert np.array_equal(out_a, out_b, equal_nan=True)


def test_a_hole_bridged_from_earlier_frames_says_so_and_expires():
    rng = np.random.default_rng(5)
    holes = np.zeros((H, W), bool)
    holes[:, 30:50] = True                        # 20 px wide: too wide for a spatial fill
    e = Consensus(EnhancerConfig())               # temporal_frames 5
    t = [1.0 + i / 30 for i in range(8)]
    for i in range(4):                            # four agreeing frames
        e.enhance(_frame(_noisy_plane(rng), t[i], still=True))
    outs = [e.enhance(_frame(_noisy_plane(rng, holes), t[4 + k], still=True)) for k in range(3)]
    for out in outs[:2]:
        mid = out.depth_m[:, 38:42]
        assert np.isfinite(mid).all() and np.abs(mid - 4.0).max() < 0.2    # bridged from the hover
        assert (out.confidence[:, :20] == 1.0).all()
    assert np.allclose(outs[1].confidence[:, 38:42], 0.9)      # temporal's: 2 agreeing frames behind it
    assert np.isnan(outs[2].depth_m[:, 38:42]).all()    # stale for at most temporal_frames - 2 frames
    plain = Consensus(EnhancerConfig()).enhance(_frame(_noisy_plane(rng, holes), t[7], still=False))
    assert np.isnan(plain.depth_m[:, 38:42]).all()      # a single frame cannot know it
