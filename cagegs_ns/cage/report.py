"""A PNG report of a cage pair: point sets and cages from three views, plus the loss curve of a
learned pair."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.cage.learn import LearnedCages
from cagegs_ns.drawings import LOSS_RANGE_DECADES, cage_report_png, loss_limits  # noqa: F401 (re-exported)
from cagegs_ns.ops.mvc import mean_value_coordinates_chunked
from cagegs_ns.plotting_worker import draw_png
from cagegs_ns.types import Cage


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
    return draw_png(partial(cage_report_png, rows, edges, target_mesh, losses, loss_title, title))
