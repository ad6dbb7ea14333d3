"""The evaluation run: the enhancers over the same sequences (Middlebury darkened, simulator pairs,
ray-cast views, the study's screen protocol), scored into ``companion.evaluation.metrics``."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from ...datasets import data_spec_hint, resolve_data_spec
from ...errors import ConfigError, DataError
from ...evaluation.figures import write_plots
from ...evaluation.metrics import ERR_BINS_M, Scores, ScreenSums, band_metrics, window_mean


SCREEN_DISTANCES_M = tuple(1.0 + 0.5 * i for i in range(13))


def scene_sequences(spec: str, split: str, light_lux: float, frames: int, seed: int, sim_views: int,
                    downscale: int = 1):
    """Yield (scene name, [Sample, ...]) sequences for one --data value (generated lazily)."""
    from ...enhance.data import (MIDDLEBURY_TEST, MIDDLEBURY_TRAIN, downscale_scene, is_sim_dataset, load_scene,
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
    from ...stereo import match_depth
    from ...frame import DepthFrame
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


def _sectors(depth_m: np.ndarray, intr, layout_cache: dict):
    from ...config import ObstacleConfig
    from ...frame import Mount
    from ...geometry import make_layout, obstacle_distances_cm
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
    from ...geometry import guard_distances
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
    from ...enhance import make_enhancer
    from ...enhance.torch_opt import set_num_threads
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
    from ...config import EnhancerConfig
    from ...enhance import make_enhancer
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
