"""Quaternion ↔ rotation-matrix conversions against the float64 Hamilton-product reference."""

from __future__ import annotations

import torch
from _reference import rotmat_hamilton as _naive_rotmat

from cagegs_ns.ops.covariance import det3
from cagegs_ns.ops.quaternion import quat_to_rotmat, rotmat_to_quat

F64 = torch.float64


def test_quat_to_rotmat_matches_hamilton_product(device):
    q = torch.randn(20, 4, dtype=F64, generator=torch.Generator().manual_seed(0)) * 2
    r = quat_to_rotmat(q.to(device)).cpu()
    assert (r - _naive_rotmat(q)).abs().max() < 1e-14
    assert (r @ r.transpose(1, 2) - torch.eye(3, dtype=F64)).abs().max() < 1e-14
    assert (det3(r) - 1).abs().max() < 1e-14


def test_quaternion_round_trip(device):
    g = torch.Generator().manual_seed(1)
    q = torch.nn.functional.normalize(torch.randn(500, 4, generator=g, dtype=F64), dim=-1)
    # Hard cases for naive formulas: 180° turns (trace = -1) and near-identity.
    axes = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=F64), dim=-1)
    q = torch.cat(
        [q, torch.cat([torch.zeros(50, 1, dtype=F64), axes], 1), torch.tensor([[1.0, 1e-9, 0, 0]], dtype=F64)]
    )
    q = q.to(device)
    back = rotmat_to_quat(quat_to_rotmat(q))
    canon = torch.where(q[:, :1] < 0, -q, q)
    canon = torch.nn.functional.normalize(canon, dim=-1)
    # w = 0 quaternions are canonical only up to sign: compare rotations there.
    same = (back - canon).abs().amax(1) < 1e-12
    assert same[:500].all()
    assert (quat_to_rotmat(back) - quat_to_rotmat(q)).abs().max() < 1e-14
    assert (back[:, 0] >= 0).all() and (back.norm(dim=1) - 1).abs().max() < 1e-15


def test_zero_quaternion_is_identity():
    assert torch.equal(quat_to_rotmat(torch.zeros(1, 4, dtype=F64))[0], torch.eye(3, dtype=F64))


def test_bad_shapes_raise():
    import pytest

    with pytest.raises(ValueError, match="wxyz"):
        quat_to_rotmat(torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 3\]"):
        rotmat_to_quat(torch.zeros(3, 4))
