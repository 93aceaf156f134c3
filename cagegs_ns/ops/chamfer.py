"""Chamfer distance, nearest neighbours and point-set normalisation.

Conventions:
    The Chamfer distance here is the squared-L2 one of ``pairs.json``'s protocol (and NeuralCage's
    ``nndistance``): ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |b_j - a_i|^2``, both directions
    summed, no square root.

Nearest neighbours are searched without gradient (on the CPU by a k-d tree, elsewhere exhaustively
in chunks of bounded memory); the distances of the chosen pairs are then recomputed from the
coordinates, so the result is differentiable with respect to both point sets and exact in the
input dtype.
"""

from __future__ import annotations

import torch
from torch import Tensor

DEFAULT_CHUNK_ELEMENTS = 1 << 24
"""Default budget of (query × reference) distances held at once (16M: 128 MiB in float64)."""


def _check_points(points: Tensor, name: str) -> None:
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape [P, 3], got {tuple(points.shape)}")
    if points.shape[0] == 0:
        raise ValueError(f"{name} is empty")


def nearest_neighbors(
    query: Tensor, ref: Tensor, k: int = 1, chunk_elements: int | None = None
) -> tuple[Tensor, Tensor]:
    """k nearest reference points of every query point (squared L2).

    Args:
        query: [P, 3] query points.
        ref: [Q, 3] reference points.
        k: number of neighbours, 1 <= k <= Q.
        chunk_elements: budget of distances computed at once (default ``DEFAULT_CHUNK_ELEMENTS``).

    Returns:
        sqdist: [P, k] squared distances, ascending, differentiable w.r.t. query and ref.
        idx: [P, k] int64 indices into ref.
    """
    _check_points(query, "query")
    _check_points(ref, "ref")
    if not 1 <= k <= ref.shape[0]:
        raise ValueError(f"k must be in [1, {ref.shape[0]}], got {k}")
    dtype = torch.promote_types(query.dtype, ref.dtype)
    query, ref = query.to(dtype), ref.to(dtype)
    idx = knn_indices(query, ref, k, chunk_elements)
    sqdist = ((query[:, None, :] - ref[idx]) ** 2).sum(-1)
    return sqdist, idx


KD_TREE_MIN_PAIRS = 1 << 16
"""On the CPU, k-d tree search (scipy) from this many query × reference pairs on; below it, and
on other devices, the blocked exhaustive search."""


def knn_indices(query: Tensor, ref: Tensor, k: int = 1, chunk_elements: int | None = None) -> Tensor:
    """Indices [P, k] of the k nearest reference points of each query point (no gradient).

    On the CPU (from ``KD_TREE_MIN_PAIRS`` pairs on, finite points) a k-d tree answers exactly, in
    float64 (on torch's intra-op thread count from 32,768 neighbours on, else one thread);
    elsewhere the distances are compared in blocks of ``chunk_elements`` (CUDA: graph-capturable,
    no host sync).
    """
    if query.device.type == "cpu" and query.shape[0] * ref.shape[0] >= KD_TREE_MIN_PAIRS:
        idx = _kd_tree_knn(query, ref, k)
        if idx is not None:
            return idx
    budget = chunk_elements or DEFAULT_CHUNK_ELEMENTS
    step = max(1, budget // max(1, ref.shape[0]))
    out = []
    with torch.no_grad():
        q_all, r = query.detach(), ref.detach()
        r_sq = (r * r).sum(-1)
        for start in range(0, q_all.shape[0], step):
            out.append(rank_neighbours(q_all[start : start + step], r, k, r_sq))
    return torch.cat(out) if out else query.new_zeros(0, k, dtype=torch.long)


def rank_neighbours(query: Tensor, ref: Tensor, k: int, ref_sq: Tensor | None = None) -> Tensor:
    """Indices [..., P, k] of the k nearest of ``ref`` [..., Q, 3] for every point of ``query``
    [..., P, 3], ranked exhaustively (leading dimensions are batches; no gradient, no host sync).
    ``ref_sq``: ``(ref * ref).sum(-1)`` when already computed."""
    r_sq = (ref * ref).sum(-1) if ref_sq is None else ref_sq
    # |q|^2 is constant per row, so it does not change the ranking.
    d = r_sq[..., None, :] - 2.0 * (query @ ref.transpose(-1, -2))
    # one neighbour: a single reduction (a top-k runs several radix passes on a GPU)
    if k == 1:
        return d.argmin(-1, keepdim=True)
    return torch.topk(d, k, dim=-1, largest=False, sorted=True).indices


def _kd_tree_knn(query: Tensor, ref: Tensor, k: int) -> Tensor | None:
    """k nearest neighbours by scipy's k-d tree, or None (no scipy, non-finite points)."""
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # pragma: no cover - scipy is a dependency
        return None
    import numpy as np

    q = query.detach().to(torch.float64).numpy()
    r = ref.detach().to(torch.float64).numpy()
    if not (np.isfinite(q).all() and np.isfinite(r).all()):
        return None
    # Threads pay off from tens of thousands of neighbours on; below, starting them costs more.
    workers = 1 if q.shape[0] * k < 32768 else max(1, torch.get_num_threads())
    _, idx = cKDTree(r).query(q, k=k, workers=workers)
    return torch.from_numpy(np.asarray(idx, dtype=np.int64).reshape(q.shape[0], k))


def chamfer_distance(
    a: Tensor, b: Tensor, chunk_elements: int | None = None, return_directions: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    """Squared-L2 Chamfer distance between two point sets, both directions, means summed.

    Args:
        a: [P, 3] points.
        b: [Q, 3] points.
        chunk_elements: budget of distances computed at once.
        return_directions: if True return ``(mean_a min_b, mean_b min_a)`` instead of their sum.

    Returns:
        A scalar tensor ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |b_j - a_i|^2`` (or the two
        terms), differentiable w.r.t. a and b.
    """
    d_ab, _ = nearest_neighbors(a, b, 1, chunk_elements)
    d_ba, _ = nearest_neighbors(b, a, 1, chunk_elements)
    ab, ba = d_ab.mean(), d_ba.mean()
    if return_directions:
        return ab, ba
    return ab + ba


def normalise_points(points: Tensor, mode: str = "maxabs") -> tuple[Tensor, Tensor, Tensor]:
    """Centre a point set on its bounding-box centre and divide by a size.

    Args:
        points: [P, 3] points.
        mode: ``"maxabs"`` divides by the largest absolute coordinate after centring (NeuralCage's
            ``normalize_to_box``: the set fits [-1, 1]^3 with its aspect ratio kept);
            ``"diagonal"`` divides by the bounding-box diagonal (``pairs.json``'s protocol).

    Returns:
        normalised: [P, 3] ``(points - center) / scale``.
        center: [3] bounding-box centre.
        scale: [] the divisor.
    """
    _check_points(points, "points")
    lo, hi = points.amin(0), points.amax(0)
    center = 0.5 * (lo + hi)
    if mode == "maxabs":
        scale = (points - center).abs().amax()
    elif mode == "diagonal":
        scale = (hi - lo).norm()
    else:
        raise ValueError(f"mode must be 'maxabs' or 'diagonal', got {mode!r}")
    magnitude = float(points.detach().abs().amax())
    if not torch.isfinite(scale) or float(scale) <= 1e-12 * max(1.0, magnitude):
        raise ValueError("cannot normalise a degenerate point set: all points are (nearly) equal")
    return (points - center) / scale, center, scale
