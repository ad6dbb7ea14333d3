"""How far sent OBSTACLE_DISTANCE values are from the truth: phantoms, forward-distance error, danger.

Pure functions of sent and true sector distances (uint16 cm in the contract's convention: 65535
unknown, ``max_cm + 1`` observed free, otherwise the nearest obstacle), e.g. the geometry run on a
camera's depth and on the simulator's exact depth of the same frame:

- **phantom**: a sector-frame sent as an obstacle nearer than half the truth where the truth is over
  2 m (free counts as ``max_cm + 1``); the rate is over the sector-frames whose truth is over 2 m.
  A phantom makes an autopilot brake or swerve for nothing, and hides the real distance behind it.
- **forward distance**: the nearest obstacle over the elements within +-22.5 degrees of straight
  ahead (ArduPilot keeps the minimum per 45-degree sector); its signed and absolute error relative
  to the truth, per band of the true forward distance (2-5 m, 5-10 m, 2-10 m).
- **dangerous**: truth has an obstacle and the sent value is free, or farther than the truth by more
  than ``max(10 %, 30 cm)`` -- the definition ``companion.evaluation`` scores sectors with
  (:func:`dangerous_mask` is that one definition).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import UNKNOWN_CM
PHANTOM_TRUTH_MIN_CM = 200          # phantoms are counted where the truth is farther than this
FORWARD_HALF_DEG = 22.5             # ArduPilot's forward 45-degree sector
BANDS_M = {"2-5": (2.0, 5.0), "5-10": (5.0, 10.0), "2-10": (2.0, 10.0)}


def dangerous_margin_cm(true_cm: np.ndarray) -> np.ndarray:
    """How much farther than the truth a sent obstacle may be before it counts as dangerous."""
    return np.maximum(0.1 * np.asarray(true_cm, dtype=np.float64), 30.0)


def dangerous_mask(sent_cm: np.ndarray, true_cm: np.ndarray, max_cm: int) -> np.ndarray:
    """bool[...]: truth has an obstacle and the sent value says free, or an obstacle farther than the
    truth by more than :func:`dangerous_margin_cm` (unknown is not dangerous: it claims nothing)."""
    sent = np.asarray(sent_cm).astype(np.int64)
    true = np.asarray(true_cm).astype(np.int64)
    t_obst = true <= max_cm
    p_obst = sent <= max_cm
    return t_obst & ((sent == max_cm + 1) | (p_obst & (sent - true > dangerous_margin_cm(true))))


def phantom_mask(sent_cm: np.ndarray, true_cm: np.ndarray, max_cm: int) -> tuple[np.ndarray, np.ndarray]:
    """(phantom, counted): bool[...] each. counted = the truth is observed and over 2 m; phantom =
    counted and the sent value is an obstacle nearer than half the truth."""
    sent = np.asarray(sent_cm).astype(np.int64)
    true = np.asarray(true_cm).astype(np.int64)
    counted = (true != UNKNOWN_CM) & (true > PHANTOM_TRUTH_MIN_CM)
    return counted & (sent <= max_cm) & (2 * sent < true), counted


def forward_elements(centres_deg: np.ndarray, half_deg: float = FORWARD_HALF_DEG) -> np.ndarray:
    """bool[72]: the elements whose centre bearing lies within +-half_deg of straight ahead."""
    c = np.asarray(centres_deg, dtype=np.float64)
    return np.abs(180.0 - np.mod(180.0 - c, 360.0)) <= half_deg


def forward_cm(distances_cm: np.ndarray, forward: np.ndarray, max_cm: int) -> int | None:
    """The nearest obstacle (cm) over the forward elements; None when none of them holds one."""
    d = np.asarray(distances_cm).astype(np.int64)[np.asarray(forward, dtype=bool)]
    d = d[d <= max_cm]
    return int(d.min()) if d.size else None


@dataclass
class SectorScore:
    """Accumulates frames of (sent, true) uint16[72] and reports the metrics above."""

    max_cm: int
    forward: np.ndarray                       # bool[72], from forward_elements(layout.centres_deg())
    frames: int = 0
    sectors: int = 0
    phantoms: int = 0
    phantom_counted: int = 0
    phantom_frames: int = 0                   # frames with at least one phantom
    dangerous: int = 0
    truth_obstacle: int = 0
    forward_pairs: list = field(default_factory=list)    # (sent_cm or None, true_cm) per frame

    def add(self, sent_cm: np.ndarray, true_cm: np.ndarray) -> None:
        sent, true = np.asarray(sent_cm), np.asarray(true_cm)
        if sent.shape != true.shape or sent.shape != self.forward.shape:
            raise ValueError(f"SectorScore.add: shapes {sent.shape}, {true.shape}, forward {self.forward.shape}")
        ph, counted = phantom_mask(sent, true, self.max_cm)
        self.frames += 1
        self.sectors += sent.size
        self.phantoms += int(ph.sum())
        self.phantom_counted += int(counted.sum())
        self.phantom_frames += int(ph.any())
        self.dangerous += int(dangerous_mask(sent, true, self.max_cm).sum())
        self.truth_obstacle += int((true.astype(np.int64) <= self.max_cm).sum())
        t_fwd = forward_cm(true, self.forward, self.max_cm)
        if t_fwd is not None:
            self.forward_pairs.append((forward_cm(sent, self.forward, self.max_cm), t_fwd))

    def result(self) -> dict:
        def rate(a, b):
            return a / b if b else None
        out = {"frames": self.frames, "phantoms": self.phantoms, "phantom_rate": rate(self.phantoms, self.phantom_counted),
               "phantom_frames": self.phantom_frames, "dangerous": self.dangerous,
               "dangerous_rate": rate(self.dangerous, self.truth_obstacle), "truth_obstacle_sectors": self.truth_obstacle}
        out["forward"] = forward_error(self.forward_pairs)
        return out


def forward_error(pairs) -> dict:
    """Per band of the true forward distance: the median signed and absolute error relative to the truth
    (where the sent forward distance is an obstacle), the share of frames more than 30 % short, and how
    many frames sent no forward obstacle at all (free or unknown: ``missed``)."""
    out = {}
    for name, (lo, hi) in BANDS_M.items():
        inb = [(s, t) for s, t in pairs if lo * 100 <= t < hi * 100]
        rel = np.array([(s - t) / t for s, t in inb if s is not None], dtype=np.float64)
        out[name] = {"frames": len(inb), "missed": sum(1 for s, _ in inb if s is None),
                     "bias": float(np.median(rel)) if rel.size else None,
                     "median_abs": float(np.median(np.abs(rel))) if rel.size else None,
                     "short_30pct": float((rel < -0.3).mean()) if rel.size else None}
    return out


__all__ = ["UNKNOWN_CM", "dangerous_margin_cm", "dangerous_mask", "phantom_mask", "forward_elements", "forward_cm",
           "SectorScore", "forward_error", "BANDS_M"]
