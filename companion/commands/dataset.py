"""``companion dataset``: simulated low-light / ground-truth training pairs (``sitl.dataset`` renders them)."""

from __future__ import annotations

import argparse

from sitl.dataset import generate

from ..errors import ConfigError


def configure_parser(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    g = sub.add_parser("generate", help="write simulated low-light / ground-truth pairs as .npz")
    g.add_argument("--out", required=True, metavar="DIR", help="output folder")
    g.add_argument("--frames", type=int, default=100, metavar="N", help="number of samples (default 100)")
    g.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    g.add_argument("--scenes", default="room,corridor,yard,screen", help="comma-separated built-in scenes")
    g.add_argument("--lux", default="0.1,30", metavar="LO,HI", help="light range, log-uniform (default 0.1,30)")
    g.add_argument("--resolution", default="640x360", help="640x360, vga, hd720 or WxH")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    if getattr(args, "action", None) != "generate":
        raise ConfigError("say what to do: 'companion dataset generate --out DIR --frames N --seed S'")
    try:
        lo, hi = (float(x) for x in args.lux.split(","))
    except ValueError as exc:
        raise ConfigError(f"--lux {args.lux!r}: expected LO,HI in lux") from exc
    scenes = tuple(s.strip() for s in args.scenes.split(",") if s.strip())
    out = generate(args.out, args.frames, args.seed, scenes, (lo, hi), args.resolution,
                   progress=not args.no_progress)
    print(f"companion dataset: {args.frames} samples in {out}")
    return 0
