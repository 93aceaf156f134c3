"""A PNG report of a cage pair: point sets and cages from three views, plus the loss curve of a
learned pair."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.cage.learn import LearnedCages
from cagegs_ns.ops.mvc import mean_value_coordinates_chunked
from cagegs_ns.plotting import CYCLE, log_y, new_figure, panel_title, png_bytes, points, segments
from cagegs_ns.types import Cage

# (horizontal axis, vertical axis, title) in a y-up frame.
_VIEWS = ((0, 1, "front (x, y)"), (2, 1, "side (z, y)"), (0, 2, "top (x, z)"))


def _np(t: Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def _normalised(points: Tensor, center: Tensor, scale: Tensor) -> np.ndarray:
    """``points`` in the frame ``(points - center) / scale``, in float64 on the CPU."""
    return _np((points.detach().cpu().to(torch.float64) - center.cpu()) / scale.cpu())


def _subsample(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    if points.shape[0] <= count:
        return points
    return points[np.random.default_rng(seed).choice(points.shape[0], count, replace=False)]


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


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


def render_report(
    learned: LearnedCages,
    source_points: Tensor,
    target_points: Tensor,
    max_points: int = 4000,
    title: str | None = None,
) -> bytes:
    """Render the report of a learned cage pair as PNG bytes.

    Rows: source samples with C_s; target samples; deformed source samples with C_s→t over the
    target; each seen from the front, the side and the top (y up). A fourth row shows the loss
    curve (total and each term, log scale, see :func:`loss_limits`). Everything is drawn in the
    normalised frames used for learning, so source and target are comparable whatever their world
    placement.

    Args:
        learned: the result of ``learn_cages``.
        source_points: [P, 3] source samples in the source's world frame.
        target_points: [Q, 3] target samples (as passed to ``learn_cages``).
        max_points: points drawn per set.
        title: optional figure title.
    """
    return report_drawing(learned, source_points, target_points, max_points, title)()


MAX_MESH_EDGES = 30_000
"""Edges of a target mesh drawn in the report (a random subset of a larger mesh)."""


def report_drawing(
    learned: LearnedCages,
    source_points: Tensor,
    target_points: Tensor,
    max_points: int = 4000,
    title: str | None = None,
    target_mesh: tuple[np.ndarray, np.ndarray, str] | None = None,
) -> Callable[[], bytes]:
    """:func:`render_report` in two steps: what the figure shows is gathered on the CPU now, and the
    function returned draws it (PNG bytes). The drawing reads none of the caller's tensors, so it
    may run in another thread while the caller goes on. Arguments as for :func:`render_report`;
    ``target_mesh`` ([V, 3] vertices, [F, 3] faces and a label of a generated proxy, in its file's
    y-up frame) is drawn as a wireframe in a row of its own, centred on its bounding box and
    divided by its largest absolute coordinate."""
    cage_src, cage_dst = (c.to("cpu") for c in learned.normalised_cages())
    src = _subsample(_normalised(source_points, learned.source_center, learned.source_scale), max_points, 0)
    tgt = _subsample(_normalised(target_points, learned.target_center, learned.target_scale), max_points, 1)
    loss_title = (
        f"loss — Chamfer (normalised) {learned.chamfer_before:.3g} → {learned.chamfer_after:.3g}, "
        f"{learned.timings.get('total', float('nan')):.1f} s"
    )
    losses = [dict(rec) for rec in learned.losses]
    mesh = None if target_mesh is None else (_mesh_segments(*target_mesh[:2]), target_mesh[2])
    return partial(_render, src, tgt, cage_src, cage_dst, losses, loss_title, title, mesh)


def _mesh_segments(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[E, 2, 3] edges of a mesh in its own normalised frame, at most :data:`MAX_MESH_EDGES`."""
    v = np.asarray(verts, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    v = (v - (lo + hi) / 2) / max(float(np.abs(v - (lo + hi) / 2).max()), 1e-12)
    edges = _edges(np.asarray(faces, dtype=np.int64))
    if len(edges) > MAX_MESH_EDGES:
        edges = edges[np.random.default_rng(0).choice(len(edges), MAX_MESH_EDGES, replace=False)]
    return v[edges]


def render_cage_report(
    cage_src: Cage, cage_dst: Cage, source_points: Tensor, max_points: int = 4000, title: str | None = None
) -> bytes:
    """Render the report of a given (manual) cage pair as PNG bytes: the source samples with C_s and
    the deformed samples with C_s→t, from the front, the side and the top, in the source's
    normalised frame (centred on its bounding box, divided by its largest absolute coordinate).

    Args:
        cage_src: the source cage (world frame).
        cage_dst: the deformed cage (same faces).
        source_points: [P, 3] source samples in the world frame.
        max_points: points drawn.
        title: optional figure title.
    """
    return cage_report_drawing(cage_src, cage_dst, source_points, max_points, title)()


def cage_report_drawing(
    cage_src: Cage, cage_dst: Cage, source_points: Tensor, max_points: int = 4000, title: str | None = None
) -> Callable[[], bytes]:
    """:func:`render_cage_report` in two steps, like :func:`report_drawing`: the data gathered on the
    CPU now, the returned function draws it. Arguments as for :func:`render_cage_report`."""
    from cagegs_ns.ops.chamfer import normalise_points

    pts = source_points.detach().cpu().to(torch.float64)
    pts = pts[torch.isfinite(pts).all(1)]
    _, center, scale = normalise_points(pts, "maxabs")
    norm = lambda v: (v.detach().cpu().to(torch.float64) - center) / scale  # noqa: E731
    src = _subsample(_np(norm(pts)), max_points, 0)
    cs, cd = (
        Cage(norm(cage_src.verts), cage_src.faces.cpu()),
        Cage(norm(cage_dst.verts), cage_src.faces.cpu()),
    )
    return partial(_render, src, None, cs, cd, [], None, title)


def _render(
    src: np.ndarray,
    tgt: np.ndarray | None,
    cage_src: Cage,
    cage_dst: Cage,
    losses: list[dict[str, float]],
    loss_title: str | None,
    title: str | None,
    target_mesh: tuple[np.ndarray, str] | None = None,
) -> bytes:
    vs, vd = cage_src.verts.detach().cpu().to(torch.float64), cage_dst.verts.detach().cpu().to(torch.float64)
    faces = cage_src.faces.cpu()
    phi, _ = mean_value_coordinates_chunked(torch.from_numpy(src), vs, faces)
    deformed = _np(phi @ vd)
    edges = _edges(faces.numpy())

    rows = [("source + C_s", [(src, "tab:blue")], _np(vs))]
    if target_mesh is not None:
        rows.append((target_mesh[1], [], None))
    if tgt is not None:
        rows.append(("target", [(tgt, "tab:orange")], None))
        rows.append(("deformed + C_s→t over target", [(tgt, "tab:orange"), (deformed, "tab:green")], _np(vd)))
    else:
        rows.append(("deformed + C_s→t", [(deformed, "tab:green")], _np(vd)))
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
