"""The ground for ``consensus`` (step 3): the holes a low-light matcher leaves in grass, a path or a
floor, filled from the ground plane the frame's own measurements show, and the far mismatches it
reads through that ground brought back to it.

In inverse depth a plane is affine in the pixel: ``q = a u + b v + k`` (q = 1/Z). The ground, with
unit down-normal ``n`` in the camera frame and the camera ``h`` metres above it, is
``q = n . ((u - cx) / fx, (v - cy) / fy, 1) / h``. Which way is down comes from the vehicle's
attitude and the camera's mount (``DepthFrame.down``, set by the pipeline); without it there is no
ground step. The fit (``fit_ground``) takes the height of the level plane that most measurements
below the horizon lie on, then lets it tilt to them by up to ``MAX_TILT_DEG`` (slopes, attitude and
mount errors), and refuses it when many more measurements lie beyond it than on it. Every pixel then
has the depth the ground would have there, and where ground measurements (within ``SUPPORT_PX``
of disparity of the plane) lie on all four sides of a pixel within ``WINDOW_PX`` // 2 px (the plane
interpolates between ground seen around it, never extrapolates) and the ground there is nearer than
``HORIZON_M`` (``ground_step``):

- a hole, or a measurement of the ground itself (within ``SUPPORT_PX`` of it: the plane is less noisy
  than any one measurement), takes it where the plane is nearer than ``MAX_FILL_M``, no measurement
  within ``WINDOW_PX`` // 2 px is nearer than the ground by more than ``OBSTACLE_REL`` and
  ``OBSTACLE_PX`` or lies where the ground is beyond ``HORIZON_M`` (a wall, a post, a parked car: what
  stands on the ground hides it), and none is too close (-inf);
- a depth beyond it by more than ``BEYOND_REL`` and ``BEYOND_PX`` takes it: nothing is seen through
  the ground, and whatever the ray really meets lies at or before it.

Chosen on validation draws (docs/models.md, "The ground under the holes", "The ground's bound" and
"The ground in pixels of disparity", "The ground seen takes the plane's depth").
Pure: the fit's samples come from a generator seeded the same every call, so one input always gives
one output (replay is exact).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.frame import Intrinsics

FIT_SAMPLES = 3000          # measurements the fit reads (drawn at random among those below the horizon)
HYPOTHESES = 200            # heights drawn from them
SCORE_SAMPLES = 600         # ... each scored on this many of the samples
INLIER_REL = 0.03           # a measurement within this of the plane (inverse depth) is ground ...
INLIER_PX = 1.0             # ... and within this much disparity of it: near, where disparities are
                            # large, a few per cent is many pixels, more than a plane is believed
MIN_INLIER_SHARE = 0.08     # ... and the plane must hold this share of the samples (and >= 100)
SUPPORT_PX = 1.0            # a measurement within this much disparity of the plane is ground seen around a
                            # pixel (ground_step): the matcher's error is in pixels, and at range the fit's
                            # 3 % is a fraction of one (the simulated ZED at 6 m: 0.15 px)
MAX_BEYOND = 2.5            # more measurements beyond the plane than this x those on it: not the ground
BEYOND_REL = 0.05           # beyond the ground: farther than it by more than this (as OBSTACLE_REL) ...
BEYOND_PX = 0.5             # ... and this much disparity (the matcher's sub-pixel noise, as consensus's fills)
MIN_SAMPLES = 200           # fewer measurements below the horizon: no fit
BELOW_HORIZON = 0.05        # a ray counts as below the horizon when down . ray exceeds this (~3 deg)
HEIGHT_M = (0.3, 15.0)      # the camera's height above the ground the plane implies
MAX_TILT_DEG = 12.0         # the plane's normal within this of down (as fusion's MAX_GROUND_TILT_DEG)
HORIZON_M = 20.0            # the ground farther than this is as good as the horizon: what is measured
                            # there stands above it (the matcher's far limit at 3 lux)
MAX_FILL_M = 20.0           # fills only where the ground is nearer than this
OBSTACLE_REL = 0.05         # a measurement nearer than the ground there by more than this ...
OBSTACLE_PX = 1.0           # ... and this much disparity stands on it (within SUPPORT_PX it is ground seen)
WINDOW_PX = 41
CONFIDENCE = 0.6            # of a ground fill (a measurement is 1, a consensus fill 0.5-1)


@dataclass(frozen=True)
class GroundPlane:
    """Inverse depth of the ground, ``q = a u + b v + k`` in 1/m for pixel column u and row v."""

    a: float
    b: float
    k: float
    inliers: int            # samples within INLIER_REL / INLIER_PX of it

    def inverse_depth(self, shape: tuple[int, int], first_row: int = 0) -> np.ndarray:
        """float32, rows ``first_row`` .. h - 1 of an image of ``shape``."""
        h, w = shape
        u = np.arange(w, dtype=np.float32) * np.float32(self.a) + np.float32(self.k)
        v = np.arange(first_row, h, dtype=np.float32) * np.float32(self.b)
        return v[:, None] + u[None, :]

    def normal_over_height(self, intr: Intrinsics) -> np.ndarray:
        """``n / h``: the unit down-normal in the camera frame over the camera's height."""
        return _normal_over_height(np.array([self.a, self.b, self.k]), intr)

    def height_m(self, intr: Intrinsics) -> float:
        return 1.0 / float(np.linalg.norm(self.normal_over_height(intr)))

    def normal(self, intr: Intrinsics) -> np.ndarray:
        return self.normal_over_height(intr) * self.height_m(intr)


def _normal_over_height(p: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """For plane parameters (..., 3) = (a, b, k): n / h (..., 3), from q = n . ray / h."""
    a, b, k = p[..., 0], p[..., 1], p[..., 2]
    return np.stack([a * intr.fx, b * intr.fy, k + a * intr.cx + b * intr.cy], axis=-1)


def _plausible(p: np.ndarray, intr: Intrinsics, down: np.ndarray) -> np.ndarray:
    """For plane parameters (..., 3): is it the ground under this camera, seen from 0.3-15 m?"""
    m = _normal_over_height(p, intr)
    inv_h = np.linalg.norm(m, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_tilt = (m @ down) / inv_h
    return ((inv_h > 1.0 / HEIGHT_M[1]) & (inv_h < 1.0 / HEIGHT_M[0])
            & (cos_tilt >= math.cos(math.radians(MAX_TILT_DEG))))


def fit_ground(depth_m: np.ndarray, intr: Intrinsics, down, measured: np.ndarray | None = None) -> GroundPlane | None:
    """The ground among the measurements (finite, > 0, and where ``measured``, uint8 0/255, if given)
    whose rays point below the horizon, for ``down`` (the unit gravity direction in the camera frame);
    None when there is none, or ``down`` is None.

    1. Its height: on level ground a measurement of inverse depth q on a ray with ``down . ray = c``
       puts the camera c / q above it. Of HYPOTHESES heights, drawn from the measurements, the one
       whose level plane holds the most of them (within INLIER_REL and INLIER_PX) is refined by least
       squares over those; it must hold MIN_INLIER_SHARE of them (and >= 100).
    2. Its tilt (a slope, an attitude or mount error): the least-squares plane through the measurements
       on that level plane, kept within MAX_TILT_DEG of down and 0.3-15 m below the camera.
    3. Nothing beneath it: more than MAX_BEYOND times as many measurements beyond it as on it make it a
       surface above the ground (a table, a band of a wall), not the ground.

    A free plane through three measurements (the first version) follows the matcher's errors: at 3 lux
    the ground's own measurements read a few per cent near, by an amount that grows with distance, and
    such a plane tilts and extrapolates wrongly (docs/models.md, "The ground's bound")."""
    if down is None or intr.fx <= 0 or intr.fy <= 0:
        return None
    down = np.asarray(down, np.float64)
    h, w = depth_m.shape
    fb = intr.fx * intr.baseline_m                   # disparity px = fb x inverse depth
    below = _down_dot_ray(down, intr, (h, w))
    valid = cv2.inRange(depth_m, 1e-30, float(np.finfo(np.float32).max))
    cv2.bitwise_and(valid, cv2.compare(below, BELOW_HORIZON, cv2.CMP_GT), dst=valid)
    if measured is not None:
        cv2.bitwise_and(valid, measured, dst=valid)
    pts = cv2.findNonZero(valid)
    if pts is None or len(pts) < MIN_SAMPLES:
        return None
    pts = pts.reshape(-1, 2)
    rng = np.random.default_rng(0)
    # In random order, drawn with replacement when there are more than FIT_SAMPLES.
    pts = pts[rng.integers(0, len(pts), FIT_SAMPLES) if len(pts) > FIT_SAMPLES else rng.permutation(len(pts))]
    qq = 1.0 / depth_m[pts[:, 1], pts[:, 0]].astype(np.float64)
    c = below[pts[:, 1], pts[:, 0]].astype(np.float64)
    design = np.stack([pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64), np.ones_like(qq)], axis=1)
    q_px = INLIER_PX / fb if fb > 0 else np.inf                  # the pixel tolerances in inverse depth
    q_beyond_px = BEYOND_PX / fb if fb > 0 else np.inf

    def on(pred: np.ndarray, q: np.ndarray) -> np.ndarray:       # measurements q on the plane pred
        return np.abs(pred - q) <= np.minimum(INLIER_REL * np.abs(pred), q_px)

    inv_h = (qq / c)[rng.integers(0, len(qq), HYPOTHESES)]
    inv_h = inv_h[(inv_h > 1.0 / HEIGHT_M[1]) & (inv_h < 1.0 / HEIGHT_M[0])]
    if not len(inv_h):
        return None
    s = slice(0, SCORE_SAMPLES)                                    # hypotheses ranked on these
    votes = on(c[s, None] * inv_h[None, :], qq[s, None]).sum(axis=0)
    best = on(c * inv_h[int(np.argmax(votes))], qq)
    if best.sum() < max(100, MIN_INLIER_SHARE * len(qq)):
        return None
    ih = float(np.dot(c[best], qq[best]) / np.dot(c[best], c[best]))      # least squares of q = c / h
    best = on(c * ih, qq)
    p, *_ = np.linalg.lstsq(design[best], qq[best], rcond=None)
    if not _plausible(p, intr, down):
        return None
    pred = design @ p
    n_on = int(on(pred, qq).sum())
    # Beyond it by the tighter of the two tolerances, as on it is counted (ground_step's bound moves a
    # measurement only beyond the looser).
    n_beyond = int((qq < pred - np.minimum(BEYOND_REL * np.abs(pred), q_beyond_px)).sum())
    if n_on == 0 or n_beyond > MAX_BEYOND * n_on:
        return None
    return GroundPlane(float(p[0]), float(p[1]), float(p[2]), n_on)


def _down_dot_ray(down: np.ndarray, intr: Intrinsics, shape: tuple[int, int]) -> np.ndarray:
    """``down . ((u - cx) / fx, (v - cy) / fy, 1)`` per pixel, float32: > 0 below the horizon."""
    h, w = shape
    return (np.arange(w, dtype=np.float32)[None, :] * np.float32(down[0] / intr.fx)
            + np.arange(h, dtype=np.float32)[:, None] * np.float32(down[1] / intr.fy)
            + np.float32(down[2] - down[0] * intr.cx / intr.fx - down[1] * intr.cy / intr.fy))


def ground_step(depth_m: np.ndarray, holes: np.ndarray, plane: GroundPlane,
                intr: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the ground fills a hole or replaces a measurement of itself, and where it bounds a depth
    read beyond it: returns (fill mask, bound mask, both uint8 0/255; the ground's depth in metres,
    float32, meaningful inside either).

    ``depth_m`` is the enhanced depth so far (its measurements decide obstacles, support, and what
    lies beyond the ground); ``holes`` (uint8 0/255) the pixels that may be filled. Both need ground
    measurements on all four sides within WINDOW_PX // 2 px: the plane is believed only between ground
    seen around the pixel. A plane can be wrong where the floor is barely measured (at 3 lux, room
    planes 0.3-0.55 m too high), and a bound from it would pull correct near measurements onto it
    (docs/models.md, "The ground's bound")."""
    h, w = depth_m.shape
    fill = np.zeros((h, w), np.uint8)
    over = np.zeros((h, w), np.uint8)
    z_ground = np.zeros((h, w), np.float32)
    # Only the rows where the ground is nearer than MAX_FILL_M and HORIZON_M take part; the tests read
    # WINDOW_PX // 2 rows above them too. Above that, nothing is computed.
    r = WINDOW_PX // 2
    y0 = min(max(_first_row(plane, (h, w), min(MAX_FILL_M, HORIZON_M)) - r, 0), h)
    if y0 >= h:
        return fill, over, z_ground
    d = depth_m[y0:]
    q_ground = plane.inverse_depth((h, w), y0)
    ground_ok = cv2.compare(q_ground, 1.0 / HORIZON_M, cv2.CMP_GT)
    measured = cv2.inRange(d, 1e-30, float(np.finfo(np.float32).max))
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.float32(1.0) / d
    fb = intr.fx * intr.baseline_m
    # Ground seen around the pixel: within SUPPORT_PX of disparity (without a baseline, the fit's
    # relative tolerance).
    tol = SUPPORT_PX / fb if fb > 0 else q_ground * np.float32(INLIER_REL)
    on_ground = cv2.compare(cv2.absdiff(q, q_ground), tol, cv2.CMP_LE)
    cv2.bitwise_and(on_ground, ground_ok, dst=on_ground)
    cv2.bitwise_and(on_ground, measured, dst=on_ground)
    surrounded = ground_ok.copy()
    for ksize, anchor in (((r + 1, WINDOW_PX), (r, r)), ((r + 1, WINDOW_PX), (0, r)),     # left, right
                          ((WINDOW_PX, r + 1), (r, r)), ((WINDOW_PX, r + 1), (r, 0))):    # above, below
        side = cv2.boxFilter(on_ground, cv2.CV_32F, ksize, anchor=anchor, normalize=False,
                             borderType=cv2.BORDER_CONSTANT)
        cv2.bitwise_and(surrounded, cv2.compare(side, 0.5, cv2.CMP_GT), dst=surrounded)
    # A hole, where nothing standing on the ground (nearer than it by OBSTACLE_REL and OBSTACLE_PX, or
    # measured where the ground is beyond HORIZON_M) or too close (-inf) is within the window.
    near = cv2.compare(q - q_ground, _tolerance(q_ground, OBSTACLE_REL, OBSTACLE_PX, fb), cv2.CMP_GT)
    standing = cv2.bitwise_or(near, cv2.bitwise_not(ground_ok))
    cv2.bitwise_and(standing, measured, dst=standing)
    cv2.bitwise_or(standing, cv2.compare(d, -np.inf, cv2.CMP_EQ), dst=standing)
    # A hole takes the plane's depth, and so does ground seen: the plane is fitted to thousands of
    # measurements, less noisy than any one of them (on the simulated park at 3 lux, 40-47 % of those at
    # 2.5-7.5 m are off by more than 0.5 px).
    roi = fill[y0:]
    cv2.bitwise_or(holes[y0:], on_ground, dst=roi)
    cv2.bitwise_and(roi, surrounded, dst=roi)
    cv2.bitwise_and(roi, cv2.compare(q_ground, 1.0 / MAX_FILL_M, cv2.CMP_GT), dst=roi)
    cv2.bitwise_and(roi, cv2.bitwise_not(cv2.dilate(standing, np.ones((WINDOW_PX, WINDOW_PX), np.uint8))), dst=roi)
    # A depth beyond the ground by more than BEYOND_REL and BEYOND_PX: nothing is seen through the
    # ground, so it is a mismatch (at 3 lux, a block matcher's far gross errors), and the ground's own
    # depth is nearer to whatever truth lies in front of it.
    roi = over[y0:]
    cv2.bitwise_and(measured, cv2.compare(q_ground - q, _tolerance(q_ground, BEYOND_REL, BEYOND_PX, fb),
                                          cv2.CMP_GT), dst=roi)
    cv2.bitwise_and(roi, surrounded, dst=roi)
    with np.errstate(divide="ignore"):
        np.divide(np.float32(1.0), q_ground, out=z_ground[y0:])
    return fill, over, z_ground


def _tolerance(q_ground: np.ndarray, rel: float, px: float, fb: float) -> np.ndarray:
    """In inverse depth, the larger of ``rel`` of the ground's and ``px`` of disparity (without a
    baseline, ``rel`` alone)."""
    tol = q_ground * np.float32(rel)
    return cv2.max(tol, px / fb) if fb > 0 else tol


def _first_row(plane: GroundPlane, shape: tuple[int, int], max_m: float) -> int:
    """The first row on which the ground comes nearer than ``max_m`` anywhere (0 when the plane does
    not descend the image, as for a camera looking straight down or a plane seen upside down)."""
    h, w = shape
    if plane.b <= 1e-9:
        return 0
    first = min((1.0 / max_m - plane.k - plane.a * u) / plane.b for u in (0.0, w - 1.0))
    return min(max(int(np.floor(first)), 0), h)
