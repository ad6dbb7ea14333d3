"""The common companion script's band loop: the method this project does NOT use, for benchmarks."""

from __future__ import annotations

import math

import numpy as np

from ..config import ObstacleConfig
from ..frame import Intrinsics, Mount
from .sectors import COUNT, UNKNOWN_CM, SectorLayout


def band_loop_layout(intrinsics: Intrinsics, mount: Mount = Mount()) -> SectorLayout:
    """The layout the common companion script sends: ``angle_offset`` at the LEFT EDGE.

    ``angle_offset = yaw - hfov/2`` and ``increment_f = hfov/72`` (the known
    half-element error). For benchmarks only.
    """
    hfov = intrinsics.hfov_deg
    return SectorLayout("fov", hfov / COUNT, mount.yaw_deg - hfov / 2.0)


def band_loop_distances_cm(depth_m: np.ndarray, intrinsics: Intrinsics, pitch_rad: float,
                           cfg: ObstacleConfig, rows: int = 10,
                           line_height_ratio: float = 0.5) -> np.ndarray:
    """The common companion-script shortcut — the method this project does NOT use.

    A faithful reimplementation of the widely copied ``distances_from_depth_image``
    loop (e.g. ArduPilot's d4xx_to_mavlink.py) for issue 7's benchmark:
    element i reads ONE pixel column ``int(i * W / 72)`` (a linear pixel-to-angle
    map), takes the minimum raw depth Z (optical-axis depth, not horizontal
    range) over a ``rows``-tall band around one image row, shifted by
    ``sin(pitch/2) / sin(vfov/2) * H`` for pitch, in a Python loop; values
    strictly inside (min, max) become cm, everything else 65535 — so free
    space is reported as unknown, which blocks PX4. Pair with
    :func:`band_loop_layout` for the angles it claims.

    Its faults: 71/72 of the columns are never looked at; a pitched vehicle sees
    the floor once the band moves onto it; a low obstacle under the band is
    missed; NaN poisons a whole element (np.min of NaN is NaN, which then fails
    the range test and reads as unknown).
    Returns uint16[72].
    """
    h, w = depth_m.shape
    out = np.full(COUNT, UNKNOWN_CM, dtype=np.uint16)
    centre = h * line_height_ratio
    centre += math.sin(pitch_rad / 2.0) / math.sin(math.radians(intrinsics.vfov_deg) / 2.0) * h
    centre = max(0.0, min(centre, float(h)))
    upper = min(float(h), max(1.0, centre + rows / 2.0))
    lower = min(float(h - 1), max(0.0, centre - rows / 2.0))
    min_m, max_m = cfg.min_distance_cm / 100.0, cfg.max_distance_cm / 100.0
    step = w / COUNT
    for i in range(COUNT):
        column = depth_m[int(lower):int(upper), int(i * step)]
        if column.size == 0:
            continue
        dist_m = float(np.min(column))
        if min_m < dist_m < max_m:
            out[i] = int(dist_m * 100)
    return out
