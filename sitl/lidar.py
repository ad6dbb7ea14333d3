"""A Garmin LIDAR-Lite beam in the simulated scene, with datasheet noise and real failure signatures.

The beam is one ray from the laser's mount along body +z (``down``) or body +x (``forward``), cast
into the scene (range along the beam, not depth). Noise, from the datasheet (docs/sensors.md):
1-sigma 2.5 cm under 5 m, 10 cm beyond, and under 1 m an extra non-linearity modelled here as a bias
of +4 cm * (1 - r) and 2.5 cm * (1 - r) more sigma (the datasheet gives no curve: this is a stated
assumption). Reach: 40 m on a 70 % reflective target, shrinking as sqrt(reflectance) (the return
signal falls as reflectance / r^2) and with the cosine of the incidence angle; beyond it, or when the
beam hits nothing, the device reports **1 cm** (its no-return value).

Failure signatures, each with a per-sample probability or a scripted window (deterministic for a seed):
- ``no_return``: 1 cm although a target is in reach (dark or specular surface);
- ``zero_run``: a run of 0 cm readings — the stuck device (PX4 resets it after 20 in a row);
- ``nack``: the I2C read transaction is not acknowledged (``OSError`` errno 121 at the driver);
- ``spike``: one sample off by a large amount (ArduPilot rejects jumps of 100 cm or more);
- ``dropout`` windows (``outages``): the device does not answer at all (every read NACKs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.frame import Mount, RangeSample

from .raycast import cast, surface_coords
from .scene import Scene
from .vehicle import VehicleState

NO_RETURN_CM = 1
MAX_RANGE_M = 40.0
REF_REFLECTANCE = 0.7


@dataclass(frozen=True)
class LidarFaults:
    """Failure rates per sample, and scripted windows (t_start_s, t_end_s) of total outage."""

    no_return_p: float = 0.0
    zero_run_p: float = 0.0          # chance per sample that a run of zeros starts
    zero_run_len: tuple[int, int] = (5, 40)
    nack_p: float = 0.0
    spike_p: float = 0.0
    spike_cm: tuple[int, int] = (150, 1500)
    outages: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class LidarReading:
    """One measurement as the device produces it.

    ``distance_cm``: the register value (1 = no return, 0 = stuck); ``nack``: the read fails on the
    bus (there is no value); ``kind``: ok | no_return | zero | nack | spike | outage;
    ``true_cm``: the exact range (inf when nothing is hit).
    """

    t_s: float
    distance_cm: int
    nack: bool
    kind: str
    true_cm: float


def noise_sigma_cm(range_m: float) -> float:
    """1-sigma range noise at ``range_m`` (see module doc)."""
    if range_m < 1.0:
        return 2.5 + 2.5 * (1.0 - range_m)
    return 2.5 if range_m < 5.0 else 10.0


def bias_cm(range_m: float) -> float:
    return 4.0 * (1.0 - range_m) if range_m < 1.0 else 0.0


@dataclass
class LidarLite:
    """The simulated device. ``measure(state, t_s)`` -> :class:`LidarReading`."""

    scene: Scene
    mount: Mount = field(default_factory=lambda: Mount(z_m=0.05))
    orientation: str = "down"        # down | forward
    faults: LidarFaults = field(default_factory=LidarFaults)
    seed: int = 0
    model: str = "v3"

    def __post_init__(self) -> None:
        if self.orientation not in ("down", "forward"):
            raise ValueError(f"LIDAR-Lite orientation {self.orientation!r}: down or forward")
        self._rng = np.random.default_rng(self.seed)
        self._zeros_left = 0
        self.max_range_m = MAX_RANGE_M if self.model != "v4" else 10.0

    def beam(self, state: VehicleState) -> tuple[np.ndarray, np.ndarray]:
        """(origin NED (3,), unit direction NED (3,)) of the beam."""
        r, pos = state.sensor_pose(self.mount, optical=False)
        axis = np.array([0.0, 0.0, 1.0]) if self.orientation == "down" else np.array([1.0, 0.0, 0.0])
        return pos, r @ axis

    def true_range_m(self, state: VehicleState) -> tuple[float, float, float]:
        """(range m or inf, reflectance of the surface hit, |cos incidence|)."""
        o, d = self.beam(state)
        t, ids = cast(self.scene, o, d[None, :].astype(np.float32))
        if ids[0] < 0:
            return math.inf, 0.0, 0.0
        prim = self.scene.primitives[int(ids[0])]
        pts = (o + float(t[0]) * d)[None, :].astype(np.float32)
        _, _, cos = surface_coords(prim, pts, d[None, :].astype(np.float32))
        return float(t[0]), prim.reflectance, float(cos[0])

    def reach_m(self, reflectance: float, cos_incidence: float) -> float:
        return self.max_range_m * math.sqrt(max(reflectance * cos_incidence, 0.0) / REF_REFLECTANCE)

    def measure(self, state: VehicleState, t_s: float) -> LidarReading:
        f, rng = self.faults, self._rng
        rng_m, refl, cos = self.true_range_m(state)
        true_cm = rng_m * 100.0
        u = rng.random(5)                               # fixed draws per sample: deterministic streams
        noise = rng.standard_normal()
        if any(a <= t_s < b for a, b in f.outages):
            return LidarReading(t_s, 0, True, "outage", true_cm)
        if self._zeros_left > 0:
            self._zeros_left -= 1
            return LidarReading(t_s, 0, False, "zero", true_cm)
        if u[0] < f.zero_run_p:
            self._zeros_left = int(rng.integers(f.zero_run_len[0], f.zero_run_len[1] + 1)) - 1
            return LidarReading(t_s, 0, False, "zero", true_cm)
        if u[1] < f.nack_p:
            return LidarReading(t_s, 0, True, "nack", true_cm)
        if not math.isfinite(rng_m) or rng_m > self.reach_m(refl, cos) or u[2] < f.no_return_p:
            return LidarReading(t_s, NO_RETURN_CM, False, "no_return", true_cm)
        value = true_cm + bias_cm(rng_m) + noise * noise_sigma_cm(rng_m)
        kind = "ok"
        if u[3] < f.spike_p:
            lo, hi = f.spike_cm
            value += (lo + (hi - lo) * u[4]) * (1 if noise >= 0 else -1)
            kind = "spike"
        return LidarReading(t_s, int(min(max(round(value), 2), 0x7FFF)), False, kind, true_cm)


def to_range_sample(reading: LidarReading, min_cm: int = 5, max_cm: int = 4000, orientation: str = "down",
                    sensor_id: int = 1, source: str = "sim-lidarlite") -> RangeSample | None:
    """What a careful driver makes of one reading: None for a NACK (nothing was read), range_cm None for
    1 cm / 0 cm / out of range (signal_quality 1 = invalid), else the value (signal_quality 0 = unknown).
    A spike passes through: a driver cannot tell it from a real jump."""
    if reading.nack:
        return None
    orient = 25 if orientation == "down" else 0
    value = reading.distance_cm
    if value <= NO_RETURN_CM or not (min_cm <= value <= max_cm):
        return RangeSample(reading.t_s, None, min_cm, max_cm, orient, 1, sensor_id, 255, source)
    return RangeSample(reading.t_s, value, min_cm, max_cm, orient, 0, sensor_id, 255, source)
