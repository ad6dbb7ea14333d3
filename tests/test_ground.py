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
TRUE_GROUND = G.GroundPlane(0.0, 1.0 / (INTR.fy * 1.5), -INTR.cy / (INTR.fy * 1.5), 1000)   # 1.5 m below LEVEL


def pitched_down(deg):
    return (0.0, math.cos(math.radians(deg)), math.sin(math.radians(deg)))


def ground_depth(height_m=1.5, pitch_deg=0.0, intr=INTR, max_m=20.0):
    """The true depth of a level ground under a camera pitched down by pitch_deg; NaN above the horizon
    and beyond max_m (beyond the matcher's range; ground measured farther than HORIZON_M would
    count as standing, see ground_step)."""
    v, u = np.mgrid[0:intr.height, 0:intr.width].astype(np.float64)
    th = math.radians(pitch_deg)
    q = ((v - intr.cy) / intr.fy * math.cos(th) + math.sin(th)) / height_m     # 1/Z along the optical axis
    with np.errstate(divide="ignore"):
        z = np.where(q > 1.0 / max_m, 1.0 / q, np.nan)
    return z.astype(np.float32)


def off_by_px(depth, px):
    """``depth`` read ``px`` of disparity nearer (negative: farther), with INTR's baseline."""
    fb = INTR.fx * INTR.baseline_m
    return (fb / (fb / depth + px)).astype(np.float32)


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


def test_a_surface_with_the_ground_measured_beneath_it_is_not_the_ground():
    """A table top holding the most measurements within the tolerance, over a floor measured noisily
    all around it: the floor lies beyond it, so it is refused (MAX_BEYOND)."""
    rng = np.random.default_rng(5)
    floor = measured_like_low_light(ground_depth(1.5), rng, keep=0.6, noise=0.15)
    table = measured_like_low_light(ground_depth(0.6), rng, keep=0.6, noise=0.005)
    depth = floor.copy()
    depth[:, 256:] = table[:, 256:]                  # a fifth of the image; the floor the rest
    plane = G.fit_ground(depth, INTR, LEVEL)
    assert plane is None or plane.height_m(INTR) == pytest.approx(1.5, rel=0.05)
    # without the floor beneath it, the same table top would be taken for the ground
    alone = np.full_like(depth, np.nan)
    alone[:, 256:] = table[:, 256:]
    assert G.fit_ground(alone, INTR, LEVEL).height_m(INTR) == pytest.approx(0.6, rel=0.02)


def run(depth, down=LEVEL, **cfg) -> DepthFrame:
    return Consensus(dataclasses.replace(EnhancerConfig(), **cfg)).enhance(
        DepthFrame(t_s=0.0, depth_m=depth, intrinsics=INTR, down=down))


def test_holes_on_the_ground_take_the_planes_depth():
    truth = ground_depth(1.5)
    depth = truth.copy()
    holes = np.zeros((H, W), bool)
    # Scattered holes, measured ground all around (consensus fills them from the nearest neighbour:
    # nearer the horizon that is a row nearer by more than OBSTACLE_REL and OBSTACLE_PX, "standing"),
    # and a 10x20 px gap.
    holes[190:230:3, 10:310:3] = True
    holes[200:210, 150:170] = True
    depth[holes] = np.nan
    out = run(depth)
    ground = np.isclose(out.confidence, G.CONFIDENCE, rtol=0, atol=1e-6)
    assert np.isfinite(out.depth_m[holes]).all()        # consensus's own fills or the ground's
    # The plane's depth: in the holes within 1 % of the truth (its fit reads consensus's smoothed
    # measurements, and a 15x15 mean cut at the image's bottom edge is a little farther there); the
    # ground measured takes it too, out to 19.5 m, within 0.05 px of disparity.
    np.testing.assert_allclose(out.depth_m[ground & holes], truth[ground & holes], rtol=0.01)
    fb = INTR.fx * INTR.baseline_m
    np.testing.assert_allclose(fb / out.depth_m[ground], fb / truth[ground], rtol=0, atol=0.05)
    assert ground[~holes].sum() > 10 * holes.sum()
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


def test_what_lies_beyond_the_ground_comes_back_to_it():
    """Far mismatches below the horizon (a patch reading three times the ground's depth) take the
    ground's depth, with the ground's confidence; what stands on the ground, what lies above the
    horizon, and what is beyond the ground by less than BEYOND_REL / BEYOND_PX beside something
    standing keep their values. Away from anything standing, that last is ground seen and takes the
    plane's depth like the rest of the floor."""
    truth = ground_depth(1.5)
    depth = truth.copy()
    depth[200:206, 100:110] = 3.0 * truth[200:206, 100:110]      # a far mismatch on the ground
    depth[200:206, 180:190] = 1.03 * truth[200:206, 180:190]     # within the tolerance, open floor
    depth[200:206, 236:244] = 1.03 * truth[200:206, 236:244]     # ... and beside the post
    depth[150:230, 250:260] = 2.0                                # a post standing on the ground
    depth[40:60, 40:60] = 12.0                                   # above the horizon: a wall, say
    out, off = run(depth), run(depth, ground=False)
    for back in (np.s_[202:204, 102:108], np.s_[202:204, 182:188]):
        np.testing.assert_allclose(out.depth_m[back], truth[back], rtol=0.01)
        assert np.allclose(out.confidence[back], G.CONFIDENCE)
    assert (off.depth_m[202:204, 102:108] > 2.5 * truth[202:204, 102:108]).all()   # consensus alone keeps it
    for keep in (np.s_[202:204, 238:242], np.s_[160:220, 252:258], np.s_[45:55, 45:55]):
        np.testing.assert_array_equal(out.depth_m[keep], off.depth_m[keep])
    no_down = run(depth, down=None)
    np.testing.assert_array_equal(no_down.depth_m[202:204, 102:108], off.depth_m[202:204, 102:108])


def bound_left_not_right(depth, truth, left, right):
    """Far readings (3x the ground) placed at ``left`` and ``right``: the true ground's bound brings the
    left one back to the ground and leaves the right one. Returns the bound mask."""
    for where in (left, right):
        depth[where] = 3.0 * truth[where]
    _, over, z = G.ground_step(depth, np.zeros((H, W), np.uint8), TRUE_GROUND, INTR)
    assert (over[left] > 0).all()
    np.testing.assert_allclose(z[left], truth[left], rtol=1e-4)
    assert not over[right].any()
    return over


def test_the_bound_holds_only_where_the_ground_is_measured_around_it():
    """A plane can be wrong where the floor is barely measured (at 3 lux, a room's floor: planes 0.3-0.55
    m too high, docs/models.md). So a depth beyond the ground moves to it only with ground measurements
    on all four sides within WINDOW_PX // 2: here the ground is measured in the left half only, and the
    same far reading moves there and keeps its value in the right half."""
    truth = ground_depth(1.5)
    depth = truth.copy()
    depth[:, W // 2:] = np.nan                                     # the right half's ground unmeasured
    over = bound_left_not_right(depth, truth, np.s_[200:204, 60:66], np.s_[200:204, 250:256])
    assert not over[:, W // 2:].any()


def test_ground_seen_around_a_pixel_is_within_a_pixel_of_disparity():
    """At range the matcher's sub-pixel error is many per cent of the disparity (at 4 m here, 0.4 px is
    9 %), so the ground seen around a pixel is a measurement within SUPPORT_PX of the plane's disparity,
    not within the fit's 3 %: a floor read 0.4 px off, alternately near and far, lets the bound act, and
    one read 1.5 px off does not."""
    truth = ground_depth(1.5, max_m=8.0)
    cols = np.arange(W)[None, :]
    depth = off_by_px(truth, np.where(cols < W // 2, 0.4, 1.5) * np.where(cols % 2 == 0, 1.0, -1.0))
    bound_left_not_right(depth, truth, np.s_[170:176, 60:66], np.s_[170:176, 250:256])   # about 4 m away


def test_what_stands_on_the_ground_is_nearer_than_it_by_more_than_a_pixel():
    """A floor read 0.6 px off, alternately near and far (at 4 m, 13 %), is ground: its holes take the
    plane's depth. Something 1.5 px nearer than the ground beside a hole stands on it and keeps the hole
    open."""
    truth = ground_depth(1.5, max_m=8.0)
    depth = off_by_px(truth, np.where(np.arange(W) % 2 == 0, 0.6, -0.6)[None, :])
    open_, beside = np.s_[170:176, 60:70], np.s_[170:176, 240:250]      # about 4 m away
    depth[176:180, 252:262] = off_by_px(truth[176:180, 252:262], 1.5)   # a low box beside the second
    holes = np.zeros((H, W), np.uint8)
    for gap in (open_, beside):
        depth[gap] = np.nan
        holes[gap] = 255
    fill, _, z = G.ground_step(depth, holes, TRUE_GROUND, INTR)
    assert (fill[open_] > 0).all()
    np.testing.assert_allclose(z[open_], truth[open_], rtol=1e-4)
    assert not fill[beside].any()


def test_the_ground_seen_takes_the_planes_depth():
    """The plane is fitted to thousands of measurements, so it is less noisy than any one: a floor read
    up to 0.8 px off at random (at 4 m, 17 %) takes the plane's depth, except around something standing
    on it, where the floor keeps its measurements (all but those the bound brings back: farther than
    the ground by more than BEYOND_PX)."""
    rng = np.random.default_rng(7)
    truth = ground_depth(1.5, max_m=8.0)
    depth = off_by_px(truth, rng.uniform(-0.8, 0.8, (H, W)))
    box, beside = np.s_[150:180, 250:260], np.s_[160:185, 263:268]
    depth[box] = truth[180, 255]                     # a box's face, standing on the floor at row 180
    open_floor = np.s_[170:230, 40:200]
    fill, over, z = G.ground_step(depth, np.zeros((H, W), np.uint8), TRUE_GROUND, INTR)
    assert (fill[open_floor] > 0).all()
    np.testing.assert_allclose(z[open_floor], truth[open_floor], rtol=1e-4)
    assert not fill[box].any() and not fill[beside].any()
    # The whole enhancer, with the plane it fits itself: nearer the truth than its smoothing alone.
    fb = INTR.fx * INTR.baseline_m
    def err_px(out):
        return np.abs(fb / out.depth_m[open_floor] - fb / truth[open_floor]).mean()
    out, off = run(depth), run(depth, ground=False)
    assert np.isclose(out.confidence[open_floor], G.CONFIDENCE).all()
    assert err_px(out) < 0.5 * err_px(off)
    kept = ~np.isclose(out.confidence[beside], G.CONFIDENCE)
    assert kept.mean() > 0.6
    np.testing.assert_array_equal(out.depth_m[beside][kept], off.depth_m[beside][kept])
    # With the sector guard off, nothing else keeps a sector from reading farther than measured: the
    # plane's depth is taken only where it is nearer.
    unguarded = run(depth, guard=False)
    floor_in, floor_out = depth[open_floor], unguarded.depth_m[open_floor]
    assert (floor_out <= floor_in).all()
    taken = np.isclose(unguarded.confidence[open_floor], G.CONFIDENCE)
    assert 0.3 < taken.mean() < 0.7 and (floor_out[taken] < floor_in[taken]).all()
