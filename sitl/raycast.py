"""Vectorised ray casting into a :class:`~sitl.scene.Scene` (numpy, one origin, many rays).

Rays are ``origin + t * dirs``. For a pinhole camera the directions are ``((u - cx) / fx,
(v - cy) / fy, 1)`` in the camera frame, rotated to the world: with that unnormalised form the ray
parameter ``t`` IS the depth Z along the optical axis, which is what ZED depth means. For a beam
(the LIDAR-Lite) pass a unit direction and ``t`` is the range.

Camera optical frame: x right, y down, z forward (OpenCV); world: NED (see sitl.scene).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from companion.frame import Intrinsics

from .scene import Box, Cylinder, Plane, Scene

EPS_M = 1e-4


# (N, 3) products through einsum, not BLAS: a threaded BLAS on a busy 2-core machine makes these
# small-inner-dimension products 50x slower than a plain loop.
def _dot(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("ij,j->i", a, np.asarray(v, np.float32))


def _mat(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    return np.einsum("ij,jk->ik", a, np.asarray(m, np.float32))


@lru_cache(maxsize=16)
def camera_rays(intr: Intrinsics) -> np.ndarray:
    """(H*W, 3) float32 ray directions in the camera frame, z = 1, row-major (cached per intrinsics)."""
    u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    a, b = np.meshgrid(u, v)
    rays = np.stack([a.ravel(), b.ravel(), np.ones(a.size, np.float32)], axis=1)
    rays.setflags(write=False)
    return rays


@lru_cache(maxsize=16)
def _pixel_axes(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    return u, v


def world_rays(intr: Intrinsics, world_from_cam: np.ndarray) -> np.ndarray:
    """Camera rays rotated to the world, (H*W, 3) float32: a * R[:, 0] + b * R[:, 1] + R[:, 2]."""
    u, v = _pixel_axes(intr)
    r = np.asarray(world_from_cam, np.float32)
    out = u[None, :, None] * r[:, 0] + v[:, None, None] * r[:, 1]
    out += r[:, 2]
    return out.reshape(-1, 3)


class CameraRays:
    """A pinhole camera's world rays, (u, v) separable: ``dirs . w = u_j * (R^T w)_x + v_i * (R^T w)_y +
    (R^T w)_z``, so every dot product with a fixed vector costs one broadcast add instead of N x 3."""

    def __init__(self, intr: Intrinsics, world_from_cam: np.ndarray) -> None:
        self.u, self.v = _pixel_axes(intr)
        self.r = np.asarray(world_from_cam, np.float64)
        self.dirs = world_rays(intr, world_from_cam)

    def dot(self, w: np.ndarray) -> np.ndarray:
        c = self.r.T @ np.asarray(w, np.float64)
        out = self.u[None, :] * np.float32(c[0]) + (self.v[:, None] * np.float32(c[1]) + np.float32(c[2]))
        return out.reshape(-1)

    def norm2(self) -> np.ndarray:
        return (self.u[None, :] ** 2 + (self.v[:, None] ** 2 + np.float32(1.0))).reshape(-1)


def _hit_plane(p: Plane, o: np.ndarray, d: np.ndarray, dot=None) -> np.ndarray:
    dot = dot or (lambda w: _dot(d, w))
    denom = dot(p.normal)
    num = np.float32((p.point - o) @ p.normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / denom
    ok = t > EPS_M
    if p.extent is not None:
        rel = o - p.point
        with np.errstate(invalid="ignore"):                 # inf * 0 for rays parallel to an axis
            for axis, half in zip((p.axis_u, p.axis_v), p.extent):
                coord = np.float32(rel @ axis) + t * dot(axis)
                ok &= np.abs(coord) <= half
    return np.where(ok, t, np.inf).astype(np.float32)


def _hit_box(b: Box, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    ol = (b.rot.T @ (o - b.center)).astype(np.float32)
    dl = _mat(d, b.rot)                                  # rows: box-frame directions
    h = b.half.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-h - ol) * inv
        t2 = (h - ol) * inv
    tmin = np.fmax.reduce(np.fmin(t1, t2), axis=1)
    tmax = np.fmin.reduce(np.fmax(t1, t2), axis=1)
    t = np.where(tmin > EPS_M, tmin, tmax)                # from inside: the far wall
    return np.where((tmax >= tmin) & (t > EPS_M), t, np.inf).astype(np.float32)


def _hit_cylinder(c: Cylinder, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    ox, oy, oz = float(o[0] - c.center[0]), float(o[1] - c.center[1]), float(o[2])
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - c.radius * c.radius
    disc = b * b - 4.0 * a * cc
    root = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_near = (-b - root) / (2.0 * a)
        t_far = (-b + root) / (2.0 * a)
    best = np.full(d.shape[0], np.inf, np.float32)
    for t in (t_far, t_near):                             # near overwrites far where both are valid
        z = oz + t * dz
        ok = (disc >= 0) & (a > 1e-12) & (t > EPS_M) & (z >= c.z_top) & (z <= c.z_bottom)
        best = np.where(ok, np.minimum(best, t), best)
    for z_cap in (c.z_top, c.z_bottom):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z_cap - oz) / dz
            x, y = ox + t * dx, oy + t * dy
            ok = (t > EPS_M) & (x * x + y * y <= c.radius * c.radius)
        best = np.where(ok, np.minimum(best, t), best)
    return best.astype(np.float32)


def intersect(prim, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit with one primitive, +inf for a miss. (N,) float32."""
    if isinstance(prim, Plane):
        return _hit_plane(prim, o, d)
    if isinstance(prim, Box):
        return _hit_box(prim, o, d)
    return _hit_cylinder(prim, o, d)


def bounding_sphere(prim) -> tuple[np.ndarray, float] | None:
    """(centre, radius) enclosing a finite primitive; None for an infinite plane."""
    if isinstance(prim, Plane):
        return None if prim.extent is None else (prim.point, float(np.linalg.norm(prim.extent)))
    if isinstance(prim, Box):
        return prim.center, float(np.linalg.norm(prim.half))
    half_h = (prim.z_bottom - prim.z_top) / 2.0
    centre = np.array([prim.center[0], prim.center[1], prim.z_top + half_h])
    return centre, float(np.hypot(prim.radius, half_h))


def cast(scene: Scene, origin: np.ndarray, dirs: "np.ndarray | CameraRays") -> tuple[np.ndarray, np.ndarray]:
    """First hit of each ray: (t float32 (N,), primitive index int16 (N,), -1 for no hit, t = +inf).

    ``dirs``: (N, 3) directions, or a :class:`CameraRays` (same rays, faster dot products)."""
    o = np.asarray(origin, np.float64).reshape(3)
    fast = dirs if isinstance(dirs, CameraRays) else None
    d = fast.dirs if fast is not None else np.asarray(dirs, np.float32).reshape(-1, 3)
    dot = fast.dot if fast is not None else (lambda w: _dot(d, w))
    t_best = np.full(d.shape[0], np.inf, np.float32)
    ids = np.full(d.shape[0], -1, np.int16)
    d2 = None
    for k, prim in enumerate(scene.primitives):
        sphere = bounding_sphere(prim)
        idx = None
        if sphere is not None:
            # Only rays passing within the bounding sphere can hit: cheap test, exact cull.
            rel = (sphere[0] - o).astype(np.float32)
            dist2 = float(rel @ rel)
            if dist2 > sphere[1] ** 2:                      # origin outside the sphere
                if d2 is None:
                    d2 = fast.norm2() if fast is not None else np.einsum("ij,ij->i", d, d)
                proj = dot(rel)
                near = (proj > 0) & (dist2 - proj * proj / d2 <= np.float32(sphere[1] ** 2 * 1.0001))
                idx = np.flatnonzero(near)
                if idx.size == 0:
                    continue
        if idx is None:
            t = _hit_plane(prim, o, d, dot) if isinstance(prim, Plane) else intersect(prim, o, d)
            closer = t < t_best
            t_best[closer] = t[closer]
            ids[closer] = k
        else:
            t = intersect(prim, o, d[idx])
            closer = t < t_best[idx]
            t_best[idx[closer]] = t[closer]
            ids[idx[closer]] = k
    return t_best, ids


def surface_coords(prim, points: np.ndarray, dirs: np.ndarray, inv_norm: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u_m, v_m, |cos incidence|) at hit points (N, 3) of one primitive; ``inv_norm`` = 1 / |dirs|."""
    if inv_norm is None:
        inv_norm = 1.0 / np.sqrt(np.einsum("ij,ij->i", dirs, dirs))
    if isinstance(prim, Plane):
        rel = points - prim.point.astype(np.float32)
        return _dot(rel, prim.axis_u), _dot(rel, prim.axis_v), np.abs(_dot(dirs, prim.normal)) * inv_norm
    if isinstance(prim, Box):
        pl, face = _box_face(prim, points)
        u = np.where(face == 0, pl[:, 1], pl[:, 0])
        v = np.where(face == 2, pl[:, 1] + 2 * prim.half[1], pl[:, 2])  # offset so faces differ
        dl = _mat(dirs, prim.rot.astype(np.float32))
        cos = np.abs(dl[np.arange(len(dl)), face]) * inv_norm
        return u, v, cos
    rel_x, rel_y, r, side = _cylinder_side(prim, points)
    u = np.where(side, np.arctan2(rel_y, rel_x) * prim.radius, rel_x)
    v = np.where(side, points[:, 2], rel_y)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_side = np.abs(dirs[:, 0] * rel_x + dirs[:, 1] * rel_y) / np.maximum(r, 1e-9)
    cos = np.where(side, cos_side, np.abs(dirs[:, 2])) * inv_norm
    return u, v, cos


def shade(scene: Scene, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray, ids: np.ndarray,
          pixel_rad: float, norm: np.ndarray | None = None) -> np.ndarray:
    """Albedo (float32 (N,) in [0, 1]) seen along each ray; ``pixel_rad`` = angular pixel size (1/fx);
    ``norm`` = |dirs| per ray if known."""
    o = np.asarray(origin, np.float32).reshape(3)
    out = np.full(t.shape, scene.background, np.float32)
    if norm is None:
        norm = np.sqrt(np.einsum("ij,ij->i", dirs, dirs))
    order = np.argsort(ids, kind="stable")                 # group rays by surface, one sort
    bounds = np.searchsorted(ids[order], np.arange(-1, len(scene.primitives) + 1))
    for k, prim in enumerate(scene.primitives):
        sel = order[bounds[k + 1]:bounds[k + 2]]
        if sel.size == 0:
            continue
        d = dirs[sel]
        ts = t[sel]
        pts = o + ts[:, None] * d
        nrm = norm[sel]
        u, v, cos = surface_coords(prim, pts, d, 1.0 / nrm)
        # The pixel's footprint on the surface: ts * nrm * pixel_rad across, that over cos along
        # the ray's projection onto the surface.
        across = (ts * nrm) * np.float32(pixel_rad)
        footprint = across / np.maximum(cos, np.float32(0.1))
        pattern = prim.texture.sample(u, v, footprint)
        if scene.texture_filter == "anisotropic" and prim.texture.kind != "flat":
            _anisotropic(prim, pts, d, nrm, footprint, across, pattern)
        out[sel] = np.clip(prim.reflectance * (1.0 + prim.texture.contrast * pattern), 0.0, 1.0)
    return out


MAX_TAPS = 8            # texture_filter = anisotropic: at most this many lookups along a footprint


def _anisotropic(prim, pts: np.ndarray, d: np.ndarray, nrm: np.ndarray, along_m: np.ndarray,
                 across_m: np.ndarray, pattern: np.ndarray) -> None:
    """Re-sample, in place, where the footprint is elongated: the mean of n lookups spread along it,
    each filtered for max(across, along / n), as a GPU's anisotropic filter does. An isotropic
    lookup filters for the long axis, so a surface seen at a grazing angle (the ground, a corridor's
    walls) loses the texture across it, which is the direction a stereo matcher needs on the ground."""
    taps = np.clip(np.rint(along_m / np.maximum(across_m, np.float32(1e-9))), 1, MAX_TAPS).astype(np.int8)
    if not (taps > 1).any():
        return
    normal = _surface_normal(prim, pts)
    unit = d / nrm[:, None]
    axis = unit - np.einsum("ij,ij->i", unit, normal)[:, None] * normal   # the ray's projection
    axis /= np.maximum(np.sqrt(np.einsum("ij,ij->i", axis, axis)), np.float32(1e-9))[:, None]
    inv_norm = 1.0 / nrm
    for n in range(2, MAX_TAPS + 1):
        sel = np.flatnonzero(taps == n)
        if not sel.size:
            continue
        step = along_m[sel] / np.float32(n)
        foot = np.maximum(across_m[sel], step)
        acc = np.zeros(sel.size, np.float32)
        for i in range(n):
            off = (np.float32(i + 0.5 - n / 2.0) * step)[:, None] * axis[sel]
            u, v, _ = surface_coords(prim, pts[sel] + off, d[sel], inv_norm[sel])
            acc += prim.texture.sample(u, v, foot)
        pattern[sel] = acc / np.float32(n)


def _surface_normal(prim, points: np.ndarray) -> np.ndarray:
    """Unit normals (N, 3) at points on one primitive (their sign is not defined)."""
    if isinstance(prim, Plane):
        return np.broadcast_to(prim.normal.astype(np.float32), points.shape)
    if isinstance(prim, Box):
        _, face = _box_face(prim, points)
        return prim.rot.astype(np.float32).T[face]            # the box's axis of that face, in the world
    rel_x, rel_y, _, side = _cylinder_side(prim, points)
    rel = np.stack([rel_x, rel_y, np.zeros_like(rel_x)], axis=1)
    radial = rel / np.maximum(np.sqrt(np.einsum("ij,ij->i", rel, rel)), np.float32(1e-9))[:, None]
    return np.where(side[:, None], radial, np.array([0.0, 0.0, 1.0], np.float32))


def _box_face(prim, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points in the box's frame, and the face each lies on (the index of the box axis it faces)."""
    pl = _mat(points - prim.center.astype(np.float32), prim.rot.astype(np.float32))
    return pl, np.argmax(np.abs(pl) / prim.half.astype(np.float32), axis=1)


def _cylinder_side(prim, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, y) from the axis, the radius there, and whether each point is on the side (not a cap)."""
    rel_x = points[:, 0] - np.float32(prim.center[0])
    rel_y = points[:, 1] - np.float32(prim.center[1])
    r = np.hypot(rel_x, rel_y)
    cap = (np.abs(points[:, 2] - prim.z_top) < 1e-4) | (np.abs(points[:, 2] - prim.z_bottom) < 1e-4)
    return rel_x, rel_y, r, (r > prim.radius * 0.999) & ~cap


def render(scene: Scene, intr: Intrinsics, world_from_cam: np.ndarray, cam_pos: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact depth Z (float32 HxW, +inf = nothing hit), albedo (float32 HxW), surface ids (int16 HxW)."""
    rays = CameraRays(intr, world_from_cam)
    t, ids = cast(scene, cam_pos, rays)
    albedo = shade(scene, cam_pos, rays.dirs, t, ids, 1.0 / intr.fx, np.sqrt(rays.norm2()))
    shape = (intr.height, intr.width)
    return t.reshape(shape), albedo.reshape(shape), ids.reshape(shape)
