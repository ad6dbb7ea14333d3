"""The bench's text report."""

from __future__ import annotations

import numpy as np


def _f(v, fmt="{:.2f}"):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def _ahead_line(ahead: dict | None) -> str:
    if not ahead:
        return "  geometry tables built ahead: -"
    if ahead["where"] == "process":
        return (f"  geometry tables built ahead in process {ahead['pid']} (its RSS "
                f"{_f(ahead['rss_mb'], '{:.0f}')} MiB, not in the daemon's below)")
    return f"  geometry tables built ahead: {ahead['where']}"


def table(res: dict) -> str:
    env, s = res["env"], res["summary"]
    lines = [f"companion bench  {res['resolution']}  CPU {env['cpu']} ({env['cores']} cores, torch threads "
             f"{env['torch_threads']}, bf16 hardware {env['bf16_hardware']})  commit {env['git_commit']}"
             f"{' (dirty)' if env['git_dirty'] else ''}  load {env['load_1min_start']} -> {env.get('load_1min_end')}",
             f"allocator: {env.get('allocator')}"]
    hs0, hs1 = env.get("host_speed_start"), env.get("host_speed_end")
    if hs0 and hs1:
        lines.append(f"host speed (fixed workload, median ms; lower is faster): numpy {hs0['numpy_ms']['p50']:.2f} -> "
                     f"{hs1['numpy_ms']['p50']:.2f}, python {hs0['python_ms']['p50']:.2f} -> {hs1['python_ms']['p50']:.2f}")
        slow = max(hs1[k]["p50"] / hs0[k]["p50"] for k in ("numpy_ms", "python_ms"))
        fast = min(hs1[k]["p50"] / hs0[k]["p50"] for k in ("numpy_ms", "python_ms"))
        if slow > 1.25 or fast < 0.8:
            lines.append("WARNING: the host's own speed changed by more than 25 % during the run (the fixed "
                         "workload above): its figures straddle a faster and a slower spell")
    lines.append("")
    load = env["load_1min_start"]      # before the bench itself loads the CPU
    if env["cores"] and load > env["cores"] / 2:
        lines += [f"WARNING: load average {load:.1f} on {env['cores']} cores before the bench started: other "
                  f"processes shared the CPU, so these times are not representative (docs/performance.md)", ""]
    full = res.get("full")
    if full:
        lines += [f"full path (real daemon, UDP to fake autopilot, enhancer '{full['enhancer']}'"
                  f"{', backend ' + full['backend']['chosen'] if full.get('backend') else ''}"
                  f"{', hovering: ' + str(full['frames_still']) + ' of ' + str(full['frames']) + ' frames still' if full.get('hover') else ''}), "
                  f"{full['measured_s']:.1f} s after {full['warmup_s']:.0f} s warm-up:",
                  f"  frames/s {_f(full['fps'], '{:.1f}')} (source {full['target_fps']:.0f}), OBSTACLE_DISTANCE "
                  f"{_f(full['obstacle_distance_hz'], '{:.1f}')} Hz, dropped {full['frames_dropped']}",
                  f"  HEARTBEAT {_f(full['heartbeat']['rate_hz'])} Hz (max gap {_f(full['heartbeat']['max_gap_ms'], '{:.0f}')}"
                  f" ms), DISTANCE_SENSOR {_f(full['distance_sensor']['rate_hz'], '{:.1f}')} Hz (max gap "
                  f"{_f(full['distance_sensor']['max_gap_ms'], '{:.0f}')} ms)",
                  _ahead_line(full.get("tables_ahead")),
                  f"  RSS {_f(full['rss_mb_start'], '{:.1f}')} -> {_f(full['rss_mb_end'], '{:.1f}')} MiB, growth "
                  f"{_f(full['rss_growth_mb'])} MiB ({_f(full['rss_per_frame_bytes'], '{:.1f}')} B/frame)",
                  "", f"  {'stage':18s} {'p50 ms':>8s} {'p99 ms':>8s} {'IQR ms':>8s} {'max ms':>8s}"]
        for name, st in full["stages"].items():
            lines.append(f"  {name:18s} {_f(st['p50_ms']):>8s} {_f(st['p99_ms']):>8s} {_f(st['iqr_ms']):>8s} "
                         f"{_f(st['max_ms']):>8s}")
        if full.get("note"):
            lines.append(f"  note: {full['note']}")
        lines.append("")
    m = res.get("model")
    if m:
        lines += [f"paper-depth at {res['resolution']} ({m['weights']}):",
                  f"  eager fp32 {_f(m['eager']['p50_ms'])} ms (p99 {_f(m['eager']['p99_ms'])}), "
                  f"{m['backend']} {_f(m['fast']['p50_ms'])} ms (p99 {_f(m['fast']['p99_ms'])}): x{_f(m['speedup'])}, "
                  f"max depth difference {_f(m['max_error_cm'], '{:.3f}')} cm over {m['error_frames']} frames",
                  f"  CPU time per call (all threads): eager {_f(m['eager_cpu']['p50_ms'])} ms, {m['backend']} "
                  f"{_f(m['fast_cpu']['p50_ms'])} ms: x{_f(m['speedup_cpu_time'])}; other backends' largest "
                  f"difference: " + ", ".join(f"{k} {v:.3f} cm" for k, v in m["max_error_cm_by_backend"].items()),
                  f"  whole enhance(): eager {_f(m['enhance_eager']['p50_ms'])} ms, {m['backend']} "
                  f"{_f(m['enhance_fast']['p50_ms'])} ms: x{_f(m['enhance_speedup'])}"]
        r = m.get("roofline")
        if r:
            lines.append(f"  fp32 ceiling: {_f(r['model_gflop'], '{:.3f}')} GFLOP a frame; this CPU's sgemm peak "
                         f"{_f(r['peak_gflops'], '{:.1f}')} GFLOP/s ({r['peak']['threads']} threads) -> at least "
                         f"{_f(r['floor_ms'])} ms for any direct fp32 convolution, so at most x{_f(r['speedup_bound'])} "
                         f"over eager's fastest call ({_f(r['eager_gflops'], '{:.1f}')} GFLOP/s); {m['backend']}'s "
                         f"fastest runs at {_f(r['fast_gflops'], '{:.1f}')} GFLOP/s, "
                         f"{100 * r['fast_share_of_peak']:.0f} % of that peak")
        lines.append("")
    g = res.get("geometry")
    if g:
        lines += [f"geometry over {g['pixels']} pixels: {_f(g['geometry']['p50_ms'])} ms median "
                  f"(p99 {_f(g['geometry']['p99_ms'])}) with the attitude unchanged; "
                  f"{_f(g['geometry_new_attitude']['p50_ms'])} ms (p99 {_f(g['geometry_new_attitude']['p99_ms'])}) "
                  f"with a new attitude every frame, as in flight; band loop {_f(g['band_loop']['p50_ms'])} ms "
                  f"(p99 {_f(g['band_loop']['p99_ms'])})", ""]
    u = res.get("uvc")
    if u:
        if "error" in u:
            lines += [f"uvc matcher: {u['error']}", ""]
        else:
            lines.append(f"uvc stereo matcher at 640x360, Middlebury TRAIN ({len(u['scenes'])} scenes):")
            for label, v in u["variants"].items():
                lines.append(f"  {label:14s} {v['matcher']} {v['num_disparities']} disp, block {v['block_size']}: "
                             f"{_f(v['fps'], '{:.1f}')} fps ({_f(v['time']['p50_ms'])} ms), coverage "
                             f"{100 * v['coverage']:.1f} %, EPE {_f(v['epe_px'])} px, bad-2px {100 * v['bad2']:.1f} %, "
                             f"inliers' median error {_f(v['inlier_median_px'], '{:.3f}')} px, sub-pixel bias "
                             f"{_f(v['subpixel_bias_px'], '{:.3f}')} px")
            lines.append("  (inliers: errors under 2 px; sub-pixel bias: the largest median error over bins of the "
                         "true disparity's fractional part)")
            lines.append(f"  (ground truth within the search range: "
                         f"{100 * u['variants']['default']['gt_within_search_range']:.0f} % of pixels)")
            lines.append("")
    fus = res.get("fusion")
    if fus:
        lines.append(f"fusion with the ground in view ({fus['scene']}, {fus['frames']} frames x {fus['passes']}):")
        rated = fus.get("rated") or {}
        for lux, v in fus["lux"].items():
            lines.append(f"  {lux:>5s} lux: {_f(v['p50_ms'])} ms median (p99 {_f(v['p99_ms'])}), ground fitted on "
                         f"{100 * v['fitted_share']:.0f} % of frames, {100 * v['measured_share']:.0f} % of pixels with depth")
            if v.get("rated"):
                r = v["rated"]
                lines.append(f"             at {_f(rated.get('fps'), '{:.0f}')} frames/s with fusion.fit_hz = "
                             f"{_f(rated.get('fit_hz'), '{:g}')}: {_f(r['mean_ms'])} ms mean, {_f(r['p50_ms'])} "
                             f"median (p99 {_f(r['p99_ms'])}), fitted on {100 * r['fitted_share']:.0f} % of frames")
            if v.get("path"):
                w = v["path"]
                lines.append(f"             whole Pipeline.on_frame (fusion.fit_hz = 0): {_f(w['p50_ms'])} ms median "
                             f"(p99 {_f(w['p99_ms'])}), {_f(w['fps'], '{:.0f}')} frames/s")
        lines.append("")
    lines.append("headline: " + ", ".join(f"{k} {_f(v) if isinstance(v, float) else v}" for k, v in s.items()
                                         if k not in ("stages", "cpu")))
    return "\n".join(lines)
