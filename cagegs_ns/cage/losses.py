"""Loss terms for learning a cage pair (NeuralCage, Yifan et al. CVPR 2020; DESIGN.md §4).

Every function takes points in the normalised learning frame (see ``cagegs_ns.cage.learn``).

Default weights, as run for the paper's ShapeNet results (``yifita/deep_cage`` readme.md, "The
following command is what we ran to create our results in the paper": ``--loss CD --mvc_weight
0.1 --sym_weight 0.5 --p2f_weight 0.1 --snormal_weight 0.1``; ``--loss_weight`` keeps its
``option.py`` default 1). In that code the two shape-preservation terms (p2f, normal) are ramped
linearly from a tenth of their weight to the full weight over training
(``linear_loss_weight(nepochs, progress, w, w / 10)``); see :func:`ramp_weight`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from cagegs_ns.cage.template import radial_gauge
from cagegs_ns.ops.chamfer import chamfer_distance, knn_indices
from cagegs_ns.types import Cage

NEURALCAGE_WEIGHTS = {"chamfer": 1.0, "mvc": 0.1, "symmetry": 0.5, "p2f": 0.1, "normal": 0.1}
"""NeuralCage's weights for the paper's ShapeNet runs (deep_cage readme.md training command)."""

NEURALCAGE_KNN = 16
"""Neighbourhood size of NeuralCage's ``NormalLoss(nn_size=16)`` and ``LocalFeatureLoss(16)``."""


def ramp_weight(weight: float, progress: float, start_fraction: float = 0.1) -> float:
    """NeuralCage's ``linear_loss_weight``: ``start_fraction * weight`` at progress 0 → ``weight`` at 1."""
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


def source_patches(points: Tensor, k: int = NEURALCAGE_KNN) -> LocalPatches:
    """kNN patches and PCA normals of source samples (no gradient).

    Args:
        points: [P, 3] source samples (normalised frame).
        k: neighbourhood size (NeuralCage: 16).
    """
    with torch.no_grad():
        k = min(k, points.shape[0])
        idx = knn_indices(points, points, k)
        cov, center = _patch_covariance(points.to(torch.float64), idx)
        _, vecs = torch.linalg.eigh(cov)
        normals = vecs[:, :, 0]
        offsets = ((points.to(torch.float64) - center) * normals).sum(-1)
    return LocalPatches(idx=idx, normals=normals, offsets=offsets)


def _pca_normals(cov: Tensor, iterations: int = 2) -> Tensor:
    """Unit smallest-eigenvalue eigenvectors of [P, 3, 3] covariances, differentiable.

    The value comes from ``eigh`` (no gradient); ``iterations`` differentiable inverse-iteration
    steps from it carry the gradient. Unlike the eigenvector gradient of ``eigh`` this stays
    finite where the two largest eigenvalues coincide (a disc-shaped patch); where the patch is
    flat (smallest eigenvalue well below the others, the case where a normal means something) it
    matches the exact eigenvector derivative to O((lambda_0 / lambda_1)^iterations).
    """
    with torch.no_grad():
        n = torch.linalg.eigh(cov.detach())[1][:, :, 0]
    trace = cov.diagonal(dim1=1, dim2=2).sum(-1)
    eye = torch.eye(3, dtype=cov.dtype, device=cov.device)
    reg = cov + (1e-9 * trace + 1e-30)[:, None, None] * eye
    for _ in range(iterations):
        n = torch.linalg.solve(reg, n[..., None])[..., 0]
        n = n / n.norm(dim=-1, keepdim=True).clamp(min=1e-300)
    return n


def normal_loss(patches: LocalPatches, deformed: Tensor) -> Tensor:
    """Normal preservation: mean ``1 - |cos|`` between source and deformed PCA patch normals.

    The deformed patches reuse the source neighbourhoods (as NeuralCage's ``NormalLoss``); the
    absolute cosine makes the term blind to the arbitrary sign of PCA normals.

    Args:
        patches: source patches from :func:`source_patches`.
        deformed: [P, 3] deformed source samples, in the same order.
    """
    cov, _ = _patch_covariance(deformed, patches.idx)
    n_def = _pca_normals(cov)
    cos = (n_def * patches.normals.to(cov.dtype)).sum(-1)
    return (1.0 - cos.abs()).mean()


def point_to_surface_loss(patches: LocalPatches, deformed: Tensor, bend_weight: float = 5.0) -> Tensor:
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
    """
    cov, center = _patch_covariance(deformed, patches.idx)
    with torch.no_grad():
        n_def = torch.linalg.eigh(cov.detach())[1][:, :, 0]
    d_def = ((deformed - center) * n_def).sum(-1).abs()
    d_src = patches.offsets.to(deformed.dtype).abs()
    return (d_src - d_def).square().mean() + bend_weight * torch.relu(d_def - d_src).square().mean()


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
