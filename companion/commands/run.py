"""``companion run``: the onboard daemon (the daemon itself is ``companion.daemon``)."""

from __future__ import annotations

import argparse
import os
import signal
import sys

from ..daemon import SystemdNotifier, build, open_recorder, status_line
from .common import add_common_arguments, config_from_args


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("The onboard daemon. Reads the camera and the laser named in the configuration and "
                     "talks MAVLink 2 to the autopilot (default /dev/ttyTHS0,921600). Stops on SIGINT or "
                     "SIGTERM, flushing its run log.")
    add_common_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no live status line")


def run(args) -> int:
    cfg = config_from_args(args)
    recorder = open_recorder(cfg, sys.argv, "run")
    daemon = build(cfg, recorder=recorder)
    daemon.notifier = SystemdNotifier(os.environ.get("NOTIFY_SOCKET"))
    if not args.quiet:
        daemon.status_line = status_line
    signal.signal(signal.SIGTERM, daemon.request_stop)
    daemon.run(args.duration)
    print()
    for k, v in daemon.summary().items():
        print(f"{k:24s} {v}")
    return 0
