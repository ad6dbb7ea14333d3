"""The `consensus` enhancer: smoothing that never moves a measurement farther, fills only inside flat,
well-measured neighbourhoods, unknown kept unknown."""

import dataclasses
import numpy as np
import pytest

from companion.config import EnhancerConfig
from companion.enhance import make_enhancer
from companion.enhance.classical import Consensus
from companion.frame import DepthFrame, Intrinsics
from tests.conftest import SHARED_DATA

H, W = 60, 80
INTR = Intrinsics(100.0, 100.0, W / 2 - 0.5, H / 2 - 0.5, W, H, 0.12)


def run(depth, **cfg) -> DepthFrame:
    frame = DepthFrame(t_s=0.0, depth_m=depth.astype(np.float32), intrinsics=INTR)
    return Consensus(dataclasses.replace(EnhancerConfig(), **cfg)).enhance(frame)


def test_registered_by_name():
    assert isinstance(make_enhancer("consensus", EnhancerConfig()), Consensus)


def test_noise_on_a_plane_averages_out_and_nothing_moves_farther():
    rng = np.random.default_rng(0)
    depth = (4.0 * (1 + rng.normal(0, 0.02, (H, W)))).astype(np.float32)
    out = run(depth)
    assert np.isfinite(out.depth_m).all()
    err_in = np.abs(depth - 4.0).mean()
    err_out = np.abs(out.depth_m - 4.0).mean()
    assert err_out < 0.6 * err_in
    assert (out.depth_m <= depth).all()          # never farther than measured
    assert (out.confidence == 1.0).all()


def test_a_thin_pole_before_a_wall_keeps_its_measured_depth():
    depth = np.full((H, W), 6.0, np.float32)
    depth[:, 40:42] = 1.5                        # 2 px wide: a minority in every window around it
    out = run(depth)
    assert (out.depth_m[:, 40:42] == 1.5).all()
    # the wall beside it is not pulled nearer by the pole either (it disagrees, so it is not averaged in)
    assert np.allclose(out.depth_m[:, :38], 6.0, rtol=1e-5)


def test_a_measurement_that_disagrees_is_left_exactly_as_measured():
    depth = np.full((H, W), 3.0, np.float32)
    depth[30, 40] = 3.9                          # 23 % off in inverse depth: not part of the consensus
    out = run(depth)
    assert out.depth_m[30, 40] == np.float32(3.9)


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


def test_on_a_real_low_light_scene_it_is_nearer_never_farther_and_covers_more():
    from companion.evaluate import band_metrics, scene_sequences
    (name, seq), = scene_sequences(str(SHARED_DATA / "middlebury2014"), "scenes:Adirondack", 3.0, 1, 0, 0)
    sample = seq[0]
    out = Consensus().enhance(sample.frame)
    raw = sample.frame.depth_m
    m = np.isfinite(raw) & (raw > 0)
    assert (out.depth_m[m] <= raw[m]).all()
    b_raw = band_metrics(raw, sample.gt_depth_m)
    b_out = band_metrics(out.depth_m, sample.gt_depth_m)
    assert b_out["0-2"].covered > b_raw["0-2"].covered
    assert b_out["0-2"].result()["absrel"] < b_raw["0-2"].result()["absrel"]
