"""``companion bench``: is the per-frame path fast enough for the camera? Measured, not estimated.

Parts (docs/performance.md has the method and the latest figures):

full      the real daemon (``daemon.make_pipeline`` + ``Daemon`` + ``MavlinkLink``) over UDP on
          127.0.0.1 to the scripted fake autopilot, fed by a source that delivers pre-rendered
          simple-world frames at ``--fps`` (default 100), the fake reporting a slowly wobbling attitude
          as a hovering vehicle does: frames/s, frame-to-message latency (frame
          delivery -> OBSTACLE_DISTANCE written to the socket), per-stage times, RSS over the run, and the
          HEARTBEAT / DISTANCE_SENSOR rates and largest gaps as the fake autopilot receives them.
model     the study's depth model (``paper-depth``) at the bench resolution: plain eager fp32 and the
          backend ``companion.enhance.fast`` picks, side by side in this process (alternating calls),
          speed-up and the largest depth difference in cm; and the fp32 ceiling: the model's GFLOP, the
          CPU's measured sgemm peak, hence the largest speed-up a direct fp32 convolution could reach.
geometry  ``geometry.obstacle_distances_cm`` over every pixel with the attitude unchanged (per-pixel tables
          reused) and with a new attitude every frame (tables rebuilt, as in flight), and, in the same
          run, the common companion script's band loop (``geometry.band_loop_distances_cm``).
uvc       the uvc source's own stereo matcher (``companion.stereo``, configured as ``UvcSource`` does)
          at 640x360 on the Middlebury TRAIN scenes: frames/s, coverage and error against ground truth.
          The scenes are ``--middlebury DIR``, else the middlebury2014 set through the data resolver
          (companion/datasets.py); without them this part reports the fetch command and the rest runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ...errors import ConfigError
from .common import PrerenderedSource, bench_intrinsics, environment, host_speed, prerender, rss_mb, stats_ms
from .full import bench_full, resolve_enhancer
from .model import bench_model, conv_flop, fp32_peak_gflops, load_paper_depth, roofline
from .report import table
from .stages import (FIT_HZ_SHOWN, FUSION_LUX, bench_fusion, bench_geometry, bench_uvc, middlebury_640x360,
                     subpixel_bias, uvc_params)
from .suite import PARTS, RESOLUTIONS, flat_summary, run_bench

# The bench's API (tests, sitl.measure_sectors, export) beside the command.
__all__ = ["FIT_HZ_SHOWN", "FUSION_LUX", "PARTS", "RESOLUTIONS", "PrerenderedSource", "bench_full", "bench_fusion",
           "bench_geometry", "bench_intrinsics", "bench_model", "bench_uvc", "conv_flop", "environment",
           "flat_summary", "fp32_peak_gflops", "host_speed", "load_paper_depth", "middlebury_640x360", "prerender",
           "resolve_enhancer", "roofline", "rss_mb", "run_bench", "stats_ms", "subpixel_bias", "table", "uvc_params"]


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.description = ("Measure the per-frame path: the real daemon at 100 frames/s over UDP (frames/s, latency, "
                     "per-stage times, memory, heartbeat and DISTANCE_SENSOR rates), the depth model against "
                     "plain fp32, obstacle geometry against the band loop, and the uvc stereo matcher on "
                     "Middlebury. Method: docs/performance.md.")
    p.add_argument("--json", metavar="OUT", help="write every number to this JSON file")
    p.add_argument("--resolution", default="640x360", choices=list(RESOLUTIONS), help="frame size (default 640x360)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S",
                   help="seconds of full-path measurement after the warm-up (default 20; 600 for the 10-minute "
                        "memory run)")
    p.add_argument("--warmup", type=float, default=3.0, metavar="S", help="unmeasured seconds first (default 3)")
    p.add_argument("--fps", type=float, default=100.0, help="frames/s the simulated camera delivers (default 100)")
    p.add_argument("--enhancer", default="default", help="enhancer for the full path (default: the shipped default)")
    p.add_argument("--hover", action="store_true",
                   help="full path with the vehicle hovering: the fake sends LOCAL_POSITION_NED at 0 m/s, so "
                        "consensus runs its hover stage (enhancer.hover)")
    p.add_argument("--weights-dir", default="", metavar="DIR", help="model weights folder (default: models/)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    p.add_argument("--repeats", type=int, default=30, help="timed repeats for model/geometry/uvc (default 30)")
    p.add_argument("--middlebury", metavar="DIR",
                   help="Middlebury 2014 folder for the uvc matcher quality (TRAIN scenes only; default: the "
                        "middlebury2014 data set, `companion data fetch --set middlebury2014`)")
    p.add_argument("--threads", type=int, default=0, metavar="N",
                   help="torch intra-op threads (default: torch's own choice, one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def run(args) -> int:
    import sys
    parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    if args.duration <= 0 or args.warmup < 0:
        raise ConfigError("--duration must be > 0 and --warmup >= 0")

    def progress(text):
        print(f"\r{text}   ", end="", file=sys.stderr, flush=True)
    res = run_bench(args.resolution, args.duration, args.warmup, parts, args.enhancer, args.weights_dir,
                    args.fps, args.repeats, args.middlebury, None if args.quiet else progress,
                    hover=args.hover)
    if not args.quiet:
        print(file=sys.stderr)
    print(table(res))
    if args.json:
        try:
            out = {**res["summary"], **{k: v for k, v in res.items() if k != "summary"}}
            Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
        except OSError as exc:
            raise ConfigError(f"--json '{args.json}' cannot be written: {exc.strerror}") from exc
    return 0
