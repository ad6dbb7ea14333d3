"""A ZED 2-like stereo camera in a simulated scene.

Each capture ray-casts the left and right rectified views (exact geometry), exposes both through the
low-light sensor model (shared auto exposure, independent noise) and runs real SGBM on the degraded
pair (companion.stereo, as zed_params configures it for the ZED SDK): the depth's holes, edge
fattening and noise come from the matching, never from noise added to the true depth. ``truth_m``
carries the exact depth of the left view. ``sensor`` describes the native 2 um pixel; a smaller
output mode combines (2208 / width)^2 native pixels per output pixel.

Intrinsics (see docs/sensors.md, rough focal lengths): HD720 1280x720 fx = fy = 528 px; VGA 672x376
fx = fy = 264 px; the default 640x360 is HD720 scaled by one half (fx = 264 px). Baseline 120 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.errors import ConfigError
from companion.frame import DepthFrame, Intrinsics, Mount
from companion.stereo import MatcherParams, match_depth, zed_params

from .lowlight import Exposure, LowLightCamera, SensorParams
from .raycast import render
from .scene import Scene
from .vehicle import VehicleState

BASELINE_M = 0.12
NATIVE_WIDTH_PX = 2208           # HD2K: one output pixel = one 2 um sensor pixel
HD720 = Intrinsics(528.0, 528.0, 639.5, 359.5, 1280, 720, BASELINE_M)
VGA = Intrinsics(264.0, 264.0, 335.5, 187.5, 672, 376, BASELINE_M)
RES_640x360 = HD720.scaled(640, 360)
RESOLUTIONS = {"640x360": RES_640x360, "vga": VGA, "hd720": HD720}


def intrinsics_for(resolution: str) -> Intrinsics:
    """Intrinsics for a resolution name (640x360, vga, hd720) or 'WxH' (HD720 scaled to it)."""
    key = resolution.lower()
    if key in RESOLUTIONS:
        return RESOLUTIONS[key]
    try:
        w, h = (int(x) for x in key.split("x"))
    except ValueError as exc:
        raise ConfigError(f"camera resolution {resolution!r}: use 640x360, vga, hd720 or WxH") from exc
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise ConfigError(f"camera resolution {resolution!r}: width and height must be 16..4096")
    return HD720.scaled(w, h)


@dataclass(frozen=True)
class SimDepthFrame(DepthFrame):
    """A DepthFrame that also carries the simulator's exact depth (float32 HxW, +inf = nothing hit)."""

    truth_m: np.ndarray | None = None
    exposure: Exposure | None = None
    lux: float = 0.0


def default_stereo(intr: Intrinsics) -> MatcherParams:
    """The ZED SDK model's matcher settings for these intrinsics (companion.stereo.zed_params)."""
    return zed_params(intr.width, intr.height)


class StereoCamera:
    """Left/right pinhole pair on the vehicle. ``capture`` gives one ZED-like DepthFrame."""

    def __init__(self, scene: Scene, resolution: str | Intrinsics = "640x360", mount: Mount | None = None,
                 sensor: SensorParams | None = None, stereo: MatcherParams | None = None,
                 name: str = "sim-zed", depth_fn=None) -> None:
        self.scene = scene
        self.intrinsics = resolution if isinstance(resolution, Intrinsics) else intrinsics_for(resolution)
        self.mount = mount or Mount()
        # Output pixels combine native pixels (ZED 2 native width 2208 px at HD2K): more light each.
        base = sensor or SensorParams()
        self.sensor = LowLightCamera(base.binned(max(1.0, NATIVE_WIDTH_PX / self.intrinsics.width)))
        self.stereo = stereo or default_stereo(self.intrinsics)
        self.name = name
        # depth_fn(left_u8, right_u8, intrinsics) -> depth_m replaces the SDK model (see sim_depth_fn)
        self.depth_fn = depth_fn

    def poses(self, state: VehicleState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(world_from_optical, left position, right position); right = left + baseline along optical x."""
        r, p_left = state.sensor_pose(self.mount, optical=True)
        return r, p_left, p_left + r[:, 0] * self.intrinsics.baseline_m

    def render(self, state: VehicleState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact left depth (HxW, m), left and right albedo (HxW in [0, 1]), left surface ids."""
        r, p_l, p_r = self.poses(state)
        truth, albedo_l, ids = render(self.scene, self.intrinsics, r, p_l)
        _, albedo_r, _ = render(self.scene, self.intrinsics, r, p_r)
        return truth, albedo_l, albedo_r, ids

    def expose(self, albedo_l: np.ndarray, albedo_r: np.ndarray, lux: float, rng: np.random.Generator,
               blur_px: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray, Exposure]:
        return self.sensor.expose_pair(albedo_l, albedo_r, lux, rng, blur_px)

    def depth_from_pair(self, left_u8: np.ndarray, right_u8: np.ndarray) -> np.ndarray:
        k = self.intrinsics
        if self.depth_fn is not None:
            return self.depth_fn(left_u8, right_u8, k)
        return match_depth(left_u8, right_u8, k.fx, k.baseline_m, self.stereo)

    def capture(self, state: VehicleState, t_s: float, lux: float, rng: np.random.Generator,
                seq: int = 0, blur_px: tuple[float, float] | None = None) -> SimDepthFrame:
        """One frame at the vehicle ``state``: SGBM depth of the degraded pair in ZED conventions."""
        truth, albedo_l, albedo_r, _ = self.render(state)
        left, right, exposure = self.expose(albedo_l, albedo_r, lux, rng, blur_px)
        depth = self.depth_from_pair(left, right)
        return SimDepthFrame(t_s, depth, self.intrinsics, self.mount, self.name, seq, left, right, None,
                             truth_m=truth, exposure=exposure, lux=float(lux))


def sim_depth_fn(camera_cfg):
    """The depth_fn that ``camera_cfg.sim_matcher`` names: None for 'zed' (the SDK model); for 'uvc' the
    companion's uvc matcher with ``camera_cfg``'s settings (texture test, sub-pixel refinement, SGBM
    parameters), as UvcSource runs it on a real side-by-side camera."""
    if camera_cfg.sim_matcher != "uvc":
        return None
    from companion.sources.uvc import matcher_params
    from companion.stereo import StereoMatcher
    matcher = StereoMatcher(matcher_params(camera_cfg))
    return lambda left_u8, right_u8, k: matcher.depth(left_u8, right_u8, k.fx, k.baseline_m)


def true_zed_depth(truth_m: np.ndarray, min_depth_m: float = 0.3, max_depth_m: float = 20.0) -> np.ndarray:
    """Exact depth with the ZED's range conventions applied (-inf too close, +inf too far)."""
    out = truth_m.astype(np.float32).copy()
    out[out < min_depth_m] = -np.inf
    out[out > max_depth_m] = np.inf
    return out


__all__ = ["BASELINE_M", "HD720", "VGA", "RES_640x360", "RESOLUTIONS", "intrinsics_for", "SimDepthFrame",
           "StereoCamera", "default_stereo", "true_zed_depth", "sim_depth_fn"]
