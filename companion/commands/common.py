"""The arguments and configuration that the daemon's commands (``run``, ``sitl``) share."""

from __future__ import annotations

import argparse

from ..config import Config, load_config, parse_override


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML configuration file (see docs/config.md)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help="override one configuration key (repeatable)")
    p.add_argument("--mavlink", metavar="URL", help="override link.url: /dev/ttyTHS0,921600, "
                   "udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT")
    p.add_argument("--enhancer", metavar="NAME", help="override enhancer.name")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--no-log", action="store_true", help="do not record this run")


def config_from_args(args, base: dict | None = None) -> Config:
    overrides = dict(base or {})
    for text in args.set:
        key, value = parse_override(text)
        overrides[key] = value
    if getattr(args, "mavlink", None):
        overrides["link.url"] = args.mavlink
    if getattr(args, "enhancer", None):
        overrides["enhancer.name"] = args.enhancer
    if getattr(args, "no_log", False):
        overrides["log.enabled"] = False
    return load_config(getattr(args, "config", None), overrides)
