"""Laser/camera scale fusion: geometry, convergence in a simulated flight, fall-backs, properties.

The world is exact analytic geometry (a level floor, a wall ahead and boxes standing on the floor)
ray-cast per pixel here; the simulated ZED depth is ``scale * Z + offset`` plus stereo noise growing
with Z^2 and holes; the simulated LIDAR-Lite is the true beam range, noisy and quantised to 1 cm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

from companion.config import CameraConfig, FusionConfig, RangefinderConfig
from companion.frame import Attitude, DepthFrame, Intrinsics, Mount, RangeSample
from companion.fusion import (ScaleFusion, body_from_camera, ground_plane_camera, level_from_body,
                              predicted_ground_depth)

INTR = Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360)
HALF = INTR.scaled(320, 180)        # the flights run at half resolution to keep the suite fast
SMALL = Intrinsics(264.0 / 8, 264.0 / 8, 39.5, 22.0, 80, 45)


@dataclass
class World:
    """Level floor at z = 0 (level frame, z down), a wall x = wall_x_m, boxes (x0, x1, y0, y1, height)."""

    wall_x_m: float = 12.0
    boxes: list = field(default_factory=lambda: [(4.0, 5.0, -0.6, 0.4, 0.7)])
    floor_slope_deg: float = 0.0        # the floor rises ahead by this angle (boxes stand on z = 0)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter t of the first hit (dirs N x 3, any length), inf when nothing is hit."""
        t = np.full(dirs.shape[0], np.inf)
        n = np.array([math.tan(math.radians(self.floor_slope_deg)), 0.0, 1.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            nd = dirs @ n
            tf = -(origin @ n) / nd
            t = np.where((nd > 0) & (tf > 0), tf, t)
            tw = (self.wall_x_m - origin[0]) / dirs[:, 0]
            t = np.where((dirs[:, 0] > 0) & (tw > 0) & (tw < t), tw, t)
            for x0, x1, y0, y1, hgt in self.boxes:
                lo = np.array([x0, y0, -hgt]) - origin
                hi = np.array([x1, y1, 0.0]) - origin
                a, b = lo / dirs, hi / dirs
                tmin = np.nanmax(np.minimum(a, b), axis=1)
                tmax = np.nanmin(np.maximum(a, b), axis=1)
                hit = (tmax >= tmin) & (tmin > 0)
                t = np.where(hit & (tmin < t), tmin, t)
        return t


def true_depth(world: World, intr: Intrinsics, mount: Mount, alt_m: float, roll: float, pitch: float):
    """Z (HxW, metres) of every pixel."""
    xn = (np.arange(intr.width) - intr.cx) / intr.fx
    yn = (np.arange(intr.height) - intr.cy) / intr.fy
    xx, yy = np.meshgrid(xn, yn)
    rays_c = np.stack([xx, yy, np.ones_like(xx)], axis=-1).reshape(-1, 3)
    r_lb = level_from_body(roll, pitch)
    dirs = rays_c @ (r_lb @ body_from_camera(mount)).T
    origin = np.array([0.0, 0.0, -alt_m]) + r_lb @ np.array([mount.x_m, mount.y_m, mount.z_m])
    return world.cast(origin, dirs).reshape(intr.height, intr.width).astype(np.float32)


def laser_range_m(world: World, rcfg: RangefinderConfig, alt_m: float, roll: float, pitch: float) -> float:
    r_lb = level_from_body(roll, pitch)
    beam = np.array([0.0, 0.0, 1.0]) if rcfg.orientation == "down" else np.array([1.0, 0.0, 0.0])
    origin = np.array([0.0, 0.0, -alt_m]) + r_lb @ np.array([rcfg.mount_x_m, rcfg.mount_y_m, rcfg.mount_z_m])
    return float(world.cast(origin, (r_lb @ beam)[None, :])[0])


def camera_depth(z_true: np.ndarray, scale: float, offset_m: float, rng, sigma_d_px=0.15, holes=0.1,
                 intr: Intrinsics = INTR):
    """What a mis-scaled stereo camera reports: NaN holes, +inf beyond 20 m, noise ~ Z^2."""
    z = scale * z_true + offset_m
    z = z + rng.standard_normal(z.shape).astype(np.float32) * (z_true ** 2 * sigma_d_px
                                                                / (intr.fx * intr.baseline_m))
    z = z.astype(np.float32)
    z[~np.isfinite(z_true) | (z > 20.0)] = np.inf
    z[rng.random(z.shape) < holes] = np.nan
    return z


def scale_error(depth: np.ndarray, z_true: np.ndarray) -> float:
    """|median(Z_out / Z_true) - 1| over pixels valid in both (the error fusion is meant to remove)."""
    ok = np.isfinite(depth) & np.isfinite(z_true) & (z_true < 20.0)
    return abs(float(np.median(depth[ok] / z_true[ok])) - 1.0)


def median_rel_error(depth: np.ndarray, z_true: np.ndarray) -> float:
    ok = np.isfinite(depth) & np.isfinite(z_true) & (z_true < 20.0)
    return float(np.median(np.abs(depth[ok] / z_true[ok] - 1.0)))


def flight(t_s: float):
    """Altitude (m), roll, pitch (rad), wall distance (m): a forward flight with climb and wobble."""
    alt = 1.6 + 0.25 * t_s + 0.1 * math.sin(2.0 * t_s)
    roll = math.radians(4.0) * math.sin(0.9 * t_s + 0.3)
    pitch = math.radians(-5.0) + math.radians(3.0) * math.sin(1.3 * t_s)
    return alt, roll, pitch, 12.0 - 1.5 * t_s


def run_flight(scale, offset_m, *, seconds=3.0, fps=30.0, laser_hz=50.0, mount=Mount(pitch_deg=-10.0, x_m=0.1),
               rcfg=RangefinderConfig(), fcfg=FusionConfig(), laser_ok=lambda t: True, seed=1,
               world_fn=lambda t: World(12.0 - 1.5 * t, [(5.0 - 1.5 * t, 6.0 - 1.5 * t, -0.6, 0.4, 0.7)]),
               intr=HALF, attitude_error_rad=(0.0, 0.0)):
    """Fly; yield per frame (t_s, fused FusionResult, z_true, unfused depth)."""
    rng = np.random.default_rng(seed)
    fusion = ScaleFusion(fcfg, rcfg, CameraConfig())
    laser_dt = 1.0 / laser_hz
    next_laser, sample = 0.0, None
    out = []
    for i in range(int(seconds * fps)):
        t = i / fps
        while next_laser <= t:   # the newest laser sample at the time the frame is processed
            alt, roll, pitch, _ = flight(next_laser)
            r = laser_range_m(world_fn(next_laser), rcfg, alt, roll, pitch) + rng.normal(0, 0.02)
            if laser_ok(next_laser):
                sample = RangeSample(next_laser, int(round(r * 100)), rcfg.min_cm, rcfg.max_cm)
            next_laser += laser_dt
        alt, roll, pitch, _ = flight(t)
        z = true_depth(world_fn(t), intr, mount, alt, roll, pitch)
        cam = camera_depth(z, scale, offset_m, rng, intr=intr)
        frame = DepthFrame(t, cam, intr, mount, "test", i)
        reported = Attitude(t, roll + attitude_error_rad[0], pitch + attitude_error_rad[1])
        res = fusion.update(frame, sample, reported, t + 0.01)
        out.append((t, res, z, cam))
    return out


def hover_update(fusion: ScaleFusion, cam: np.ndarray, t_s: float, seq: int, range_m: float,
                 rcfg: RangefinderConfig, mount: Mount, roll: float = 0.0, pitch: float = 0.0,
                 intr: Intrinsics = HALF) -> "FusionResult":
    """One frame of a hovering camera: depth ``cam`` at ``t_s``, the laser reading ``range_m`` then."""
    return fusion.update(DepthFrame(t_s, cam, intr, mount, "test", seq),
                         RangeSample(t_s, int(round(range_m * 100)), rcfg.min_cm, rcfg.max_cm),
                         Attitude(t_s, roll, pitch), t_s + 0.01)


def level_floor_at_2m():
    """(rangefinder config, mount, true depth, laser range): camera 2 m up over an endless floor."""
    rcfg = RangefinderConfig()
    mount = Mount(pitch_deg=-10.0, x_m=0.1)
    world = World(1e6, [])
    return rcfg, mount, true_depth(world, HALF, mount, 2.0, 0.0, 0.0), laser_range_m(world, rcfg, 2.0, 0.0, 0.0)


def time_to_within(results, limit=0.02) -> float:
    """First time after which the fused scale error stays within ``limit``."""
    t_ok = math.inf
    for t, res, z, _ in results:
        if scale_error(res.frame.depth_m, z) <= limit:
            t_ok = min(t_ok, t)
        else:
            t_ok = math.inf
    return t_ok


# --- geometry -------------------------------------------------------------------------------------
def test_zero_mount_looks_forward_and_pitch_up_is_up():
    r = body_from_camera(Mount())
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)   # optical axis -> forward
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)   # image right -> body right
    up = body_from_camera(Mount(pitch_deg=30.0)) @ [0, 0, 1]
    assert up[2] < 0 and up[0] > 0                                         # pitched up: z (down) < 0
    right = body_from_camera(Mount(yaw_deg=90.0)) @ [0, 0, 1]
    np.testing.assert_allclose(right, [0, 1, 0], atol=1e-12)


def test_predicted_ground_depth_matches_ray_cast_floor():
    mount = Mount(pitch_deg=-20.0, x_m=0.1, z_m=0.05)
    rcfg = RangefinderConfig(mount_x_m=-0.05, mount_z_m=0.08)
    roll, pitch, alt = math.radians(5.0), math.radians(-7.0), 2.3
    world = World(wall_x_m=1e6, boxes=[])
    z_true = true_depth(world, INTR, mount, alt, roll, pitch)
    r = laser_range_m(world, rcfg, alt, roll, pitch)
    n, d = ground_plane_camera(r, roll, pitch, np.array([-0.05, 0.0, 0.08]), mount)
    xn = ((np.arange(640) - INTR.cx) / INTR.fx)[None, :]
    yn = ((np.arange(360) - INTR.cy) / INTR.fy)[:, None]
    z_pred = predicted_ground_depth(n, d, xn, yn)
    ok = np.isfinite(z_true) & (z_true < 50)
    assert ok.sum() > 50000
    np.testing.assert_allclose(z_pred[ok], z_true[ok], rtol=1e-4)
    assert np.all(np.isnan(z_pred[~np.isfinite(z_true)]))    # rays above the horizon miss the floor


# --- convergence ----------------------------------------------------------------------------------
@pytest.mark.parametrize("scale,offset_m", [(1.10, 0.03), (1.15, -0.03), (0.80, 0.04), (1.20, 0.05)])
def test_fused_depth_within_2_percent_within_2_s(scale, offset_m):
    results = run_flight(scale, offset_m, seconds=2.5)
    t_ok = time_to_within(results)
    assert t_ok <= 2.0, f"scale {scale}: fused depth not within 2 % by 2 s (from {t_ok})"
    t, res, z, cam = results[-1]
    assert res.state == "fused"
    assert scale_error(cam, z) > 0.08                         # the camera alone is far off
    assert res.scale == pytest.approx(scale, abs=0.01) and res.offset_m == pytest.approx(offset_m, abs=0.02)
    assert median_rel_error(res.frame.depth_m, z) < 0.5 * median_rel_error(cam, z)


def _fit(scale: float, offset_m: float, depths_m, n_px: int, sigma_rel: float = 0.02) -> "FrameFit":
    """A ground fit as _fit_scale reports it: exact (scale, offset) seen at ``depths_m``, with n_px
    independent pixels of relative noise sigma_rel spread over them."""
    from companion.fusion.ground import FrameFit
    zp = np.repeat(np.asarray(depths_m, float), max(1, n_px // len(depths_m)))
    w = 1.0 / (sigma_rel * zp) ** 2
    zm = scale * zp + offset_m
    info = np.array([[np.sum(w * zp * zp), np.sum(w * zp)], [np.sum(w * zp), np.sum(w)]])
    vec = np.array([np.sum(w * zp * zm), np.sum(w * zm)])
    return FrameFit(scale, offset_m, zp.size, sigma_rel, info, vec,
                    float(np.sum(w * zp) / np.sum(w)), float(np.sum(w * zm) / np.sum(w)), float(1.0 / np.sum(w)))


def test_filter_keeps_the_offset_when_the_ground_cannot_tell_it_from_the_scale():
    """Ground at a single depth says only scale * Z + offset there: the filter moves along that
    constraint from its prior (offset 0) instead of inventing an offset, and the depth it predicts
    at that distance is the measured one."""
    f = ScaleFusion(FusionConfig(), RangefinderConfig())
    for i in range(30):
        f._advance(_fit(1.15 + 0.02 * (-1) ** i, 0.2, [3.0], 3000), None, i / 15)
    est = f.filter.est
    assert abs(est.offset_m) < 0.05                      # the 0.2 m "offset" is not observable here
    assert est.scale * 3.0 + est.offset_m == pytest.approx(1.15 * 3.0 + 0.2, rel=0.01)
    # Ground over 1.5-6 m separates them, and the filter follows.
    for i in range(30, 120):
        f._advance(_fit(1.15, 0.05, [1.5, 3.0, 6.0], 3000), None, i / 15)
    assert f.filter.est.scale == pytest.approx(1.15, abs=0.01) and f.filter.est.offset_m == pytest.approx(0.05, abs=0.02)


def test_one_frame_with_many_pixels_does_not_outvote_the_filter():
    """A frame's errors are correlated over the whole ground: ten times the pixels is not ten
    frames' worth. After a settled estimate, one biased frame (+4 %) with 20x the pixels moves the
    scale by well under a percent."""
    f = ScaleFusion(FusionConfig(), RangefinderConfig())
    rng = np.random.default_rng(1)
    for i in range(60):
        f._advance(_fit(1.10 * (1 + 0.01 * rng.standard_normal()), 0.0, [2.0, 3.0, 4.5], 800), None, i / 15)
    before = f.filter.est.scale
    f._advance(_fit(1.10 * 1.04, 0.0, [2.0, 3.0, 4.5], 16000), None, 60 / 15)
    assert abs(f.filter.est.scale - before) < 0.006 * before


@pytest.mark.parametrize("slope_deg", [-6.0, 4.0, 10.0])
def test_sloped_ground_is_fitted_not_assumed_level(slope_deg):
    # The laser measures the spot below; the camera sees ground that rises (or falls) ahead. Assuming
    # level ground here was measured 14 % (4 deg) to 31 % (10 deg) wrong, and a disagreement at -6 deg;
    # the normal is fitted from the camera's own points, which a pure scale error leaves unchanged.
    world = lambda t: World(1e6, [(5.0 - 1.5 * t, 6.0 - 1.5 * t, -0.6, 0.4, 0.7)], slope_deg)
    results = run_flight(1.15, 0.0, seconds=0.7, world_fn=world)
    t, res, z, cam = results[-1]
    assert res.state == "fused"
    assert scale_error(res.frame.depth_m, z) < 0.02
    assert res.scale == pytest.approx(1.15, abs=0.015)


def test_attitude_error_of_two_degrees_is_absorbed_by_the_ground_fit():
    results = run_flight(1.2, 0.0, seconds=0.7, attitude_error_rad=(math.radians(1.0), math.radians(-2.0)))
    t, res, z, cam = results[-1]
    assert res.state == "fused" and scale_error(res.frame.depth_m, z) < 0.02


def test_forward_laser_gives_the_ratio_at_the_beam_pixel():
    rcfg = RangefinderConfig(orientation="forward", mount_x_m=0.1, mount_y_m=0.05, mount_z_m=0.0)
    mount = Mount(x_m=0.1, y_m=-0.06)
    results = run_flight(1.15, 0.0, seconds=1.5, rcfg=rcfg, mount=mount,
                         world_fn=lambda t: World(8.0 - 1.5 * t, []))
    t, res, z, cam = results[-1]
    assert res.state == "fused"
    assert res.scale == pytest.approx(1.15, abs=0.02)
    assert scale_error(res.frame.depth_m, z) < 0.02
    assert not res.ground_mask.any()                          # no ground model with a forward beam


def test_ground_mask_covers_floor_not_box_or_wall():
    results = run_flight(1.2, 0.0, seconds=1.0)
    t, res, z, cam = results[-1]
    alt, roll, pitch, wall = flight(t)
    world = World(wall, [])
    floor_only = true_depth(World(1e6, []), HALF, Mount(pitch_deg=-10.0, x_m=0.1), alt, roll, pitch)
    on_floor = np.isfinite(z) & np.isclose(z, floor_only, rtol=1e-4) & np.isfinite(cam)
    off_floor = np.isfinite(z) & (z < 0.85 * floor_only) & np.isfinite(cam)   # box and wall pixels
    assert on_floor.sum() > 2500 and off_floor.sum() > 250
    assert res.ground_mask[on_floor].mean() > 0.9
    assert res.ground_mask[off_floor].mean() < 0.05
    assert not res.ground_mask[~np.isfinite(cam)].any()      # unknown depth is never called ground
    del world


@pytest.mark.parametrize("scale", [1.2, 0.85])
def test_a_near_wall_does_not_pull_the_scale(scale):
    """Hovering 5 m from a wall that fills the far half of the ground window: the wall's base looks
    like ground seen with a smaller scale. Each frame's own estimate must stay on the ground's."""
    from companion.fusion.ground import _too_flat_for_ground
    world = World(5.0, [])
    rcfg = RangefinderConfig()
    mount = Mount(pitch_deg=-10.0, x_m=0.1)
    rng = np.random.default_rng(4)
    alt, roll, pitch = 2.0, 0.0, 0.0
    z = true_depth(world, HALF, mount, alt, roll, pitch)
    floor_only = true_depth(World(1e6, []), HALF, mount, alt, roll, pitch)
    wall = np.isfinite(z) & (z < 0.95 * floor_only)
    assert wall[HALF.height // 2:].mean() > 0.2              # the wall is in the lower (ground) half
    r = laser_range_m(world, rcfg, alt, roll, pitch)
    for i in range(5):
        fusion = ScaleFusion(FusionConfig(), rcfg, CameraConfig())   # a fresh estimate from each frame
        cam = camera_depth(z, scale, 0.0, rng, intr=HALF)
        res = hover_update(fusion, cam, 0.1 * i, i, r, rcfg, mount, roll, pitch)
        assert res.state == "fused"
        assert abs(res.raw_scale / scale - 1.0) < 0.02, (i, res.raw_scale)
    # The test itself: scale-invariant, the wall flat, the floor not.
    a = _too_flat_for_ground(z.astype(np.float64), floor_only.astype(np.float64), k=6)
    b = _too_flat_for_ground(1.3 * z.astype(np.float64), floor_only.astype(np.float64), k=6)
    assert np.array_equal(a, b)
    inner = np.zeros_like(wall)
    inner[8:-8] = True
    floor = inner & np.isfinite(z) & np.isclose(z, floor_only, rtol=1e-4)
    assert a[inner & wall & (floor_only < 20)].mean() > 0.8 and a[floor].mean() < 0.02


@pytest.mark.parametrize("scale", [1.2, 0.8])
def test_the_estimate_does_not_depend_on_the_scale_it_corrects(scale):
    """One camera frame, reported as it is and multiplied by ``scale``: the same pixels, noise and
    mismatches, so the fit must come out ``scale`` times larger and the corrected depth the same. The
    dark matcher's far tail (a tenth of the pixels 20-40 % long) is what tells: a candidate window
    centred on scale 1 kept that tail for one camera and cut it for the other (3 lux: 1-3 % apart)."""
    world = World(12.0, [])
    rcfg = RangefinderConfig()
    mount = Mount(pitch_deg=-10.0, x_m=0.1)
    alt, roll, pitch = 1.8, 0.0, math.radians(-4.0)
    z = true_depth(world, HALF, mount, alt, roll, pitch)
    rng = np.random.default_rng(11)
    cam = camera_depth(z, 1.0, 0.0, rng, sigma_d_px=0.3, intr=HALF)
    tail = np.isfinite(cam) & (rng.random(cam.shape) < 0.1)
    cam[tail] *= rng.uniform(1.2, 1.4, size=int(tail.sum())).astype(np.float32)
    r = laser_range_m(world, rcfg, alt, roll, pitch)
    out = []
    for k in (1.0, scale):
        fusion = ScaleFusion(FusionConfig(), rcfg, CameraConfig())
        for i in range(6):      # the same frame again until the estimate is confident (and applied)
            res = hover_update(fusion, (cam * np.float32(k)).astype(np.float32), 0.1 * i, i, r, rcfg, mount,
                               roll, pitch)
        assert res.state == "fused"
        out.append(res)
    assert out[1].raw_scale / out[0].raw_scale == pytest.approx(scale, rel=2e-3)
    ok = np.isfinite(out[0].frame.depth_m) & np.isfinite(out[1].frame.depth_m) & (z < 10.0)
    assert np.median(np.abs(out[1].frame.depth_m[ok] / out[0].frame.depth_m[ok] - 1.0)) < 2e-3


def test_a_wall_close_ahead_is_not_fitted_as_ground_in_the_bottom_rows():
    """A level camera 1 m up, a wall 1.5 m ahead: only the bottom rows see the floor, the rest is wall.
    The flatness test's centred window does not reach the last rows; left untested they were taken for
    ground read short, and the correction put the wall 0.3-0.5 m farther (tests/data/run-short)."""
    intr = INTR.scaled(96, 54)
    world = World(1.5, [])
    rcfg = RangefinderConfig()
    mount = Mount()
    alt, roll, pitch = 1.0, 0.0, 0.05
    z = true_depth(world, intr, mount, alt, roll, pitch)
    cam = camera_depth(z, 1.0, 0.0, np.random.default_rng(5), intr=intr)
    r = laser_range_m(world, rcfg, alt, roll, pitch)
    fusion = ScaleFusion(FusionConfig(), rcfg, CameraConfig())
    for i in range(10):
        res = hover_update(fusion, cam, 0.05 * i, i, r, rcfg, mount, roll, pitch, intr)
        wall = np.isfinite(z) & (z < 1.49)
        if res.state in ("fused", "holding"):
            assert abs(res.scale - 1.0) < 0.05, (i, res.scale, res.offset_m)
        # Whatever the state, the wall is never reported farther than the camera sees it.
        assert np.nanmedian(res.frame.depth_m[wall] / cam[wall]) < 1.03, i


def test_a_wall_with_unmatched_rows_is_still_not_ground():
    """The yard's brick wall at 3 lux: its dark mortar rows leave whole rows without depth. The
    flatness test compared single pixels k rows apart, so a row with a hole k rows above or below went
    untested and counted as ground: 3 m from the wall, half the "ground" fitted was wall, 15-20 % short
    (raw scale 0.86-0.94 on a camera with the scale right, SITL yard demo)."""
    from companion.fusion.ground import _too_flat_for_ground
    rows, cols, base, k = 40, 60, 30, 2
    zp = np.repeat(np.linspace(6.0, 2.5, rows)[:, None], cols, axis=1)   # the level ground's depth
    zm = zp.copy()
    zm[:base] = 3.0 * (1.0 + 0.01 * np.random.default_rng(0).standard_normal((base, cols)))  # the wall
    zm[2:base:4] = np.nan                                                  # every fourth row unmatched
    flat = _too_flat_for_ground(zm, zp, k=k)
    wall = np.isfinite(zm) & (np.arange(rows)[:, None] < base - k)
    assert flat[wall].all()
    assert not flat[base + k:].any()                                       # the ground below stays ground


def test_a_fit_whose_ground_behaves_like_a_wall_is_recognised():
    """ln(measured / predicted) against ln(predicted): 0 on ground whatever the scale and a small
    offset, -1 on a wall (its depth does not grow with the ground's prediction)."""
    from companion.fusion.ground import _wall_like
    rng = np.random.default_rng(2)
    zp = np.linspace(2.4, 4.5, 600)
    noise = np.exp(0.03 * rng.standard_normal(zp.size))
    w = np.ones_like(zp)
    assert not _wall_like(1.2 * zp * noise, zp, w)
    assert not _wall_like((0.85 * zp + 0.05) * noise, zp, w)
    assert _wall_like(np.full_like(zp, 2.3) * noise, zp, w)
    mixed = np.where(np.arange(zp.size) % 2 == 0, zp, 2.3) * noise           # half ground, half wall
    assert _wall_like(mixed, zp, w)
    # Too little depth span to tell: noise alone never trips it.
    zp_narrow = np.linspace(5.0, 5.1, 300)
    trips = sum(_wall_like(zp_narrow * np.exp(0.05 * rng.standard_normal(300)), zp_narrow, np.ones(300))
                for _ in range(50))
    assert trips == 0
    assert not _wall_like(zp, zp, np.zeros_like(zp))                          # no inliers: no verdict


def test_a_ground_barely_measured_is_not_calibrated_against():
    """At 0.3 lux a few tenths of a per cent of the ground has depth, and those are mismatches that read
    short: fitted, they moved the scale toward 0.9 and the wall farther, for about a second before the
    scatter gate tripped (docs/simulation.md). Under 1 % of the near ground measured: no fit, by name."""
    rcfg, mount, z, r = level_floor_at_2m()

    def first_fit(holes: float) -> "FusionResult":
        cam = camera_depth(0.9 * z, 1.0, 0.0, np.random.default_rng(8), holes=holes, intr=HALF)
        return hover_update(ScaleFusion(FusionConfig(), rcfg, CameraConfig()), cam, 0.0, 0, r, rcfg, mount)

    dark = first_fit(0.997)                  # ~0.3 % measured: still far more than MIN_GROUND_PX pixels
    assert dark.raw_scale is None and dark.state == "unfused" and "barely measured" in dark.reason
    lit = first_fit(0.95)                    # 5 % measured, as the yard's grass at 3 lux
    assert lit.raw_scale == pytest.approx(0.9, abs=0.02) and "barely" not in lit.reason


def test_a_correction_toward_farther_depth_waits_until_confident_one_toward_nearer_does_not():
    """At 1 lux the first fits of a dim ground (mismatches reading short) put the scale 5 % low at
    confidence 0, and applying them reported the wall 5 % farther (docs/hardware.md). Until the
    filter is confident a correction only brings depth nearer: a camera reading near is left as
    measured -- the safe side -- and one reading far is corrected from its first frame."""
    rcfg, mount, z, r = level_floor_at_2m()

    def frames(scale: float, n: int):
        fusion = ScaleFusion(FusionConfig(), rcfg, CameraConfig())
        rng = np.random.default_rng(5)
        for i in range(n):
            cam = camera_depth(z, scale, 0.0, rng, intr=HALF)
            yield cam, hover_update(fusion, cam, 0.1 * i, i, r, rcfg, mount)

    far = list(frames(1.2, 3))
    for cam, res in far:
        assert res.state == "fused" and res.scale == pytest.approx(1.2, abs=0.03)
        ok = np.isfinite(cam) & (cam > 1.0)
        assert np.all(res.frame.depth_m[ok] < cam[ok])                      # corrected, nearer
    near = list(frames(0.85, 12))
    waiting = next(i for i, (_, res) in enumerate(near) if "acquiring" not in res.reason)
    assert 1 <= waiting <= 8
    assert all(res.state == "fused" for _, res in near)
    for cam, res in near[:waiting]:
        ok = np.isfinite(cam)
        assert not np.any(res.frame.depth_m[ok] > cam[ok])                  # never farther than measured
        assert np.median(res.frame.depth_m[ok] / cam[ok]) == pytest.approx(1.0, abs=1e-3)
    for cam, res in near[waiting:]:
        assert "acquiring" not in res.reason and res.scale == pytest.approx(0.85, abs=0.02)
        ok = np.isfinite(cam) & (z < 10.0)
        assert np.median(res.frame.depth_m[ok] / z[ok]) == pytest.approx(1.0, abs=0.02)



def test_the_pipeline_and_the_status_line_say_when_fusion_is_still_acquiring(capsys):
    """'fused' alone read as corrected while the depth was still sent as measured (nearer-only)."""
    from types import SimpleNamespace
    from companion.config import load_config
    from companion.daemon import Stats, status_line
    from companion.pipeline import Pipeline
    rcfg, mount, z, r = level_floor_at_2m()
    core = Pipeline(load_config(None, {"enhancer.name": "none"}),
                    fusion=ScaleFusion(FusionConfig(), rcfg, CameraConfig()))
    rng = np.random.default_rng(5)
    seen = []
    for i in range(12):
        t = 1.0 + 0.1 * i
        res = core.on_frame(DepthFrame(t, camera_depth(z, 0.85, 0.0, rng, intr=HALF), HALF, mount, "test", i),
                            Attitude(t, 0.0, 0.0), RangeSample(t, int(round(r * 100)), rcfg.min_cm, rcfg.max_cm),
                            t + 0.01)
        seen.append((res.fusion_state, res.fusion_acquiring))
    assert seen[0] == ("fused", True) and seen[-1] == ("fused", False)
    lines = []
    for acquiring in (True, False):
        stats = Stats(last_fusion="fused", last_fusion_acquiring=acquiring)
        d = SimpleNamespace(stats=stats, link=SimpleNamespace(status=lambda: SimpleNamespace(autopilot="ardupilot",
                                                                                          alive=True)),
                            _health=0, clock=lambda: 5.0, boot_s=0.0)
        status_line(d)
        lines.append(capsys.readouterr().out)
    assert "fusion fused (acquiring)" in lines[0]
    assert "fusion fused " in lines[1] and "acquiring" not in lines[1]


@pytest.mark.parametrize("slope_deg", [0.0, 8.0])
def test_fit_rate_applies_the_last_estimate_and_slope_between_fits(slope_deg):
    """fusion.fit_hz: a 100 frames/s camera fitted at most 40 times a second. Between fits the last
    fit's verdict and estimate stand (the filter does not step) and the ground plane follows the
    laser and the attitude with the slope last found, so the ground mask stays the fitted one's."""
    world = lambda t: World(1e6, [(5.0 - 1.5 * t, 6.0 - 1.5 * t, -0.6, 0.4, 0.7)], slope_deg)
    every = run_flight(1.15, 0.0, seconds=1.0, fps=100.0, world_fn=world)
    rated = run_flight(1.15, 0.0, seconds=1.0, fps=100.0, world_fn=world, fcfg=FusionConfig(fit_hz=40.0))
    assert sum(r.raw_scale is not None for _, r, _, _ in every) == 100
    fitted = [i for i, (_, r, _, _) in enumerate(rated) if r.raw_scale is not None]
    assert 30 <= len(fitted) <= 36 and fitted[0] == 0
    assert all(b - a <= 3 for a, b in zip(fitted, fitted[1:]))            # 30 ms apart at most
    mount = Mount(pitch_deg=-10.0, x_m=0.1)
    last, box_as_ground = None, {"every": [], "between": []}
    for i, ((t, r, z, _), (_, e, _, _)) in enumerate(zip(rated, every)):
        # Obstacle pixels (the box) the ground mask would remove: the mask's dangerous error.
        alt, roll, pitch, _ = flight(t)
        floor = true_depth(World(1e6, [], slope_deg), HALF, mount, alt, roll, pitch)
        box = np.isfinite(z) & (np.abs(z - floor) >= 1e-3 * np.maximum(z, 1.0))
        box_as_ground["every"].append(np.count_nonzero(e.ground_mask & box))
        if i in fitted:
            last = r
            continue
        assert r.ground_px == 0 and r.state == last.state and r.reason == last.reason
        assert r.scale == last.scale and r.offset_m == last.offset_m
        box_as_ground["between"].append(np.count_nonzero(r.ground_mask & box))
    # Between fits the carried plane removes no more of the box than fitting every frame does.
    assert max(box_as_ground["between"]) <= 1.1 * max(box_as_ground["every"]) + 10
    assert np.mean(box_as_ground["between"]) <= 1.05 * np.mean(box_as_ground["every"]) + 5
    for res in (every[-1][1], rated[-1][1]):
        assert res.state == "fused" and scale_error(res.frame.depth_m, every[-1][2]) < 0.02


def test_fit_rate_fits_again_at_once_after_a_laser_problem():
    rcfg, mount, z, r = level_floor_at_2m()
    fusion = ScaleFusion(FusionConfig(fit_hz=40.0), rcfg, CameraConfig())
    rng = np.random.default_rng(3)

    def frame(t, laser=True):
        cam = camera_depth(z, 1.1, 0.0, rng, intr=HALF)
        sample = RangeSample(t, int(round(r * 100)), rcfg.min_cm, rcfg.max_cm) if laser else None
        return fusion.update(DepthFrame(t, cam, HALF, mount, "test", int(t * 100)), sample, Attitude(t, 0.0, 0.0),
                             t + 0.005)
    assert frame(1.00).raw_scale is not None
    assert frame(1.01).raw_scale is None                   # 10 ms later: between fits
    held = frame(1.02, laser=False)
    assert held.state == "holding" and held.reason == "laser missing"
    assert frame(1.03).raw_scale is not None               # the laser is back: fitted at once

# --- health and fall-backs ------------------------------------------------------------------------
def test_laser_dropout_holds_then_unfused_never_worse():
    fcfg = FusionConfig(hold_s=1.0)
    results = run_flight(1.2, 0.0, seconds=3.5, fcfg=fcfg, laser_ok=lambda t: t < 1.5, fps=15.0)
    states = [r.state for _, r, _, _ in results]
    ts = [t for t, *_ in results]
    assert states[int(1.0 * 15)] == "fused"
    # laser gone at 1.5 s, last sample older than max_range_age_s shortly after: holding, then unfused
    holding = [t for t, s in zip(ts, states) if s == "holding"]
    unfused = [t for t, s in zip(ts, states) if s == "unfused"]
    last_fused = max(t for t, s in zip(ts, states) if s == "fused")
    assert 1.5 <= last_fused <= 1.5 + fcfg.max_range_age_s + 0.05
    assert holding and min(holding) > last_fused and max(holding) <= last_fused + fcfg.hold_s + 1e-9
    assert unfused and min(unfused) > last_fused + fcfg.hold_s - 0.04 and states[-1] == "unfused"
    for t, res, z, cam in results:
        assert scale_error(res.frame.depth_m, z) <= scale_error(cam, z) + 1e-3
        if res.state == "unfused":
            assert res.scale == 1.0 and res.frame.depth_m is cam
    conf = [r.confidence for t, r, _, _ in results if r.state == "holding"]
    assert conf == sorted(conf, reverse=True)                 # confidence decays while holding


def test_stale_out_of_range_and_no_return_are_named():
    fusion = ScaleFusion(FusionConfig(), RangefinderConfig(), CameraConfig())
    z = true_depth(World(1e6, []), INTR, Mount(pitch_deg=-10), 2.0, 0.0, 0.0)
    frame = DepthFrame(10.0, z.copy(), INTR, Mount(pitch_deg=-10))
    cases = [(None, "missing"), (RangeSample(9.0, 200, 5, 4000), "stale"),
             (RangeSample(10.0, 2, 5, 4000), "out of range"), (RangeSample(10.0, None, 5, 4000), "no return")]
    for sample, word in cases:
        res = fusion.update(frame, sample, Attitude(10.0, 0.0, 0.0), 10.0)
        assert res.state == "unfused" and word in res.reason and res.frame is frame


def test_wild_laser_is_a_disagreement_not_a_correction():
    fusion = ScaleFusion(FusionConfig(), RangefinderConfig(), CameraConfig())
    mount = Mount(pitch_deg=-10.0)
    z = true_depth(World(1e6, []), INTR, mount, 2.0, 0.0, 0.0)
    frame = DepthFrame(1.0, 1.1 * z, INTR, mount)
    res = fusion.update(frame, RangeSample(1.0, 100, 5, 4000), Attitude(1.0, 0.0, 0.0), 1.0)  # half the truth
    assert res.state in ("disagree", "unfused") and res.scale == 1.0
    # The laser sits 5 cm below the body origin (mount_z_m), the camera at it: 195 cm is the truth.
    good = fusion.update(frame, RangeSample(1.0, 195, 5, 4000), Attitude(1.0, 0.0, 0.0), 1.05)
    assert good.state == "fused" and good.scale == pytest.approx(1.1, abs=0.005)
    # A sudden 20 % jump against a confident estimate is refused; the held estimate stays applied.
    for k in range(30):
        t = 1.1 + k / 30
        good = fusion.update(DepthFrame(t, 1.1 * z, INTR, mount), RangeSample(t, 195, 5, 4000),
                             Attitude(t, 0, 0), t)
    assert good.state == "fused" and good.confidence >= 0.5
    jump = fusion.update(DepthFrame(2.2, 1.1 * z, INTR, mount), RangeSample(2.2, 160, 5, 4000),
                         Attitude(2.2, 0, 0), 2.2)
    assert jump.state == "disagree" and jump.scale == pytest.approx(good.scale)


def test_a_ground_that_scatters_from_frame_to_frame_is_not_calibrated_against():
    """Below about 1 lux the camera's "ground" is mostly mismatches: frame to frame it scatters by
    10-20 % (1 % in good light) and read 8-10 % short, so a correction would have put every obstacle
    that much farther. Frames whose ground jumps by +-12 % are refused as a calibration (unfused, said
    why); the same frames with a steady ground are fused."""
    mount = Mount(pitch_deg=-10.0)
    rcfg = RangefinderConfig()
    z = true_depth(World(1e6, []), HALF, mount, 2.0, 0.0, 0.0)
    r_cm = int(round(laser_range_m(World(1e6, []), rcfg, 2.0, 0.0, 0.0) * 100))
    rng = np.random.default_rng(9)
    for jitter, expect in ((0.12, "unfused"), (0.005, "fused")):
        fusion = ScaleFusion(FusionConfig(), rcfg, CameraConfig())
        states = []
        for i in range(45):
            t = i / 15
            cam = camera_depth(z, 0.9 * (1.0 + jitter * rng.standard_normal()), 0.0, rng, intr=HALF)
            res = fusion.update(DepthFrame(t, cam, HALF, mount, "test", i), RangeSample(t, r_cm, 5, 4000),
                                Attitude(t, 0.0, 0.0), t + 0.01)
            states.append(res.state)
            if i >= 30 and expect == "unfused":
                assert res.state == "unfused" and res.scale == 1.0 and "too noisy" in res.reason
                assert np.array_equal(res.frame.depth_m, cam, equal_nan=True)
        assert states[-1] == expect, states


def test_disabled_passes_through():
    fusion = ScaleFusion(FusionConfig(enabled=False), RangefinderConfig(), CameraConfig())
    frame = DepthFrame(0.0, np.ones((45, 80), np.float32), SMALL)
    res = fusion.update(frame, RangeSample(0.0, 200, 5, 4000), None, 0.0)
    assert res.state == "unfused" and res.frame is frame and res.ground_mask.shape == (45, 80)


# --- properties -----------------------------------------------------------------------------------
LASER_FAULTS = st.sampled_from(["ok", "ok", "ok", "missing", "no_return", "stale", "too_far", "wild"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scale=st.floats(0.8, 1.25), faults=st.lists(LASER_FAULTS, min_size=5, max_size=25),
       nan_frac=st.floats(0.0, 1.0), inf_px=st.booleans(), alt=st.floats(0.8, 6.0), seed=st.integers(0, 999))
def test_dropouts_and_nan_never_crash_never_worse_than_unfused(scale, faults, nan_frac, inf_px, alt, seed):
    rng = np.random.default_rng(seed)
    mount = Mount(pitch_deg=-15.0)
    rcfg = RangefinderConfig()
    fusion = ScaleFusion(FusionConfig(), rcfg, CameraConfig())
    z = true_depth(World(1e6, []), SMALL, mount, alt, 0.0, 0.0)
    for i, fault in enumerate(faults):
        t = i / 30.0
        # Disparity noise in pixels shrinks with the image: 0.15 px at 640 wide is 0.019 px at 80.
        cam = camera_depth(z, scale, 0.0, rng, sigma_d_px=0.15 * SMALL.fx / INTR.fx, holes=nan_frac, intr=SMALL)
        if inf_px:
            cam[0, :5] = -np.inf
            cam[1, :5] = np.inf
        truth_cm = int(round(laser_range_m(World(1e6, []), rcfg, alt, 0.0, 0.0) * 100))
        sample = {"ok": RangeSample(t, truth_cm, 5, 4000), "missing": None,
                  "no_return": RangeSample(t, None, 5, 4000), "stale": RangeSample(t - 5.0, truth_cm, 5, 4000),
                  "too_far": RangeSample(t, 4100, 5, 4000),
                  "wild": RangeSample(t, int(truth_cm * rng.choice([0.4, 2.5])), 5, 4000)}[fault]
        frame = DepthFrame(t, cam, SMALL, mount)
        res = fusion.update(frame, sample, Attitude(t, 0.0, 0.0), t)
        out = res.frame.depth_m
        assert out.shape == cam.shape and res.ground_mask.shape == cam.shape
        assert res.state in ("fused", "holding", "disagree", "unfused")
        assert 0.0 <= res.confidence <= 1.0 and math.isfinite(res.scale)
        np.testing.assert_array_equal(np.isnan(out), np.isnan(cam))       # unknown stays unknown
        np.testing.assert_array_equal(np.isposinf(out), np.isposinf(cam))
        # Judge within 10 m: beyond, the camera's 20 m cut-off truncates the noisy far depths and the
        # median ratio of the raw depth is biased towards 1 whatever its scale.
        ok = np.isfinite(cam) & np.isfinite(z) & (z < 10.0)
        if ok.sum() >= 10:
            fused_err = abs(float(np.median(out[ok] / z[ok])) - 1.0)
            raw_err = abs(float(np.median(cam[ok] / z[ok])) - 1.0)
            assert fused_err <= raw_err + 0.01, (fault, res.state, res.scale)


# --- the fast helpers against their plain definitions --------------------------------------------
def _with_nan_and_inf(rng, shape, nan_frac):
    a = rng.normal(0.0, 1.0, shape)
    a[rng.random(shape) < nan_frac] = np.nan
    a[rng.random(shape) < 0.02] = np.inf
    a[rng.random(shape) < 0.02] = -np.inf
    return a


@pytest.mark.parametrize("nan_frac", [0.0, 0.3, 0.7, 1.0])
def test_median_of_three_is_numpys_nanmedian(nan_frac):
    import warnings
    from companion.fusion.robust import nanmedian3 as _nanmedian3
    rng = np.random.default_rng(int(10 * nan_frac))
    a, b, c = (_with_nan_and_inf(rng, (40, 50), nan_frac) for _ in range(3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)          # all-NaN triples
        want = np.nanmedian(np.stack([a, b, c]), axis=0)
    assert np.array_equal(_nanmedian3(a, b, c), want, equal_nan=True)


@pytest.mark.parametrize("nan_frac", [0.0, 0.4, 0.9])
def test_nanmedian3x3_only_where_asked_is_the_neighbourhood_median(nan_frac):
    from companion.fusion.robust import nanmedian3x3 as _nanmedian3x3
    rng = np.random.default_rng(3)
    a = rng.normal(0.0, 1.0, (17, 23))                     # log depth: finite or NaN, never +-inf
    a[rng.random(a.shape) < nan_frac] = np.nan
    where = rng.random(a.shape) < 0.4
    padded = np.pad(a, 1, constant_values=np.nan)
    want = np.full(a.shape, np.nan)
    for v, u in zip(*np.nonzero(where)):
        window = padded[v:v + 3, u:u + 3]
        finite = window[np.isfinite(window)]
        if finite.size:
            want[v, u] = np.median(finite)
    assert np.array_equal(_nanmedian3x3(a, where), want, equal_nan=True)
    assert np.array_equal(_nanmedian3x3(a)[where], want[where], equal_nan=True)


def test_predicted_ground_depth_into_a_buffer_is_the_plain_formula():
    n = np.array([0.05, -0.93, 0.36])
    n /= np.linalg.norm(n)
    xn = ((np.arange(640, dtype=np.float32) - INTR.cx) / INTR.fx)[None, :]
    yn = ((np.arange(360, dtype=np.float32) - INTR.cy) / INTR.fy)[:, None]
    denom = n[0] * xn + n[1] * yn + n[2]
    with np.errstate(divide="ignore"):
        want = np.float32(1.7) / denom.astype(np.float32)
    want[~(denom > 1e-6)] = np.nan
    buf = np.full((360, 640), 123.0, np.float32)
    got = predicted_ground_depth(n, 1.7, xn, yn, out=buf)
    assert got is buf and np.array_equal(got, want, equal_nan=True)
    assert np.isnan(got).sum() > 1000 and np.isfinite(got).sum() > 1000       # the horizon is in view
    assert np.array_equal(predicted_ground_depth(n, 1.7, xn, yn), want, equal_nan=True)


@pytest.mark.parametrize("corrected", [True, False])
def test_ground_mask_is_the_tolerance_band_written_out(corrected):
    from companion.fusion.scale import Estimate
    rng = np.random.default_rng(7)
    z_pred = rng.uniform(0.5, 15.0, (360, 640)).astype(np.float32)
    z_pred[rng.random(z_pred.shape) < 0.1] = np.nan
    depth = (z_pred * rng.uniform(0.8, 1.25, z_pred.shape)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    depth[rng.random(depth.shape) < 0.01] = np.inf
    f = ScaleFusion(FusionConfig(), RangefinderConfig(), CameraConfig())
    est = Estimate(scale=1.1, offset_m=0.03, confidence=0.8, t_s=0.0) if corrected else None
    scale, offset = (1.1, 0.03) if corrected else (1.0, 0.0)
    with np.errstate(invalid="ignore"):
        z = (depth - np.float32(offset)) / np.float32(scale)
        tol = np.float32(0.05) + np.float32(0.04) * z_pred + np.float32(0.004) * z_pred * z_pred
        if not corrected:
            tol = tol + np.float32(FusionConfig().max_scale_error) * z_pred
        want = np.abs(z - z_pred) <= tol
    for _ in range(2):                                     # the second call reuses the scratch images
        got = f._ground_mask(depth, z_pred, est)
        assert np.array_equal(got, want)
    assert 0.2 < want.mean() < 0.9


def test_median_by_partial_sort_is_numpys_median():
    from companion.fusion.robust import median as _median
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 10, 11, 400, 401):
        for x in (rng.normal(size=n), np.round(rng.normal(size=n), 1)):
            assert _median(x) == float(np.median(x)), n
    assert math.isnan(_median(np.array([1.0, np.nan, 2.0]))) and math.isnan(_median(np.array([])))


def test_a_dark_frame_is_refused_before_the_flatness_test_with_the_same_verdict():
    """Under MIN_GROUND_MEASURED even before walls are taken out: refused at once (the flatness test
    was most of a dark frame's cost), saying 'at most' the share it measured."""
    f = ScaleFusion(FusionConfig(), RangefinderConfig(), CameraConfig())
    rcfg, mount, z, range_m = level_floor_at_2m()
    dark = np.full_like(z, np.nan)
    keep = np.random.default_rng(0).random(z.shape) < 0.003
    dark[keep] = 1.1 * z[keep]
    res = hover_update(f, dark, 0.0, 0, range_m, rcfg, mount)
    assert res.raw_scale is None and res.state == "unfused"
    assert res.reason.startswith("ground barely measured: at most") and "(at least 1 %)" in res.reason


# --- the fit's fast helpers against what they replace -------------------------------------------
def test_small_solve_is_lstsq_and_falls_back_where_singular():
    from companion.fusion.robust import solve as _solve
    rng = np.random.default_rng(5)
    for n in (2, 3):
        for _ in range(50):
            a = rng.normal(size=(40, n))
            m, b = a.T @ a, a.T @ rng.normal(size=40)           # normal equations, as the fits build them
            np.testing.assert_allclose(_solve(m, b), np.linalg.lstsq(m, b, rcond=None)[0], rtol=1e-10, atol=1e-12)
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])            # a ground spanning no depth: one direction
    np.testing.assert_allclose(_solve(singular, np.array([1.0, 2.0])),
                               np.linalg.lstsq(singular, np.array([1.0, 2.0]), rcond=None)[0])


def test_histogram_is_numpys_with_edges_including_the_ends():
    from companion.fusion.robust import histogram as _histogram
    rng = np.random.default_rng(6)
    edges = np.arange(-0.2323, 0.2323 + 0.005, 0.005)
    x = np.concatenate([rng.uniform(-0.25, 0.25, 3000), edges, [edges[-1], edges[0], -1.0, 1.0]])
    w = rng.uniform(0.1, 2.0, x.size)
    np.testing.assert_allclose(_histogram(x, w, edges), np.histogram(x, bins=edges, weights=w)[0], rtol=1e-12)
    ones = np.ones(x.size)                                    # whole counts: exactly numpy's, ties and all
    assert np.array_equal(_histogram(x, ones, edges), np.histogram(x, bins=edges, weights=ones)[0])


def test_the_fit_reads_its_grid_off_the_full_plane_bit_for_bit():
    """The fit subsamples the plane's full-image prediction instead of predicting on its own grid:
    the same values at every grid point (what keeps fits identical to before)."""
    intr = Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360)
    xn = ((np.arange(640, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx))[None, :]
    yn = ((np.arange(360, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy))[:, None]
    for roll, pitch, stride in ((0.0, 0.0, 1), (0.05, -0.1, 6), (-0.2, 0.15, 7)):
        n_cam, d_m = ground_plane_camera(1.4, roll, pitch, np.zeros(3), Mount(pitch_deg=-10.0))
        full = predicted_ground_depth(n_cam, d_m, xn, yn)
        grid = predicted_ground_depth(n_cam, d_m, xn[:, ::stride].astype(np.float64), yn[::stride].astype(np.float64))
        assert np.array_equal(full[::stride, ::stride], grid, equal_nan=True)
        assert np.isnan(full).any() and np.isfinite(full).any()   # both sides of the horizon


def test_small_solve_gives_lstsqs_answer_for_nearly_collinear_ground():
    """Points almost on one line: LU would return a huge, arbitrary plane where lstsq truncates."""
    from companion.fusion.robust import solve as _solve
    x = np.linspace(-0.5, 0.5, 200)
    a = np.stack([x, 0.3 + 1e-9 * np.sin(40 * x), np.ones_like(x)], axis=1)   # ys nearly constant
    m, b = a.T @ a, a.T @ (0.7 + 0.1 * x)
    np.testing.assert_array_equal(_solve(m, b), np.linalg.lstsq(m, b, rcond=None)[0])


def test_weighted_normal_equations_are_the_matrix_products():
    from companion.fusion.robust import weighted_normal as _weighted_normal
    rng = np.random.default_rng(9)
    x, y, q, w = rng.normal(size=500), rng.normal(size=500), rng.normal(size=500), rng.uniform(size=500)
    a = np.stack([x, y, np.ones(500)], axis=1)
    m, rhs = _weighted_normal([x, y, None], w, q)
    np.testing.assert_allclose(m, (a * w[:, None]).T @ a, rtol=1e-12)
    np.testing.assert_allclose(rhs, (a * w[:, None]).T @ q, rtol=1e-12)
    m2, rhs2 = _weighted_normal([x, None], w, q)
    np.testing.assert_allclose(m2, (a[:, [0, 2]] * w[:, None]).T @ a[:, [0, 2]], rtol=1e-12)
    np.testing.assert_allclose(rhs2, (a[:, [0, 2]] * w[:, None]).T @ q, rtol=1e-12)


def test_relative_spread_is_numpys_percentiles_over_the_median():
    from companion.fusion.robust import relative_spread as _relative_spread
    rng = np.random.default_rng(10)
    for n in (1, 2, 3, 10, 11, 999, 4000):
        x = rng.lognormal(size=n)
        p10, p90 = np.percentile(x, (10, 90))
        assert _relative_spread(x) == pytest.approx((p90 - p10) / max(np.median(x), 1e-6), rel=1e-12)


def test_the_nine_input_sorting_network_sorts_everything():
    """By the 0-1 principle a comparator network that sorts all 512 inputs of 0s and 1s sorts all inputs."""
    import itertools
    from companion.fusion.robust import sort9 as _sort9
    zero_one = np.array(list(itertools.product((0.0, 1.0), repeat=9))).T        # 9 x 512
    assert np.array_equal(_sort9(zero_one), np.sort(zero_one, axis=0))
    rng = np.random.default_rng(12)
    v = rng.normal(size=(9, 1000))
    v[rng.random(v.shape) < 0.3] = np.inf
    assert np.array_equal(_sort9(v), np.sort(v, axis=0))


def test_nanmedian3x3_is_numpys_nanmedian_of_each_neighbourhood():
    from companion.fusion.robust import nanmedian3x3 as _nanmedian3x3
    rng = np.random.default_rng(13)
    a = rng.normal(size=(30, 41))
    a[rng.random(a.shape) < 0.6] = np.nan
    where = rng.random(a.shape) < 0.7
    got = _nanmedian3x3(a, where)
    p = np.pad(a, 1, constant_values=np.nan)
    for v, u in zip(*np.nonzero(where)):
        block = p[v:v + 3, u:u + 3]
        want = np.nanmedian(block) if np.isfinite(block).any() else np.nan
        assert got[v, u] == want or (np.isnan(got[v, u]) and np.isnan(want)), (v, u)
    assert np.isnan(got[~where]).all()


@pytest.mark.parametrize("hole_frac,k", [(0.05, 2), (0.5, 1), (0.9, 3), (0.97, 2)])
def test_flatness_verdicts_asked_for_are_those_of_the_whole_test(hole_frac, k):
    """The fit asks the flatness test only about measured cells; their verdicts (the edge rows', which
    copy rows k and -k-1, included) are exactly those of the test run on every cell."""
    from companion.fusion.ground import _too_flat_for_ground
    rng = np.random.default_rng(int(100 * hole_frac) + k)
    rows, cols = 48, 70
    zp = np.repeat(np.linspace(9.0, 1.5, rows)[:, None], cols, axis=1)
    zm = zp * np.exp(0.02 * rng.standard_normal(zp.shape))
    zm[:20, 10:40] = 4.0 * (1.0 + 0.01 * rng.standard_normal((20, 30)))    # a wall standing on the ground
    zm[rng.random(zm.shape) < hole_frac] = np.nan
    zm[rng.random(zm.shape) < 0.01] = np.inf
    decide = np.isfinite(zm)
    whole = _too_flat_for_ground(zm, zp, k=k)
    asked = _too_flat_for_ground(zm, zp, k=k, decide=decide)
    assert np.array_equal(asked[decide], whole[decide])
    assert not asked[~decide & ~whole].any()              # the rest can only lose verdicts, never gain one
    assert whole[decide].any() and not whole[decide].all()   # the case has walls and ground


def test_another_depth_of_the_frame_is_corrected_and_masked_as_the_frame_was():
    """What the sector guard uses: the camera's own depth corrected by the frame's result and tested
    against the frame's predicted ground; given the frame's own depth, both equal the result's."""
    from sitl.measure import fusion_inputs
    f = ScaleFusion(FusionConfig(), RangefinderConfig(), CameraConfig())
    seen = False
    for frame_, sample, att, now_s, _t in fusion_inputs(1.10, 0.0, 300.0, 8, 15.0, "640x360", seed=0):
        res = f.update(frame_, sample, att, now_s)
        assert np.array_equal(f.ground_mask_for(frame_.depth_m), res.ground_mask)
        assert np.array_equal(res.corrected(frame_.depth_m), res.frame.depth_m, equal_nan=True)
        if res.scale != 1.0 and res.ground_mask.any():
            seen = True
            other = frame_.depth_m * np.float32(0.5)             # another image of the same frame
            assert not np.array_equal(f.ground_mask_for(other), res.ground_mask)
    assert seen
    f.reset()
    assert not f.ground_mask_for(np.ones((360, 640), np.float32)).any()   # nothing predicted: no ground
