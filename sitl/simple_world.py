"""A small analytic moving scene: the spine's built-in simulated source.

A level camera 1 m above a floor looks down a room whose far wall moves
between 1.5 m and 9.5 m while a pillar drifts across the view, so there are
always obstacles between 1 and 10 m. Depth is exact ray-plane / ray-cylinder
geometry plus stereo-like noise (sigma grows with Z^2) and holes; the
downward laser reads the floor. Deterministic for a seed and a time.

The full simulated world (textured scenes, low-light sensor, SGBM) lives in
the other sitl modules; this one is cheap enough to run at camera rate.
"""

from __future__ import annotations

import math
import time

import numpy as np

from companion.frame import DepthFrame, Intrinsics, Mount, RangeSample
from companion.sources.pacing import Pacer

# The VGA mode's 264 px scaled to 640 wide (square pixels, fx 251 px): this world's camera and the views
# companion train / eval render (sitl/training_views.py). camera.py's 640x360 is HD720 halved (264 px).
ZED_640x360 = Intrinsics(fx=264.0 * 640 / 672, fy=264.0 * 640 / 672, cx=319.5, cy=179.5,
                         width=640, height=360, baseline_m=0.12)


class SimpleWorld:
    """The scene as pure functions of time."""

    def __init__(self, intrinsics: Intrinsics = ZED_640x360, height_m: float = 1.0, seed: int = 0):
        self.intrinsics = intrinsics
        self.height_m = height_m
        self.seed = seed
        k = intrinsics
        self._a = (np.arange(k.width, dtype=np.float32) - k.cx) / k.fx   # ray = (a, b, 1), camera frame
        b = (np.arange(k.height, dtype=np.float32) - k.cy) / k.fy
        with np.errstate(divide="ignore"):
            floor = np.where(b > 0, height_m / b, np.inf).astype(np.float32)
        self._floor = np.broadcast_to(floor[:, None], (k.height, k.width))
        # A small bank of noise and hole fields, picked per frame: deterministic and cheap.
        rng = np.random.default_rng(seed)
        self._noise = rng.standard_normal((4, k.height, k.width), dtype=np.float32)
        self._holes = rng.random((4, k.height, k.width), dtype=np.float32) < 0.05

    def wall_m(self, t_s: float) -> float:
        return 5.5 - 4.0 * math.cos(0.25 * t_s)

    def pillar(self, t_s: float) -> tuple[float, float, float]:
        """(forward_m, right_m, radius_m) of the pillar."""
        return 3.0 + 0.5 * math.sin(0.1 * t_s), 1.6 * math.sin(0.3 * t_s), 0.25

    def true_depth_m(self, t_s: float) -> np.ndarray:
        a = self._a
        # A vertical cylinder only depends on the ray's horizontal part (1, a): one value per
        # column, (t - px)^2 + (t a - py)^2 = r^2 with t = Z for this ray form.
        px, py, r = self.pillar(t_s)
        qa = 1.0 + a * a
        qb = -2.0 * (px + a * py)
        disc = qb * qb - 4.0 * qa * (px * px + py * py - r * r)
        t_hit = np.where(disc >= 0, (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa), np.inf)
        column = np.minimum(np.where(t_hit > 0, t_hit, np.inf), self.wall_m(t_s)).astype(np.float32)
        return np.minimum(self._floor, column[None, :])

    def camera_depth_m(self, t_s: float, seq: int) -> np.ndarray:
        """True depth degraded like a stereo camera: noise ~ Z^2, holes, ZED range limits."""
        z = self.true_depth_m(t_s)
        k = self.intrinsics
        sigma_d_px = 0.3
        i, shift = seq % 4, (seq * 7919) % k.width
        noise = np.roll(self._noise[i], shift, axis=1)
        noisy = z + noise * (z * z * np.float32(sigma_d_px / (k.fx * k.baseline_m)))
        noisy[np.roll(self._holes[(i + 1) % 4], shift, axis=1)] = np.nan
        noisy[noisy > 20.0] = np.inf
        noisy[noisy < 0.3] = -np.inf
        return noisy

    def range_cm(self, t_s: float, seq: int) -> int:
        rng = np.random.default_rng((self.seed, 1_000_000 + seq))
        return int(round(self.height_m * 100 + rng.normal(0.0, 2.5)))


class SimpleDepthSource:
    """Source protocol over :class:`SimpleWorld`, paced by a clock at ``fps``."""

    name = "sim-simple"

    def __init__(self, world: SimpleWorld, fps: float = 30.0, clock=time.monotonic,
                 mount: Mount = Mount(x_m=0.1), sleep=time.sleep):
        self.world, self.clock, self.mount = world, clock, mount
        self._pace = Pacer(fps, clock, sleep)
        self._seq = 0
        self._t0_s = None

    def open(self) -> None:
        self._t0_s = self.clock()
        self._pace.reset()

    def read(self, timeout_s: float) -> DepthFrame | None:
        if not self._pace.wait(timeout_s):
            return None
        t_s = self.clock()
        self._pace.mark(t_s)
        self._seq += 1
        depth = self.world.camera_depth_m(t_s - self._t0_s, self._seq)
        return DepthFrame(t_s=t_s, depth_m=depth, intrinsics=self.world.intrinsics, mount=self.mount,
                          source=self.name, seq=self._seq)

    def close(self) -> None:
        pass


class SimpleRangeSource:
    """Downward LIDAR-Lite over :class:`SimpleWorld` at ``rate_hz``."""

    name = "sim-simple-laser"

    def __init__(self, world: SimpleWorld, rate_hz: float = 50.0, clock=time.monotonic,
                 min_cm: int = 5, max_cm: int = 4000, sensor_id: int = 1, sleep=time.sleep):
        self.world, self.clock = world, clock
        self.min_cm, self.max_cm, self.sensor_id = min_cm, max_cm, sensor_id
        self._pace = Pacer(rate_hz, clock, sleep)
        self._seq = 0

    def open(self) -> None:
        self._pace.reset()

    def read(self, timeout_s: float) -> RangeSample | None:
        if not self._pace.wait(timeout_s):
            return None
        t_s = self.clock()
        self._pace.mark(t_s)
        self._seq += 1
        return RangeSample(t_s=t_s, range_cm=self.world.range_cm(t_s, self._seq), min_cm=self.min_cm,
                           max_cm=self.max_cm, orientation=25, signal_quality=0,
                           sensor_id=self.sensor_id, source=self.name)

    def close(self) -> None:
        pass
