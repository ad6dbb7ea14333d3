"""The evaluation's text: the summary lines, the markdown tables and docs/results.md."""

from __future__ import annotations

import numpy as np

from .metrics import BANDS, compare_draws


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


def summary_lines(spec: str, light: str, results: list[dict]) -> list[str]:
    """What ``companion eval`` prints for one --data value: each enhancer's bands and sectors, then (with
    --draws) each against the reference enhancers over the draws."""
    lines = [f"== {spec} ({light})"]
    for r in results:
        bands = ", ".join(f"{k}: AbsRel {_fmt(v['absrel'])} cov {_fmt(v['coverage'], pct=True)}%"
                          for k, v in r["bands"].items() if v["pixels"])
        s = r["sectors"]
        lines.append(f"{r['model']:>13}  {bands}  | sectors err {_fmt(s['mean_error_cm'], 1)} cm, dangerous "
                     f"{_fmt(s['dangerous_rate'], pct=True)}%, false {_fmt(s['false_obstacle_rate'], pct=True)}%, "
                     f"phantom {_fmt(s.get('phantom_rate'), pct=True)}%")
    for name, ref, cells in draws_rows(results):
        lines.append(f"{name:>13}  against {ref}, draws won and pooled AbsRel difference: "
                     + "; ".join(f"{b}: {c}" for b, c in zip(BANDS, cells)))
    return lines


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
