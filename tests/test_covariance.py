"""Polar rotations and the covariance update (reference and fast paths)."""

from __future__ import annotations

import math

import pytest
import torch
from _reference import covariance as _cov

from cagegs_ns.ops.covariance import (
    det3,
    polar_rotation,
    polar_rotation_fast,
    svd3_jacobi,
    update_covariance,
    update_covariance_fast,
)
from cagegs_ns.ops.quaternion import quat_to_rotmat

F64 = torch.float64


def _gaussians(n: int, seed: int, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    quats = torch.randn(n, 4, generator=g, dtype=F64) * 3  # not unit, as in checkpoints
    log_scales = torch.randn(n, 3, generator=g, dtype=F64) * 1.5 - 3
    log_scales[: n // 4, 2] = log_scales[: n // 4, 0] - 14  # 1e6 times thinner than wide
    jac = torch.eye(3, dtype=F64) + 0.3 * torch.randn(n, 3, 3, generator=g, dtype=F64)
    jac[: n // 5] = jac[: n // 5] * torch.tensor([1.0, 1.0, -1.0], dtype=F64)  # reflections
    return quats.to(device), log_scales.to(device), jac.to(device)


def _rel(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().amax((-1, -2)) / b.abs().amax((-1, -2))


# ----------------------------------------------------------------------------- reference path


@pytest.mark.parametrize("method", ["torch", "jacobi"])
def test_update_covariance_equals_j_sigma_jt(device, method):
    quats, log_scales, jac = _gaussians(400, seed=2, device=device)
    q2, s2 = update_covariance(quats, log_scales, jac, method=method)
    ref = jac @ _cov(quats, log_scales) @ jac.transpose(1, 2)
    assert _rel(_cov(q2, s2), ref).max() < 1e-10
    assert (q2.norm(dim=1) - 1).abs().max() < 1e-14 and (q2[:, 0] >= 0).all()
    assert (s2[:, :-1] >= s2[:, 1:]).all()  # descending


@pytest.mark.parametrize("method", ["torch", "jacobi"])
def test_affine_map_maps_every_covariance(method):
    quats, log_scales, _ = _gaussians(300, seed=3)
    a = torch.tensor([[1.2, 0.3, -0.1], [0.0, 0.7, 0.4], [0.2, -0.5, 1.5]], dtype=F64)
    q2, s2 = update_covariance(quats, log_scales, a.expand(300, 3, 3), method=method)
    assert _rel(_cov(q2, s2), a @ _cov(quats, log_scales) @ a.T).max() < 1e-10


@pytest.mark.parametrize("method", ["torch", "jacobi"])
def test_reflection_gives_rotation_and_psd_covariance(method):
    quats, log_scales, _ = _gaussians(100, seed=4)
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=F64)) @ torch.diag(
        torch.tensor([1.0, 2.0, 0.5], dtype=F64)
    )
    q2, s2 = update_covariance(quats, log_scales, mirror.expand(100, 3, 3), method=method)
    r2 = quat_to_rotmat(q2)
    assert (det3(r2) - 1).abs().max() < 1e-13
    cov = _cov(q2, s2)
    assert _rel(cov, mirror @ _cov(quats, log_scales) @ mirror.T).max() < 1e-10
    assert (torch.linalg.eigvalsh(cov) > -1e-15).all()


@pytest.mark.parametrize("method", ["torch", "jacobi"])
def test_polar_rotation(method):
    g = torch.Generator().manual_seed(5)
    rot = quat_to_rotmat(torch.randn(50, 4, generator=g, dtype=F64))
    a = torch.randn(50, 3, 3, generator=g, dtype=F64)
    spd = a @ a.transpose(1, 2) + 0.1 * torch.eye(3, dtype=F64)
    assert (polar_rotation(rot @ spd, method) - rot).abs().max() < 1e-12
    flipped = polar_rotation(rot @ spd @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64)), method)
    assert (det3(flipped) - 1).abs().max() < 1e-13
    assert (flipped @ flipped.transpose(1, 2) - torch.eye(3, dtype=F64)).abs().max() < 1e-13
    assert torch.equal(
        polar_rotation(torch.full((1, 3, 3), float("nan"), dtype=F64), method)[0], torch.eye(3, dtype=F64)
    )
    assert polar_rotation(spd[0], method).shape == (3, 3)  # a single matrix too


def test_jacobi_reference_agrees_with_torch_svd():
    """The float64 Jacobi SVD (the reference path's SVD on CUDA) against torch.linalg.svd, on
    random, strongly graded (1e3 : 1 : 1e-3) and very thin (1e-6 relative) Gaussians."""
    g = torch.Generator().manual_seed(21)
    n = 3000
    quats = torch.randn(n, 4, generator=g, dtype=F64)
    log_scales = torch.randn(n, 3, generator=g, dtype=F64) * 2 - 3
    log_scales[:300, 2] -= 14.0
    jac = torch.eye(3, dtype=F64) + 0.5 * torch.randn(n, 3, 3, generator=g, dtype=F64)
    jac[300:600] *= torch.tensor([1e3, 1.0, 1e-3], dtype=F64)
    q_t, s_t = update_covariance(quats, log_scales, jac, method="torch")
    q_j, s_j = update_covariance(quats, log_scales, jac, method="jacobi")
    assert _rel(_cov(q_j, s_j), _cov(q_t, s_t)).max() < 1e-13
    # Log scales (relative scale errors): the thin, graded and nearly singular cases sit at the
    # conditioning limit of M = J R S in float64, ~1e-9 for both SVDs (checked with mpmath).
    assert (s_j - s_t).abs().median() < 1e-14
    assert (s_j - s_t).abs().max() < 1e-8
    assert (polar_rotation(jac, "jacobi") - polar_rotation(jac, "torch")).abs().max() < 1e-12
    with pytest.raises(ValueError, match="method"):
        update_covariance(quats, log_scales, jac, method="lapack")


def test_tiny_and_zero_scales_are_floored():
    quats, _, _ = _gaussians(4, seed=6)
    log_scales = torch.tensor(
        [[0.0, -60.0, -math.inf], [-1.0, -1.0, -1.0], [0.0, 0.0, 0.0], [-2.0, -3.0, -4.0]], dtype=F64
    )
    rank1 = torch.tensor([[1.0, 0, 0], [0, 0, 0], [0, 0, 0]], dtype=F64)
    jac = torch.stack([torch.eye(3, dtype=F64), rank1, torch.zeros(3, 3, dtype=F64), torch.eye(3, dtype=F64)])
    for fn in (update_covariance, update_covariance_fast):
        q2, s2 = fn(quats, log_scales, jac, min_scale=1e-10)
        assert torch.isfinite(q2).all() and torch.isfinite(s2).all()
        assert s2.min() >= math.log(1e-10) - 1e-12
        assert (s2[2] == math.log(1e-10)).all()  # J = 0 collapses the Gaussian to the floor
        assert (s2[1, 1:] == math.log(1e-10)).all()  # rank-1 J keeps one axis


def test_non_finite_rows_are_kept():
    quats, log_scales, jac = _gaussians(4, seed=7)
    jac[1, 0, 0] = float("nan")
    quats[2, 1] = float("inf")
    for fn in (update_covariance, update_covariance_fast):
        q2, s2 = fn(quats, log_scales, jac)
        assert torch.equal(s2[1], log_scales[1]) and torch.equal(s2[2], log_scales[2])
        assert torch.allclose(q2[1], torch.nn.functional.normalize(quats[1], dim=0))
        assert torch.isfinite(q2[[0, 1, 3]]).all() and torch.isfinite(s2).all()


def test_bad_arguments_raise():
    quats, log_scales, jac = _gaussians(4, seed=8)
    with pytest.raises(ValueError, match="quats must have shape"):
        update_covariance(quats[:, :3], log_scales, jac)
    with pytest.raises(ValueError, match="log_scales must have shape"):
        update_covariance(quats, log_scales[:3], jac)
    with pytest.raises(ValueError, match="J must have shape"):
        update_covariance(quats, log_scales, jac[:, :2])
    with pytest.raises(ValueError, match="min_scale must be a positive finite number"):
        update_covariance(quats, log_scales, jac, min_scale=0.0)
    with pytest.raises(ValueError, match="must have shape"):
        polar_rotation(jac[:, :2])


# ----------------------------------------------------------------------------- fast path


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (F64, 1e-9)])
def test_fast_path_matches_reference(device, dtype, tol):
    quats, log_scales, jac = _gaussians(2000, seed=9, device=device)
    keep = torch.linalg.cond(jac) < 50  # a fair comparison: float32 cannot do better than cond(J)·eps
    quats, log_scales, jac = quats[keep], log_scales[keep], jac[keep]
    q_ref, s_ref = update_covariance(quats, log_scales, jac)
    q_fast, s_fast = update_covariance_fast(quats.to(dtype), log_scales.to(dtype), jac.to(dtype))
    assert q_fast.dtype == dtype and s_fast.dtype == dtype
    # Scales (also of the 1e6-thin Gaussians) to relative precision, covariances too.
    assert (torch.exp(s_fast.to(F64) - s_ref) - 1).abs().max() < tol
    assert _rel(_cov(q_fast, s_fast), _cov(q_ref, s_ref)).max() < tol
    assert (quat_to_rotmat(q_fast.to(F64)).det() - 1).abs().max() < 10 * tol
    rot_fast = polar_rotation_fast(jac.to(dtype)).to(F64)
    assert (rot_fast - polar_rotation(jac)).abs().max() < tol


def test_svd3_jacobi_reconstructs(device):
    g = torch.Generator().manual_seed(10)
    m = torch.randn(300, 3, 3, generator=g, dtype=F64).to(device)
    m[:10, :, 2] = 0.0  # rank 2
    m[10:20] = torch.outer(torch.ones(3, dtype=F64), torch.arange(3, dtype=F64)).to(device)  # rank 1
    u, sigma, v = svd3_jacobi(m)
    assert (u @ torch.diag_embed(sigma) @ v.transpose(1, 2) - m).abs().max() < 1e-12
    for q in (u, v):
        assert (q @ q.transpose(1, 2) - torch.eye(3, dtype=F64, device=device)).abs().max() < 1e-13
        assert (det3(q) - 1).abs().max() < 1e-13
    assert (sigma[:, 0] >= sigma[:, 1]).all() and (sigma[:, 1] >= sigma[:, 2].abs()).all()
    assert torch.equal(torch.sign(sigma[20:, 2]), torch.sign(det3(m[20:])))
