"""The measurements behind ``companion bench``: is the per-frame path fast enough for the camera?
Measured, not estimated.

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

from .common import PrerenderedSource, bench_intrinsics, environment, host_speed, prerender, rss_mb, stats_ms
from .full import bench_full, resolve_enhancer
from .model import bench_model, conv_flop, fp32_peak_gflops, load_paper_depth, roofline
from .report import table
from .stages import (FIT_HZ_SHOWN, FUSION_LUX, bench_fusion, bench_geometry, bench_uvc, middlebury_640x360,
                     subpixel_bias, uvc_params)
from .suite import PARTS, RESOLUTIONS, flat_summary, run_bench

__all__ = ["FIT_HZ_SHOWN", "FUSION_LUX", "PARTS", "RESOLUTIONS", "PrerenderedSource", "bench_full", "bench_fusion",
           "bench_geometry", "bench_intrinsics", "bench_model", "bench_uvc", "conv_flop", "environment",
           "flat_summary", "fp32_peak_gflops", "host_speed", "load_paper_depth", "middlebury_640x360", "prerender",
           "resolve_enhancer", "roofline", "rss_mb", "run_bench", "stats_ms", "subpixel_bias", "table", "uvc_params"]
