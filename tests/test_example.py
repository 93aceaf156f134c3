"""The built-in example as a new user meets it: `ns-cage-example` in a clean home, the scene it builds,
the runs it writes (nerfstudio's layout, an honest step and timestamp, readable by stock nerfstudio),
and what it prints."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO

from cagegs_ns.example import (
    PART_CLUTTER,
    PART_FLOOR,
    PART_OBJECT,
    OrientedBoxParams,
    make_procedural_scene,
    make_procedural_splats,
    rpy_matrix,
)
from cagegs_ns.types import GAUSS_PARAM_NAMES

NOISE = (
    "No Nerfstudio checkpoint to load",
    "load_3D_points",
    "FutureWarning",
    "Saving config",
    "Mixed precision",
    "Auto image downscale",
    "disabled local writer",
    "logging events to",
)
N_SMALL = 3000


# ---------------------------------------------------------------------------------------------
# the scene
# ---------------------------------------------------------------------------------------------


def test_scene_parts_box_and_floor():
    scene = make_procedural_scene(n=4000, seed=3)
    s = scene.splats
    assert s.num == 4000 and s.sh_degree == 3
    assert set(np.unique(scene.part)) == {PART_OBJECT, PART_FLOOR, PART_CLUTTER}
    assert scene.object_mask.sum() == 2000 and scene.floor_mask.sum() == 1000
    # the chair part is exactly the procedural chair
    chair = make_procedural_splats(2000, 3, 3)
    for name in GAUSS_PARAM_NAMES:
        assert torch.equal(getattr(s, name)[torch.from_numpy(scene.object_mask)], getattr(chair, name)), name
    x = s.means.double().numpy()
    # the floor is flat and the chair stands on it
    floor = x[scene.floor_mask]
    assert np.ptp(floor[:, 1]) == 0 and floor[0, 1] == pytest.approx(scene.floor_height, abs=1e-6)
    assert x[scene.object_mask][:, 1].min() == pytest.approx(scene.floor_height, abs=1e-6)
    assert (x[:, 1] >= scene.floor_height - 1e-6).all()
    # the box holds the whole chair, some floor under it and no clutter
    inside = scene.object_box.within(x)
    assert inside[scene.object_mask].all()
    assert 0 < inside[scene.floor_mask].sum() < 0.5 * scene.floor_mask.sum()
    assert not inside[scene.clutter_mask].any()
    # the crop box of today's --crop-box: the chair without the floor
    lo, hi = np.array(scene.crop_box()[:3]), np.array(scene.crop_box()[3:])
    in_crop = ((x >= lo) & (x <= hi)).all(1)
    assert not in_crop[~scene.object_mask].any() and in_crop[scene.object_mask].mean() > 0.97
    # clutter is textured differently from the chair
    dc = s.features_dc.double().numpy()
    assert np.abs(dc[scene.clutter_mask].mean(0) - dc[scene.object_mask].mean(0)).max() > 0.2


def test_oriented_box_matches_nerfstudio():
    pytest.importorskip("nerfstudio")
    from nerfstudio.data.scene_box import OrientedBox

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (5000, 3))
    box = OrientedBoxParams(center=(0.1, -0.2, 0.3), rotation=(0.3, -0.5, 1.1), scale=(0.8, 1.2, 0.5))
    ns_box = OrientedBox.from_params(box.center, box.rotation, box.scale)
    torch.testing.assert_close(torch.as_tensor(rpy_matrix(box.rotation)), ns_box.R.double())
    ours = box.within(pts)
    assert 100 < ours.sum() < 4900
    assert (ours == ns_box.within(torch.from_numpy(pts)).numpy()).all()
    lo, hi = box.bounds()
    assert ((pts[ours] >= lo) & (pts[ours] <= hi)).all()


# ---------------------------------------------------------------------------------------------
# ns-cage-example from the outside
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def example_cli(tmp_path_factory):
    """`ns-cage-example` run once in a subprocess, with HOME and TORCH_HOME pointed at empty folders."""
    pytest.importorskip("nerfstudio")
    root = tmp_path_factory.mktemp("example_cli")
    home, torch_home, out = root / "home", root / "torch_home", root / "outputs"
    home.mkdir()
    torch_home.mkdir()
    env = {
        k: v for k, v in os.environ.items() if k not in ("MPLCONFIGDIR", "XDG_CACHE_HOME", "XDG_CONFIG_HOME")
    }
    env.update(HOME=str(home), TORCH_HOME=str(torch_home), PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    env.setdefault("CAGEGS_CACHE", str(root / "cagegs_cache"))
    t0 = datetime.now().replace(microsecond=0)
    proc = subprocess.run(
        [
            sys.executable, "-m", "cagegs_ns.cli.example", "--output-dir", str(out),
            "--num-gaussians", str(N_SMALL), "--steps", "12", "--refine-steps", "6",
        ],
        env=env, cwd=root, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    return {"out": out, "home": home, "torch_home": torch_home, "proc": proc, "t0": t0}


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def test_example_writes_nothing_into_home_or_torch_cache(example_cli):
    assert _files(example_cli["torch_home"]) == []
    assert _files(example_cli["home"]) == []


def test_example_output_has_no_nerfstudio_noise(example_cli):
    text = example_cli["proc"].stdout + example_cli["proc"].stderr
    found = [n for n in NOISE if n in text]
    assert not found, f"nerfstudio noise reached the user: {found}\n{text[-3000:]}"
    assert "selecting the chair" in text


def test_example_layout_step_and_timestamp(example_cli):
    out = example_cli["out"]
    exp = out / "example"
    assert not (exp / "outputs").exists() and not (out / "outputs").exists()
    assert (exp / "data" / "transforms.json").is_file() and (exp / "target.obj").is_file()
    [src] = sorted((exp / "splatfacto").iterdir())
    [dfm] = sorted((exp / "cagegs").iterdir())
    for run in (src, dfm):
        stamp = datetime.strptime(run.name, "%Y-%m-%d_%H%M%S")
        assert example_cli["t0"] - timedelta(seconds=1) <= stamp <= datetime.now(), run.name
        assert (run / "config.yml").is_file()
    assert [p.name for p in (src / "nerfstudio_models").iterdir()] == ["step-000000000.ckpt"]
    ckpt = torch.load(src / "nerfstudio_models" / "step-000000000.ckpt", weights_only=True)
    assert ckpt["step"] == 0
    assert not [k for k in ckpt["pipeline"] if "lpips" in k]
    assert all(not st["state"] for st in ckpt["optimizers"].values())  # nothing was trained
    assert "experiment_name: example\n" in (src / "config.yml").read_text()


def test_example_source_run_opens_in_stock_nerfstudio(example_cli, alexnet_stub, tmp_path):
    """`ns-export gaussian-splat` (stock nerfstudio, today's torch, no environment variable) finds
    step-000000000.ckpt and exports the scene's Gaussians; `eval_setup` (what ns-viewer uses) loads it."""
    from nerfstudio.utils.eval_utils import eval_setup
    from plyfile import PlyData

    exp = example_cli["out"] / "example"
    [src] = sorted((exp / "splatfacto").iterdir())
    _, pipeline, ckpt_path, step = eval_setup(src / "config.yml", test_mode="inference")
    assert step == 0 and ckpt_path.name == "step-000000000.ckpt"
    scene = make_procedural_scene(n=N_SMALL, seed=0)
    torch.testing.assert_close(pipeline.model.means.detach().cpu(), scene.splats.means, atol=0, rtol=0)
    ns_export = Path(sys.executable).with_name("ns-export")
    if not ns_export.is_file():
        pytest.skip("ns-export is not installed next to this Python")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [str(ns_export), "gaussian-splat", "--load-config", str(src / "config.yml"), "--output-dir", str(tmp_path)],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert PlyData.read(str(tmp_path / "splat.ply"))["vertex"].count == N_SMALL


def test_example_deforms_the_chair_and_leaves_the_rest(example_cli):
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    exp = example_cli["out"] / "example"
    [src] = sorted((exp / "splatfacto").iterdir())
    [dfm] = sorted((exp / "cagegs").iterdir())
    _, before, _ = load_splatfacto_checkpoint(find_latest_checkpoint(src / "config.yml"))
    _, after, _ = load_splatfacto_checkpoint(find_latest_checkpoint(dfm / "config.yml"))
    scene = make_procedural_scene(n=N_SMALL, seed=0)
    torch.testing.assert_close(before.means, scene.splats.means, atol=0, rtol=0)
    x = scene.splats.means.double().numpy()
    box = scene.object_box
    inside = box.within(x)
    out = torch.from_numpy(~inside)
    assert scene.clutter_mask[~inside].any() and scene.floor_mask[~inside].any()
    for name in GAUSS_PARAM_NAMES:  # the wall, the crate and the floor outside the box: bitwise
        assert torch.equal(getattr(after, name)[out], getattr(before, name)[out]), name
    # the floor in the box stays in place (within 1 % of the box height), the chair stays on it
    height = box.scale[1]
    floor_in = torch.from_numpy(inside & scene.floor_mask)
    assert floor_in.any()
    assert (after.means[floor_in] - before.means[floor_in]).norm(dim=1).max() <= 0.01 * height
    chair = torch.from_numpy(scene.object_mask)
    assert abs(float(after.means[chair][:, 1].min()) - scene.floor_height) <= 0.02 * height
    assert (after.means[chair] - before.means[chair]).norm(dim=1).median() > 1e-3
    report = json.loads((dfm / "deform_report.json").read_text())
    assert report["settings"]["selection"]["obb_center"] == list(box.center)
    assert report["settings"]["learn"]["num_steps"] == 12


def test_example_help_matches_its_defaults():
    from cagegs_ns.cli.example import ExampleCommand

    proc = subprocess.run(
        [sys.executable, "-m", "cagegs_ns.cli.example", "--help"],
        env={**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"},
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    text = re.sub(r"\s+", " ", proc.stdout.replace("│", " "))
    defaults = ExampleCommand()
    for flag, value in (
        ("--steps", defaults.steps),
        ("--refine-steps", defaults.refine_steps),
        ("--num-gaussians", defaults.num_gaussians),
        ("--output-dir", defaults.output_dir),
        ("--experiment-name", defaults.experiment_name),
    ):
        m = re.search(re.escape(flag) + r" [A-Z]+ (.*?)\(default: ([^)]*)\)", text)
        assert m, f"{flag} not in --help"
        assert m.group(2) == str(value), (flag, m.group(2), value)
        numbers = {int(n.replace(",", "")) for n in re.findall(r"\b\d[\d,]*\b", m.group(1))}
        assert not numbers - {value} - set(range(10)), f"{flag}: help text names other numbers {numbers}"


def test_ns_cage_eval_scores_the_chair_of_the_example(example_cli, tmp_path, capsys):
    """Evaluating the example's deformed run against its target scores the selected chair, not the
    floor, wall and crate around it (the box the run recorded), in the frame the run recorded."""
    import tyro

    from cagegs_ns.cli.evaluate import EvalCommand

    exp = example_cli["out"] / "example"
    [src] = sorted((exp / "splatfacto").iterdir())
    [dfm] = sorted((exp / "cagegs").iterdir())
    base = [
        "--load-config", str(dfm / "config.yml"), "--target", str(exp / "target.obj"), "--source-config",
        str(src / "config.yml"), "--num-samples", "2000", "--no-statistics",
    ]  # fmt: skip
    assert tyro.cli(EvalCommand, args=[*base, "--output-json", str(tmp_path / "a.json")]).main() == 0
    assert "scoring" in capsys.readouterr().err
    from cagegs_ns.cli.evaluate import _rows

    rows = dict(_rows(json.loads((tmp_path / "a.json").read_text())))
    assert "scored Gaussians (in the run's box)" in rows
    chair = json.loads((tmp_path / "a.json").read_text())["chamfer"]
    scene = make_procedural_scene(n=N_SMALL, seed=0)
    in_box = scene.object_box.within(scene.splats.means)
    assert not in_box[scene.clutter_mask].any()
    # the chair in the box, without the floor under it (nor the soles of its feet, which lie on it)
    chair_in_box = in_box & scene.object_mask
    assert 0.95 * chair_in_box.sum() <= chair["selection"]["count"] <= chair_in_box.sum()
    assert chair["reduction"] > 0
    argv = [*base, "--selection", "all", "--output-json", str(tmp_path / "b.json")]
    assert tyro.cli(EvalCommand, args=argv).main() == 0
    everything = json.loads((tmp_path / "b.json").read_text())["chamfer"]
    assert everything["selection"] is None and everything["source"] > 3 * chair["source"]


def test_offline_alexnet_stub_needs_a_private_folder(tmp_path, monkeypatch):
    from cagegs_ns.offline_weights import ensure_offline_alexnet

    with pytest.raises(ValueError, match="explicit private TORCH_HOME"):
        ensure_offline_alexnet("")
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(ValueError, match="refusing to write an AlexNet stub"):
        ensure_offline_alexnet(tmp_path / ".cache" / "torch")
    assert not (tmp_path / ".cache").exists()
