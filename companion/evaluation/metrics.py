"""Scores of depth against ground truth, as ``companion eval`` pools them.

Metrics (all pooled over pixels / sectors of every frame):
- per true-depth band (0-2, 2-5.5, 5.5-10, 10-20 m): AbsRel, RMSE (m), delta<1.25, coverage (share of
  ground-truth pixels with a finite enhanced depth) and pixels (ground-truth pixels); a band with no
  ground truth has pixels 0 and nulls, a band with nothing covered has null errors;
- sectors: the 72 OBSTACLE_DISTANCE values (companion.geometry, level camera, default
  ObstacleConfig) from the enhanced depth, guarded by the input depth's as the daemon does
  (geometry.guard_distances, ``enhancer.guard``), against those from the true depth: mean |error| (cm) where
  both see an obstacle; *dangerous* = truth has an obstacle and the output says free, or farther than
  truth by more than max(10 %, 30 cm); *false obstacle* = output has an obstacle where truth is free or
  nearer by more than the same margin; *unknown* = truth has an obstacle, the output has no data;
- the study's screen protocol (simulator 'screen' scene, camera 1-7 m in 0.5 m steps in front of the
  screen, 5x5 window at its centre, mean over ``--screen-frames`` frames, % error against the truth).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..sector_metrics import dangerous_margin_cm, dangerous_mask, phantom_mask


BANDS: dict[str, tuple[float, float]] = {"0-2": (0.0, 2.0), "2-5.5": (2.0, 5.5), "5.5-10": (5.5, 10.0),
                                          "10-20": (10.0, 20.0)}
ERR_BINS_M = np.array([0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.5, 7.0, 10.0, 15.0, 20.0])


@dataclass
class BandSums:
    """Running sums for one band; ``result()`` gives the JSON numbers."""

    pixels: int = 0
    covered: int = 0
    abs_rel: float = 0.0
    sq_err: float = 0.0
    within: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """pred, gt: 1-D float arrays of the band's ground-truth pixels (pred NaN/inf = not covered)."""
        self.pixels += int(gt.size)
        ok = np.isfinite(pred) & (pred > 0)
        p, g = pred[ok].astype(np.float64), gt[ok].astype(np.float64)
        self.covered += int(ok.sum())
        self.abs_rel += float(np.sum(np.abs(p - g) / g))
        self.sq_err += float(np.sum((p - g) ** 2))
        self.within += int(np.sum(np.maximum(p / g, g / p) < 1.25))

    def result(self) -> dict:
        if self.pixels == 0:
            return {"absrel": None, "rmse": None, "delta125": None, "coverage": None, "pixels": 0}
        n = self.covered
        return {"absrel": self.abs_rel / n if n else None, "rmse": math.sqrt(self.sq_err / n) if n else None,
                "delta125": self.within / n if n else None, "coverage": n / self.pixels, "pixels": self.pixels}


def band_metrics(pred_m: np.ndarray, gt_m: np.ndarray, sums: dict[str, BandSums] | None = None) -> dict[str, BandSums]:
    """Add one image (pred, gt float HxW; gt NaN = no truth) to per-band sums (bands by TRUE depth)."""
    sums = sums if sums is not None else {k: BandSums() for k in BANDS}
    g = gt_m.ravel()
    p = pred_m.ravel()
    ok = np.isfinite(g) & (g > 0)
    for name, (lo, hi) in BANDS.items():
        sel = ok & (g >= lo) & (g < hi) if name != "10-20" else ok & (g >= lo) & (g <= hi)
        sums[name].add(p[sel], g[sel])
    return sums


@dataclass
class SectorSums:
    truth_obstacle: int = 0
    truth_observed: int = 0
    both_obstacle: int = 0
    abs_err_cm: float = 0.0
    dangerous: int = 0
    false_obstacle: int = 0
    unknown: int = 0
    phantoms: int = 0               # sent nearer than half the truth where the truth is over 2 m (issue 36)
    phantom_counted: int = 0
    frames: int = 0

    def add(self, pred_cm: np.ndarray, true_cm: np.ndarray, max_cm: int) -> None:
        """One frame's 72 values each (uint16; 65535 unobserved, max + 1 free)."""
        pred = pred_cm.astype(np.int64)
        true = true_cm.astype(np.int64)
        unobs, free = 65535, max_cm + 1
        t_obs = true != unobs
        t_obst = t_obs & (true <= max_cm)
        p_obst = pred <= max_cm
        margin = dangerous_margin_cm(true)           # the same tolerance either way
        both = t_obst & p_obst
        self.frames += 1
        self.truth_observed += int(t_obs.sum())
        self.truth_obstacle += int(t_obst.sum())
        self.both_obstacle += int(both.sum())
        self.abs_err_cm += float(np.abs(pred[both] - true[both]).sum())
        self.dangerous += int(dangerous_mask(pred, true, max_cm).sum())
        self.false_obstacle += int((t_obs & p_obst & ((true == free) | (true - pred > margin))).sum())
        self.unknown += int((t_obst & (pred == unobs)).sum())
        ph, counted = phantom_mask(pred, true, max_cm)
        self.phantoms += int(ph.sum())
        self.phantom_counted += int(counted.sum())

    def result(self) -> dict:
        def rate(a, b):
            return a / b if b else None
        return {"mean_error_cm": rate(self.abs_err_cm, self.both_obstacle),
                "dangerous_rate": rate(self.dangerous, self.truth_obstacle),
                "false_obstacle_rate": rate(self.false_obstacle, self.truth_observed),
                "unknown_rate": rate(self.unknown, self.truth_obstacle),
                "phantom_rate": rate(self.phantoms, self.phantom_counted), "phantoms": self.phantoms,
                "dangerous": self.dangerous, "false_obstacles": self.false_obstacle,
                "truth_obstacle_sectors": self.truth_obstacle, "truth_observed_sectors": self.truth_observed,
                "frames": self.frames}


def window_mean(depth_m: np.ndarray, row: int, col: int, half: int = 2) -> float | None:
    """Mean of the finite values in the (2 half + 1)^2 window centred at (row, col); None if none."""
    win = depth_m[row - half:row + half + 1, col - half:col + half + 1]
    ok = np.isfinite(win) & (win > 0)
    return float(win[ok].mean()) if ok.any() else None


@dataclass
class ScreenSums:
    means: list[float] = field(default_factory=list)
    frames: int = 0

    def add(self, value: float | None) -> None:
        self.frames += 1
        if value is not None:
            self.means.append(value)

    def result(self, distance_m: float) -> dict:
        if not self.means:
            return {"distance_m": distance_m, "mean_m": None, "error_pct": None, "frames_valid": 0,
                    "frames": self.frames}
        m = float(np.mean(self.means))
        return {"distance_m": distance_m, "mean_m": m, "error_pct": abs(m - distance_m) / distance_m * 100.0,
                "frames_valid": len(self.means), "frames": self.frames}


@dataclass
class ErrByDepth:
    """AbsRel and coverage per true-depth bin, for the error-by-distance plot."""

    err: np.ndarray = field(default_factory=lambda: np.zeros(len(ERR_BINS_M) - 1))
    covered: np.ndarray = field(default_factory=lambda: np.zeros(len(ERR_BINS_M) - 1))
    pixels: np.ndarray = field(default_factory=lambda: np.zeros(len(ERR_BINS_M) - 1))

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        ok = np.isfinite(gt) & (gt > 0)
        g, p = gt[ok], pred[ok]
        b = np.clip(np.digitize(g, ERR_BINS_M) - 1, 0, len(ERR_BINS_M) - 2)
        np.add.at(self.pixels, b, 1)
        c = np.isfinite(p) & (p > 0)
        np.add.at(self.covered, b[c], 1)
        np.add.at(self.err, b[c], np.abs(p[c] - g[c]) / g[c])


def _accumulate(dst, src) -> None:
    """dst += src, field by field (BandSums, SectorSums, ErrByDepth: sums and counts only)."""
    for f in dataclasses.fields(dst):
        setattr(dst, f.name, getattr(dst, f.name) + getattr(src, f.name))


@dataclass
class Scores:
    """Everything accumulated for one enhancer."""

    model: str
    bands: dict[str, BandSums] = field(default_factory=lambda: {k: BandSums() for k in BANDS})
    sectors: SectorSums = field(default_factory=SectorSums)
    screen: dict[float, ScreenSums] = field(default_factory=dict)
    by_depth: ErrByDepth = field(default_factory=ErrByDepth)
    seconds: float = 0.0
    frames: int = 0
    draws: list[dict] = field(default_factory=list)     # per draw (--draws): its own band sums

    def mark(self) -> tuple[dict[str, BandSums], int]:
        """The running sums now; ``close_draw`` takes the difference."""
        return {k: dataclasses.replace(v) for k, v in self.bands.items()}, self.sectors.dangerous

    def close_draw(self, seed: int, start: tuple[dict[str, BandSums], int]) -> None:
        bands0, dangerous0 = start
        self.draws.append({"seed": seed, "dangerous": self.sectors.dangerous - dangerous0, "bands": {
            k: {"pixels": v.pixels - bands0[k].pixels, "covered": v.covered - bands0[k].covered,
                "abs_rel_sum": v.abs_rel - bands0[k].abs_rel} for k, v in self.bands.items()}})

    def absorb(self, other: "Scores") -> None:
        """Add another process's sums (its draws after ours); the screen protocol is never split."""
        for k in self.bands:
            _accumulate(self.bands[k], other.bands[k])
        _accumulate(self.sectors, other.sectors)
        _accumulate(self.by_depth, other.by_depth)
        self.seconds += other.seconds
        self.frames += other.frames
        self.draws += other.draws

    def result(self) -> dict:
        out = {"model": self.model, "bands": {k: v.result() for k, v in self.bands.items()},
               "sectors": self.sectors.result(),
               "screen": [self.screen[d].result(d) for d in sorted(self.screen)],
               "ms_per_frame": 1000.0 * self.seconds / self.frames if self.frames else None,
               "frames": self.frames}
        if len(self.draws) > 1:
            out["draws"] = self.draws
        return out


def compare_draws(a: list[dict], b: list[dict], band: str, n_boot: int = 2000, seed: int = 0) -> dict:
    """Enhancer ``a`` against ``b`` over the same draws (``Scores.draws``), in one band.

    ``wins``: draws where a's AbsRel is below b's, of ``n`` draws where both cover some of the band;
    ``diff``: pooled AbsRel(a) - AbsRel(b) over those draws; ``ci95``: its 2.5 and 97.5 percentiles
    when the draws are resampled with replacement (a bootstrap over draws, not pixels: the errors of
    one view come in patches, so its pixels are not independent)."""
    pairs = [(x["bands"][band], y["bands"][band]) for x, y in zip(a, b)
             if x["bands"][band]["covered"] and y["bands"][band]["covered"]]
    if not pairs:
        return {"n": 0, "wins": 0, "diff": None, "ci95": None}
    sa, ca, sb, cb = (np.array([p[i][k] for p in pairs], np.float64) for i, k in
                      ((0, "abs_rel_sum"), (0, "covered"), (1, "abs_rel_sum"), (1, "covered")))
    wins = int(np.sum(sa / ca < sb / cb))
    idx = np.random.default_rng(seed).integers(0, len(pairs), (n_boot, len(pairs)))
    boot = sa[idx].sum(1) / ca[idx].sum(1) - sb[idx].sum(1) / cb[idx].sum(1)
    return {"n": len(pairs), "wins": wins, "diff": float(sa.sum() / ca.sum() - sb.sum() / cb.sum()),
            "ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]}
