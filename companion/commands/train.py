"""``companion train``: train one learned enhancer and ship its weights with a model card.

    companion train --model ours --data middlebury2014 --data sim:room,corridor \
        --epochs 30 --seed 0

Data: Middlebury 2014 scenes (a folder, or the set by name, ``middlebury2014``, found by the data
resolver, companion/datasets.py; its TEST scenes are always refused) darkened with the simulator's
sensor model at random illuminations and matched with SGBM, and/or simulated scenes
(``sim:NAME[,NAME]``: ray-cast ZED views of sitl/scenes at random poses) and/or a folder of simulator
``.npz`` pairs. Split 80/20 into train/validation by scene (Middlebury) or by sample (simulated), as
the study did, deterministically for the seed. The study's models train with MSE on normalised depth
and Adam; ours with an L1 loss on log depth plus a confidence loss, both masked to valid truth.
Training runs on random crops; an "epoch" is ``--steps`` batches. A checkpoint (model, optimiser,
epoch, history) is written after every epoch next to ``--out``; ``--resume`` continues from one and
gives the same result as an uninterrupted run (crops are drawn from (seed, epoch)).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..datasets import data_spec_hint, resolve_data_spec
from ..errors import ConfigError, DataError, ModelError


@dataclass
class TrainData:
    """Full-size samples as arrays: depth (NaN invalid), grey images in [0, 1], truth (NaN none)."""

    depth: list[np.ndarray]
    left: list[np.ndarray]
    right: list[np.ndarray]
    gt: list[np.ndarray]
    names: list[str]


def _samples_from_spec(spec: str, seed: int, per_scene: int, lux: tuple[float, float], log) -> list[list]:
    """Groups of samples (one group per scene, for a by-scene split) from one --data value."""
    from ..enhance.data import (MIDDLEBURY_TEST, is_sim_dataset, load_scene, load_sim_samples,
                               scene_folders)
    from sitl.training_views import lowlight_sample
    if spec.startswith("sim:"):
        from sitl.training_views import POSES, sim_samples
        groups = []
        for k, name in enumerate(n for n in spec[4:].split(",") if n):
            if name not in POSES:
                raise DataError(f"--data {spec}: unknown simulated scene '{name}' (known: {', '.join(POSES)})")
            log(f"rendering {per_scene * 4} simulated views of '{name}'")
            groups += [[s] for s in sim_samples(name, per_scene * 4, lux, seed * 1000 + 17 * k + 1)]
        return groups
    root = resolve_data_spec(spec)
    if is_sim_dataset(root):
        return [[s] for s in load_sim_samples(root)]
    folders = scene_folders(root)
    if not folders:
        raise DataError(f"--data '{root}': neither Middlebury 2014 scenes nor simulator .npz pairs; "
                        f"{data_spec_hint()}")
    refused = [p.name for p in folders if p.name in MIDDLEBURY_TEST]
    if refused:
        log(f"refusing Middlebury test scenes {', '.join(refused)} (never trained on)")
    groups = []
    for i, folder in enumerate(p for p in folders if p.name not in MIDDLEBURY_TEST):
        scene = load_scene(folder)
        rng = np.random.default_rng([seed, 7919, i])
        group = []
        for j in range(per_scene):
            lx = float(math.exp(rng.uniform(math.log(lux[0]), math.log(lux[1]))))
            group.append(lowlight_sample(scene, lx, rng, seq=j))
        log(f"  {scene.name}: {per_scene} low-light pairs")
        groups.append(group)
    if not groups:
        raise DataError(f"--data '{root}': only test scenes there; nothing to train on")
    return groups


def _to_arrays(samples) -> TrainData:
    def grey(a, like):
        return (np.asarray(a, np.float32) / 255.0) if a is not None else np.full(like.shape, 0.5, np.float32)
    return TrainData([s.frame.depth_m.astype(np.float32) for s in samples],
                     [grey(s.frame.left_grey, s.frame.depth_m) for s in samples],
                     [grey(s.frame.right_grey, s.frame.depth_m) for s in samples],
                     [s.gt_depth_m.astype(np.float32) for s in samples], [s.name for s in samples])


def build_data(specs: list[str], seed: int, per_scene: int, lux: tuple[float, float], val_share: float,
               log=print) -> tuple[TrainData, TrainData]:
    """80/20 split by group (scene), deterministic for the seed; at least one group each side."""
    groups = []
    for spec in specs:
        groups += _samples_from_spec(spec, seed, per_scene, lux, log)
    if len(groups) < 2:
        raise DataError("training needs at least two scenes or samples (one for validation)")
    order = np.random.default_rng([seed, 31337]).permutation(len(groups))
    n_val = max(1, int(round(val_share * len(groups))))
    val = [s for i in order[:n_val] for s in groups[i]]
    train = [s for i in order[n_val:] for s in groups[i]]
    return _to_arrays(train), _to_arrays(val)


def random_batch(data: TrainData, rng: np.random.Generator, batch: int, crop_hw: tuple[int, int]):
    """(depth, left, right, gt) float32 arrays (B,1,h,w) of random crops."""
    ch, cw = crop_hw
    out = [[], [], [], []]
    for _ in range(batch):
        i = int(rng.integers(len(data.depth)))
        h, w = data.depth[i].shape
        hh, ww = min(ch, h), min(cw, w)
        y, x = int(rng.integers(h - hh + 1)), int(rng.integers(w - ww + 1))
        for k, arr in enumerate((data.depth[i], data.left[i], data.right[i], data.gt[i])):
            out[k].append(arr[y:y + hh, x:x + ww])
    return [np.stack(o)[:, None] for o in out]


def loss_fn(arch: str, model, depth, left, right, gt):
    """The training loss on one batch (tensors (B,1,h,w)); truth NaN pixels are ignored."""
    import torch
    import torch.nn.functional as F
    from ..enhance.models import INV_REF_M, paper_normalise, to_inputs
    valid_gt = torch.isfinite(gt) & (gt > 0)
    inputs = to_inputs(arch, depth, left, right)
    out = model(*inputs)
    n = valid_gt.sum().clamp_min(1)
    if arch in ("paper-depth", "paper-stereo"):
        # MSE where the output will be used: truth present and the input within the model's 9x9
        # receptive field measured enough for to_depth to keep the pixel. A 3x3-conv network cannot
        # fill a hole wider than its view; scored on every truth pixel (95 % holes at 3 lux) it
        # learns to predict the scene's mean depth everywhere (validation AbsRel 2.9).
        from ..enhance.models import to_depth
        _depth, conf = to_depth(arch, out, inputs)
        used = valid_gt & (conf >= 0.5)
        target = paper_normalise(torch.where(valid_gt, gt, torch.full_like(gt, float("nan"))))
        return (((out - target) ** 2) * used).sum() / used.sum().clamp_min(1)
    q, logit, _keep, _ctx = out
    q_gt = torch.where(valid_gt, INV_REF_M / gt.clamp_min(1e-3), torch.ones_like(gt))
    log_err = (torch.log(q.clamp_min(1e-4)) - torch.log(q_gt)).abs()
    depth_loss = (log_err * valid_gt).sum() / n
    # Confidence: "is this pixel within 5 % of the truth" (a calibrated probability via BCE).
    target = (log_err.detach() < math.log(1.05)).float()
    conf_loss = (F.binary_cross_entropy_with_logits(logit, target, reduction="none") * valid_gt).sum() / n
    return depth_loss + 0.5 * conf_loss


def validate(arch: str, model, data: TrainData, device, conf_min: float = 0.5) -> dict:
    """AbsRel and coverage on full validation images, after the confidence threshold."""
    import torch
    from ..enhance.models import to_depth, to_inputs
    model.eval()
    err_sum, n_both, n_gt, n_raw = 0.0, 0, 0, 0
    raw_err = 0.0
    with torch.inference_mode():
        for d, l, r, g in zip(data.depth, data.left, data.right, data.gt):
            t = [torch.from_numpy(a)[None, None].to(device) for a in (d, l, r)]
            inputs = to_inputs(arch, *t)
            depth, conf = to_depth(arch, model(*inputs), inputs)
            pred = depth[0, 0].cpu().numpy()
            pred[conf[0, 0].cpu().numpy() < conf_min] = np.nan
            gt_ok = np.isfinite(g)
            both = gt_ok & np.isfinite(pred)
            raw = gt_ok & np.isfinite(d)
            err_sum += float(np.sum(np.abs(pred[both] - g[both]) / g[both]))
            raw_err += float(np.sum(np.abs(d[raw] - g[raw]) / g[raw]))
            n_both += int(both.sum())
            n_raw += int(raw.sum())
            n_gt += int(gt_ok.sum())
    model.train()
    return {"absrel": err_sum / max(n_both, 1), "coverage": n_both / max(n_gt, 1),
            "raw_absrel": raw_err / max(n_raw, 1), "raw_coverage": n_raw / max(n_gt, 1),
            "images": len(data.depth)}


THRESHOLDS = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))


def calibrate_bands(arch: str, model, data: TrainData, device, log=print) -> dict:
    """Per-distance-band output rules for ``ours``, chosen on the VALIDATION images only.

    For each band, the candidates are the confidence thresholds in THRESHOLDS (keeping output pixels
    whose depth lies in the band) and "raw" (the measurements in the band, unchanged). A threshold
    qualifies when, on the band's true-depth pixels, its AbsRel is no higher and its coverage no lower
    than the raw measurements'; the qualifying one with the most coverage wins, else "raw".
    Returns {"band_rules": {band: threshold | "raw"}, "table": {band: {candidate: metrics}}}.
    """
    import torch
    from ..enhance.models import BAND_EDGES_M, to_depth, to_inputs
    from ..evaluation.metrics import BANDS, BandSums
    cands = ("raw", *THRESHOLDS)
    sums = {b: {c: BandSums() for c in cands} for b in BANDS}
    model.eval()
    with torch.inference_mode():
        for d, l, r, g in zip(data.depth, data.left, data.right, data.gt):
            t_in = [torch.from_numpy(a)[None, None].to(device) for a in (d, l, r)]
            inputs = to_inputs(arch, *t_in)
            depth, conf = to_depth(arch, model(*inputs), inputs)
            pred, c = depth[0, 0].cpu().numpy(), conf[0, 0].cpu().numpy()
            gt_ok = np.isfinite(g)
            for b, (lo, hi) in BAND_EDGES_M.items():
                truth = gt_ok & (g >= BANDS[b][0]) & (g < BANDS[b][1] if b != "10-20" else g <= BANDS[b][1])
                in_raw = np.isfinite(d) & (d >= lo) & (d < hi)
                sums[b]["raw"].add(np.where(in_raw, d, np.nan)[truth], g[truth])
                in_pred = np.isfinite(pred) & (pred >= lo) & (pred < hi)
                for t in THRESHOLDS:
                    sums[b][t].add(np.where(in_pred & (c >= t), pred, np.nan)[truth], g[truth])
    model.train()
    table = {b: {str(k): v.result() for k, v in sums[b].items()} for b in BANDS}
    rules = {}
    for b in BANDS:
        raw = table[b]["raw"]
        best, best_cov = "raw", raw["coverage"] or 0.0
        if raw["pixels"] and raw["absrel"] is not None:
            for t in THRESHOLDS:
                m = table[b][str(t)]
                if m["absrel"] is not None and m["absrel"] <= raw["absrel"] and m["coverage"] > best_cov:
                    best, best_cov = t, m["coverage"]
        rules[b] = best
    log("band rules (validation): " + ", ".join(f"{b}: {v}" for b, v in rules.items()))
    return {"band_rules": rules, "table": table}


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, choices=("paper-depth", "paper-stereo", "ours"))
    p.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="middlebury2014 (the data set, companion data fetch), a Middlebury 2014 folder, "
                        "simulator .npz folder, or sim:room,corridor (repeatable)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--steps", type=int, default=50, help="batches per epoch")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", default="160x224", help="crop HxW")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--per-scene", type=int, default=6, help="low-light pairs per Middlebury scene")
    p.add_argument("--lux", default="0.5,30", help="illumination range MIN,MAX (log-uniform)")
    p.add_argument("--out", default=None, help="weights file (default models/<model>.pt); its folder gets "
                                               "the model card and the manifest entry")
    p.add_argument("--resume", default=None, metavar="CKPT")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-ship", action="store_true", help="do not update the manifest / model card")


def _parse_pair(text: str, sep: str, name: str, typ=float):
    try:
        a, b = (typ(v) for v in text.split(sep))
    except ValueError as exc:
        raise ConfigError(f"{name} '{text}': expected A{sep}B") from exc
    return a, b


def train(args: argparse.Namespace, log=print) -> dict:
    """The whole run; returns the summary written into the model card."""
    import torch
    from tqdm import tqdm
    from ..enhance import pick_device
    from ..enhance.models import ARCHITECTURES
    from ..enhance.weights import read_manifest, save_weights, shipped_dir, write_manifest
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    device = pick_device(args.device)
    crop = _parse_pair(args.crop, "x", "--crop", int)
    lux = _parse_pair(args.lux, ",", "--lux")
    if args.epochs < 1 or args.steps < 1 or args.batch < 1:
        raise ConfigError("--epochs, --steps and --batch must be >= 1")
    out = Path(args.out) if args.out else shipped_dir() / f"{args.model}.pt"
    ckpt_path = out.with_suffix(".ckpt")
    if args.resume and not Path(args.resume).is_file():    # before the minute of rendering, not after
        raise ModelError(f"checkpoint '{args.resume}' does not exist")
    t0 = time.time()
    train_data, val_data = build_data(args.data, args.seed, args.per_scene, lux, 0.2, log)
    log(f"{len(train_data.depth)} training / {len(val_data.depth)} validation images "
        f"({time.time() - t0:.0f} s to prepare)")
    torch.manual_seed(args.seed)
    model = ARCHITECTURES[args.model]().to(device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    start, history = 0, []
    if args.resume:
        try:
            ck = torch.load(args.resume, map_location=device, weights_only=True)
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optim"])
        except Exception as exc:
            raise ModelError(f"checkpoint '{args.resume}' cannot be resumed for '{args.model}': {exc}") from exc
        if ck.get("arch") != args.model:
            raise ModelError(f"checkpoint '{args.resume}' is for '{ck.get('arch')}', not '{args.model}'")
        start, history = int(ck["epoch"]), list(json.loads(ck["history"]))
    model.train()
    for epoch in range(start, args.epochs):
        rng = np.random.default_rng([args.seed, epoch])
        losses = []
        bar = tqdm(range(args.steps), desc=f"{args.model} epoch {epoch + 1}/{args.epochs}", leave=False,
                   file=sys.stderr, disable=None)
        for step in bar:
            # Learning rate decays 10 % per epoch: a function of the epoch alone, so a run stopped
            # and resumed with a larger --epochs follows the same path as an uninterrupted one.
            for gparam in opt.param_groups:
                gparam["lr"] = args.lr * 0.9 ** epoch
            batch = [torch.from_numpy(a).to(device) for a in random_batch(train_data, rng, args.batch, crop)]
            loss = loss_fn(args.model, model, *batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-10:]):.4f}")
        val = validate(args.model, model, val_data, device)
        history.append({"epoch": epoch + 1, "train_loss": float(np.mean(losses)), **val})
        log(f"epoch {epoch + 1}: loss {np.mean(losses):.4f}  val absrel {val['absrel']:.4f} coverage "
            f"{val['coverage']:.3f} (raw {val['raw_absrel']:.4f} / {val['raw_coverage']:.3f})")
        ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"arch": args.model, "model": model.state_dict(), "optim": opt.state_dict(),
                    "epoch": epoch + 1, "history": json.dumps(history)}, ckpt_path)
    calib = calibrate_bands(args.model, model, val_data, device, log) if args.model == "ours" else None
    model = model.cpu().eval()
    summary = {"model": args.model, "epochs": args.epochs, "seed": args.seed, "steps_per_epoch": args.steps,
               "batch": args.batch, "crop": args.crop, "lr": args.lr, "lux": list(lux), "data": args.data,
               "per_scene": args.per_scene, "device": str(device),
               "train_images": len(train_data.depth), "val_images": len(val_data.depth),
               "train_names": sorted(set(train_data.names))[:40], "val_names": sorted(set(val_data.names))[:40],
               "history": history, "train_time_s": round(time.time() - t0, 1),
               "parameters": int(sum(p.numel() for p in model.parameters())),
               "calibration": calib}
    # Only deterministic facts go into the weights file, so the same seed gives the same sha256.
    stored = {k: v for k, v in summary.items() if k not in ("train_time_s",)}
    sha = save_weights(model, args.model, out, {"summary": json.dumps(stored, sort_keys=True)})
    summary["sha256"] = sha
    summary["file"] = out.name
    if not args.no_ship:
        try:
            manifest = read_manifest(out.parent)
        except ModelError:
            manifest = {"models": {}}
        manifest["models"][args.model] = {"file": out.name, "sha256": sha, "arch": args.model,
                                          "epochs": args.epochs, "seed": args.seed,
                                          "val": history[-1] if history else None}
        if calib is not None:
            manifest["models"][args.model]["band_rules"] = calib["band_rules"]
        write_manifest(out.parent, manifest)
        card = out.parent / f"{args.model}.md"
        card.write_text(model_card(summary, args) + _hand_notes(card))
    log(f"wrote {out} (sha256 {sha})")
    return summary


NOTES_HEADING = "## Notes"


def _hand_notes(card: Path) -> str:
    """The card's hand-written ``## Notes`` section (to its end), kept when a retrain rewrites the card."""
    try:
        text = card.read_text(encoding="utf-8")
    except OSError:
        return ""
    at = text.find("\n" + NOTES_HEADING + "\n")
    return "\n" + text[at + 1:].rstrip("\n") + "\n" if at >= 0 else ""


def model_card(summary: dict, args) -> str:
    last = summary["history"][-1] if summary["history"] else {}
    cmd = "companion train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""
    lines = [f"# Model card: `{summary['model']}`", "",
             f"- file: `{summary['file']}`, sha256 `{summary['sha256']}`",
             f"- parameters: {summary['parameters']}",
             f"- produced by: `nice -n 10 {cmd}`" if cmd else "- produced by: companion.commands.train.train()",
             f"- epochs: {summary['epochs']} x {summary['steps_per_epoch']} batches of {summary['batch']} crops "
             f"{summary['crop']}, Adam lr {summary['lr']} (x0.9 per epoch), seed {summary['seed']}, "
             f"device {summary['device']}, {summary['train_time_s']} s",
             f"- data: {', '.join(summary['data'])}; illumination log-uniform {summary['lux'][0]:g}–"
             f"{summary['lux'][1]:g} lux; {summary['per_scene']} low-light pairs per Middlebury scene "
             "(Middlebury TEST scenes are never used)",
             f"- split 80/20 by scene: {summary['train_images']} training images, {summary['val_images']} "
             f"validation images; validation: {', '.join(summary['val_names'][:12])}", "",
             "## Validation metrics (full images, confidence threshold 0.5)", "",
             "| epoch | train loss | AbsRel | coverage | raw AbsRel | raw coverage |",
             "| --- | --- | --- | --- | --- | --- |"]
    for h in summary["history"]:
        lines.append(f"| {h['epoch']} | {h['train_loss']:.4f} | {h['absrel']:.4f} | {h['coverage']:.3f} | "
                     f"{h['raw_absrel']:.4f} | {h['raw_coverage']:.3f} |")
    calib = summary.get("calibration")
    if calib:
        from ..evaluation.metrics import BANDS
        lines += ["", "## Output rules per distance band, calibrated on the validation images", "",
                  "Per band (by output depth): a confidence threshold, or `raw` = the measurements unchanged. "
                  "A threshold is used only where, on validation, it had AbsRel <= raw and coverage >= raw "
                  "(the one with most coverage); otherwise `raw`. Chosen: "
                  + ", ".join(f"{b}: **{v}**" for b, v in calib["band_rules"].items()), "",
                  "| candidate | " + " | ".join(f"AbsRel / cov. {b}" for b in BANDS) + " |",
                  "| --- " * (len(BANDS) + 1) + "|"]

        def cell(m):
            return "–" if m["absrel"] is None else f"{m['absrel']:.4f} / {100 * m['coverage']:.1f} %"
        for cand in calib["table"][next(iter(BANDS))]:
            lines.append(f"| {cand} | " + " | ".join(cell(calib["table"][b][cand]) for b in BANDS) + " |")
    lines += ["", f"Final: AbsRel {last.get('absrel', float('nan')):.4f}, coverage "
                  f"{last.get('coverage', float('nan')):.3f} on validation. Test-scene results: docs/results.md.",
              ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..enhance.torch_opt import require_torch
    require_torch("train")   # before minutes of data generation, not after
    train(args)
    return 0
