"""Quaternions and rotation matrices: the package's one conversion each way.

Conventions:
    Quaternions are wxyz (Hamilton). Rotation matrices act on column vectors.
"""

from __future__ import annotations

import torch
from torch import Tensor


def check_mat3(name: str, m: Tensor) -> None:
    """Raise ValueError unless ``m`` has shape [..., 3, 3]."""
    if m.dim() < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape [..., 3, 3], got {tuple(m.shape)}")


def check_quats(quats: Tensor) -> None:
    """Raise ValueError unless ``quats`` has shape [..., 4] (wxyz)."""
    if quats.dim() < 1 or quats.shape[-1] != 4:
        raise ValueError(f"quats must have shape [..., 4] (wxyz), got {tuple(quats.shape)}")


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices of quaternions.

    Args:
        quats: [..., 4] quaternions, wxyz; normalised here (need not be unit). A zero quaternion
            gives the identity.

    Returns:
        [..., 3, 3] rotation matrices (act on column vectors).
    """
    check_quats(quats)
    norm = quats.norm(dim=-1, keepdim=True)
    # Built on the device (fill_, not `unit[0] = 1.0`, which copies a host scalar): CUDA-graph safe.
    unit = torch.zeros(4, dtype=quats.dtype, device=quats.device)
    unit[:1].fill_(1.0)
    q = torch.where(norm > 0, quats / norm.clamp(min=torch.finfo(quats.dtype).tiny), unit)
    w, x, y, z = q.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def rotmat_to_quat(rotmats: Tensor) -> Tensor:
    """Unit quaternions of rotation matrices (Shepperd's method, branch-free).

    Of the four algebraically equivalent formulas, each element uses the one with the largest
    pivot (``1 + trace`` or ``1 + 2 r_ii - trace``), so no square root or division ever sees a
    cancelled quantity. Slightly non-orthogonal input gives the nearest-quaternion's direction.

    Args:
        rotmats: [..., 3, 3] rotation matrices (det +1).

    Returns:
        [..., 4] unit quaternions, wxyz, canonical sign ``w >= 0``.
    """
    check_mat3("rotmats", rotmats)
    r = rotmats
    r00, r01, r02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    r10, r11, r12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    r20, r21, r22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    # Candidate k is 4 q_k q (up to sign), k = w, x, y, z; its pivot t_k = 4 q_k^2.
    t_w = 1 + r00 + r11 + r22
    t_x = 1 + r00 - r11 - r22
    t_y = 1 - r00 + r11 - r22
    t_z = 1 - r00 - r11 + r22
    cand = torch.stack(
        [
            torch.stack([t_w, r21 - r12, r02 - r20, r10 - r01], -1),
            torch.stack([r21 - r12, t_x, r10 + r01, r02 + r20], -1),
            torch.stack([r02 - r20, r10 + r01, t_y, r21 + r12], -1),
            torch.stack([r10 - r01, r02 + r20, r21 + r12, t_z], -1),
        ],
        -2,
    )  # [..., 4, 4]
    best = torch.stack([t_w, t_x, t_y, t_z], -1).argmax(-1)  # [...]
    q = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(q.dtype).tiny)
    return torch.where(q[..., :1] < 0, -q, q)
