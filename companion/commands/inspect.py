"""``companion inspect``: what did the companion see, what did it send, when did it go stale?

Works on our run folders (``mavlink.tlog`` + ``events.jsonl`` + ``pipeline.jsonl`` + ``run.json``)
and on any ``.tlog`` a ground station wrote (MAVProxy, Mission Planner, QGroundControl,
pymavlink's ``setup_logfile``).

Structure (``companion.logs``): ``tlog.read_tlog`` (bytes -> records), ``summary.summarize`` (records
-> a plain dict, the ``--json`` output), ``summary.format_summary`` (dict -> text), ``plots.write_plots``
(records -> PNGs). All times in the summary are seconds from the first record.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from ..errors import LogError
from ..logs.plots import write_plots
from ..logs.summary import format_summary, summarize
from ..logs.tlog import load
from ..recorder import TLOG_NAME


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Summarise a run folder or any MAVLink telemetry log (.tlog): messages and rates per "
                     "component, gaps, heartbeat losses, OBSTACLE_DISTANCE per sector, DISTANCE_SENSOR, "
                     "latencies and health changes. See docs/logs.md.")
    p.add_argument("path", metavar="PATH", help="a run folder (runs/<time>-<mode>) or a .tlog file")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--json", metavar="OUT", help="write the summary as JSON to OUT ('-' = stdout)")
    p.add_argument("--at", type=float, metavar="S", help="moment of the polar figure, seconds from log start "
                   "(default: the nearest obstacle)")
    p.add_argument("--gap", type=float, default=0.5, metavar="S", help="report silences longer than S (0.5)")
    p.add_argument("--heartbeat-timeout", type=float, default=2.0, metavar="S",
                   help="a heartbeat silence longer than S counts as a loss (2.0)")
    p.add_argument("--strict", action="store_true", help="fail on any damage instead of warning")


def run(args) -> int:
    try:
        return _run(args)
    except BrokenPipeError:  # `companion inspect ... | head`: the reader left, not an error
        sys.stdout = open(os.devnull, "w")
        return 0


def _json_safe(x):
    """NaN / inf become null: the output must be strict JSON for other tools."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return _json_safe(x.item())
    return x


def _run(args) -> int:
    log, run_dir = load(args.path, args.strict)
    summary = _json_safe(summarize(log, run_dir, args.gap, args.heartbeat_timeout))
    if args.json == "-":
        json.dump(summary, sys.stdout, indent=1, allow_nan=False, default=str)
        print()
    else:
        print(format_summary(summary, args.gap, args.heartbeat_timeout))
        if args.json:
            try:
                Path(args.json).write_text(json.dumps(summary, indent=1, allow_nan=False, default=str) + "\n",
                                           encoding="utf-8")
            except OSError as exc:
                raise LogError(f"cannot write '{args.json}': {exc.strerror}") from exc
            print(f"\njson      {args.json}")
    if args.plots:
        if log is None:
            raise LogError(f"'{args.path}' has no MAVLink packets to plot (empty {TLOG_NAME})")
        for path in write_plots(log, args.plots, args.at):
            print(f"figure    {path}", file=sys.stderr if args.json == "-" else sys.stdout)
    return 0
