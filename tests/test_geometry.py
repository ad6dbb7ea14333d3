"""Obstacle geometry against hand-worked scenes.

Each scene is rendered here from its own analytic description: the levelled
ray of a pixel is written out by hand for the one rotation a test uses (from
the conventions in companion/frame.py), the depth is where that ray meets a
plane, and the expected distance per element comes from plane geometry — not
from the code under test.

Camera: 640x360, fx = fy = 264 px (a ZED 2 at HD720 scaled by 0.5), principal
point in the centre: hfov = 2 atan(320/264) = 100.97 degrees.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from companion import geometry
from companion.geometry import ahead, cache, tables
from companion.config import ObstacleConfig
from companion.errors import ConfigError, SourceError
from companion.frame import Intrinsics, Mount

INTR = Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360)
CFG = ObstacleConfig()                    # min 30 cm, max 2000 cm, band -0.3..1.0 m, 20 points
FREE = CFG.max_distance_cm + 1
UNKNOWN = 65535
HFOV_DEG = math.degrees(2 * math.atan(320 / 264))


def pixel_ab(intr: Intrinsics = INTR):
    """a = (u - cx)/fx per column, b = (v - cy)/fy per row, as HxW grids."""
    a = (np.arange(intr.width) - intr.cx) / intr.fx
    b = (np.arange(intr.height) - intr.cy) / intr.fy
    return np.meshgrid(a, b)


def rays_level():
    """Zero mount, zero attitude: the levelled ray per metre of Z is (1, a, b)."""
    a, b = pixel_ab()
    return np.ones_like(a), a, b


def rays_pitched(pitch_rad: float):
    """Vehicle pitch only: Ry(pitch) (1, a, b) = (cos p + b sin p, a, -sin p + b cos p)."""
    a, b = pixel_ab()
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    return c + s * b, a, -s + c * b


def rays_rolled(roll_rad: float):
    """Vehicle roll only: Rx(roll) (1, a, b) = (1, a cos r - b sin r, a sin r + b cos r)."""
    a, b = pixel_ab()
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    return np.ones_like(a), c * a - s * b, s * a + c * b


def rays_yawed(yaw_deg: float):
    """Mount yaw only: Rz(yaw) (1, a, b) = (cos y - a sin y, sin y + a cos y, b)."""
    a, b = pixel_ab()
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return c - s * a, s + c * a, b


def hit_vertical_plane(rays, nx: float, ny: float, d_m: float) -> np.ndarray:
    """Depth Z where each ray meets the vertical plane nx*x + ny*y = d (NaN if never)."""
    x, y, _ = rays
    den = nx * x + ny * y
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(den > 1e-9, d_m / den, np.nan)
    return z


def hit_floor(rays, below_m: float) -> np.ndarray:
    """Depth where each ray meets the floor ``below_m`` under the camera (+inf: above horizon)."""
    _, _, down = rays
    with np.errstate(divide="ignore"):
        return np.where(down > 0, below_m / np.where(down > 0, down, 1.0), np.inf)


def element_edges_deg(layout: geometry.SectorLayout, j: int) -> tuple[float, float]:
    lo = layout.start_deg + j * layout.increment_deg
    return lo, lo + layout.increment_deg


def run(depth, roll=0.0, pitch=0.0, mount=Mount(), layout=None, cfg=CFG, exclude=None):
    layout = layout or geometry.make_layout("fov", [(INTR, mount)])
    return geometry.obstacle_distances_cm(depth.astype(np.float32), INTR, mount, roll, pitch, layout,
                                          cfg, exclude_mask=exclude)


# --- a wall at a known distance and bearing ---------------------------------------------------
def test_wall_three_metres_rotated_thirty_degrees_gives_plane_geometry_per_element():
    # Wall whose nearest point is 3 m away at bearing +30 degrees: cos30 x + sin30 y = 3.
    # Along bearing t its horizontal range is 3 / cos(t - 30); over one element the
    # minimum is at the bearing of the element closest to 30 degrees.
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    n = (math.cos(math.radians(30)), math.sin(math.radians(30)))
    depth = hit_vertical_plane(rays_level(), n[0], n[1], 3.0)
    got = run(depth, layout=layout)
    assert (got != UNKNOWN).all(), "the wall fills the view: every element is observed"
    for j in range(72):
        lo, hi = element_edges_deg(layout, j)
        nearest = min(max(30.0, lo), hi)
        off = math.radians(abs(nearest - 30.0))
        expected = math.floor(300.0 / math.cos(off))
        # Pixels sample the element at most 1/fx rad apart: the sampled minimum can be
        # above the continuous one by r*tan(off)/fx; float32 can floor 1 cm low.
        slack = math.ceil(300.0 / math.cos(off) * math.tan(off) / INTR.fx) + 1
        assert expected - 1 <= got[j] <= expected + slack, (j, lo, hi, got[j], expected)
    j30 = int(layout.element_of(30.0))
    assert got[j30] in (299, 300)
    assert got.min() == got[j30]


def test_fronto_parallel_wall_reports_horizontal_range_not_optical_depth():
    # Z = 3 on every pixel of a wall square to the optical axis; the horizontal range
    # along bearing t is 3 / cos t, so the outermost element is far beyond 300 cm.
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    got = run(np.full((360, 640), 3.0), layout=layout)
    lo, hi = element_edges_deg(layout, 71)
    expected = math.floor(300 / math.cos(math.radians(lo)))   # lo is the edge nearer 0
    assert expected > 450
    assert expected - 1 <= got[71] <= expected + 3
    assert got[35] in (299, 300) and got[36] in (299, 300)


def test_every_element_of_the_fov_layout_is_covered_by_pixels():
    got = run(np.full((360, 640), 5.0))
    assert (got != UNKNOWN).all()


# --- a pitched vehicle over a floor ----------------------------------------------------------
@pytest.mark.parametrize("pitch_deg", [-10.0, -15.0, -20.0])
def test_pitched_vehicle_does_not_see_the_floor_as_an_obstacle(pitch_deg):
    pitch = math.radians(pitch_deg)
    depth = hit_floor(rays_pitched(pitch), below_m=1.0)   # camera 1 m above the floor
    got = run(depth, pitch=pitch)
    assert np.isin(got, (FREE, UNKNOWN)).all(), got
    # Rays just above the horizon (+inf, too far) and floor points beyond 20 m prove the
    # band is clear: the view is observed free, not merely unknown. Pitched down, the
    # horizon's rays span a narrower bearing than the image's bottom corners, so the
    # outermost elements may see only floor: those stay unknown, never free.
    centres = geometry.make_layout("fov", [(INTR, Mount())]).centres_deg()
    assert (got[np.abs(centres) < 40] == FREE).all(), got


def _floor_with_low_box(rays, below_m, x0, x1, half_width, box_height):
    """Floor plus a box on it: front face x = x0, top at (below_m - box_height) under the camera."""
    x, y, down = rays
    depth = hit_floor(rays, below_m)
    top_down = below_m - box_height
    with np.errstate(divide="ignore", invalid="ignore"):
        z_front = np.where(x > 0, x0 / x, np.nan)
        on_front = (np.abs(z_front * y) <= half_width) & (z_front * down >= top_down) & (z_front * down <= below_m)
        z_top = np.where(down > 0, top_down / down, np.nan)
        on_top = (np.abs(z_top * y) <= half_width) & (z_top * x >= x0) & (z_top * x <= x1)
    depth = np.where(on_front, np.fmin(depth, z_front), depth)
    depth = np.where(on_top, np.fmin(depth, z_top), depth)
    return depth


@pytest.mark.parametrize("pitch_deg", [-10.0, -20.0])
def test_pitched_vehicle_still_sees_a_low_box_inside_the_band(pitch_deg):
    # Camera 1 m up; a box 0.8 m tall (top 0.2 m below the camera, inside the
    # band's -0.3 m) whose front face is 2.5 m ahead and 1 m wide.
    pitch = math.radians(pitch_deg)
    depth = _floor_with_low_box(rays_pitched(pitch), 1.0, 2.5, 3.5, 0.5, 0.8)
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    got = run(depth, pitch=pitch, layout=layout)
    half_deg = math.degrees(math.atan(0.5 / 2.5))                 # 11.3 degrees
    for j in range(72):
        lo, hi = element_edges_deg(layout, j)
        if -half_deg + 1 < lo and hi < half_deg - 1:              # wholly in front of the box
            nearest = min(abs(lo), abs(hi)) if lo * hi > 0 else 0.0
            expected = math.floor(250 / math.cos(math.radians(nearest)))
            assert expected - 1 <= got[j] <= expected + 2, (j, got[j], expected)
        elif lo > half_deg + 1 or hi < -half_deg - 1:             # wholly beside it: floor only
            assert got[j] == FREE or (got[j] == UNKNOWN and abs(lo) > 40), (j, got[j])
    assert got[int(layout.element_of(0.0))] in (249, 250)


def test_rolled_vehicle_over_a_floor_sees_only_the_wall():
    roll = math.radians(20)
    rays = rays_rolled(roll)
    depth = np.fmin(hit_floor(rays, 1.0), hit_vertical_plane(rays, 1.0, 0.0, 6.0))
    got = run(depth, roll=roll)
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    # Wall x = 6: along bearing t the range is 6 / cos t; the floor never shows.
    for j in (0, 20, 35, 36, 50, 71):
        lo, hi = element_edges_deg(layout, j)
        nearest = 0.0 if lo <= 0 <= hi else min(abs(lo), abs(hi))
        expected = math.floor(600 / math.cos(math.radians(nearest)))
        assert expected - 1 <= got[j] <= expected + 4, (j, got[j], expected)


# --- an obstacle straddling two sectors -------------------------------------------------------
def test_obstacle_straddling_two_elements_appears_in_both():
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    # Symmetric view: the boundary between elements 35 and 36 is bearing 0.
    assert element_edges_deg(layout, 36)[0] == pytest.approx(0.0, abs=1e-9)
    rays = rays_level()
    x, y, _ = rays
    wall = hit_vertical_plane(rays, 1.0, 0.0, 8.0)
    pole = hit_vertical_plane(rays, 1.0, 0.0, 2.0)
    half_width = 2.0 * math.tan(math.radians(0.5))                # +-0.5 degree at 2 m
    depth = np.where(np.abs(pole * y) <= half_width, pole, wall)
    got = run(depth, layout=layout)
    assert got[35] in (199, 200) and got[36] in (199, 200)
    for j in (34, 37):
        lo, hi = element_edges_deg(layout, j)
        expected = math.floor(800 / math.cos(math.radians(min(abs(lo), abs(hi)))))
        assert expected - 1 <= got[j] <= expected + 1


# --- layouts -------------------------------------------------------------------------------
def test_fov_layout_offset_is_the_centre_of_element_zero():
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    assert layout.kind == "fov"
    assert layout.increment_deg == pytest.approx(HFOV_DEG / 72)
    assert layout.angle_offset_deg == pytest.approx(-HFOV_DEG / 2 + HFOV_DEG / 144)
    assert layout.centres_deg()[-1] == pytest.approx(HFOV_DEG / 2 - HFOV_DEG / 144)


def test_fov_layout_follows_mount_yaw_and_an_off_centre_principal_point():
    intr = Intrinsics(264.0, 264.0, 300.0, 179.5, 640, 360)
    left = math.degrees(math.atan((-0.5 - 300.0) / 264.0))
    right = math.degrees(math.atan((639.5 - 300.0) / 264.0))
    layout = geometry.make_layout("fov", [(intr, Mount(yaw_deg=30.0))])
    assert layout.increment_deg == pytest.approx((right - left) / 72)
    assert layout.angle_offset_deg == pytest.approx(30.0 + left + (right - left) / 144)


def test_fov_layout_spans_several_cameras():
    front, right_cam = (INTR, Mount()), (INTR, Mount(yaw_deg=90.0))
    layout = geometry.make_layout("fov", [front, right_cam])
    span = 90.0 + HFOV_DEG                                        # -50.5 .. 140.5
    assert layout.increment_deg == pytest.approx(span / 72)
    assert layout.start_deg == pytest.approx(-HFOV_DEG / 2)
    # A camera straddling +-180 degrees: the covering arc wraps, not 360 degrees wide.
    back = geometry.make_layout("fov", [(INTR, Mount(yaw_deg=180.0))])
    assert back.increment_deg == pytest.approx(HFOV_DEG / 72)
    assert back.start_deg % 360 == pytest.approx(180 - HFOV_DEG / 2)


def test_px4_layout_is_five_degree_elements_on_multiples_of_five_over_360():
    layout = geometry.make_layout("px4", [(INTR, Mount(yaw_deg=12.0))])
    assert (layout.kind, layout.increment_deg, layout.angle_offset_deg) == ("px4", 5.0, 0.0)
    centres = layout.centres_deg()
    assert np.allclose(np.mod(centres, 5.0), 0.0)
    assert len(set(np.round(np.mod(centres, 360.0)).astype(int))) == 72
    assert int(layout.element_of(-2.4)) == 0 and int(layout.element_of(2.6)) == 1
    assert int(layout.element_of(-2.6)) == 71 and int(layout.element_of(180.0)) == 36


def test_px4_layout_fills_unseen_directions_with_unknown():
    layout = geometry.make_layout("px4", [(INTR, Mount())])
    got = run(np.full((360, 640), 3.0), layout=layout)
    assert got[0] in (299, 300)
    # Element 1 covers [2.5, 7.5) degrees: nearest range 3 / cos(2.5).
    assert got[1] == math.floor(300 / math.cos(math.radians(2.5)))
    # The view is +-50.5 degrees: elements 11..61 (52.5 .. 307.5 degrees) see nothing.
    assert (got[11:62] == UNKNOWN).all()
    assert (got[:11] != UNKNOWN).all() and (got[62:] != UNKNOWN).all()


def test_layout_kind_is_checked():
    with pytest.raises(ConfigError, match="auto"):
        geometry.make_layout("auto", [(INTR, Mount())])
    assert geometry.resolve_layout_kind("auto", "px4") == "px4"
    assert geometry.resolve_layout_kind("auto", "ardupilot") == "fov"
    assert geometry.resolve_layout_kind("auto", None) == "px4"      # not heard yet: safe for both
    assert geometry.resolve_layout_kind("fov", "px4") == "px4"      # PX4 misreads narrow elements
    assert geometry.resolve_layout_kind("px4", "ardupilot") == "px4"
    assert geometry.resolve_layout_kind("fov", None) == "fov"
    with pytest.raises(ConfigError, match="obstacle.layout"):
        geometry.resolve_layout_kind("wide", None)
    with pytest.raises(ValueError):
        geometry.SectorLayout("fov", -1.0, 0.0)
    with pytest.raises(ValueError):
        geometry.SectorLayout("fov", 6.0, 0.0)                    # 72 x 6 > 360 degrees


# --- camera mount yaw and several cameras ---------------------------------------------------
def test_camera_yawed_ninety_right_reports_in_the_right_elements():
    # Mount yaw 90: a wall 2.5 m to the vehicle's right (y = 2.5) is square to the
    # optical axis, so Z = 2.5 on every pixel (from rays_yawed: y = 1 + 0*a).
    mount = Mount(yaw_deg=90.0)
    depth = hit_vertical_plane(rays_yawed(90.0), 0.0, 1.0, 2.5)
    assert np.allclose(depth, 2.5)
    px4 = geometry.make_layout("px4", [(INTR, mount)])
    got = run(depth, mount=mount, layout=px4)
    assert got[18] in (249, 250)                                  # 90 degrees: right
    assert got[22] == math.floor(250 / math.cos(math.radians(17.5)))   # [107.5, 112.5)
    assert (got[:7] == UNKNOWN).all() and got[54] == UNKNOWN     # ahead and left unseen
    fov = geometry.make_layout("fov", [(INTR, mount)])
    assert fov.angle_offset_deg == pytest.approx(90 - HFOV_DEG / 2 + HFOV_DEG / 144)
    got = run(depth, mount=mount, layout=fov)
    assert got[35] in (249, 250) and got[36] in (249, 250)


def test_merge_of_three_cameras_into_one_message():
    px4 = geometry.make_layout("px4", [(INTR, Mount(yaw_deg=y)) for y in (0.0, 90.0, -90.0)])
    front = run(np.full((360, 640), 4.0), mount=Mount(), layout=px4)          # wall x = 4
    right = run(np.full((360, 640), np.inf), mount=Mount(yaw_deg=90.0), layout=px4)  # too far
    left = run(np.full((360, 640), np.nan), mount=Mount(yaw_deg=-90.0), layout=px4)  # no data
    merged = geometry.merge_distances([front, right, left], CFG)
    assert merged[0] in (399, 400)
    assert merged[18] == FREE                                     # right: observed, clear
    assert merged[54] == UNKNOWN and merged[36] == UNKNOWN        # left: no data; behind: unseen
    # 45 degrees is seen by both front (the wall, 4 / cos 42.5) and right (free): obstacle wins.
    assert right[9] == FREE
    expected = math.floor(400 / math.cos(math.radians(42.5)))
    assert merged[9] == front[9] and expected - 1 <= front[9] <= expected + 2


def test_merge_is_min_of_observed_free_only_if_nobody_sees_an_obstacle():
    a = np.array([UNKNOWN, FREE, 500, UNKNOWN] + [UNKNOWN] * 68, dtype=np.uint16)
    b = np.array([300, UNKNOWN, FREE, UNKNOWN] + [UNKNOWN] * 68, dtype=np.uint16)
    merged = geometry.merge_distances([a, b], CFG)
    assert list(merged[:4]) == [300, FREE, 500, UNKNOWN]
    assert (geometry.merge_distances([], CFG) == UNKNOWN).all()
    with pytest.raises(ValueError, match="contract"):
        geometry.merge_distances([np.zeros(72, dtype=np.uint16)], CFG)


# --- value conventions -----------------------------------------------------------------------
def test_special_depth_values_map_to_contract_values():
    shape = (360, 640)
    assert (run(np.full(shape, np.nan)) == UNKNOWN).all()
    assert (run(np.zeros(shape)) == UNKNOWN).all()
    assert (run(np.full(shape, -2.0)) == UNKNOWN).all()
    assert (run(np.full(shape, -np.inf)) == CFG.min_distance_cm).all()   # too close: min, never 0
    assert (run(np.full(shape, 0.1)) == CFG.min_distance_cm).all()       # 10 cm -> clamped to min
    assert (run(np.full(shape, np.inf)) == FREE).all()                   # too far: observed free
    assert (run(np.full(shape, 35.0)) == FREE).all()                     # beyond max: free


def test_min_points_decides_observed_or_unknown():
    depth = np.full((360, 640), np.nan)
    depth[170:189, 320] = 3.0                                     # 19 points in element 36
    got = run(depth)
    assert (got == UNKNOWN).all()
    depth[189, 320] = 3.0                                         # the 20th
    got = run(depth)
    assert got[36] == 300 and (np.delete(got, 36) == UNKNOWN).all()


def test_single_near_pixel_sets_its_element_minimum():
    depth = np.full((360, 640), 6.0)
    depth[180, 330] = 1.5                                         # one pixel, bearing ~2.3 deg
    got = run(depth)
    j = int(geometry.make_layout("fov", [(INTR, Mount())]).element_of(
        math.degrees(math.atan((330 - 319.5) / 264))))
    assert got[j] == math.floor(150 * math.hypot(1.0, (330 - 319.5) / 264))
    assert (np.delete(got, j) >= 600).all()


def test_exclude_mask_drops_pixels():
    depth = np.full((360, 640), 3.0)
    depth[:, 400:] = np.inf
    exclude = np.zeros((360, 640), dtype=bool)
    exclude[:, :200] = True
    got = run(depth, exclude=exclude)
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    left_j = int(layout.element_of(math.degrees(math.atan((100 - 319.5) / 264))))
    mid_j = int(layout.element_of(math.degrees(math.atan((300 - 319.5) / 264))))
    right_j = int(layout.element_of(math.degrees(math.atan((500 - 319.5) / 264))))
    assert got[left_j] == UNKNOWN and 300 <= got[mid_j] < 310 and got[right_j] == FREE
    assert (run(depth, exclude=np.ones((360, 640), dtype=bool)) == UNKNOWN).all()


def test_cached_tables_give_the_same_answer():
    depth = hit_floor(rays_pitched(-0.2), 1.0)
    geometry.clear_cache()
    first = run(depth, pitch=-0.2)
    again = run(depth, pitch=-0.2)
    other = run(np.full((360, 640), 3.0), pitch=0.0)
    assert np.array_equal(first, again)
    assert np.array_equal(run(depth, pitch=-0.2), first) and not np.array_equal(first, other)


def test_bad_inputs_are_refused_with_the_field_named():
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    with pytest.raises(SourceError, match="shape"):
        geometry.obstacle_distances_cm(np.zeros((10, 10), np.float32), INTR, Mount(), 0, 0, layout, CFG)
    with pytest.raises(SourceError, match="dtype"):
        geometry.obstacle_distances_cm(np.zeros((360, 640), np.int16), INTR, Mount(), 0, 0, layout, CFG)
    with pytest.raises(SourceError, match="exclude_mask"):
        geometry.obstacle_distances_cm(np.zeros((360, 640), np.float32), INTR, Mount(), 0, 0, layout,
                                       CFG, exclude_mask=np.zeros((360, 640), np.uint8))


# --- the shortcut we do not use ----------------------------------------------------------------
def test_band_loop_shortcut_behaves_like_the_common_script():
    wall = np.full((360, 640), 3.0, dtype=np.float32)
    out = geometry.band_loop_distances_cm(wall, INTR, 0.0, CFG)
    assert (out == 300).all()                                     # optical depth, every column
    far = np.full((360, 640), np.inf, dtype=np.float32)
    assert (geometry.band_loop_distances_cm(far, INTR, 0.0, CFG) == UNKNOWN).all()  # free -> unknown
    layout = geometry.band_loop_layout(INTR)
    assert layout.angle_offset_deg == pytest.approx(-HFOV_DEG / 2)   # the left edge, not the centre


def test_image_height_not_a_multiple_of_the_processing_block():
    # ZED VGA: 672x376 (the last block of rows is partial). A wall square to the axis
    # at 3 m: range 3 / cos(t) along bearing t, every element observed.
    intr = Intrinsics(264.0, 264.0, 335.5, 187.5, 672, 376)
    layout = geometry.make_layout("fov", [(intr, Mount())])
    depth = np.full((376, 672), 3.0, dtype=np.float32)
    depth[370:, :] = 1.0          # a near ledge in the bottom rows: 1 m below the camera, out of band
    got = geometry.obstacle_distances_cm(depth, intr, Mount(), 0.0, 0.0, layout, CFG)
    for j in range(72):
        lo, hi = element_edges_deg(layout, j)
        nearest = 0.0 if lo <= 0 <= hi else min(abs(lo), abs(hi))
        expected = math.floor(300 / math.cos(math.radians(nearest)))
        assert expected - 1 <= got[j] <= expected + 3, (j, got[j], expected)
    # Something 0.4 m ahead in the last 4 rows: height -0.4 * (372 - 187.5) / 264 = -0.28 m,
    # inside the band; range 0.4 * hypot(1, a) with |a| < 0.02.
    depth[372:, 330:340] = 0.4
    got = geometry.obstacle_distances_cm(depth, intr, Mount(), 0.0, 0.0, layout, CFG)
    assert got.min() in (39, 40)


def test_an_exactly_level_ray_is_not_dropped():
    # cy on a pixel centre: row 180 looks exactly level (height 0 at any range), where
    # float signs of zero once turned its band limit into -inf.
    intr = Intrinsics(264.0, 264.0, 319.5, 180.0, 640, 360)
    cfg = ObstacleConfig(min_points=1)
    layout = geometry.make_layout("fov", [(intr, Mount())])
    depth = np.full((360, 640), np.nan, dtype=np.float32)
    depth[180, :] = np.inf
    assert (geometry.obstacle_distances_cm(depth, intr, Mount(), 0.0, 0.0, layout, cfg) == FREE).all()
    depth[180, 318:322] = 5.0
    got = geometry.obstacle_distances_cm(depth, intr, Mount(), 0.0, 0.0, layout, cfg)
    assert got[35] == 500 and got[36] == 500


# --- against a slow, plain float64 reference --------------------------------------------------
def _rot(yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0):
    """Rz(yaw) Ry(pitch) Rx(roll), FRD, written out from the conventions in companion/frame.py."""
    y, p, r = (math.radians(v) for v in (yaw_deg, pitch_deg, roll_deg))
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    return rz @ ry @ rx


def reference_distances(depth, intr, mount, roll, pitch, layout, cfg):
    """Per pixel, in float64, exactly as docs/geometry.md describes; minimum by np.minimum.at."""
    a, b = pixel_ab(intr)
    m = _rot(0.0, math.degrees(pitch), math.degrees(roll)) @ _rot(mount.yaw_deg, mount.pitch_deg,
                                                                  mount.roll_deg)
    dx, dy, dz = (m[i, 0] + m[i, 1] * a + m[i, 2] * b for i in range(3))
    z = depth.astype(np.float64)
    k = np.hypot(dx, dy)
    hi_m = (cfg.max_distance_cm + 1) / 100.0
    with np.errstate(invalid="ignore", over="ignore"):
        r_cm = z * k * 100.0
        h = -z * dz
        obstacle = (z > 0) & (np.floor(r_cm) <= cfg.max_distance_cm) & (h >= cfg.band_low_m) & (
            h <= cfg.band_high_m)
        h_at_max = -dz / k * hi_m                          # the ray's height at range max + 1
        free = (z > 0) & (np.floor(r_cm) > cfg.max_distance_cm) & (h_at_max >= cfg.band_low_m) & (
            h_at_max <= cfg.band_high_m)
        close = z == -np.inf
    value = np.where(close, cfg.min_distance_cm,
                     np.where(free, cfg.max_distance_cm + 1,
                              np.maximum(np.floor(np.nan_to_num(r_cm, nan=0, posinf=0, neginf=0)),
                                         cfg.min_distance_cm)))
    taken = obstacle | free | close
    element = layout.element_of(np.degrees(np.arctan2(dy, dx)))
    taken &= element >= 0
    mins = np.full(72, np.inf)
    np.minimum.at(mins, element[taken], value[taken])
    counts = np.bincount(element[taken], minlength=72)
    return np.where(counts >= cfg.min_points, mins, UNKNOWN).astype(np.int64)


@pytest.mark.parametrize("seed", range(6))
def test_fast_geometry_matches_the_plain_reference(seed):
    rng = np.random.default_rng(seed)
    intr = Intrinsics(120.0, 120.0, 79.5, 44.5, 160, 90)          # small: the reference is slow
    mount = Mount(yaw_deg=float(rng.uniform(-60, 60)), pitch_deg=float(rng.uniform(-20, 20)),
                  roll_deg=float(rng.uniform(-10, 10)))
    roll, pitch = float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.4, 0.2))
    cfg = ObstacleConfig(min_points=int(rng.integers(1, 8)))
    depth = rng.uniform(0.1, 30.0, (90, 160))                      # near, in-range and beyond max
    depth[rng.random(depth.shape) < 0.1] = np.nan
    depth[rng.random(depth.shape) < 0.03] = np.inf
    depth[rng.random(depth.shape) < 0.01] = -np.inf
    depth[rng.random(depth.shape) < 0.01] = 0.0
    for kind in ("fov", "px4"):
        layout = geometry.make_layout(kind, [(intr, mount)])
        fast = geometry.obstacle_distances_cm(depth.astype(np.float32), intr, mount, roll, pitch, layout, cfg)
        ref = reference_distances(depth.astype(np.float32), intr, mount, roll, pitch, layout, cfg)
        assert np.array_equal(fast == UNKNOWN, ref == UNKNOWN), (kind, fast, ref)
        assert np.array_equal(fast == FREE, ref == FREE), (kind, fast, ref)
        assert np.abs(fast.astype(np.int64) - ref).max() <= 1, (kind, fast, ref)


def test_two_threads_on_halves_of_a_vga_frame_match_one_thread_and_the_reference(monkeypatch):
    """640x360 runs as two halves on two threads (cv2's clamp there may turn NaN into max + 1 on some
    platforms, so NaN is dropped by its own mask): the same values as one thread, and as the plain
    float64 reference; a run of NaN columns stays unknown, never free."""
    rng = np.random.default_rng(11)
    intr = Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360)
    mount = Mount(pitch_deg=-5.0, x_m=0.1)
    roll, pitch = 0.05, -0.1
    cfg = ObstacleConfig()
    depth = rng.uniform(0.1, 30.0, (360, 640)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    depth[rng.random(depth.shape) < 0.03] = np.inf
    depth[rng.random(depth.shape) < 0.01] = -np.inf
    depth[:, 300:340] = np.nan                                   # a few elements see nothing at all
    exclude = rng.random(depth.shape) < 0.2
    for kind in ("fov", "px4"):
        layout = geometry.make_layout(kind, [(intr, mount)])
        ref = reference_distances(np.where(exclude, np.nan, depth), intr, mount, roll, pitch, layout, cfg)
        two = geometry.obstacle_distances_cm(depth, intr, mount, roll, pitch, layout, cfg, exclude_mask=exclude)
        monkeypatch.setattr(tables, "PARALLEL_MIN_PX", 10 ** 9)
        geometry.clear_cache()
        one = geometry.obstacle_distances_cm(depth, intr, mount, roll, pitch, layout, cfg, exclude_mask=exclude)
        monkeypatch.undo()
        assert np.array_equal(two, one), kind
        assert np.array_equal(two == UNKNOWN, ref == UNKNOWN) and np.array_equal(two == FREE, ref == FREE), kind
        assert np.abs(two.astype(np.int64) - ref).max() <= 1, kind
        assert (two == UNKNOWN).sum() >= 2, kind                 # the NaN columns' elements


def test_the_bearing_polynomial_is_as_close_as_float32_arctan2():
    rng = np.random.default_rng(3)
    y = np.concatenate([rng.normal(size=4000), [0.0, 0.0, -0.0, 1.0, -1.0, 0.0, 3.0]]).astype(np.float32)
    x = np.concatenate([rng.normal(size=4000), [0.0, -1.0, -1.0, 0.0, 0.0, 1.0, 3.0]]).astype(np.float32)
    y, x = (v * np.float32(100.0) for v in (y[None, :], x[None, :]))
    scratch = [np.empty_like(x) for _ in range(3)] + [np.empty(x.shape, np.uint8) for _ in range(2)]
    got = tables._approx_arctan2(y, x, *scratch)
    exact = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    # The same direction: -0.0 behind reads +pi here, -pi in numpy (the table takes numpy's value there:
    # f is then a whole number, which always gets np.arctan2).
    turn = (got - exact + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(turn).max() < 4e-7


@pytest.mark.parametrize("kind", ["fov", "px4"])
def test_tables_give_np_arctan2s_elements_and_are_the_same_every_build(kind):
    """The element index per pixel is floor(arctan2 / increment + 36) with numpy's arctan2 itself (the
    polynomial only decides which pixels are far from a boundary), and building the tables twice gives
    the same bits (cv2.magnitude's threads once made them differ by an ulp from run to run)."""
    intr = Intrinsics(300.0, 300.0, 320.0, 180.0, 640, 360)
    mount, cfg = Mount(pitch_deg=-20.0, roll_deg=5.0), ObstacleConfig()
    layout = geometry.make_layout(kind, [(intr, mount)])
    nbins = cfg.max_distance_cm - cfg.min_distance_cm + 2

    def build():
        b = tables.TableBuilder(intr, mount, 0.1, -0.2, layout, cfg, nbins)
        t = tables.Tables(*(np.empty((360, 640), np.float32) for _ in range(3)), nbins)
        sc = tables.Scratch((90, 640))
        for r0 in range(0, 360, 90):
            b.block(sc, r0, r0 + 90, t)
        return b, t

    b, first = build()
    for _ in range(3):
        again = build()[1]
        assert all(np.array_equal(getattr(again, k), getattr(first, k)) for k in ("base", "k100", "r_band"))
    x100 = -np.add(b.xn[0][:, None], b.xn[1][None, :])           # the builder keeps them negated
    y100 = -np.add(b.yn[0][:, None], b.yn[1][None, :])
    f = np.multiply(np.arctan2(y100, x100), np.float32(b.scale)) + np.float32(36.0)
    if kind == "px4":
        f = np.where(f >= 72, f - np.float32(72.0), f)
    element = np.floor(np.clip(f, -0.5, 72.5))
    assert np.array_equal((first.base - (nbins - cfg.min_distance_cm)) / nbins, element)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork: POSIX only")
def test_a_forked_child_still_gets_its_distances():
    """The second thread is an executor's: a child forked after its first use inherits the executor but
    not the thread, and without the at-fork reset its first frame waited forever."""
    script = textwrap.dedent("""
        import os, signal, numpy as np
        from companion import geometry as g
        from companion.config import ObstacleConfig
        from companion.frame import Intrinsics, Mount
        intr, cfg = Intrinsics(300., 300., 320., 180., 640, 360), ObstacleConfig()
        layout = g.make_layout("fov", [(intr, Mount())])
        z = np.full((360, 640), 5.0, np.float32)
        g.obstacle_distances_cm(z, intr, Mount(), 0.0, 0.0, layout, cfg)
        pid = os.fork()
        if pid == 0:
            signal.alarm(20)
            d = g.obstacle_distances_cm(z, intr, Mount(), 0.01, 0.0, layout, cfg)
            os._exit(0 if 499 <= int(d.min()) <= 500 else 3)       # the wall, 5 m ahead
        print(os.waitpid(pid, 0)[1])
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.strip() == "0", done.stdout + done.stderr


def _tables(intr, mount, roll, pitch, kind, fast_bearing):
    cfg = ObstacleConfig()
    nbins = cfg.max_distance_cm - cfg.min_distance_cm + 2
    layout = geometry.make_layout(kind, [(intr, mount)])
    b = tables.TableBuilder(intr, mount, roll, pitch, layout, cfg, nbins)
    b.fast_bearing = fast_bearing
    t = tables.Tables(*(np.empty((intr.height, intr.width), np.float32) for _ in range(3)), nbins)
    sc = tables.Scratch((min(90, intr.height), intr.width))
    for r0 in range(0, intr.height, 90):
        b.block(sc, r0, min(r0 + 90, intr.height), t)
    return t


@pytest.mark.parametrize("kind", ["fov", "px4"])
def test_phase_and_polynomial_bearings_build_the_same_tables(kind):
    """cv2.phase decides the element of every pixel far from a boundary, np.arctan2 the rest: the
    tables are the same bits as from the polynomial path (itself checked against np.arctan2 above),
    including a camera looking straight down, whose nadir ray has no bearing at all."""
    assert tables.phase_is_accurate()           # this OpenCV: otherwise the polynomial is used
    rng = np.random.default_rng(4)
    cases = [(Intrinsics(300.0, 300.0, 320.0, 180.0, 640, 360), Mount(pitch_deg=-90.0), 0.0, 0.0)]
    for _ in range(6):
        cases.append((Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360),
                      Mount(yaw_deg=float(rng.uniform(-90, 90)), pitch_deg=float(rng.uniform(-40, 20))),
                      float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5))))
    for intr, mount, roll, pitch in cases:
        fast = _tables(intr, mount, roll, pitch, kind, True)
        slow = _tables(intr, mount, roll, pitch, kind, False)
        for key in ("base", "k100", "r_band"):
            assert np.array_equal(getattr(fast, key), getattr(slow, key), equal_nan=True), (key, mount)



def _cached_tables(key):
    with cache.LOCK:
        t = cache.CACHE[key]
        return tuple(getattr(t, k).copy() for k in ("base", "k100", "r_band"))


def _cases_built_inline(size, per_layout):
    """Random mounts and attitudes at one image size, both layouts: (the call's arguments, depth, cache key,
    the distances and the tables the call builds for itself), the cache cleared after each."""
    w, h = size
    intr = Intrinsics(0.45 * w, 0.45 * w, (w - 1) / 2.0, (h - 1) / 2.0, w, h)
    rng = np.random.default_rng(w + h)
    cfg = ObstacleConfig()
    depth = rng.uniform(0.2, 25.0, (h, w)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    for kind in ("fov", "px4"):
        for _ in range(per_layout):
            mount = Mount(yaw_deg=float(rng.uniform(-30, 30)), pitch_deg=float(rng.uniform(-40, 10)))
            roll, pitch = (float(v) for v in rng.uniform(-0.4, 0.4, 2))
            args = (intr, mount, roll, pitch, geometry.make_layout(kind, [(intr, mount)]), cfg)
            key = cache.table_key(*args)
            geometry.clear_cache()
            inline = geometry.obstacle_distances_cm(depth, *args)
            built_inline = _cached_tables(key)
            geometry.clear_cache()
            yield args, depth, key, inline, built_inline


@pytest.mark.parametrize("size", [(640, 360), (672, 376), (320, 180), (64, 40)])
def test_tables_built_ahead_are_those_the_call_builds_and_change_nothing(size):
    """prepare_tables (the pipeline runs it beside the fusion) caches the same tables bit for bit as
    obstacle_distances_cm builds for itself, for image heights that do and do not split into whole
    blocks, and the distances are the same whether the tables were built ahead or not."""
    for args, depth, key, inline, built_inline in _cases_built_inline(size, 3):
        assert geometry.prepare_tables(*args) is True
        assert geometry.prepare_tables(*args) is False   # cached now
        for a, b in zip(built_inline, _cached_tables(key)):
            assert np.array_equal(a, b, equal_nan=True), (size, args[4].kind)
        assert np.array_equal(inline, geometry.obstacle_distances_cm(depth, *args)), (size, args[4].kind)


def test_tables_built_ahead_on_another_thread_while_frames_are_processed():
    """The pipeline's pattern under load: a build for the next attitude runs on the table thread while
    this thread processes frames at other attitudes; every result equals a fresh single-call result."""
    intr = Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360)
    mount, cfg = Mount(pitch_deg=-10.0, x_m=0.1), ObstacleConfig()
    layout = geometry.make_layout("fov", [(intr, mount)])
    rng = np.random.default_rng(8)
    depth = rng.uniform(0.3, 20.0, (360, 640)).astype(np.float32)
    attitudes = [tuple(float(v) for v in rng.uniform(-0.2, 0.2, 2)) for _ in range(12)]
    expected = []
    for roll, pitch in attitudes:
        geometry.clear_cache()
        expected.append(geometry.obstacle_distances_cm(depth, intr, mount, roll, pitch, layout, cfg))
    geometry.clear_cache()
    for i, (roll, pitch) in enumerate(attitudes):
        pending = geometry.prepare_tables_async(intr, mount, roll, pitch, layout, cfg)
        other = attitudes[(i + 5) % len(attitudes)]          # meanwhile, a frame at another attitude
        assert np.array_equal(geometry.obstacle_distances_cm(depth, intr, mount, *other, layout, cfg),
                              expected[(i + 5) % len(attitudes)])
        if pending is not None:
            pending.result()
        assert np.array_equal(geometry.obstacle_distances_cm(depth, intr, mount, roll, pitch, layout, cfg),
                              expected[i])


def _ready_table_process(shape):
    """The geometry's table process for ``shape``, started and waited for (a fresh one per test)."""
    geometry.use_table_process(False)
    geometry.use_table_process(True)
    geometry.clear_cache()
    deadline = time.monotonic() + 30.0
    while ahead._table_process(shape) is None:
        assert time.monotonic() < deadline, "the table process did not start"
        time.sleep(0.05)
    return ahead._PROC


@pytest.mark.skipif(tables.PARTS < 2, reason="built ahead only with two cores or more")
@pytest.mark.parametrize("size", [(640, 360), (320, 180), (64, 40)])
def test_tables_built_in_the_table_process_are_those_the_call_builds(size):
    """The worker process builds into shared memory with the same code on the same row blocks (the
    parent's split, sent with each request): the same tables bit for bit, the same distances."""
    proc = _ready_table_process(size[::-1])
    try:
        for args, depth, key, inline, built_inline in _cases_built_inline(size, 4):
            assert geometry.prepare_tables_async(*args).result(timeout=30) is True
            with cache.LOCK:
                assert cache.CACHE[key].slot is not None and cache.CACHE[key].slot[0] is proc
            for a, b in zip(built_inline, _cached_tables(key)):
                assert np.array_equal(a, b, equal_nan=True), (size, args[4].kind)
            assert np.array_equal(geometry.obstacle_distances_cm(depth, *args), inline), (size, args[4].kind)
        geometry.clear_cache()
        assert proc.free_slots() == proc.slots            # every slot given back
    finally:
        geometry.use_table_process(True)


class _SmallCamera:
    """A 160x90 camera, its layout and a freshly started table process for it."""

    def __init__(self):
        self.intr = Intrinsics(120.0, 120.0, 79.5, 44.5, 160, 90)
        self.mount, self.cfg = Mount(), ObstacleConfig()
        self.layout = geometry.make_layout("fov", [(self.intr, self.mount)])
        self.proc = _ready_table_process((90, 160))

    def build_ahead(self, roll: float, intr=None) -> bool:
        """prepare_tables_async at ``roll`` (this camera or ``intr``), waited for."""
        intr = intr or self.intr
        layout = geometry.make_layout("fov", [(intr, self.mount)])
        return geometry.prepare_tables_async(intr, self.mount, roll, 0.0, layout, self.cfg).result(timeout=30)

    def slot_of(self, roll: float, intr=None):
        """The cached tables' shared slot (None: built on the thread)."""
        intr = intr or self.intr
        layout = geometry.make_layout("fov", [(intr, self.mount)])
        with cache.LOCK:
            return cache.CACHE[cache.table_key(intr, self.mount, roll, 0.0, layout, self.cfg)].slot


@pytest.fixture
def small_camera():
    if tables.PARTS < 2:
        pytest.skip("built ahead only with two cores or more")
    try:
        yield _SmallCamera()
    finally:
        geometry.use_table_process(True)


def test_the_table_process_outlives_a_service_stop_signal_until_its_pipe_closes(small_camera):
    """systemd's stop signals the whole group: the worker leaves it to the daemon, which closes its pipe."""
    import signal
    proc = small_camera.proc
    os.kill(proc.pid, signal.SIGTERM)
    time.sleep(0.3)
    assert proc._proc.poll() is None and not proc.dead
    assert small_camera.build_ahead(0.07) is True
    assert small_camera.slot_of(0.07) is not None
    proc.close()
    assert proc._proc.poll() is not None             # gone once its pipe closed


def test_a_dead_table_process_falls_back_to_the_thread_and_leaves_nothing_behind(small_camera):
    cam, proc = small_camera, small_camera.proc
    assert not os.path.exists(proc._path)           # unlinked once both sides had it mapped
    proc._proc.kill()
    proc._reader.join(timeout=10)
    assert proc.dead
    assert cam.build_ahead(0.05) is True            # built on the thread instead
    assert cam.slot_of(0.05) is None
    d = geometry.obstacle_distances_cm(np.full((90, 160), 4.0, np.float32), cam.intr, cam.mount, 0.05, 0.0,
                                       cam.layout, cam.cfg)
    assert 390 <= int(d[36]) <= 400                 # the wall 4 m ahead


@pytest.mark.skipif(not hasattr(os, "fork") or tables.PARTS < 2, reason="fork, two cores")
def test_a_forked_child_drops_the_parents_shared_tables_and_still_gets_its_distances():
    """Tables in the parent's shared slots would change under a forked child when the parent's worker
    reuses the slot: the child forgets them (and the worker) and builds its own."""
    script = textwrap.dedent("""
        import os, signal, time, numpy as np
        from companion import geometry as g
        from companion.geometry import ahead, cache
        from companion.config import ObstacleConfig
        from companion.frame import Intrinsics, Mount
        intr, cfg = Intrinsics(300., 300., 320., 180., 640, 360), ObstacleConfig()
        layout = g.make_layout("fov", [(intr, Mount())])
        z = np.full((360, 640), 5.0, np.float32)
        while ahead._table_process((360, 640)) is None:
            time.sleep(0.05)
        assert g.prepare_tables_async(intr, Mount(), 0.01, 0.0, layout, cfg).result(timeout=30)
        assert any(t.slot is not None for t in cache.CACHE.values())
        pid = os.fork()
        if pid == 0:
            signal.alarm(20)
            ok = not any(t.slot is not None for t in cache.CACHE.values()) and ahead._PROC is None
            d = g.obstacle_distances_cm(z, intr, Mount(), 0.01, 0.0, layout, cfg)
            os._exit(0 if ok and 499 <= int(d.min()) <= 500 else 3)
        print(os.waitpid(pid, 0)[1])
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=90, check=True)
    assert done.stdout.strip() == "0", done.stdout + done.stderr


def test_shared_tables_file_falls_back_when_dev_shm_is_full(monkeypatch):
    """A full /dev/shm (a container's 64 MB) is refused up front, not met later as SIGBUS: the file
    goes to the temporary folder instead, allocated and mapped."""
    from companion.geometry import proc as geometry_proc
    real = os.posix_fallocate

    def full_shm(fd, offset, size):
        if os.readlink(f"/proc/self/fd/{fd}").startswith("/dev/shm/"):
            raise OSError(28, "No space left on device")
        return real(fd, offset, size)

    monkeypatch.setattr(os, "posix_fallocate", full_shm)
    path, mm = geometry_proc._shared_file(1 << 20)
    try:
        assert not path.startswith("/dev/shm/") and os.path.getsize(path) == 1 << 20
        mm[:4] = b"abcd"
        assert mm[:4] == b"abcd"
    finally:
        mm.close()
        os.unlink(path)


def test_shared_tables_file_falls_back_when_dev_shm_is_not_writable(monkeypatch):
    import tempfile
    from companion.geometry import proc as geometry_proc
    real = tempfile.mkstemp

    def read_only_shm(*args, dir=None, **kwargs):
        if dir == "/dev/shm":
            raise PermissionError(13, "Permission denied", "/dev/shm")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", read_only_shm)
    path, mm = geometry_proc._shared_file(4096)
    try:
        assert not path.startswith("/dev/shm/") and os.path.getsize(path) == 4096
    finally:
        mm.close()
        os.unlink(path)


def test_no_free_slot_or_another_image_size_builds_on_the_thread(small_camera):
    cam, proc = small_camera, small_camera.proc
    big = Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360)
    assert cam.build_ahead(0.03, big) is True           # not the process's image size
    assert cam.slot_of(0.03, big) is None
    with proc._lock:
        taken, proc._free = proc._free, []              # every slot in use
    try:
        assert cam.build_ahead(0.04) is True
    finally:
        with proc._lock:
            proc._free = taken
    assert cam.slot_of(0.04) is None
    assert cam.build_ahead(0.05) is True and cam.slot_of(0.05) is not None   # and with a slot free again


def test_guard_keeps_unobserved_unknown_and_observed_never_farther():
    from companion.geometry import guard_distances
    cfg = ObstacleConfig()
    free, unk = cfg.max_distance_cm + 1, 65535
    camera = np.full(72, unk, np.uint16)
    enhanced = np.full(72, unk, np.uint16)
    camera[0:6] = [300, 300, 300, free, free, 500]
    enhanced[0:6] = [200, 400, free, 250, unk, unk]
    enhanced[10] = 150                                   # an obstacle the camera does not observe at all
    out = guard_distances(enhanced, camera)
    assert out.dtype == np.uint16
    assert list(out[0:6]) == [200, 300, 300, 250, free, 500]
    assert out[10] == unk and (out[6:] == unk).all()
    with pytest.raises(ValueError, match="72"):
        guard_distances(enhanced[:10], camera)


# --- the nearest supported surface (issue 36) --------------------------------------------------
FB = INTR.fx * INTR.baseline_m            # 31.68 px m


def _noisy_wall(d_m: float, sigma_d_px: float, seed: int = 0) -> np.ndarray:
    """A fronto-parallel wall at d_m whose depth comes from a disparity with Gaussian noise."""
    z = hit_vertical_plane(rays_level(), 1.0, 0.0, d_m)
    rng = np.random.default_rng(seed)
    disp = FB / z + rng.standard_normal(z.shape) * sigma_d_px
    return np.where(disp > 0, FB / disp, np.inf)


def _run_sigma(depth, sigma_d_px, layout=None):
    layout = layout or geometry.make_layout("fov", [(INTR, Mount())])
    return geometry.obstacle_distances_cm(depth.astype(np.float32), INTR, Mount(), 0.0, 0.0, layout, CFG,
                                          sigma_d_px=sigma_d_px)


def test_noisy_far_wall_reads_within_its_noise_not_its_near_tail():
    """8 m with sigma_d = 0.3 px: a pixel's sigma_Z is 0.61 m, so the nearest of the element's ~270
    pixels is 1.5 m short or more; the supported surface reads the wall's near edge within its noise
    (the 10 % quantile of its pixels: about 1.25 sigma_Z, less the 0.1 px bias margin), never beyond it."""
    depth = _noisy_wall(8.0, 0.3)
    centre = slice(30, 42)                  # elements within +-8 degrees: range within 1 % of 8 m
    nearest = run(depth)[centre].astype(float)
    got = _run_sigma(depth, 0.3)[centre].astype(float)
    assert np.median(nearest) < 680                        # the defect: 15 % or more short
    sigma_cm = geometry.range_sigma_cm(800.0, 0.3, INTR)
    assert np.all(got <= 800) and np.all(got >= 800 - 2 * sigma_cm), got
    assert np.median(got) > np.median(nearest) + 30


def test_one_frame_near_cluster_below_support_is_not_sent():
    """A mis-match streak (issue 36: 4 rows x 160 px at 0.62 m on the brick wall) in front of a wall at
    6 m: a few hundred pixels, 26 per element, under the support a surface at 0.62 m has (> 400)."""
    depth = _noisy_wall(6.0, 0.3)
    depth[138:142, 320:480] = 0.62
    nearest = run(depth)
    got = _run_sigma(depth, 0.3)
    streak = np.unique(geometry.make_layout("fov", [(INTR, Mount())]).element_of(
        np.degrees(np.arctan((np.arange(320, 480) - INTR.cx) / INTR.fx))))
    truth = run(hit_vertical_plane(rays_level(), 1.0, 0.0, 6.0)).astype(float)[streak]
    assert (nearest[streak] < 75).all()                    # today: a phantom at 0.62-0.72 m
    assert (got[streak] <= truth).all() and (got[streak] >= 0.85 * truth).all(), (got[streak], truth)


def test_thin_pole_with_support_is_sent():
    """A 4 cm pole (3.5 px) at 3 m over the whole band in front of a wall at 8 m: ~400 pixels, above
    the support a 3 cm x 30 cm patch has at 3 m (35): sent at 3 m."""
    depth = _noisy_wall(8.0, 0.3)
    col = int(round(INTR.cx + 0.2 * INTR.fx))             # bearing atan(0.2) = 11.3 degrees
    pole = slice(col - 2, col + 2)
    depth[:, pole] = FB / (FB / 3.0 + np.random.default_rng(1).standard_normal((360, 4)) * 0.3)
    got = _run_sigma(depth, 0.3)
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    j = int(layout.element_of(math.degrees(math.atan(0.2))))
    assert 280 <= got[j] <= 304, got[j - 1:j + 2]          # 3 m * hypot(1, 0.2) = 3.06 m, less noise


def test_zero_noise_keeps_the_exact_nearest_point():
    """sigma None or 0: the exact geometry (every test above); a clean wall with a tiny sigma: the same
    distances within a centimetre."""
    depth = hit_vertical_plane(rays_level(), math.cos(math.radians(20)), math.sin(math.radians(20)), 4.0)
    exact = run(depth)
    assert np.array_equal(_run_sigma(depth, None), exact) and np.array_equal(_run_sigma(depth, 0.0), exact)
    tiny = _run_sigma(depth, 1e-6)
    obst = exact <= CFG.max_distance_cm
    assert np.abs(tiny[obst].astype(int) - exact[obst].astype(int)).max() <= 1


def test_unsupported_obstacle_pixels_make_an_element_unknown_never_free():
    """Sky (free evidence) with a 3 x 3 px speck at 1 m: the speck is not sent, and the element is not
    free either: something was seen there that cannot be told from noise."""
    depth = np.full((360, 640), np.inf, np.float32)
    depth[170:173, 400:403] = 1.0
    got = _run_sigma(depth, 0.3)
    j = int(geometry.make_layout("fov", [(INTR, Mount())]).element_of(
        math.degrees(math.atan((401 - INTR.cx) / INTR.fx))))
    assert run(depth)[j] < 110                                  # today: sent at ~1 m
    assert got[j] == UNKNOWN
    assert (np.delete(got, j) == FREE).all()


def test_support_grows_toward_the_camera_and_sigma_with_range_squared():
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    t = geometry.support_px(np.array([60.0, 300.0, 1000.0]), INTR, layout)
    assert t[0] > 400 and 30 < t[1] < 40 and t[2] == geometry.SUPPORT_MIN_PX
    s = geometry.range_sigma_cm(np.array([100.0, 1000.0]), 0.3, INTR)
    assert s[1] == pytest.approx(100 * s[0]) and s[1] == pytest.approx(1e4 * 0.3 / FB, rel=1e-6)   # 10 m: 0.95 m
