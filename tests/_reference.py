"""Float64 references that tests compare the package against.

Each one is written the naive way, independently of the package's implementation, so that a test
comparing the two fails when the package is wrong. Conventions: quaternions wxyz, log scales,
rotation matrices acting on column vectors.
"""

from __future__ import annotations

import torch
from torch import Tensor

F64 = torch.float64


def rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] (float64) of quaternions [..., 4] wxyz, normalised here."""
    q = torch.nn.functional.normalize(quats.to(F64), dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)  # fmt: skip


def rotmat_hamilton(quats: Tensor) -> Tensor:
    """Rotation matrices [N, 3, 3] of quaternions [N, 4] wxyz as R v = q v q* (Hamilton products),
    one quaternion at a time."""

    def mul(a: Tensor, b: Tensor) -> Tensor:
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return torch.stack(
            [
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            ]
        )

    out = []
    for qi in quats.to(F64):
        qi = qi / qi.norm()
        conj = qi * torch.tensor([1.0, -1, -1, -1], dtype=qi.dtype)
        cols = [mul(mul(qi, torch.cat([qi.new_zeros(1), e])), conj)[1:] for e in torch.eye(3, dtype=qi.dtype)]
        out.append(torch.stack(cols, -1))
    return torch.stack(out)


def covariance(quats: Tensor, log_scales: Tensor) -> Tensor:
    """Covariances R diag(exp(s))² Rᵀ [N, 3, 3] (float64) of Gaussians with quaternions [N, 4] wxyz
    and log scales [N, 3]."""
    r = rotmat(quats)
    return r @ torch.diag_embed(torch.exp(2 * log_scales.to(F64))) @ r.transpose(-1, -2)


def polar_rotation(m: Tensor) -> Tensor:
    """The rotation factor U Vᵀ of the polar decomposition of one invertible [3, 3] matrix with
    det > 0 (float64)."""
    u, _, vh = torch.linalg.svd(m.to(F64))
    r = u @ vh
    assert torch.linalg.det(r) > 0
    return r


def sh_bands_1_3(d: Tensor) -> Tensor:
    """Real SH basis of degrees 1..3 at unit directions d [P, 3], gsplat's constants and signs: [P, 15]."""
    x, y, z = d.to(F64).unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    c1 = 0.4886025119029199
    return torch.stack(
        [
            -c1 * y, c1 * z, -c1 * x,
            1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
            0.31539156525252005 * (2 * zz - xx - yy), -1.0925484305920792 * x * z,
            0.5462742152960396 * (xx - yy),
            -0.5900435899266435 * y * (3 * xx - yy), 2.890611442640554 * x * y * z,
            -0.4570457994644658 * y * (4 * zz - xx - yy),
            0.3731763325901154 * z * (2 * zz - 3 * xx - 3 * yy),
            -0.4570457994644658 * x * (4 * zz - xx - yy), 1.445305721320277 * z * (xx - yy),
            -0.5900435899266435 * x * (xx - 3 * yy),
        ],
        -1,
    )  # fmt: skip


def chamfer(a: Tensor, b: Tensor) -> Tensor:
    """Squared-L2 Chamfer distance of point sets a [P, 3] and b [Q, 3]: the mean nearest squared
    distance from a to b plus that from b to a, by the full [P, Q] distance matrix."""
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return d.min(1).values.mean() + d.min(0).values.mean()


def protocol_chamfer(a: Tensor, b: Tensor) -> Tensor:
    """:func:`chamfer` of a [P, 3] and b [Q, 3] after centring each on its bounding-box centre and
    dividing by its bounding-box diagonal (the pairs.json protocol), in float64."""

    def norm(p: Tensor) -> Tensor:
        p = p.to(F64)
        lo, hi = p.amin(0), p.amax(0)
        return (p - (lo + hi) / 2) / torch.linalg.norm(hi - lo)

    return chamfer(norm(a), norm(b))
