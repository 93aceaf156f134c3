"""``ns-cage-deform`` from the outside: checkpoints written to disk (float32 storage), manual cages,
λ, baselines, and every refusal (one readable line, exit code 2, nothing written)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import tyro
from _reference import covariance as _cov
from _reference import sh_bands_1_3 as _sh_deg1_3

from cagegs_ns.cli._common import run_cli
from cagegs_ns.cli.deform import DeformCommand
from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
from cagegs_ns.io.mesh import write_obj

# ---------------------------------------------------------------------------------------------
# float64 references written here
# ---------------------------------------------------------------------------------------------


def _sha(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def source(example_run: Path):
    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    return splats


@pytest.fixture(scope="module")
def affine_cages(tmp_path_factory, source):
    """A cube cage around the source and its image under an affine map (rotation + shear + shift)."""
    import trimesh

    lo, hi = source.means.amin(0).double(), source.means.amax(0).double()
    center, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.3
    box = trimesh.creation.box(extents=[2, 2, 2])
    box = box.subdivide()
    verts = torch.tensor(box.vertices) * half + center
    faces = torch.tensor(box.faces)
    ang = 0.4
    rot = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
    shear = torch.tensor([[1.0, 0.3, 0.0], [0.0, 1.4, 0.0], [0.1, 0.0, 0.8]])
    a = (rot @ shear).double()
    b = torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64)
    folder = tmp_path_factory.mktemp("cages")
    write_obj(folder / "src.obj", verts, faces)
    write_obj(folder / "dst.obj", verts @ a.T + b, faces)
    return folder / "src.obj", folder / "dst.obj", a, b, float(2 * half)


def _run(args: list[str], capsys=None) -> int:
    cmd = tyro.cli(DeformCommand, args=args)
    return run_cli(cmd.main, verbose=False)


def _latest_run(root: Path) -> Path:
    configs = sorted(root.rglob("config.yml"))
    assert configs, f"no run written under {root}"
    return configs[-1]


def test_affine_cage_through_cli_is_exact_on_disk(example_run, source, affine_cages, tmp_path):
    src_cage, dst_cage, a, b, size = affine_cages
    before = _sha(example_run.parent)
    rc = _run(
        ["--load-config", str(example_run), "--source-cage", str(src_cage), "--deformed-cage", str(dst_cage),
         "--output-dir", str(tmp_path), "--timestamp", "affine", "--device", "cpu"]
    )  # fmt: skip
    assert rc == 0
    assert _sha(example_run.parent) == before, "the source run was modified"
    cfg = tmp_path / "example" / "cagegs" / "affine" / "config.yml"
    assert cfg.is_file()
    for name in ("cage_source.obj", "cage_deformed.obj", "deform_report.json"):
        assert (cfg.parent / name).is_file()
    ckpt = torch.load(find_latest_checkpoint(cfg), map_location="cpu", weights_only=True)
    _, out, _ = load_splatfacto_checkpoint(find_latest_checkpoint(cfg))
    assert ckpt["pipeline"]["_model.gauss_params.means"].dtype == torch.float32

    mu = source.means.double() @ a.T + b
    assert (out.means.double() - mu).abs().max() / size < 1e-4

    cov_ref = a @ _cov(source.quats, source.scales) @ a.T
    cov_out = _cov(out.quats, out.scales)
    rel = (cov_out - cov_ref).norm(dim=(1, 2)) / cov_ref.norm(dim=(1, 2))
    assert rel.max() < 2e-3

    # SH: the rotated colour seen along R d equals the original seen along d (R = polar(A)).
    u, _, vh = torch.linalg.svd(a)
    r = u @ vh
    d = torch.nn.functional.normalize(torch.randn(64, 3, dtype=torch.float64), dim=-1)
    y_src = _sh_deg1_3(d)  # [P, 15]
    y_dst = _sh_deg1_3(d @ r.T)
    f_src = torch.einsum("pk,nkc->npc", y_src, source.features_rest.double())
    f_dst = torch.einsum("pk,nkc->npc", y_dst, out.features_rest.double())
    scale = source.features_rest.double().abs().amax().clamp(min=1e-12)
    assert ((f_dst - f_src).abs().amax() / scale) < 2e-3
    # Opacity and DC colour are untouched.
    assert torch.equal(out.opacities, source.opacities)
    assert torch.allclose(out.features_dc, source.features_dc, atol=1e-6)


def test_interpolation_and_position_only(example_run, source, affine_cages, tmp_path):
    src_cage, dst_cage, a, b, size = affine_cages
    common = ["--load-config", str(example_run), "--source-cage", str(src_cage), "--deformed-cage",
              str(dst_cage), "--output-dir", str(tmp_path), "--device", "cpu"]  # fmt: skip
    assert _run(common + ["--timestamp", "half", "--interpolation", "0.5"]) == 0
    assert _run(common + ["--timestamp", "zero", "--interpolation", "0"]) == 0
    assert _run(common + ["--timestamp", "pos", "--covariance", "keep"]) == 0
    assert _run(common + ["--timestamp", "plain", "--method", "splatfacto"]) == 0
    root = tmp_path / "example"

    def load(method: str, ts: str):
        return load_splatfacto_checkpoint(find_latest_checkpoint(root / method / ts / "config.yml"))[1]

    half, zero, pos = load("cagegs", "half"), load("cagegs", "zero"), load("cagegs", "pos")
    mu1 = source.means.double() @ a.T + b
    assert ((half.means.double() - 0.5 * (mu1 + source.means.double())).abs().max() / size) < 1e-4
    assert ((zero.means - source.means).abs().max() / size) < 1e-5
    assert torch.allclose(
        _cov(zero.quats, zero.scales), _cov(source.quats, source.scales), rtol=1e-4, atol=1e-9
    )
    # position-only: centres move, rotations/scales/SH stay.
    assert ((pos.means.double() - mu1).abs().max() / size) < 1e-4
    assert torch.equal(pos.scales, source.scales)
    assert torch.equal(pos.features_rest, source.features_rest)
    # --method splatfacto: a plain splatfacto run.
    text = (root / "splatfacto" / "plain" / "config.yml").read_text()
    assert "SplatfactoModelConfig" in text and "CageGSModelConfig" not in text


def test_load_ply_to_output_ply(tmp_path, source, affine_cages):
    from cagegs_ns.io.ply import read_gaussian_ply, write_gaussian_ply

    src_cage, dst_cage, a, b, size = affine_cages
    ply = tmp_path / "in.ply"
    write_gaussian_ply(ply, source)
    out = tmp_path / "out.ply"
    rc = _run(["--load-ply", str(ply), "--source-cage", str(src_cage), "--deformed-cage", str(dst_cage),
               "--output-ply", str(out), "--device", "cpu"])  # fmt: skip
    assert rc == 0
    res = read_gaussian_ply(out)
    assert ((res.means.double() - (source.means.double() @ a.T + b)).abs().max() / size) < 1e-4


# ---------------------------------------------------------------------------------------------
# refusals: one line, exit 2, nothing written
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory, example_run):
    d = tmp_path_factory.mktemp("bad")
    (d / "garbage.yml").write_text("this: [is: not")
    (d / "notns.yml").write_text("a: 1\n")
    other = d / "nerfacto_run"
    other.mkdir()
    (other / "config.yml").write_text(
        example_run.read_text().replace("SplatfactoModelConfig", "NerfactoModelConfig")
    )
    nockpt = d / "nockpt"
    nockpt.mkdir()
    (nockpt / "config.yml").write_text(example_run.read_text())
    trunc = d / "trunc"
    (trunc / "nerfstudio_models").mkdir(parents=True)
    (trunc / "config.yml").write_text(example_run.read_text())
    ck = find_latest_checkpoint(example_run).read_bytes()
    (trunc / "nerfstudio_models" / "step-000000001.ckpt").write_bytes(ck[: len(ck) // 3])
    (d / "empty.xyz").write_text("")
    (d / "nan.xyz").write_text("0 0 0\nnan 1 2\n1 1 1\n")
    (d / "one.xyz").write_text("1 2 3\n")
    (d / "same.xyz").write_text("1 2 3\n" * 50)
    (d / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    (d / "open.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\n")
    (d / "tet.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    (d / "tet5.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 1 1 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    )
    return d


CASES = [
    ("missing_config", ["--load-config", "{d}/nope/config.yml", "--target", "{d}/tet.obj"], "not found"),
    ("garbage_config", ["--load-config", "{d}/garbage.yml", "--target", "{d}/tet.obj"], "not a readable"),
    ("not_ns_config", ["--load-config", "{d}/notns.yml", "--target", "{d}/tet.obj"], "not a nerfstudio config"),
    ("not_splatfacto", ["--load-config", "{d}/nerfacto_run/config.yml", "--target", "{d}/tet.obj"], "splatfacto"),
    ("no_checkpoint", ["--load-config", "{d}/nockpt/config.yml", "--target", "{d}/tet.obj"], "checkpoint"),
    ("truncated_ckpt", ["--load-config", "{d}/trunc/config.yml", "--target", "{d}/tet.obj"], "checkpoint"),
    ("missing_target", ["--load-config", "{run}", "--target", "{d}/nope.obj"], "not found"),
    ("empty_target", ["--load-config", "{run}", "--target", "{d}/empty.xyz"], ""),
    ("nan_target", ["--load-config", "{run}", "--target", "{d}/nan.xyz"], ""),
    ("one_point", ["--load-config", "{run}", "--target", "{d}/one.xyz"], ""),
    ("all_equal", ["--load-config", "{run}", "--target", "{d}/same.xyz"], ""),
    ("zero_area", ["--load-config", "{run}", "--target", "{d}/flat.obj"], ""),
    ("open_cage", ["--load-config", "{run}", "--source-cage", "{d}/open.obj", "--deformed-cage", "{d}/open.obj"],
     "closed"),
    ("mismatch", ["--load-config", "{run}", "--source-cage", "{d}/tet.obj", "--deformed-cage", "{d}/tet5.obj"],
     "must match"),
    ("half_manual", ["--load-config", "{run}", "--source-cage", "{d}/tet.obj"], "both"),
    ("nan_lambda", ["--load-config", "{run}", "--target", "{d}/tet.obj", "--interpolation", "nan"], "finite"),
    ("nan_yaw", ["--load-config", "{run}", "--target", "{d}/tet.obj", "--target-yaw", "nan"], "finite"),
    ("no_target", ["--load-config", "{run}"], "nothing to deform"),
    ("two_sources", ["--load-config", "{run}", "--load-ply", "{d}/x.ply", "--target", "{d}/tet.obj"], "exactly one"),
    ("inside_source", ["--load-config", "{run}", "--target", "{d}/tet.obj", "--output-dir", "{rundir}/x"], "inside"),
]  # fmt: skip


@pytest.mark.parametrize("name,args,match", CASES, ids=[c[0] for c in CASES])
def test_bad_inputs_are_one_clear_line(name, args, match, bad_inputs, example_run, tmp_path, capsys):
    fmt = {"d": bad_inputs, "run": example_run, "rundir": example_run.parent}
    args = [a.format(**fmt) for a in args]
    if "--output-dir" not in args:
        args += ["--output-dir", str(tmp_path / "out")]
    before = _sha(example_run.parent)
    rc = _run(args + ["--device", "cpu", "--learn.num-steps", "5"])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error:"), err
    assert "Traceback" not in err
    assert match.lower() in err.lower(), err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("config.yml"))
    assert _sha(example_run.parent) == before


def test_subprocess_error_has_no_traceback(example_run, bad_inputs, tmp_path):
    env = dict(os.environ)
    proc = subprocess.run(
        [sys.executable, "-m", "cagegs_ns.cli.deform", "--load-config", str(example_run), "--target",
         str(bad_inputs / "tet.obj"), "--interpolation", "nan", "--output-dir", str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("error:")


def test_nonfinite_source_gaussians_are_left_untouched(example_run, source, affine_cages, tmp_path):
    from cagegs_ns.io.ply import read_gaussian_ply, write_gaussian_ply

    src_cage, dst_cage, a, b, size = affine_cages
    bad = source.replace(means=source.means.clone(), scales=source.scales.clone())
    bad.means[3] = float("nan")
    bad.scales[7, 1] = float("inf")
    ply = tmp_path / "bad.ply"
    write_gaussian_ply(ply, bad)
    out = tmp_path / "out.ply"
    rc = _run(["--load-ply", str(ply), "--source-cage", str(src_cage), "--deformed-cage", str(dst_cage),
               "--output-ply", str(out), "--device", "cpu"])  # fmt: skip
    assert rc == 0
    res = read_gaussian_ply(out)
    assert torch.isnan(res.means[3]).all() or torch.equal(res.means[3], bad.means[3])
    assert torch.equal(res.scales[7], bad.scales[7])
    ok = torch.ones(source.num, dtype=torch.bool)
    ok[[3, 7]] = False
    assert torch.isfinite(res.means[ok]).all() and torch.isfinite(res.scales[ok]).all()


def test_inverted_cage_warns_with_count(example_run, affine_cages, tmp_path, capsys):
    src_cage, _, _, _, _ = affine_cages
    from cagegs_ns.io.mesh import read_cage

    c = read_cage(src_cage)
    center = c.verts.mean(0)
    mirrored = c.verts.clone()
    mirrored[:, 0] = 2 * center[0] - mirrored[:, 0]  # a reflection: det J = -1 everywhere
    write_obj(tmp_path / "mirror.obj", mirrored, c.faces)
    rc = _run(["--load-config", str(example_run), "--source-cage", str(src_cage), "--deformed-cage",
               str(tmp_path / "mirror.obj"), "--output-dir", str(tmp_path / "o"), "--device", "cpu"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 0
    assert "det J <= 0" in err and "2,000" in err
    _, out, _ = load_splatfacto_checkpoint(find_latest_checkpoint(_latest_run(tmp_path / "o")))
    assert torch.isfinite(out.scales).all() and torch.isfinite(out.quats).all()


def test_target_yaw_auto_finds_the_quarter_turn(tmp_path, source, capsys):
    """A target that is the source turned 90° about y: --target-yaw auto turns it back (270°)."""
    import numpy as np

    from cagegs_ns.io.ply import read_gaussian_ply, write_gaussian_ply
    from cagegs_ns.targets import rotation_about_up

    ply = tmp_path / "in.ply"
    write_gaussian_ply(ply, source)
    # An asymmetric target: the source's means stretched along x, then turned by 90° about +y.
    pts = source.means.double().numpy() * np.array([1.6, 1.0, 0.7])
    target = tmp_path / "target.npy"
    np.save(target, pts @ rotation_about_up(90.0, "y").T)
    out = tmp_path / "out.ply"
    capsys.readouterr()
    rc = _run(["--load-ply", str(ply), "--target", str(target), "--target-yaw", "auto",
               "--output-ply", str(out), "--device", "cpu", "--learn.num-steps", "5"])  # fmt: skip
    captured = capsys.readouterr()
    printed = " ".join((captured.out + captured.err).split())
    assert rc == 0
    assert "target yaw auto → 270°" in printed, printed
    assert torch.isfinite(read_gaussian_ply(out).means).all()


def test_scattered_source_gaussians_warn_and_filter(tmp_path, source, capsys):
    """Opaque Gaussians scattered far around the object are named in a warning (with a crop box);
    --source-filter density learns the cage from the object alone."""
    import numpy as np

    from cagegs_ns.io.mesh import read_cage
    from cagegs_ns.io.ply import write_gaussian_ply
    from cagegs_ns.types import Splats

    rng = np.random.default_rng(0)
    lo, hi = source.means.amin(0).double(), source.means.amax(0).double()
    size = float((hi - lo).max())
    n = 300
    far = torch.tensor(rng.uniform(-3, 3, (n, 3)) * size, dtype=source.means.dtype) + lo.float()
    pick = torch.arange(n) % source.num
    floaters = Splats(far, source.quats[pick], source.scales[pick], torch.full((n, 1), 4.0),
                      source.features_dc[pick], source.features_rest[pick])  # fmt: skip
    both = Splats(
        *[
            torch.cat([a, b])
            for a, b in zip(source.as_dict().values(), floaters.as_dict().values(), strict=True)
        ]
    )
    ply = tmp_path / "in.ply"
    write_gaussian_ply(ply, both)
    target = tmp_path / "target.npy"
    np.save(target, source.means.double().numpy() * np.array([1.3, 1.0, 0.8]))
    extents = {}
    for mode in ("none", "density"):
        out = tmp_path / f"out_{mode}.ply"
        capsys.readouterr()
        rc = _run(["--load-ply", str(ply), "--target", str(target), "--output-ply", str(out), "--device", "cpu",
                   "--source-filter", mode, "--learn.num-steps", "5", "--learn.refine-steps", "0"])  # fmt: skip
        captured = capsys.readouterr()
        printed = " ".join((captured.out + captured.err).split())
        assert rc == 0
        assert "are scattered Gaussians" in printed, printed
        if mode == "none":
            assert "--source-filter density or --crop-box" in printed
        else:
            assert "the cage is learned from the core (--source-filter density)" in printed
        verts = read_cage(out.with_name(f"{out.stem}.cage_source.obj")).verts
        extents[mode] = float((verts.amax(0) - verts.amin(0)).max())
    assert extents["density"] < 0.5 * extents["none"]  # the cage hugs the object, not the floaters


# ---------------------------------------------------------------------------------------------
# what the user sees: reports where they look, whole commands, no noise, a hint for folds
# ---------------------------------------------------------------------------------------------


def test_load_ply_writes_the_report_beside_the_ply(tmp_path, source):
    import json

    import numpy as np

    from cagegs_ns.io.ply import write_gaussian_ply

    ply = tmp_path / "in.ply"
    write_gaussian_ply(ply, source)
    target = tmp_path / "target.npy"
    np.save(target, source.means.double().numpy() * np.array([1.3, 1.0, 0.8]))
    out = tmp_path / "out.ply"
    rc = _run(["--load-ply", str(ply), "--target", str(target), "--output-ply", str(out), "--device", "cpu",
               "--learn.num-steps", "5", "--learn.refine-steps", "0"])  # fmt: skip
    assert rc == 0
    report = json.loads((tmp_path / "out.deform_report.json").read_text())
    assert report["num_gaussians"] == source.num and report["learning"]["losses"]
    assert (tmp_path / "out.deform_report.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "out.cage_source.obj").is_file()


def test_manual_cage_run_has_a_png_titled_with_the_source_run(
    example_run, affine_cages, tmp_path, monkeypatch
):
    import cagegs_ns.cage.report as report_mod

    titles = []
    real = report_mod.cage_report_drawing

    def spy(*args, **kwargs):
        titles.append(kwargs.get("title"))
        return real(*args, **kwargs)

    monkeypatch.setattr(report_mod, "cage_report_drawing", spy)
    src_cage, dst_cage, _, _, _ = affine_cages
    rc = _run(["--load-config", str(example_run), "--source-cage", str(src_cage), "--deformed-cage", str(dst_cage),
               "--output-dir", str(tmp_path), "--timestamp", "png", "--device", "cpu"])  # fmt: skip
    assert rc == 0
    png = tmp_path / "example" / "cagegs" / "png" / "deform_report.png"
    assert png.read_bytes()[:4] == b"\x89PNG"
    run_name = "/".join(example_run.parent.parts[-3:])
    assert titles and titles[0].startswith(run_name) and "config.yml" not in titles[0], titles


def test_inverted_learned_cage_fails_with_the_frame_flags(tmp_path, source, capsys, monkeypatch):
    """A learned cage that is inverted (here: a mirrored one, det J = -1) fails the job, with a hint
    at --source-up/--target-up and the yaw search, and writes nothing."""
    import numpy as np

    import cagegs_ns.job.cage_stage as job_mod
    from cagegs_ns.cage.learn import learn_cages
    from cagegs_ns.io.ply import write_gaussian_ply

    def mirrored(*args, **kwargs):
        learned = learn_cages(*args, **kwargs)
        verts = learned.cage_dst.verts.clone()
        verts[:, 0] = 2 * verts[:, 0].mean() - verts[:, 0]
        learned.cage_dst = learned.cage_dst.with_verts(verts)
        return learned

    monkeypatch.setattr(job_mod, "learn_cages", mirrored)
    ply = tmp_path / "in.ply"
    write_gaussian_ply(ply, source)
    target = tmp_path / "target.npy"
    np.save(target, source.means.double().numpy() * np.array([1.3, 1.0, 0.8]))
    capsys.readouterr()
    args = ["--load-ply", str(ply), "--target", str(target), "--output-ply", str(tmp_path / "o.ply"),
            "--device", "cpu", "--learn.num-steps", "3", "--learn.refine-steps", "0"]  # fmt: skip
    rc = _run([*args, "--force"])  # before the result guard (which --force would pass)
    err = " ".join(capsys.readouterr().err.split())
    assert rc != 0
    assert "inverted" in err and "det J <= 0" in err
    assert "--source-up" in err and "--target-up" in err and "--target-yaw auto" in err
    assert not (tmp_path / "o.ply").exists()


def test_learned_cage_that_folds_in_places_is_repaired(tmp_path, source, capsys, monkeypatch):
    """A learned cage with one vertex pushed through the Gaussians folds some of them: the job moves
    the deformed cage off the fold (and reports it), and no written Gaussian is folded."""
    import numpy as np

    import cagegs_ns.job.cage_stage as job_mod
    from cagegs_ns.cage.learn import learn_cages
    from cagegs_ns.ops.covariance import det3
    from cagegs_ns.ops.jacobian import exact_jacobian

    made = {}

    def folded(*args, **kwargs):
        learned = learn_cages(*args, **kwargs)
        verts = learned.cage_dst.verts.clone()
        means = source.means.double()
        gap = torch.cdist(learned.cage_src.verts, means)  # the source cage vertex nearest the Gaussians
        k = int(gap.min(1).values.argmin())
        centre = means.mean(0)
        verts[k] = centre - 0.3 * (learned.cage_src.verts[k] - centre)  # pushed through them
        learned.cage_dst = learned.cage_dst.with_verts(verts)
        made["cages"] = learned
        return learned

    monkeypatch.setattr(job_mod, "learn_cages", folded)
    target = tmp_path / "target.npy"
    np.save(target, source.means.double().numpy() * np.array([1.3, 1.0, 0.8]))
    from cagegs_ns.io.ply import write_gaussian_ply

    ply = tmp_path / "in.ply"
    write_gaussian_ply(ply, source)
    rc = _run(["--load-ply", str(ply), "--target", str(target), "--output-ply", str(tmp_path / "o.ply"),
               "--device", "cpu", "--learn.num-steps", "3", "--learn.refine-steps", "0"])  # fmt: skip
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 0, err
    learned_before = made["cages"]
    _, jac, wsum, _ = exact_jacobian(
        source.means,
        learned_before.cage_src.verts,
        learned_before.cage_dst.verts,
        learned_before.cage_src.faces,
    )
    assert int((det3(jac) <= 0).sum()) > 0  # the cage given to the job folds
    report = json.loads((tmp_path / "o.deform_report.json").read_text())
    assert report["fold_repairs"] and report["fold_repairs"][0]["folded_gaussians"] > 0
    assert report["deformation"]["det_nonpositive"] == 0
    assert "folds over itself" not in err  # no warning of folded Gaussians


def test_printed_commands_are_whole_lines_and_quiet(example_run, affine_cages, tmp_path):
    """ns-viewer / ns-export commands each on one line at 80 columns; no torch/nerfstudio warnings."""
    src_cage, dst_cage, _, _, _ = affine_cages
    out = tmp_path / ("a_rather_long_folder_name_" * 3) / "runs"
    env = {**os.environ, "COLUMNS": "80"}
    proc = subprocess.run(
        [sys.executable, "-m", "cagegs_ns.cli.deform", "--load-config", str(example_run), "--source-cage",
         str(src_cage), "--deformed-cage", str(dst_cage), "--output-dir", str(out), "--timestamp", "cmd",
         "--device", "cpu"],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    config = (out / "example" / "cagegs" / "cmd" / "config.yml").resolve()
    lines = [ln.strip() for ln in proc.stdout.splitlines()]
    assert f"ns-viewer --load-config {config}" in lines, proc.stdout
    assert f"ns-export gaussian-splat --load-config {config} --output-dir {config.parent / 'export'}" in lines
    assert "Warning" not in proc.stderr and "warn(" not in proc.stderr, proc.stderr


def test_deform_writes_nothing_into_home(example_run, affine_cages, tmp_path):
    """A run (its report PNG draws with matplotlib) leaves the user's HOME as it was."""
    src_cage, dst_cage, _, _, _ = affine_cages
    home = tmp_path / "home"
    home.mkdir()
    env = {
        k: v for k, v in os.environ.items() if k not in ("MPLCONFIGDIR", "XDG_CACHE_HOME", "XDG_CONFIG_HOME")
    }
    env.update(HOME=str(home), CAGEGS_CACHE=str(tmp_path / "cache"))
    proc = subprocess.run(
        [sys.executable, "-m", "cagegs_ns.cli.deform", "--load-config", str(example_run), "--source-cage",
         str(src_cage), "--deformed-cage", str(dst_cage), "--output-dir", str(tmp_path / "runs"),
         "--device", "cpu"],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (tmp_path / "runs").rglob("deform_report.png"))
    assert list(home.rglob("*")) == []
