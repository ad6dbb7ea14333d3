"""Obstacle geometry: a depth image becomes the 72 distances of OBSTACLE_DISTANCE.

A pure function of (depth frame, camera intrinsics, camera mount, vehicle
roll/pitch at capture time). Frames and formulas (docs/geometry.md has the
derivations):

- Pixel (u, v) with optical-axis depth Z is the point
  ``Z * ((u - cx)/fx, (v - cy)/fy, 1)`` in the camera optical frame
  (x right, y down, z forward), i.e. ``Z * (1, a_u, b_v)`` in camera FRD.
- The mount rotates it into body FRD: ``R_mount = Rz(yaw) Ry(pitch) Rx(roll)``.
- The vehicle's roll and pitch level it: ``R_level = Ry(pitch) Rx(roll)``.
  The levelled frame keeps the vehicle's heading (x forward, y right) but its
  z is straight down, so "height" means height above or below the camera.
- bearing = atan2(y, x) of the levelled point (clockwise, 0 = ahead);
  horizontal range = hypot(x, y); height = -z (up positive).

Obstacle points are selected by a height band in the levelled frame
(``band_low_m .. band_high_m`` relative to the camera), never by image row.
Each element is the minimum horizontal range over *all* its points.

Values follow docs/autopilot-contract.md exactly:
  65535            not observed (fewer than ``min_points`` informative pixels,
                   or outside every camera's field of view)
  max_distance + 1 observed and free
  min..max         the nearest obstacle, too-close returns clamped to min; never 0

Per-pixel classification (Z = depth_m, r = horizontal range, h = height):
  Z > 0, floor(r) <= max, h in the band        obstacle at r (clamped up to min)
  Z = -inf (ZED "too close")                   obstacle at min_distance
  Z > 0 with floor(r) > max, or Z = +inf, on
  a ray that stays in the band out to max + 1  free evidence (max + 1)
  anything else (NaN, 0, negative, floor or
  ceiling points, excluded pixels)             ignored: says nothing
A sector with at least ``min_points`` obstacle-or-free pixels is observed.
The band test is done as a per-ray range limit (h = r * slope), so all three
cases are one comparison per pixel, and shortening any depth can only lower
an element — the property tests check exactly that.

Speed: everything that depends only on (intrinsics, mount, roll, pitch,
layout, band) is a per-pixel table (built once per attitude, a few kept);
the per-frame work is a handful of cv2 operations into preallocated arrays
and one histogram over (element, cm) keys (``cv2.calcHist``, reading only the
pixels taken), which gives the exact per-element minimum in whole
centimetres and the point count in one pass.

The package, in the order a frame meets it: ``sectors`` (the 72 elements' layout, merging and guarding
arrays of them), ``tables`` (the per-pixel tables, built block by block), ``cache`` (the tables and
scratch arrays kept between frames), ``distances`` (one depth image to the 72 values), ``ahead`` (tables
built ahead, beside other work) and ``proc`` (the process that builds them); ``band_loop`` is the
common script's method, for benchmarks. Import the public names from here.
"""

from __future__ import annotations

from .ahead import (AHEAD_WAIT_S, ahead_state, prepare_tables, prepare_tables_async, start_table_process,
                    use_table_process)
from .band_loop import band_loop_distances_cm, band_loop_layout
from .cache import clear_cache
from .distances import SUPPORT_MIN_PX, obstacle_distances_cm, range_sigma_cm, support_px, supported_distances_cm
from .sectors import (COUNT, PX4_INCREMENT_DEG, UNKNOWN_CM, SectorLayout, camera_span_deg, guard_distances,
                      make_layout, merge_distances, resolve_layout_kind)

__all__ = [
    "UNKNOWN_CM", "SectorLayout", "make_layout", "resolve_layout_kind", "obstacle_distances_cm",
    "merge_distances", "guard_distances", "camera_span_deg", "band_loop_distances_cm", "band_loop_layout",
    "clear_cache", "prepare_tables", "prepare_tables_async", "use_table_process", "start_table_process",
    "ahead_state", "supported_distances_cm", "support_px", "range_sigma_cm",
    "COUNT", "PX4_INCREMENT_DEG", "AHEAD_WAIT_S", "SUPPORT_MIN_PX",
]
