"""The 72 elements of OBSTACLE_DISTANCE: where they point (the layout) and how several arrays of
them combine (values per docs/autopilot-contract.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import ObstacleConfig
from ..errors import ConfigError
from ..frame import Intrinsics, Mount, body_from_mount


UNKNOWN_CM = 65535           # UINT16_MAX: not observed
COUNT = 72                   # OBSTACLE_DISTANCE always carries 72 elements
PX4_INCREMENT_DEG = 5.0      # PX4's internal bin size; see the contract


@dataclass(frozen=True)
class SectorLayout:
    """Where the 72 elements point, in body FRD, clockwise, 0 = straight ahead.

    Element j is centred at ``angle_offset_deg + j * increment_deg`` and covers
    ``[centre - increment/2, centre + increment/2)``.
    """

    kind: str                 # 'fov' or 'px4'
    increment_deg: float
    angle_offset_deg: float   # centre of element 0
    count: int = COUNT

    def __post_init__(self) -> None:
        if self.kind not in ("fov", "px4"):
            raise ValueError(f"SectorLayout kind {self.kind!r}: must be 'fov' or 'px4'")
        if self.count != COUNT:
            raise ValueError(f"SectorLayout count {self.count}: OBSTACLE_DISTANCE has {COUNT} elements")
        if not (math.isfinite(self.increment_deg) and self.increment_deg > 0.0
                and self.increment_deg * self.count <= 360.0 + 1e-9):
            raise ValueError(f"SectorLayout increment_deg {self.increment_deg!r}: must be > 0 and "
                             f"cover at most 360 degrees in {self.count} elements")
        if not math.isfinite(self.angle_offset_deg):
            raise ValueError("SectorLayout angle_offset_deg must be finite")

    @property
    def start_deg(self) -> float:
        """Left edge of element 0."""
        return self.angle_offset_deg - self.increment_deg / 2.0

    def centres_deg(self) -> np.ndarray:
        """float64[72]: centre bearing of each element, wrapped to (-180, 180]."""
        return _wrap180(self.angle_offset_deg + self.increment_deg * np.arange(self.count))

    def element_of(self, bearing_deg) -> np.ndarray:
        """int[...]: element index of each bearing, -1 where outside the layout."""
        rel = np.mod(np.asarray(bearing_deg, dtype=np.float64) - self.start_deg, 360.0)
        idx = np.floor(rel / self.increment_deg).astype(np.int64)
        if self.kind == "px4":
            return idx % self.count
        return np.where(idx < self.count, idx, -1)


def _wrap180(deg):
    """Wrap degrees to (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(deg, dtype=np.float64), 360.0)


def camera_span_deg(intrinsics: Intrinsics, mount: Mount) -> tuple[float, float]:
    """(left, right) body-frame bearing of the image's outer pixel edges, degrees.

    Taken along the principal row (v = cy) with the vehicle level; ``right -
    left`` equals ``intrinsics.hfov_deg`` for a centred principal point and a
    level camera. ``left`` is wrapped to (-180, 180]; ``right > left``.
    """
    r = body_from_mount(mount)
    bearings = []
    for u in (-0.5, intrinsics.width - 0.5):
        d = r @ np.array([1.0, (u - intrinsics.cx) / intrinsics.fx, 0.0])
        bearings.append(math.degrees(math.atan2(d[1], d[0])))
    left = float(_wrap180(bearings[0]))
    width = (bearings[1] - bearings[0]) % 360.0
    return left, left + width


def _covering_arc(arcs: list[tuple[float, float]]) -> tuple[float, float]:
    """Smallest arc (start, width) that covers every (start, width) arc on the circle."""
    best = None
    for s, _ in arcs:
        extent = max(((s2 - s) % 360.0) + w2 for s2, w2 in arcs)
        if best is None or extent < best[1]:
            best = (s, extent)
    start, width = best
    return (start, 360.0) if width >= 360.0 else (start, width)


def make_layout(kind: str, cameras: list[tuple[Intrinsics, Mount]]) -> SectorLayout:
    """The element layout for one message covering all ``cameras``.

    ``fov``: 72 elements spread over the cameras' combined horizontal field of
    view (finest resolution; for ArduPilot). ``increment = span / 72`` and
    ``angle_offset`` is the centre of element 0 (not the left edge).
    ``px4``: 5-degree elements centred on multiples of 5 degrees, element 0
    straight ahead, full 360 degrees (65535 outside the cameras' view).
    """
    if kind not in ("fov", "px4"):
        raise ConfigError(f"obstacle layout {kind!r}: must be 'fov' or 'px4' "
                          "(resolve 'auto' from the autopilot first)")
    if kind == "px4":
        return SectorLayout("px4", PX4_INCREMENT_DEG, 0.0)
    if not cameras:
        raise ConfigError("obstacle layout 'fov' needs at least one camera")
    arcs = []
    for intr, mount in cameras:
        left, right = camera_span_deg(intr, mount)
        arcs.append((left, right - left))
    start, width = _covering_arc(arcs)
    inc = width / COUNT
    return SectorLayout("fov", inc, float(_wrap180(start + inc / 2.0)))


def resolve_layout_kind(configured: str, autopilot: str | None) -> str:
    """'fov' or 'px4' from the config value ('auto'|'fov'|'px4') and the autopilot kind.

    PX4 always gets 'px4': its reader mishandles elements narrower than 5
    degrees in BODY_FRD (it reads past the array), whatever the config says.
    'auto' gives 'fov' for ArduPilot and 'px4' for an autopilot not yet heard,
    the layout both autopilots read correctly. Same rule as Pipeline.layout_kind.
    """
    if configured not in ("auto", "fov", "px4"):
        raise ConfigError(f"config key 'obstacle.layout' = {configured!r}: must be auto, fov or px4")
    if autopilot == "px4":
        return "px4"
    if configured == "auto":
        return "fov" if autopilot == "ardupilot" else "px4"
    return configured


def merge_distances(arrays: list[np.ndarray], cfg: ObstacleConfig) -> np.ndarray:
    """One message from several cameras' uint16[72] arrays in the same layout.

    Per element: the nearest obstacle any camera sees; else free if any camera
    observed it free; else 65535. With the contract's values (obstacle <= max
    < max + 1 < 65535) that is exactly the element-wise minimum.
    """
    if not arrays:
        return np.full(COUNT, UNKNOWN_CM, dtype=np.uint16)
    stack = np.stack([np.asarray(a) for a in arrays])
    if stack.shape[1:] != (COUNT,):
        raise ValueError(f"merge_distances: arrays must be [{COUNT}], got {stack.shape[1:]}")
    ok = (((stack >= cfg.min_distance_cm) & (stack <= cfg.max_distance_cm + 1))
          | (stack == UNKNOWN_CM))
    if not ok.all():
        bad = stack[~ok][0]
        raise ValueError(f"merge_distances: value {int(bad)} is not a contract value "
                         f"([{cfg.min_distance_cm}, {cfg.max_distance_cm}], max + 1 or 65535)")
    return stack.min(axis=0).astype(np.uint16)


def guard_distances(enhanced_cm: np.ndarray, camera_cm: np.ndarray) -> np.ndarray:
    """What an enhancer's distances may tell the autopilot, given the camera's own (uint16[72] each,
    the same frame, layout and correction): an element the camera's depth does not observe stays
    unobserved, and an observed one may only come nearer. An enhancer fills and smooths where it has no
    measurement; a filled surface can make a sector look observed, or farther than the obstacle the
    camera missed, which is the error that flies a vehicle into a wall (on PX4 an unobserved sector
    blocks motion; an observed one allows it up to its distance). Nearer readings pass: an obstacle the
    enhancer found in a sector the camera sees. With the contract's values that is the element-wise
    minimum, except where the camera's element is 65535."""
    enhanced, camera = np.asarray(enhanced_cm), np.asarray(camera_cm)
    if enhanced.shape != (COUNT,) or camera.shape != (COUNT,):
        raise ValueError(f"guard_distances: arrays must be [{COUNT}], got {enhanced.shape} and {camera.shape}")
    return np.where(camera == UNKNOWN_CM, UNKNOWN_CM, np.minimum(enhanced, camera)).astype(np.uint16)
