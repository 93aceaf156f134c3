"""Mean value coordinates: invariants, robust cases, and a naive per-face reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from cagegs_ns.ops.mvc import (
    chunk_slices,
    mean_value_coordinates,
    mean_value_coordinates_chunked,
    mvc_unnormalised,
)

F64 = torch.float64


# ----------------------------------------------------------------------------- cages


def _cage(mesh: trimesh.Trimesh) -> tuple[torch.Tensor, torch.Tensor]:
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    return torch.tensor(mesh.vertices, dtype=F64), torch.tensor(mesh.faces, dtype=torch.int64)


def _star_mesh() -> trimesh.Trimesh:
    """Star-shaped, non-convex: an icosphere with every other vertex pulled in."""
    ico = trimesh.creation.icosphere(subdivisions=1)
    radius = np.where(np.arange(len(ico.vertices)) % 2 == 0, 1.0, 0.55)
    return trimesh.Trimesh(ico.vertices * radius[:, None], ico.faces, process=False)


def _l_mesh() -> trimesh.Trimesh:
    """An L-shaped prism (non-convex, with a reflex edge)."""
    shapely = pytest.importorskip("shapely.geometry")
    poly = shapely.Polygon([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)])
    return trimesh.creation.extrude_polygon(poly, height=1.0)


CAGES = {
    "cube": lambda: trimesh.creation.box(extents=(2.0, 1.5, 1.0)),
    "icosphere": lambda: trimesh.creation.icosphere(subdivisions=1),
    "star": _star_mesh,
    "L": _l_mesh,
}


@pytest.fixture(params=sorted(CAGES))
def cage(request) -> tuple[torch.Tensor, torch.Tensor]:
    return _cage(CAGES[request.param]())


# ----------------------------------------------------------------------------- naive references


def _winding_numbers(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Generalised winding number by Van Oosterom-Strackee solid angles (1 inside, 0 outside)."""
    tri = verts[faces][None] - points[:, None, None, :]  # [P, F, 3, 3]
    a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    la, lb, lc = (np.linalg.norm(t, axis=-1) for t in (a, b, c))
    num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    dot = lambda x, y: np.einsum("pfi,pfi->pf", x, y)  # noqa: E731
    den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
    return (2.0 * np.arctan2(num, den)).sum(1) / (4.0 * math.pi)


def _naive_mvc(x: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Floater-Kós-Reimers vector form of 3D MVC, one face at a time (unnormalised weights).

    For the spherical triangle (u0, u1, u2) of a face, its signed mean normal is
    m = 1/2 sum_edges theta_jk n_jk with n_jk = unit(u_j x u_k) over the cyclic edges, and
    m = sum_i lambda_i u_i with lambda_i = (n_i . m) / (n_i . u_i), n_i the normal of the edge
    opposite corner i; the weight of vertex i gains lambda_i / d_i. (Ju et al.'s weights, which
    the implementation uses, are twice these; the factor cancels in the coordinates.)
    """
    w = np.zeros(len(verts))
    for f in faces:
        p = verts[f] - x
        d = np.linalg.norm(p, axis=1)
        u = p / d[:, None]
        normals, m = [], np.zeros(3)
        for k in range(3):
            uj, uk = u[(k + 1) % 3], u[(k + 2) % 3]
            cr = np.cross(uj, uk)
            n = cr / np.linalg.norm(cr)
            theta = 2.0 * math.asin(min(1.0, np.linalg.norm(uj - uk) / 2.0))
            normals.append(n)
            m += 0.5 * theta * n
        for k in range(3):
            w[f[k]] += np.dot(normals[k], m) / np.dot(normals[k], u[k]) / d[k]
    return w


def _interior_points(verts: torch.Tensor, faces: torch.Tensor, num: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = verts.amin(0), verts.amax(0)
    cand = lo + (hi - lo) * torch.rand(8 * num, 3, generator=g, dtype=F64)
    wn = _winding_numbers(cand.numpy(), verts.numpy(), faces.numpy())
    pts = cand[torch.from_numpy(wn > 0.5)]
    assert pts.shape[0] >= num
    return pts[:num]


# ----------------------------------------------------------------------------- tests


def test_partition_of_unity_and_linear_precision(cage, device):
    verts, faces = cage
    pts = _interior_points(verts, faces, 60, seed=0)
    phi, wsum = mean_value_coordinates(pts.to(device), verts.to(device), faces.to(device))
    phi = phi.cpu()
    assert phi.dtype == F64
    assert (phi.sum(1) - 1).abs().max() < 1e-12
    assert (phi @ verts - pts).abs().max() < 1e-12
    assert (wsum > 0).all()


def test_matches_naive_reference(cage):
    verts, faces = cage
    pts = _interior_points(verts, faces, 8, seed=1)
    lo, hi = verts.amin(0), verts.amax(0)
    offset = torch.tensor([0.31, 0.17, 0.23], dtype=F64)  # general position: off every face plane
    outside = torch.stack(
        [hi + offset, lo - 2 * offset, torch.stack([hi[0] + 1.0, lo[1] - 0.21, hi[2] + 0.13])]
    )
    pts = torch.cat([pts, outside])
    w, on_surface = mvc_unnormalised(pts, verts, faces)
    assert not on_surface.any()
    for i in range(pts.shape[0]):
        ref = 2.0 * _naive_mvc(pts[i].numpy(), verts.numpy(), faces.numpy())
        np.testing.assert_allclose(w[i].numpy(), ref, rtol=1e-9, atol=1e-11 * np.abs(ref).max())


def test_positive_weights_inside_convex_cage():
    verts, faces = _cage(CAGES["icosphere"]())
    pts = _interior_points(verts, faces, 50, seed=2)
    phi, _ = mean_value_coordinates(pts, verts, faces)
    assert (phi > 0).all()


def test_inside_outside_sign(cage):
    verts, faces = cage
    g = torch.Generator().manual_seed(3)
    lo, hi = verts.amin(0), verts.amax(0)
    pts = lo - 0.5 + (hi - lo + 1.0) * torch.rand(200, 3, generator=g, dtype=F64)
    wn = _winding_numbers(pts.numpy(), verts.numpy(), faces.numpy())
    clear = np.abs(wn - 0.5) > 0.1  # (the test points are never on the surface anyway)
    _, wsum = mean_value_coordinates(pts, verts, faces)
    inside_ref = torch.from_numpy(wn > 0.5)
    assert inside_ref.any() and (~inside_ref).any()
    assert torch.equal((wsum > 0)[clear], inside_ref[clear])
    assert (wsum[~inside_ref] < 0).all()


def test_one_hot_on_vertices(cage, device):
    verts, faces = cage
    phi, wsum = mean_value_coordinates(verts.to(device), verts.to(device), faces.to(device))
    assert torch.equal(phi.cpu(), torch.eye(verts.shape[0], dtype=F64))
    assert (wsum == 1).all()


def test_barycentric_on_faces(cage, device):
    verts, faces = cage
    g = torch.Generator().manual_seed(4)
    fi = torch.randint(0, faces.shape[0], (40,), generator=g)
    bary = torch.rand(40, 3, generator=g, dtype=F64) + 0.05
    bary = bary / bary.sum(1, keepdim=True)
    pts = (bary[:, :, None] * verts[faces[fi]]).sum(1)
    phi, wsum = mean_value_coordinates(pts.to(device), verts.to(device), faces.to(device))
    ref = torch.zeros(40, verts.shape[0], dtype=F64).scatter_(1, faces[fi], bary)
    assert (phi.cpu() - ref).abs().max() < 1e-12
    assert (wsum == 1).all()
    _, on_surface = mvc_unnormalised(pts, verts, faces)
    assert on_surface.all()


@pytest.mark.parametrize("dist", [1e-2, 1e-3, 1e-4, 1e-5, 1e-6])
def test_stable_near_faces(cage, dist):
    """Inside, 1e-2 .. 1e-6 from a face: no snapping, linear precision, close to barycentric."""
    verts, faces = cage
    g = torch.Generator().manual_seed(5)
    fi = torch.randint(0, faces.shape[0], (30,), generator=g)
    bary = torch.rand(30, 3, generator=g, dtype=F64) + 0.1
    bary = bary / bary.sum(1, keepdim=True)
    tri = verts[faces[fi]]
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    normal = normal / normal.norm(dim=1, keepdim=True)
    pts = (bary[:, :, None] * tri).sum(1) - dist * normal
    w, on_surface = mvc_unnormalised(pts, verts, faces)
    phi, wsum = mean_value_coordinates(pts, verts, faces)
    ref = torch.zeros_like(phi).scatter_(1, faces[fi], bary)
    assert not on_surface.any()
    assert torch.isfinite(w).all() and (wsum > 0).all()
    assert (phi.sum(1) - 1).abs().max() < 1e-12
    assert (phi @ verts - pts).abs().max() < 1e-9
    assert (phi - ref).abs().max() < 3.0 * dist


def test_affine_cage_gives_affine_map(cage, device):
    verts, faces = cage
    pts = _interior_points(verts, faces, 40, seed=6)
    g = torch.Generator().manual_seed(7)
    a = torch.eye(3, dtype=F64) + 0.4 * torch.randn(3, 3, generator=g, dtype=F64)
    t = torch.randn(3, generator=g, dtype=F64)
    phi, _ = mean_value_coordinates(pts.to(device), verts.to(device), faces.to(device))
    mapped = phi.cpu() @ (verts @ a.T + t)
    assert (mapped - (pts @ a.T + t)).abs().max() < 1e-12


def test_chunked_equals_unchunked(device):
    verts, faces = _cage(CAGES["star"]())
    g = torch.Generator().manual_seed(8)
    pts = (torch.rand(257, 3, generator=g, dtype=F64) - 0.5) * 1.6
    phi, wsum = mean_value_coordinates(pts.to(device), verts.to(device), faces.to(device))
    phi_c, wsum_c = mean_value_coordinates_chunked(
        pts.to(device), verts, faces.to(device), chunk_elements=1000
    )
    # (bitwise equal on CPU; CUDA kernels may round differently for other batch sizes)
    assert torch.allclose(phi, phi_c, rtol=0, atol=1e-14) and torch.allclose(wsum, wsum_c, rtol=1e-14, atol=0)
    slices = list(chunk_slices(257, faces.shape[0], 1000))
    assert slices[0].start == 0 and slices[-1].stop == 257 and len(slices) > 10


def test_gradcheck_wrt_points():
    verts, faces = _cage(CAGES["star"]())
    pts = _interior_points(verts, faces, 2, seed=9).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x: mean_value_coordinates(x, verts, faces)[0], (pts,), fast_mode=True
    )


def test_float32_points_are_promoted():
    verts, faces = _cage(CAGES["icosphere"]())
    pts = _interior_points(verts, faces, 5, seed=10)
    phi, _ = mean_value_coordinates(pts.float(), verts, faces)
    assert phi.dtype == F64
