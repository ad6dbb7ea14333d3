"""Ground-plane fills for ``consensus``: the holes a low-light matcher leaves in grass, a path or a
floor, filled from the ground plane the frame's own measurements show.

In inverse depth a plane is affine in the pixel: ``q = a u + b v + k`` (q = 1/Z). The ground, with
unit down-normal ``n`` in the camera frame and the camera ``h`` metres above it, is
``q = n . ((u - cx) / fx, (v - cy) / fy, 1) / h``. Which way is down comes from the vehicle's
attitude and the camera's mount (``DepthFrame.down``, set by the pipeline); without it there are no
ground fills. A RANSAC fit over the measurements whose rays point below the horizon is kept only
when it is tilted no more than ``MAX_TILT_DEG`` from that down (slopes, attitude error) and puts the
camera 0.3-15 m above it. Every pixel then has the depth the ground would have there, and a hole
takes it only where:

- the plane reaches it nearer than ``MAX_FILL_M``;
- no measurement within ``WINDOW_PX`` // 2 px is nearer than the ground by more than
  ``OBSTACLE_REL`` or lies where the ground is beyond ``HORIZON_M`` (a wall, a post, a parked car:
  what stands on the ground hides it), and none is too close (-inf);
- ground measurements (within ``INLIER_REL`` and ``INLIER_PX`` of the plane) lie on all four sides
  of it within ``WINDOW_PX`` // 2 px: interpolation between ground seen around it, never
  extrapolation.

Chosen on validation draws of the park and room/corridor (docs/models.md, "The ground under the
holes"). Pure: the fit's samples come from a generator seeded the same every call, so one input
always gives one output (replay is exact).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.frame import Intrinsics

FIT_SAMPLES = 3000          # measurements the fit reads (drawn at random among those below the horizon)
HYPOTHESES = 300            # RANSAC triples
SCORE_SAMPLES = 600         # ... each scored on this many of the samples
INLIER_REL = 0.03           # a measurement within this of the plane (inverse depth) is ground ...
INLIER_PX = 1.0             # ... and within this much disparity of it: near, where disparities are
                            # large, a few per cent is many pixels, more than a plane is believed
MIN_INLIER_SHARE = 0.15     # ... and the plane must hold this share of the samples (and >= 100)
MIN_SAMPLES = 200           # fewer measurements below the horizon: no fit
BELOW_HORIZON = 0.05        # a ray counts as below the horizon when down . ray exceeds this (~3 deg)
HEIGHT_M = (0.3, 15.0)      # the camera's height above the ground the plane implies
MAX_TILT_DEG = 12.0         # the plane's normal within this of down (as fusion's MAX_GROUND_TILT_DEG)
HORIZON_M = 20.0            # the ground farther than this is as good as the horizon: what is measured
                            # there stands above it (the matcher's far limit at 3 lux)
MAX_FILL_M = 20.0           # fills only where the ground is nearer than this
OBSTACLE_REL = 0.05         # a measurement nearer than the ground there by more than this stands on it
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
    """The dominant plane among the measurements (finite, > 0, and where ``measured``, uint8 0/255,
    if given) whose rays point below the horizon, that is the ground for ``down`` (the unit gravity
    direction in the camera frame); None when there is none, or ``down`` is None."""
    if down is None or intr.fx <= 0 or intr.fy <= 0:
        return None
    down = np.asarray(down, np.float64)
    h, w = depth_m.shape
    fb = intr.fx * intr.baseline_m                   # disparity px = fb x inverse depth
    below = (np.arange(w, dtype=np.float32)[None, :] * np.float32(down[0] / intr.fx)
             + np.arange(h, dtype=np.float32)[:, None] * np.float32(down[1] / intr.fy)
             + np.float32(down[2] - down[0] * intr.cx / intr.fx - down[1] * intr.cy / intr.fy))
    valid = cv2.inRange(depth_m, 1e-30, float(np.finfo(np.float32).max))
    cv2.bitwise_and(valid, cv2.compare(below, BELOW_HORIZON, cv2.CMP_GT), dst=valid)
    if measured is not None:
        cv2.bitwise_and(valid, measured, dst=valid)
    pts = cv2.findNonZero(valid)
    if pts is None or len(pts) < MIN_SAMPLES:
        return None
    pts = pts.reshape(-1, 2)
    rng = np.random.default_rng(0)
    # In random order, drawn with replacement when there are more than FIT_SAMPLES: the hypotheses
    # are ranked on the first SCORE_SAMPLES.
    pts = pts[rng.integers(0, len(pts), FIT_SAMPLES) if len(pts) > FIT_SAMPLES else rng.permutation(len(pts))]
    uu, vv = pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64)
    qq = 1.0 / depth_m[pts[:, 1], pts[:, 0]].astype(np.float64)
    design = np.stack([uu, vv, np.ones_like(uu)], axis=1)
    tri = rng.integers(0, len(qq), (HYPOTHESES, 3))
    m, y = design[tri], qq[tri]
    solvable = np.abs(np.linalg.det(m)) > 1e-6
    if not solvable.any():
        return None
    p = np.linalg.solve(m[solvable], y[solvable][..., None])[..., 0]
    p = p[_plausible(p, intr, down)]
    if not len(p):
        return None
    q_px = INLIER_PX / fb if fb > 0 else np.inf
    pred = design[:SCORE_SAMPLES] @ p.T
    inl = np.abs(pred - qq[:SCORE_SAMPLES, None]) <= np.minimum(INLIER_REL * np.abs(pred), q_px)
    best_p = p[int(np.argmax(inl.sum(axis=0)))]
    # The best of the hypotheses on the first SCORE_SAMPLES, counted on all the samples.
    pred = design @ best_p
    best = np.abs(pred - qq) <= np.minimum(INLIER_REL * np.abs(pred), q_px)
    n = int(best.sum())
    if n < max(100, MIN_INLIER_SHARE * len(qq)):
        return None
    sol, *_ = np.linalg.lstsq(design[best], qq[best], rcond=None)
    if not _plausible(sol, intr, down):
        return None
    return GroundPlane(float(sol[0]), float(sol[1]), float(sol[2]), n)


def ground_fills(depth_m: np.ndarray, holes: np.ndarray, plane: GroundPlane,
                 intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Where the ground may fill: returns (mask uint8 0/255, the ground's depth in metres, float32;
    both only meaningful inside the mask).

    ``depth_m`` is the enhanced depth so far (its measurements decide obstacles and support);
    ``holes`` (uint8 0/255) the pixels that may be filled."""
    h, w = depth_m.shape
    fill = np.zeros((h, w), np.uint8)
    z_ground = np.zeros((h, w), np.float32)
    # Only the rows where the ground is nearer than MAX_FILL_M can be filled; the tests read
    # WINDOW_PX // 2 rows above them too. Above that, nothing is computed.
    r = WINDOW_PX // 2
    y0 = 0
    if plane.b > 1e-9:          # the ground lower in the image, as for any camera not looking straight down
        first = min((1.0 / min(MAX_FILL_M, HORIZON_M) - plane.k - plane.a * u) / plane.b for u in (0.0, w - 1.0))
        y0 = min(max(int(np.floor(first)) - r, 0), h)
    if y0 >= h:
        return fill, z_ground
    d = depth_m[y0:]
    q_ground = plane.inverse_depth((h, w), y0)
    ground_ok = cv2.compare(q_ground, 1.0 / HORIZON_M, cv2.CMP_GT)
    measured = cv2.inRange(d, 1e-30, float(np.finfo(np.float32).max))
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.float32(1.0) / d
        ratio = q / q_ground                                        # > 1: nearer than the ground
    fb = intr.fx * intr.baseline_m
    tol = q_ground * np.float32(INLIER_REL)
    if fb > 0:
        tol = cv2.min(tol, INLIER_PX / fb)
    on_ground = cv2.compare(cv2.absdiff(q, q_ground), tol, cv2.CMP_LE)
    cv2.bitwise_and(on_ground, ground_ok, dst=on_ground)
    cv2.bitwise_and(on_ground, measured, dst=on_ground)
    standing = cv2.bitwise_not(cv2.bitwise_and(ground_ok, cv2.compare(ratio, 1.0 + OBSTACLE_REL, cv2.CMP_LE)))
    cv2.bitwise_and(standing, measured, dst=standing)
    cv2.bitwise_or(standing, cv2.compare(d, -np.inf, cv2.CMP_EQ), dst=standing)         # too close
    roi = fill[y0:]
    cv2.bitwise_and(holes[y0:], cv2.compare(q_ground, 1.0 / MAX_FILL_M, cv2.CMP_GT), dst=roi)
    cv2.bitwise_and(roi, cv2.bitwise_not(cv2.dilate(standing, np.ones((WINDOW_PX, WINDOW_PX), np.uint8))), dst=roi)
    for ksize, anchor in (((r + 1, WINDOW_PX), (r, r)), ((r + 1, WINDOW_PX), (0, r)),     # left, right
                          ((WINDOW_PX, r + 1), (r, r)), ((WINDOW_PX, r + 1), (r, 0))):    # above, below
        side = cv2.boxFilter(on_ground, cv2.CV_32F, ksize, anchor=anchor, normalize=False,
                             borderType=cv2.BORDER_CONSTANT)
        cv2.bitwise_and(roi, cv2.compare(side, 0.5, cv2.CMP_GT), dst=roi)
    with np.errstate(divide="ignore"):
        np.divide(np.float32(1.0), q_ground, out=z_ground[y0:])
    return fill, z_ground
