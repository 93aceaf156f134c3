"""Writing a new nerfstudio run (cagegs_ns.ns.run_writer, cagegs_ns.io.atomic, cagegs_ns.ns.config_io).

The runs written here are opened by stock nerfstudio: `eval_setup` in-process and `ns-export
gaussian-splat` in a subprocess.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import REPO

from cagegs_ns.io.atomic import atomic_directory, atomic_write_text
from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
from cagegs_ns.io.ply import read_gaussian_ply
from cagegs_ns.types import GAUSS_PARAM_NAMES, Splats

pytest.importorskip("nerfstudio")


def _tree_hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _deformed(splats: Splats) -> Splats:
    """A simple non-rigid stand-in for a deformation: taller and sheared."""
    m = splats.means.double()
    new = torch.stack([m[:, 0] + 0.3 * m[:, 1], m[:, 1] * 1.5, m[:, 2]], dim=1).float()
    return splats.replace(means=new, scales=splats.scales + 0.1)


@pytest.fixture(scope="module")
def source(example_run):
    ckpt, splats, step = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    return example_run, ckpt, splats, step


@pytest.fixture(scope="module")
def written(source, tmp_path_factory):
    """One cagegs run written from the example run, with the source's file hashes before and after."""
    from cagegs_ns.ns.run_writer import write_run

    config, ckpt, splats, _ = source
    before = _tree_hashes(config.parent)
    out_root = tmp_path_factory.mktemp("out")
    new = _deformed(splats)
    buffers = {"cage_lambda": torch.tensor(1.0)}
    cfg_path = write_run(
        config,
        out_root,
        "deformed",
        new,
        timestamp="2001-01-01_000000",
        extra_buffers=buffers,
        files={"cage_source.obj": "v 0 0 0\n", "previews/a.png": b"\x89PNG"},
        report={"timings": {"mvc": 0.5}, "settings": {"lam": 1.0}},
        interpolation=1.0,
    )
    after = _tree_hashes(config.parent)
    return cfg_path, new, before, after, out_root


def test_run_layout_and_report(written):
    cfg_path, new, _, _, out_root = written
    run = cfg_path.parent
    assert run == (out_root / "deformed" / "cagegs" / "2001-01-01_000000").resolve()
    assert (run / "nerfstudio_models" / "step-000029999.ckpt").is_file()
    assert (run / "cage_source.obj").read_text() == "v 0 0 0\n"
    assert (run / "previews" / "a.png").read_bytes() == b"\x89PNG"
    assert (run / "dataparser_transforms.json").is_file()
    report = json.loads((run / "deform_report.json").read_text())
    assert report["N"] == new.num and report["sh_degree"] == 3 and report["step"] == 29999
    assert report["timings"]["mvc"] == 0.5 and "write_run_s" in report["timings"]
    assert report["settings"] == {"lam": 1.0}
    assert set(report["versions"]) >= {"cagegs_ns", "torch", "nerfstudio", "gsplat"}
    assert not [p for p in run.parent.iterdir() if p.name.startswith(".")]  # no temp dir left


def test_config_points_at_the_new_run(written, source):
    import yaml

    cfg_path, _, _, _, out_root = written
    cfg = yaml.load(cfg_path.read_text(), Loader=yaml.Loader)
    assert cfg.method_name == "cagegs" and cfg.experiment_name == "deformed"
    assert cfg.timestamp == "2001-01-01_000000"
    assert cfg.get_checkpoint_dir() == cfg_path.parent / "nerfstudio_models"
    assert type(cfg.pipeline.model).__name__ == "CageGSModelConfig"
    src_cfg = yaml.load(source[0].read_text(), Loader=yaml.Loader)
    assert cfg.pipeline.model.sh_degree == src_cfg.pipeline.model.sh_degree
    assert cfg.pipeline.model.num_random == src_cfg.pipeline.model.num_random  # fields copied
    assert cfg.data == src_cfg.data


def test_checkpoint_loads_weights_only(written):
    cfg_path, new, _, _, _ = written
    ckpt = torch.load(find_latest_checkpoint(cfg_path), weights_only=True)
    for name in GAUSS_PARAM_NAMES:
        assert torch.equal(ckpt["pipeline"][f"_model.gauss_params.{name}"], getattr(new, name))
    assert ckpt["pipeline"]["_model.cage_lambda"].item() == 1.0


def test_source_run_unchanged(written):
    _, _, before, after, _ = written
    assert before == after and before


def test_eval_setup_loads_our_run(written):
    from nerfstudio.utils.eval_utils import eval_setup

    cfg_path, new, _, _, _ = written
    _, pipeline, ckpt_path, step = eval_setup(cfg_path, test_mode="inference")
    assert step == 29999 and ckpt_path.parent == cfg_path.parent / "nerfstudio_models"
    model = pipeline.model
    from nerfstudio.models.splatfacto import SplatfactoModel

    assert isinstance(model, SplatfactoModel)
    torch.testing.assert_close(model.means.detach().cpu(), new.means, atol=0, rtol=0)
    torch.testing.assert_close(model.features_rest.detach().cpu(), new.features_rest, atol=0, rtol=0)


def test_ns_export_gaussian_splat_of_our_run(written, tmp_path):
    cfg_path, new, _, _, _ = written
    cmd = [sys.executable, "-m", "nerfstudio.scripts.exporter", "gaussian-splat"]
    cmd += ["--load-config", str(cfg_path), "--output-dir", str(tmp_path)]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    exported = read_gaussian_ply(tmp_path / "splat.ply")
    assert exported.num == new.num  # example opacities are all above the export cull threshold
    torch.testing.assert_close(exported.means, new.means, atol=0, rtol=0)
    torch.testing.assert_close(exported.features_rest, new.features_rest, atol=0, rtol=0)
    torch.testing.assert_close(exported.quats, new.quats, atol=0, rtol=0)


def test_deforming_a_deformed_run(written, tmp_path):
    """A cagegs run is a valid source: its cage buffers are replaced, never carried over stale."""
    from cagegs_ns.ns.run_writer import write_run

    cfg_path, new, _, _, _ = written
    again = _deformed(new)
    out = write_run(
        cfg_path, tmp_path, "twice", again, timestamp="t", extra_buffers={"cage_faces": torch.zeros(2, 3)}
    )
    ckpt = torch.load(find_latest_checkpoint(out), weights_only=True)
    assert "_model.cage_lambda" not in ckpt["pipeline"]
    assert ckpt["pipeline"]["_model.cage_faces"].shape == (2, 3)
    assert torch.equal(ckpt["pipeline"]["_model.gauss_params.means"], again.means)
    plain = write_run(cfg_path, tmp_path, "plain", again, method_name="splatfacto", timestamp="t")
    ckpt = torch.load(find_latest_checkpoint(plain), weights_only=True)
    assert not any(k.startswith("_model.cage_") for k in ckpt["pipeline"])


def test_splatfacto_method_and_ply_only_runs_open(source, tmp_path):
    from nerfstudio.utils.eval_utils import eval_setup

    from cagegs_ns.ns.run_writer import write_run

    config, ckpt, splats, _ = source
    cfg1 = write_run(
        config, tmp_path, "plain", splats, method_name="splatfacto", timestamp="t", source_ckpt=ckpt
    )
    cfg2 = write_run(
        None, tmp_path, "from_ply", splats.index(torch.arange(500)), method_name="splatfacto", timestamp="t"
    )
    for cfg_path, n in ((cfg1, splats.num), (cfg2, 500)):
        _, pipeline, _, _ = eval_setup(cfg_path, test_mode="inference")
        assert type(pipeline.model).__name__ == "SplatfactoModel"
        torch.testing.assert_close(pipeline.model.means.detach().cpu(), splats.means[:n], atol=0, rtol=0)
    assert (cfg2.parent / "data" / "transforms.json").is_file()


def test_refuses_output_inside_source_run_or_existing(source, tmp_path):
    from cagegs_ns.ns.run_writer import write_run

    config, ckpt, splats, _ = source
    before = _tree_hashes(config.parent)
    with pytest.raises(ValueError, match="inside the source run directory"):
        write_run(config, config.parent, "x", splats, timestamp="t", source_ckpt=ckpt)
    with pytest.raises(ValueError, match="inside the source run directory"):
        write_run(config, config.parent / "sub", "x", splats, timestamp="t", source_ckpt=ckpt)
    (tmp_path / "e" / "cagegs" / "t").mkdir(parents=True)
    with pytest.raises(ValueError, match="already exists"):
        write_run(config, tmp_path, "e", splats, timestamp="t", source_ckpt=ckpt)
    with pytest.raises(ValueError, match="must be one of"):
        write_run(config, tmp_path, "e", splats, method_name="nerfacto", timestamp="u")
    with pytest.raises(ValueError, match="relative path inside the run directory"):
        write_run(config, tmp_path, "e", splats, timestamp="u", files={"../evil": "x"}, source_ckpt=ckpt)
    with pytest.raises(ValueError, match="clashes"):
        write_run(config, tmp_path, "e", splats, timestamp="u", files={"config.yml": "x"}, source_ckpt=ckpt)
    with pytest.raises(ValueError, match="SH degree 1"):
        write_run(
            config,
            tmp_path,
            "e",
            Splats(**{**splats.as_dict(), "features_rest": splats.features_rest[:, :3]}),
            timestamp="u",
            source_ckpt=ckpt,
        )
    assert _tree_hashes(config.parent) == before
    assert not (tmp_path / "e" / "cagegs" / "u").exists()


def test_failed_write_leaves_nothing(source, tmp_path, monkeypatch):
    import cagegs_ns.ns.run_writer as rw

    config, ckpt, splats, _ = source

    def boom(*args, **kwargs):
        raise RuntimeError("injected failure")

    monkeypatch.setattr(rw, "report_json", boom)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="injected failure"):
        rw.write_run(config, out, "exp", splats, timestamp="t", source_ckpt=ckpt)
    assert not out.exists()  # not even the parents it created


def test_atomic_helpers(tmp_path):
    target = tmp_path / "run"
    with pytest.raises(KeyError):
        with atomic_directory(target) as tmp:
            (tmp / "f").write_text("x")
            raise KeyError("x")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_directory(target) as tmp:
        (tmp / "f").write_text("x")
        assert tmp.parent == tmp_path and tmp.name.startswith(".run.tmp-")
    assert (target / "f").read_text() == "x"
    with pytest.raises(ValueError, match="already exists"):
        with atomic_directory(target):
            pass
    atomic_write_text(tmp_path / "a.txt", "one")
    with pytest.raises(ZeroDivisionError):
        from cagegs_ns.io.atomic import atomic_open

        with atomic_open(tmp_path / "a.txt", "w") as f:
            f.write("two")
            1 / 0  # noqa: B018
    assert (tmp_path / "a.txt").read_text() == "one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "run"]


def test_config_io_errors(tmp_path, example_run):
    from cagegs_ns.ns.config_io import load_trainer_config, make_output_config

    (tmp_path / "bad.yml").write_text("a: [1,\n")
    with pytest.raises(ValueError, match="not a readable nerfstudio config"):
        load_trainer_config(tmp_path / "bad.yml")
    (tmp_path / "list.yml").write_text("- 1\n")
    with pytest.raises(ValueError, match="not a nerfstudio config"):
        load_trainer_config(tmp_path / "list.yml")
    import copy

    import yaml
    from nerfstudio.configs.method_configs import method_configs

    nerfacto = copy.deepcopy(method_configs["nerfacto"])
    (tmp_path / "nerfacto.yml").write_text(yaml.dump(nerfacto))
    with pytest.raises(ValueError, match="'nerfacto' is not splatfacto-based"):
        load_trainer_config(tmp_path / "nerfacto.yml")
    cfg = load_trainer_config(example_run)
    with pytest.raises(ValueError, match="not registered with nerfstudio"):
        make_output_config(cfg, tmp_path, "e", "no-such-method", "t")
    out = make_output_config(cfg, tmp_path, "e", "splatfacto", "t")
    assert out.get_base_dir() == tmp_path.absolute() / "e" / "splatfacto" / "t"
    assert cfg.experiment_name == "example"  # source untouched


def test_written_config_is_nerfstudios_own_edit(written, source):
    """The node-level YAML edit loads as exactly the config nerfstudio's objects give."""
    import yaml

    from cagegs_ns.ns.config_io import load_trainer_config, make_output_config
    from cagegs_ns.ns.method import CageGSModelConfig

    cfg_path, _, _, _, out_root = written
    ref = make_output_config(
        load_trainer_config(source[0]), out_root, "deformed", "cagegs", "2001-01-01_000000", CageGSModelConfig
    )
    got = yaml.load(cfg_path.read_text(), Loader=yaml.Loader)
    assert got == ref
    assert "!!python/object:cagegs_ns.ns.model.CageGSModelConfig" in cfg_path.read_text()


def test_cagegs_model_fields_are_listed():
    """`CAGEGS_MODEL_FIELDS` (dropped when a cagegs run is written as splatfacto) is complete."""
    from dataclasses import fields

    from nerfstudio.models.splatfacto import SplatfactoModelConfig

    from cagegs_ns.ns.config_io import CAGEGS_MODEL_FIELDS
    from cagegs_ns.ns.method import CageGSModelConfig

    extra = {f.name for f in fields(CageGSModelConfig)} - {f.name for f in fields(SplatfactoModelConfig)}
    assert extra == set(CAGEGS_MODEL_FIELDS)


def test_writing_a_run_does_not_import_nerfstudio(source, tmp_path):
    config = source[0]
    code = (
        "import sys, torch\n"
        "from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint\n"
        "from cagegs_ns.ns.run_writer import write_run\n"
        f"config = {str(config)!r}\n"
        "ckpt, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config))\n"
        "for m in ('cagegs', 'splatfacto'):\n"
        f"    write_run(config, {str(tmp_path)!r}, 'x', splats, method_name=m, timestamp='t', source_ckpt=ckpt)\n"
        "bad = sorted(m for m in sys.modules if m.startswith('nerfstudio')); assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "x" / "cagegs" / "t" / "config.yml").is_file()
    assert (tmp_path / "x" / "splatfacto" / "t" / "config.yml").is_file()


def test_config_edit_is_the_same_with_either_yaml_parser(source, monkeypatch):
    """libyaml's parser (used where PyYAML has it) and the pure Python one give the same edit,
    anchors and python tags included, from the text or from an already composed tree."""
    import yaml

    from cagegs_ns.ns import config_io

    if not getattr(yaml, "__with_libyaml__", False):
        pytest.skip("PyYAML without libyaml: only the pure Python parser exists")
    text = Path(source[0]).read_text(encoding="utf-8")
    assert "&id" in text and "*id" in text  # the source config has anchors and aliases
    args = ("/tmp/out", "deformed", "cagegs", "2001-01-01_000000", {"rotate_sh": False})
    with_c = config_io.edit_output_config(text, *args)
    from_tree = config_io.edit_output_config(config_io.compose_config(text), *args)
    monkeypatch.delattr(yaml, "CSafeLoader")
    pure = config_io.edit_output_config(text, *args)
    assert with_c == pure == from_tree
