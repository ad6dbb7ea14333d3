"""The one place where depth and range sources are chosen.

A depth source has ``open()``, ``read(timeout_s) -> DepthFrame | None``
(None: nothing within the timeout) and ``close()``; a range source the same,
returning ``RangeSample``. Every source raises ``SourceError`` (or
``SourceUnavailable`` when its library or device is absent) with a message
that names the device or file. Simulated sources come from ``sitl``; they are
picked here by name like any other, never by ``if sim:`` deeper down.
"""

from __future__ import annotations

import time
from typing import Protocol

from ..config import Config
from ..errors import ConfigError
from ..frame import DepthFrame, RangeSample


class DepthSource(Protocol):
    name: str

    def open(self) -> None: ...
    def read(self, timeout_s: float) -> DepthFrame | None: ...
    def close(self) -> None: ...


class RangeSource(Protocol):
    name: str

    def open(self) -> None: ...
    def read(self, timeout_s: float) -> RangeSample | None: ...
    def close(self) -> None: ...


def camera_mount(cfg: Config):
    from ..frame import Mount
    c = cfg.camera
    return Mount(c.mount_yaw_deg, c.mount_pitch_deg, c.mount_roll_deg, c.mount_x_m, c.mount_y_m, c.mount_z_m)


def make_world(cfg: Config):
    """The simulated world that 'sim' sources share (None when no source is simulated)."""
    if "sim" not in (cfg.camera.source, cfg.rangefinder.source):
        return None
    if cfg.camera.sim_scene == "simple":
        if cfg.camera.sim_pose == "telemetry":
            raise ConfigError("config key 'camera.sim_pose' = 'telemetry': needs a rendered world "
                              "(camera.sim_scene = room, corridor, yard or screen), not 'simple'")
        from sitl.simple_world import SimpleWorld
        return SimpleWorld()
    from sitl.camera import sim_depth_fn
    from sitl.sources import SimWorld
    from sitl.vehicle import TelemetryPose
    r = cfg.rangefinder
    from ..frame import Mount
    return SimWorld(cfg.camera.sim_scene, lux=cfg.camera.sim_light_lux, resolution=cfg.camera.resolution,
                    camera_mount=camera_mount(cfg), lidar_mount=Mount(x_m=r.mount_x_m, y_m=r.mount_y_m,
                                                                     z_m=r.mount_z_m),
                    lidar_orientation=r.orientation,
                    pose=TelemetryPose() if cfg.camera.sim_pose == "telemetry" else None,
                    depth_fn=sim_depth_fn(cfg.camera))


def follow_autopilot(world, link, rate_hz: float = 30.0) -> None:
    """Let a simulated world's vehicle be wherever the autopilot says it is (camera.sim_pose = telemetry)."""
    pose = getattr(world, "pose", None)
    if pose is None:
        return
    link.on_message("LOCAL_POSITION_NED", pose.handle)
    link.on_message("ATTITUDE", pose.handle)
    link.request_interval("LOCAL_POSITION_NED", rate_hz)


def open_depth_source(cfg: Config, clock=time.monotonic, world=None) -> DepthSource:
    """The depth source named by ``camera.source``; ``world`` (see make_world) feeds 'sim'."""
    name = cfg.camera.source
    if name == "sim":
        world = world or make_world(cfg)
        from sitl.simple_world import SimpleDepthSource, SimpleWorld
        if isinstance(world, SimpleWorld):
            return SimpleDepthSource(world, fps=cfg.camera.fps, clock=clock, mount=camera_mount(cfg))
        from sitl.sources import SimDepthSource
        return SimDepthSource(world, fps=cfg.camera.fps, clock=clock)
    if name == "zed":
        from .zed import ZedSource
        return ZedSource(cfg.camera, clock)
    if name == "uvc":
        from .uvc import UvcSource
        return UvcSource(cfg.camera, clock)
    if name == "files":
        from .files import FilesSource
        return FilesSource(cfg.camera, clock)
    raise ConfigError(f"config key 'camera.source' = {name!r}: no such source")


def open_range_source(cfg: Config, clock=time.monotonic, link=None, world=None) -> RangeSource | None:
    """The rangefinder named by ``rangefinder.source`` (None for 'none')."""
    r = cfg.rangefinder
    if r.source == "none":
        return None
    if r.source == "sim":
        world = world or make_world(cfg)
        from sitl.simple_world import SimpleRangeSource, SimpleWorld
        if isinstance(world, SimpleWorld):
            return SimpleRangeSource(world, rate_hz=r.rate_hz, clock=clock, min_cm=r.min_cm,
                                     max_cm=r.max_cm, sensor_id=r.sensor_id)
        from sitl.sources import SimRangeSource
        return SimRangeSource(world, rate_hz=r.rate_hz, clock=clock, min_cm=r.min_cm, max_cm=r.max_cm,
                              sensor_id=r.sensor_id)
    if r.source == "lidarlite":
        from .lidarlite import LidarLiteSource
        return LidarLiteSource(r, clock)
    if r.source == "mavlink":
        from .mavlink_range import MavlinkRangeSource
        return MavlinkRangeSource(link, r)
    raise ConfigError(f"config key 'rangefinder.source' = {r.source!r}: no such source")
