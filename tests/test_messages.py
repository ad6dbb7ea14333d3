"""Message builders encoded with real pymavlink, decoded back by a parser, every field checked."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion import geometry, messages
from companion.config import ObstacleConfig
from companion.frame import Intrinsics, Mount, RangeSample

CFG = ObstacleConfig()
INTR = Intrinsics(264.0, 264.0, 319.5, 179.5, 640, 360)


def roundtrip(name: str, kwargs: dict):
    """Encode with pymavlink as sysid 1 / compid 196, pack, parse the bytes with a fresh parser."""
    tx = mav2.MAVLink(file=None, srcSystem=1, srcComponent=196)
    raw = bytes(getattr(tx, f"{name}_encode")(**kwargs).pack(tx))
    rx = mav2.MAVLink(file=None)
    msgs = rx.parse_buffer(raw)
    assert msgs is not None and len(msgs) == 1
    return raw, msgs[0]


def test_constants_match_pymavlink():
    assert messages.MAV_FRAME_BODY_FRD == mav2.MAV_FRAME_BODY_FRD == 12
    assert messages.MAV_DISTANCE_SENSOR_LASER == mav2.MAV_DISTANCE_SENSOR_LASER == 0
    assert messages.MAV_STATE_STANDBY == mav2.MAV_STATE_STANDBY
    assert messages.MAV_STATE_ACTIVE == mav2.MAV_STATE_ACTIVE
    assert messages.MAV_STATE_CRITICAL == mav2.MAV_STATE_CRITICAL


def test_obstacle_distance_from_geometry_encodes_and_decodes_exactly():
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    depth = np.full((360, 640), 3.0, dtype=np.float32)
    depth[:, :100] = np.inf
    depth[:, 600:] = np.nan
    distances = geometry.obstacle_distances_cm(depth, INTR, Mount(), 0.0, 0.0, layout, CFG)
    kw = messages.obstacle_distance_kwargs(distances, layout, CFG, time_usec=123_456_789)
    assert set(kw) <= set(inspect.signature(mav2.MAVLink.obstacle_distance_send).parameters)
    raw, msg = roundtrip("obstacle_distance", kw)
    assert raw[0] == 0xFD, "MAVLink 2 framing"        # OBSTACLE_DISTANCE has no MAVLink 1 form
    assert msg.get_type() == "OBSTACLE_DISTANCE"
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 196)
    assert list(msg.distances) == [int(v) for v in distances]
    assert msg.time_usec == 123_456_789
    assert msg.sensor_type == CFG.sensor_type
    assert (msg.min_distance, msg.max_distance) == (30, 2000)
    assert msg.increment == 1                           # round(1.40) as the integer fallback
    assert msg.increment_f == pytest.approx(layout.increment_deg, rel=1e-6)
    assert msg.angle_offset == pytest.approx(layout.angle_offset_deg, rel=1e-6)
    assert msg.frame == 12
    assert distances[0] == 2001 and distances[71] == 65535 and 300 <= distances[36] <= 301


def test_px4_layout_message_fields():
    layout = geometry.make_layout("px4", [(INTR, Mount())])
    kw = messages.obstacle_distance_kwargs(np.full(72, 65535), layout, CFG, time_usec=1)
    _, msg = roundtrip("obstacle_distance", kw)
    assert (msg.increment, msg.increment_f, msg.angle_offset, msg.frame) == (5, 5.0, 0.0, 12)


@pytest.mark.parametrize("inc_f, inc", [(0.3, 1), (1.4, 1), (2.6, 3), (5.0, 5)])
def test_integer_increment_is_rounded_and_never_zero(inc_f, inc):
    layout = geometry.SectorLayout("fov", inc_f, -10.0)
    kw = messages.obstacle_distance_kwargs(np.full(72, 2001), layout, CFG, time_usec=5)
    assert kw["increment"] == inc and kw["increment_f"] == inc_f > 0


def test_unknown_message_claims_nothing():
    layout = geometry.make_layout("fov", [(INTR, Mount())])
    kw = messages.unknown_obstacle_kwargs(layout, CFG, time_usec=99)
    _, msg = roundtrip("obstacle_distance", kw)
    assert list(msg.distances) == [65535] * 72
    assert msg.frame == 12 and msg.increment_f > 0 and msg.time_usec == 99


@pytest.mark.parametrize("bad", [0, 29, 2002, 65534])
def test_values_outside_the_contract_are_refused(bad):
    layout = geometry.make_layout("px4", [(INTR, Mount())])
    d = np.full(72, 500)
    d[7] = bad
    with pytest.raises(ValueError, match=r"distances\[7\]"):
        messages.obstacle_distance_kwargs(d, layout, CFG, time_usec=1)


def test_bad_time_and_shapes_are_refused():
    layout = geometry.make_layout("px4", [(INTR, Mount())])
    with pytest.raises(ValueError, match="time_usec"):
        messages.obstacle_distance_kwargs(np.full(72, 500), layout, CFG, time_usec=0)
    with pytest.raises(ValueError, match="time_usec"):
        messages.obstacle_distance_kwargs(np.full(72, 500), layout, CFG, time_usec=1.5)
    with pytest.raises(ValueError, match="72"):
        messages.obstacle_distance_kwargs(np.full(71, 500), layout, CFG, time_usec=1)
    with pytest.raises(ValueError, match="integers"):
        messages.obstacle_distance_kwargs(np.full(72, 500.0), layout, CFG, time_usec=1)


def sample(**kw) -> RangeSample:
    base = dict(t_s=1.0, range_cm=123, min_cm=5, max_cm=4000, orientation=25, signal_quality=0,
                sensor_id=1, covariance_cm2=255)
    base.update(kw)
    return RangeSample(**base)


def test_distance_sensor_valid_sample_roundtrip():
    kw = messages.distance_sensor_kwargs(sample(signal_quality=87), time_boot_ms=4242)
    assert set(kw) <= set(inspect.signature(mav2.MAVLink.distance_sensor_send).parameters)
    raw, msg = roundtrip("distance_sensor", kw)
    assert raw[0] == 0xFD
    assert msg.get_type() == "DISTANCE_SENSOR"
    assert msg.time_boot_ms == 4242
    assert (msg.min_distance, msg.max_distance, msg.current_distance) == (5, 4000, 123)
    assert (msg.type, msg.id, msg.orientation, msg.covariance) == (0, 1, 25, 255)
    assert msg.signal_quality == 87
    assert list(msg.quaternion) == [0.0, 0.0, 0.0, 0.0]
    assert (msg.horizontal_fov, msg.vertical_fov) == (0.0, 0.0)


@pytest.mark.parametrize("bad", [dict(range_cm=None), dict(range_cm=4500), dict(range_cm=2),
                                 dict(signal_quality=1)])
def test_distance_sensor_invalid_sample_is_out_of_range_high_with_quality_one(bad):
    kw = messages.distance_sensor_kwargs(sample(**bad), time_boot_ms=10)
    _, msg = roundtrip("distance_sensor", kw)
    assert msg.current_distance == 4001 and msg.signal_quality == 1
    assert (msg.min_distance, msg.max_distance) == (5, 4000)


def test_distance_sensor_unknown_quality_stays_zero_and_covariance_passes_through():
    kw = messages.distance_sensor_kwargs(sample(covariance_cm2=9, sensor_id=7, orientation=0), 1)
    _, msg = roundtrip("distance_sensor", kw)
    assert (msg.signal_quality, msg.covariance, msg.id, msg.orientation) == (0, 9, 7, 0)


@pytest.mark.parametrize("bad, field", [(dict(sensor_id=0), "sensor_id"), (dict(covariance_cm2=0), "covariance"),
                                        (dict(signal_quality=101), "signal_quality"),
                                        (dict(min_cm=50, max_cm=40), "min_cm")])
def test_distance_sensor_refuses_bad_fields(bad, field):
    with pytest.raises(ValueError, match=field):
        messages.distance_sensor_kwargs(sample(**bad), time_boot_ms=1)


def test_distance_sensor_needs_a_positive_time_boot_ms():
    with pytest.raises(ValueError, match="time_boot_ms"):
        messages.distance_sensor_kwargs(sample(), time_boot_ms=0)
    with pytest.raises(ValueError, match="time_boot_ms"):
        messages.distance_sensor_kwargs(sample(), time_boot_ms=2**32)


def test_system_status_follows_input_freshness():
    s = messages.system_status_for
    assert s(None, True, 0.2) == mav2.MAV_STATE_STANDBY
    assert s(None, False, 0.2) == mav2.MAV_STATE_STANDBY
    assert s(0.05, True, 0.2) == mav2.MAV_STATE_ACTIVE
    assert s(0.2, True, 0.2) == mav2.MAV_STATE_ACTIVE
    assert s(0.21, True, 0.2) == mav2.MAV_STATE_CRITICAL
    assert s(0.05, False, 0.2) == mav2.MAV_STATE_CRITICAL
    assert s(float("nan"), True, 0.2) == mav2.MAV_STATE_CRITICAL
    assert s(-1.0, True, 0.2) == mav2.MAV_STATE_CRITICAL
