"""Vehicle kinematics and poses: where the cameras and the laser are, in the world (NED).

Rotations follow companion.frame: attitude is aerospace roll/pitch/yaw (Z-Y-X), so
``world_from_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` for body FRD in world NED; a sensor ``Mount``
is the same construction relative to the body. A camera's optical frame (x right, y down,
z forward) relates to a zero mount by ``BODY_FROM_OPTICAL`` (optical z = body forward).

The built-in model is a multirotor good enough for avoidance: horizontal velocity follows the
command with a first-order lag and an acceleration limit, altitude and yaw are held or commanded,
and roll and pitch are the tilt that produces the acceleration (pitch = -atan(a_fwd / g),
roll = atan(a_right / g)), so the camera sees the floor rise when the vehicle brakes.
The pose can instead come from any autopilot's LOCAL_POSITION_NED + ATTITUDE (:class:`TelemetryPose`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.frame import BODY_FROM_OPTICAL, Mount, body_from_mount, rot_zyx  # noqa: F401 (re-export)

G_MPS2 = 9.80665

@dataclass(frozen=True)
class VehicleState:
    """Kinematic state at ``t_s``: NED position and velocity (m, m/s), attitude (rad)."""

    t_s: float
    pos_ned: tuple[float, float, float]
    vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    @property
    def world_from_body(self) -> np.ndarray:
        return rot_zyx(self.roll_rad, self.pitch_rad, self.yaw_rad)

    def sensor_pose(self, mount: Mount, optical: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(world_from_sensor 3x3, position NED (3,)) of a sensor on ``mount``.

        ``optical``: return the camera optical frame (x right, y down, z forward) instead of the
        mount's FRD frame.
        """
        r_wb = self.world_from_body
        r = r_wb @ body_from_mount(mount)
        if optical:
            r = r @ BODY_FROM_OPTICAL
        pos = np.asarray(self.pos_ned, float) + r_wb @ np.array([mount.x_m, mount.y_m, mount.z_m])
        return r, pos

    def body_velocity(self) -> tuple[float, float]:
        """(forward, right) horizontal velocity in the yaw frame, m/s."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        vn, ve = self.vel_ned[0], self.vel_ned[1]
        return c * vn + s * ve, -s * vn + c * ve


@dataclass
class VehicleModel:
    """Built-in multirotor kinematics, stepped in simulated time (deterministic)."""

    state: VehicleState
    accel_max_mps2: float = 3.0        # horizontal acceleration limit
    tau_s: float = 0.25                # velocity response time constant
    climb_tau_s: float = 0.5

    def step(self, dt_s: float, vx_fwd_mps: float, vy_right_mps: float, alt_target_m: float | None = None,
             yaw_rate_rps: float = 0.0) -> VehicleState:
        """Advance ``dt_s`` toward the commanded horizontal velocity (yaw frame)."""
        s = self.state
        fwd, right = s.body_velocity()
        a_f = (vx_fwd_mps - fwd) / self.tau_s
        a_r = (vy_right_mps - right) / self.tau_s
        norm = math.hypot(a_f, a_r)
        if norm > self.accel_max_mps2:
            a_f, a_r = a_f * self.accel_max_mps2 / norm, a_r * self.accel_max_mps2 / norm
        frac = min(1.0, dt_s / self.tau_s)          # never step past the command
        fwd_new = fwd + (a_f * dt_s if abs(a_f * dt_s) < abs(vx_fwd_mps - fwd) * frac + 1e-12
                         else (vx_fwd_mps - fwd) * frac)
        right_new = right + (a_r * dt_s if abs(a_r * dt_s) < abs(vy_right_mps - right) * frac + 1e-12
                             else (vy_right_mps - right) * frac)
        yaw = s.yaw_rad + yaw_rate_rps * dt_s
        c, sn = math.cos(yaw), math.sin(yaw)
        vn, ve = c * fwd_new - sn * right_new, sn * fwd_new + c * right_new
        vd = 0.0
        if alt_target_m is not None:
            vd = ((-alt_target_m) - s.pos_ned[2]) / self.climb_tau_s
        pos = (s.pos_ned[0] + 0.5 * (s.vel_ned[0] + vn) * dt_s, s.pos_ned[1] + 0.5 * (s.vel_ned[1] + ve) * dt_s,
               s.pos_ned[2] + vd * dt_s)
        a_f_real, a_r_real = (fwd_new - fwd) / dt_s, (right_new - right) / dt_s
        self.state = VehicleState(s.t_s + dt_s, pos, (vn, ve, vd), math.atan2(a_r_real, G_MPS2),
                                  -math.atan2(a_f_real, G_MPS2), yaw)
        return self.state


class TelemetryPose:
    """The pose of an external autopilot, from its LOCAL_POSITION_NED and ATTITUDE messages.

    ``handle(msg, t_s)`` accepts pymavlink messages (or anything with the same fields); ``state``
    is None until both have arrived. Times are the companion's clock at receipt.
    """

    def __init__(self) -> None:
        self._pos: tuple | None = None
        self._vel: tuple = (0.0, 0.0, 0.0)
        self._att: tuple | None = None
        self._t_s = 0.0

    def handle(self, msg, t_s: float) -> None:
        kind = msg.get_type() if hasattr(msg, "get_type") else getattr(msg, "type", "")
        if kind == "LOCAL_POSITION_NED":
            self._pos = (float(msg.x), float(msg.y), float(msg.z))
            self._vel = (float(msg.vx), float(msg.vy), float(msg.vz))
            self._t_s = t_s
        elif kind == "ATTITUDE":
            self._att = (float(msg.roll), float(msg.pitch), float(msg.yaw))
            self._t_s = t_s

    @property
    def state(self) -> VehicleState | None:
        if self._pos is None or self._att is None:
            return None
        return VehicleState(self._t_s, self._pos, self._vel, *self._att)
