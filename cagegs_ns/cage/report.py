"""A PNG report of a learned cage pair: point sets and cages from three views, plus the loss curve."""

from __future__ import annotations

import io

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.cage.learn import LearnedCages
from cagegs_ns.ops.mvc import mean_value_coordinates_chunked

# (horizontal axis, vertical axis, title) in a y-up frame.
_VIEWS = ((0, 1, "front (x, y)"), (2, 1, "side (z, y)"), (0, 2, "top (x, z)"))


def _np(t: Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def _subsample(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    if points.shape[0] <= count:
        return points
    return points[np.random.default_rng(seed).choice(points.shape[0], count, replace=False)]


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def render_report(
    learned: LearnedCages,
    source_points: Tensor,
    target_points: Tensor,
    max_points: int = 4000,
    title: str | None = None,
) -> bytes:
    """Render the report as PNG bytes.

    Rows: source samples with C_s; target samples; deformed source samples with C_s→t over the
    target; each seen from the front, the side and the top (y up). A fourth row shows the loss
    curve (total and each term, log scale). Everything is drawn in the normalised frames used for
    learning, so source and target are comparable whatever their world placement.

    Args:
        learned: the result of ``learn_cages``.
        source_points: [P, 3] source samples in the source's world frame.
        target_points: [Q, 3] target samples (as passed to ``learn_cages``).
        max_points: points drawn per set.
        title: optional figure title.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    cage_src, cage_dst = learned.normalised_cages()
    src = _subsample(
        _np((source_points.to(torch.float64) - learned.source_center.cpu()) / learned.source_scale.cpu()),
        max_points,
        0,
    )
    tgt = _subsample(
        _np((target_points.to(torch.float64) - learned.target_center.cpu()) / learned.target_scale.cpu()),
        max_points,
        1,
    )
    vs, vd = cage_src.verts.detach().cpu().to(torch.float64), cage_dst.verts.detach().cpu().to(torch.float64)
    faces = cage_src.faces.cpu()
    phi, _ = mean_value_coordinates_chunked(torch.from_numpy(src), vs, faces)
    deformed = _np(phi @ vd)
    edges = _edges(faces.numpy())

    fig = plt.figure(figsize=(13, 16), dpi=80)
    grid = fig.add_gridspec(4, 3, height_ratios=[1, 1, 1, 0.8])
    rows = (
        ("source + C_s", [(src, "tab:blue")], _np(vs)),
        ("target", [(tgt, "tab:orange")], None),
        ("deformed + C_s→t over target", [(tgt, "tab:orange"), (deformed, "tab:green")], _np(vd)),
    )
    for r, (name, sets, cage_v) in enumerate(rows):
        for c, (ax_h, ax_v, view) in enumerate(_VIEWS):
            ax = fig.add_subplot(grid[r, c])
            for pts, color in sets:
                ax.scatter(pts[:, ax_h], pts[:, ax_v], s=0.5, c=color, alpha=0.5, linewidths=0)
            if cage_v is not None:
                seg = cage_v[edges][:, :, [ax_h, ax_v]]
                ax.add_collection(LineCollection(seg, colors="k", linewidths=0.6, alpha=0.7))
                ax.scatter(cage_v[:, ax_h], cage_v[:, ax_v], s=4, c="k")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{name} — {view}", fontsize=9)
            ax.tick_params(labelsize=7)
    ax = fig.add_subplot(grid[3, :])
    if learned.losses:
        keys = sorted({k for rec in learned.losses for k in rec} - {"stage"})
        steps = np.arange(len(learned.losses))
        refine = [i for i, rec in enumerate(learned.losses) if rec.get("stage") == 2.0]
        if refine:  # the second stage: deformed-cage vertices optimised directly
            ax.axvspan(refine[0], refine[-1], color="0.92", lw=0)
            ax.text(
                refine[0], 1.0, " cage refinement", transform=ax.get_xaxis_transform(), va="top", fontsize=7
            )
        for k in keys:
            vals = np.array([rec.get(k, np.nan) for rec in learned.losses], dtype=np.float64)
            style = dict(color="k", lw=1.6, ls="--") if k == "total" else dict(lw=1.0)
            ax.plot(steps, np.where(vals > 0, vals, np.nan), label=k, **style)
        ax.set_yscale("log")
        ax.legend(fontsize=8, ncol=len(keys))
    ax.set_xlabel("step")
    ax.set_title(
        f"loss — Chamfer (normalised) {learned.chamfer_before:.3g} → {learned.chamfer_after:.3g}, "
        f"{learned.timings.get('total', float('nan')):.1f} s",
        fontsize=9,
    )
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
