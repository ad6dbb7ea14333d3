"""``companion eval --plots``: error heat maps, error and coverage by true depth, the screen protocol."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_plots(folder: Path, names: list[str], results: list[dict], examples) -> None:
    """Error heat maps (per scene: image, truth, each output's relative error) and error by distance."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for scene_name, sample, gt, outs in examples[:3]:
        n = len(outs)
        fig, axes = plt.subplots(2, n + 1, figsize=(3.2 * (n + 1), 5.2), squeeze=False)
        vmax = float(np.nanpercentile(gt, 99)) if np.isfinite(gt).any() else 10.0
        axes[0, 0].imshow(sample.frame.left_grey if sample.frame.left_grey is not None else gt, cmap="gray")
        axes[0, 0].set_title("left (low light)")
        axes[1, 0].imshow(gt, cmap="turbo", vmin=0, vmax=vmax)
        axes[1, 0].set_title("true depth")
        for i, (name, d) in enumerate(zip(names, outs), start=1):
            axes[0, i].imshow(np.where(np.isfinite(d), d, np.nan), cmap="turbo", vmin=0, vmax=vmax)
            axes[0, i].set_title(f"{name}")
            with np.errstate(invalid="ignore"):
                rel = np.abs(d - gt) / gt
            im = axes[1, i].imshow(rel, cmap="magma", vmin=0, vmax=0.3)
            axes[1, i].set_title("rel. error")
        for a in axes.ravel():
            a.set_xticks([])
            a.set_yticks([])
        fig.colorbar(im, ax=axes[1, :].tolist(), shrink=0.7, label="relative error")
        safe = scene_name.replace(":", "_").replace("/", "_")
        fig.savefig(folder / f"heatmap_{safe}.png", dpi=60)
        plt.close(fig)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for r in results:
        bins = np.array(r["by_depth"]["bins_m"])
        mid = 0.5 * (bins[1:] + bins[:-1])
        ar = np.array([np.nan if v is None else v for v in r["by_depth"]["absrel"]])
        cov = np.array([np.nan if v is None else v for v in r["by_depth"]["coverage"]])
        a1.plot(mid, ar, marker="o", label=r["model"])
        a2.plot(mid, cov, marker="o", label=r["model"])
    a1.set_xlabel("true depth (m)")
    a1.set_ylabel("AbsRel")
    a2.set_xlabel("true depth (m)")
    a2.set_ylabel("coverage")
    a1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "error_by_distance.png", dpi=90)
    plt.close(fig)
    write_screen_plot(folder, results)


def write_screen_plot(folder: Path, results: list[dict]) -> None:
    """The screen protocol's error per distance, one line per enhancer."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if any(r["screen"] for r in results):
        Path(folder).mkdir(parents=True, exist_ok=True)
        fig, ax = plt.subplots(figsize=(6, 4))
        for r in results:
            xs = [s["distance_m"] for s in r["screen"]]
            ys = [np.nan if s["error_pct"] is None else s["error_pct"] for s in r["screen"]]
            ax.plot(xs, ys, marker="o", label=r["model"])
        ax.set_xlabel("screen distance (m)")
        ax.set_ylabel("error of the 5x5 window mean (%)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(Path(folder) / "screen_protocol.png", dpi=90)
        plt.close(fig)
