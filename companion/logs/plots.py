"""Figures of a telemetry log: OBSTACLE_DISTANCE over time and at one moment, the rangefinder, message rates."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from ..errors import LogError
from .tlog import UINT16_MAX, Tlog, increment_deg, obstacle_matrix


def write_plots(log: Tlog, out_dir: str | Path, at_s: float | None = None, dpi: int = 90) -> list[Path]:
    """Write the figures that have data into out_dir; returns the paths written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create plot folder '{out}': {exc.strerror}") from exc
    written: list[Path] = []
    sources = Counter((s, c) for _t, s, c, _f in log.kept["OBSTACLE_DISTANCE"])
    if sources:
        (s, c), _n = sources.most_common(1)[0]
        t, d, last, maxd = obstacle_matrix(log, s, c)
        written.append(_plot_heatmap(plt, log, t, d, maxd, last, out / "obstacle_heatmap.png", dpi, s, c))
        written.append(_plot_polar(plt, log, t, d, maxd, last, out / "obstacle_polar.png", dpi, at_s, s, c))
    if log.kept["DISTANCE_SENSOR"]:
        written.append(_plot_range(plt, log, out / "rangefinder.png", dpi))
    written.append(_plot_rates(plt, log, out / "message_rates.png", dpi))
    return written


def _angles(last: dict, n: int) -> np.ndarray:
    return float(last.get("angle_offset", 0.0)) + np.arange(n) * increment_deg(last)


def _plot_heatmap(plt, log, t, d, maxd, last, path, dpi, s, c):
    rel = t - log.t0
    m = d.astype(float) / 100.0
    unknown = d == UINT16_MAX
    free = (~unknown) & (d > maxd[:, None])
    max_m = float(last["max_distance"]) / 100.0
    m[free] = max_m * 1.05                      # drawn in the 'over' colour
    m[unknown | (d == 0)] = np.nan              # drawn grey
    # Columns of at least one message interval, at most 1500 of them; each keeps the nearest
    # reading that fell into it (binning never hides an obstacle).
    span = float(rel[-1] - rel[0])
    med_dt = float(np.median(np.diff(rel))) if len(rel) > 1 else 1.0
    bin_s = max(span / 1500.0, med_dt, 1e-3)
    cols = int(span // bin_s) + 1
    edges = rel[0] + np.arange(cols + 1) * bin_s
    which = np.minimum(((rel - rel[0]) // bin_s).astype(int), cols - 1)
    grid = np.full((cols, m.shape[1]), np.nan)
    np.fmin.at(grid, which, m)                  # fmin ignores NaN: unknown only if all were unknown
    has = np.bincount(which, minlength=cols) > 0
    # A column without a message inherits the previous one, unless the silence it belongs to
    # lasts longer than a gap (0.5 s): only real silences are drawn as "no message".
    empty = np.zeros(cols, bool)
    k = 0
    while k < cols:
        if has[k]:
            k += 1
            continue
        j = k
        while j < cols and not has[j]:
            j += 1
        if (j - k + 1) * bin_s > 0.5 or k == 0:
            empty[k:j] = True
        else:
            grid[k:j] = grid[k - 1]
        k = j
    ang = _angles(last, m.shape[1])
    # Only the observed sectors' band of angles is interesting; others are always unknown.
    seen = ~np.isnan(grid).all(axis=0)
    lo, hi = (np.nonzero(seen)[0][[0, -1]] if seen.any() else (0, m.shape[1] - 1))
    lo, hi = max(lo - 2, 0), min(hi + 2, m.shape[1] - 1)
    cmap = plt.get_cmap("inferno").with_extremes(bad="0.8", over="#bfe3ff")
    fig, ax = plt.subplots(figsize=(8, 3.8))
    inc = increment_deg(last)
    from matplotlib.colors import LogNorm
    min_m = max(float(last["min_distance"]) / 100.0, 0.05)
    im = ax.imshow(grid[:, lo:hi + 1].T, aspect="auto", origin="lower", cmap=cmap,
                   norm=LogNorm(vmin=min_m, vmax=max_m), interpolation="nearest",
                   extent=(edges[0], edges[-1], ang[lo] - inc / 2, ang[hi] + inc / 2))
    # Silences (no message for longer than a gap) are hatched, not grey: silence is not
    # the same as "unknown" on the wire.
    k = 0
    while k < cols:
        if empty[k]:
            j = k
            while j + 1 < cols and empty[j + 1]:
                j += 1
            ax.axvspan(edges[k], edges[j + 1], facecolor="white", hatch="//", edgecolor="0.5", lw=0)
            k = j + 1
        else:
            k += 1
    cb = fig.colorbar(im, ax=ax, extend="max")
    ticks = [x for x in (0.3, 0.5, 1, 2, 3, 5, 10, 20, 50, 100, 200) if min_m <= x <= max_m]
    cb.set_ticks(ticks, labels=[f"{x:g}" for x in ticks])
    cb.minorticks_off()
    cb.set_label("nearest obstacle (m, log scale)")
    from matplotlib.patches import Patch
    ax.legend(handles=[Patch(color="0.8", label="unknown"), Patch(color="#bfe3ff", label="free"),
                       Patch(facecolor="white", hatch="//", edgecolor="0.5", label="no message")],
              loc="upper left", bbox_to_anchor=(0, -0.18), ncol=3, fontsize=8, frameon=False)
    ax.set_xlabel("time (s from log start)")
    ax.set_ylabel("sector angle (deg, + right)")
    ax.set_title(f"OBSTACLE_DISTANCE {s}/{c}: distance per sector over time")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _plot_polar(plt, log, t, d, maxd, last, path, dpi, at_s, s, c):
    rel = t - log.t0
    obstacle = (d != UINT16_MAX) & (d <= maxd[:, None]) & (d != 0)
    if at_s is None:
        # Default moment: the nearest obstacle of the whole log.
        near = np.where(obstacle, d, np.iinfo(np.int64).max).min(axis=1)
        k = int(np.argmin(near)) if obstacle.any() else len(rel) - 1
    else:
        k = int(np.argmin(np.abs(rel - at_s)))
    row = d[k]
    max_m = float(maxd[k]) / 100.0
    ang = np.radians(_angles(last, len(row)))
    width = np.radians(abs(increment_deg(last)) or 5.0)
    unk = row == UINT16_MAX
    free = (~unk) & (row > maxd[k])
    obs = ~(unk | free) & (row != 0)
    # Radius: enough to show this moment's obstacles well; free space is drawn to the edge.
    r_max = min(max_m, max(2.0, 1.3 * float(row[obs].max()) / 100.0)) if obs.any() else max_m
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)                  # clockwise: + angles to the right, as MAVLink
    from matplotlib.patches import Patch
    ax.bar(0, r_max, width=2 * np.pi, color="0.88", edgecolor="none")   # not covered / unknown
    ax.bar(ang[free], np.full(free.sum(), r_max), width=width, color="#bfe3ff", edgecolor="none")
    ax.bar(ang[obs], row[obs] / 100.0, width=width, color="#d62728", edgecolor="none")
    ax.set_ylim(0, r_max)
    ax.set_thetagrids(range(0, 360, 45), ["0 fwd", "45", "90 right", "135", "180", "-135", "-90 left", "-45"])
    ax.set_title(f"OBSTACLE_DISTANCE {s}/{c} at {rel[k]:.2f} s (radius {r_max:.1f} m)", pad=14)
    ax.legend(handles=[Patch(color="#d62728", label="obstacle"), Patch(color="#bfe3ff", label=f"free (< {max_m:g} m)"),
                       Patch(color="0.88", label="unknown / not covered")],
              loc="lower left", bbox_to_anchor=(-0.12, -0.14), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _plot_range(plt, log, path, dpi):
    groups: dict[tuple, list] = defaultdict(list)
    for t, s, c, f in log.kept["DISTANCE_SENSOR"]:
        groups[(s, c, f["id"], f["orientation"])].append((t - log.t0, f))
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for key, items in sorted(groups.items(), key=lambda kv: -len(kv[1]))[:6]:
        tt = np.array([x[0] for x in items])
        cur = np.array([x[1]["current_distance"] for x in items], dtype=float)
        lo = np.array([x[1]["min_distance"] for x in items])
        hi = np.array([x[1]["max_distance"] for x in items])
        q = np.array([x[1].get("signal_quality", 0) for x in items])
        bad = (cur < lo) | (cur > hi) | (q == 1)
        y = np.where(bad, np.nan, cur / 100.0)
        line, = ax.plot(tt, y, lw=1, label=f"{key[0]}/{key[1]} id {key[2]} orient {key[3]}")
        if bad.any():
            ax.plot(tt[bad], np.zeros(bad.sum()), "|", color=line.get_color(), ms=6)
    ax.set_xlabel("time (s from log start)")
    ax.set_ylabel("distance (m); ticks at 0 = invalid")
    ax.set_title("DISTANCE_SENSOR over time")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _plot_rates(plt, log, path, dpi):
    rel = log.t_unix_s - log.t0
    span = max(float(rel[-1]), 1e-3)
    bin_s = max(1.0, span / 300.0)
    edges = np.arange(0.0, span + bin_s, bin_s)
    if len(edges) < 2:
        edges = np.array([0.0, bin_s])
    by_stream: dict[str, list[float]] = defaultdict(list)
    for t, typ, sy, co in zip(rel.tolist(), log.types, log.sysid.tolist(), log.compid.tolist()):
        by_stream[f"{typ} {sy}/{co}"].append(t)
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for name, ts in sorted(by_stream.items(), key=lambda kv: -len(kv[1]))[:8]:
        h, _ = np.histogram(ts, bins=edges)
        ax.step(edges, np.append(h, h[-1]) / bin_s, where="post", lw=1, label=name)
    ax.set_xlabel("time (s from log start)")
    ax.set_ylabel(f"messages per second ({bin_s:g} s bins)")
    ax.set_title("Message rates per type and component (the 8 busiest)")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
