"""The ``companion`` command: a thin shell of subcommands.

Each subcommand lives in its own module of ``companion.commands``, exposing ``configure_parser(parser)``
and ``run(args) -> int``; modules are imported only when their command runs,
so ``companion --help`` stays fast and a missing optional library only
affects the command that needs it. User errors (``CompanionError``) become
one line on stderr and exit code 2 — no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .errors import CompanionError

# name -> (module, one-line help). Add a line here to add a command.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("companion.commands.run", "the onboard daemon: camera + laser -> MAVLink to the autopilot"),
    "sitl": ("companion.commands.sitl", "run the companion against a simulated world and a fake autopilot"),
    "config": ("companion.commands.config", "print the default configuration or the config reference"),
    "inspect": ("companion.commands.inspect", "summarise a run folder or any .tlog: tables, --plots, --json"),
    "replay": ("companion.commands.replay", "re-run the pipeline on a recorded run and compare its messages"),
    "train": ("companion.commands.train", "train a depth enhancer and ship its weights with a model card"),
    "eval": ("companion.commands.eval", "score depth enhancers against ground truth (Middlebury or simulated)"),
    "bench": ("companion.commands.bench", "measure the per-frame path: frames/s, latency, stages, memory, model speed-up"),
    "export": ("companion.commands.export", "export a learned enhancer to ONNX and check it gives the same depth"),
    "dataset": ("companion.commands.dataset", "generate simulated low-light / ground-truth training pairs (.npz)"),
    "data": ("companion.commands.data", "fetch the public real data sets (Middlebury, ZED samples) and list where they are"),
}
# Optional libraries a command may need, and the extra that installs each (pyproject.toml). A plain
# `pip install companion` (the daemon, e.g. on the Jetson's own Python) has none of them.
OPTIONAL = {
    "torch": ("PyTorch", "companion[train]"),
    "onnx": ("onnx", "companion[train]"),
    "onnxruntime": ("onnxruntime", "companion[learned]"),
}
# Commands that run the per-frame path: they get the same process settings as the daemon
# (companion/realtime.py), so the bench and the simulator measure what flies.
FRAME_LOOP_COMMANDS = {"run", "sitl", "replay", "eval", "bench"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Configure only the chosen command's parser (imports stay lazy).
    full = argparse.ArgumentParser(
        prog="companion",
        description="Low-light stereo obstacle avoidance for ArduPilot and PX4: ZED 2 depth, enhanced "
                    "and fused with a LIDAR-Lite, sent as MAVLink OBSTACLE_DISTANCE and DISTANCE_SENSOR.")
    sub = full.add_subparsers(dest="command", metavar="COMMAND")
    chosen = argv[0] if argv and argv[0] in COMMANDS else None
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if name == chosen:
            try:
                importlib.import_module(module).configure_parser(p)
            except ModuleNotFoundError as exc:
                return _missing(name, exc)
    args = full.parse_args(argv)
    if args.command is None:
        full.print_help()
        return 2
    if args.command in FRAME_LOOP_COMMANDS:
        from .realtime import keep_freed_memory
        keep_freed_memory()
    try:
        code = int(importlib.import_module(args._module).run(args) or 0)
        sys.stdout.flush()                   # here, where a closed pipe is caught, not at exit
        return code
    except CompanionError as exc:
        print(f"companion {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        return _missing(args.command, exc)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (`companion inspect RUN | head`): not an error; keep Python's exit-time
        # flush of stdout from raising again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _missing(command: str, exc: ModuleNotFoundError) -> int:
    """One line naming the extra for an optional library; anything else missing is a real bug."""
    top = (exc.name or "").split(".")[0]
    if top not in OPTIONAL:
        raise exc
    what, extra = OPTIONAL[top]
    print(f"companion {command}: error: needs {what}, which is not installed: pip install '{extra}' "
          f"(on a Jetson, NVIDIA's wheel for your JetPack: docs/hardware.md)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
