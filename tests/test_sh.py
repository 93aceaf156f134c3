"""SH rotation, checked with gsplat's own SH evaluation."""

from __future__ import annotations

import pytest
import torch

from cagegs_ns.ops.quaternion import quat_to_rotmat
from cagegs_ns.ops.sh import (
    NUM_DIRECTIONS,
    NUM_DIRECTIONS_FAST,
    rotate_sh,
    sh_basis,
    sh_rotation_matrices,
)

gsplat_impl = pytest.importorskip("gsplat.cuda._torch_impl")

F64 = torch.float64


def _colour(degree: int, dirs: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """gsplat's reference SH colour: dirs [N, D, 3], coeffs [N, K, 3] -> [N, D, 3]."""
    n, d = dirs.shape[:2]
    return gsplat_impl._spherical_harmonics(degree, dirs, coeffs[:, None].expand(n, d, *coeffs.shape[1:]))


def _random(n: int, degree: int, seed: int, dtype=F64, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    coeffs = torch.randn(n, (degree + 1) ** 2, 3, generator=g, dtype=F64)
    rot = quat_to_rotmat(torch.randn(n, 4, generator=g, dtype=F64))
    dirs = torch.nn.functional.normalize(torch.randn(n, 9, 3, generator=g, dtype=F64), dim=-1)
    return coeffs.to(device, dtype), rot.to(device, dtype), dirs.to(device, dtype)


@pytest.mark.parametrize("degree", [1, 2, 3])
@pytest.mark.parametrize(
    "dtype, num_dirs, tol",
    [
        (F64, NUM_DIRECTIONS, 1e-13),
        (F64, 32, 1e-13),
        (torch.float32, NUM_DIRECTIONS_FAST, 1e-5),
    ],
)
def test_rotated_colour_at_rotated_direction(device, degree, dtype, num_dirs, tol):
    """f'(R d) = f(d) with gsplat's evaluation."""
    coeffs, rot, dirs = _random(64, degree, seed=degree, dtype=dtype, device=device)
    rotated = coeffs.clone()
    rotated[:, 1:] = rotate_sh(coeffs[:, 1:], rot, num_dirs)
    assert rotated.dtype == dtype
    before = _colour(degree, dirs, coeffs)
    after = _colour(degree, torch.einsum("nij,ndj->ndi", rot, dirs), rotated)
    assert (after - before).abs().max() < tol * coeffs.abs().max()


def test_identity_leaves_coefficients(device):
    coeffs, _, _ = _random(20, 3, seed=4, device=device)
    eye = torch.eye(3, dtype=F64, device=device).expand(20, 3, 3)
    assert (rotate_sh(coeffs[:, 1:], eye) - coeffs[:, 1:]).abs().max() < 1e-13


def test_basis_matches_gsplat():
    dirs = torch.randn(100, 3, dtype=F64, generator=torch.Generator().manual_seed(5))
    for degree in range(4):
        ref = gsplat_impl._eval_sh_bases_fast((degree + 1) ** 2, torch.nn.functional.normalize(dirs, dim=-1))
        assert (sh_basis(dirs, degree) - ref).abs().max() < 1e-15


def test_rotation_matrices_form_a_representation():
    _, r1, _ = _random(10, 3, seed=6)
    _, r2, _ = _random(10, 3, seed=7)
    d1, d2, d12 = (sh_rotation_matrices(r, 3) for r in (r1, r2, r1 @ r2))
    for a, b, ab in zip(d1, d2, d12, strict=True):
        eye = torch.eye(a.shape[-1], dtype=F64)
        assert (a @ a.transpose(1, 2) - eye).abs().max() < 1e-13  # orthogonal
        assert (a @ b - ab).abs().max() < 1e-13  # D(R1 R2) = D(R1) D(R2)
    # Band 1 is R itself up to gsplat's (y, z, x) ordering and signs.
    perm = torch.tensor([1, 2, 0])
    signs = torch.tensor([-1.0, 1.0, -1.0], dtype=F64)
    ref = signs[:, None] * r1[:, perm][:, :, perm] * signs[None, :]
    assert (d1[0] - ref).abs().max() < 1e-13


def test_degree_zero_and_bad_arguments():
    empty = torch.zeros(5, 0, 3)
    assert rotate_sh(empty, torch.eye(3).expand(5, 3, 3)) is empty
    with pytest.raises(ValueError, match="features_rest has 4 coefficients"):
        rotate_sh(torch.zeros(5, 4, 3), torch.eye(3).expand(5, 3, 3))
    with pytest.raises(ValueError, match="R must have shape"):
        rotate_sh(torch.zeros(5, 3, 3), torch.eye(3).expand(4, 3, 3))
    with pytest.raises(ValueError, match="need at least 7 sample directions"):
        rotate_sh(torch.zeros(5, 15, 3), torch.eye(3).expand(5, 3, 3), num_dirs=6)
    with pytest.raises(ValueError, match="SH degree must be 0..3"):
        sh_basis(torch.zeros(2, 3), 4)
