"""The report PNG of a silhouette fit: target and rendered silhouettes before/after, and curves."""

from __future__ import annotations

import io

import numpy as np

from cagegs_ns.image.fit import SilhouetteFitReport

MAX_VIEWS_SHOWN = 4


def _overlay(target: np.ndarray, alpha: np.ndarray, threshold: float) -> np.ndarray:
    """[H, W, 3] agreement image: white both, red target only, blue rendered only, black neither."""
    t, a = target > threshold, alpha > threshold
    img = np.zeros(target.shape + (3,), dtype=np.float32)
    img[t & a] = (1.0, 1.0, 1.0)
    img[t & ~a] = (0.9, 0.15, 0.1)
    img[~t & a] = (0.15, 0.35, 0.95)
    return img


def silhouette_report_png(
    report: SilhouetteFitReport, title: str = "silhouette fit", dpi: int = 100
) -> bytes:
    """A PNG with, per view (at most 4), the target mask, the source's rendered alpha before the
    fit, the deformed alpha after, and an agreement overlay; below, the loss and IoU curves.

    Args:
        report: the fit's report (with its images).
        title: figure title.
        dpi: resolution.

    Returns:
        The PNG file's bytes.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = min(len(report.targets), MAX_VIEWS_SHOWN)
    thr = float(report.config.get("iou_threshold", 0.5))
    rows = n + 1
    fig = Figure(figsize=(11.0, 2.6 * rows + 0.4), dpi=dpi)
    FigureCanvasAgg(fig)
    fig.suptitle(
        f"{title}: mean IoU {report.mean_iou_before:.3f} → {report.mean_iou_after:.3f} "
        f"({report.num_gaussians:,} Gaussians, {report.backend})",
        fontsize=11,
    )
    grid = fig.add_gridspec(rows, 4, hspace=0.35, wspace=0.08)
    for r in range(n):
        panels = [
            (report.targets[r], f"target: {report.views[r]}"),
            (report.before[r], f"before (IoU {report.iou_before[r]:.3f})"),
            (report.after[r], f"after (IoU {report.iou_after[r]:.3f})"),
            (_overlay(report.targets[r], report.after[r], thr), "after vs target"),
        ]
        for c, (img, label) in enumerate(panels):
            ax = fig.add_subplot(grid[r, c])
            if img.ndim == 2:
                ax.imshow(img, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
            else:
                ax.imshow(img, interpolation="nearest")
            ax.set_title(label, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    if len(report.targets) > n:
        fig.text(
            0.5, 1.0 / rows, f"(+{len(report.targets) - n} more views not shown)", ha="center", fontsize=8
        )
    steps = [row["step"] for row in report.curve]
    ax = fig.add_subplot(grid[n, 0:2])
    if report.curve:
        keys = [k for k in report.curve[0] if k not in ("step", "iou")]
        for k in keys:
            vals = np.array([row.get(k, np.nan) for row in report.curve], dtype=np.float64)
            vals[~(vals > 0)] = np.nan  # log axis: zeros (e.g. regularisers at step 0) are gaps
            if np.isfinite(vals).any():
                ax.semilogy(steps, vals, label=k, lw=1.5 if k == "loss" else 1.0)
        ax.legend(fontsize=7)
    ax.set_xlabel("step", fontsize=8)
    ax.set_title("loss terms", fontsize=9)
    ax.tick_params(labelsize=7)
    ax = fig.add_subplot(grid[n, 2:4])
    if report.curve:
        ax.plot(steps, [row["iou"] for row in report.curve], color="tab:green")
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("step", fontsize=8)
    ax.set_title("mean IoU", fontsize=9)
    ax.tick_params(labelsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
