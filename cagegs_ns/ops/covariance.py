"""The covariance update of deformed Gaussians and the polar rotation of their Jacobians.

Why an SVD of J·R·S: docs/design.md, "Covariance and colour".

Conventions:
    Quaternions are wxyz. Scales are log scales. Rotation matrices act on column vectors, so a
    Gaussian's covariance is ``R diag(exp(s))^2 R^T``.

The reference path (:func:`update_covariance`, :func:`polar_rotation`) runs in float64 with the
Jacobi SVD below on every device: batched 3x3 SVDs are slow in cuSOLVER and in LAPACK, in float64
the two agree to within 1e-13 in covariance and 1e-12 in the polar rotation (tested), and Jacobi
keeps thin scales more accurately. ``method="torch"`` keeps ``torch.linalg.svd`` for comparison. The
fast path (:func:`update_covariance_fast`, :func:`polar_rotation_fast`) is a branch-free one-sided
(Hestenes) Jacobi SVD with a fixed number of sweeps, meant for float32 on GPU (the viewer's λ
slider); in float64 it is the reference path's SVD. One-sided Jacobi works on ``M = (J R) S``
itself, never on ``M^T M``, so it keeps the relative accuracy of small singular values of such
column-scaled matrices (Demmel & Veselić 1992): a Gaussian a million times thinner than it is wide
keeps its thin scale to float32 precision, which an eigensolver on ``M^T M`` or ``J Σ J^T`` cannot
do.

Against the float64 reference the float32 fast path keeps covariances and scales to within 1e-5
relative (tested); its speed is in ``benchmarks/bench_slider.py``.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from cagegs_ns.ops.quaternion import check_mat3, check_quats, quat_to_rotmat, rotmat_to_quat

DEFAULT_MIN_SCALE = 1e-10
"""Absolute floor for deformed scales (before the log), so collapsed axes never give -inf."""

DEFAULT_JACOBI_SWEEPS = 5
"""Sweeps of the fast 3x3 Jacobi SVD; 3x3 converges quadratically, so a few sweeps reach float32
precision on random and strongly graded inputs, and 5 leave a margin."""

_PAIRS = ((0, 1), (0, 2), (1, 2))

SvdMethod = Literal["auto", "torch", "jacobi"]
"""SVD of the float64 reference path: ``torch.linalg.svd``, the float64 Jacobi SVD, or "auto"
(the default: Jacobi, on every device)."""


def _use_jacobi(method: SvdMethod) -> bool:
    if method not in ("auto", "torch", "jacobi"):
        raise ValueError(f"method must be 'auto', 'torch' or 'jacobi', got {method!r}")
    return method != "torch"


def det3(m: Tensor) -> Tensor:
    """Determinants [...] of [..., 3, 3] matrices by the triple product (no LU; any batch size)."""
    return (m[..., 0] * torch.linalg.cross(m[..., 1], m[..., 2], dim=-1)).sum(-1)


def _log_scales(sigma: Tensor, min_scale: float) -> Tensor:
    return torch.log(sigma.clamp(min=min_scale))


def _check_min_scale(min_scale: float) -> None:
    if not (min_scale > 0 and min_scale < float("inf")):
        raise ValueError(f"min_scale must be a positive finite number, got {min_scale}")


def _check_update_args(quats: Tensor, log_scales: Tensor, jac: Tensor) -> None:
    check_quats(quats)
    if quats.dim() != 2:
        raise ValueError(f"quats must have shape [N, 4], got {tuple(quats.shape)}")
    n = quats.shape[0]
    if tuple(log_scales.shape) != (n, 3):
        raise ValueError(f"log_scales must have shape [N, 3] = {(n, 3)}, got {tuple(log_scales.shape)}")
    if tuple(jac.shape) != (n, 3, 3):
        raise ValueError(f"J must have shape [N, 3, 3] = {(n, 3, 3)}, got {tuple(jac.shape)}")


def update_covariance(
    quats: Tensor,
    log_scales: Tensor,
    jac: Tensor,
    min_scale: float = DEFAULT_MIN_SCALE,
    method: SvdMethod = "auto",
) -> tuple[Tensor, Tensor]:
    """Rotation and scales of the deformed covariance ``J Σ J^T`` (float64 reference path).

    ``M = J R S`` is decomposed as ``U diag(σ) V^T`` in float64 (see ``method``); then
    ``R' = U`` with its last column negated where ``det U < 0`` (a rotation even when J is a
    reflection) and ``S' = σ``, so ``R' S'^2 R'^T = M M^T = J Σ J^T`` exactly.

    Args:
        quats: [N, 4] rotations, wxyz (normalised here).
        log_scales: [N, 3] log scales.
        jac: [N, 3, 3] local linear maps (Jacobians of the deformation).
        min_scale: absolute floor on the new scales before the log (never -inf).
        method: the SVD (see :data:`SvdMethod`); "jacobi" and "auto" are
            :func:`update_covariance_fast` in float64.

    Returns:
        quats: [N, 4] unit wxyz quaternions of R', canonical sign (w >= 0).
        log_scales: [N, 3] log of S' (descending), floored at ``log(min_scale)``.
        Both in the inputs' promoted floating dtype. Rows whose M or quaternion is not finite
        (NaN/inf input) keep their input rotation (normalised) and scales.
    """
    _check_update_args(quats, log_scales, jac)
    _check_min_scale(min_scale)
    out_dtype = torch.promote_types(torch.promote_types(quats.dtype, log_scales.dtype), jac.dtype)
    if _use_jacobi(method):
        f64 = torch.float64
        new_q, new_s = update_covariance_fast(quats.to(f64), log_scales.to(f64), jac.to(f64), min_scale)
        return new_q.to(out_dtype), new_s.to(out_dtype)
    q64 = quats.to(torch.float64)
    s64 = log_scales.to(torch.float64)
    rot = quat_to_rotmat(q64)
    m = jac.to(torch.float64) @ (rot * torch.exp(s64)[:, None, :])
    good = torch.isfinite(m).all(-1).all(-1) & torch.isfinite(q64).all(-1)
    eye = torch.eye(3, dtype=torch.float64, device=m.device)
    m = torch.where(good[:, None, None], m, eye)
    u, sigma, _ = torch.linalg.svd(m)
    flip = torch.ones_like(sigma)
    flip[:, 2] = torch.where(det3(u) < 0, -1.0, 1.0)
    new_q = rotmat_to_quat(u * flip[:, None, :])
    new_s = _log_scales(sigma, min_scale)
    keep_q = torch.nn.functional.normalize(q64, dim=-1)
    new_q = torch.where(good[:, None], new_q, keep_q)
    new_s = torch.where(good[:, None], new_s, s64)
    return new_q.to(out_dtype), new_s.to(out_dtype)


def polar_rotation(jac: Tensor, method: SvdMethod = "auto") -> Tensor:
    """Rotation part of the polar decomposition of J (float64 reference path).

    ``J = U diag(σ) V^T`` gives ``R = U diag(1, 1, sign det(U V^T)) V^T``: the rotation closest to
    J in Frobenius norm, det +1 also where det J <= 0 (inverted elements).

    Args:
        jac: [..., 3, 3] matrices. Non-finite matrices give the identity.
        method: the SVD (see :data:`SvdMethod`); "jacobi" and "auto" are :func:`polar_rotation_fast`
            in float64.

    Returns:
        [..., 3, 3] rotations in J's dtype.
    """
    check_mat3("J", jac)
    if _use_jacobi(method):
        flat = jac.reshape(-1, 3, 3).to(torch.float64)
        return polar_rotation_fast(flat).reshape(jac.shape).to(jac.dtype)
    m = jac.to(torch.float64)
    good = torch.isfinite(m).all(-1).all(-1)
    eye = torch.eye(3, dtype=torch.float64, device=m.device)
    m = torch.where(good[..., None, None], m, eye)
    u, _, vh = torch.linalg.svd(m)
    d = torch.where(det3(u @ vh) < 0, -1.0, 1.0)
    u = torch.cat([u[..., :2], u[..., 2:] * d[..., None, None]], -1)
    return (u @ vh).to(jac.dtype)


# --------------------------------------------------------------------------------------------
# Fast path: branch-free batched 3x3 one-sided Jacobi SVD.
# --------------------------------------------------------------------------------------------


def _jacobi_columns(m: Tensor, sweeps: int) -> tuple[list[Tensor], list[Tensor]]:
    """One-sided Jacobi on the columns of ``m`` [N, 3, 3]: returns the columns of ``M V``
    (mutually orthogonal, norms = singular values) and of V, each as 3 tensors [N, 3].

    Works on structure-of-arrays [N] tensors (one per matrix entry): coalesced on GPU and far
    faster than [N, 3] tensors with size-3 reductions on CPU.
    """
    a = [[m[:, i, j] for i in range(3)] for j in range(3)]  # a[column][row] -> [N]
    one = torch.ones_like(m[:, 0, 0])
    zero = torch.zeros_like(one)
    v = [[one if i == j else zero for i in range(3)] for j in range(3)]
    tiny = torch.finfo(m.dtype).tiny
    eps = torch.finfo(m.dtype).eps
    for _ in range(sweeps):
        for p, q in _PAIRS:
            ap, aq = a[p], a[q]
            alpha = ap[0] * ap[0] + ap[1] * ap[1] + ap[2] * ap[2]
            beta = aq[0] * aq[0] + aq[1] * aq[1] + aq[2] * aq[2]
            gamma = ap[0] * aq[0] + ap[1] * aq[1] + ap[2] * aq[2]
            # Rotate only where the pair is not yet orthogonal to working precision.
            active = gamma.abs() > eps * torch.sqrt(alpha * beta) + tiny
            gamma_safe = torch.where(active, gamma, one)
            zeta = (beta - alpha) / (2.0 * gamma_safe)
            t = torch.copysign(one, zeta) / (zeta.abs() + torch.sqrt(1.0 + zeta * zeta))
            t = torch.where(active & torch.isfinite(t), t, zero)
            c = torch.rsqrt(1.0 + t * t)
            s = c * t
            a[p] = [c * x - s * y for x, y in zip(ap, aq, strict=True)]
            a[q] = [s * x + c * y for x, y in zip(ap, aq, strict=True)]
            vp, vq = v[p], v[q]
            v[p] = [c * x - s * y for x, y in zip(vp, vq, strict=True)]
            v[q] = [s * x + c * y for x, y in zip(vp, vq, strict=True)]
    return [torch.stack(col, -1) for col in a], [torch.stack(col, -1) for col in v]


def _sorted_frame(cols: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """Sort orthogonal columns by norm (descending) and build a right-handed orthonormal frame.

    Returns:
        order: [N, 3] column permutation (descending norms).
        sigma: [N, 3] sorted norms.
        frame: [N, 3, 3] rotation whose first two columns are the two longest columns normalised
            (Gram-Schmidt re-orthogonalised) and whose third is their cross product. Rank
            deficiency falls back to any completing frame.
    """
    stacked = torch.stack(cols, -1)  # [N, 3, 3] columns
    norms = stacked.norm(dim=-2)  # [N, 3]
    sigma, order = norms.sort(dim=-1, descending=True)
    stacked = torch.gather(stacked, -1, order[:, None, :].expand(-1, 3, -1))
    tiny = torch.finfo(stacked.dtype).tiny
    eps = torch.finfo(stacked.dtype).eps
    ex = torch.zeros_like(stacked[..., 0])
    ex[..., 0].fill_(1.0)  # fill_ keeps it on the device (CUDA-graph safe)
    ey = torch.zeros_like(ex)
    ey[..., 1].fill_(1.0)
    u0 = stacked[..., 0]
    ok0 = sigma[:, :1] > tiny
    u0 = torch.where(ok0, u0 / sigma[:, :1].clamp(min=tiny), ex)
    # A vector not parallel to u0 to complete the frame if column 1 vanished.
    helper = torch.where(u0[..., :1].abs() < 0.9, ex, ey)
    u1 = stacked[..., 1]
    ok1 = sigma[:, 1:2] > eps * sigma[:, :1] + tiny
    u1 = torch.where(ok1, u1, helper)
    u1 = u1 - (u1 * u0).sum(-1, keepdim=True) * u0
    u1 = u1 / u1.norm(dim=-1, keepdim=True).clamp(min=tiny)
    u2 = torch.linalg.cross(u0, u1, dim=-1)
    return order, sigma, torch.stack([u0, u1, u2], -1)


def svd3_jacobi(m: Tensor, sweeps: int = DEFAULT_JACOBI_SWEEPS) -> tuple[Tensor, Tensor, Tensor]:
    """Batched 3x3 SVD by one-sided Jacobi with a fixed number of sweeps (branch-free).

    Args:
        m: [N, 3, 3] matrices (float32 or float64, any device).
        sweeps: number of cyclic sweeps (3 rotations each).

    Returns:
        u: [N, 3, 3] rotation (det +1), v: [N, 3, 3] rotation (det +1) and sigma: [N, 3] signed
        singular values (descending in magnitude; the last one carries the sign of det M) such
        that ``m ≈ u diag(sigma) v^T``.
    """
    check_mat3("m", m)
    if m.dim() != 3:
        raise ValueError(f"m must have shape [N, 3, 3], got {tuple(m.shape)}")
    a, v = _jacobi_columns(m, sweeps)
    order, sigma, u = _sorted_frame(a)
    vs = torch.gather(torch.stack(v, -1), -1, order[:, None, :].expand(-1, 3, -1))
    # Make V right-handed too; its flipped last column moves the sign onto sigma_3.
    det_v = det3(vs)
    vs = torch.cat([vs[..., :2], vs[..., 2:] * torch.where(det_v < 0, -1.0, 1.0)[:, None, None]], -1)
    sign3 = torch.where(((u[..., 2] * (m @ vs[..., 2:]).squeeze(-1)).sum(-1)) < 0, -1.0, 1.0)
    sigma = torch.cat([sigma[:, :2], sigma[:, 2:] * sign3[:, None]], -1)
    return u, sigma, vs


def update_covariance_fast(
    quats: Tensor,
    log_scales: Tensor,
    jac: Tensor,
    min_scale: float = DEFAULT_MIN_SCALE,
    sweeps: int = DEFAULT_JACOBI_SWEEPS,
) -> tuple[Tensor, Tensor]:
    """Fast version of :func:`update_covariance` in the inputs' dtype (float32 on GPU).

    One-sided Jacobi orthogonalises the columns of ``M = J R S``: ``M V = [m_0 m_1 m_2]`` with
    ``m_i`` orthogonal, hence ``M M^T = Σ m_i m_i^T`` and ``R' = [m_i / |m_i|]``, ``S' = |m_i|``
    with no eigen-decomposition of ``M^T M``. In float32, scales keep a relative accuracy of about
    ``cond(J) * 1e-6`` however thin the Gaussian (see the module docstring).

    Args:
        quats: [N, 4] rotations, wxyz (normalised here).
        log_scales: [N, 3] log scales.
        jac: [N, 3, 3] local linear maps.
        min_scale: absolute floor on the new scales before the log.
        sweeps: Jacobi sweeps.

    Returns:
        quats: [N, 4] unit wxyz quaternions (w >= 0); log_scales: [N, 3] (descending). Rows with
        non-finite M keep their inputs (normalised quaternion).
    """
    _check_update_args(quats, log_scales, jac)
    _check_min_scale(min_scale)
    dtype = torch.promote_types(torch.promote_types(quats.dtype, log_scales.dtype), jac.dtype)
    rot = quat_to_rotmat(quats.to(dtype))
    m = jac.to(dtype) @ (rot * torch.exp(log_scales.to(dtype))[:, None, :])
    good = torch.isfinite(m).all(-1).all(-1) & torch.isfinite(quats).all(-1)
    m = torch.where(good[:, None, None], m, torch.eye(3, dtype=dtype, device=m.device))
    a, _ = _jacobi_columns(m, sweeps)
    _, sigma, frame = _sorted_frame(a)
    keep_q = torch.nn.functional.normalize(quats.to(dtype), dim=-1)
    new_q = torch.where(good[:, None], rotmat_to_quat(frame), keep_q)
    new_s = torch.where(good[:, None], _log_scales(sigma, min_scale), log_scales.to(dtype))
    return new_q, new_s


def polar_rotation_fast(jac: Tensor, sweeps: int = DEFAULT_JACOBI_SWEEPS) -> Tensor:
    """Fast version of :func:`polar_rotation` (branch-free Jacobi SVD, the input's dtype).

    Args:
        jac: [N, 3, 3] matrices; non-finite ones give the identity.
        sweeps: Jacobi sweeps.

    Returns:
        [N, 3, 3] rotations (det +1).
    """
    check_mat3("J", jac)
    if jac.dim() != 3:
        raise ValueError(f"J must have shape [N, 3, 3], got {tuple(jac.shape)}")
    good = torch.isfinite(jac).all(-1).all(-1)
    m = torch.where(good[:, None, None], jac, torch.eye(3, dtype=jac.dtype, device=jac.device))
    u, _, v = svd3_jacobi(m, sweeps)
    # U and V are both right-handed, so U V^T = U diag(1, 1, sign det(U V^T)) V^T of the SVD.
    return u @ v.transpose(-1, -2)
