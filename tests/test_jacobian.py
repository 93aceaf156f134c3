"""Exact and sampled Jacobians of the cage map, against central finite differences."""

from __future__ import annotations

import pytest
import torch
import trimesh

from cagegs_ns.cage.known_map import wavy_cage_map as _bend
from cagegs_ns.ops.jacobian import exact_jacobian, sampled_jacobian
from cagegs_ns.ops.mvc import mean_value_coordinates

F64 = torch.float64


def _icosphere() -> tuple[torch.Tensor, torch.Tensor]:
    mesh = trimesh.creation.icosphere(subdivisions=1)
    return torch.tensor(mesh.vertices, dtype=F64), torch.tensor(mesh.faces, dtype=torch.int64)


def _points(num: int, seed: int, radius: float = 0.7) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    dirs = torch.nn.functional.normalize(torch.randn(num, 3, generator=g, dtype=F64), dim=-1)
    return dirs * radius * torch.rand(num, 1, generator=g, dtype=F64) ** (1 / 3)


def _map(
    points: torch.Tensor, verts: torch.Tensor, faces: torch.Tensor, verts_dst: torch.Tensor
) -> torch.Tensor:
    phi, _ = mean_value_coordinates(points, verts, faces)
    return phi @ verts_dst


def _central_differences(points, verts, faces, verts_dst, step=1e-5) -> torch.Tensor:
    """Naive reference: J[:, :, k] = (μ'(x + h e_k) - μ'(x - h e_k)) / 2h."""
    cols = []
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = step
        cols.append(
            (_map(points + e, verts, faces, verts_dst) - _map(points - e, verts, faces, verts_dst))
            / (2 * step)
        )
    return torch.stack(cols, -1)


def test_exact_matches_finite_differences(device):
    verts, faces = _icosphere()
    verts_dst = _bend(verts)
    pts = _points(150, seed=0)
    deformed, jac, wsum, num_fixed = exact_jacobian(
        pts.to(device), verts.to(device), verts_dst.to(device), faces
    )
    ref = _central_differences(pts, verts, faces, verts_dst)
    assert jac.dtype == F64 and deformed.dtype == F64
    assert num_fixed == 0 and (wsum > 0).all()
    assert (jac.cpu() - ref).abs().max() < 1e-7
    assert (deformed.cpu() - _map(pts, verts, faces, verts_dst)).abs().max() < 1e-12
    assert (jac.cpu() - torch.eye(3, dtype=F64)).abs().max() > 0.1  # really non-linear


def test_affine_cage_gives_affine_part(device):
    verts, faces = _icosphere()
    g = torch.Generator().manual_seed(1)
    a = torch.eye(3, dtype=F64) + 0.5 * torch.randn(3, 3, generator=g, dtype=F64)
    verts_dst = verts @ a.T + torch.tensor([0.3, -1.0, 2.0], dtype=F64)
    pts = _points(100, seed=2, radius=0.85)
    deformed, jac, _, _ = exact_jacobian(pts.to(device), verts.to(device), verts_dst.to(device), faces)
    assert (jac.cpu() - a).abs().max() < 1e-10
    assert (deformed.cpu() - (pts @ a.T + torch.tensor([0.3, -1.0, 2.0], dtype=F64))).abs().max() < 1e-12


def test_identity_cage_gives_identity(device):
    verts, faces = _icosphere()
    pts = torch.cat([_points(50, seed=3), torch.tensor([[2.0, 0.1, -0.3]], dtype=F64)])  # one outside
    deformed, jac, wsum, _ = exact_jacobian(pts.to(device), verts.to(device), verts.to(device), faces)
    assert torch.equal(deformed.cpu(), pts)
    assert torch.equal(jac.cpu(), torch.eye(3, dtype=F64).expand(51, 3, 3))
    assert wsum[-1] < 0 and (wsum[:-1] > 0).all()


def test_surface_points_get_finite_inside_jacobians():
    verts, faces = _icosphere()
    verts_dst = _bend(verts)
    tri = verts[faces[:6]]
    normal = torch.nn.functional.normalize(
        torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), dim=-1
    )
    on_face = tri.mean(1)
    on_edge = 0.5 * (tri[:, 0] + tri[:, 1])
    pts = torch.cat([verts[:6], on_face, on_edge, on_face - 1e-8 * normal])
    deformed, jac, wsum, num_fixed = exact_jacobian(pts, verts, verts_dst, faces)
    assert num_fixed == pts.shape[0]
    assert torch.isfinite(jac).all() and (wsum == 1).all()
    err = (deformed - _map(pts, verts, faces, verts_dst)).abs().amax(1)
    assert err[:18].max() < 1e-12  # exact (vertex / barycentric) positions on the surface
    assert err[18:].max() < 1e-7  # snapped 1e-8 inside: the map is exact to first order
    # On faces, J is the one-sided limit from inside: compare with J a little further in.
    _, jac_in, _, _ = exact_jacobian(on_face - 1e-3 * normal, verts, verts_dst, faces)
    assert (jac[6:12] - jac_in).abs().max() < 2e-2
    assert (jac[18:24] - jac_in).abs().max() < 2e-2


def test_non_finite_points_are_left_alone():
    verts, faces = _icosphere()
    pts = _points(5, seed=4)
    pts[1, 0] = float("nan")
    pts[3, 2] = float("inf")
    deformed, jac, wsum, _ = exact_jacobian(pts, verts, _bend(verts), faces)
    bad = torch.tensor([False, True, False, True, False])
    assert torch.allclose(deformed[bad], pts[bad], equal_nan=True)
    assert torch.equal(jac[bad], torch.eye(3, dtype=F64).expand(2, 3, 3))
    assert torch.isnan(wsum[bad]).all() and torch.isfinite(jac).all()


def test_chunking_does_not_change_results():
    verts, faces = _icosphere()
    verts_dst = _bend(verts)
    pts = _points(97, seed=5)
    a = exact_jacobian(pts, verts, verts_dst, faces, chunk_elements=800)
    b = exact_jacobian(pts, verts, verts_dst, faces)
    assert torch.allclose(a[0], b[0], rtol=0, atol=1e-15) and torch.allclose(a[1], b[1], rtol=0, atol=1e-13)
    done = []
    exact_jacobian(
        pts, verts, verts_dst, faces, chunk_elements=800, progress=lambda i, n: done.append((i, n))
    )
    assert done[-1] == (97, 97) and len(done) > 1


def test_works_under_no_grad_and_inference_mode():
    verts, faces = _icosphere()
    verts_dst = _bend(verts)
    pts = _points(20, seed=9)
    ref = exact_jacobian(pts, verts, verts_dst, faces)[1]
    with torch.no_grad():
        assert torch.equal(exact_jacobian(pts, verts, verts_dst, faces)[1], ref)
    with torch.inference_mode():
        jac = exact_jacobian(pts.clone(), verts.clone(), verts_dst.clone(), faces.clone())[1]
        jac_s = sampled_jacobian(pts.clone(), verts.clone(), verts_dst.clone(), faces.clone(), num_samples=5)[
            0
        ]
    assert torch.equal(jac, ref) and torch.isfinite(jac_s).all()


def test_exact_beats_sampled(record_property):
    """The paper's sampled + nearest-neighbour J is much worse than the exact one."""
    verts, faces = _icosphere()
    verts_dst = _bend(verts)
    pts = _points(400, seed=6, radius=0.9)
    ref = _central_differences(pts, verts, faces, verts_dst)
    _, jac_exact, _, _ = exact_jacobian(pts, verts, verts_dst, faces)
    jac_sampled, idx = sampled_jacobian(pts, verts, verts_dst, faces, num_samples=40, batch_size=16, seed=0)
    err_exact = (jac_exact - ref).abs().amax((1, 2))
    err_sampled = (jac_sampled - ref).abs().amax((1, 2))
    record_property("jacobian_error_exact_max", float(err_exact.max()))
    record_property("jacobian_error_sampled_max", float(err_sampled.max()))
    record_property("jacobian_error_sampled_mean", float(err_sampled.mean()))
    print(
        f"J error vs finite differences: exact max {err_exact.max():.2e}, sampled max {err_sampled.max():.2e}"
    )
    assert err_exact.max() < 1e-7
    assert err_sampled.max() > 1e3 * err_exact.max()
    assert err_sampled[idx].max() < 1e-7  # exact at the samples themselves
    assert idx.numel() == 40 and idx.unique().numel() == 40


def test_sampled_is_deterministic_and_complete():
    verts, faces = _icosphere()
    verts_dst = _bend(verts)
    pts = _points(60, seed=7)
    a, ia = sampled_jacobian(pts, verts, verts_dst, faces, num_samples=10, batch_size=3, seed=11)
    b, ib = sampled_jacobian(pts, verts, verts_dst, faces, num_samples=10, batch_size=5, seed=11)
    c, ic = sampled_jacobian(pts, verts, verts_dst, faces, num_samples=10, seed=12)
    assert torch.equal(ia, ib) and torch.allclose(a, b, atol=1e-14) and not torch.equal(ia, ic)
    full, idx = sampled_jacobian(pts, verts, verts_dst, faces, num_samples=1000)
    assert idx.numel() == 60
    assert (full - exact_jacobian(pts, verts, verts_dst, faces)[1]).abs().max() < 1e-12


def test_bad_arguments_raise():
    verts, faces = _icosphere()
    pts = _points(4, seed=8)
    with pytest.raises(ValueError, match="points must have shape"):
        exact_jacobian(pts[:, :2], verts, verts, faces)
    with pytest.raises(ValueError, match="verts_dst must have the source cage's shape"):
        exact_jacobian(pts, verts, verts[:-1], faces)
    with pytest.raises(ValueError, match="faces index vertices outside"):
        exact_jacobian(pts, verts, verts, faces + 100)
    with pytest.raises(ValueError, match="num_samples must be >= 1"):
        sampled_jacobian(pts, verts, verts, faces, num_samples=0)
