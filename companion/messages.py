"""Pure MAVLink message builders: values in, pymavlink keyword arguments out.

Every builder returns a dict ready for ``mav.<name>_send(**kwargs)`` (and
``mav.<name>_encode(**kwargs)``), with the field values the autopilot contract
(docs/autopilot-contract.md) requires. Nothing here does I/O or reads a clock:
times are arguments. Bad values raise ``ValueError`` naming the field — they
are programming errors upstream, and a wrong value here flies into a wall.

Decisions (docs/geometry.md has the reasoning):
- OBSTACLE_DISTANCE: ``frame = 12`` (MAV_FRAME_BODY_FRD), ``increment_f`` always
  > 0 and the integer ``increment`` = round(increment_f), at least 1, as the
  fallback; ``angle_offset`` = centre of element 0; ``time_usec`` = capture time.
- Stale depth: :func:`unknown_obstacle_kwargs` — all 65535 (nothing claimed).
- DISTANCE_SENSOR for an invalid reading: ``current_distance = max_distance + 1``
  and ``signal_quality = 1``. ArduPilot then marks the rangefinder
  OutOfRangeHigh (not healthy, not "No Data", so arming is not blocked by a
  momentary no-return) and PX4 maps quality 1 to its 0 = invalid and also finds
  the value outside [min, max]. 0 is not used: below min it would read as
  "OutOfRangeLow", i.e. the ground is right under the sensor.
- Heartbeat ``system_status``: :func:`system_status_for`.
"""

from __future__ import annotations

import math

import numpy as np

from .config import ObstacleConfig
from .frame import RangeSample

__all__ = [
    "MAV_FRAME_BODY_FRD", "MAV_DISTANCE_SENSOR_LASER", "MAV_STATE_STANDBY", "MAV_STATE_ACTIVE",
    "MAV_STATE_CRITICAL", "UNKNOWN_CM", "obstacle_distance_kwargs", "unknown_obstacle_kwargs",
    "distance_sensor_kwargs", "system_status_for",
]

MAV_FRAME_BODY_FRD = 12
MAV_DISTANCE_SENSOR_LASER = 0
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
UNKNOWN_CM = 65535
_UINT32_MAX = 2**32 - 1
_UINT64_MAX = 2**64 - 1


def _check_time_usec(time_usec) -> int:
    if isinstance(time_usec, bool) or not isinstance(time_usec, (int, np.integer)):
        raise ValueError(f"time_usec {time_usec!r}: must be an integer number of microseconds")
    if not 0 < int(time_usec) <= _UINT64_MAX:
        raise ValueError(f"time_usec {time_usec}: must be > 0 (capture time, never 0)")
    return int(time_usec)


def _layout_fields(layout) -> dict:
    inc_f = float(layout.increment_deg)
    if not (math.isfinite(inc_f) and inc_f > 0.0):
        raise ValueError(f"increment_f {inc_f!r}: must be > 0 (PX4 ignores it otherwise)")
    offset = float(layout.angle_offset_deg)
    if not math.isfinite(offset):
        raise ValueError(f"angle_offset {offset!r}: must be finite")
    return {"increment": max(1, min(255, int(round(inc_f)))), "increment_f": inc_f,
            "angle_offset": offset, "frame": MAV_FRAME_BODY_FRD}


def obstacle_distance_kwargs(distances_cm, layout, cfg: ObstacleConfig, time_usec: int) -> dict:
    """kwargs for ``obstacle_distance_send`` from 72 distances (cm) in ``layout``.

    distances_cm: 72 integers, each in [min, max] ∪ {max + 1, 65535} of ``cfg``
        (what :func:`companion.geometry.obstacle_distances_cm` returns).
    layout: a :class:`companion.geometry.SectorLayout`.
    time_usec: capture time of the depth, microseconds, > 0.
    """
    d = np.asarray(distances_cm)
    if d.shape != (72,):
        raise ValueError(f"distances: expected 72 values, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.integer):
        raise ValueError(f"distances: expected integers (cm), got dtype {d.dtype}")
    lo, hi = cfg.min_distance_cm, cfg.max_distance_cm
    ok = ((d >= lo) & (d <= hi + 1)) | (d == UNKNOWN_CM)
    if not ok.all():
        j = int(np.flatnonzero(~ok)[0])
        raise ValueError(f"distances[{j}] = {int(d[j])}: must be in [{lo}, {hi}], {hi + 1} (free) "
                         f"or {UNKNOWN_CM} (unknown)")
    return {"time_usec": _check_time_usec(time_usec), "sensor_type": int(cfg.sensor_type),
            "distances": [int(v) for v in d], "min_distance": int(lo), "max_distance": int(hi),
            **_layout_fields(layout)}


def unknown_obstacle_kwargs(layout, cfg: ObstacleConfig, time_usec: int) -> dict:
    """kwargs for an OBSTACLE_DISTANCE that claims nothing: all 72 elements 65535.

    Sent when depth is stale: both autopilots then hold no data for those
    directions (PX4 with CP_GO_NO_DATA = 0 refuses to move into them), instead
    of keeping the last picture, which may be clear, for another 500 ms.
    ``time_usec`` is the time it is sent (there is no capture behind it), > 0.
    """
    return obstacle_distance_kwargs(np.full(72, UNKNOWN_CM, dtype=np.int64), layout, cfg, time_usec)


def distance_sensor_kwargs(sample: RangeSample, time_boot_ms: int) -> dict:
    """kwargs for ``distance_sensor_send`` from one rangefinder sample.

    time_boot_ms: our milliseconds since boot for this sample, > 0; the caller
        must give each sample a new value (ArduPilot's proximity library ignores
        a repeated one).
    A valid sample sends its range, quality 0 (unknown) or 2..100. An invalid
    one (no return, out of the sensor's limits, or quality 1) sends
    ``max_distance + 1`` with quality 1 — see the module doc.
    """
    if isinstance(time_boot_ms, bool) or not isinstance(time_boot_ms, (int, np.integer)):
        raise ValueError(f"time_boot_ms {time_boot_ms!r}: must be an integer")
    if not 0 < int(time_boot_ms) <= _UINT32_MAX:
        raise ValueError(f"time_boot_ms {time_boot_ms}: must be in 1..{_UINT32_MAX}")
    if not 0 <= sample.min_cm < sample.max_cm < UNKNOWN_CM:
        raise ValueError(f"min_cm/max_cm {sample.min_cm}/{sample.max_cm}: need 0 <= min < max < 65535")
    if not 1 <= sample.sensor_id <= 255:
        raise ValueError(f"sensor_id {sample.sensor_id}: must be 1..255 (0 is not a sensor id)")
    if not 0 <= sample.orientation <= 255:
        raise ValueError(f"orientation {sample.orientation}: not a MAV_SENSOR_ORIENTATION")
    if not 1 <= sample.covariance_cm2 <= 255:
        raise ValueError(f"covariance_cm2 {sample.covariance_cm2}: must be 1..255 (255 = unknown; "
                         "PX4 reads 0 as a perfect sensor)")
    quality = sample.signal_quality
    if not (quality in (0, 1) or 2 <= quality <= 100):
        raise ValueError(f"signal_quality {quality}: must be 0 (unknown), 1 (invalid) or 2..100")
    if sample.valid and quality != 1:
        current, quality_out = int(sample.range_cm), int(quality)
    else:
        current, quality_out = sample.max_cm + 1, 1
    return {"time_boot_ms": int(time_boot_ms), "min_distance": int(sample.min_cm),
            "max_distance": int(sample.max_cm), "current_distance": current,
            "type": MAV_DISTANCE_SENSOR_LASER, "id": int(sample.sensor_id),
            "orientation": int(sample.orientation), "covariance": int(sample.covariance_cm2),
            "horizontal_fov": 0.0, "vertical_fov": 0.0, "quaternion": [0.0, 0.0, 0.0, 0.0],
            "signal_quality": quality_out}


def system_status_for(depth_age_s: float | None, range_ok: bool, stale_after_s: float) -> int:
    """MAV_STATE for our HEARTBEAT from input freshness.

    depth_age_s: now minus the capture time of the newest depth frame; None
        before the first frame.
    range_ok: the rangefinder is fresh (or none is configured).
    STANDBY (3) before the first frame: nothing is claimed yet. CRITICAL (5)
    once running when depth is older than ``stale_after_s`` (or its age is not
    a sane number), or when the rangefinder is lost: a sensor is gone, as the
    contract's "CRITICAL or STANDBY on sensor loss" asks. ACTIVE (4) otherwise.
    """
    if depth_age_s is None:
        return MAV_STATE_STANDBY
    if not (math.isfinite(depth_age_s) and 0.0 <= depth_age_s <= stale_after_s):
        return MAV_STATE_CRITICAL
    return MAV_STATE_ACTIVE if range_ok else MAV_STATE_CRITICAL
