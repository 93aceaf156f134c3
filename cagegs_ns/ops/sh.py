"""Rotation of real spherical-harmonic colour coefficients, degrees 1-3 (docs/design.md).

Conventions:
    gsplat's real SH basis and ordering (``gsplat.cuda._torch_impl._eval_sh_bases_fast``, Sloan
    2013): coefficient k of degree l sits at index ``l*l + m`` of the K = (d+1)^2 coefficients;
    ``features_rest`` [N, K-1, 3] drops the degree-0 one, so its indices 0..2 are band 1, 3..7
    band 2, 8..14 band 3. Colour is ``sum_k c_k Y_k(d)`` for a unit view direction d.

Rotating a Gaussian by R means the new colour function satisfies ``f'(R d) = f(d)``, i.e.
``f'(d') = f(R^T d')``. Each band is closed under rotation, so with the band-l basis sampled at
fixed, well-spread unit directions E (more than 2l+1 of them), ``Y_l(R^T E) = Y_l(E) D_l^T`` has the
exact least-squares solution ``D_l = pinv(Y_l(E)) Y_l(R^T E)``. This needs no Wigner-D
conventions, only the basis itself, so it is right for whatever signs the basis uses.
:func:`rotate_sh` never forms D_l: it samples the colour at the rotated directions and projects,
``c'_l = pinv(Y_l(E)) (Y_l(R^T E) c_l)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

NUM_DIRECTIONS = 12
"""Sample directions of the float64 reference path (Fibonacci sphere; cond(Y_l(E)) = 1.03, 1.32
and 3.2 for bands 1-3, so rounding stays at ~1e-15 relative). 32 directions (cond 1.14) give the
same coefficients to 2e-15 at a higher cost."""

NUM_DIRECTIONS_FAST = 12
"""Sample directions of the fast path (Fibonacci sphere; cond(Y_3(E)) = 3.2, float32-safe)."""

_BAND_SLICES = (slice(0, 3), slice(3, 8), slice(8, 15))  # bands 1..3 within features_rest
_PROJECTOR_CACHE: dict[tuple[int, str, torch.dtype], tuple[Tensor, Tensor]] = {}


def _sh_bands_1_to_3(dirs: Tensor, degree: int) -> Tensor:
    """gsplat's SH basis without the constant band: [..., 3] unit dirs -> [..., (d+1)^2 - 1]."""
    x, y, z = dirs.unbind(-1)
    c1 = 0.48860251190292
    out = [-c1 * y, c1 * z, -c1 * x]
    if degree >= 2:
        z2 = z * z
        fc1 = x * x - y * y
        fs1 = 2 * x * y
        tmp_b = -1.092548430592079 * z
        out += [
            0.5462742152960395 * fs1,
            tmp_b * y,
            0.9461746957575601 * z2 - 0.3153915652525201,
            tmp_b * x,
            0.5462742152960395 * fc1,
        ]
    if degree >= 3:
        fc2 = x * fc1 - y * fs1
        fs2 = x * fs1 + y * fc1
        tmp_c = -2.285228997322329 * z2 + 0.4570457994644658
        tmp_b = 1.445305721320277 * z
        out += [
            -0.5900435899266435 * fs2,
            tmp_b * fs1,
            tmp_c * y,
            z * (1.865881662950577 * z2 - 1.119528997770346),
            tmp_c * x,
            tmp_b * fc1,
            -0.5900435899266435 * fc2,
        ]
    return torch.stack(out, -1)


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """Real SH basis in gsplat's convention and ordering.

    Args:
        dirs: [..., 3] directions (normalised here).
        degree: SH degree d in 0..3.

    Returns:
        [..., (d+1)^2] basis values; ``(basis[..., None] * coeffs).sum(-2)`` is gsplat's colour for
        coefficients [..., K, 3].
    """
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    if dirs.shape[-1] != 3:
        raise ValueError(f"dirs must have shape [..., 3], got {tuple(dirs.shape)}")
    dirs = torch.nn.functional.normalize(dirs, dim=-1)
    dc = torch.full_like(dirs[..., :1], 0.2820947917738781)
    if degree == 0:
        return dc
    return torch.cat([dc, _sh_bands_1_to_3(dirs, degree)], -1)


def fibonacci_directions(num: int, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """``num`` well-spread unit directions [num, 3] on the sphere (Fibonacci lattice)."""
    if num < 1:
        raise ValueError(f"need at least one direction, got {num}")
    i = torch.arange(num, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / num
    r = torch.sqrt((1.0 - z * z).clamp(min=0.0))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1).to(dtype=dtype, device=device)


def _projectors(num_dirs: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Sample directions E [S, 3] and the stacked band pseudo-inverses [15, S] (cached)."""
    key = (num_dirs, str(device), dtype)
    if key not in _PROJECTOR_CACHE:
        dirs64 = fibonacci_directions(num_dirs)
        basis = _sh_bands_1_to_3(dirs64, 3)  # [S, 15]
        pinv = torch.cat([torch.linalg.pinv(basis[:, sl]) for sl in _BAND_SLICES], 0)  # [15, S]
        _PROJECTOR_CACHE[key] = (dirs64.to(dtype=dtype, device=device), pinv.to(dtype=dtype, device=device))
    return _PROJECTOR_CACHE[key]


def _check_rotations(rotmats: Tensor, n: int) -> None:
    if tuple(rotmats.shape) != (n, 3, 3):
        raise ValueError(f"R must have shape [N, 3, 3] = {(n, 3, 3)}, got {tuple(rotmats.shape)}")


def _degree_of(num_rest: int) -> int:
    k = num_rest + 1
    d = math.isqrt(k) - 1
    if (d + 1) ** 2 != k or d > 3:
        raise ValueError(f"features_rest has {num_rest} coefficients: not (d+1)^2-1 for d in 0..3")
    return d


def sh_rotation_matrices(rotmats: Tensor, degree: int, num_dirs: int = NUM_DIRECTIONS) -> list[Tensor]:
    """Per-band SH rotation matrices D_l (mostly for tests and analysis).

    Args:
        rotmats: [N, 3, 3] rotations.
        degree: highest band d in 0..3.
        num_dirs: sample directions (more than 2d+1).

    Returns:
        list of d tensors [N, 2l+1, 2l+1] (l = 1..d) with ``c'_l = D_l c_l``; orthogonal for
        orthogonal R.
    """
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    if degree == 0:
        return []
    dirs, pinv = _projectors(num_dirs, rotmats.dtype, rotmats.device)
    rot_dirs = torch.einsum("sj,njk->nsk", dirs, rotmats)  # R^T e_s
    basis = _sh_bands_1_to_3(rot_dirs, degree)  # [N, S, (d+1)^2-1]
    return [torch.einsum("ms,nsk->nmk", pinv[sl], basis[:, :, sl]) for sl in _BAND_SLICES[:degree]]


def rotate_sh(features_rest: Tensor, rotmats: Tensor, num_dirs: int = NUM_DIRECTIONS) -> Tensor:
    """Rotate SH coefficients of degrees 1..3 so that ``f'(R d) = f(d)``.

    Args:
        features_rest: [N, K-1, 3] SH coefficients of bands 1..d (gsplat ordering, see module).
        rotmats: [N, 3, 3] rotations (det +1; e.g. the polar rotation of each Gaussian's J).
        num_dirs: sample directions E; :data:`NUM_DIRECTIONS` (the float64 reference, exact to
            rounding) and :data:`NUM_DIRECTIONS_FAST` (float32) are both 12.

    Returns:
        [N, K-1, 3] rotated coefficients in ``features_rest``'s dtype (computed in the promoted
        dtype of both inputs). Degree 0 (K-1 = 0) returns the input unchanged.
    """
    if features_rest.dim() != 3 or features_rest.shape[-1] != 3:
        raise ValueError(f"features_rest must have shape [N, K-1, 3], got {tuple(features_rest.shape)}")
    n = features_rest.shape[0]
    _check_rotations(rotmats, n)
    degree = _degree_of(features_rest.shape[1])
    if degree == 0:
        return features_rest
    if num_dirs < 2 * degree + 1:
        raise ValueError(
            f"need at least {2 * degree + 1} sample directions for degree {degree}, got {num_dirs}"
        )
    dtype = torch.promote_types(features_rest.dtype, rotmats.dtype)
    coeffs = features_rest.to(dtype)
    dirs, pinv = _projectors(num_dirs, dtype, features_rest.device)
    rot_dirs = torch.einsum("sj,njk->nsk", dirs, rotmats.to(dtype))  # [N, S, 3]: R^T e_s
    basis = _sh_bands_1_to_3(rot_dirs, degree)  # [N, S, K-1]
    out = []
    for sl in _BAND_SLICES[:degree]:
        values = torch.einsum("nsm,nmc->nsc", basis[:, :, sl], coeffs[:, sl])  # f_l(R^T e_s)
        out.append(torch.einsum("ms,nsc->nmc", pinv[sl], values))
    return torch.cat(out, 1).to(features_rest.dtype)
