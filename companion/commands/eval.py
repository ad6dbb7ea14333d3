"""``companion eval``: score depth enhancers against ground truth, the way the autopilot would feel it.

    companion eval --model default --data middlebury2014 --split test --light 3 \
        --json out.json --plots figs/
    companion eval --all --data middlebury2014 --split test --data sim:yard \
        --light 3 --markdown docs/results.md

DIR is a folder of Middlebury 2014 scenes, or the set by name, ``middlebury2014`` (``middlebury``),
found by the data resolver (companion/datasets.py; ``companion data fetch --set middlebury2014``)
(real images darkened with the simulator's sensor model at ``--light`` lux, one shared exposure per
pair, matched by SGBM with the scene's own calibration, at native size), a folder of simulator
``.npz`` pairs, or ``sim:NAME[,NAME]`` (ray-cast ZED views of sitl/scenes at poses drawn from
``--seed``). Every scene is fed to an enhancer as a short static
sequence of ``--frames`` exposures (the enhancer is reset between scenes) and every frame is scored.
``--draws N`` repeats the data at N seeds from ``--seed`` and pools them, keeping each draw's sums:
the validation the defaults are chosen on (docs/validation.md; the test data is seed 0). ``--jobs N``
scores the draws in N processes.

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

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..datasets import data_spec_hint, resolve_data_spec
from ..errors import ConfigError, DataError
from ..sector_metrics import dangerous_margin_cm, dangerous_mask, phantom_mask

BANDS: dict[str, tuple[float, float]] = {"0-2": (0.0, 2.0), "2-5.5": (2.0, 5.5), "5.5-10": (5.5, 10.0),
                                          "10-20": (10.0, 20.0)}
ERR_BINS_M = np.array([0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.5, 7.0, 10.0, 15.0, 20.0])
SCREEN_DISTANCES_M = tuple(1.0 + 0.5 * i for i in range(13))


# ------------------------------------------------------------------------------------ pure metrics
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


# ------------------------------------------------------------------------------------ data sources
def scene_sequences(spec: str, split: str, light_lux: float, frames: int, seed: int, sim_views: int,
                    downscale: int = 1):
    """Yield (scene name, [Sample, ...]) sequences for one --data value (generated lazily)."""
    from ..enhance.data import (MIDDLEBURY_TEST, MIDDLEBURY_TRAIN, downscale_scene, is_sim_dataset, load_scene,
                               load_sim_samples, scene_folders)
    from sitl.training_views import lowlight_sample
    if downscale != 1 and (spec.startswith("sim:") or is_sim_dataset(Path(spec))):
        raise ConfigError(f"--downscale {downscale}: only for Middlebury scenes, not --data {spec}")
    if spec.startswith("sim:"):
        from sitl.training_views import POSES, sim_samples
        for k, name in enumerate(n for n in spec[4:].split(",") if n):
            if name not in POSES:
                raise DataError(f"--data {spec}: unknown simulated scene '{name}' (known: {', '.join(POSES)})")
            # Seeds far from training's (seed * 1000 + ...) so evaluation views are new ones.
            for i, s in enumerate(sim_samples(name, sim_views, (light_lux, light_lux), 900001 + 31 * seed + k)):
                yield f"sim:{name}:{i}", [s]
        return
    root = resolve_data_spec(spec)
    if is_sim_dataset(root):
        for s in load_sim_samples(root):
            yield s.name, [s]
        return
    if split.startswith("scenes:"):
        names = tuple(n for n in split[7:].split(",") if n)
    else:
        names = {"test": MIDDLEBURY_TEST, "train": MIDDLEBURY_TRAIN, "all": None}[split]
    folders = scene_folders(root, names)
    if not folders:
        raise DataError(f"--data '{root}': no Middlebury 2014 scenes (split '{split}') and no simulator pairs; "
                        f"{data_spec_hint()}")
    for i, folder in enumerate(folders):
        scene = downscale_scene(load_scene(folder), downscale)
        rng = np.random.default_rng([seed, 4241, i])
        yield scene.name, [lowlight_sample(scene, light_lux, rng, t_s=j / 30.0, seq=j) for j in range(frames)]


def screen_sequences(light_lux: float, frames: int, seed: int):
    """Yield (distance_m, frame generator) for the study's screen protocol in the simulator."""
    from sitl.lowlight import LowLightCamera
    from sitl.scene import get_scene
    from sitl.training_views import LEVEL_CAMERA_DOWN, ZED_640x360, render_pair
    from ..stereo import match_depth
    from ..frame import DepthFrame
    scene = get_scene("screen")
    cam = LowLightCamera()
    intr = ZED_640x360
    for k, d in enumerate(SCREEN_DISTANCES_M):
        depth, la, ra = render_pair(scene, 8.0 - d, 0.0, 0.0, 1.0, intr)

        def gen(la=la, ra=ra, k=k):
            rng = np.random.default_rng([seed, 150, k])
            for j in range(frames):
                left, right, _ = cam.expose_pair(la, ra, light_lux, rng)
                z = match_depth(left, right, intr.fx, intr.baseline_m)
                yield DepthFrame(t_s=j / 30.0, depth_m=z, intrinsics=intr, source="sim:screen", seq=j,
                                 left_grey=left, right_grey=right, down=LEVEL_CAMERA_DOWN)
        yield d, depth, gen()


# ------------------------------------------------------------------------------------ the run
def _sectors(depth_m: np.ndarray, intr, layout_cache: dict):
    from ..config import ObstacleConfig
    from ..frame import Mount
    from ..geometry import make_layout, obstacle_distances_cm
    key = (intr.width, intr.height, intr.fx, intr.cx, intr.cy)
    if key not in layout_cache:
        layout_cache[key] = make_layout("fov", [(intr, Mount())])
    cfg = ObstacleConfig()
    return obstacle_distances_cm(depth_m, intr, Mount(), 0.0, 0.0, layout_cache[key], cfg), cfg.max_distance_cm


def _as_hovering(frame, cfg):
    """Every sequence here is a static camera: what the pipeline tells the enhancer of a vehicle known
    still (``DepthFrame.still``), unless ``--moving`` (``enhancer.hover`` off)."""
    return dataclasses.replace(frame, still=True) if cfg.hover else frame


def _score_draw(enhancers, scores: list[Scores], spec: str, draw_seed: int, *, split: str, light_lux: float,
                frames: int, sim_views: int, downscale: int, cfg, layouts: dict, keep_examples: bool,
                desc: str) -> list:
    """Score one draw of one --data value into ``scores`` (and close it as a draw); returns the plot
    examples (the last frame of each scene) if ``keep_examples``."""
    from tqdm import tqdm
    from ..geometry import guard_distances
    examples = []
    starts = [sc.mark() for sc in scores]
    for scene_name, seq in tqdm(scene_sequences(spec, split, light_lux, frames, draw_seed, sim_views, downscale),
                                desc=desc, leave=False, disable=None):
        for e in enhancers:
            e.reset()
        for j, sample in enumerate(seq):
            frame = _as_hovering(sample.frame, cfg)
            true_cm, max_cm = _sectors(sample.gt_depth_m, sample.frame.intrinsics, layouts)
            camera_cm = _sectors(sample.frame.depth_m, sample.frame.intrinsics, layouts)[0] if cfg.guard else None
            outs = []
            for e, sc in zip(enhancers, scores):
                t0 = time.perf_counter()
                out = e.enhance(frame)
                sc.seconds += time.perf_counter() - t0
                sc.frames += 1
                band_metrics(out.depth_m, sample.gt_depth_m, sc.bands)
                sc.by_depth.add(out.depth_m, sample.gt_depth_m)
                pred_cm, _ = _sectors(out.depth_m, sample.frame.intrinsics, layouts)
                if camera_cm is not None:       # what the daemon sends: enhancer.guard (docs/models.md)
                    pred_cm = guard_distances(pred_cm, camera_cm)
                sc.sectors.add(pred_cm, true_cm, max_cm)
                outs.append(out.depth_m)
            if j == len(seq) - 1 and keep_examples:
                examples.append((scene_name, sample, sample.gt_depth_m, outs))
    for sc, start in zip(scores, starts):
        sc.close_draw(draw_seed, start)
    return examples


_WORKER_ENHANCERS: dict = {}      # per --jobs process: its enhancers, built once (weights load once)


def _draw_worker(job: tuple) -> tuple[list[Scores], list]:
    """One draw in a --jobs process: fresh sums, the process's own enhancers (one torch thread)."""
    names, cfg, spec, draw_seed, kw = job
    from ..enhance import make_enhancer
    from ..enhance.torch_opt import set_num_threads
    set_num_threads(1)
    key = (tuple(names), repr(cfg))
    if key not in _WORKER_ENHANCERS:
        _WORKER_ENHANCERS[key] = [make_enhancer(n, cfg) for n in names]
    scores = [Scores(n) for n in names]
    examples = _score_draw(_WORKER_ENHANCERS[key], scores, spec, draw_seed, cfg=cfg, layouts={}, desc="", **kw)
    return scores, examples


def evaluate(names: list[str], specs: list[str], light_lux: float, *, split: str = "all", frames: int = 3,
             seed: int = 0, screen_frames: int = 150, sim_views: int = 4, cfg=None, plots: Path | None = None,
             log=print, downscale: int = 1, draws: int = 1, jobs: int = 1) -> list[dict]:
    """Run every enhancer in ``names`` over the same frames; returns one result dict per enhancer.

    ``draws`` > 1 repeats the data at seeds seed, seed + 1, ...: new poses for sim:NAME, new noise for
    Middlebury. Everything is pooled, and each result also keeps each draw's band sums ("draws").
    ``jobs`` > 1 scores the draws in that many processes (the same numbers, up to float rounding)."""
    from tqdm import tqdm
    from ..config import EnhancerConfig
    from ..enhance import make_enhancer
    cfg = cfg or EnhancerConfig()
    # Built here even with --jobs: a wrong name or weights file fails before any process starts.
    enhancers = [make_enhancer(n, cfg) for n in names]
    scores = [Scores(n) for n in names]
    layouts: dict = {}
    examples: list[tuple[str, object, np.ndarray, list[np.ndarray]]] = []
    kw = dict(split=split, light_lux=light_lux, frames=frames, sim_views=sim_views, downscale=downscale)
    todo = [(sp, seed + k) for sp in specs for k in range(draws)]
    if jobs > 1 and len(todo) > 1:
        import concurrent.futures
        import multiprocessing
        # spawn, not fork: a forked copy of a process that already ran torch's thread pool can hang.
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            jobs_ = [(names, cfg, sp, ds, dict(kw, keep_examples=plots is not None and ds == seed)) for sp, ds in todo]
            for part, ex in tqdm(pool.map(_draw_worker, jobs_), total=len(jobs_), desc="eval draws", leave=False,
                                 disable=None):
                for sc, other in zip(scores, part):
                    sc.absorb(other)
                examples += ex
    else:
        for spec, draw_seed in todo:
            examples += _score_draw(enhancers, scores, spec, draw_seed, cfg=cfg, layouts=layouts,
                                    keep_examples=plots is not None and draw_seed == seed,
                                    desc=f"eval {spec}" + (f" seed {draw_seed}" if draws > 1 else ""), **kw)
    if screen_frames > 0:
        for d, _true, gen in tqdm(screen_sequences(light_lux, screen_frames, seed), total=len(SCREEN_DISTANCES_M),
                                  desc="screen protocol", leave=False, disable=None):
            for e in enhancers:
                e.reset()
            row, col = int(round(_true.shape[0] / 2 - 0.5)), int(round(_true.shape[1] / 2 - 0.5))
            for sc in scores:
                sc.screen[d] = ScreenSums()
            for frame in gen:
                frame = _as_hovering(frame, cfg)
                for e, sc in zip(enhancers, scores):
                    sc.screen[d].add(window_mean(e.enhance(frame).depth_m, row, col))
    results = [s.result() for s in scores]
    for r, s in zip(results, scores):
        r["light_lux"] = light_lux
        r["sector_guard"] = bool(cfg.guard)
        r["data"] = specs
        r["split"] = split
        r["by_depth"] = {"bins_m": ERR_BINS_M.tolist(),
                         "absrel": [float(e / c) if c else None for e, c in zip(s.by_depth.err, s.by_depth.covered)],
                         "coverage": [float(c / p) if p else None for c, p in zip(s.by_depth.covered,
                                                                                 s.by_depth.pixels)]}
    if plots is not None:
        write_plots(plots, names, results, examples)
    return results


# ------------------------------------------------------------------------------------ output
def write_plots(folder: Path, names: list[str], results: list[dict], examples) -> None:
    """Error heat maps (per scene: image, truth, each output's relative error) and error by distance."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for scene_name, sample, gt, outs in examples[:3]:
        n = len(outs)
        fig, axes = plt.subplots(2, n + 1, figsize=(3.2 * (n + 1), 5.2), squeeze=False)
        vmax = float(np.nanpercentile(gt, 99)) if np.isfinite(gt).any() else 10.0
        axes[0, 0].imshow(sample.frame.left_grey if sample.frame.left_grey is not None else gt, cmap="gray")
        axes[0, 0].set_title("left (low light)")
        axes[1, 0].imshow(gt, cmap="turbo", vmin=0, vmax=vmax)
        axes[1, 0].set_title("true depth")
        for i, (name, d) in enumerate(zip(names, outs), start=1):
            axes[0, i].imshow(np.where(np.isfinite(d), d, np.nan), cmap="turbo", vmin=0, vmax=vmax)
            axes[0, i].set_title(f"{name}")
            with np.errstate(invalid="ignore"):
                rel = np.abs(d - gt) / gt
            im = axes[1, i].imshow(rel, cmap="magma", vmin=0, vmax=0.3)
            axes[1, i].set_title("rel. error")
        for a in axes.ravel():
            a.set_xticks([])
            a.set_yticks([])
        fig.colorbar(im, ax=axes[1, :].tolist(), shrink=0.7, label="relative error")
        safe = scene_name.replace(":", "_").replace("/", "_")
        fig.savefig(folder / f"heatmap_{safe}.png", dpi=60)
        plt.close(fig)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for r in results:
        bins = np.array(r["by_depth"]["bins_m"])
        mid = 0.5 * (bins[1:] + bins[:-1])
        ar = np.array([np.nan if v is None else v for v in r["by_depth"]["absrel"]])
        cov = np.array([np.nan if v is None else v for v in r["by_depth"]["coverage"]])
        a1.plot(mid, ar, marker="o", label=r["model"])
        a2.plot(mid, cov, marker="o", label=r["model"])
    a1.set_xlabel("true depth (m)")
    a1.set_ylabel("AbsRel")
    a2.set_xlabel("true depth (m)")
    a2.set_ylabel("coverage")
    a1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "error_by_distance.png", dpi=90)
    plt.close(fig)
    write_screen_plot(folder, results)


def write_screen_plot(folder: Path, results: list[dict]) -> None:
    """The screen protocol's error per distance, one line per enhancer."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if any(r["screen"] for r in results):
        Path(folder).mkdir(parents=True, exist_ok=True)
        fig, ax = plt.subplots(figsize=(6, 4))
        for r in results:
            xs = [s["distance_m"] for s in r["screen"]]
            ys = [np.nan if s["error_pct"] is None else s["error_pct"] for s in r["screen"]]
            ax.plot(xs, ys, marker="o", label=r["model"])
        ax.set_xlabel("screen distance (m)")
        ax.set_ylabel("error of the 5x5 window mean (%)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(Path(folder) / "screen_protocol.png", dpi=90)
        plt.close(fig)


def _fmt(v, digits=3, pct=False):
    if v is None:
        return "–"
    return f"{100 * v:.1f}" if pct else f"{v:.{digits}f}"


def markdown_table(title: str, results: list[dict]) -> list[str]:
    """One results section: per band AbsRel / coverage, sectors, screen mean error."""
    lines = [f"### {title}", "",
             "| enhancer | " + " | ".join(f"AbsRel {b}" for b in BANDS) + " | " +
             " | ".join(f"cov. {b} %" for b in BANDS) + " | δ<1.25 all % | sector err cm | dangerous % | "
             "false obst. % | unknown % | screen err % | ms/frame |",
             "| --- " * (1 + 2 * len(BANDS) + 7) + "|"]
    for r in results:
        b = r["bands"]
        tot_w = sum((b[k]["pixels"] or 0) * (b[k]["coverage"] or 0) for k in BANDS)
        d_all = (sum((b[k]["delta125"] or 0) * (b[k]["pixels"] or 0) * (b[k]["coverage"] or 0) for k in BANDS)
                 / tot_w) if tot_w else None
        s = r["sectors"]
        scr = [x["error_pct"] for x in r["screen"] if x["error_pct"] is not None]
        lines.append("| " + " | ".join(
            [f"`{r['model']}`"] + [_fmt(b[k]["absrel"]) for k in BANDS] +
            [_fmt(b[k]["coverage"], pct=True) for k in BANDS] +
            [_fmt(d_all, pct=True), _fmt(s["mean_error_cm"], 1),
             # the count too: on a few hundred sectors one or two decide a comparison
             _fmt(s["dangerous_rate"], pct=True) + (f" ({s['dangerous']})" if s.get("dangerous") is not None else ""),
             _fmt(s["false_obstacle_rate"], pct=True), _fmt(s["unknown_rate"], pct=True),
             f"{np.mean(scr):.1f} ({len(scr)}/{len(r['screen'])})" if r["screen"] else "–",
             _fmt(r["ms_per_frame"], 1)]) + " |")
    pix = results[0]["bands"] if results else {}
    sec = results[0]["sectors"] if results else {}
    lines += ["", "Ground-truth pixels per band: " + ", ".join(f"{k}: {pix[k]['pixels']}" for k in BANDS)
              + (f"; sectors with an obstacle in the truth: {sec['truth_obstacle_sectors']} (dangerous % of these, "
                 f"count in brackets)" if sec.get("truth_obstacle_sectors") is not None else ""), ""]
    return lines


def screen_table(results: list[dict]) -> list[str]:
    if not results or not results[0]["screen"]:
        return []
    ds = [x["distance_m"] for x in results[0]["screen"]]
    lines = ["| enhancer | " + " | ".join(f"{d:g} m" for d in ds) + " |", "| --- " * (len(ds) + 1) + "|"]
    for r in results:
        lines.append(f"| `{r['model']}` | " + " | ".join(
            "–" if x["error_pct"] is None else f"{x['error_pct']:.1f}" for x in r["screen"]) + " |")
    return lines + [""]


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, help="enhancer name, or several separated by commas (see docs/models.md); "
                                                      "'default' = the daemon's")
    p.add_argument("--all", action="store_true", help="every enhancer, on the same frames")
    p.add_argument("--data", action="append", default=[], metavar="DIR",
                   help="middlebury2014 (the data set, companion data fetch), a Middlebury 2014 folder, "
                        "simulator .npz folder, or sim:yard,room (repeatable)")
    p.add_argument("--split", default="all",
                   help="Middlebury scenes to use: all, train, test (the fixed split of docs/data.md) or "
                        "scenes:NAME,NAME")
    p.add_argument("--light", type=float, default=3.0, metavar="LUX",
                   help="simulated illumination (Middlebury and sim:NAME; a .npz dataset has its own)")
    p.add_argument("--frames", type=int, default=3, help="exposures per Middlebury scene (a static sequence)")
    p.add_argument("--downscale", type=int, default=1, metavar="K",
                   help="Middlebury scenes at 1/K size (1-8): at 3-4 their disparities are the ZED's at 640x360 "
                        "(a validation of pixel tolerances on real geometry)")
    p.add_argument("--sim-views", type=int, default=4, help="views per simulated scene")
    p.add_argument("--screen-frames", type=int, default=150, help="frames per screen distance; 0 = skip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--draws", type=int, default=1, metavar="N",
                   help="repeat the data at seeds SEED .. SEED+N-1 (new poses, new noise) and pool them; also "
                        "counts the draws each enhancer wins and a bootstrap interval over draws (validation: "
                        "start at 101, the test is seed 0)")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="with --draws: score the draws in N processes (one torch thread each; ms/frame then "
                        "includes their contention)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--weights-dir", default="", help="folder with manifest.json and weights (default models/)")
    p.add_argument("--no-guard", action="store_true",
                   help="score each enhancer's own sector distances, without the sector guard the daemon "
                        "applies (enhancer.guard = false, as the daemon would run: consensus then smooths "
                        "only nearer)")
    p.add_argument("--moving", action="store_true",
                   help="score as in flight: the enhancers are not told the (static) camera is still, so "
                        "consensus does not average over frames (enhancer.hover = false)")
    p.add_argument("--json", default=None, metavar="OUT")
    p.add_argument("--plots", default=None, metavar="DIR")
    p.add_argument("--from-json", default=None, metavar="FILE",
                   help="rewrite --markdown from a JSON an earlier --all run wrote (no evaluation)")
    p.add_argument("--markdown", default=None, metavar="PATH",
                   help="write the results table (docs/results.md) for these runs")


def run(args: argparse.Namespace) -> int:
    from ..config import EnhancerConfig
    from ..enhance import default_name, enhancer_names
    from ..enhance.torch_opt import set_num_threads
    set_num_threads(args.threads)   # torch's and onnxruntime's: eval runs without torch too
    if args.all:
        names = [n for n in enhancer_names() if n != "default"]
    elif args.model:
        names = [n for n in args.model.split(",") if n]
    elif not args.from_json:
        raise ConfigError("give --model NAME or --all")
    if args.split not in ("all", "train", "test") and not args.split.startswith("scenes:"):
        raise ConfigError(f"--split {args.split!r}: must be all, train, test or scenes:NAME,NAME")
    if args.draws < 1:
        raise ConfigError(f"--draws {args.draws}: must be 1 or more")
    if args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: must be 1 or more")
    if not 1 <= args.downscale <= 8:
        raise ConfigError(f"--downscale {args.downscale}: must be 1 to 8")
    if args.light < 0 or not math.isfinite(args.light):
        raise ConfigError(f"--light {args.light}: must be a finite number of lux >= 0")
    cfg = EnhancerConfig(device=args.device, weights_dir=args.weights_dir, guard=not args.no_guard,
                         hover=not getattr(args, "moving", False))
    if args.from_json:
        try:
            blob = json.loads(Path(args.from_json).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"cannot read results '{args.from_json}': {exc}") from exc
        if not isinstance(blob, dict) or "sections" not in blob:
            raise DataError(f"'{args.from_json}' is not a results file written by --all with --json")
        for k, v in blob.get("args", {}).items():
            setattr(args, k, v)
        Path(args.markdown or "docs/results.md").write_text(results_markdown(args, blob["sections"], blob["command"]))
        return 0
    if not args.data:
        raise ConfigError("give at least one --data DIR (Middlebury scenes, simulator pairs or sim:NAME)")
    t0 = time.time()
    plots = Path(args.plots) if args.plots else None
    # Each --data value is its own section; the screen protocol runs once and is attached to each.
    sections = []
    for k, spec in enumerate(args.data):
        sub = plots / f"data{k}" if plots is not None and len(args.data) > 1 else plots
        sections.append((spec, evaluate(names, [spec], args.light, split=args.split, frames=args.frames,
                                        seed=args.seed, screen_frames=0, sim_views=args.sim_views, cfg=cfg,
                                        plots=sub, downscale=args.downscale, draws=args.draws,
                                        jobs=args.jobs)))
    screen = None
    if args.screen_frames > 0:
        screen = evaluate(names, [], args.light, frames=args.frames, seed=args.seed,
                          screen_frames=args.screen_frames, cfg=cfg, plots=None)
        if plots is not None:
            write_screen_plot(plots, screen)
    for _spec, results in sections:
        for r, sr in zip(results, screen or [None] * len(results)):
            r["screen"] = sr["screen"] if sr else []
            r["screen_frames"] = args.screen_frames
            if r["model"] == "default":
                r["resolves_to"] = default_name(cfg)
    for spec, results in sections:
        from ..enhance.data import is_sim_dataset
        light = "its own light levels" if is_sim_dataset(spec) else f"{args.light:g} lux"
        print(f"== {spec} ({light})")
        for r in results:
            bands = ", ".join(f"{k}: AbsRel {_fmt(v['absrel'])} cov {_fmt(v['coverage'], pct=True)}%"
                              for k, v in r["bands"].items() if v["pixels"])
            s = r["sectors"]
            print(f"{r['model']:>13}  {bands}  | sectors err {_fmt(s['mean_error_cm'], 1)} cm, dangerous "
                  f"{_fmt(s['dangerous_rate'], pct=True)}%, false {_fmt(s['false_obstacle_rate'], pct=True)}%, "
                  f"phantom {_fmt(s.get('phantom_rate'), pct=True)}%")
        for name, ref, cells in draws_rows(results):
            print(f"{name:>13}  against {ref}, draws won and pooled AbsRel difference: "
                  + "; ".join(f"{b}: {c}" for b, c in zip(BANDS, cells)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        if len(sections) == 1 and len(names) == 1:
            blob = sections[0][1][0]
        else:
            blob = {"command": _command(), "sections": sections, "args": _run_args(args)}
        Path(args.json).write_text(json.dumps(blob, indent=1) + "\n")
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(results_markdown(args, sections, _command()))
    print(f"evaluated {len(names)} enhancer(s) in {time.time() - t0:.0f} s")
    return 0


def _run_args(args) -> dict:
    return {k: getattr(args, k) for k in ("light", "seed", "frames", "split", "screen_frames", "sim_views",
                                          "weights_dir", "no_guard", "moving", "downscale", "draws")}


def draws_rows(results: list[dict]) -> list[tuple[str, str, list[str]]]:
    """With --draws: each enhancer against `none` and against the first other enhancer named, per band:
    draws won (AbsRel lower), of draws compared, and the pooled difference with its 95 % interval."""
    by = {r["model"]: r for r in results if "draws" in r}
    refs = [n for n in ("none", next((m for m in by if m != "none"), None)) if n in by]
    rows = []
    for ref in refs:
        for name, r in by.items():
            if name == ref or name in refs[:refs.index(ref)]:
                continue
            cells = []
            for band in BANDS:
                c = compare_draws(r["draws"], by[ref]["draws"], band)
                cells.append(f"{c['wins']}/{c['n']}, {c['diff']:+.4f} [{c['ci95'][0]:+.4f}, {c['ci95'][1]:+.4f}]"
                             if c["n"] else "–")
            rows.append((name, ref, cells))
    return rows


def draws_table(results: list[dict]) -> list[str]:
    rows = draws_rows(results)
    if not rows:
        return []
    return (["Over the draws, AbsRel per band: draws won / draws compared, and the pooled difference "
             "[95 % interval, resampling draws]:", "",
             "| enhancer | against | " + " | ".join(f"{b} m" for b in BANDS) + " |",
             "| --- " * (2 + len(BANDS)) + "|"]
            + [f"| `{n}` | `{ref}` | " + " | ".join(cells) + " |" for n, ref, cells in rows] + [""])


def _command() -> str:
    import shlex
    import sys
    return "companion eval " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""


def targets_markdown(sections, default: str) -> list[str]:
    """The issue's targets, checked from the numbers (a line per data set)."""
    out = ["## Targets (checked from the tables above)", ""]
    for spec, results in sections:
        by = {r["model"]: r for r in results}
        if default not in by or "none" not in by:
            continue
        d, raw = by[default], by["none"]
        fails = []
        for band in BANDS:
            a, b = d["bands"][band], raw["bands"][band]
            if not b["pixels"]:
                continue
            if a["absrel"] is not None and b["absrel"] is not None and a["absrel"] >= b["absrel"]:
                fails.append(f"AbsRel {band} m {a['absrel']:.3f} vs raw {b['absrel']:.3f}")
            if (a["coverage"] or 0) <= (b["coverage"] or 0) and (b["coverage"] or 0) > 0:
                fails.append(f"coverage {band} m {100 * (a['coverage'] or 0):.1f} % vs raw "
                             f"{100 * b['coverage']:.1f} %")
        dr, rr = d["sectors"]["dangerous_rate"], raw["sectors"]["dangerous_rate"]
        if dr is not None and rr is not None and dr > rr:
            fails.append(f"dangerous sectors {100 * dr:.1f} % vs raw {100 * rr:.1f} %")
        for other in ("paper-depth", "fill-guided", "temporal", "photometric", "consensus"):
            if other in by:
                worse = [band for band in BANDS if d["bands"][band]["pixels"]
                         and (d["bands"][band]["absrel"] or 0) > (by[other]["bands"][band]["absrel"] or float("inf"))]
                if worse:
                    fails.append(f"AbsRel above `{other}` in {', '.join(worse)} m")
        verdict = "all met" if not fails else "NOT met: " + "; ".join(fails)
        out.append(f"- {spec}: default `{default}` — {verdict}")
    return out + [""]


def results_markdown(args, sections, cmd: str = "") -> str:
    """docs/results.md: how it was made, one table per data set, the screen protocol, the targets."""
    from ..config import EnhancerConfig
    from ..enhance import default_name
    default = default_name(EnhancerConfig(weights_dir=args.weights_dir))
    guarded = all(r.get("sector_guard") for _spec, results in sections for r in results)
    draws = getattr(args, "draws", 1)
    src = getattr(args, "from_json", None) or getattr(args, "json", None) or "docs/results.json"
    md = getattr(args, "markdown", None) or "docs/results.md"
    out = ["# Results: depth enhancers under simulated low light" if draws == 1 else
           f"# Validation: depth enhancers under simulated low light, {draws} draws pooled", "",
           f"Generated by `{cmd}`; rerun it to refresh (or rewrite this file from {src} with "
           f"`companion eval --from-json {src} --markdown {md}`). Do not edit by "
           "hand." if cmd else "",
           "",
           f"- illumination: {args.light:g} lux (the simulator's sensor model, sitl/lowlight.py; one shared "
           f"auto exposure per pair), " + (f"seed {args.seed}" if draws == 1 else
                                           f"seeds {args.seed} to {args.seed + draws - 1}, pooled (the test "
                                           "data is seed 0: docs/results.md)"),
           f"- `default` is `{default}` (chosen on training/validation data only, models/manifest.json)",
           (f"- Middlebury: {args.frames} exposures per scene, fed as a static sequence; "
           + ("enhancers not told the camera is still (`--moving`: `consensus` without its hover stage); "
              if getattr(args, "moving", False) else
              "the camera known still, as a hovering vehicle's (`DepthFrame.still`: `consensus` averages over "
              "frames, `enhancer.hover`; the simulated views are single frames); ")
           + (f"at 1/{args.downscale} size (`--downscale`) " if getattr(args, "downscale", 1) != 1 else "native resolution ")
           + "and each scene's own calibration; split "
           f"`{args.split}` (the test scenes are Motorcycle, MotorcycleE, Piano, PianoL, Vintage — never "
           "trained or tuned on)") if any(not sp.startswith("sim:") for sp, _r in sections) else None,
           "- simulated: ZED-like 640x360 views of the built-in scenes (since sim v2, 2026-12-18, rendered with "
           "the anisotropic texture filter and non-periodic textures, docs/simulation.md), poses and light drawn "
           "from seeds disjoint from training's, apart from the sensor noise; `yard` and `park` were never "
           "trained on (`park` is for validation only, never in docs/results.md), `room`/`corridor` were (at other poses); the camera level and known to be, as "
           "the daemon knows it from ATTITUDE (`DepthFrame.down`: `consensus` fills the holes on the ground "
           "from its plane, `enhancer.ground`; the Middlebury scenes have no attitude and no ground fills)",
           "- AbsRel / coverage per TRUE-depth band; coverage = share of ground-truth pixels with a finite "
           "output; sector columns: the 72 OBSTACLE_DISTANCE values vs those from true depth "
           "(dangerous = free or farther than truth by > max(10 %, 30 cm) where truth has an obstacle; "
           "unknown = no data where truth has an obstacle)" + ("; screen err = mean over distances of the "
                                                                f"study's screen protocol ({args.screen_frames} "
                                                                "frames per distance)" if args.screen_frames else ""),
           "- sectors as the daemon sends them: each enhancer's guarded by those of its input depth "
           "(`enhancer.guard`: a sector the input does not observe stays unknown, an observed one may only "
           "come nearer; docs/models.md)" if guarded else
           "- sectors of each enhancer's own depth, WITHOUT the sector guard the daemon applies (`--no-guard`, "
           "or results from before the guard)",
           ""]
    for spec, results in sections:
        out += markdown_table(f"{spec} (split {args.split})" if not spec.startswith("sim:") else spec, results)
        out += draws_table(results)
    if sections and sections[0][1] and sections[0][1][0]["screen"]:
        out += ["### The study's screen protocol (% error of the 5x5 window mean, per distance)", ""]
        out += screen_table(sections[0][1])
    if draws == 1:
        out += targets_markdown(sections, default)
    else:
        out += ["The issue's targets are checked on the test data, in docs/results.md, not on these draws.", ""]
    out += ["Timings (ms/frame) were taken inside this run on 2 CPU cores shared with other jobs, at each "
            "data set's own image size (Middlebury up to 741x497): compare them with each other, not with "
            "the daemon's budget (see docs/models.md for the 640x360 benchmark).", ""]
    return "\n".join(line for line in out if line is not None) + "\n"
