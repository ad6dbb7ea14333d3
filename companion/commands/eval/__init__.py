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

Metrics: ``companion.evaluation.metrics``; the simulated and real sequences and the run over them:
``companion.commands.eval.scoring``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from ...errors import ConfigError, DataError
from ...evaluation.figures import write_screen_plot
from ...evaluation.tables import results_markdown, summary_lines
from .scoring import evaluate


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
    from ...config import EnhancerConfig
    from ...enhance import default_name, enhancer_names
    from ...enhance.torch_opt import set_num_threads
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
        from ...enhance.data import is_sim_dataset
        light = "its own light levels" if is_sim_dataset(spec) else f"{args.light:g} lux"
        print("\n".join(summary_lines(spec, light, results)))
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


def _command() -> str:
    import shlex
    import sys
    return "companion eval " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""


