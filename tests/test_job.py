"""The library entry point (cagegs_ns.job): stages called alone, run(job), one owner per setting,
presets, and the short --help."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO, SHARED

import cagegs_ns
from cagegs_ns.errors import CageGSError
from cagegs_ns.io.mesh import write_obj
from cagegs_ns.io.ply import read_gaussian_ply, write_gaussian_ply
from cagegs_ns.job import (
    REPORT_SCHEMA,
    Job,
    ManualCages,
    Output,
    Report,
    Runtime,
    SelectionSpec,
    Source,
    Target,
    deform,
    learn_cage,
    load_source,
    manual_cage,
    resolve_target,
    run,
    select,
)
from cagegs_ns.job.report import LearningReport, TargetReport
from cagegs_ns.ops.deform import DeformSettings, deform_splats
from cagegs_ns.types import CAGE_BUFFERS, Cage, Splats


def _splats(n: int = 600, seed: int = 0) -> Splats:
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) * torch.tensor([1.0, 0.6, 0.4]) - 0.5
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    return Splats(
        means=means,
        quats=quats,
        scales=torch.full((n, 3), -4.0),
        opacities=torch.full((n, 1), 2.0),
        features_dc=torch.rand(n, 3, generator=g),
        features_rest=0.1 * torch.randn(n, 15, 3, generator=g),
    )


def _box_cage(half: float = 1.0) -> Cage:
    import trimesh

    box = trimesh.creation.box(extents=[2 * half] * 3)
    return Cage(torch.tensor(box.vertices), torch.tensor(box.faces))


@pytest.fixture(scope="module")
def ply_source(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("src") / "src.ply"
    write_gaussian_ply(path, _splats())
    return path


@pytest.fixture(scope="module")
def stretched_target(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("tgt") / "target.npy"
    np.save(path, _splats().means.double().numpy() * np.array([1.4, 1.0, 0.7]))
    return path


def _fast(job: Job) -> Job:
    learn = replace(job.learn, num_steps=4, refine_steps=min(job.learn.refine_steps, 2), batch_size=128)
    learn = replace(learn, encoder_points=128, eval_samples=200, bottleneck=32)
    return replace(job, learn=learn, selection=replace(job.selection, num_samples=500))


# ------------------------------------------------------------------------------------- stages


def test_stages_alone_on_a_ply(ply_source, stretched_target, tmp_path):
    source = load_source(Source(ply=ply_source))
    assert source.splats.num == 600 and source.config is None and source.label == "src.ply"
    target = resolve_target(Target(path=stretched_target), num_samples=500, seed=1)
    assert target.kind == "shape" and target.shape.points.shape == (500, 3)
    sel = select(source.splats, SelectionSpec(num_samples=300), seed=0)
    assert sel.points.shape == (300, 3)
    boxed = select(source.splats, SelectionSpec(num_samples=300, crop_box=(-0.5, -0.3, -0.2, 0.0, 0.3, 0.2)))
    assert (boxed.points[:, 0] <= 0.0).all()
    job = _fast(Job())
    cages = learn_cage(sel.points, target.shape.points, job.learn, seed=0, progress=False)
    assert cages.method == "learn" and cages.cage_src.faces.shape == cages.cage_dst.faces.shape
    assert cages.report["learning"]["chamfer_after"] < cages.report["learning"]["chamfer_before"]


def test_deform_stage_is_deform_splats(tmp_path):
    """The job's deform stage and ops.deform.deform_splats are one function: same result."""
    splats = _splats(200)
    cage = _box_cage()
    a = torch.tensor([[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.0, 0.0, 1.1]], dtype=torch.float64)
    dst = cage.with_verts(cage.verts @ a.T)
    settings = DeformSettings(interpolation=0.7)
    result = deform(splats, cage, dst, settings, device="cpu")
    ref, _, _ = deform_splats(splats, cage, dst, settings)
    for name, t in ref.as_dict().items():
        assert torch.equal(getattr(result.splats, name), t), name
    expect = splats.means.double() @ torch.lerp(torch.eye(3, dtype=torch.float64), a, 0.7).T
    assert (result.splats.means.double() - expect).abs().max() < 1e-5


def test_manual_cages_stage_checks_and_flips(tmp_path):
    cage = _box_cage()
    inward = Cage(cage.verts, cage.faces[:, [0, 2, 1]])
    write_obj(tmp_path / "s.obj", inward.verts, inward.faces)
    write_obj(tmp_path / "d.obj", inward.verts * 1.5, inward.faces)
    target = resolve_target(Target(), ManualCages(tmp_path / "s.obj", tmp_path / "d.obj"))
    assert target.kind == "manual" and any("wound inward" in n for n in target.notes)
    cages = manual_cage(target)
    assert torch.allclose(cages.cage_dst.verts, 1.5 * cages.cage_src.verts)


def test_run_library_api_ply(ply_source, stretched_target, tmp_path):
    out = tmp_path / "out.ply"
    job = _fast(
        Job(
            source=Source(ply=ply_source),
            target=Target(path=stretched_target),
            output=Output(output_ply=out),
            runtime=Runtime(device="cpu", progress=False, threads=1),
        )
    )
    outcome = run(job)
    assert outcome.config_path is None and outcome.ply_path == out
    assert read_gaussian_ply(out).num == outcome.splats.num == 600
    assert outcome.report["preset"] == "default" and outcome.report["threads"] == 1
    assert outcome.report["settings"]["learn"]["num_steps"] == 4
    assert {"resolve_target", "load_source", "select", "cage", "deform", "write"} <= set(outcome.timings)


def test_run_writes_a_run_with_the_schema_buffers(example_run, tmp_path):
    from cagegs_ns.io.checkpoint import find_latest_checkpoint

    cage = _box_cage(half=3.0)
    write_obj(tmp_path / "s.obj", cage.verts, cage.faces)
    write_obj(tmp_path / "d.obj", cage.verts * torch.tensor([1.2, 1.0, 0.9], dtype=torch.float64), cage.faces)
    job = Job(
        source=Source(config=example_run),
        cages=ManualCages(tmp_path / "s.obj", tmp_path / "d.obj"),
        deform=DeformSettings(interpolation=0.5),
        output=Output(output_dir=tmp_path / "runs", timestamp="lib"),
        runtime=Runtime(device="cpu"),
    )
    outcome = run(job)
    assert outcome.config_path == (tmp_path / "runs" / "example" / "cagegs" / "lib" / "config.yml").resolve()
    ckpt = torch.load(find_latest_checkpoint(outcome.config_path), weights_only=True)
    keys = {k.removeprefix("_model.") for k in ckpt["pipeline"] if k.startswith("_model.cage_")}
    assert keys == set(CAGE_BUFFERS)
    assert ckpt["pipeline"]["_model.cage_lambda"].item() == 0.5
    report = json.loads((outcome.config_path.parent / "deform_report.json").read_text())
    assert report["settings"]["deform"]["interpolation"] == 0.5
    typed = Report.from_json(report)  # the run writer's entries are kept as extras
    assert typed.schema == REPORT_SCHEMA and typed.learning is None and typed.extra["N"] == 2000
    assert typed.to_json() == report


def test_report_has_a_schema_and_round_trips_through_the_typed_report(ply_source, stretched_target, tmp_path):
    """deform_report.json carries its layout's version, reads back into the typed Report (its
    sections as dataclasses) and gives the same JSON again; run's returned report is the same."""
    out = tmp_path / "out.ply"
    job = _fast(
        Job(
            source=Source(ply=ply_source),
            target=Target(path=stretched_target, yaw="auto"),
            output=Output(output_ply=out, report_png=False),
            runtime=Runtime(device="cpu", progress=False, threads=1),
        )
    )
    outcome = run(job, report_extra={"batch": {"job_hash": "abc"}})
    data = json.loads((tmp_path / "out.deform_report.json").read_text())
    assert data["schema"] == REPORT_SCHEMA == 1 and next(iter(data)) == "schema"
    report = Report.from_json(data)
    assert isinstance(report.learning, LearningReport) and isinstance(report.target, TargetReport)
    assert report.learning.chamfer_after == data["learning"]["chamfer_after"]
    assert report.target.yaw_search is not None
    assert (
        report.target.frame.yaw_deg
        == report.target.yaw_search.chosen_deg
        == data["target"]["frame"]["yaw_deg"]
    )
    assert report.extra == {"batch": {"job_hash": "abc"}} and report.image_target is None
    assert "image_target" not in data and "fold_repairs" not in data  # sections that do not apply
    assert report.to_json() == data
    assert json.loads(json.dumps(report.to_json())) == data
    assert outcome.typed_report.to_json() == outcome.report
    assert {k: v for k, v in outcome.report.items() if k != "timings"} == {
        k: v for k, v in data.items() if k != "timings"
    }
    with pytest.raises(ValueError, match="newer"):
        Report.from_json({**data, "schema": REPORT_SCHEMA + 1})


def test_old_selection_name_is_the_selection_spec():
    import cagegs_ns.job

    assert cagegs_ns.Selection is cagegs_ns.SelectionSpec is cagegs_ns.job.Selection is SelectionSpec


# ------------------------------------------------------------------------ one owner per setting


def test_learn_seed_device_and_target_scale_have_one_owner():
    from cagegs_ns.cli.deform import parse_command

    for flag in ("--learn.seed", "--learn.device", "--learn.keep-target-scale", "--silhouette.seed"):
        with pytest.raises(SystemExit):
            parse_command([flag, "1"])
    cmd = parse_command(["--seed", "3", "--device", "cpu", "--keep-target-scale", "--interpolation", "0.5"])
    job = cmd.to_job()
    assert job.runtime.seed == 3 and job.runtime.device == "cpu" and job.output.keep_target_scale
    assert job.deform.interpolation == 0.5
    from dataclasses import fields

    from cagegs_ns.cage.learn import CageLearnConfig
    from cagegs_ns.image.fit import SilhouetteFitConfig

    for cls in (CageLearnConfig, SilhouetteFitConfig, DeformSettings):
        names = {f.name for f in fields(cls)}
        assert not names & {"seed", "device", "keep_target_scale"}, cls


def test_seed_reaches_learning(ply_source, stretched_target):
    source = load_source(Source(ply=ply_source))
    target = resolve_target(Target(path=stretched_target), num_samples=500, seed=1)
    sel = select(source.splats, SelectionSpec(num_samples=400), seed=0)
    learn = _fast(Job()).learn
    a = learn_cage(sel.points, target.shape.points, learn, seed=0, progress=False)
    b = learn_cage(sel.points, target.shape.points, learn, seed=0, progress=False)
    c = learn_cage(sel.points, target.shape.points, learn, seed=5, progress=False)
    assert torch.equal(a.cage_dst.verts, b.cage_dst.verts)
    assert not torch.equal(a.cage_dst.verts, c.cage_dst.verts)


def test_position_only_never_rotates_sh():
    assert not DeformSettings(covariance="keep").rotates_sh
    assert DeformSettings().rotates_sh and not DeformSettings(rotate_sh=False).rotates_sh
    splats = _splats(50)
    cage = _box_cage()
    rot = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    out = deform(splats, cage, cage.with_verts(cage.verts @ rot.T), DeformSettings(covariance="keep")).splats
    assert torch.equal(out.features_rest, splats.features_rest)


# ------------------------------------------------------------------------------------- presets


def test_presets_are_shipped_and_documented():
    names = cagegs_ns.preset_names()
    assert {"default", "paper", "position-only", "bbox-scaling", "preview"} <= set(names)
    assert all(len(d) > 40 for d in cagegs_ns.preset_descriptions().values())
    paper = Job.from_preset("paper")
    assert paper.deform.jacobian == "sampled" and paper.deform.jacobian_samples == 10_000
    assert paper.learn.refine_steps == 0 and paper.learn.enclosure_weight == 0.0
    assert paper.learn.lr_decay_at == (0.4, 0.8) and paper.preset == "paper"
    assert Job.from_preset("position-only").deform.covariance == "keep"
    assert Job.from_preset("bbox-scaling").deform.mode == "bbox"
    with pytest.raises(CageGSError, match="no preset 'nope'"):
        Job.from_preset("nope")


def test_preset_flag_then_flags_on_top():
    from cagegs_ns.cli.deform import parse_command

    job = parse_command(["--preset", "paper", "--jacobian-samples", "500"]).to_job()
    assert job.deform.jacobian == "sampled" and job.deform.jacobian_samples == 500
    assert job.learn.refine_steps == 0 and job.preset == "paper"
    job = parse_command(["--learn.refine-steps", "7", "--preset=preview"]).to_job()
    assert job.learn.refine_steps == 7 and job.learn.num_steps == 100


@pytest.mark.parametrize("name", ["default", "paper", "position-only", "bbox-scaling", "preview"])
def test_every_preset_runs(name, ply_source, stretched_target, tmp_path, capsys):
    from cagegs_ns.cli._common import run_cli
    from cagegs_ns.cli.deform import parse_command

    out = tmp_path / "out.ply"
    args = ["--preset", name, "--load-ply", str(ply_source), "--target", str(stretched_target),
            "--output-ply", str(out), "--device", "cpu", "--no-progress", "--num-samples", "500",
            "--learn.num-steps", "4", "--learn.batch-size", "128", "--learn.encoder-points", "128",
            "--learn.eval-samples", "200", "--jacobian-samples", "100"]  # fmt: skip
    if name not in ("paper", "preview"):
        args += ["--learn.refine-steps", "2"]
    cmd = parse_command(args)
    assert run_cli(cmd.main) == 0, capsys.readouterr().err
    res = read_gaussian_ply(out)
    assert res.num == 600 and torch.isfinite(res.means).all()
    src = read_gaussian_ply(ply_source)
    if name == "position-only":
        assert torch.equal(res.scales, src.scales) and torch.equal(res.features_rest, src.features_rest)
    else:
        assert not torch.equal(res.scales, src.scales)


# --------------------------------------------------------------------------------- the CLI face


def test_help_is_short_and_grouped():
    env = {"COLUMNS": "100", "PATH": "/usr/bin:/bin"}
    run_help = [sys.executable, "-m", "cagegs_ns.cli.deform"]
    brief = subprocess.run(
        run_help + ["--help"], capture_output=True, text=True, cwd=REPO, env=env, timeout=120
    )
    assert brief.returncode == 0, brief.stderr
    lines = brief.stdout.splitlines()
    assert len(lines) < 150, len(lines)
    text = brief.stdout
    for flag in ("--load-config", "--target", "--target-yaw", "--preset", "--threads", "--interpolation"):
        assert flag in text
    assert text.index("--load-config") < text.index("--interpolation") < text.index("--device")
    assert "--learn.num-steps" not in text and "--help-all" in text
    full = subprocess.run(
        run_help + ["--help-all"], capture_output=True, text=True, cwd=REPO, env=env, timeout=120
    )
    assert (
        full.returncode == 0
        and "--learn.num-steps" in full.stdout
        and "--silhouette.num-steps" in full.stdout
    )
    for note in ("NeuralCage ``", "Measured", "H100", "ours;", "pairs.json"):
        assert note not in full.stdout


def test_import_layers_hold():
    checker = SHARED / "hooks" / "check_imports.py"
    if not checker.is_file():
        pytest.skip("the import checker is not available")
    proc = subprocess.run(
        [sys.executable, str(checker), str(REPO)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stdout
