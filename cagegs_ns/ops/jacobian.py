"""Jacobians J = dμ'/dμ of the cage deformation μ'(x) = φ(x)·C' (docs/design.md, "The Jacobian").

Exact path (:func:`exact_jacobian`): J for every point, in chunks, by automatic differentiation
of the closed-form MVC. MVC is pointwise (point i's output depends on point i only), so the
gradient of ``sum_i μ'_k(x_i)`` w.r.t. all points is row k of every point's J: three
reverse-mode passes per chunk give the exact per-point Jacobians (three forward-mode JVPs,
``torch.func.jvp``, give identical results at a higher cost). The map is written as
``μ' = x + φ(x)·(C' - C)``, identical by linear precision, so an identity cage gives μ' = x and
J = I exactly.

Points the MVC snaps onto the cage surface (on a vertex, or within ~1e-7 of a face: where
``pi - h < 1e-12`` in its formula) have no usable derivative there: their J is taken at the
point nudged inside along the pseudo-normal of the faces it touches (1e-4 of the diagonal, then
1e-3), then by central differences, and as a last resort I, so J is always finite. Their deformed
position is still the exact (barycentric) one. Away from the surface J matches central differences
to ~1e-9; closer, the MVC formula itself loses digits: ~1e-7 at 1e-5 from a face, ~1e-5 at 1e-6
(distances for a unit-size cage).

By default the exact path runs the fused kernel of :mod:`cagegs_ns.ops.native` (the same formula,
differentiated forward in registers, one point per thread; built on first use with ``nvcc`` or
the C++ compiler) and sends only the points it flags (on the surface, or a non-finite result) to
the PyTorch path above. Inside the cage the two agree to ~1e-12 (99% of points within 1e-10);
close to the planes of other faces the formula itself is ill-conditioned and they differ by up to
~1e-8 inside and ~1e-4 outside (against a 50-digit reference the kernel is the more accurate one
at the worst inside points; outside either may be). ``backend="torch"`` (or ``CAGEGS_NATIVE=0``)
keeps everything in PyTorch.

Sampled path (:func:`sampled_jacobian`): the paper's scheme, kept for benchmarks: reverse-mode J
of ``num_samples`` random points in batches of ``batch_size``, copied to every other point from
its nearest sample (in source space).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from cagegs_ns.ops import native
from cagegs_ns.ops.mvc import chunk_slices, default_chunk_elements, mvc_unnormalised

Progress = Callable[[int, int], None]
"""Progress callback: ``progress(done, total)`` in points."""

_NUDGE_STEPS = (1e-4, 1e-3)
"""Inward nudges (relative to the cage bbox diagonal) tried for points on the surface."""

_FD_STEP = 1e-4
"""Central-difference step (relative to the bbox diagonal), last resort before the identity."""

_TOUCH_TOL = 1e-9
"""Faces within this distance (relative) of a point's nearest face count as touching it."""

NATIVE_CHUNK_POINTS = {"cpu": 65_536, "cuda": 4_194_304}
"""Points per fused-kernel call when ``chunk_elements`` is not given (chunks only pace the progress
reports: the kernel holds nothing per point-face pair)."""

BACKENDS = native.BACKENDS
"""Values of ``exact_jacobian(backend=...)`` (and of ``DeformSettings.jacobian_backend``)."""


def _check_inputs(points: Tensor, verts_src: Tensor, verts_dst: Tensor, faces: Tensor) -> None:
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape [P, 3], got {tuple(points.shape)}")
    if verts_src.dim() != 2 or verts_src.shape[1] != 3:
        raise ValueError(f"verts_src must have shape [V, 3], got {tuple(verts_src.shape)}")
    if verts_dst.shape != verts_src.shape:
        raise ValueError(
            f"verts_dst must have the source cage's shape {tuple(verts_src.shape)}, got {tuple(verts_dst.shape)}"
        )
    if faces.dim() != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape [F, 3], got {tuple(faces.shape)}")
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= verts_src.shape[0]):
        raise ValueError(f"faces index vertices outside 0..{verts_src.shape[0] - 1}")


def bbox_diagonal(verts: Tensor) -> Tensor:
    """The cage's bounding-box diagonal: the scale of the fused kernel's and the surface fix-up's
    tolerances."""
    return (verts.amax(0) - verts.amin(0)).norm().clamp(min=1e-300)


def _cage_map(
    points: Tensor, verts_src: Tensor, disp: Tensor, faces: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """μ'(x) = x + φ(x)·(C' - C) and W, differentiable; returns (μ' [P, 3], W [P], on_surface [P])."""
    w, on_surface = mvc_unnormalised(points, verts_src, faces)
    wsum = w.sum(1)
    safe = torch.where(wsum.abs() > 1e-300, wsum, torch.ones_like(wsum))
    mapped = points + (w / safe[:, None]) @ disp
    wsum = torch.where(on_surface, torch.ones_like(wsum), wsum)
    return mapped, wsum, on_surface


def _map_and_jacobian_raw(
    points: Tensor, verts_src: Tensor, disp: Tensor, faces: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Reverse-mode per-point J of the cage map on one batch (no surface fix-up).

    Works also when called under ``torch.no_grad()`` or ``torch.inference_mode()`` (the inputs
    are cloned into ordinary tensors first).
    """
    with torch.inference_mode(False), torch.enable_grad():
        x = points.detach().clone().requires_grad_(True)
        vs, dv = verts_src.detach().clone(), disp.detach().clone()
        mapped, wsum, on_surface = _cage_map(x, vs, dv, faces.clone())
        rows = [torch.autograd.grad(mapped[:, k].sum(), x, retain_graph=k < 2)[0] for k in range(3)]
    return mapped.detach(), torch.stack(rows, 1), wsum.detach(), on_surface


def _point_triangle_distance(points: Tensor, tri: Tensor) -> Tensor:
    """Unsigned distances [B, F] from points [B, 3] to triangles [F, 3, 3]."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]  # [F, 3]
    n = torch.linalg.cross(b - a, c - a, dim=-1)
    n_len = n.norm(dim=-1)
    n_hat = n / n_len.clamp(min=1e-300)[:, None]
    rel = points[:, None, :] - a[None]  # [B, F, 3]
    plane = (rel * n_hat[None]).sum(-1)  # [B, F]
    proj = points[:, None, :] - plane[..., None] * n_hat[None]
    inside = n_len[None] > 0
    for p0, p1 in ((a, b), (b, c), (c, a)):
        edge_n = torch.linalg.cross(p1 - p0, n_hat, dim=-1)  # points out of the triangle
        inside = inside & (((proj - p0[None]) * edge_n[None]).sum(-1) <= 0)
    edge_d = []
    for p0, p1 in ((a, b), (b, c), (c, a)):
        e = p1 - p0
        t = ((points[:, None, :] - p0[None]) * e[None]).sum(-1) / (e * e).sum(-1).clamp(min=1e-300)[None]
        closest = p0[None] + t.clamp(0.0, 1.0)[..., None] * e[None]
        edge_d.append((points[:, None, :] - closest).norm(dim=-1))
    return torch.where(inside, plane.abs(), torch.stack(edge_d, 0).amin(0))


def _inward_directions(points: Tensor, verts: Tensor, faces: Tensor, scale: Tensor) -> Tensor:
    """Unit inward pseudo-normals [B, 3]: minus the mean normal of the faces a point touches."""
    tri = verts[faces]  # [F, 3, 3]
    dist = _point_triangle_distance(points, tri)  # [B, F]
    touching = dist <= dist.amin(1, keepdim=True) + _TOUCH_TOL * scale
    normals = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    normals = normals / normals.norm(dim=-1, keepdim=True).clamp(min=1e-300)
    direction = -(touching.to(normals.dtype) @ normals)
    return direction / direction.norm(dim=-1, keepdim=True).clamp(min=1e-300)


def _central_differences(
    points: Tensor, verts_src: Tensor, disp: Tensor, faces: Tensor, step: Tensor
) -> Tensor:
    cols = []
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    with torch.no_grad():
        for k in range(3):
            plus = _cage_map(points + step * eye[k], verts_src, disp, faces)[0]
            minus = _cage_map(points - step * eye[k], verts_src, disp, faces)[0]
            cols.append((plus - minus) / (2.0 * step))
    return torch.stack(cols, -1)


def _map_and_jacobian(
    points: Tensor, verts_src: Tensor, disp: Tensor, faces: Tensor
) -> tuple[Tensor, Tensor, Tensor, int]:
    """Cage map, exact J and W on one batch of finite points, with the surface fix-up.

    Returns (μ' [B, 3], J [B, 3, 3], W [B], number of points whose J needed the fix-up).
    """
    mapped, jac, wsum, on_surface = _map_and_jacobian_raw(points, verts_src, disp, faces)
    bad = on_surface | ~torch.isfinite(jac).all(-1).all(-1) | ~torch.isfinite(mapped).all(-1)
    num_bad = int(bad.sum())
    if num_bad == 0:
        return mapped, jac, wsum, 0
    idx = bad.nonzero().squeeze(1)
    x = points[idx]
    scale = bbox_diagonal(verts_src)
    inward = _inward_directions(x, verts_src, faces, scale)
    fixed_jac = torch.eye(3, dtype=jac.dtype, device=jac.device).expand(idx.shape[0], 3, 3).clone()
    fixed_map = mapped[idx]
    todo = torch.ones(idx.shape[0], dtype=torch.bool, device=points.device)
    for rel in _NUDGE_STEPS:
        sub = todo.nonzero().squeeze(1)
        if sub.numel() == 0:
            break
        x_in = x[sub] + rel * scale * inward[sub]
        m_in, j_in, w_in, on_in = _map_and_jacobian_raw(x_in, verts_src, disp, faces)
        ok = ~on_in & (w_in > 0) & torch.isfinite(j_in).all(-1).all(-1) & torch.isfinite(m_in).all(-1)
        fixed_jac[sub[ok]] = j_in[ok]
        # Position: exact where MVC gave one, else first order from the nudged point.
        first_order = m_in + ((x[sub] - x_in)[:, None, :] * j_in).sum(-1)
        keep = torch.isfinite(fixed_map[sub]).all(-1)
        fixed_map[sub[ok & ~keep]] = first_order[ok & ~keep]
        todo[sub[ok]] = False
    sub = todo.nonzero().squeeze(1)
    if sub.numel():
        j_fd = _central_differences(x[sub], verts_src, disp, faces, _FD_STEP * scale)
        ok = torch.isfinite(j_fd).all(-1).all(-1)
        fixed_jac[sub[ok]] = j_fd[ok]
    fixed_map = torch.where(torch.isfinite(fixed_map), fixed_map, x)
    mapped = mapped.index_copy(0, idx, fixed_map)
    jac = jac.index_copy(0, idx, fixed_jac)
    return mapped, jac, wsum, num_bad


def _map_and_jacobian_native(
    points: Tensor, verts_src: Tensor, disp: Tensor, faces: Tensor, scale: float
) -> tuple[Tensor, Tensor, Tensor, int]:
    """:func:`_map_and_jacobian` by the fused kernel; flagged points go through PyTorch."""
    mapped, jac, wsum, flag = native.map_and_jacobian(points, verts_src, disp, faces, scale)
    idx = flag.nonzero().squeeze(1)
    if idx.numel() == 0:
        return mapped, jac, wsum, 0
    m, j, w, num_fixed = _map_and_jacobian(points[idx], verts_src, disp, faces)
    return mapped.index_copy(0, idx, m), jac.index_copy(0, idx, j), wsum.index_copy(0, idx, w), num_fixed


def exact_jacobian(
    points: Tensor,
    verts_src: Tensor,
    verts_dst: Tensor,
    faces: Tensor,
    chunk_elements: int | None = None,
    progress: Progress | None = None,
    backend: str = "auto",
) -> tuple[Tensor, Tensor, Tensor, int]:
    """Deformed positions and exact Jacobians of every point, in chunks (float64).

    Args:
        points: [P, 3] source-space points (any float dtype; computed in float64).
        verts_src: [V, 3] source cage C.
        verts_dst: [V, 3] deformed cage C' (same vertex order).
        faces: [F, 3] int64 faces, outward winding.
        chunk_elements: point-face pairs per chunk (None: a device and backend default).
        progress: optional ``progress(done, total)`` callback.
        backend: ``"auto"`` (the fused kernel when it builds, else PyTorch, with one warning),
            ``"native"`` (the kernel or an error) or ``"torch"``.

    Returns:
        deformed: [P, 3] float64 ``μ' = φ(x)·C'``.
        jac: [P, 3, 3] float64 ``J[p, i, j] = dμ'_i/dx_j``, always finite.
        wsum: [P] float64 MVC weight sum W (> 0 inside the source cage, < 0 outside; 1 on the
            surface; NaN for non-finite points).
        num_fixed: number of points whose J was taken by the surface fix-up (see module).
        Non-finite points are left as they are: deformed = x, J = I.
    """
    _check_inputs(points, verts_src, verts_dst, faces)
    use_native = native.use_kernel(backend, points.device)
    device = points.device
    vs = verts_src.detach().to(device=device, dtype=torch.float64)
    disp = verts_dst.detach().to(device=device, dtype=torch.float64) - vs
    faces = faces.to(device)
    num = points.shape[0]
    deformed = torch.empty(num, 3, dtype=torch.float64, device=device)
    jac = torch.empty(num, 3, 3, dtype=torch.float64, device=device)
    wsum = torch.empty(num, dtype=torch.float64, device=device)
    eye = torch.eye(3, dtype=torch.float64, device=device)
    if use_native:
        default = NATIVE_CHUNK_POINTS.get(device.type, NATIVE_CHUNK_POINTS["cuda"])
        slices = chunk_slices(num, faces.shape[0], chunk_elements or default * faces.shape[0])
        scale = float(bbox_diagonal(vs))
    else:
        slices = chunk_slices(num, faces.shape[0], chunk_elements or default_chunk_elements(device))
    num_fixed = 0
    for sl in slices:
        x = points[sl].detach().to(torch.float64)
        finite = torch.isfinite(x).all(-1)
        x_safe = torch.where(finite[:, None], x, torch.zeros_like(x))
        if use_native:
            m, j, w, nf = _map_and_jacobian_native(x_safe, vs, disp, faces, scale)
        else:
            m, j, w, nf = _map_and_jacobian(x_safe, vs, disp, faces)
        num_fixed += nf
        deformed[sl] = torch.where(finite[:, None], m, x)
        jac[sl] = torch.where(finite[:, None, None], j, eye)
        wsum[sl] = torch.where(finite, w, torch.full_like(w, float("nan")))
        if progress is not None:
            progress(sl.stop, num)
    return deformed, jac, wsum, num_fixed


def _nearest(queries: Tensor, refs: Tensor) -> Tensor:
    """Index [Q] of each query's nearest reference point (Euclidean; refs [S, 3]).

    CPU: scipy's k-d tree; otherwise (or without scipy) blocked ``torch.cdist``.
    """
    if queries.device.type == "cpu":
        try:
            from scipy.spatial import cKDTree
        except ImportError:  # pragma: no cover - scipy ships with nerfstudio
            cKDTree = None
        if cKDTree is not None:
            tree = cKDTree(refs.double().numpy())
            _, idx = tree.query(queries.double().numpy(), k=1)
            return torch.from_numpy(idx).long()
    out = torch.empty(queries.shape[0], dtype=torch.long, device=queries.device)
    block = 1 << 26 if queries.device.type == "cuda" else 1 << 22  # distances per block
    step = max(1, block // max(1, refs.shape[0]))
    for start in range(0, queries.shape[0], step):
        q = queries[start : start + step]
        out[start : start + step] = torch.cdist(q, refs).argmin(1)
    return out


def sampled_jacobian(
    points: Tensor,
    verts_src: Tensor,
    verts_dst: Tensor,
    faces: Tensor,
    num_samples: int = 10_000,
    batch_size: int = 200,
    seed: int = 0,
    progress: Progress | None = None,
) -> tuple[Tensor, Tensor]:
    """The paper's Jacobians: exact at random samples, nearest sample's J everywhere else.

    Args:
        points: [P, 3] source-space points.
        verts_src: [V, 3] source cage C.
        verts_dst: [V, 3] deformed cage C'.
        faces: [F, 3] int64 faces, outward winding.
        num_samples: number of sampled points (all points if P is smaller).
        batch_size: points per reverse-mode batch (the paper uses 200).
        seed: seed of the sample choice (deterministic).
        progress: optional ``progress(done, total)`` callback over the samples.

    Returns:
        jac: [P, 3, 3] float64 Jacobians (I for non-finite points).
        sample_idx: [S] int64 indices of the sampled points (into ``points``).
    """
    _check_inputs(points, verts_src, verts_dst, faces)
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    device = points.device
    vs = verts_src.detach().to(device=device, dtype=torch.float64)
    disp = verts_dst.detach().to(device=device, dtype=torch.float64) - vs
    faces = faces.to(device)
    x = points.detach().to(torch.float64)
    finite = torch.isfinite(x).all(-1)
    candidates = finite.nonzero().squeeze(1)
    eye = torch.eye(3, dtype=torch.float64, device=device)
    jac = eye.expand(x.shape[0], 3, 3).clone()
    if candidates.numel() == 0:
        return jac, candidates
    gen = torch.Generator(device="cpu").manual_seed(seed)
    perm = torch.randperm(candidates.numel(), generator=gen)[: min(num_samples, candidates.numel())]
    sample_idx = candidates[perm.to(device)].sort().values
    samples = x[sample_idx]
    jac_samples = torch.empty(samples.shape[0], 3, 3, dtype=torch.float64, device=device)
    for start in range(0, samples.shape[0], batch_size):
        stop = min(samples.shape[0], start + batch_size)
        jac_samples[start:stop] = _map_and_jacobian(samples[start:stop], vs, disp, faces)[1]
        if progress is not None:
            progress(stop, samples.shape[0])
    nearest = _nearest(x[candidates], samples).to(device)
    jac[candidates] = jac_samples[nearest]
    return jac, sample_idx
