"""The cage-editing core (`cagegs_ns.cage.edit`): the linear cage field, the edit session, coalescing."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from cagegs_ns.cage.edit import CageField, EditSession, LatestWins, stored_weights
from cagegs_ns.cage.template import icosphere
from cagegs_ns.ops.deform import DeformSettings, compute_deformation
from cagegs_ns.types import Cage


def _points(n: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1)
    r = 0.8 * torch.rand(n, 1, generator=gen, dtype=torch.float64) ** (1 / 3)
    return d * r


def _cage() -> Cage:
    c = icosphere(42)
    return Cage(c.verts.double() * torch.tensor([1.0, 0.8, 1.2], dtype=torch.float64), c.faces)


def _edited(cage: Cage, seed: int = 1, amount: float = 0.15) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return cage.verts + amount * torch.randn(cage.verts.shape, generator=gen, dtype=torch.float64)


def test_field_equals_exact_deformation_of_any_cage(device):
    cage = _cage().to(device)
    x = _points(500).to(device)
    field = CageField(x, cage.verts, cage.faces, dtype=torch.float64)
    for seed in (1, 2):
        target = _edited(cage.to("cpu"), seed).to(device)
        ref = compute_deformation(x, cage, Cage(target, cage.faces), DeformSettings())
        means, jac = field.evaluate(target)
        torch.testing.assert_close(means, ref.deformed_means, atol=1e-10, rtol=0)
        torch.testing.assert_close(jac, ref.jacobian, atol=1e-9, rtol=0)
    # float32 field: the viewer's working precision
    field32 = CageField(x.float(), cage.verts, cage.faces, dtype=torch.float32)
    means, jac = field32.evaluate(target)
    torch.testing.assert_close(means.double(), ref.deformed_means, atol=2e-6, rtol=0)
    torch.testing.assert_close(jac.double(), ref.jacobian, atol=2e-5, rtol=0)


def test_field_of_the_source_cage_is_exactly_the_identity():
    cage = _cage()
    x = _points(300).float()
    field = CageField(x, cage.verts, cage.faces, dtype=torch.float32)
    means, jac = field.evaluate(cage.verts)
    assert torch.equal(means, x)
    assert torch.equal(jac, torch.eye(3).expand(300, 3, 3))
    out_m, out_j = torch.empty(300, 3), torch.empty(300, 3, 3)
    m2, j2 = field.evaluate(_edited(cage), out_means=out_m, out_jacobian=out_j)
    assert m2 is out_m and j2 is out_j and not torch.equal(out_m, x)


def test_frozen_gaussians_keep_identity_and_are_found_from_stored_buffers():
    cage = _cage()
    x = _points(400).float()
    target = _edited(cage)
    full = CageField(x, cage.verts, cage.faces)
    means, jac = full.evaluate(target)
    keep = torch.zeros(400, dtype=torch.bool)
    keep[::3] = True  # a run that deformed only two thirds (an object selection)
    stored_means = torch.where(keep[:, None], x, means)
    stored_jac = torch.where(keep[:, None, None], torch.eye(3), jac)
    w, grad = stored_weights(x, stored_means, stored_jac, full, target)
    assert torch.equal(w == 0, keep) and torch.equal(w[~keep], torch.ones(int((~keep).sum()), dtype=w.dtype))
    assert not grad.any()
    # the source cage (a manual run not yet edited) freezes nothing
    assert stored_weights(x, x, torch.eye(3).expand(400, 3, 3), full, cage.verts) is None
    field = CageField(x, cage.verts, cage.faces, weights=(w, grad))
    assert torch.equal(field.frozen, keep)
    m, j = field.evaluate(_edited(cage, seed=5, amount=0.3))
    assert torch.equal(m[keep], x[keep])
    assert torch.equal(j[keep], torch.eye(3).expand(int(keep.sum()), 3, 3))
    assert not torch.equal(m[~keep], x[~keep])


def test_position_only_field_keeps_identity_jacobian():
    cage = _cage()
    x = _points(100)
    field = CageField(x, cage.verts, cage.faces, dtype=torch.float64, position_only=True)
    target = _edited(cage)
    m, j = field.evaluate(target)
    ref = compute_deformation(x, cage, Cage(target, cage.faces))
    torch.testing.assert_close(m, ref.deformed_means, atol=1e-10, rtol=0)
    assert torch.equal(j, torch.eye(3, dtype=torch.float64).expand(100, 3, 3))


def test_folding_edit_is_counted_and_its_vertex_named():
    cage = _cage()
    x = _points(2000)
    field = CageField(x, cage.verts, cage.faces, dtype=torch.float64)
    _, jac = field.evaluate(_edited(cage, amount=0.02))
    assert field.folds(jac, _edited(cage, amount=0.02)) == (0, [])
    folded = cage.verts.clone()
    v = 5
    folded[v] = -1.6 * folded[v]  # push a vertex through the cage to the far side
    _, jac = field.evaluate(folded)
    count, verts = field.folds(jac, folded)
    assert count > 0 and v in verts
    assert field.folds(jac, folded, lam=0.0) == (0, [])  # at λ = 0 nothing folds


def test_session_select_drag_undo_reset():
    cage = _cage()
    src = cage.verts.numpy()
    start = src * 1.1
    s = EditSession(source=src, start=start)
    np.testing.assert_array_equal(s.verts, start)
    near = s.within(0, 0.6)
    assert 0 in near and len(near) > 1 and len(near) < s.num_verts
    s.select(near)
    centre = s.pivot()
    np.testing.assert_allclose(centre, start[near].mean(0))
    for step in (0.1, 0.2, 0.3):  # a drag reports absolute poses: the last one counts
        s.drag(centre + [step, 0, 0])
    expect = start.copy()
    expect[near, 0] += 0.3
    np.testing.assert_allclose(s.verts, expect)
    # a 90° turn about z around the pivot
    s.pivot()
    q = (np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))
    turned = s.drag(expect[near].mean(0), q)
    rel = expect[near] - expect[near].mean(0)
    np.testing.assert_allclose(
        turned[near] - expect[near].mean(0), rel[:, [1, 0, 2]] * [-1, 1, 1], atol=1e-12
    )
    np.testing.assert_allclose(s.undo(), expect)
    np.testing.assert_allclose(s.undo(), start)
    np.testing.assert_allclose(s.undo(), start)  # nothing left to undo
    s.select([3]).copy()
    s.move([0, 0, 0.5])
    assert s.verts[3, 2] == pytest.approx(start[3, 2] + 0.5)
    np.testing.assert_array_equal(s.reset(), start)
    assert s.undo()[3, 2] == pytest.approx(start[3, 2] + 0.5)
    assert s.select([1, 2], add=False) == [1, 2] and s.select([2, 4], add=True) == [1, 4]
    with pytest.raises(ValueError, match="out of range"):
        s.select([99])


def test_session_mirror_moves_partner_by_reflected_offset():
    cage = _cage()
    src = cage.verts.numpy()
    s = EditSession(source=src, start=src, mirror="x")
    partner = s.partners()
    assert (partner >= 0).all()  # the icosphere is symmetric in x
    v = int(np.argmax(src[:, 0]))
    p = int(partner[v])
    assert p != v and src[p, 0] == pytest.approx(-src[v, 0])
    s.select([v])
    s.move([0.2, 0.1, -0.05])
    np.testing.assert_allclose(s.verts[v] - src[v], [0.2, 0.1, -0.05])
    np.testing.assert_allclose(s.verts[p] - src[p], [-0.2, 0.1, -0.05])
    on_plane = int(np.argmin(np.abs(src[:, 0])))
    assert partner[on_plane] == on_plane
    s.select([on_plane])
    s.move([0.3, 0.2, 0.0])
    assert s.verts[on_plane, 0] == pytest.approx(src[on_plane, 0])
    assert s.verts[on_plane, 1] == pytest.approx(src[on_plane, 1] + 0.2)
    moved = np.nonzero(np.abs(s.verts - src).sum(1) > 0)[0]
    assert set(moved.tolist()) == {v, p, on_plane}


def test_latest_wins_burst_from_threads_ends_in_the_last_state():
    applied: list[dict] = []
    lock = threading.Lock()
    inside = []

    def apply(state):
        with lock:  # would fail if two applies overlapped
            inside.append(1)
            assert len(inside) == 1
        time.sleep(0.002)
        applied.append(state)
        with lock:
            inside.pop()

    latest = LatestWins(apply, {"lam": 0.0, "verts": None})
    barrier = threading.Barrier(8)

    def worker(k: int) -> None:
        barrier.wait()
        for i in range(25):
            latest.submit(lam=k * 100 + i)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert latest.wait_idle(10)
    latest.submit(lam=12345.0, verts="last")  # the final, ordered request
    assert latest.wait_idle(10)
    assert applied[-1] == {"lam": 12345.0, "verts": "last"}
    assert len(applied) < 8 * 25 + 1  # the burst was coalesced


def test_latest_wins_final_state_equals_single_update():
    """A threaded burst of cage edits through LatestWins gives the same Gaussians as one update."""
    cage = _cage()
    x = _points(300).float()
    field = CageField(x, cage.verts, cage.faces)
    out_m, out_j = torch.empty(300, 3), torch.empty(300, 3, 3)
    targets = [_edited(cage, seed=s) for s in range(40)]

    def apply(state):
        field.evaluate(state["verts"], out_means=out_m, out_jacobian=out_j)

    latest = LatestWins(apply, {"verts": cage.verts})
    ths = [threading.Thread(target=latest.submit, kwargs={"verts": t}) for t in targets[:-1]]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    latest.submit(verts=targets[-1])
    assert latest.wait_idle(10)
    m, j = field.evaluate(targets[-1])
    assert torch.equal(out_m, m) and torch.equal(out_j, j)


def test_latest_wins_reports_errors_and_keeps_working():
    calls = []

    def apply(state):
        calls.append(state["v"])
        if state["v"] == 1:
            raise RuntimeError("boom")

    latest = LatestWins(apply, {"v": 0})
    assert latest.submit(v=1)
    assert isinstance(latest.last_error, RuntimeError)
    assert latest.submit(v=2) and latest.last_error is None and calls == [1, 2]


def _fade(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A smooth fade along x (w = 1 for x < -0.2, 0 for x > 0.3, smoothstep between) and ∇w."""
    t = ((0.3 - x[:, 0]) / 0.5).clamp(0, 1)
    w = t * t * (3 - 2 * t)
    dw = torch.where((t > 0) & (t < 1), 6 * t * (1 - t) * (-1 / 0.5), torch.zeros_like(t))
    grad = torch.zeros_like(x)
    grad[:, 0] = dw
    return w, grad


def _blend(x, means, jac, w, grad):
    eye = torch.eye(3, dtype=x.dtype)
    d = means - x
    return x + w[:, None] * d, eye + w[:, None, None] * (jac - eye) + d[:, :, None] * grad[:, None, :]


def test_faded_run_keeps_its_fade_for_any_edited_cage():
    """A run written with a scene selection fades the map (w, ∇w); the fade is recovered from the
    stored buffers and any edited cage gives the same fade of its own map, exactly."""
    cage = _cage()
    x = _points(600)
    target = _edited(cage)
    full = CageField(x, cage.verts, cage.faces, dtype=torch.float64)
    means, jac = full.evaluate(target)
    w, grad = _fade(x)
    stored_m, stored_j = _blend(x, means, jac, w, grad)
    stored_m[w == 0], stored_j[w == 0] = x[w == 0], torch.eye(3, dtype=torch.float64)
    got = stored_weights(x.float(), stored_m.float(), stored_j.float(), full, target)
    assert got is not None
    rw, rg = got
    assert torch.equal(rw[w == 1], torch.ones(int((w == 1).sum()), dtype=torch.float64))
    assert torch.equal(rw[w == 0], torch.zeros(int((w == 0).sum()), dtype=torch.float64))
    torch.testing.assert_close(rw, w, atol=1e-4, rtol=0)
    torch.testing.assert_close(rg, grad, atol=5e-3, rtol=0)
    faded = CageField(x, cage.verts, cage.faces, dtype=torch.float64, weights=(w, grad))
    other = _edited(cage, seed=9, amount=0.2)
    m2, j2 = faded.evaluate(other)
    ref_m, ref_j = _blend(x, *full.evaluate(other), w, grad)
    torch.testing.assert_close(m2, ref_m, atol=1e-10, rtol=0)
    torch.testing.assert_close(j2, ref_j, atol=1e-9, rtol=0)
    assert torch.equal(m2[w == 0], x[w == 0]) and int(faded.frozen.sum()) == int((w == 0).sum())
    # a plain run (w = 1 everywhere) needs no fade
    assert stored_weights(x.float(), means.float(), jac.float(), full, target) is None


def test_field_by_the_kernel_equals_the_field_by_passes_also_on_the_surface_and_for_nan(device):
    """The one-pass kernel build and the per-vertex exact-Jacobian passes give the same field,
    for points on cage vertices and faces (left to the passes' surface fix-up) too; a non-finite
    centre stays where it is."""
    from cagegs_ns.ops import native

    if not native.available(device, warn=False):
        pytest.skip("no fused kernel on this device")
    cage = _cage().to(device)
    x = torch.cat([cage.verts[:2], cage.verts[cage.faces[:2]].mean(1), _points(300).to(device)])
    x[-1, 1] = float("nan")
    by_kernel = CageField(x, cage.verts, cage.faces, dtype=torch.float64, backend="auto")
    by_passes = CageField(x, cage.verts, cage.faces, dtype=torch.float64, backend="torch")
    target = _edited(cage.to("cpu")).to(device)
    (m1, j1), (m2, j2) = by_kernel.evaluate(target), by_passes.evaluate(target)
    torch.testing.assert_close(m1[:-1], m2[:-1], atol=1e-10, rtol=0)
    torch.testing.assert_close(j1[:4], j2[:4], atol=0, rtol=0)  # the same fix-up for surface points
    torch.testing.assert_close(j1[4:-1], j2[4:-1], atol=1e-7, rtol=0)
    assert torch.equal(j1[-1], torch.eye(3, dtype=torch.float64, device=device))
    assert torch.isnan(m1[-1, 1]) and torch.equal(m1[-1, [0, 2]], x[-1, [0, 2]])
