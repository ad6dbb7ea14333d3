"""Training and evaluation samples for the enhancers, rendered by the simulator: views of its scenes
(sitl/scenes/*.toml) and Middlebury scenes darkened by its sensor model (``lowlight_sample``).

A ZED 2-like camera at 640x360 (fx = 251 px, 0.12 m baseline) is placed at a pose, the left and right
views are ray cast (exact depth and albedo), exposed by the low-light sensor model at ``lux`` with
one shared auto exposure, and matched with SGBM: the input is what the daemon would see, the truth
is the exact ray-cast depth. Poses are drawn per scene from a seed, inside the scene's free space.
"""

from __future__ import annotations

import math

import numpy as np

from companion.enhance.data import Sample, Scene
from companion.frame import DepthFrame, Intrinsics
from companion.stereo import MatcherParams, match_depth, zed_params

from .lowlight import LowLightCamera, degrade_pair
from .raycast import render
from .simple_world import ZED_640x360


# x, y ranges (m, NED), yaw range (deg), camera height range (m) where each scene has free space.
POSES = {"room": ((-0.5, 2.0), (-2.0, 2.0), (-45, 45), (0.8, 1.6)),
         "corridor": ((-1.5, 10.0), (-0.5, 0.5), (-20, 20), (0.8, 1.6)),
         "yard": ((-2.0, 4.0), (-2.0, 2.0), (-40, 40), (0.8, 2.0)),
         "park": ((-3.0, 5.0), (-3.0, 3.0), (-50, 50), (0.8, 3.0)),
         "street": ((-3.0, 5.0), (-2.5, 2.5), (-50, 50), (0.8, 3.0))}


LEVEL_CAMERA_DOWN = (0.0, 1.0, 0.0)     # gravity in a level camera's optical frame (y down)


def world_from_cam(yaw_rad: float) -> np.ndarray:
    """Rotation camera optical (x right, y down, z forward) -> NED world, level camera at ``yaw``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    fwd = np.array([c, s, 0.0])
    right = np.array([-s, c, 0.0])
    down = np.array([0.0, 0.0, 1.0])
    return np.stack([right, down, fwd], axis=1).astype(np.float32)


def render_pair(scene, x_m: float, y_m: float, yaw_rad: float, height_m: float,
                intr: Intrinsics = ZED_640x360):
    """(true depth_m, left albedo, right albedo): float32 HxW each; depth +inf where nothing is hit."""
    rot = world_from_cam(yaw_rad)
    pos = np.array([x_m, y_m, -height_m], np.float32)
    depth, left, _ = render(scene, intr, rot, pos)
    right_pos = pos + rot[:, 0] * np.float32(intr.baseline_m)
    _, right, _ = render(scene, intr, rot, right_pos)
    return depth, left, right


def exposed_sample(depth_true: np.ndarray, left_albedo: np.ndarray, right_albedo: np.ndarray, lux: float,
                   rng: np.random.Generator, intr: Intrinsics, name: str, t_s: float = 0.0,
                   seq: int = 0, max_depth_m: float = 20.0) -> Sample:
    """Expose a rendered pair at ``lux`` and match it: input in ZED conventions, truth NaN beyond range."""
    left, right, _ = LowLightCamera().expose_pair(left_albedo, right_albedo, lux, rng)
    depth = match_depth(left, right, intr.fx, intr.baseline_m)
    gt = depth_true.astype(np.float32, copy=True)
    gt[~np.isfinite(gt) | (gt > max_depth_m) | (gt <= 0)] = np.nan
    # The simulated camera is level (world_from_cam), as the daemon knows from the autopilot's attitude.
    frame = DepthFrame(t_s=t_s, depth_m=depth, intrinsics=intr, source=f"sim:{name}", seq=seq,
                       left_grey=left, right_grey=right, down=LEVEL_CAMERA_DOWN)
    return Sample(frame, gt, name)


def sim_samples(scene_name: str, count: int, lux_range: tuple[float, float], seed: int,
                intr: Intrinsics = ZED_640x360) -> list[Sample]:
    """``count`` samples of one built-in scene at random poses, lux log-uniform in ``lux_range``."""
    from .scene import get_scene      # looked up per call (tests render a darker scene through it)
    scene = get_scene(scene_name)
    (x0, x1), (y0, y1), (a0, a1), (h0, h1) = POSES[scene_name]
    # Views and sensor noise from separate streams: the Poisson draws take a number of values that
    # depends on the image, so with one stream a change of the renderer moved every later pose.
    views = np.random.default_rng(seed)
    noise = np.random.default_rng([seed, 1])
    out = []
    for i in range(count):
        x, y = views.uniform(x0, x1), views.uniform(y0, y1)
        yaw, h = math.radians(views.uniform(a0, a1)), views.uniform(h0, h1)
        lux = float(math.exp(views.uniform(math.log(lux_range[0]), math.log(lux_range[1]))))
        depth, la, ra = render_pair(scene, x, y, yaw, h, intr)
        out.append(exposed_sample(depth, la, ra, lux, noise, intr, f"{scene_name}-{seed}-{i}", seq=i))
    return out


def stereo_params_for(scene: Scene) -> MatcherParams:
    """The ZED SDK model's matcher over a Middlebury scene's own disparity range."""
    return zed_params(num_disparities=scene.num_disparities, min_disparity=scene.min_disparity,
                      min_depth_m=0.05, max_depth_m=1000.0)


def lowlight_sample(scene: Scene, lux: float, rng: np.random.Generator, t_s: float = 0.0,
                    seq: int = 0) -> Sample:
    """Darken the scene with the simulator's sensor model at ``lux`` and match it with SGBM.

    The frame's depth keeps the stereo conventions: NaN unmatched; the +-inf of the matcher (outside
    the scene's search range) are also made NaN because the range is the scene's, not the camera's.
    """
    if lux > 0 and math.isinf(lux):
        left, right = scene.left_u8, scene.right_u8
    else:
        left, right = degrade_pair(scene.left_u8, scene.right_u8, lux, rng)
    depth = match_depth(left, right, scene.intrinsics.fx, scene.intrinsics.baseline_m, stereo_params_for(scene))
    depth[~np.isfinite(depth)] = np.nan
    frame = DepthFrame(t_s=t_s, depth_m=depth, intrinsics=scene.intrinsics, source=f"middlebury:{scene.name}",
                       seq=seq, left_grey=left, right_grey=right)
    return Sample(frame, scene.gt_depth_m, scene.name)
