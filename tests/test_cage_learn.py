"""Cage templates, the NeuralCage-style network, its losses and per-pair learning."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from cagegs_ns.cage import losses as L
from cagegs_ns.cage.learn import CageLearnConfig, learn_cages
from cagegs_ns.cage.network import CageNetwork
from cagegs_ns.cage.template import (
    fibonacci_sphere,
    fit_template,
    icosphere,
    is_convex,
    load_template,
    radial_gauge,
    resolve_template,
    subdivision,
)
from cagegs_ns.io.mesh import cage_signed_volume as signed_volume
from cagegs_ns.ops.chamfer import chamfer_distance, normalise_points
from cagegs_ns.ops.mvc import mean_value_coordinates, mean_value_coordinates_chunked
from cagegs_ns.types import Cage

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(autouse=True)
def _two_threads():
    old = torch.get_num_threads()
    torch.set_num_threads(min(old, 2))
    yield
    torch.set_num_threads(old)


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


def _edges_ok(cage: Cage) -> bool:
    """Closed 2-manifold with consistent winding: every directed edge once, its reverse once."""
    f = cage.faces.tolist()
    directed = [(a, b) for t in f for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))]
    s = set(directed)
    return len(s) == len(directed) and all((b, a) in s for a, b in directed)


def _blob(n: int, seed: int = 0, aspect=(1.0, 0.6, 0.4)) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g, dtype=torch.float64)
    p = p / p.norm(dim=1, keepdim=True)
    return p * torch.tensor(aspect, dtype=torch.float64)


def _chair_points(n: int, seed: int = 0) -> torch.Tensor:
    """Surface samples of a chair-like union of boxes (seat, back, four legs)."""
    trimesh = pytest.importorskip("trimesh")
    parts = [((1.0, 0.1, 1.0), (0, 0, 0)), ((1.0, 1.0, 0.1), (0, 0.55, -0.45))]
    parts += [((0.1, 0.8, 0.1), (sx * 0.45, -0.45, sz * 0.45)) for sx in (-1, 1) for sz in (-1, 1)]
    meshes = []
    for ext, ctr in parts:
        m = trimesh.creation.box(extents=ext)
        m.apply_translation(ctr)
        meshes.append(m)
    mesh = trimesh.util.concatenate(meshes)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return torch.from_numpy(np.asarray(pts, dtype=np.float64))


# --------------------------------------------------------------------------------------------------
# templates
# --------------------------------------------------------------------------------------------------


def test_icosphere_42_is_closed_outward_and_unit():
    c = icosphere(42)
    assert c.verts.shape == (42, 3) and c.faces.shape == (80, 3) and c.verts.dtype == torch.float64
    torch.testing.assert_close(c.verts.norm(dim=1), torch.ones(42, dtype=torch.float64))
    assert _edges_ok(c) and signed_volume(c) > 0 and is_convex(c)
    assert [icosphere(n).num_verts for n in (12, 40, 162, 600)] == [12, 42, 162, 642]


def test_icosphere_42_keeps_its_exact_vertex_and_face_order():
    """The default template is pinned bit for bit: learned cages and manual cage edits use its order."""
    import hashlib

    def digest(a: torch.Tensor) -> str:
        return hashlib.sha256(a.numpy().tobytes()).hexdigest()

    projected, flat = icosphere(42), icosphere(42, project=False)
    assert digest(projected.verts) == "28a9c5188a82b7baed4f9608bef37135371f66889144cd4069aa3b334fdc36f0"
    assert digest(flat.verts) == "1534fbf92296b80afc883d61af0e9adff7d0e1bfd31523c18fe93801339db2a9"
    faces = "99efa1ddb2ce84a8bd08a57f25e9f98706b4349a7441bc764e40333f2290ad6c"
    assert digest(projected.faces) == faces and digest(flat.faces) == faces


def test_flat_icosphere_is_neuralcage_template(shared_data):
    trimesh = pytest.importorskip("trimesh")
    ref = trimesh.load(shared_data / "cages" / "neuralcage_sphere_V42_F80.off", process=False)
    rv = torch.tensor(np.asarray(ref.vertices), dtype=torch.float64)
    ours = icosphere(42, project=False)
    d = torch.cdist(ours.verts, rv)
    assert float(d.min(1).values.max()) < 1e-6  # the file stores 7 decimals
    match = d.argmin(1)
    assert {tuple(sorted(t)) for t in match[ours.faces].tolist()} == {
        tuple(sorted(t)) for t in ref.faces.tolist()
    }
    # The reference file is wound outward as well.
    assert signed_volume(Cage(rv, torch.tensor(np.asarray(ref.faces)))) > 0


def test_fibonacci_sphere_has_exact_count_and_is_outward():
    for n in (20, 57, 100):
        c = fibonacci_sphere(n)
        assert c.num_verts == n and c.faces.shape[0] == 2 * n - 4
        assert _edges_ok(c) and signed_volume(c) > 0 and is_convex(c)


def test_fit_template_encloses_every_sample_with_the_margin():
    pts = _chair_points(2000) * torch.tensor([3.0, 1.0, 2.0], dtype=torch.float64) + 7.0
    for anisotropic in (False, True):
        for margin in (0.0, 0.3):
            cage = fit_template(icosphere(42), pts, margin, anisotropic=anisotropic)
            _, wsum = mean_value_coordinates_chunked(pts, cage.verts, cage.faces)
            assert bool((wsum > 0).all())
            center = 0.5 * (pts.amin(0) + pts.amax(0))
            gauge = radial_gauge(pts, cage, center)
            assert float(gauge.max()) == pytest.approx(1.0 / (1.0 + margin), rel=1e-9)
    iso = fit_template(icosphere(42), pts, 0.1)
    aniso = fit_template(icosphere(42), pts, 0.1, anisotropic=True)
    assert signed_volume(aniso) < signed_volume(iso)  # the stretched cage is tighter


def test_fit_template_handles_a_non_convex_user_cage(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    # A star-shaped but non-convex cage: an octahedron with its equatorial vertices pulled in.
    oct_ = trimesh.creation.icosphere(subdivisions=1)
    v = oct_.vertices.copy()
    v[np.abs(v[:, 1]) < 0.3] *= 0.6
    mesh = trimesh.Trimesh(v, oct_.faces[:, ::-1], process=False)  # inward winding on disk
    path = tmp_path / "cage.obj"
    mesh.export(path)
    cage = load_template(path)
    assert signed_volume(cage) > 0 and not is_convex(cage)
    pts = _blob(3000)
    fitted = fit_template(cage, pts, 0.05)
    _, wsum = mean_value_coordinates_chunked(pts, fitted.verts, fitted.faces)
    assert bool((wsum > 0).all())


def test_template_specs_and_bad_templates(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    assert resolve_template("icosphere42").num_verts == 42
    assert resolve_template("icosphere162").num_verts == 162
    assert resolve_template("sphere30").num_verts == 30
    box = trimesh.creation.box()
    box.export(tmp_path / "box.obj")
    assert resolve_template(str(tmp_path / "box.obj")).num_verts == 8
    with pytest.raises(ValueError, match="unknown cage template 'cube'"):
        resolve_template("cube")
    with pytest.raises(ValueError, match="cage template file not found"):
        resolve_template(str(tmp_path / "missing.obj"))
    open_mesh = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    open_mesh.export(tmp_path / "open.obj")
    with pytest.raises(ValueError, match="not a closed 2-manifold"):
        load_template(tmp_path / "open.obj")
    with pytest.raises(ValueError, match="margin must be >= 0"):
        fit_template(icosphere(42), _blob(10), -0.1)
    with pytest.raises(ValueError, match="single point"):
        fit_template(icosphere(42), torch.ones(5, 3), 0.1)


# --------------------------------------------------------------------------------------------------
# network
# --------------------------------------------------------------------------------------------------


def test_zero_initialised_decoders_give_the_identity(device):
    c0 = fit_template(icosphere(42), _blob(2000), 0.1).verts.to(device)
    torch.manual_seed(0)
    net = CageNetwork(c0, bottleneck=64).to(device)
    src, tgt = _blob(500, 1).to(device), (_blob(700, 2) * 1.7).to(device)
    cage_src, cage_dst = net(src, tgt)
    assert cage_src.dtype == torch.float64
    assert torch.equal(cage_src, c0) and torch.equal(cage_dst, cage_src)
    # Hence the deformation is exactly the identity.
    phi, _ = mean_value_coordinates(src, cage_src, icosphere(42).faces.to(device))
    torch.testing.assert_close(phi @ cage_dst, src, rtol=0, atol=1e-12)


def test_gradients_flow_to_both_decoders(device):
    faces = icosphere(42).faces.to(device)
    c0 = fit_template(icosphere(42), _blob(2000), 0.1).verts.to(device)
    torch.manual_seed(0)
    net = CageNetwork(c0, bottleneck=64).to(device)
    src, tgt = (
        _blob(400, 1).to(device),
        (_blob(400, 2) * torch.tensor([1.3, 0.7, 1.0], device=device, dtype=torch.float64)),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)

    def loss_step():
        cage_src, cage_dst = net(src, tgt)
        phi, _ = mean_value_coordinates(src, cage_src, faces)
        opt.zero_grad()
        (L.alignment_loss(phi @ cage_dst, tgt) + L.mvc_positivity_loss(phi)).backward()

    loss_step()
    for dec in (net.source_decoder, net.deform_decoder):
        last = dec.mlp[-1]
        assert last.weight.grad is not None and float(last.weight.grad.abs().sum()) > 0
        assert float(last.bias.grad.abs().sum()) > 0
    opt.step()
    loss_step()
    for module in (net.encoder, net.source_decoder, net.merger, net.deform_decoder):
        for name, p in module.named_parameters():
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, name


# --------------------------------------------------------------------------------------------------
# losses
# --------------------------------------------------------------------------------------------------


def _random_rotation(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    return q if torch.det(q) > 0 else -q


def test_shape_losses_vanish_under_similarity_and_see_bending():
    pts = _chair_points(3000)
    patches = L.source_patches(pts, 16)
    assert patches.idx.shape == (3000, 16) and bool((patches.idx[:, 0] == torch.arange(3000)).all())
    shift = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    assert float(L.normal_loss(patches, 1.7 * pts + shift)) < 1e-10
    # p2f compares distances to the local planes: blind to rotations too (not to scaling).
    moved = pts @ _random_rotation(3).T + shift
    assert float(L.point_to_surface_loss(patches, moved)) < 1e-20
    # The normal term compares normal directions in world space (as NeuralCage's NormalLoss), so
    # a rotation is penalised; a sign flip of PCA normals is not.
    assert float(L.normal_loss(patches, moved)) > 1e-2
    # A bend rotates normals and curves flat patches.
    x, y, z = pts.unbind(1)
    bent = torch.stack([x, y + 0.8 * torch.sin(3.0 * x), z], 1)
    assert float(L.normal_loss(patches, bent)) > 1e-2
    assert (
        float(L.point_to_surface_loss(patches, bent))
        > 10 * float(L.point_to_surface_loss(patches, moved)) + 1e-9
    )


def test_normal_loss_is_differentiable_on_disc_patches():
    """Flat, isotropic patches (equal largest eigenvalues) must not give NaN gradients."""
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(2000, 2, generator=g, dtype=torch.float64)
    pts = torch.cat([xy, torch.zeros(2000, 1, dtype=torch.float64)], 1)
    patches = L.source_patches(pts, 16)
    deformed = pts.clone().requires_grad_(True)
    loss = L.normal_loss(patches, deformed * torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64))
    loss.backward()
    assert torch.isfinite(deformed.grad).all()


def test_mvc_positivity_symmetry_and_ramp():
    cage = fit_template(icosphere(42), _blob(2000), 0.1)
    phi, _ = mean_value_coordinates(_blob(500, 3) * 0.5, cage.verts, cage.faces)
    assert float(L.mvc_positivity_loss(phi)) == 0.0  # convex cage, interior points
    neg = phi.clone()
    neg[0, 0] = -0.5
    assert float(L.mvc_positivity_loss(neg)) == pytest.approx(0.25 / neg.numel())
    sym = _blob(1000, 4)
    sym = torch.cat([sym, sym * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)])
    assert float(L.symmetry_loss(sym, "x")) == 0.0
    assert float(L.symmetry_loss(sym + torch.tensor([0.2, 0, 0], dtype=torch.float64), "x")) > 0.01
    with pytest.raises(ValueError, match="symmetry axis must be one of"):
        L.symmetry_loss(sym, "w")
    assert L.ramp_weight(0.1, 0.0) == pytest.approx(0.01) and L.ramp_weight(0.1, 1.0) == pytest.approx(0.1)


def test_enclosure_loss_pushes_the_cage_out_of_the_samples():
    pts = _blob(2000, 5)
    center = torch.zeros(3, dtype=torch.float64)
    loose = fit_template(icosphere(42), pts, 0.2)
    assert float(L.enclosure_loss(pts, loose.verts, loose.faces, center, 0.05)) == 0.0
    tight = (loose.verts * 0.7).requires_grad_(True)  # samples now poke out
    loss = L.enclosure_loss(pts, tight, loose.faces, center, 0.05)
    assert float(loss) > 0
    loss.backward()
    # Descending the gradient grows the cage (outward radial component of -grad).
    outward = -(tight.grad * tight.detach()).sum(-1)
    assert float(outward.sum()) > 0 and bool((outward >= -1e-15).all())


# --------------------------------------------------------------------------------------------------
# learning
# --------------------------------------------------------------------------------------------------

_FAST = dict(
    num_steps=12, refine_steps=6, batch_size=256, encoder_points=256, eval_samples=500, bottleneck=64
)


def test_learning_is_deterministic_with_the_seed():
    src, tgt = _blob(1000, 0), _blob(1000, 1, aspect=(1.2, 0.5, 0.5))
    cfg = CageLearnConfig(**_FAST)
    a = learn_cages(src, tgt, cfg, progress=False)
    b = learn_cages(src, tgt, cfg, progress=False)
    assert torch.equal(a.cage_src.verts, b.cage_src.verts) and torch.equal(a.cage_dst.verts, b.cage_dst.verts)
    assert a.losses == b.losses
    c = learn_cages(src, tgt, CageLearnConfig(**_FAST), progress=False, seed=1)
    assert not torch.equal(a.cage_dst.verts, c.cage_dst.verts)
    # The global RNG is left alone.
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    learn_cages(src, tgt, cfg, progress=False)
    assert torch.equal(torch.rand(3), expected)


def test_learning_result_fields_and_progress_bar(capsys):
    src = _blob(1000, 0) * 4.0 + 10.0
    tgt = _blob(1000, 1, aspect=(1.3, 0.5, 0.4))
    r = learn_cages(src, tgt, CageLearnConfig(**_FAST), progress=True)
    assert len(r.losses) == _FAST["num_steps"] + _FAST["refine_steps"]
    assert {"chamfer", "total"} <= set(r.losses[-1]) and r.losses[-1]["stage"] == 2.0
    assert r.cage_src.verts.shape == (42, 3) and torch.equal(r.cage_src.faces, r.cage_dst.faces)
    # The source cage sits in the source's world frame around the source samples.
    _, wsum = mean_value_coordinates_chunked(src, r.cage_src.verts, r.cage_src.faces)
    assert float((wsum > 0).double().mean()) > 0.99
    assert r.chamfer_after < r.chamfer_before
    assert set(r.timings) >= {"setup", "learn", "eval", "total"}
    assert r.config["num_steps"] == _FAST["num_steps"]
    assert "cage" in capsys.readouterr().out


def test_refinement_stage_lowers_the_chamfer_and_keeps_the_source_cage():
    """The second stage moves only C_s→t, and its result fits the target better than the network's."""
    src, tgt = _chair_points(3000, seed=0), _blob(3000, 1, aspect=(1.0, 1.3, 0.5))
    base = dict(_FAST, num_steps=60, batch_size=512)
    plain = learn_cages(src, tgt, CageLearnConfig(**{**base, "refine_steps": 0}), progress=False)
    refined = learn_cages(src, tgt, CageLearnConfig(**{**base, "refine_steps": 120}), progress=False)
    assert torch.equal(plain.cage_src.verts, refined.cage_src.verts)
    assert len(plain.losses) == 60 and len(refined.losses) == 180

    def cd(r) -> float:
        phi, _ = mean_value_coordinates_chunked(src, r.cage_src.verts, r.cage_src.faces)
        moved = normalise_points(phi @ r.cage_dst.verts, "maxabs")[0]
        return float(chamfer_distance(moved, normalise_points(tgt, "maxabs")[0]))

    assert cd(refined) < 0.9 * cd(plain), (cd(plain), cd(refined))


def test_coarse_to_fine_refinement_splits_both_cages_and_keeps_the_source_surface():
    """refine_subdivisions=1: the refinement runs on the network's cages split 1-to-4 (42 → 162
    vertices); the source cage keeps its surface, and the finer deformed cage fits better."""
    src, tgt = _chair_points(3000, seed=0), _blob(3000, 1, aspect=(1.0, 1.3, 0.5))
    base = dict(_FAST, num_steps=60, batch_size=512, refine_steps=120)
    coarse = learn_cages(src, tgt, CageLearnConfig(**base), progress=False)
    fine = learn_cages(src, tgt, CageLearnConfig(**{**base, "refine_subdivisions": 1}), progress=False)
    matrix, faces = subdivision(coarse.cage_src.faces, coarse.cage_src.num_verts)
    assert fine.cage_src.verts.shape == (162, 3) and torch.equal(fine.cage_src.faces, faces)
    assert torch.equal(fine.cage_src.faces, fine.cage_dst.faces)
    torch.testing.assert_close(fine.cage_src.verts, matrix @ coarse.cage_src.verts, rtol=0, atol=1e-12)
    assert fine.chamfer_after < coarse.chamfer_after, (coarse.chamfer_after, fine.chamfer_after)


def test_source_normals_feed_the_normal_term():
    src, tgt = _blob(1000, 0), _blob(1000, 1, aspect=(1.2, 0.5, 0.5))
    radial = src / src.norm(dim=1, keepdim=True)  # normals of the ellipsoid-ish blob (not exact)
    cfg = CageLearnConfig(**_FAST)
    with_n = learn_cages(src, tgt, cfg, source_normals=radial, progress=False)
    without = learn_cages(src, tgt, cfg, progress=False)
    assert with_n.losses[0]["normal"] != without.losses[0]["normal"]
    with pytest.raises(ValueError, match="source normals must have the shape of the source points"):
        learn_cages(src, tgt, cfg, source_normals=radial[:10], progress=False)


def test_keep_target_scale():
    src = _blob(1000, 0)
    tgt = 3.0 * _blob(1000, 1) + 5.0
    cfg = CageLearnConfig(**_FAST)
    own = learn_cages(src, tgt, cfg, progress=False)
    big = learn_cages(src, tgt, CageLearnConfig(**_FAST), progress=False, keep_target_scale=True)
    size = lambda c: float((c.verts.amax(0) - c.verts.amin(0)).norm())  # noqa: E731
    assert size(own.cage_dst) == pytest.approx(size(own.cage_src), rel=0.2)
    ratio = float(own.target_scale / own.source_scale)
    assert ratio == pytest.approx(3.0, rel=0.1)
    assert size(big.cage_dst) == pytest.approx(ratio * size(own.cage_dst), rel=1e-9)
    torch.testing.assert_close(big.cage_src.verts, own.cage_src.verts)
    # Both stay centred where the source was.
    centre = lambda c: 0.5 * (c.verts.amax(0) + c.verts.amin(0))  # noqa: E731
    assert float(centre(big.cage_dst).norm()) < 0.3


def test_learning_rejects_bad_inputs():
    good = _blob(100)
    with pytest.raises(ValueError, match=r"source points must have shape \[P, 3\]"):
        learn_cages(good[:, :2], good)
    with pytest.raises(ValueError, match="target points contain non-finite"):
        learn_cages(good, torch.full((100, 3), float("nan")))
    with pytest.raises(ValueError, match="source points needs at least 4 points"):
        learn_cages(good[:2], good)
    with pytest.raises(ValueError, match="degenerate point set"):
        learn_cages(torch.ones(100, 3), good)


def _smooth_cage_map(v: torch.Tensor) -> torch.Tensor:
    """A smooth non-affine map of cage vertices: taper, bend and a bulge."""
    x, y, z = v.unbind(1)
    return torch.stack(
        [
            x * (1.0 + 0.25 * y) + 0.1 * torch.sin(1.5 * z),
            y + 0.15 * x * x - 0.1 * z,
            z * (1.0 - 0.2 * y) + 0.05 * x * y,
        ],
        1,
    )


def test_self_consistency_recovers_a_known_cage_deformation():
    """Target = source moved by a known cage pair: the learned deformation must reproduce it.

    Checks Chamfer and, stronger, the point-to-point error against the true correspondences
    (the Chamfer loss never sees them).
    """
    src = _chair_points(4000, seed=0)
    src_n, c_s, s_s = normalise_points(src, "maxabs")
    c0 = fit_template(icosphere(42), src_n, CageLearnConfig().margin)
    phi, _ = mean_value_coordinates_chunked(src_n, c0.verts, c0.faces)
    tgt_n = phi @ _smooth_cage_map(c0.verts)  # true correspondences, normalised source frame
    tgt = tgt_n * s_s + c_s
    truth_disp = float((tgt_n - src_n).norm(dim=1).mean())

    cfg = CageLearnConfig(num_steps=250, batch_size=512, encoder_points=1024, eval_samples=2000)
    r = learn_cages(src, tgt, cfg, progress=False, seed=0)
    # Where the learned deformation sends the source, in the target's normalised frame.
    phi_l, _ = mean_value_coordinates_chunked(src, r.cage_src.verts, r.cage_src.faces)
    moved_n = (phi_l @ r.cage_dst.verts - r.source_center) / r.source_scale
    truth_in_t = normalise_points(tgt_n, "maxabs")[0]
    corr_err = float((moved_n - truth_in_t).norm(dim=1).mean())
    cd_after = float(chamfer_distance(moved_n, truth_in_t))
    cd_before = float(chamfer_distance(src_n, truth_in_t))
    print(
        f"self-consistency: mean displacement {truth_disp:.4f}, correspondence error {corr_err:.4f}, "
        f"CD {cd_before:.2e} -> {cd_after:.2e}"
    )
    # Measured (CPU, torch 2.14): displacement 0.136, correspondence error 0.023, CD 9.0e-3 -> 7.9e-4.
    assert cd_after < 0.2 * cd_before
    assert corr_err < 0.3 * truth_disp


# --------------------------------------------------------------------------------------------------
# dev pairs (pairs.json protocol)
# --------------------------------------------------------------------------------------------------

DEV_SUBSET = (2, 6, 9)
"""Representative pairs in the tests: a chair (y-up, no yaw), the airplane (z-up target, yaw 90) and
the real 3DGS donut (z-up source, yaw 180). All ten run in benchmarks/bench_pairs.py."""


def _pairs(shared: Path) -> list[dict]:
    return json.loads((shared / "pairs.json").read_text())["pairs"]


@pytest.mark.slow
@pytest.mark.parametrize("index", DEV_SUBSET)
def test_dev_pair_beats_the_identity_baseline(shared_data, index):
    from cagegs_ns.eval.pairs import learn_protocol_pair

    pair = _pairs(shared_data)[index]
    # pairs.json protocol: its own samples (seed 0 / 1), frames, diagonal normalisation.
    row, r = learn_protocol_pair(pair, shared_data, CageLearnConfig(), torch.device("cpu"))
    before, after = row["cd_before"], row["cd_after"]
    print(
        f"pair {index} ({pair['category']}): baseline {pair['cd_identity_baseline']:.5f} ours before {before:.5f} "
        f"after {after:.5f} ({after / pair['cd_identity_baseline']:.2f}x) in {r.timings['total']:.1f}s"
    )
    assert round(before, 5) == pair["cd_identity_baseline"]
    assert after <= 0.6 * pair["cd_identity_baseline"]
    assert math.isfinite(r.chamfer_after) and r.chamfer_after < r.chamfer_before


FOLDING_PAIR = 3
"""Table10 -> Table4: learned without the fold barrier and projection, the cage comes within det J
0.003 of folding at the table's surface Gaussians and folds at about 200 of 20k random points
inside the source cage (det J down to -0.5)."""


@pytest.mark.slow
def test_dev_pair_that_used_to_fold_learns_a_fold_free_cage(shared_data):
    from cagegs_ns.eval.pairs import learn_protocol_pair

    cfg = CageLearnConfig()
    row, learned = learn_protocol_pair(
        _pairs(shared_data)[FOLDING_PAIR], shared_data, cfg, torch.device("cpu")
    )
    print({k: v for k, v in row.items() if "fold" in k or "det" in k}, learned.unfold)
    assert row["folds"] == 0 and row["min_det_j"] > cfg.min_det / 2  # every Gaussian clear of a fold
    assert learned.unfold["folded_after"] == 0
    # between the check points a few random points inside the cage may still fold: far fewer
    assert row["folds_interior"] < 100
    assert row["cd_after"] <= 0.6 * row["cd_identity_baseline"]


def test_batches_drawn_up_front_follow_the_per_step_order():
    """`_draw_batches` gives exactly the subsets that per-step draws would (same generator order)."""
    from cagegs_ns.cage.learn import _draw_batches, _subset

    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a, b = _draw_batches(7, 500, 300, 64, g1, torch.device("cpu"))
    for step in range(7):
        assert torch.equal(a[step], _subset(500, 64, g2, torch.device("cpu")))
        assert torch.equal(b[step], _subset(300, 64, g2, torch.device("cpu")))
    assert torch.equal(torch.rand(3, generator=g1), torch.rand(3, generator=g2))
    small, _ = _draw_batches(2, 10, 300, 64, g1, torch.device("cpu"))  # fewer points than a batch
    assert torch.equal(small[0], torch.arange(10))


def _patch_covariances(n: int, seed: int, spread) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rot = torch.linalg.qr(torch.randn(n, 3, 3, generator=g, dtype=torch.float64))[0]
    pts = torch.randn(n, 16, 3, generator=g, dtype=torch.float64) * torch.tensor(spread, dtype=torch.float64)
    pts = pts @ rot
    c = pts - pts.mean(1, keepdim=True)
    return c.transpose(1, 2) @ c / 16


@pytest.mark.parametrize("spread", [(1.0, 1.0, 1.0), (1.0, 0.7, 1e-4), (1.0, 0.5, 1e-8), (1.0, 1.0, 1e-3)])
def test_closed_form_smallest_eigenvector_matches_eigh(spread):
    cov = _patch_covariances(3000, seed=1, spread=spread)
    vals, vecs = torch.linalg.eigh(cov)
    got = L.smallest_eigenvector_closed_form(cov)
    assert torch.allclose(got.norm(dim=-1), torch.ones(3000, dtype=torch.float64), atol=1e-14)
    residual = (cov @ got[..., None])[..., 0] - vals[:, :1] * got
    assert (residual.norm(dim=-1) / vals[:, 2]).max() < 1e-12
    # Where the smallest eigenvalue is isolated the vector is eigh's, up to sign.
    isolated = (vals[:, 1] - vals[:, 0]) > 1e-3 * vals[:, 2]
    assert isolated.float().mean() > 0.9
    cos = (got * vecs[:, :, 0]).sum(-1).abs()[isolated]
    assert (1.0 - cos).max() < 1e-12


def test_closed_form_eigenvector_degenerate_cases():
    eye = torch.eye(3, dtype=torch.float64)
    line = torch.diag(torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64))  # double zero eigenvalue
    got = L.smallest_eigenvector_closed_form(torch.stack([eye, torch.zeros(3, 3, dtype=torch.float64), line]))
    assert torch.isfinite(got).all() and torch.allclose(got.norm(dim=-1), torch.ones(3, dtype=torch.float64))
    assert abs(float(got[2, 2])) < 1e-12  # orthogonal to the line's direction


def test_adjugate_step_is_the_solve_direction():
    cov = _patch_covariances(500, seed=2, spread=(1.0, 0.6, 0.01))
    n = torch.nn.functional.normalize(torch.randn(500, 3, dtype=torch.float64), dim=-1)
    a = (L.adjugate_sym3(cov) @ n[..., None])[..., 0]
    b = torch.linalg.solve(cov, n[..., None])[..., 0]
    a, b = torch.nn.functional.normalize(a, dim=-1), torch.nn.functional.normalize(b, dim=-1)
    assert (a - b).abs().max() < 1e-12


def test_sync_free_losses_agree_with_the_solver_path(monkeypatch):
    """The CUDA formulation of the shape losses (closed-form eigenvectors, adjugate inverse
    iteration), run on the CPU, gives the same losses and gradients as the eigh/solve path."""
    pts = _chair_points(600, seed=3)
    patches = L.source_patches(pts, 16)
    deformed = (
        pts * torch.tensor([1.2, 0.9, 1.0], dtype=torch.float64) + 0.05 * torch.sin(3 * pts)
    ).requires_grad_()
    ref = [L.normal_loss(patches, deformed), L.point_to_surface_loss(patches, deformed)]
    ref_grad = torch.autograd.grad(sum(ref), deformed)[0]
    monkeypatch.setattr(L, "_sync_free", lambda t: True)
    patches_sf = L.source_patches(pts, 16)
    assert (patches_sf.normals * patches.normals).sum(-1).abs().min() > 1 - 1e-9
    got = [L.normal_loss(patches_sf, deformed), L.point_to_surface_loss(patches_sf, deformed)]
    grad = torch.autograd.grad(sum(got), deformed)[0]
    for a, b in zip(got, ref, strict=True):
        assert abs(float(a.detach()) - float(b.detach())) <= 1e-9 * abs(float(b.detach())) + 1e-15
    assert (grad - ref_grad).abs().max() <= 1e-7 * ref_grad.abs().max()


SYNCING_OPS = ("lift_fresh", "_local_scalar_dense", "nonzero", "eigh", "solve", "check_errors", "svd", "inv")
"""Aten ops that copy host data to the device or read values back (or wait on a solver's flags)."""


def test_training_steps_are_cuda_graph_safe(monkeypatch):
    """A captured training step may not create tensors from host data (capture refuses the
    copy) nor read values back (a sync). Every aten op of the network steps (frozen and not) and
    of the refinement steps is recorded on the CPU, with the CUDA formulation of the losses and
    of the neighbour search; the optimiser's own CPU path is exempt (on CUDA it runs capturable)."""
    import inspect
    import traceback

    from torch.utils._python_dispatch import TorchDispatchMode

    import cagegs_ns.cage.steps as steps_mod
    import cagegs_ns.ops.chamfer as chamfer_mod

    class Recorder(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.ops: list[str] = []
            self.bad: list[str] = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = str(func)
            self.ops.append(name)
            if any(k in name for k in SYNCING_OPS):
                stack = traceback.extract_stack()
                if not any(_in_optimizer(f) for f in stack):
                    here = [
                        f"{f.filename.split('/')[-1]}:{f.lineno}" for f in stack if "cagegs_ns" in f.filename
                    ]
                    self.bad.append(f"{name} at {' <- '.join(here[-3:])}")
            return func(*args, **(kwargs or {}))

    # the optimiser's CPU path: torch.optim's, or the steps module's own copy of it for CPU parameters
    cpu_adam_lines, cpu_adam_start = inspect.getsourcelines(steps_mod.CpuAdam.step)
    cpu_adam = range(cpu_adam_start, cpu_adam_start + len(cpu_adam_lines))

    def _in_optimizer(frame) -> bool:
        if "torch/optim" in frame.filename:
            return True
        return frame.filename == steps_mod.__file__ and frame.lineno in cpu_adam

    rec = Recorder()
    calls = {"network": 0, "refine": 0}
    original = steps_mod.Stepper.__call__

    def recorded(self, values):
        calls[self.name] += 1
        with rec:
            return original(self, values)

    monkeypatch.setattr(steps_mod.Stepper, "__call__", recorded)
    monkeypatch.setattr(L, "_sync_free", lambda t: True)
    monkeypatch.setattr(chamfer_mod, "KD_TREE_MIN_PAIRS", float("inf"))  # the k-d tree is CPU only
    cfg = CageLearnConfig(
        num_steps=4, refine_steps=2, warmup_fraction=0.5, batch_size=256, encoder_points=256
    )
    learn_cages(_chair_points(800), _blob(800), cfg, progress=False)
    assert calls == {"network": 4, "refine": 2} and len(rec.ops) > 3000
    assert rec.bad == [], rec.bad[:10]


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_graph_learning_matches_eager_steps():
    src, tgt = _chair_points(4000).cuda(), _blob(4000).cuda()
    cfg = dict(num_steps=60, refine_steps=40)
    eager = learn_cages(src, tgt, CageLearnConfig(cuda_graph=False, **cfg), progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a failed capture fails the test
        graphed = learn_cages(src, tgt, CageLearnConfig(cuda_graph=True, **cfg), progress=False)
    assert graphed.cuda_graph and not eager.cuda_graph
    assert len(graphed.losses) == len(eager.losses) == 100
    # The same steps, but not bitwise: the captured Adam keeps its bias corrections on the device
    # in float32, cuBLAS may pick other kernels under capture, and scatter-add gradients are not
    # deterministic. Adam amplifies such round-off over a run (seen on an H200: cage vertices
    # 1.4 % apart after 100 steps, same Chamfer to 0.3 %), so early steps are compared closely and
    # the outcome loosely. Step 3 is the first replayed graph, step 12 the first unfrozen step.
    for step in range(16):
        a, b = graphed.losses[step]["total"], eager.losses[step]["total"]
        assert abs(a - b) <= 1e-4 * abs(b), (step, a, b)
    for a, b in ((graphed.cage_src, eager.cage_src), (graphed.cage_dst, eager.cage_dst)):
        assert (a.verts - b.verts).abs().max() < 0.05 * b.verts.abs().max()
    assert abs(graphed.chamfer_after - eager.chamfer_after) < 0.05 * eager.chamfer_after + 1e-6
    assert graphed.losses[-1]["total"] < 0.5 * graphed.losses[0]["total"]


def test_rate_schedule_reaches_every_step(device):
    """Full batches (every point, every step) and the rate dropped to 0 at 70 % of each stage: the
    losses stop changing exactly there. On CUDA the steps are replayed graphs, so this also shows
    that the schedule reaches them (their rates are device tensors)."""
    src, tgt = _chair_points(600).to(device), _blob(600).to(device)
    cfg = CageLearnConfig(
        num_steps=30,
        refine_steps=20,
        lr_decay_at=(0.7,),
        lr_decay=0.0,
        encoder_points=600,
        ramp_shape_losses=False,
    )
    full = learn_cages(src, tgt, cfg, progress=False)
    totals = [rec["total"] for rec in full.losses]
    assert full.cuda_graph == (device.type == "cuda")
    assert len(set(totals[10:21])) > 1 and len(set(totals[21:30])) == 1  # network stage: 21 = 0.7 * 30
    assert len(set(totals[30:44])) > 1 and len(set(totals[44:50])) == 1  # refinement: 14 = 0.7 * 20


def test_learning_with_the_fused_kernels_gives_the_same_cages(monkeypatch):
    """The fused kernels (on CUDA by default) learn the same cages as PyTorch's formulas: here both
    run on the CPU on the sync-free formulas a CUDA-graphed step takes, the kernels switched on as
    learn_cages does on a GPU."""
    from cagegs_ns.cage import learn as learn_mod
    from cagegs_ns.ops import native

    if not native.available("cpu", warn=False):
        pytest.skip("no C++ compiler to build the CPU kernel")
    monkeypatch.setattr(L, "_sync_free", lambda t: True)
    g = torch.Generator().manual_seed(0)
    scale_s = torch.tensor([1.0, 0.5, 0.4], dtype=torch.float64)
    scale_t = torch.tensor([0.5, 1.0, 0.4], dtype=torch.float64)
    src = torch.rand(3000, 3, generator=g, dtype=torch.float64) * scale_s
    tgt = torch.rand(3000, 3, generator=g, dtype=torch.float64) * scale_t
    cfg = CageLearnConfig(num_steps=40, refine_steps=10, batch_size=256, encoder_points=512)
    ref = learn_cages(src, tgt, cfg, progress=False)
    calls = {"phi": 0, "patch_terms": 0}
    for name in calls:
        real = getattr(native, name)

        def counting(*args, _real=real, _name=name):
            calls[_name] += 1
            return _real(*args)

        monkeypatch.setattr(native, name, counting)
    monkeypatch.setattr(learn_mod, "_use_fused_kernel", lambda cfg, device: True)
    got = learn_cages(src, tgt, cfg, progress=False)
    assert got.fused_kernels and not ref.fused_kernels
    assert calls["phi"] > 30  # every unfrozen step, the pool's and the evaluation's coordinates
    assert calls["patch_terms"] == 50  # every step of both stages
    assert torch.allclose(got.cage_src.verts, ref.cage_src.verts, rtol=0, atol=1e-9)
    assert torch.allclose(got.cage_dst.verts, ref.cage_dst.verts, rtol=0, atol=1e-9)
    assert abs(got.chamfer_after - ref.chamfer_after) < 1e-9
    for a, b in zip(got.losses, ref.losses, strict=True):
        assert a.keys() == b.keys() and all(abs(a[k] - b[k]) <= 1e-9 * (1 + abs(b[k])) for k in a)


def _step_sets(num_sets: int, size: int, seed: int = 4) -> torch.Tensor:
    """[S, P, 3] batches of one pool, as a stage draws them (with duplicate points, which tie)."""
    pool = _chair_points(3 * size, seed=seed)
    pool[1::97] = pool[::97][: pool[1::97].shape[0]]  # exact duplicates: tied distances
    g = torch.Generator().manual_seed(seed)
    return torch.stack([pool[torch.randperm(pool.shape[0], generator=g)[:size]] for _ in range(num_sets)])


def _assert_same_patches(batched: L.LocalPatches, sets: torch.Tensor, k: int) -> None:
    assert batched.idx.shape == (*sets.shape[:2], min(k, sets.shape[1]))
    for s in range(sets.shape[0]):
        ref = L.source_patches(sets[s], k)
        assert torch.equal(batched.idx[s], ref.idx), s
        assert (batched.normals[s] - ref.normals).abs().max() <= 1e-12
        assert (batched.offsets[s] - ref.offsets).abs().max() <= 1e-14


@pytest.mark.parametrize("search", ["kd_tree", "exhaustive"])
@pytest.mark.parametrize("sync_free", [False, True])
def test_batched_source_patches_equal_the_per_step_ones(monkeypatch, search, sync_free):
    """Every set's patches (neighbours, normals, offsets) are those of a per-set
    `source_patches`, through the CPU's k-d tree and its exhaustive search, with the solver's and
    the closed-form eigenvectors, also when the sets are split over several chunks."""
    import cagegs_ns.ops.chamfer as chamfer_mod

    if search == "exhaustive":
        monkeypatch.setattr(chamfer_mod, "KD_TREE_MIN_PAIRS", float("inf"))
    if sync_free:
        monkeypatch.setattr(L, "_sync_free", lambda t: True)
    sets = _step_sets(5, 300)
    whole = L.batched_source_patches(sets, 16)
    _assert_same_patches(whole, sets, 16)
    chunked = L.batched_source_patches(sets, 16, chunk_elements=2 * 300 * 300)  # chunks of 2 sets
    for a, b in zip(
        (chunked.idx, chunked.normals, chunked.offsets),
        (whole.idx, whole.normals, whole.offsets),
        strict=True,
    ):
        assert torch.equal(a, b)
    small = L.batched_source_patches(sets[:, :10], 16)  # fewer points than k: k = P
    _assert_same_patches(small, sets[:, :10], 16)
    empty = L.batched_source_patches(sets[:0], 16)
    assert empty.idx.shape == (0, 300, 16) and empty.normals.shape == (0, 300, 3)
    with pytest.raises(ValueError, match=r"\[S, P, 3\]"):
        L.batched_source_patches(sets[0], 16)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("sync_free", [False, True])
def test_batched_source_patches_equal_the_per_step_ones_on_cuda(sync_free):
    """On CUDA the sets' distance matrices are ranked together (one batched product and top-k per
    chunk) instead of one by one: the same neighbours as the per-set search."""
    sets = _step_sets(20, 1024).cuda()
    with L.sync_free_3x3(sync_free):
        _assert_same_patches(L.batched_source_patches(sets, 16, chunk_elements=7 * 1024 * 1024), sets, 16)


def test_shared_deformed_patches_give_the_standalone_losses(monkeypatch):
    """The normal and point-to-surface losses on one shared `deformed_patches` equal the losses
    that compute it themselves: the same values bit for bit, the same gradients up to the order
    in which the two losses' contributions are summed."""
    pts = _chair_points(800, seed=6)
    patches = L.source_patches(pts, 16)
    for sync_free in (False, True):
        monkeypatch.setattr(L, "_sync_free", lambda t, on=sync_free: on)
        deformed = (
            pts * torch.tensor([1.1, 0.8, 1.2], dtype=torch.float64) + 0.1 * torch.cos(2 * pts)
        ).requires_grad_()
        alone = [L.normal_loss(patches, deformed), L.point_to_surface_loss(patches, deformed, 3.0)]
        grad_alone = torch.autograd.grad(alone[0] + 2 * alone[1], deformed)[0]
        geometry = L.deformed_patches(patches, deformed)
        shared = [
            L.normal_loss(patches, deformed, geometry),
            L.point_to_surface_loss(patches, deformed, 3.0, geometry=geometry),
        ]
        grad_shared = torch.autograd.grad(shared[0] + 2 * shared[1], deformed)[0]
        assert geometry.normals.requires_grad is False and geometry.cov.requires_grad
        for a, b in zip(shared, alone, strict=True):
            assert torch.equal(a, b)
        assert (grad_shared - grad_alone).abs().max() <= 1e-13 * grad_alone.abs().max()


@pytest.mark.parametrize("variant", ["default", "source_normals", "sync_free"])
def test_learning_with_precomputed_patches_matches_the_per_step_search(monkeypatch, variant):
    """A stage's source patches searched before its first step give the cages (and losses) that a
    search at every step gives, with the user's source normals and with the CUDA-graph
    formulation (closed-form eigenvectors, exhaustive neighbour search) too."""
    import cagegs_ns.cage.learn as learn_mod
    import cagegs_ns.ops.chamfer as chamfer_mod

    src, tgt = _blob(1500, 0), _blob(1500, 1, aspect=(1.2, 0.5, 0.5))
    normals = src / src.norm(dim=1, keepdim=True) if variant == "source_normals" else None
    if variant == "sync_free":
        monkeypatch.setattr(L, "_sync_free", lambda t: True)
        monkeypatch.setattr(chamfer_mod, "KD_TREE_MIN_PAIRS", float("inf"))
    cfg = CageLearnConfig(
        num_steps=12, refine_steps=6, warmup_fraction=0.25, batch_size=400, encoder_points=256
    )
    got = learn_cages(src, tgt, cfg, source_normals=normals, progress=False)
    assert got.timings["setup.patches"] >= 0 and got.timings["refine.patches"] >= 0

    original = learn_mod._loss_terms
    seen: list[bool] = []

    def per_step_search(*args):
        seen.append(args[-1] is not None)
        return original(*args[:-1], None)  # no precomputed patches: searched here

    monkeypatch.setattr(learn_mod, "_loss_terms", per_step_search)
    ref = learn_cages(src, tgt, cfg, source_normals=normals, progress=False)
    assert len(seen) == 18 and all(seen)
    for a, b in ((got.cage_src, ref.cage_src), (got.cage_dst, ref.cage_dst)):
        assert (a.verts - b.verts).abs().max() <= 1e-12
    for a, b in zip(got.losses, ref.losses, strict=True):
        for key in b:
            assert abs(a[key] - b[key]) <= 1e-12 * abs(b[key]) + 1e-15, key


def test_no_patches_without_shape_losses():
    """With the normal and point-to-surface weights at 0 no patches are searched or fed in."""
    from cagegs_ns.cage.learn import _stage_patches

    cfg = CageLearnConfig(normal_weight=0.0, p2f_weight=0.0, num_steps=4, refine_steps=2, batch_size=128)
    assert _stage_patches(cfg, _blob(100), torch.zeros(3, 50, dtype=torch.long), False) is None
    res = learn_cages(_blob(600), _blob(600, 1), cfg, progress=False)
    assert "normal" not in res.losses[0] and "p2f" not in res.losses[0]
