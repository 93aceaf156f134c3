"""Chamfer distance, nearest neighbours and normalisation against naive float64 references."""

from __future__ import annotations

import pytest
import torch
from _reference import chamfer as _naive_chamfer

from cagegs_ns.ops.chamfer import chamfer_distance, nearest_neighbors, normalise_points

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_chamfer_matches_naive_reference_across_chunks(device, dtype, tol):
    g = torch.Generator().manual_seed(0)
    a = torch.randn(517, 3, generator=g, dtype=torch.float64)
    b = torch.randn(389, 3, generator=g, dtype=torch.float64) * 0.7 + 0.1
    ref = _naive_chamfer(a, b)
    for chunk in (None, 1000, 389 * 7):
        got = chamfer_distance(a.to(device, dtype), b.to(device, dtype), chunk_elements=chunk)
        assert abs(float(got) - float(ref)) <= tol * float(ref)
    ab, ba = chamfer_distance(a.to(device), b.to(device), return_directions=True)
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    assert float(ab) == pytest.approx(float(d.min(1).values.mean()), rel=1e-12)
    assert float(ba) == pytest.approx(float(d.min(0).values.mean()), rel=1e-12)


def test_chamfer_is_zero_for_identical_sets_and_symmetric(device):
    a = torch.rand(200, 3, dtype=torch.float64, device=device)
    b = torch.rand(150, 3, dtype=torch.float64, device=device)
    assert float(chamfer_distance(a, a)) == 0.0
    assert float(chamfer_distance(a, b)) == pytest.approx(float(chamfer_distance(b, a)), rel=1e-14)


def test_chamfer_gradient_matches_gradcheck():
    g = torch.Generator().manual_seed(1)
    a = torch.randn(20, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(15, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: chamfer_distance(x, y, chunk_elements=40), (a, b))


def test_nearest_neighbors_k_matches_sorted_naive(device):
    g = torch.Generator().manual_seed(2)
    q = torch.randn(64, 3, generator=g, dtype=torch.float64)
    r = torch.randn(100, 3, generator=g, dtype=torch.float64)
    d, idx = nearest_neighbors(q.to(device), r.to(device), k=5, chunk_elements=300)
    full = ((q[:, None] - r[None]) ** 2).sum(-1)
    ref_d, ref_i = torch.sort(full, dim=1)
    torch.testing.assert_close(d.cpu(), ref_d[:, :5], rtol=1e-12, atol=1e-14)
    assert torch.equal(idx.cpu(), ref_i[:, :5])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("k", [1, 16])
def test_cpu_kd_tree_search_matches_the_exhaustive_search(monkeypatch, dtype, k):
    """The CPU's k-d tree (from KD_TREE_MIN_PAIRS pairs on) finds the same neighbours as the
    exhaustive search, and non-finite points fall back to the exhaustive search."""
    import cagegs_ns.ops.chamfer as chamfer_mod

    g = torch.Generator().manual_seed(3)
    q = torch.randn(700, 3, generator=g, dtype=torch.float64).to(dtype)
    r = (torch.rand(900, 3, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    assert q.shape[0] * r.shape[0] >= chamfer_mod.KD_TREE_MIN_PAIRS
    full = ((q.double()[:, None] - r.double()[None]) ** 2).sum(-1)
    ref_d, ref_i = torch.sort(full, dim=1)
    kd = chamfer_mod.knn_indices(q, r, k)
    assert kd.dtype == torch.int64 and kd.shape == (700, k)
    assert torch.equal(kd, ref_i[:, :k])
    d, idx = nearest_neighbors(q, r, k)
    assert torch.equal(idx, kd) and d.dtype == dtype
    monkeypatch.setattr(chamfer_mod, "KD_TREE_MIN_PAIRS", float("inf"))
    exhaustive = chamfer_mod.knn_indices(q, r, k)
    # the exhaustive search ranks |r|^2 - 2 q.r in the input dtype: in float32 a near tie may
    # swap two neighbours of almost the same distance
    same = (exhaustive == kd).all(1).float().mean()
    assert same == 1.0 if dtype == torch.float64 else same > 0.99
    monkeypatch.undo()
    q_nan = q.clone()
    q_nan[5, 1] = float("nan")
    assert chamfer_mod._kd_tree_knn(q_nan, r, k) is None
    assert chamfer_mod.knn_indices(q_nan, r, k).shape == (700, k)


def test_nearest_neighbors_bad_arguments_raise():
    with pytest.raises(ValueError, match=r"query must have shape \[P, 3\]"):
        nearest_neighbors(torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="ref is empty"):
        nearest_neighbors(torch.zeros(4, 3), torch.zeros(0, 3))
    with pytest.raises(ValueError, match=r"k must be in \[1, 4\]"):
        nearest_neighbors(torch.zeros(4, 3), torch.rand(4, 3), k=5)


def test_normalise_points_modes(device):
    p = torch.tensor([[0.0, 0.0, 0.0], [4.0, 1.0, 2.0], [1.0, -1.0, 0.5]], dtype=torch.float64, device=device)
    n, c, s = normalise_points(p, "maxabs")
    torch.testing.assert_close(c.cpu(), torch.tensor([2.0, 0.0, 1.0], dtype=torch.float64))
    assert float(s) == 2.0 and float(n.abs().max()) == 1.0
    torch.testing.assert_close(n * s + c, p)
    n, c, s = normalise_points(p, "diagonal")
    assert float(s) == pytest.approx((16 + 4 + 4) ** 0.5)
    assert float((n.amax(0) - n.amin(0)).norm()) == pytest.approx(1.0)
    torch.testing.assert_close(
        0.5 * (n.amax(0) + n.amin(0)), torch.zeros(3, dtype=torch.float64, device=device)
    )


def test_normalise_points_rejects_degenerate_and_bad_mode():
    with pytest.raises(ValueError, match="degenerate point set"):
        normalise_points(torch.ones(10, 3), "maxabs")
    with pytest.raises(ValueError, match="degenerate point set"):
        normalise_points(torch.ones(1, 3), "diagonal")
    with pytest.raises(ValueError, match="mode must be 'maxabs' or 'diagonal'"):
        normalise_points(torch.rand(10, 3), "unit")
