"""Mean value coordinates for closed triangle cages (Ju, Schaefer, Warren 2005).

Conventions:
    Cage faces are wound outward (counter-clockwise seen from outside). With that winding the
    unnormalised weight sum ``W = sum_j w_j`` is positive inside the cage and negative outside,
    which gives an inside test for free.

All maths runs in float64. Every function here is written without in-place updates and with
guarded denominators, so reverse-mode (cage learning) and forward-mode AD (exact Jacobians) both
flow through it. Within :func:`cagegs_ns.ops.native.fused_kernels` (cage learning), float64
coordinates with respect to a cage whose vertices are the variables come from the fused kernel of
:mod:`cagegs_ns.ops.native` instead: the same formula, snapping and values, with the gradient
with respect to the vertices in one pass.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import torch
from torch import Tensor

# Distances are measured relative to the cage's bounding-box diagonal.
_EPS_VERTEX = 1e-12
_EPS_FACE = 1e-12
_EPS_DEGENERATE = 1e-13

DEFAULT_CHUNK_ELEMENTS = 65_536
"""Default budget of (points × faces) pairs processed at once on CPU (cache-sized chunks are the
fastest there); memory is ~60 × 8 bytes per pair, ~0.9 KB per pair while a Jacobian is taken."""

CUDA_CHUNK_ELEMENTS = 8_388_608
"""Budget of (points × faces) pairs per chunk on CUDA, where larger launches amortise overhead
(the peak memory grows with it, about 0.9 KB a pair while a Jacobian is taken)."""


def _norm3(x: Tensor, y: Tensor, z: Tensor) -> Tensor:
    return torch.sqrt(torch.clamp(x * x + y * y + z * z, min=1e-300))


def _safe_norm(x: Tensor) -> Tensor:
    return torch.sqrt(torch.clamp((x * x).sum(-1), min=1e-300))


def default_chunk_elements(device: torch.device | str | None = None) -> int:
    """Point-face pairs per chunk that run fastest on ``device`` (CPU: cache-sized; CUDA: larger)."""
    if device is not None and torch.device(device).type == "cuda":
        return CUDA_CHUNK_ELEMENTS
    return DEFAULT_CHUNK_ELEMENTS


def mvc_unnormalised(points: Tensor, verts: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
    """Unnormalised mean value weights of points with respect to a cage (no chunking).

    Args:
        points: [P, 3] query points.
        verts: [V, 3] cage vertices.
        faces: [F, 3] int64 vertex indices, outward winding.

    Returns:
        w: [P, V] weights. Inside an outward cage they are proportional to the coordinates and
            sum to W > 0; outside W < 0. Points on a vertex get a one-hot row and points on a
            face the barycentric row (both with W = 1).
        on_surface: [P] bool, True where the point was snapped to a vertex or a face.
    """
    dtype = torch.promote_types(points.dtype, verts.dtype)
    points = points.to(dtype)
    verts = verts.to(dtype)
    num_p, num_v = points.shape[0], verts.shape[0]
    device = points.device
    scale = (verts.detach().amax(0) - verts.detach().amin(0)).norm().clamp(min=1e-300)

    # Structure-of-arrays layout: every per-(point, face) quantity is a contiguous [P, F] tensor,
    # which is several times faster than reductions over a trailing dimension of size 3.
    diff = verts[None, :, :] - points[:, None, :]  # [P, V, 3]
    dx, dy, dz = diff.unbind(-1)  # 3 x [P, V]
    dist = _norm3(dx, dy, dz)  # [P, V]
    ux, uy, uz = dx / dist, dy / dist, dz / dist

    # Points on a vertex: one-hot.
    on_vertex_pv = dist < _EPS_VERTEX * scale  # [P, V]
    on_vertex = on_vertex_pv.any(1)  # [P]

    corners = [faces[:, k] for k in range(3)]
    u = [(ux[:, c], uy[:, c], uz[:, c]) for c in corners]  # 3 corners x 3 components x [P, F]
    d = [dist[:, c] for c in corners]  # 3 x [P, F]

    # theta_k is the arc opposite corner k (between u_{k+1} and u_{k-1}); atan2 form is exact
    # everywhere, including near-antipodal vectors.
    theta = []
    for k in range(3):
        a, b = u[(k + 1) % 3], u[(k + 2) % 3]
        dn = _norm3(a[0] - b[0], a[1] - b[1], a[2] - b[2])
        sm = _norm3(a[0] + b[0], a[1] + b[1], a[2] + b[2])
        theta.append(2.0 * torch.atan2(dn, sm))
    h = 0.5 * (theta[0] + theta[1] + theta[2])  # [P, F]
    sin_t = [torch.sin(t) for t in theta]

    # Point on the face (pi - h ~ 0): barycentric weights (below).
    on_face_pf = (math.pi - h) < _EPS_FACE

    # Orientation of the spherical triangle; piecewise constant, so no gradient is needed.
    with torch.no_grad():
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = [tuple(t.detach() for t in uk) for uk in u]
        sign = torch.sign(ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx))
    sin_h = torch.sin(h)
    # q_k = 1 + c_k, computed directly so that s_k = sqrt((1-c_k)(1+c_k)) has no cancellation
    # close to a face (where c_k -> -1).
    q = []
    denom_small = torch.zeros_like(on_face_pf)
    for k in range(3):
        den = sin_t[(k + 1) % 3] * sin_t[(k + 2) % 3]
        small = den.abs() < _EPS_DEGENERATE
        denom_small = denom_small | small
        den_safe = torch.where(small, torch.ones_like(den), den)
        q.append(2.0 * sin_h * torch.sin(h - theta[k]) / den_safe)
    s = []
    s_min = torch.full_like(h, math.inf)
    for k in range(3):
        prod = (2.0 - q[k]) * q[k]
        sk = sign * torch.sqrt(torch.clamp(prod, min=1e-300)) * (prod > 0)
        s.append(sk)
        s_min = torch.minimum(s_min, sk.detach().abs())
    degenerate = denom_small | (s_min <= _EPS_DEGENERATE)
    regular = ~(degenerate | on_face_pf)

    w_face = []
    for k in range(3):
        kp, km = (k + 1) % 3, (k + 2) % 3
        c_p, c_m = q[kp] - 1.0, q[km] - 1.0
        num = theta[k] - c_p * theta[km] - c_m * theta[kp]
        den = d[k] * sin_t[kp] * s[km]
        den_safe = torch.where(regular, den, torch.ones_like(den))
        w_face.append(torch.where(regular, num / den_safe, torch.zeros_like(num)))
    w_face_t = torch.stack(w_face, -1)  # [P, F, 3]

    # Scatter face-corner weights onto vertices with a one-hot matmul (AD-friendly, no scatter).
    # Built by comparison, not by an indexed write of a Python scalar (a host-to-device copy that
    # CUDA-graph capture refuses).
    incidence = (faces.reshape(-1)[:, None] == torch.arange(num_v, device=device)[None, :]).to(dtype)
    w = w_face_t.reshape(num_p, -1) @ incidence  # [P, V]

    # Face snapping: barycentric weights on the first face the point lies on, from the
    # sub-triangle areas (computed for that face only).
    on_face = on_face_pf.any(1) & ~on_vertex
    first_face = torch.argmax(on_face_pf.to(torch.int8), dim=1)  # [P]
    face_verts = faces[first_face]  # [P, 3]
    p = torch.gather(diff, 1, face_verts[:, :, None].expand(-1, -1, 3))  # [P, 3, 3]
    area = [_safe_norm(torch.cross(p[:, (k + 1) % 3], p[:, (k + 2) % 3], dim=-1)) for k in range(3)]
    bary = torch.stack(area, -1)  # [P, 3]
    bary = bary / bary.sum(-1, keepdim=True).clamp(min=1e-300)
    w_bary = torch.zeros(num_p, num_v, dtype=dtype, device=device).scatter(1, face_verts, bary)

    w_vertex = on_vertex_pv.to(dtype)
    w_vertex = w_vertex / w_vertex.sum(1, keepdim=True).clamp(min=1.0)

    w = torch.where(on_face[:, None], w_bary, w)
    w = torch.where(on_vertex[:, None], w_vertex, w)
    return w, on_vertex | on_face


def _use_fused(points: Tensor, verts: Tensor) -> bool:
    """Within :func:`cagegs_ns.ops.native.fused_kernels`: float64 points without gradient (the
    cage's vertices may have one) take the fused kernel (``wsum`` is then not differentiable)."""
    from cagegs_ns.ops.native import fused_kernels_on

    if not fused_kernels_on() or points.requires_grad or points.device != verts.device:
        return False
    if points.dtype != torch.float64 or verts.dtype != torch.float64:
        return False
    from torch.autograd.forward_ad import unpack_dual

    return unpack_dual(verts).tangent is None and unpack_dual(points).tangent is None


class _FusedCoordinates(torch.autograd.Function):
    """phi and W by the fused kernel; the backward gives the cage vertices' gradient only."""

    @staticmethod
    def forward(ctx, points: Tensor, verts: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
        from cagegs_ns.ops import native

        phi, wsum, wraw, mode = native.phi(points, verts, faces)
        ctx.save_for_backward(points, verts, faces, phi, wraw, mode)
        ctx.mark_non_differentiable(wsum)
        return phi, wsum

    @staticmethod
    def backward(ctx, grad_phi: Tensor | None, _grad_wsum: Tensor | None):
        from cagegs_ns.ops import native

        points, verts, faces, phi, wraw, mode = ctx.saved_tensors
        if grad_phi is None or not ctx.needs_input_grad[1]:
            return None, None, None
        return None, native.phi_vjp(points, verts, faces, phi, wraw, mode, grad_phi), None


def mean_value_coordinates(points: Tensor, verts: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
    """Normalised mean value coordinates (no chunking; differentiable).

    Args:
        points: [P, 3] query points.
        verts: [V, 3] cage vertices.
        faces: [F, 3] int64 faces, outward winding.

    Returns:
        phi: [P, V] coordinates, rows sum to 1, ``phi @ verts == points`` (linear precision).
        wsum: [P] unnormalised sum W: > 0 inside the cage, < 0 outside.
    """
    if _use_fused(points, verts):
        return _FusedCoordinates.apply(points, verts, faces)
    w, on_surface = mvc_unnormalised(points, verts, faces)
    wsum = w.sum(1)
    safe = torch.where(wsum.abs() > 1e-300, wsum, torch.ones_like(wsum))
    phi = w / safe[:, None]
    wsum = torch.where(on_surface, torch.ones_like(wsum), wsum)
    return phi, wsum


def chunk_slices(num: int, num_faces: int, chunk_elements: int | None = None) -> Iterator[slice]:
    """Slices over ``num`` points so each chunk holds about ``chunk_elements`` point-face pairs."""
    budget = chunk_elements or DEFAULT_CHUNK_ELEMENTS
    step = max(1, budget // max(1, num_faces))
    for start in range(0, num, step):
        yield slice(start, min(num, start + step))


def mean_value_coordinates_chunked(
    points: Tensor, verts: Tensor, faces: Tensor, chunk_elements: int | None = None
) -> tuple[Tensor, Tensor]:
    """Chunked, no-grad version of :func:`mean_value_coordinates` for many points.

    Returns the same ``phi`` [P, V] and ``wsum`` [P] in float64. For millions of points prefer
    consuming chunks directly (see ``cagegs_ns.ops.deform``), which never holds all of phi.
    """
    verts = verts.to(device=points.device, dtype=torch.float64)
    faces = faces.to(points.device)
    phis, wsums = [], []
    budget = chunk_elements or default_chunk_elements(points.device)
    with torch.no_grad():
        for sl in chunk_slices(points.shape[0], faces.shape[0], budget):
            phi, wsum = mean_value_coordinates(points[sl].to(torch.float64), verts, faces)
            phis.append(phi)
            wsums.append(wsum)
    if not phis:
        return verts.new_zeros(0, verts.shape[0]), verts.new_zeros(0)
    return torch.cat(phis), torch.cat(wsums)
