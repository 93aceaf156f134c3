"""The fused MVC-Jacobian kernel (cagegs_ns.ops.native) against the PyTorch reverse-mode path."""

from __future__ import annotations

import warnings

import pytest
import torch
import trimesh

from cagegs_ns.cage.known_map import wavy_cage_map as _bend
from cagegs_ns.ops import native
from cagegs_ns.ops.jacobian import _map_and_jacobian_raw, bbox_diagonal, exact_jacobian

F64 = torch.float64


def _lumpy_cage(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A non-convex closed cage: an icosphere (162 vertices) with radially perturbed vertices."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    verts = torch.tensor(mesh.vertices, dtype=F64)
    g = torch.Generator().manual_seed(seed)
    verts = verts * (1.0 + 0.25 * torch.rand(verts.shape[0], 1, generator=g, dtype=F64))
    return verts, torch.tensor(mesh.faces, dtype=torch.int64)


def _points(num: int, seed: int, radius: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(num, 3, generator=g, dtype=F64) * 2 - 1) * radius


@pytest.fixture(scope="module")
def cpu_kernel():
    if not native.available("cpu", warn=False):
        pytest.skip("no C++ compiler to build the CPU kernel")


def test_kernel_matches_pytorch_inside_and_outside(device, cpu_kernel):
    verts, faces = _lumpy_cage()
    disp = _bend(verts) - verts
    pts = _points(3000, seed=1, radius=1.4)  # about a third inside
    m_ref, j_ref, w_ref, on_ref = _map_and_jacobian_raw(pts, verts, disp, faces)
    if device.type == "cuda" and not native.available(device, warn=False):
        pytest.fail(f"CUDA is present but the CUDA kernel did not build: {native._ERRORS}")
    m, j, w, flag = native.map_and_jacobian(
        pts.to(device), verts.to(device), disp.to(device), faces.to(device), float(bbox_diagonal(verts))
    )
    m, j, w, flag = m.cpu(), j.cpu(), w.cpu(), flag.cpu()
    assert not on_ref.any() and not flag.any()
    assert torch.isfinite(m).all() and torch.isfinite(j).all() and torch.isfinite(w).all()
    inside = w_ref > 0
    assert 0.2 < inside.float().mean() < 0.7
    assert torch.equal(w > 0, inside)
    j_size = j_ref.abs().amax((1, 2))
    err_j = (j - j_ref).abs().amax((1, 2)) / j_size
    err_m = (m - m_ref).abs().amax(1)
    # Inside both agree to round-off, except near the planes of other faces where the formula
    # itself is ill-conditioned (there the kernel is the more accurate one: see the mpmath test).
    assert err_j[inside].quantile(0.99) < 1e-10 and err_j[inside].max() < 1e-7
    assert err_m[inside].max() < 1e-11
    assert ((w - w_ref).abs() / w_ref.abs())[inside].quantile(0.99) < 1e-11
    # Outside, close to the planes of faces, the formula itself loses digits: against a 50-digit
    # reference both paths are off by up to ~1e-4 at the worst of these points (either may win).
    assert err_j[~inside].quantile(0.99) < 1e-7 and err_j[~inside].max() < 1e-3
    assert err_m[~inside].quantile(0.99) < 1e-10
    assert (j_ref - torch.eye(3, dtype=F64)).abs().max() > 0.3  # a clearly non-linear map


def _mp_cage_map(x, verts, disp, faces):
    """The MVC cage map of one point in 50-digit arithmetic (mpmath), regular faces only."""
    import mpmath

    mp = mpmath.mp
    vs = [[mp.mpf(float(c)) for c in r] for r in verts.tolist()]
    dv = [[mp.mpf(float(c)) for c in r] for r in disp.tolist()]
    wsum, acc = mp.mpf(0), [mp.mpf(0)] * 3
    for f in faces.tolist():
        u, d = [], []
        for k in range(3):
            diff = [vs[f[k]][c] - x[c] for c in range(3)]
            n = mp.sqrt(sum(t * t for t in diff))
            d.append(n)
            u.append([t / n for t in diff])
        chord = [
            mp.sqrt(sum((u[(k + 1) % 3][c] - u[(k + 2) % 3][c]) ** 2 for c in range(3))) for k in range(3)
        ]
        theta = [2 * mp.asin(t / 2) for t in chord]
        h = sum(theta) / 2
        sign = mp.sign(mp.det(mp.matrix(u)))
        cos = [
            2 * mp.sin(h) * mp.sin(h - theta[k]) / (mp.sin(theta[(k + 1) % 3]) * mp.sin(theta[(k + 2) % 3]))
            - 1
            for k in range(3)
        ]
        sin = [sign * mp.sqrt(1 - c * c) for c in cos]
        for k in range(3):
            kp, km = (k + 1) % 3, (k + 2) % 3
            w = (theta[k] - cos[kp] * theta[km] - cos[km] * theta[kp]) / (d[k] * mp.sin(theta[kp]) * sin[km])
            wsum += w
            acc = [acc[q] + w * dv[f[k]][q] for q in range(3)]
    return [a / wsum for a in acc]


def _mp_jacobian(point, verts, disp, faces) -> torch.Tensor:
    import mpmath

    with mpmath.workdps(50):
        x = [mpmath.mpf(float(c)) for c in point.tolist()]
        step = mpmath.mpf("1e-18")
        cols = []
        for k in range(3):
            xp, xm = list(x), list(x)
            xp[k] += step
            xm[k] -= step
            a, b = _mp_cage_map(xp, verts, disp, faces), _mp_cage_map(xm, verts, disp, faces)
            cols.append([float((a[q] - b[q]) / (2 * step)) + (q == k) for q in range(3)])
    return torch.tensor(cols, dtype=F64).T


def test_kernel_is_at_least_as_accurate_where_the_two_disagree(cpu_kernel):
    """Against a 50-digit reference, at the inside points where the kernel and PyTorch differ most."""
    verts, faces = _lumpy_cage()
    disp = _bend(verts) - verts
    pts = _points(3000, seed=1, radius=1.4)
    _, j_ref, w_ref, _ = _map_and_jacobian_raw(pts, verts, disp, faces)
    _, j, _, _ = native.map_and_jacobian(pts, verts, disp, faces, float(bbox_diagonal(verts)))
    inside = (w_ref > 0).nonzero().squeeze(1)
    gap = (j - j_ref).abs().amax((1, 2))[inside]
    worst = inside[gap.argsort(descending=True)[:3]]
    assert gap.max() > 1e-11  # there is something to decide
    for i in worst.tolist():
        exact = _mp_jacobian(pts[i], verts, disp, faces)
        err_native = (j[i] - exact).abs().max()
        err_torch = (j_ref[i] - exact).abs().max()
        assert err_native <= max(1.5 * err_torch, 1e-12), (i, float(err_native), float(err_torch))


def test_surface_points_are_flagged_and_fixed_like_pytorch(cpu_kernel):
    verts, faces = _lumpy_cage(seed=2)
    verts_dst = _bend(verts)
    tri = verts[faces[:5]]
    normal = torch.nn.functional.normalize(
        torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), dim=-1
    )
    inner = _points(40, seed=3, radius=0.4)
    pts = torch.cat(
        [verts[:5], tri.mean(1), 0.5 * (tri[:, 0] + tri[:, 1]), tri.mean(1) - 1e-9 * normal, inner]
    )
    _, _, _, flag = native.map_and_jacobian(pts, verts, verts_dst - verts, faces, float(bbox_diagonal(verts)))
    assert flag[:15].all() and not flag[20:].any()
    got = exact_jacobian(pts, verts, verts_dst, faces, backend="native")
    ref = exact_jacobian(pts, verts, verts_dst, faces, backend="torch")
    assert got[3] == ref[3] >= 15
    assert torch.isfinite(got[1]).all()
    assert (got[0] - ref[0]).abs().max() < 1e-12 and (got[1] - ref[1]).abs().max() < 1e-9
    assert torch.equal(got[2] > 0, ref[2] > 0)


def test_identity_and_affine_cages(cpu_kernel):
    verts, faces = _lumpy_cage(seed=4)
    pts = _points(500, seed=5, radius=0.8)
    mapped, jac, _, _ = exact_jacobian(pts, verts, verts, faces, backend="native")
    assert torch.equal(mapped, pts) and torch.equal(jac, torch.eye(3, dtype=F64).expand_as(jac))
    g = torch.Generator().manual_seed(6)
    a = torch.eye(3, dtype=F64) + 0.4 * torch.randn(3, 3, generator=g, dtype=F64)
    t = torch.tensor([0.5, -0.2, 1.0], dtype=F64)
    mapped, jac, _, _ = exact_jacobian(pts, verts, verts @ a.T + t, faces, backend="native")
    assert (jac - a).abs().max() < 1e-10 and (mapped - (pts @ a.T + t)).abs().max() < 1e-12


def test_thread_counts_sizes_and_non_finite_points(cpu_kernel):
    verts, faces = _lumpy_cage(seed=7)
    verts_dst = _bend(verts)
    pts = _points(1001, seed=8, radius=1.2)
    pts[7, 1] = float("nan")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = exact_jacobian(pts, verts, verts_dst, faces, backend="native")
        torch.set_num_threads(max(2, threads))
        many = exact_jacobian(
            pts, verts, verts_dst, faces, backend="native", chunk_elements=97 * faces.shape[0]
        )
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one[:3], many[:3], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)
    assert torch.equal(one[1][7], torch.eye(3, dtype=F64)) and torch.isnan(one[2][7])
    single = exact_jacobian(pts[:1], verts, verts_dst, faces, backend="native")
    assert torch.equal(single[1], one[1][:1])
    empty = exact_jacobian(pts[:0], verts, verts_dst, faces, backend="native")
    assert empty[1].shape == (0, 3, 3)


def test_build_is_cached_and_keyed_by_source(cpu_kernel, tmp_path, monkeypatch):
    monkeypatch.setenv("CAGEGS_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_LIBS", {})
    native.load("cpu")
    built = sorted((tmp_path / "native").glob("*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    monkeypatch.setattr(native, "_LIBS", {})
    native.load("cpu")  # a new process: loads the cached build
    assert sorted((tmp_path / "native").glob("*.so")) == built and built[0].stat().st_mtime_ns == stamp
    edited = tmp_path / "edited.cu"
    edited.write_text(native.SOURCE.read_text() + "\n// edited\n")
    monkeypatch.setattr(native, "SOURCE", edited)
    monkeypatch.setattr(native, "_LIBS", {})
    native.load("cpu")
    assert len(list((tmp_path / "native").glob("*.so"))) == 2


def test_missing_compiler_falls_back_with_one_warning(tmp_path, monkeypatch):
    monkeypatch.setenv("CAGEGS_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_LIBS", {})
    monkeypatch.setattr(native, "_ERRORS", {})
    monkeypatch.setattr(native, "_WARNED", set())
    monkeypatch.setattr(native, "_cxx", lambda: None)
    verts, faces = _lumpy_cage(seed=9)
    verts_dst = _bend(verts)
    pts = _points(50, seed=10, radius=0.5)
    ref = exact_jacobian(pts, verts, verts_dst, faces, backend="torch")
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        got = exact_jacobian(pts, verts, verts_dst, faces)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        exact_jacobian(pts, verts, verts_dst, faces)  # warned once only
    assert torch.equal(got[1], ref[1])
    with pytest.raises(native.NativeBuildError, match="no C\\+\\+ compiler"):
        exact_jacobian(pts, verts, verts_dst, faces, backend="native")
    with pytest.raises(ValueError, match="backend"):
        exact_jacobian(pts, verts, verts_dst, faces, backend="fast")


def test_env_switch_keeps_everything_in_pytorch(monkeypatch):
    monkeypatch.setenv("CAGEGS_NATIVE", "0")

    def boom(*args, **kwargs):
        raise AssertionError("the kernel ran although CAGEGS_NATIVE=0")

    monkeypatch.setattr(native, "map_and_jacobian", boom)
    verts, faces = _lumpy_cage(seed=11)
    pts = _points(20, seed=12, radius=0.5)
    jac = exact_jacobian(pts, verts, _bend(verts), faces)[1]
    assert torch.isfinite(jac).all()


@pytest.mark.cuda
def test_cuda_kernel_on_a_million_points():
    if not torch.cuda.is_available():
        pytest.skip("CUDA not available")
    verts, faces = _lumpy_cage(seed=13)
    verts_dst = _bend(verts)
    pts = _points(1_000_000, seed=14, radius=1.1)
    got = exact_jacobian(pts.cuda(), verts.cuda(), verts_dst.cuda(), faces.cuda(), backend="native")
    idx = torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(15))[:2000]
    ref = exact_jacobian(pts[idx], verts, verts_dst, faces, backend="torch")
    cpu = exact_jacobian(pts[idx], verts, verts_dst, faces, backend="native")
    inside = ref[2] > 0
    assert torch.isfinite(got[1]).all() and torch.isfinite(got[0]).all()
    for other in (ref, cpu):
        err = (got[1].cpu()[idx] - other[1]).abs().amax((1, 2))
        # Round-off level except at the few ill-conditioned points (near the planes of other
        # faces), where a 50-digit reference shows both paths off by ~1e-6 (seen on the CPU).
        assert err[inside].quantile(0.99) < 1e-10 and err[inside].max() < 1e-5 and err.max() < 1e-3
        assert (got[0].cpu()[idx] - other[0]).abs().max() < 1e-8


def test_basis_kernel_gives_the_weights_and_gradients_of_every_cage_map(device, cpu_kernel):
    """φ and ∇φ in one pass: contracted with any displacement they are the kernel's own map and J."""
    if device.type == "cuda" and not native.available(device, warn=False):
        pytest.fail(f"CUDA is present but the CUDA kernel did not build: {native._ERRORS}")
    verts, faces = _lumpy_cage()
    pts = _points(2000, seed=3, radius=1.4)
    scale = float(bbox_diagonal(verts))
    basis, wsum, flag = native.basis(pts.to(device), verts.to(device), faces.to(device), scale)
    basis, wsum, flag = basis.cpu(), wsum.cpu(), flag.cpu()
    assert basis.shape == (2000, 4, verts.shape[0]) and not flag.any()
    inside = wsum > 0
    # partition of unity and linear precision: Σφ = 1, Σφ·C = x, Σ∇φ = 0, Σ∇φ ⊗ C = I
    torch.testing.assert_close(
        basis[inside, 0].sum(-1), torch.ones(int(inside.sum()), dtype=F64), atol=1e-12, rtol=0
    )
    torch.testing.assert_close(basis[inside, 0] @ verts, pts[inside], atol=1e-11, rtol=0)
    torch.testing.assert_close(
        basis[inside, 1:].sum(-1), torch.zeros(int(inside.sum()), 3, dtype=F64), atol=1e-9, rtol=0
    )
    for seed, disp in enumerate((_bend(verts) - verts, 0.3 * torch.randn(verts.shape, dtype=F64))):
        m, j, w, f = native.map_and_jacobian(pts, verts, disp, faces, scale)
        assert not f.any()
        mapped = pts + basis[:, 0] @ disp
        torch.testing.assert_close(mapped[inside], m[inside], atol=1e-11, rtol=0)
        # outside, the weights of both signs cancel: on CUDA the map agrees with the CPU kernel's
        # to a relative 1e-7 of its size
        outside_atol = 1e-11 if device.type == "cpu" else 1e-7 * float(m[~inside].abs().max())
        torch.testing.assert_close(mapped[~inside], m[~inside], atol=outside_atol, rtol=0)
        jac = torch.eye(3, dtype=F64) + (basis[:, 1:] @ disp).transpose(1, 2)
        err = (jac - j).abs().amax((1, 2)) / j.abs().amax((1, 2))
        # (on CUDA, against the CPU kernel: fused multiply-adds round differently near other faces'
        # planes; an H200 gave 99th percentiles of 1.05e-11 inside and 2.3e-8 outside)
        tight, loose = (1e-12, 1e-8) if device.type == "cpu" else (1e-10, 1e-7)
        assert err[inside].quantile(0.99) < tight and err[inside].max() < 1e-7, seed
        assert err[~inside].quantile(0.99) < loose, seed
        if device.type == "cpu":
            assert torch.equal(w, wsum)
        else:  # the CPU kernel's W against the CUDA kernel's
            torch.testing.assert_close(w, wsum, rtol=1e-8, atol=0)


def test_basis_kernel_flags_surface_points(cpu_kernel):
    verts, faces = _lumpy_cage()
    pts = torch.cat([verts[:3], verts[faces[:2]].mean(1), _points(10, seed=4, radius=0.3)])
    _, _, flag = native.basis(pts, verts, faces, float(bbox_diagonal(verts)))
    assert flag[:5].all() and not flag[5:].any()


# ---- the learning kernel: phi and its gradient with respect to the cage vertices ----


def _phi_and_vertex_grad(points, verts, faces, weights, fused: bool):
    from cagegs_ns.ops.mvc import mean_value_coordinates
    from cagegs_ns.ops.native import fused_kernels

    v = verts.clone().requires_grad_(True)
    with fused_kernels(fused):
        phi, wsum = mean_value_coordinates(points, v, faces)
        (grad,) = torch.autograd.grad((phi * weights).sum(), v)
    return phi.detach(), wsum, grad


def test_learning_kernel_matches_autograd_inside_on_and_outside_the_cage(device, cpu_kernel):
    """The fused coordinates and their vertex gradient equal PyTorch's formula and autograd: inside
    (to round-off), on a vertex and on a face (the snapping and its barycentric gradient), and
    outside away from the faces' planes."""
    if device.type == "cuda" and not native.available(device, warn=False):
        pytest.fail(f"CUDA is present but the CUDA kernel did not build: {native._ERRORS}")
    verts, faces = _lumpy_cage(3)
    inside = _points(600, seed=4, radius=0.5)
    on_vertex = verts[[0, 7]]
    on_face = verts[faces[[2, 11]]].mean(1)
    outside = _points(400, seed=5, radius=2.5)
    outside = outside[outside.norm(dim=1) > 1.8]
    pts = torch.cat([inside, on_vertex, on_face, outside]).to(device)
    v, f = verts.to(device), faces.to(device)
    g = torch.randn(pts.shape[0], verts.shape[0], generator=torch.Generator().manual_seed(6), dtype=F64)
    g = g.to(device)
    phi_t, w_t, _ = _phi_and_vertex_grad(pts, v, f, g, fused=False)
    phi_k, w_k, _ = _phi_and_vertex_grad(pts, v, f, g, fused=True)
    n_in = inside.shape[0]
    err = (phi_k - phi_t).abs().amax(1)
    assert err[: n_in + 4].max() < 1e-13  # inside and on the surface: round-off
    assert err[n_in + 4 :].max() < 1e-8  # outside, sums of large weights of both signs
    assert torch.allclose(w_k, w_t, rtol=1e-8, atol=0)
    assert torch.equal(w_k[600:604], torch.ones(4, dtype=F64, device=device))  # snapped rows: W = 1
    assert torch.allclose(phi_k[600:602].sum(1), torch.ones(2, dtype=F64, device=device))

    def row_grads(rows, fused):
        mask = torch.zeros_like(g)
        mask[rows] = 1.0
        return _phi_and_vertex_grad(pts, v, f, g * mask, fused)[2]

    groups = {
        "inside": slice(0, n_in),
        "on a face": slice(n_in + 2, n_in + 4),
        "outside": slice(n_in + 4, None),
    }
    for name, rows in groups.items():
        ref, got = row_grads(rows, False), row_grads(rows, True)
        rel = (got - ref).abs().max() / ref.abs().max()
        # outside, near other faces' planes, the formula is ill-conditioned (see above)
        assert rel < (1e-3 if name == "outside" else 1e-12), (name, rel)
    on_vertex_rows = slice(n_in, n_in + 2)  # one-hot rows: no gradient on either path
    assert not row_grads(on_vertex_rows, True).any() and not row_grads(on_vertex_rows, False).any()


def test_learning_kernel_is_deterministic_and_leaves_points_without_gradient(cpu_kernel):
    from cagegs_ns.ops.mvc import mean_value_coordinates
    from cagegs_ns.ops.native import fused_kernels

    verts, faces = _lumpy_cage(1)
    pts = _points(300, seed=2, radius=0.6)
    g = torch.randn(300, verts.shape[0], generator=torch.Generator().manual_seed(3), dtype=F64)
    runs = [_phi_and_vertex_grad(pts, verts, faces, g, fused=True) for _ in range(2)]
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][2], runs[1][2])
    # points that need a gradient, or float32 inputs, stay on the PyTorch path (which gives it)
    p = pts.clone().requires_grad_(True)
    with fused_kernels():
        phi, _ = mean_value_coordinates(p, verts, faces)
        (gp,) = torch.autograd.grad(phi.sum(), p)
    assert gp.shape == p.shape
    with fused_kernels():
        phi32, _ = mean_value_coordinates(pts.float(), verts.float(), faces)
    assert phi32.dtype == torch.float32


def test_learning_kernel_under_forward_mode_ad_falls_back(cpu_kernel):
    """Exact Jacobians take forward-mode derivatives through the coordinates; the kernel has none,
    so dual inputs stay on the PyTorch path."""
    import torch.autograd.forward_ad as fwAD

    from cagegs_ns.ops.mvc import mean_value_coordinates
    from cagegs_ns.ops.native import fused_kernels

    verts, faces = _lumpy_cage(2)
    pts = _points(50, seed=7, radius=0.5)
    with fwAD.dual_level(), fused_kernels():
        dual = fwAD.make_dual(pts, torch.ones_like(pts))
        phi, _ = mean_value_coordinates(dual, verts, faces)
        tangent = fwAD.unpack_dual(phi).tangent
    assert tangent is not None and torch.isfinite(tangent).all()


def test_patch_terms_kernel_matches_the_sync_free_losses_and_their_gradients(device, cpu_kernel, monkeypatch):
    """Cage learning's fused patch terms: their means equal normal_loss and point_to_surface_loss
    on the sync-free path (closed-form eigenvectors, adjugate iterations) that a CUDA-graphed step
    takes, and so do the gradients with respect to the deformed points; also with given source
    normals, and deterministic."""
    from cagegs_ns.cage import losses as L

    if device.type == "cuda" and not native.available(device, warn=False):
        pytest.fail(f"CUDA is present but the CUDA kernel did not build: {native._ERRORS}")
    monkeypatch.setattr(L, "_sync_free", lambda t: True)
    g = torch.Generator().manual_seed(0)
    xs = torch.randn(800, 3, generator=g, dtype=F64) * torch.tensor([1.0, 0.6, 0.04], dtype=F64)
    xs = xs.to(device)
    patches = L.source_patches(xs, 16)
    mix = torch.tensor([[1.1, 0.2, 0.0], [0.1, 0.9, 0.3], [0.0, 0.1, 1.2]], dtype=F64, device=device)
    bent = (
        xs @ mix
        + 0.02 * torch.sin(5 * xs[:, :1])
        + 0.01 * torch.randn(800, 3, generator=g, dtype=F64).to(device)
    )
    given = torch.nn.functional.normalize(
        patches.normals + 0.3 * torch.randn(800, 3, generator=g, dtype=F64).to(device), dim=1
    )
    for normals in (None, given):
        d = bent.clone().requires_grad_(True)
        ref = patches if normals is None else L.LocalPatches(patches.idx, normals, patches.offsets)
        loss_n, loss_f = L.normal_loss(ref, d), L.point_to_surface_loss(patches, d)
        grad_ref = torch.autograd.grad(0.3 * loss_n + 0.7 * loss_f, d)[0]
        terms = [L.fused_patch_terms(patches, d, normals) for _ in range(2)]
        (n, f) = terms[0]
        assert torch.allclose(n.mean(), loss_n, rtol=1e-12) and torch.allclose(f.mean(), loss_f, rtol=1e-12)
        grads = [torch.autograd.grad(0.3 * a.mean() + 0.7 * b.mean(), d)[0] for a, b in terms]
        assert (grads[0] - grad_ref).abs().max() < 1e-11 * grad_ref.abs().max()
        assert torch.equal(grads[0], grads[1])
