"""The report figures drawn from plain arrays (numpy, no torch): ``deform_report.png``'s panels
(:func:`cage_report_png`) and ``selection.png`` (:func:`selection_figure_png`).

:mod:`cagegs_ns.cage.report` and :mod:`cagegs_ns.select.objects` gather what the figures show from the
job's tensors; the functions here only draw, so that a plotting process
(:mod:`cagegs_ns.plotting_worker`) can draw them without importing torch.
"""

from __future__ import annotations

import numpy as np

from cagegs_ns.plotting import (
    CYCLE,
    equal_limits,
    log_y,
    new_figure,
    panel_title,
    png_bytes,
    points,
    segments,
)

# (horizontal axis, vertical axis, title) in a y-up frame.
_VIEWS = ((0, 1, "front (x, y)"), (2, 1, "side (z, y)"), (0, 2, "top (x, z)"))


LOSS_RANGE_DECADES = 6.0
"""The loss panel spans at most this many decades below the largest value."""


def loss_limits(curves: list[np.ndarray]) -> tuple[float, float]:
    """Log-scale y limits that show every curve: from the lowest curve's typical values (its 5th
    percentile of positive values) up to the largest value, at most :data:`LOSS_RANGE_DECADES`
    decades apart (values below are drawn at the floor)."""
    positive = [c[np.isfinite(c) & (c > 0)] for c in curves]
    positive = [c for c in positive if c.size]
    if not positive:
        return 1e-3, 1.0
    hi = max(float(c.max()) for c in positive)
    lo = min(float(np.percentile(c, 5)) for c in positive)
    lo = max(lo, hi * 10.0**-LOSS_RANGE_DECADES)
    return lo / 1.5, hi * 1.5


def cage_report_png(
    rows: list[tuple[str, list[tuple[np.ndarray, str]], np.ndarray | None]],
    edges: np.ndarray,
    target_mesh: tuple[np.ndarray, str] | None,
    losses: list[dict[str, float]],
    loss_title: str | None,
    title: str | None,
) -> bytes:
    """``deform_report.png``: one row of three views per entry of ``rows`` (name, point sets [P, 3]
    with their colours, cage vertices [V, 3] or None, drawn with ``edges`` [E, 2]), the target mesh's
    segments in the second row, and the loss curves below when ``loss_title`` is given."""
    with_loss = loss_title is not None
    heights = [1.0] * len(rows) + ([0.8] if with_loss else [])
    width, height = 13.0, 4.0 * sum(heights)  # inches
    fig = new_figure(width, height, dpi=80)
    # fixed margins instead of a tight layout, which draws the whole figure once more
    grid = fig.add_gridspec(
        len(heights),
        3,
        height_ratios=heights,
        left=0.45 / width,
        right=1.0 - 0.15 / width,
        bottom=0.5 / height,
        top=1.0 - (0.75 if title else 0.3) / height,
        wspace=0.18,
        hspace=0.6 / (height / len(heights)),
    )
    for r, (name, sets, cage_v) in enumerate(rows):
        for c, (ax_h, ax_v, view) in enumerate(_VIEWS):
            ax = fig.add_subplot(grid[r, c])
            for pts, color in sets:
                points(ax, pts[:, [ax_h, ax_v]], color, alpha=0.5, size=0.8)
            if target_mesh is not None and r == 1:
                segments(ax, target_mesh[0][:, :, [ax_h, ax_v]], "tab:orange", width=0.4, alpha=0.35)
            if cage_v is not None:
                segments(ax, cage_v[edges][:, :, [ax_h, ax_v]], "k", width=0.6, alpha=0.7)
                points(ax, cage_v[:, [ax_h, ax_v]], "k", size=2.0)
            ax.set_aspect("equal", adjustable="datalim")
            ax.locator_params(nbins=6)
            ax.tick_params(labelsize=7)
            panel_title(ax, f"{name} — {view}", 9)
    if with_loss:
        _loss_panel(fig.add_subplot(grid[len(rows), :]), losses, loss_title)
    if title:
        fig.suptitle(title, y=1.0 - 0.15 / height, va="top", fontsize=12, parse_math=False)
    return png_bytes(fig)


def _loss_panel(ax, losses: list[dict[str, float]], loss_title: str) -> None:
    """The loss curves of a learned pair on ``ax`` (a matplotlib ``Axes``): every term and their
    total (dashed) against the step on a log axis (:func:`loss_limits`), the refinement stage
    shaded."""
    if losses:
        keys = sorted({k for rec in losses for k in rec} - {"stage"})
        steps = np.arange(len(losses), dtype=np.float64)
        refine = [i for i, rec in enumerate(losses) if rec.get("stage") == 2.0]
        if refine:  # the second stage: deformed-cage vertices optimised directly
            ax.axvspan(refine[0], refine[-1], color="0.92", lw=0)
            ax.text(refine[0], 1.0, " cage refinement", transform=ax.get_xaxis_transform(), va="top",
                    fontsize=7)  # fmt: skip
        curves = [np.array([rec.get(k, np.nan) for rec in losses], dtype=np.float64) for k in keys]
        lo, hi = loss_limits(curves)
        colours = iter(CYCLE)
        for k, vals in zip(keys, curves, strict=True):
            shown = np.where(np.isfinite(vals) & (vals > 0), np.clip(vals, lo, hi), np.nan)
            if k == "total":
                ax.plot(steps, shown, color="k", lw=1.6, ls="--", label=k)
            else:
                ax.plot(steps, shown, color=next(colours), lw=1.0, label=k)
        log_y(ax, (lo, hi))
        ax.legend(fontsize=8, ncol=len(keys))
    ax.set_xlabel("step")
    panel_title(ax, loss_title, 9)


def selection_figure_png(
    local: np.ndarray,
    rest: np.ndarray,
    mov: np.ndarray,
    half: np.ndarray,
    title: str | None,
    max_points: int,
    seed: int,
) -> bytes:
    gen = np.random.default_rng(seed)

    def subset(mask: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(mask)
        return idx if idx.size <= max_points else gen.choice(idx, max_points, replace=False)

    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64)
    views = ((0, 1, "box x, y"), (0, 2, "box x, z"), (1, 2, "box y, z"))
    width, height = 13.0, 8.4
    fig = new_figure(width, height, dpi=80)
    grid = fig.add_gridspec(2, 3, left=0.45 / width, right=1.0 - 0.15 / width, bottom=0.4 / height,
                            top=1.0 - 0.75 / height, wspace=0.18, hspace=0.25)  # fmt: skip
    spread = np.quantile(local[rest | mov], [0.01, 0.99], axis=0) if (rest | mov).any() else None
    for r, scale in enumerate(("around the box", "the whole model")):
        for c, (i, j, name) in enumerate(views):
            if r == 0:
                lim = 1.6 * half
                xlim, ylim = (-lim[i], lim[i]), (-lim[j], lim[j])
            else:
                lo = np.minimum(spread[0], -half) if spread is not None else -half
                hi = np.maximum(spread[1], half) if spread is not None else half
                xlim, ylim = (lo[i], hi[i]), (lo[j], hi[j])
            ax = fig.add_subplot(grid[r, c])
            for mask, color in ((rest, "#969696"), (mov, "tab:red")):
                pts = local[subset(mask)]
                keep = (
                    (pts[:, i] >= xlim[0])
                    & (pts[:, i] <= xlim[1])
                    & (pts[:, j] >= ylim[0])
                    & (pts[:, j] <= ylim[1])
                )
                points(ax, pts[keep][:, [i, j]], color, alpha=0.5, size=0.8)
            outline = corners * half[[i, j]]
            segments(ax, np.stack([outline[:-1], outline[1:]], 1), "k", width=1.0)
            equal_limits(ax, xlim, ylim)
            ax.tick_params(labelsize=7)
            panel_title(ax, f"{scale} — {name}", 9)
    if title:
        fig.suptitle(title, y=1.0 - 0.15 / height, va="top", fontsize=12, parse_math=False)
    return png_bytes(fig)
