"""Ground-plane fills (companion/enhance/ground.py, step 3 of `consensus`): the plane is found when the
frame shows ground and only then, holes are filled only between ground measurements and never beside
something standing on the ground, and the fill is the plane's depth, within 1 % of the truth."""

import dataclasses
import math

import numpy as np
import pytest

from companion.config import EnhancerConfig
from companion.enhance import ground as G
from companion.enhance.classical import Consensus
from companion.frame import DepthFrame, Intrinsics, Mount, down_in_camera

H, W = 240, 320
INTR = Intrinsics(150.0, 150.0, W / 2 - 0.5, H / 2 - 0.5, W, H, 0.12)
LEVEL = (0.0, 1.0, 0.0)                          # gravity in a level camera's frame


def pitched_down(deg):
    return (0.0, math.cos(math.radians(deg)), math.sin(math.radians(deg)))


def ground_depth(height_m=1.5, pitch_deg=0.0, intr=INTR, max_m=20.0):
    """The true depth of a level ground under a camera pitched down by pitch_deg; NaN above the horizon
    and beyond max_m (beyond the matcher's range; ground measured farther than HORIZON_M would
    count as standing, see ground_fills)."""
    v, u = np.mgrid[0:intr.height, 0:intr.width].astype(np.float64)
    th = math.radians(pitch_deg)
    q = ((v - intr.cy) / intr.fy * math.cos(th) + math.sin(th)) / height_m     # 1/Z along the optical axis
    with np.errstate(divide="ignore"):
        z = np.where(q > 1.0 / max_m, 1.0 / q, np.nan)
    return z.astype(np.float32)


def measured_like_low_light(depth, rng, keep=0.15, noise=0.01):
    """A sparse, noisy measurement of it, as at 3 lux: most pixels holes."""
    out = depth * (1 + rng.normal(0, noise, depth.shape)).astype(np.float32)
    out[rng.random(depth.shape) > keep] = np.nan
    return out


def test_a_level_ground_is_found_with_its_height_and_normal():
    rng = np.random.default_rng(0)
    depth = measured_like_low_light(ground_depth(1.5), rng)
    plane = G.fit_ground(depth, INTR, LEVEL)
    assert plane is not None
    assert plane.height_m(INTR) == pytest.approx(1.5, rel=0.02)
    assert np.degrees(np.arccos(plane.normal(INTR) @ np.array(LEVEL))) < 1.0
    assert G.fit_ground(depth, INTR, None) is None              # which way is down unknown: no ground


def test_a_pitched_camera_finds_the_ground_where_its_attitude_says_and_only_there():
    rng = np.random.default_rng(1)
    depth = measured_like_low_light(ground_depth(2.0, pitch_deg=25.0), rng)
    plane = G.fit_ground(depth, INTR, pitched_down(25.0))
    assert plane is not None
    assert plane.height_m(INTR) == pytest.approx(2.0, rel=0.02)
    np.testing.assert_allclose(plane.normal(INTR), pitched_down(25.0), atol=0.01)
    # The same ground, but the attitude says level: 25 deg is more tilt than a slope or an attitude
    # error explains, so it is not the ground.
    assert G.fit_ground(depth, INTR, LEVEL) is None
    assert G.fit_ground(depth, INTR, pitched_down(15.0)) is not None     # within MAX_TILT_DEG


def test_the_ground_is_found_among_obstacles_standing_on_it():
    rng = np.random.default_rng(2)
    truth = ground_depth(1.5)
    truth[80:200, 40:120] = 4.0                  # a box in front
    truth[60:180, 220:250] = 2.5                 # a post
    plane = G.fit_ground(measured_like_low_light(truth, rng), INTR, LEVEL)
    assert plane is not None and plane.height_m(INTR) == pytest.approx(1.5, rel=0.03)


@pytest.mark.parametrize("what", ["wall", "too high", "rolled", "too few"])
def test_no_plane_where_nothing_looks_like_ground(what):
    rng = np.random.default_rng(3)
    if what == "wall":                           # fronto-parallel: no change with the row
        depth = np.full((H, W), 3.0, np.float32)
    elif what == "too high":                     # a "ground" 40 m below: beyond HEIGHT_M
        depth = ground_depth(40.0, max_m=1e9)
    elif what == "rolled":                       # inverse depth changing as fast across as down
        v, u = np.mgrid[0:H, 0:W]
        q = ((v - INTR.cy) + (u - INTR.cx)) / (INTR.fy * 1.5)
        with np.errstate(divide="ignore"):
            depth = np.where(q > 0.01, 1.0 / q, np.nan).astype(np.float32)
    else:
        depth = np.full((H, W), np.nan, np.float32)
        depth[-1, :300] = ground_depth(1.5)[-1, :300]    # 300 measured, 150 of them kept
    assert G.fit_ground(measured_like_low_light(depth, rng, keep=0.5), INTR, LEVEL) is None


def run(depth, down=LEVEL, **cfg) -> DepthFrame:
    return Consensus(dataclasses.replace(EnhancerConfig(), **cfg)).enhance(
        DepthFrame(t_s=0.0, depth_m=depth, intrinsics=INTR, down=down))


def test_holes_on_the_ground_take_the_planes_depth():
    truth = ground_depth(1.5)
    depth = truth.copy()
    holes = np.zeros((H, W), bool)
    # Scattered holes, measured ground all around (consensus fills them from the nearest neighbour:
    # nearer the horizon that is a row nearer by more than OBSTACLE_REL, "standing"), and a 10x20 px gap.
    holes[190:230:3, 10:310:3] = True
    holes[200:210, 150:170] = True
    depth[holes] = np.nan
    out = run(depth)
    ground = np.isclose(out.confidence, G.CONFIDENCE, rtol=0, atol=1e-6)
    assert np.isfinite(out.depth_m[holes]).all()        # consensus's own fills or the ground's
    # The plane's depth: within 1 % of the truth (its fit reads consensus's smoothed measurements, and
    # a 15x15 mean cut at the image's bottom edge is a little farther there).
    np.testing.assert_allclose(out.depth_m[ground], truth[ground], rtol=0.01)
    assert ground[201:209, 154:166].all()                                          # the gap's middle
    for off in (run(depth, ground=False), run(depth, down=None)):
        assert np.isnan(off.depth_m[203:207, 156:164]).all()     # consensus's own fills leave it open


def test_no_fill_beside_an_obstacle_beyond_the_ground_seen_or_the_fill_range():
    truth = ground_depth(1.5)
    depth = truth.copy()
    depth[140:230, 200:210] = 3.0                # a post standing on the ground (nearer than the ground)
    depth[180:185, 214:218] = np.nan             # a gap 4-8 px from it
    depth[180:185, 280:284] = np.nan             # the same gap far from it
    depth[:, :60] = np.nan                       # a band with no ground measured left of it
    out = run(depth)
    assert np.isnan(out.depth_m[181:184, 215:217]).all()
    assert np.isfinite(out.depth_m[180:185, 280:284]).all()
    assert np.isnan(out.depth_m[130:, :55]).all()    # extrapolation: no ground seen to its left
    # nothing where the ground would be beyond MAX_FILL_M, nor above the horizon
    far = ground_depth(1.5, max_m=1e9) >= G.MAX_FILL_M
    assert np.isnan(out.depth_m[far]).all()


def test_too_close_blocks_and_confidence_min_above_the_fill_confidence_turns_it_off():
    truth = ground_depth(1.5)
    depth = truth.copy()
    depth[190:200, 140:150] = np.nan
    depth[195, 160] = -np.inf                    # too close: something right in front of the camera
    assert np.isnan(run(depth).depth_m[195, 149])
    depth[195, 160] = truth[195, 160]
    assert np.isfinite(run(depth).depth_m[195, 145])
    assert np.isnan(run(depth, confidence_min=0.7).depth_m[195, 145])


def test_the_same_input_always_gives_the_same_output():
    rng = np.random.default_rng(4)
    depth = measured_like_low_light(ground_depth(1.2, pitch_deg=5.0), rng)
    a, b = run(depth), run(depth.copy())
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert np.isfinite(a.depth_m).sum() > np.isfinite(run(depth, ground=False).depth_m).sum()


def test_down_comes_from_the_attitude_and_the_mount():
    np.testing.assert_allclose(down_in_camera(0.0, 0.0, Mount()), LEVEL, atol=1e-12)
    # nose down 10 deg (MAVLink pitch is positive nose up): the camera looks down, gravity gains +z
    np.testing.assert_allclose(down_in_camera(0.0, math.radians(-10), Mount()), pitched_down(10.0), atol=1e-12)
    # a camera mounted tilted up 10 deg on a level vehicle: the other way
    np.testing.assert_allclose(down_in_camera(0.0, 0.0, Mount(pitch_deg=10.0)), pitched_down(-10.0), atol=1e-12)
    # rolled right wing down: the camera's right (+x) now points partly down
    d = down_in_camera(math.radians(20), 0.0, Mount())
    assert d[0] == pytest.approx(math.sin(math.radians(20))) and d[1] == pytest.approx(math.cos(math.radians(20)))
