"""Loss terms for learning a cage pair (NeuralCage, Yifan et al. CVPR 2020).

Every function takes points in the normalised learning frame (see ``cagegs_ns.cage.learn``).

Default weights, as run for the paper's ShapeNet results (``yifita/deep_cage`` readme.md, "The
following command is what we ran to create our results in the paper": ``--loss CD --mvc_weight
0.1 --sym_weight 0.5 --p2f_weight 0.1 --snormal_weight 0.1``; ``--loss_weight`` keeps its
``option.py`` default 1). In that code the two shape-preservation terms (p2f, normal) are ramped
linearly from a tenth of their weight to the full weight over training
(``linear_loss_weight(nepochs, progress, w, w / 10)``); see :func:`ramp_weight`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from contextvars import ContextVar
from dataclasses import dataclass

import torch
from torch import Tensor

from cagegs_ns.cage.template import radial_gauge
from cagegs_ns.ops.chamfer import DEFAULT_CHUNK_ELEMENTS, chamfer_distance, knn_indices, rank_neighbours
from cagegs_ns.types import Cage

NEURALCAGE_WEIGHTS = {"chamfer": 1.0, "mvc": 0.1, "symmetry": 0.5, "p2f": 0.1, "normal": 0.1}
"""NeuralCage's weights for the paper's ShapeNet runs (deep_cage readme.md training command)."""

NEURALCAGE_KNN = 16
"""Neighbourhood size of NeuralCage's ``NormalLoss(nn_size=16)`` and ``LocalFeatureLoss(16)``."""


def ramp_weight(weight: float, progress: float | Tensor, start_fraction: float = 0.1) -> float | Tensor:
    """NeuralCage's ``linear_loss_weight``: ``start_fraction * weight`` at progress 0 → ``weight`` at 1.

    ``progress`` may be a 0-dim tensor (a CUDA-graphed step reads it from device memory)."""
    if isinstance(progress, Tensor):
        progress = progress.clamp(0.0, 1.0)
    else:
        progress = min(max(progress, 0.0), 1.0)
    return weight * (start_fraction + (1.0 - start_fraction) * progress)


def alignment_loss(deformed: Tensor, target: Tensor) -> Tensor:
    """Squared-L2 Chamfer distance (both directions, means summed) of deformed source vs target.

    Args:
        deformed: [P, 3] deformed source samples.
        target: [Q, 3] target samples.
    """
    return chamfer_distance(deformed, target)


def mvc_positivity_loss(phi: Tensor) -> Tensor:
    """Mean of ``relu(-phi)^2``: penalises negative mean value coordinates.

    This is NeuralCage's ``MVCRegularizer(alpha=0, beta=1)``: negative coordinates appear where
    the cage is locally concave around a point or the point left the cage, and they make the
    deformation non-local and fold-prone.

    Args:
        phi: [P, V] normalised coordinates of source samples w.r.t. C_s.
    """
    return torch.relu(-phi).square().mean()


def enclosure_loss(
    points: Tensor, verts: Tensor, faces: Tensor, center: Tensor, margin: float = 0.02
) -> Tensor:
    """Keeps samples inside the source cage: mean ``relu(gauge - 1 / (1 + margin))^2``.

    The gauge is the radial one of :func:`cagegs_ns.cage.template.radial_gauge` (< 1 inside a cage
    star-shaped around ``center``): the face each ray hits is found without gradient, and the
    gauge through that face's plane carries the gradient to its three vertices.

    Not a NeuralCage term (its source cage comes from a network trained on a dataset). For
    per-pair learning it stops C_s from shrinking through thin parts of the shape, which would
    leave samples outside the cage where MVC extrapolates.

    Args:
        points: [P, 3] source samples.
        verts: [V, 3] C_s.
        faces: [F, 3] outward faces.
        center: [3] a point C_s is star-shaped around (the samples' bbox centre).
        margin: relative clearance; samples beyond ``1 / (1 + margin)`` of the way out are penalised.
    """
    gauge = radial_gauge(points, Cage(verts, faces), center)
    return torch.relu(gauge - 1.0 / (1.0 + margin)).square().mean()


@dataclass
class LocalPatches:
    """k-nearest-neighbour patches of the source samples, with their PCA geometry.

    Attributes:
        idx: [P, k] neighbour indices (each patch includes its own point).
        normals: [P, 3] unit PCA normals of the source patches (sign arbitrary).
        offsets: [P] signed distance of each point to its patch's PCA plane, along ``normals``.
    """

    idx: Tensor
    normals: Tensor
    offsets: Tensor


def _patch_covariance(points: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    grouped = points[idx]  # [P, k, 3]
    center = grouped.mean(1)
    centred = grouped - center[:, None, :]
    cov = centred.transpose(1, 2) @ centred / idx.shape[1]
    return cov, center


def smallest_eigenvector(cov: Tensor) -> Tensor:
    """Unit eigenvectors [P, 3] of the smallest eigenvalues of symmetric [P, 3, 3] matrices.

    ``torch.linalg.eigh``, or on CUDA within :func:`sync_free_3x3`
    :func:`smallest_eigenvector_closed_form`: the batched ``eigh`` there waits on the device for
    its convergence flags at every call, which rules out capturing a training step as a CUDA
    graph. The sign of the vector is arbitrary in both.
    """
    if _sync_free(cov):
        return smallest_eigenvector_closed_form(cov)
    return torch.linalg.eigh(cov)[1][:, :, 0]


_SYNC_FREE: ContextVar[bool] = ContextVar("cagegs_sync_free_3x3", default=False)


@contextlib.contextmanager
def sync_free_3x3(enabled: bool = True) -> Iterator[None]:
    """Within the block, CUDA tensors take the sync-free 3x3 kernels (closed-form eigenvectors,
    adjugate inverse iteration) instead of ``eigh`` / ``solve``. Cage learning turns this on
    when it captures its steps as CUDA graphs (replayed, they are the fastest way to learn on
    CUDA); eager CUDA steps keep the solvers, which are faster there. The step modes are timed by
    ``benchmarks/bench_learn_modes.py``."""
    token = _SYNC_FREE.set(enabled)
    try:
        yield
    finally:
        _SYNC_FREE.reset(token)


def _sync_free(t: Tensor) -> bool:
    """Whether the sync-free 3x3 kernels run for ``t`` (see :func:`sync_free_3x3`; tests switch it
    on for the CPU)."""
    return t.is_cuda and _SYNC_FREE.get()


def smallest_eigenvector_closed_form(cov: Tensor) -> Tensor:
    """Smallest-eigenvalue unit eigenvectors of symmetric [P, 3, 3] matrices, branch-free.

    The eigenvalue from the trigonometric solution of the characteristic cubic (Smith 1961), the
    vector as the largest cross product of two rows of ``A - λI``. Where the smallest eigenvalue
    is (numerically) double, the rows span a line and any vector orthogonal to it is returned;
    where all three coincide, the x axis. Accurate to ~eps·|A| / (λ1 - λ0) in angle.
    """
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    tiny = torch.finfo(cov.dtype).tiny
    eps = torch.finfo(cov.dtype).eps
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    off = a01 * a01 + a02 * a02 + a12 * a12
    p = torch.sqrt(((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0).clamp(min=0.0))
    p_safe = p.clamp(min=tiny)
    det_b = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    r = (det_b / (2.0 * p_safe**3)).clamp(-1.0, 1.0)
    phi = torch.acos(r) / 3.0
    lam = q + 2.0 * p * torch.cos(phi + 2.0 * torch.pi / 3.0)
    rows = torch.stack(
        [
            torch.stack([a00 - lam, a01, a02], -1),
            torch.stack([a01, a11 - lam, a12], -1),
            torch.stack([a02, a12, a22 - lam], -1),
        ],
        1,
    )  # [P, 3 rows, 3]
    crosses = torch.stack(
        [
            torch.linalg.cross(rows[:, 0], rows[:, 1], dim=-1),
            torch.linalg.cross(rows[:, 0], rows[:, 2], dim=-1),
            torch.linalg.cross(rows[:, 1], rows[:, 2], dim=-1),
        ],
        1,
    )  # [P, 3, 3]
    cross_norm = crosses.norm(dim=-1)  # [P, 3]
    best = cross_norm.argmax(1)
    vec = torch.gather(crosses, 1, best[:, None, None].expand(-1, 1, 3))[:, 0]
    vec_norm = torch.gather(cross_norm, 1, best[:, None])[:, 0]
    # Double smallest eigenvalue: the rows span the line of the largest one's eigenvector.
    row_norm = rows.norm(dim=-1)
    big = torch.gather(rows, 1, row_norm.argmax(1)[:, None, None].expand(-1, 1, 3))[:, 0]
    big_norm = row_norm.amax(1)
    axis = (big.abs().argmin(1)[:, None] == torch.arange(3, device=cov.device)).to(cov.dtype)
    ortho = torch.linalg.cross(big, axis, dim=-1)
    scale = (p * p).clamp(min=tiny)
    use_cross = vec_norm > 1e3 * eps * scale
    vec = torch.where(use_cross[:, None], vec, ortho)
    vec_norm = torch.where(use_cross, vec_norm, ortho.norm(dim=-1))
    ex = torch.zeros_like(vec)
    ex[:, 0].fill_(1.0)
    ok = (vec_norm > tiny) & (big_norm > eps * (q.abs() + p) + tiny)
    return torch.where(ok[:, None], vec / vec_norm.clamp(min=tiny)[:, None], ex)


def adjugate_sym3(m: Tensor) -> Tensor:
    """Adjugate [P, 3, 3] of symmetric [P, 3, 3] matrices (``det(m) · m^-1``), differentiable."""
    a00, a11, a22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    a01, a02, a12 = m[:, 0, 1], m[:, 0, 2], m[:, 1, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return torch.stack(
        [
            torch.stack([c00, c01, c02], -1),
            torch.stack([c01, c11, c12], -1),
            torch.stack([c02, c12, c22], -1),
        ],
        1,
    )


def source_patches(points: Tensor, k: int = NEURALCAGE_KNN) -> LocalPatches:
    """kNN patches and PCA normals of source samples (no gradient).

    Args:
        points: [P, 3] source samples (normalised frame).
        k: neighbourhood size (NeuralCage: 16).
    """
    with torch.no_grad():
        k = min(k, points.shape[0])
        idx = knn_indices(points, points, k)
        normals, offsets = _plane_of_patches(points.to(torch.float64), idx)
    return LocalPatches(idx=idx, normals=normals, offsets=offsets)


def _plane_of_patches(points: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    """The PCA plane of every patch ``points[idx[p]]`` (float64 [P, 3] points, [P, k] indices):
    unit normals [P, 3] (sign arbitrary) and each point's signed offset [P] from its patch's plane."""
    cov, center = _patch_covariance(points, idx)
    normals = smallest_eigenvector(cov)
    return normals, ((points - center) * normals).sum(-1)


def batched_source_patches(
    points: Tensor, k: int = NEURALCAGE_KNN, chunk_elements: int | None = None
) -> LocalPatches:
    """:func:`source_patches` of many sample sets at once (no gradient).

    The patches of ``points[s]`` are those :func:`source_patches` gives for it: on the CPU each
    set's neighbours come from the same search (a k-d tree for large sets); elsewhere the sets'
    distance matrices are computed and ranked together, a few sets at a time. Normals and offsets
    agree with the per-set call up to rounding.

    Args:
        points: [S, P, 3] S sets of P source samples (normalised frame).
        k: neighbourhood size (at most P are taken).
        chunk_elements: budget of distances (and of patch entries) held at once (default
            ``cagegs_ns.ops.chamfer.DEFAULT_CHUNK_ELEMENTS``).

    Returns:
        Patches with ``idx`` [S, P, k] (indices into each set), ``normals`` [S, P, 3] and
        ``offsets`` [S, P].
    """
    if points.dim() != 3 or points.shape[2] != 3:
        raise ValueError(f"points must have shape [S, P, 3], got {tuple(points.shape)}")
    sets, num = points.shape[0], points.shape[1]
    k = min(k, num)
    budget = chunk_elements or DEFAULT_CHUNK_ELEMENTS
    per_chunk = max(1, budget // max(1, num * max(num, k * 3)))
    idx_out, normal_out, offset_out = [], [], []
    with torch.no_grad():
        points = points.detach()
        for start in range(0, sets, per_chunk):
            chunk = points[start : start + per_chunk]
            if chunk.device.type == "cpu":
                idx = torch.stack([knn_indices(p, p, k) for p in chunk])
            else:  # knn_indices' exhaustive ranking, for the whole chunk at once
                idx = rank_neighbours(chunk, chunk, k)
            flat = chunk.reshape(-1, 3).to(torch.float64)
            base = torch.arange(chunk.shape[0], device=idx.device) * num
            normals, offsets = _plane_of_patches(flat, (idx + base[:, None, None]).reshape(-1, k))
            idx_out.append(idx)
            normal_out.append(normals.reshape(chunk.shape[0], num, 3))
            offset_out.append(offsets.reshape(chunk.shape[0], num))
    if not idx_out:
        empty = points.new_zeros(0, num, 3, dtype=torch.float64)
        return LocalPatches(
            idx=torch.zeros(0, num, k, dtype=torch.long, device=points.device),
            normals=empty,
            offsets=empty[..., 0],
        )
    return LocalPatches(idx=torch.cat(idx_out), normals=torch.cat(normal_out), offsets=torch.cat(offset_out))


@dataclass
class DeformedPatches:
    """PCA geometry of the source patches' neighbourhoods on the deformed samples, computed once
    per step for both the normal and the point-to-surface loss (see :func:`deformed_patches`).

    Attributes:
        cov: [P, 3, 3] patch covariances (differentiable w.r.t. the deformed samples).
        center: [P, 3] patch centroids (differentiable).
        normals: [P, 3] smallest-eigenvalue unit eigenvectors of ``cov`` (no gradient; sign
            arbitrary).
    """

    cov: Tensor
    center: Tensor
    normals: Tensor


def deformed_patches(patches: LocalPatches, deformed: Tensor) -> DeformedPatches:
    """Covariance, centroid and (detached) PCA normal of every source patch on the deformed samples.

    Args:
        patches: source patches from :func:`source_patches`.
        deformed: [P, 3] deformed source samples, in the same order.
    """
    cov, center = _patch_covariance(deformed, patches.idx)
    with torch.no_grad():
        normals = smallest_eigenvector(cov.detach())
    return DeformedPatches(cov=cov, center=center, normals=normals)


def _pca_normals(cov: Tensor, iterations: int = 2, start: Tensor | None = None) -> Tensor:
    """Unit smallest-eigenvalue eigenvectors of [P, 3, 3] covariances, differentiable.

    The value comes from :func:`smallest_eigenvector` (no gradient); ``iterations``
    differentiable inverse-iteration steps from it carry the gradient. Unlike the eigenvector
    gradient of ``eigh`` this stays finite where the two largest eigenvalues coincide (a
    disc-shaped patch); where the patch is flat (smallest eigenvalue well below the others, the
    case where a normal means something) it matches the exact eigenvector derivative to
    O((lambda_0 / lambda_1)^iterations). ``start``, when given, is that value already computed.
    """
    if start is None:
        with torch.no_grad():
            start = smallest_eigenvector(cov.detach())
    n = start
    trace = cov.diagonal(dim1=1, dim2=2).sum(-1)
    eye = torch.eye(3, dtype=cov.dtype, device=cov.device)
    reg = cov + (1e-9 * trace + 1e-30)[:, None, None] * eye
    for _ in range(iterations):
        if _sync_free(cov):  # the direction of reg^-1 n, without the solver's sync (det reg > 0)
            n = (adjugate_sym3(reg) @ n[..., None])[..., 0]
        else:
            n = torch.linalg.solve(reg, n[..., None])[..., 0]
        n = n / n.norm(dim=-1, keepdim=True).clamp(min=1e-300)
    return n


def normal_loss(patches: LocalPatches, deformed: Tensor, geometry: DeformedPatches | None = None) -> Tensor:
    """Normal preservation: mean ``1 - |cos|`` between source and deformed PCA patch normals.

    The deformed patches reuse the source neighbourhoods (as NeuralCage's ``NormalLoss``); the
    absolute cosine makes the term blind to the arbitrary sign of PCA normals.

    Args:
        patches: source patches from :func:`source_patches`.
        deformed: [P, 3] deformed source samples, in the same order.
        geometry: :func:`deformed_patches` of ``patches`` and ``deformed``, if already computed
            (the point-to-surface loss needs the same).
    """
    geometry = geometry if geometry is not None else deformed_patches(patches, deformed)
    n_def = _pca_normals(geometry.cov, start=geometry.normals)
    cos = (n_def * patches.normals.to(geometry.cov.dtype)).sum(-1)
    return (1.0 - cos.abs()).mean()


def point_to_surface_loss(
    patches: LocalPatches,
    deformed: Tensor,
    bend_weight: float = 5.0,
    geometry: DeformedPatches | None = None,
) -> Tensor:
    """NeuralCage's point-to-surface ("p2f", ``LocalFeatureLoss``) detail-preservation term.

    For every sample, the distance to the PCA plane of its kNN patch is computed on the source and
    on the deformed samples (same neighbourhoods; the deformed plane normal is not
    differentiated, as in NeuralCage). The loss is ``mean((|d_src| - |d_def|)^2)`` plus
    ``bend_weight * mean(relu(|d_def| - |d_src|)^2)``, which additionally penalises flat regions
    becoming curved. (NeuralCage compares signed offsets in the second term with normals of
    arbitrary sign; absolute values make it sign-safe.)

    Args:
        patches: source patches from :func:`source_patches`.
        deformed: [P, 3] deformed source samples.
        bend_weight: weight of the flat → curved term (NeuralCage: 5).
        geometry: :func:`deformed_patches` of ``patches`` and ``deformed``, if already computed
            (the normal loss needs the same).
    """
    geometry = geometry if geometry is not None else deformed_patches(patches, deformed)
    d_def = ((deformed - geometry.center) * geometry.normals).sum(-1).abs()
    d_src = patches.offsets.to(deformed.dtype).abs()
    return (d_src - d_def).square().mean() + bend_weight * torch.relu(d_def - d_src).square().mean()


class _FusedPatchTerms(torch.autograd.Function):
    """Per-point normal and point-to-surface terms by the kernel; gradient to the deformed points."""

    @staticmethod
    def forward(ctx, deformed: Tensor, idx: Tensor, normals: Tensor, offsets: Tensor, bend: float):
        from cagegs_ns.ops import native

        normal, p2f, tangents = native.patch_terms(deformed, idx, normals, offsets, bend)
        ctx.save_for_backward(idx, tangents)
        return normal, p2f

    @staticmethod
    def backward(ctx, g_normal: Tensor | None, g_p2f: Tensor | None):
        idx, tangents = ctx.saved_tensors
        num = idx.shape[0]
        g = torch.zeros(num, 2, dtype=tangents.dtype, device=tangents.device)
        if g_normal is not None:
            g[:, 0] = g_normal
        if g_p2f is not None:
            g[:, 1] = g_p2f
        per_slot = (tangents * g[:, None, None, :]).sum(-1)  # [P, k + 1, 3]
        slots = torch.cat([idx, torch.arange(num, device=idx.device)[:, None]], 1)
        grad = torch.zeros(num, 3, dtype=tangents.dtype, device=tangents.device)
        # index_put_ with accumulate sorts the indices: a deterministic sum, as autograd's own
        grad.index_put_((slots.reshape(-1),), per_slot.reshape(-1, 3), accumulate=True)
        return grad, None, None, None, None


def fused_patch_terms(
    patches: LocalPatches, deformed: Tensor, normals: Tensor | None = None, bend_weight: float = 5.0
) -> tuple[Tensor, Tensor]:
    """The per-point terms of :func:`normal_loss` and :func:`point_to_surface_loss` (their means are
    the losses) by one fused kernel of :mod:`cagegs_ns.ops.native`, on the sync-free path's
    formulas (closed-form eigenvector, two adjugate inverse-iteration steps): one launch forward and
    a few backward for what autograd runs as hundreds of small kernels. ``normals`` replaces the
    source patches' normals (as :func:`normal_loss`'s caller may); the kernel must be available
    (:func:`cagegs_ns.ops.native.available`).

    Returns:
        normal [P] (``1 - |cos|``) and p2f [P], differentiable with respect to ``deformed``.
    """
    ref = patches.normals if normals is None else normals
    return _FusedPatchTerms.apply(
        deformed.to(torch.float64), patches.idx, ref.to(torch.float64), patches.offsets, float(bend_weight)
    )


_AXES = {"x": 0, "y": 1, "z": 2}


def symmetry_loss(points: Tensor, axis: str = "x") -> Tensor:
    """Chamfer distance between a point set and its (detached) mirror image.

    NeuralCage's ``SymmetryLoss``; the mirror plane passes through the origin of the normalised
    frame (the bounding-box centre): ``axis="x"`` mirrors x → -x (the plane x = 0).

    Args:
        points: [P, 3] points (deformed samples or cage vertices).
        axis: the coordinate that is negated.
    """
    if axis not in _AXES:
        raise ValueError(f"symmetry axis must be one of 'x', 'y', 'z', got {axis!r}")
    mirror = points.detach().clone()
    mirror[:, _AXES[axis]] = -mirror[:, _AXES[axis]]
    return chamfer_distance(mirror, points)
