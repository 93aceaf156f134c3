"""Evaluation (issue 7): Chamfer protocol, Gaussian statistics, PSNR/SSIM/LPIPS gate, DINO, ns-cage-eval.

References are naive versions written here: a brute-force Chamfer, one-Gaussian-at-a-time statistics,
hand-computed cosines; PSNR/SSIM also against scikit-image when it is installed.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _reference import protocol_chamfer
from _tiny_vit import TinyViT

from cagegs_ns.eval import metrics as M
from cagegs_ns.eval.dino import (
    DinoFeatureExtractor,
    DinoUnavailable,
    dino_directional_similarity,
    directional_similarity,
    load_dino,
)

# ---------------------------------------------------------------------- Chamfer protocol


def _naive_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(protocol_chamfer(torch.from_numpy(np.asarray(a)), torch.from_numpy(np.asarray(b))))


def test_protocol_chamfer_matches_naive_reference():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(300, 3)) * [1.0, 2.0, 0.5] + 4.0
    b = rng.normal(size=(200, 3)) * 7.0
    got = M.protocol_chamfer(torch.from_numpy(a), torch.from_numpy(b))
    assert got == pytest.approx(_naive_chamfer(a, b), rel=1e-12)
    # scale and translation invariant, as the protocol's normalisation makes it
    assert M.protocol_chamfer(torch.from_numpy(a * 3 - 1), torch.from_numpy(b)) == pytest.approx(
        got, rel=1e-10
    )
    assert M.protocol_chamfer(torch.from_numpy(a), torch.from_numpy(a)) == 0.0


def test_protocol_frames():
    p = torch.tensor([[1.0, 2.0, 3.0]])
    assert M.to_protocol_frame(p, "z").tolist() == [[1.0, 3.0, -2.0]]  # (x, y, z) -> (x, z, -y)
    q = M.to_protocol_frame(torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), "y", 90.0)
    assert torch.allclose(
        q, torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64), atol=1e-15
    )
    for up in M.UP_AXES:
        r = M.up_rotation(up)
        axis = torch.zeros(3, dtype=torch.float64)
        axis["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
        assert torch.equal(r @ axis, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
        assert torch.allclose(r @ r.T, torch.eye(3, dtype=torch.float64)) and torch.linalg.det(r) == 1
    t = torch.eye(4, dtype=torch.float64)
    t[:3, 3] = torch.tensor([1.0, 0.0, 0.0])
    assert M.to_protocol_frame(p, transform=t.reshape(-1)).tolist() == [[2.0, 2.0, 3.0]]
    with pytest.raises(ValueError, match="up axis must be one of"):
        M.up_rotation("w")
    with pytest.raises(ValueError, match="4x4 matrix"):
        M.to_protocol_frame(p, transform=torch.zeros(9))


@pytest.mark.parametrize("index", [0, 6])  # a y-up chair pair; the airplane pair (target z-up, yaw 90)
def test_protocol_reproduces_pairs_json_baselines(shared_data, index):
    pair = json.loads((shared_data / "pairs.json").read_text())["pairs"][index]
    a, kind_a = M.load_protocol_points(shared_data / pair["source"], seed=M.SOURCE_SEED)
    b, kind_b = M.load_protocol_points(shared_data / pair["target"], seed=M.TARGET_SEED)
    assert kind_a == kind_b == "mesh" and a.shape == b.shape == (M.PROTOCOL_SAMPLES, 3)
    a = M.to_protocol_frame(a, pair["source_up"])
    b = M.to_protocol_frame(b, pair["target_up"], pair["target_yaw_deg"])
    assert round(M.protocol_chamfer(a, b), 5) == pair["cd_identity_baseline"]


def test_sample_gaussian_means_filters_and_samples():
    means = torch.arange(30.0).reshape(10, 3)
    means[3, 0] = float("nan")
    logits = torch.logit(torch.tensor([0.9, 0.2, 0.31, 0.99, 0.5, 0.29, 0.1, 0.8, 0.7, 0.6])).reshape(-1, 1)
    pts = M.sample_gaussian_means(means, logits, num=100)
    keep = [0, 2, 4, 7, 8, 9]  # sigmoid > 0.3 and finite
    assert torch.equal(pts, means[keep].double())
    sub = M.sample_gaussian_means(means, logits, num=4, seed=5)
    expect = means[keep].double()[np.random.default_rng(5).choice(6, size=4, replace=False)]
    assert torch.equal(sub, expect)
    with pytest.raises(ValueError, match="no Gaussian has sigmoid"):
        M.sample_gaussian_means(means, torch.full((10, 1), -5.0))
    with pytest.raises(ValueError, match="opacities have 3 entries"):
        M.sample_gaussian_means(means, torch.zeros(3))


def test_load_protocol_points_kinds(tmp_path):
    import trimesh

    pts = np.random.default_rng(0).normal(size=(50, 3))
    np.save(tmp_path / "p.npy", pts)
    np.savetxt(tmp_path / "p.xyz", pts)
    trimesh.PointCloud(pts).export(tmp_path / "cloud.ply")
    box = trimesh.creation.box()
    box.export(tmp_path / "box.obj")
    for name, kind in (("p.npy", "points"), ("p.xyz", "points"), ("cloud.ply", "points")):
        got, k = M.load_protocol_points(tmp_path / name, num=30, seed=2)
        assert k == kind and got.shape == (30, 3)
        assert np.isin(got.numpy().round(6), pts.round(6)).all()
    got, k = M.load_protocol_points(tmp_path / "box.obj", num=500)
    assert k == "mesh" and got.shape == (500, 3)
    assert torch.allclose(got.abs().amax(1), torch.full((500,), 0.5, dtype=torch.float64))  # on the surface
    with pytest.raises(FileNotFoundError):
        M.load_protocol_points(tmp_path / "missing.obj")
    with pytest.raises(ValueError, match="kind must be"):
        M.load_protocol_points(tmp_path / "box.obj", kind="cloud")


def test_load_protocol_points_gaussian_ply(tmp_path):
    from cagegs_ns.example import make_procedural_splats
    from cagegs_ns.io.ply import write_gaussian_ply

    splats = make_procedural_splats(n=300, sh_degree=1, seed=0)
    write_gaussian_ply(tmp_path / "g.ply", splats)
    got, kind = M.load_protocol_points(tmp_path / "g.ply", num=100, seed=0)
    assert kind == "gaussians"
    assert torch.allclose(got, M.sample_gaussian_means(splats.means, splats.opacities, 100, 0), atol=1e-6)


# ---------------------------------------------------------------------- Gaussian statistics

CUBE_V = torch.tensor(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
    dtype=torch.float64,
)
CUBE_F = torch.tensor(
    [
        [0, 3, 2],
        [0, 2, 1],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [2, 3, 7],
        [2, 7, 6],
        [1, 2, 6],
        [1, 6, 5],
        [0, 4, 7],
        [0, 7, 3],
    ]
)


def test_outside_cage_mask_cube():
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.9, -0.9, 0.5], [1.5, 0.0, 0.0], [0.0, 0.0, -3.0]])
    assert M.outside_cage_mask(pts, CUBE_V, CUBE_F, chunk_elements=24).tolist() == [False, False, True, True]


def test_gaussian_statistics_against_per_gaussian_reference():
    gen = torch.Generator().manual_seed(0)
    n = 40
    s0 = torch.randn(n, 3, generator=gen, dtype=torch.float64) - 3
    s1 = s0[:, [2, 0, 1]] + torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)  # permuted axes, as svd does
    jac = torch.randn(n, 3, 3, generator=gen, dtype=torch.float64) * 0.3 + torch.eye(3, dtype=torch.float64)
    jac[0] = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))  # a reflection: det < 0
    outside = torch.zeros(n, dtype=torch.bool)
    outside[:3] = True
    lam = 0.5
    st = M.gaussian_statistics(s1, s0, jac, lam, outside, torch.zeros(n, 1))
    ratios, vols, elong, dets, smax = [], [], [], [], []
    for i in range(n):  # naive reference, one Gaussian at a time
        a, b = sorted(s1[i].tolist(), reverse=True), sorted(s0[i].tolist(), reverse=True)
        ratios.append([math.exp(x - y) for x, y in zip(a, b, strict=True)])
        vols.append(math.exp(sum(a) - sum(b)))
        elong.append(math.exp(a[0] - a[2]))
        j = lam * jac[i] + (1 - lam) * torch.eye(3, dtype=torch.float64)
        dets.append(float(torch.linalg.det(j)))
        smax.append(float(torch.linalg.svdvals(j)[0]))
    assert st["num"] == n and st["num_opaque"] == n  # sigmoid(0) = 0.5 > 0.3
    assert st["scale_ratio_max"]["median"] == pytest.approx(float(np.median([r[0] for r in ratios])))
    assert st["scale_ratio_min"]["max"] == pytest.approx(max(r[2] for r in ratios))
    assert st["volume_ratio"]["mean"] == pytest.approx(float(np.mean(vols)))
    assert st["elongation"]["p95"] == pytest.approx(float(np.quantile(elong, 0.95)))
    assert st["det_j"]["min"] == pytest.approx(min(dets))
    assert st["stretch_max"]["max"] == pytest.approx(max(smax))
    assert st["det_nonpositive"] == sum(d <= 0 for d in dets) >= 1  # λ = 0.5 of a reflection is singular
    assert st["outside_count"] == 3 and st["outside_fraction"] == pytest.approx(3 / n)
    with pytest.raises(ValueError, match="source_scales must have shape"):
        M.gaussian_statistics(s1, s0[:5])
    with pytest.raises(ValueError, match="jacobian must have shape"):
        M.gaussian_statistics(s1, jacobian=jac[:, :2])


def test_run_state_statistics_hand_made_checkpoint():
    n = 6
    means = torch.tensor([[0.0, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [2.0, 0, 0], [0, 0, 0.2], [0, -3.0, 0]])
    state = {
        "_model.gauss_params.means": 2 * means,
        "_model.gauss_params.scales": torch.full((n, 3), -2.0) + math.log(2.0),
        "_model.gauss_params.quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        "_model.gauss_params.opacities": torch.zeros(n, 1),
        "_model.gauss_params.features_dc": torch.zeros(n, 3),
        "_model.gauss_params.features_rest": torch.zeros(n, 15, 3),
        "_model.cage_source_means": means,
        "_model.cage_source_scales": torch.full((n, 3), -2.0),
        "_model.cage_jacobian": 2 * torch.eye(3).expand(n, 3, 3).clone(),
        "_model.cage_lambda": torch.tensor(1.0),
        "_model.cage_source_verts": CUBE_V.float(),
        "_model.cage_faces": CUBE_F,
    }
    st = M.run_state_statistics(state)
    assert st["scale_ratio_max"]["min"] == pytest.approx(2.0) and st["volume_ratio"]["max"] == pytest.approx(
        8.0
    )
    assert st["det_j"]["median"] == pytest.approx(8.0) and st["det_nonpositive"] == 0
    assert st["outside_count"] == 2 and not st["outside_estimated"]
    sub = M.run_state_statistics(state, CUBE_V * 10, CUBE_F, max_outside_points=3)
    assert sub["outside_count"] == 0 and sub["outside_checked"] == 3 and sub["outside_estimated"]
    bare = {k: v for k, v in state.items() if "gauss_params" in k}
    st = M.run_state_statistics(bare, source_scales=torch.full((n, 3), -2.0))
    assert (
        "det_j" not in st
        and "outside_count" not in st
        and st["scale_ratio_mid"]["mean"] == pytest.approx(2.0)
    )


# ---------------------------------------------------------------------- image metrics


def test_psnr_known_values_and_mask():
    a = torch.rand(2, 16, 20, 3, generator=torch.Generator().manual_seed(0))
    assert torch.isinf(M.psnr(a, a)).all()
    b = (a + 0.1).clamp(max=10)  # no clamping within range 10
    assert torch.allclose(M.psnr(a, b), torch.full((2,), 20.0, dtype=torch.float64))
    c = a[0].clone()
    c[:4] += 0.5
    mask = torch.zeros(16, 20, dtype=torch.bool)
    mask[:8] = True
    assert float(M.psnr(c, a[0], mask=mask)) == pytest.approx(10 * math.log10(1 / 0.125))
    assert float(M.psnr(c, a[0], mask=~mask)) == math.inf
    with pytest.raises(ValueError, match="same shape"):
        M.psnr(a, a[:, :8])
    with pytest.raises(ValueError, match="mask selects no pixel"):
        M.psnr(c, a[0], mask=torch.zeros(16, 20, dtype=torch.bool))


def test_ssim_identity_and_scikit_image():
    gen = torch.Generator().manual_seed(1)
    a = torch.rand(24, 30, 3, generator=gen, dtype=torch.float64)
    b = (a + 0.2 * torch.rand(24, 30, 3, generator=gen, dtype=torch.float64)).clamp(0, 1)
    assert float(M.ssim(a, a)) == pytest.approx(1.0, abs=1e-12)
    got = float(M.ssim(a, b))
    assert 0 < got < 1
    batched = M.ssim(torch.stack([a, a]), torch.stack([b, a]))
    assert (
        batched.shape == (2,)
        and float(batched[0]) == pytest.approx(got)
        and float(batched[1]) == pytest.approx(1.0)
    )
    with pytest.raises(ValueError, match="smaller than the 11-pixel window"):
        M.ssim(a[:8], b[:8])
    skm = pytest.importorskip("skimage.metrics")
    ref = skm.structural_similarity(
        a.numpy(),
        b.numpy(),
        channel_axis=-1,
        data_range=1.0,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
    )
    assert got == pytest.approx(ref, abs=1e-10)


def test_lpips_gate_refuses_missing_and_stub_weights(tmp_path, monkeypatch):
    ok, why = M.lpips_status(tmp_path)
    assert not ok and "absent" in why and M.ALEXNET_FILE in why
    ck = tmp_path / "hub" / "checkpoints"
    ck.mkdir(parents=True)
    (ck / M.ALEXNET_FILE).write_bytes(b"not the real alexnet")
    ok, why = M.lpips_status(tmp_path)
    assert not ok and "hash mismatch" in why
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    with pytest.raises(M.MetricUnavailable, match="hash mismatch"):
        M.Lpips()


# ---------------------------------------------------------------------- DINO


def test_directional_similarity_maths():
    f_src = torch.tensor([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0], [2.0, 0.0, 0.0]])
    f_tgt = torch.tensor([[1.0, 0.0, 1.0], [1.0, 2.0, 1.0], [3.0, 0.0, 0.0]])
    f_dfm = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 0.0]])  # 45°, opposite, unchanged
    cos = directional_similarity(f_src, f_tgt, f_dfm)
    assert torch.allclose(cos, torch.tensor([math.sqrt(0.5), -1.0, 0.0], dtype=torch.float64))
    one = directional_similarity(f_src[0], f_tgt[0], f_dfm[0])
    assert one.dim() == 0 and float(one) == pytest.approx(math.sqrt(0.5))
    broadcast = directional_similarity(f_src[:2], torch.tensor([1.0, 1.0, 2.0]), f_tgt[:2])
    assert broadcast.shape == (2,)
    with pytest.raises(ValueError, match="feature sizes differ"):
        directional_similarity(f_src, f_tgt[:, :2], f_dfm)


def _fake_hub(tmp_path: Path) -> tuple[Path, Path, TinyViT]:
    """A local torch.hub folder whose `dinov2_vits14` builds a TinyViT, and a random checkpoint for it."""
    hub = tmp_path / "facebookresearch_dinov2_main"
    hub.mkdir()
    (hub / "hubconf.py").write_text(
        "dependencies = ['torch']\n"
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from _tiny_vit import TinyViT\n"
        "def dinov2_vits14(pretrained=True, **kwargs):\n"
        "    assert not pretrained, 'the loader must never ask the hub for weights'\n"
        "    return TinyViT(patch_size=14, dim=32, depth=2, heads=4, grid=4)\n"
    )
    torch.manual_seed(0)
    model = TinyViT(patch_size=14, dim=32, depth=2, heads=4, grid=4)
    weights = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(model.state_dict(), weights)
    return hub, weights, model


def test_load_dino_real_loading_path_with_tiny_vit(tmp_path):
    hub, weights, model = _fake_hub(tmp_path)
    ext = load_dino("dinov2_vits14", weights=weights, hub_dir=hub)
    for name, t in ext.model.state_dict().items():
        assert torch.equal(t, model.state_dict()[name]), name
    gen = torch.Generator().manual_seed(2)
    imgs = torch.rand(3, 50, 70, 3, generator=gen)
    x = ext.preprocess(imgs[0])
    assert x.shape == (1, 3, 224, 308)  # shorter side 224, both multiples of 14
    feats = ext(imgs)
    assert feats.shape == (3, 32) and torch.isfinite(feats).all()
    assert torch.allclose(ext(imgs[1]), feats[1:2], atol=1e-6)
    res = dino_directional_similarity(ext, imgs[:2], imgs[2], imgs[:2].flip(0))
    assert len(res.per_view) == 2 and -1 <= res.mean <= 1
    same = dino_directional_similarity(ext, imgs[:2], imgs[2], imgs[:2])
    assert same.per_view == [0.0, 0.0]  # an unchanged render moved nowhere
    with pytest.raises(ValueError, match="must pair up"):
        dino_directional_similarity(ext, imgs[:2], imgs[2], imgs[:1])


def test_load_dino_clear_messages_when_absent(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty"))
    with pytest.raises(
        DinoUnavailable, match=r"hub code .*hubconf.py is absent.*torch.hub.load\('facebookresearch/dinov2'"
    ):
        load_dino()
    hub, weights, _ = _fake_hub(tmp_path)
    with pytest.raises(
        DinoUnavailable, match=r"weights .*dinov2_vits14_pretrain.pth are absent.*dl.fbaipublicfiles.com"
    ):
        load_dino(hub_dir=hub)
    bad = tmp_path / "bad.pth"
    torch.save({"x": torch.zeros(1)}, bad)
    with pytest.raises(DinoUnavailable, match="does not hold dinov2_vits14 weights"):
        load_dino(hub_dir=hub, weights=bad)
    with pytest.raises(ValueError, match="unknown DINOv2 model"):
        load_dino("dinov3")


def test_tiny_vit_interface():
    vit = TinyViT(patch_size=7, dim=16, depth=1, heads=2, grid=2)
    assert vit(torch.zeros(2, 3, 14, 21)).shape == (2, 16)
    with pytest.raises(ValueError, match="not a multiple of the patch size"):
        vit(torch.zeros(1, 3, 15, 14))
    ext = DinoFeatureExtractor(vit, patch_size=7, size=14)
    rgba = torch.ones(20, 20, 4)
    rgba[..., 3] = 0  # fully transparent: composited on white
    assert torch.allclose(ext.preprocess(rgba), ext.preprocess(torch.ones(20, 20, 3)))


# ---------------------------------------------------------------------- ns-cage-eval


@pytest.fixture(scope="module")
def deformed_run(example_run, tmp_path_factory):
    """A cagegs run made from the example run with the map x -> 2x (J = 2I), a cube cage of half-size 0.5."""
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.mesh import obj_text
    from cagegs_ns.ns.run_writer import write_run

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    n = splats.num
    out = splats.replace(means=2 * splats.means, scales=splats.scales + math.log(2.0))
    cage = CUBE_V * 0.5
    buffers = {
        "cage_source_means": splats.means,
        "cage_deformed_means": 2 * splats.means,
        "cage_jacobian": 2 * torch.eye(3).expand(n, 3, 3).clone(),
        "cage_source_scales": splats.scales,
        "cage_lambda": torch.tensor(1.0),
    }
    root = tmp_path_factory.mktemp("eval_runs") / "outputs"
    config = write_run(
        example_run, root, "scene", out, timestamp="2025-02-02_000000", extra_buffers=buffers,
        files={"cage_source.obj": obj_text(cage, CUBE_F)}, report={"outside_source_cage": -1},
    )  # fmt: skip
    expected_outside = int((splats.means.abs() >= 0.5).any(1).sum())
    return config, splats, expected_outside


def test_ns_cage_eval_on_written_run(deformed_run, example_run, tmp_path, monkeypatch):
    from cagegs_ns.cli.evaluate import EvalCommand, results_table
    from cagegs_ns.example import make_procedural_target_mesh

    config, splats, expected_outside = deformed_run
    target = tmp_path / "target.obj"
    make_procedural_target_mesh().export(target)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "no_dino"))
    src_img, dfm_img = tmp_path / "src.png", tmp_path / "dfm.png"
    from PIL import Image

    Image.new("RGB", (32, 32), (200, 10, 10)).save(src_img)
    Image.new("RGB", (32, 32), (10, 200, 10)).save(dfm_img)
    out_json = tmp_path / "eval.json"
    cmd = EvalCommand(
        load_config=config, target=target, source_config=example_run, num_samples=2000, output_json=out_json,
        render=True, dino_images=(src_img, dfm_img, dfm_img),
    )  # fmt: skip
    assert cmd.main() == 0
    res = json.loads(out_json.read_text())
    assert res["num_gaussians"] == splats.num
    cham = res["chamfer"]
    tgt, _ = M.load_protocol_points(target, num=2000, seed=1)
    pts = M.sample_gaussian_means(2 * splats.means, splats.opacities, 2000, 0)
    assert cham["deformed"] == pytest.approx(M.protocol_chamfer(pts, tgt))
    # x -> 2x is a similarity: the scale-normalised protocol cannot tell it from the source
    assert cham["source"] == pytest.approx(cham["deformed"], rel=1e-6)
    st = res["statistics"]
    assert st["det_nonpositive"] == 0 and st["det_j"]["min"] == pytest.approx(8.0, rel=1e-6)
    assert st["scale_ratio_max"]["median"] == pytest.approx(2.0, rel=1e-5)
    assert st["elongation"]["median"] == pytest.approx(st["elongation_source"]["median"], rel=1e-5)
    assert st["outside_count"] == expected_outside and "outside_from_report" not in st
    if not torch.cuda.is_available():
        assert res["render"] == {"available": False, "reason": res["render"]["reason"]}
        assert "need a CUDA GPU" in res["render"]["reason"]
    assert res["dino"]["available"] is False and "hubconf.py is absent" in res["dino"]["reason"]
    assert len(results_table(res).rows) >= 8


def test_ns_cage_eval_command_line_errors(tmp_path):
    cmd = [sys.executable, "-m", "cagegs_ns.cli.evaluate", "--load-config", str(tmp_path / "nope.yml")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "error:" in proc.stderr and "--load-config not found" in proc.stderr


# ---------------------------------------------------------------------- the run's recorded frame


@pytest.fixture(scope="module")
def auto_yaw_run(example_run, tmp_path_factory):
    """A run deformed onto the example's target chair stored z-up and turned by 90° about its up axis,
    written with --target-up z --target-yaw auto (which has to pick 270°)."""
    import tyro

    from cagegs_ns.cli._common import run_cli
    from cagegs_ns.cli.deform import DeformCommand
    from cagegs_ns.example import make_procedural_target_mesh
    from cagegs_ns.targets import UP_ROTATIONS, yaw_rotation

    folder = tmp_path_factory.mktemp("auto_yaw")
    mesh = make_procedural_target_mesh()
    m = np.eye(4)
    m[:3, :3] = UP_ROTATIONS["z"].T @ yaw_rotation(90.0)  # y-up chair turned by 90°, stored z-up
    mesh.apply_transform(m)
    target = folder / "turned_zup.obj"
    mesh.export(target)
    args = [
        "--load-config", str(example_run), "--target", str(target), "--target-up", "z", "--target-yaw", "auto",
        "--num-samples", "2000", "--learn.num-steps", "8", "--learn.refine-steps", "0", "--output-dir",
        str(folder / "out"), "--timestamp", "t", "--no-report-png",
    ]  # fmt: skip
    assert run_cli(tyro.cli(DeformCommand, args=args).main, verbose=True) == 0
    config = next((folder / "out").rglob("config.yml"))
    report = json.loads((config.parent / "deform_report.json").read_text())
    assert report["target"]["yaw_search"]["chosen_deg"] == 270.0
    return config, target


def _eval(config, target, tmp_path, *flags) -> dict:
    import tyro

    from cagegs_ns.cli.evaluate import EvalCommand

    out = tmp_path / f"eval{len(list(tmp_path.glob('eval*.json')))}.json"
    args = [
        "--load-config",
        str(config),
        "--target",
        str(target),
        "--num-samples",
        "3000",
        "--output-json",
        str(out),
    ]
    cmd = tyro.cli(EvalCommand, args=[*args, "--no-statistics", *flags])
    assert cmd.main() == 0
    return json.loads(out.read_text())["chamfer"]


def test_ns_cage_eval_uses_the_frame_the_run_recorded(auto_yaw_run, tmp_path, capsys):
    config, target = auto_yaw_run
    recorded = _eval(config, target, tmp_path)
    err = capsys.readouterr().err
    assert "as the run recorded in deform_report.json" in err and "--target-yaw 270 (picked by auto)" in err
    assert recorded["frame"]["target_up"] == "z" and recorded["frame"]["target_yaw"] == 270.0
    explicit = _eval(config, target, tmp_path, "--target-up", "z", "--target-yaw", "270")
    assert recorded["deformed"] == pytest.approx(explicit["deformed"], rel=1e-6)
    searched = _eval(config, target, tmp_path, "--target-yaw", "auto")
    assert "target yaw auto → 270°" in capsys.readouterr().err
    assert searched["deformed"] == pytest.approx(explicit["deformed"], rel=1e-6)
    # the plain defaults (y up, no yaw) compare with a lying, turned chair: far worse
    plain = _eval(config, target, tmp_path, "--no-run-frame")
    assert plain["frame"]["origin"]["target_yaw"] == "default"
    assert plain["deformed"] > 3 * explicit["deformed"]
    # a flag overrides the record
    turned = _eval(config, target, tmp_path, "--target-yaw", "0")
    assert turned["frame"]["origin"] == {
        "run_up": "run", "target_up": "run", "target_transform": "run", "target_yaw": "flag"
    }  # fmt: skip
    assert turned["deformed"] > 2 * explicit["deformed"]
