"""``companion replay RUN``: re-run the pipeline on a recorded run and compare its messages
(``companion.logs.replay``; docs/logs.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..logs.replay import check, format_report, parse_tolerance, recorded_config, replay_run, write_reference
from ..recorder import read_run_info


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Re-run the pipeline on a recorded run folder and compare the OBSTACLE_DISTANCE and "
                     "DISTANCE_SENSOR messages with the run's reference.json (or, without one, with what the "
                     "run sent). Exit 0 when identical within tolerance, 1 when different. See docs/logs.md.")
    p.add_argument("run_dir", metavar="RUN", help="a run folder (runs/<time>-<mode>)")
    p.add_argument("--bless", action="store_true",
                   help="write RUN/reference.json from this replay (with --ignore / --tolerance)")
    p.add_argument("--ignore", metavar="FIELD", action="append", default=[],
                   help="a message field not to compare, e.g. time_usec (repeatable)")
    p.add_argument("--tolerance", metavar="[FIELD=]X", action="append", default=[],
                   help="absolute tolerance for numeric fields: X for all, FIELD=X for one (repeatable)")
    p.add_argument("--log-dir", metavar="DIR", help="record the replay as a run folder here "
                   "(default: the recorded log.dir)")
    p.add_argument("--no-log", action="store_true", help="do not record the replay as a run folder")


def run(args) -> int:
    tolerance = parse_tolerance(args.tolerance)
    run_dir = Path(args.run_dir)
    record_to = None
    if not args.no_log:
        record_to = args.log_dir or recorded_config(read_run_info(run_dir), run_dir).log.dir
    result = replay_run(run_dir, record_to=record_to, argv=sys.argv)
    against, reports = check(result, set(args.ignore), tolerance)
    print(format_report(result, against, reports))
    if result.recorded_to is not None:
        print(f"recorded  {result.recorded_to}")
    if args.bless:
        path = write_reference(result, args.ignore, tolerance)
        print(f"blessed   {path}: {', '.join(f'{k} {len(v)}' for k, v in result.outputs.items())} messages")
        return 0
    return 0 if all(r.ok for r in reports) else 1
