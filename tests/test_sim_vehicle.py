"""Vehicle kinematics and poses: frame conventions, tilt from acceleration, external telemetry."""

import math

import numpy as np
import pytest

from companion.frame import Mount
from companion.link import new_mav
from sitl.vehicle import BODY_FROM_OPTICAL, TelemetryPose, VehicleModel, VehicleState, rot_zyx


def test_rotation_conventions_match_companion_frame():
    # Yaw +90: body forward points east (NED y); pitch +: nose up (forward gets -z); roll +: right down.
    assert rot_zyx(0, 0, math.pi / 2) @ [1, 0, 0] == pytest.approx([0, 1, 0], abs=1e-12)
    assert (rot_zyx(0, 0.3, 0) @ [1, 0, 0])[2] < 0
    assert (rot_zyx(0.3, 0, 0) @ [0, 1, 0])[2] > 0
    # Optical z is body forward, optical x body right, optical y body down.
    assert BODY_FROM_OPTICAL @ [0, 0, 1] == pytest.approx([1, 0, 0])
    assert BODY_FROM_OPTICAL @ [1, 0, 0] == pytest.approx([0, 1, 0])


def test_sensor_pose_applies_mount_then_attitude():
    state = VehicleState(0.0, (1.0, 2.0, -3.0), yaw_rad=math.pi / 2)
    r, p = state.sensor_pose(Mount(yaw_deg=90.0, x_m=0.5), optical=True)
    # Vehicle faces east, camera yawed right again: it looks south (-x); it sits 0.5 m east.
    assert r @ [0, 0, 1] == pytest.approx([-1, 0, 0], abs=1e-9)
    assert p == pytest.approx([1.0, 2.5, -3.0])


def test_braking_pitches_nose_up_and_speed_follows_command():
    m = VehicleModel(VehicleState(0.0, (0.0, 0.0, -1.0)))
    for _ in range(100):
        s = m.step(0.02, 2.0, 0.0, 1.0)
    assert s.body_velocity()[0] == pytest.approx(2.0, abs=0.05)
    assert s.pos_ned[2] == pytest.approx(-1.0, abs=0.01)
    s = m.step(0.02, 0.0, 0.0, 1.0)                   # hard brake: acceleration limited, nose up
    decel = (2.0 - s.body_velocity()[0]) / 0.02
    assert decel == pytest.approx(m.accel_max_mps2, rel=0.02)
    assert s.pitch_rad == pytest.approx(math.atan2(m.accel_max_mps2, 9.80665), rel=0.02)
    s = m.step(0.02, s.body_velocity()[0], 1.0, 1.0)   # accelerate right: right side down
    assert s.roll_rad > 0


def test_pose_from_real_mavlink_telemetry():
    tx, rx = new_mav(1, 1), new_mav(255, 190)
    raw = tx.local_position_ned_encode(1000, 4.0, -2.0, -1.5, 1.0, 0.0, 0.0).pack(tx)
    raw += tx.attitude_encode(1000, 0.05, -0.1, 1.2, 0, 0, 0).pack(tx)
    pose = TelemetryPose()
    assert pose.state is None
    for msg in rx.parse_buffer(raw):
        pose.handle(msg, 7.5)
    s = pose.state
    assert s.pos_ned == pytest.approx((4.0, -2.0, -1.5)) and s.yaw_rad == pytest.approx(1.2, rel=1e-6)
    assert s.roll_rad == pytest.approx(0.05, rel=1e-6) and s.t_s == 7.5
    assert np.allclose(s.world_from_body, rot_zyx(0.05, -0.1, 1.2), atol=1e-6)
