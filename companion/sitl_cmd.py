"""``companion sitl``: the companion against a simulated world, no hardware.

Without ``--mavlink`` a scripted fake autopilot (sitl.fake_autopilot) listens
on a free UDP port on 127.0.0.1 and the companion sends to it with real
pymavlink encoding; the fake judges every message against what ArduPilot or
PX4 would do with it. With ``--mavlink URL`` the companion talks to any
endpoint instead (an ArduPilot/PX4 SITL, MAVProxy, a Pixhawk).

With ``--scenario NAME`` a closed-loop scenario runs in simulated time
(sitl.scenarios) and prints its outcome.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
from pathlib import Path

from .daemon import add_common_arguments, build, config_from_args, open_recorder, status_line
from .errors import ConfigError


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.split("\n\n", 1)[1].replace("``", "'")
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    add_common_arguments(p)
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="flavour of the built-in fake autopilot (default ardupilot)")
    p.add_argument("--scenario", metavar="NAME", help="closed-loop scenario: approach-wall, corridor, screen, "
                   "dropout")
    p.add_argument("--world", choices=("simple", "room", "corridor", "yard", "screen"),
                   help="simulated scene for the real-time run (camera.sim_scene; default simple: an analytic "
                        "moving scene at camera rate; the others render and stereo-match a low-light ZED, "
                        "a few frames per second on a laptop CPU)")
    p.add_argument("--light", type=float, metavar="LUX", help="scene illumination (camera.sim_light_lux) "
                   "for --world or --scenario")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulation")
    p.add_argument("--check", action="store_true",
                   help="exit 1 on a contract violation or (with --scenario) a collision")
    p.add_argument("--json", metavar="OUT", help="write the outcome as JSON")
    p.add_argument("--quiet", action="store_true", help="no live status line")


def _write_json(path: str | None, data: dict) -> None:
    if path:
        Path(path).write_text(json.dumps(data, indent=2, default=str) + "\n")


def run(args) -> int:
    if args.scenario:
        return _run_scenario(args)
    duration_s = 20.0 if args.duration is None else args.duration
    if duration_s <= 0:
        raise ConfigError(f"--duration {duration_s}: must be positive")
    fake = None
    base = {"camera.source": "sim", "rangefinder.source": "sim"}
    if args.world:
        base["camera.sim_scene"] = args.world
        base["camera.fps"] = 15
    if args.light is not None:
        base["camera.sim_light_lux"] = args.light
    if not args.mavlink:
        from sitl.fake_autopilot import FakeAutopilot
        port = _free_udp_port()
        fake = FakeAutopilot(url=f"udpin:127.0.0.1:{port}", flavour=args.autopilot)
        fake.start()
        base["link.url"] = f"udpout:127.0.0.1:{port}"
    cfg = config_from_args(args, base)
    recorder = open_recorder(cfg, sys.argv, "sitl")
    daemon = build(cfg, recorder=recorder, mode="sitl")
    if not args.quiet:
        daemon.status_line = status_line
    print(f"companion sitl: {cfg.link.url} -> "
          f"{'fake ' + args.autopilot + ' autopilot' if fake else 'external endpoint'}, "
          f"enhancer {cfg.enhancer.name}, {duration_s:g} s")
    try:
        daemon.run(duration_s)
    finally:
        judged = fake.stop() if fake is not None else None
    print()
    summary = {"companion": daemon.summary()}
    if fake is not None:
        summary["autopilot"] = fake.summary()
    if recorder is not None:
        summary["run_dir"] = str(recorder.path)
    _print_summary(summary)
    _write_json(args.json, summary)
    violations = summary.get("autopilot", {}).get("violations", [])
    del judged
    return 1 if args.check and violations else 0


def _print_summary(summary: dict) -> None:
    c = summary["companion"]
    print("companion:")
    for k, v in c.items():
        print(f"  {k:24s} {v}")
    a = summary.get("autopilot")
    if a:
        print("fake autopilot:")
        for k, v in a.items():
            if k == "violations":
                continue
            print(f"  {k:24s} {v}")
        v = a.get("violations", [])
        print(f"  {'violations':24s} {len(v)}" + "".join(f"\n    - {x}" for x in v[:20]))
    if "run_dir" in summary:
        print(f"run recorded in {summary['run_dir']}")


def _run_scenario(args) -> int:
    from sitl.scenarios import run_scenario
    cfg = config_from_args(args, {"camera.source": "sim", "rangefinder.source": "sim"})
    outcome = run_scenario(args.scenario, light_lux=args.light, enhancer=cfg.enhancer.name,
                           autopilot=args.autopilot, seed=args.seed, duration_s=args.duration, cfg=cfg)
    line = (f"scenario {outcome['scenario']}: {'COLLIDED' if outcome['collided'] else 'no collision'}, "
            f"min clearance {outcome['min_clearance_m']:.2f} m, light {outcome['light_lux']} lux, "
            f"enhancer {outcome['enhancer']}, {len(outcome['violations'])} contract violations")
    print(line)
    _write_json(args.json, outcome)
    if args.check and (outcome["collided"] or outcome["violations"]):
        return 1
    return 0
