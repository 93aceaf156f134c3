"""The report PNG of a silhouette fit: target and rendered silhouettes before/after, and curves."""

from __future__ import annotations

import numpy as np

from cagegs_ns.image.fit import SilhouetteFitReport

MAX_VIEWS_SHOWN = 4

_WIDTH_IN = 11.0
"""Figure width (inches)."""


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
    fit, the deformed alpha of the best step (the cage kept), and an agreement overlay; below, the
    loss and IoU curves, the best step marked on both.

    Each row is as tall as its widest-to-tallest view needs, so wide photographs leave no empty
    bands.

    Args:
        report: the fit's report (with its images).
        title: figure title.
        dpi: resolution.

    Returns:
        The PNG file's bytes.
    """
    from cagegs_ns.cage.report import loss_limits
    from cagegs_ns.plotting import CYCLE, axes_at, log_y, new_figure, panel_title, png_bytes, points

    n = min(len(report.targets), MAX_VIEWS_SHOWN)
    thr = float(report.config.get("iou_threshold", 0.5))
    px = dpi / 72.0  # pixels per point
    width = round(_WIDTH_IN * dpi)
    left, right, gap = 0.04 * width, 0.98 * width, 0.02 * width
    cell_w = (right - left - 3 * gap) / 4
    title_h = 22 * px  # the panel titles above each row
    more = len(report.targets) - n
    top = (34 + (14 if more > 0 else 0)) * px
    rows_y, y = [], top
    for r in range(n):
        aspect = max(
            img.shape[0] / img.shape[1] for img in (report.targets[r], report.before[r], report.after[r])
        )
        rows_y.append((y + title_h, y + title_h + cell_w * aspect))
        y = rows_y[-1][1] + 6 * px
    curves_y = (y + title_h, y + title_h + 2.2 * dpi)
    height_px = curves_y[1] + 40 * px
    fig = new_figure(_WIDTH_IN, height_px / dpi, dpi=dpi)
    height_px = fig.bbox.height  # as the canvas rounds it
    fig.suptitle(
        f"{title}: mean IoU {report.mean_iou_before:.3f} → {report.mean_iou_after:.3f} "
        f"({report.num_gaussians:,} Gaussians, {report.backend})",
        y=1.0 - 10 * px / height_px,
        va="top",
        fontsize=11,
        parse_math=False,
    )
    if more > 0:
        fig.text(0.5, 1.0 - 28 * px / height_px, f"(+{more} more views not shown)", ha="center", va="top",
                 fontsize=8)  # fmt: skip
    for r, (y0, y1) in enumerate(rows_y):
        panels = [
            (report.targets[r], f"target: {report.views[r]}"),
            (report.before[r], f"before (IoU {report.iou_before[r]:.3f})"),
            (report.after[r], f"best step {report.best_step} (IoU {report.iou_after[r]:.3f})"),
            (_overlay(report.targets[r], report.after[r], thr), "after vs target"),
        ]
        for c, (img, label) in enumerate(panels):
            x0 = left + c * (cell_w + gap)
            ax = axes_at(fig, (x0, y0, x0 + cell_w, y1))
            shown = np.clip(np.nan_to_num(np.asarray(img, dtype=np.float64)), 0.0, 1.0)
            # an image keeps its aspect: the panel shrinks about its centre to fit it
            ax.imshow(shown, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest", aspect="equal")
            ax.set_xticks([])
            ax.set_yticks([])
            panel_title(ax, label, 8)

    steps = np.array([row["step"] for row in report.curve], dtype=np.float64)
    mid = (left + right) / 2

    def curve_panel(box: tuple[float, float, float, float], text: str):
        ax = axes_at(fig, box)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        panel_title(ax, text, 9)
        return ax

    loss_ax = curve_panel((left + 30 * px, curves_y[0], mid - 2 * gap, curves_y[1]), "loss terms")
    loss_lims = None
    if report.curve:
        keys = [k for k in report.curve[0] if k not in ("step", "iou")]
        values = []
        for k in keys:
            vals = np.array([row.get(k, np.nan) for row in report.curve], dtype=np.float64)
            vals[~(vals > 0)] = np.nan  # log axis: zeros (e.g. regularisers at step 0) are gaps
            values.append(vals)
        shown = [(k, v) for k, v in zip(keys, values, strict=True) if np.isfinite(v).any()]
        if shown:
            loss_lims = loss_limits([v for _, v in shown])
            for i, (k, vals) in enumerate(shown):
                loss_ax.plot(steps, np.clip(vals, *loss_lims), color=CYCLE[i % len(CYCLE)],
                             lw=1.5 if k == "loss" else 1.0, label=k)  # fmt: skip
            loss_ax.legend(fontsize=7, ncol=3)
    log_y(loss_ax, loss_lims)
    stopped = f", stopped at {report.steps_run}" if report.stopped_early else ""
    iou_ax = curve_panel(
        (mid + 2 * gap, curves_y[0], right, curves_y[1]),
        f"mean IoU (best at step {report.best_step}{stopped})",
    )
    if report.iou_history:
        iou_ax.plot(np.arange(len(report.iou_history)), report.iou_history, color="tab:green", lw=1.5)
    elif report.curve:
        iou_ax.plot(steps, [row["iou"] for row in report.curve], color="tab:green", lw=1.5)
    if report.curve or report.iou_history:
        best = float(np.mean(report.iou_after)) if report.iou_after else 0.0
        iou_ax.axvline(report.best_step, color="tab:red", lw=1.0)
        points(iou_ax, np.array([[report.best_step, best]]), "tab:red", size=6.0)
        if loss_lims is not None:
            loss_ax.axvline(report.best_step, color="tab:red", lw=1.0)
    iou_ax.set_ylim(0.0, 1.0)
    return png_bytes(fig)
