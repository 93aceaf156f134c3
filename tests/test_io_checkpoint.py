"""Splatfacto checkpoints without nerfstudio (cagegs_ns.io.checkpoint)."""

from __future__ import annotations

import collections
import os

import numpy as np
import pytest
import torch

from cagegs_ns.example import make_procedural_splats
from cagegs_ns.io.checkpoint import (
    build_checkpoint,
    find_latest_checkpoint,
    fresh_checkpoint,
    load_splatfacto_checkpoint,
    sanitize_for_weights_only,
    write_splatfacto_checkpoint,
)
from cagegs_ns.types import GAUSS_PARAM_NAMES, Splats


def _random_splats(n: int, sh_degree: int, seed: int = 0) -> Splats:
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2
    return Splats(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        scales=torch.randn(n, 3, generator=g) - 3,
        opacities=torch.randn(n, 1, generator=g),
        features_dc=torch.randn(n, 3, generator=g),
        features_rest=torch.randn(n, k - 1, 3, generator=g) * 0.1,
    )


def _assert_same(a: Splats, b: Splats, atol: float = 0.0) -> None:
    for name in GAUSS_PARAM_NAMES:
        torch.testing.assert_close(getattr(b, name), getattr(a, name), atol=atol, rtol=0, msg=name)


# ---------------------------------------------------------------------- finding and loading


def test_find_latest_checkpoint_by_step_number(tmp_path):
    cfg = tmp_path / "run" / "config.yml"
    models = cfg.parent / "nerfstudio_models"
    models.mkdir(parents=True)
    cfg.write_text("x")
    for step in (100, 30000, 2999):
        (models / f"step-{step:09d}.ckpt").write_bytes(b"")
    (models / "other.ckpt").write_bytes(b"")
    assert find_latest_checkpoint(cfg).name == "step-000030000.ckpt"


def test_find_latest_checkpoint_errors(tmp_path):
    cfg = tmp_path / "config.yml"
    with pytest.raises(FileNotFoundError, match="no checkpoint folder"):
        find_latest_checkpoint(cfg)
    (tmp_path / "nerfstudio_models").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no step-\*\.ckpt checkpoint"):
        find_latest_checkpoint(cfg)


def test_load_stock_example_checkpoint(example_run):
    ckpt, splats, step = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    assert step == 29999 and ckpt["step"] == 29999
    _assert_same(make_procedural_splats(n=2000, sh_degree=3, seed=0), splats)
    # a stock checkpoint holds numpy scalars: not readable with weights_only=True
    with pytest.raises(Exception, match="[Ww]eights only load failed"):
        torch.load(find_latest_checkpoint(example_run), weights_only=True)


@pytest.mark.parametrize("layout", ["modern", "ddp", "ddp_outer", "old_bare"])
def test_load_accepts_key_layouts(tmp_path, layout):
    s = _random_splats(7, 2)
    prefix = {
        "modern": "_model.gauss_params.",
        "ddp": "_model.module.gauss_params.",
        "ddp_outer": "module._model.gauss_params.",
        "old_bare": "_model.",
    }[layout]
    state = {prefix + k: v for k, v in s.as_dict().items()}
    state["_model.lpips.net.w"] = torch.ones(2)
    torch.save({"step": np.int64(5), "pipeline": state}, tmp_path / "a.ckpt")
    _, back, step = load_splatfacto_checkpoint(tmp_path / "a.ckpt")
    assert step == 5
    _assert_same(s, back)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_splatfacto_checkpoint(tmp_path / "missing.ckpt")
    (tmp_path / "garbage.ckpt").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ValueError, match="not a readable PyTorch checkpoint"):
        load_splatfacto_checkpoint(tmp_path / "garbage.ckpt")
    s = _random_splats(50, 3)
    torch.save(
        {"step": 1, "pipeline": {f"_model.gauss_params.{k}": v for k, v in s.as_dict().items()}},
        tmp_path / "ok.ckpt",
    )
    data = (tmp_path / "ok.ckpt").read_bytes()
    (tmp_path / "trunc.ckpt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_splatfacto_checkpoint(tmp_path / "trunc.ckpt")
    torch.save({"step": 1, "pipeline": {"_model.field.weight": torch.ones(3)}}, tmp_path / "nerf.ckpt")
    with pytest.raises(ValueError, match="not a splatfacto checkpoint"):
        load_splatfacto_checkpoint(tmp_path / "nerf.ckpt")
    state = {f"_model.gauss_params.{k}": v for k, v in s.as_dict().items() if k not in ("quats", "opacities")}
    torch.save({"step": 1, "pipeline": state}, tmp_path / "partial.ckpt")
    with pytest.raises(
        ValueError, match=r"lacks \['_model.gauss_params.quats', '_model.gauss_params.opacities'\]"
    ):
        load_splatfacto_checkpoint(tmp_path / "partial.ckpt")
    torch.save({"model": {}}, tmp_path / "other.ckpt")
    with pytest.raises(ValueError, match="no 'pipeline' entry"):
        load_splatfacto_checkpoint(tmp_path / "other.ckpt")


# ---------------------------------------------------------------------- sanitising


class _Thing:
    pass


def test_sanitize_for_weights_only(tmp_path):
    obj = {
        "a": np.float64(0.5),
        "b": [np.int32(3), np.bool_(True), lambda x: x, "s"],
        "c": (np.float32(1.5), None),
        "d": np.arange(4, dtype=np.float32),
        "e": collections.OrderedDict(x=torch.nn.Parameter(torch.ones(2))),
        "f": _Thing(),
        "g": {1: {"lr": np.float64(1e-3)}},
        "h": torch.Size([2, 3]),
        "i": {1, 2},
        "j": np.array(["x"], dtype=object),
    }
    out = sanitize_for_weights_only(obj)
    torch.save(out, tmp_path / "x.pt")
    back = torch.load(tmp_path / "x.pt", weights_only=True)
    assert back["a"] == 0.5 and type(back["a"]) is float
    assert back["b"] == [3, True, None, "s"] and type(back["b"][0]) is int and type(back["b"][1]) is bool
    assert back["c"] == (1.5, None)
    assert torch.equal(back["d"], torch.arange(4, dtype=torch.float32))
    assert type(back["e"]) is collections.OrderedDict and type(back["e"]["x"]) is torch.Tensor
    assert "f" not in back and "j" not in back
    assert back["g"][1]["lr"] == 1e-3
    assert back["h"] == torch.Size([2, 3])
    assert sorted(back["i"]) == [1, 2]


def test_sanitize_stock_checkpoint(example_run, tmp_path):
    ckpt, _, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    clean = sanitize_for_weights_only(ckpt)
    torch.save(clean, tmp_path / "c.ckpt")
    back = torch.load(tmp_path / "c.ckpt", weights_only=True)
    assert back["optimizers"]["means"]["param_groups"][0]["lr"] == pytest.approx(
        float(ckpt["optimizers"]["means"]["param_groups"][0]["lr"])
    )
    assert set(back["pipeline"]) == set(ckpt["pipeline"])


# ---------------------------------------------------------------------- writing


def test_write_replaces_gaussians_keeps_the_rest(example_run, tmp_path):
    ckpt, src, step = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    new = src.replace(means=src.means * 2 + 1, quats=-src.quats)
    extra = {"cage_source_verts": torch.rand(42, 3), "cage_lambda": torch.tensor(0.5)}
    path = write_splatfacto_checkpoint(tmp_path / "step-000029999.ckpt", ckpt, new, extra)
    back = torch.load(path, weights_only=True)
    assert back["step"] == step
    for name in GAUSS_PARAM_NAMES:
        t = back["pipeline"][f"_model.gauss_params.{name}"]
        assert t.dtype == torch.float32
        torch.testing.assert_close(t, getattr(new, name), atol=0, rtol=0)
    for key, value in ckpt["pipeline"].items():
        if "gauss_params" not in key:
            assert torch.equal(back["pipeline"][key], value), key
    torch.testing.assert_close(back["pipeline"]["_model.cage_source_verts"], extra["cage_source_verts"])
    assert back["pipeline"]["_model.cage_lambda"].item() == 0.5
    # same N: Adam moments kept
    assert torch.equal(
        back["optimizers"]["means"]["state"][0]["exp_avg"], ckpt["optimizers"]["means"]["state"][0]["exp_avg"]
    )
    assert set(back["schedulers"]) == set(ckpt["schedulers"])
    _, again, _ = load_splatfacto_checkpoint(path)
    _assert_same(new, again)
    # the source checkpoint dict was not modified
    assert torch.equal(ckpt["pipeline"]["_model.gauss_params.means"], src.means)


def test_write_drops_mismatched_optimizer_state(example_run, tmp_path):
    ckpt, src, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    sub = src.index(torch.arange(0, src.num, 2))
    path = write_splatfacto_checkpoint(tmp_path / "a.ckpt", ckpt, sub)
    back = torch.load(path, weights_only=True)
    for name in GAUSS_PARAM_NAMES:
        assert back["optimizers"][name]["state"] == {}, name
        assert back["optimizers"][name]["param_groups"]  # kept, so the optimizer still loads
    assert back["pipeline"]["_model.gauss_params.means"].shape == (src.num // 2, 3)


def test_write_errors(example_run, tmp_path):
    ckpt, src, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    with pytest.raises(ValueError, match="SH degree 1"):
        write_splatfacto_checkpoint(tmp_path / "a.ckpt", ckpt, _random_splats(10, 1))
    with pytest.raises(ValueError, match="collides"):
        write_splatfacto_checkpoint(tmp_path / "a.ckpt", ckpt, src, {"gauss_params.means": torch.ones(1)})
    with pytest.raises(ValueError, match="not a valid module attribute path"):
        write_splatfacto_checkpoint(tmp_path / "a.ckpt", ckpt, src, {"bad name": torch.ones(1)})
    with pytest.raises(ValueError, match="'pipeline' state dict"):
        write_splatfacto_checkpoint(tmp_path / "a.ckpt", {"step": 1}, src)
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_extra_buffers_replace_and_drop_prefixes(tmp_path):
    s = _random_splats(5, 1)
    state = {f"_model.gauss_params.{k}": v for k, v in s.as_dict().items()}
    state.update(
        {"_model.cage_lambda": torch.tensor(0.2), "_model.cage_old": torch.ones(3), "_model.x": torch.ones(1)}
    )
    src = {"step": 3, "pipeline": state}
    out = build_checkpoint(src, s, {"cage_lambda": torch.tensor(0.7)})
    assert out["pipeline"]["_model.cage_lambda"].item() == pytest.approx(0.7)
    assert "_model.cage_old" in out["pipeline"]
    out = build_checkpoint(src, s, {"cage_lambda": torch.tensor(0.7)}, drop_prefixes=("cage_",))
    assert "_model.cage_old" not in out["pipeline"] and "_model.x" in out["pipeline"]
    assert out["pipeline"]["_model.cage_lambda"].item() == pytest.approx(0.7)


def test_write_normalises_ddp_prefixes(tmp_path):
    s = _random_splats(5, 1)
    state = {f"_model.module.gauss_params.{k}": v for k, v in s.as_dict().items()}
    state["_model.module.lpips.w"] = torch.ones(2)
    back = build_checkpoint({"step": 3, "pipeline": state}, s)
    assert "_model.lpips.w" in back["pipeline"] and "_model.gauss_params.means" in back["pipeline"]
    assert not any(".module." in k for k in back["pipeline"])


def test_sh0_colours_are_converted_both_ways(tmp_path):
    """splatfacto sh_degree=0 stores logit RGB; Splats hold SH: load and write convert."""
    s = _random_splats(20, 0)
    s = s.replace(features_dc=(torch.rand(20, 3) - 0.5) / 0.28209479177387814 * 0.95)  # colours in (0, 1)
    path = write_splatfacto_checkpoint(tmp_path / "a.ckpt", fresh_checkpoint(s), s)
    raw = torch.load(path, weights_only=True)["pipeline"]["_model.gauss_params.features_dc"]
    rgb = s.features_dc.double() * 0.28209479177387814 + 0.5
    torch.testing.assert_close(torch.sigmoid(raw.double()), rgb, atol=1e-6, rtol=0)
    _, back, _ = load_splatfacto_checkpoint(path)
    torch.testing.assert_close(back.features_dc, s.features_dc, atol=1e-5, rtol=0)


def test_eval_setup_any_run_reads_stock_runs(example_run, monkeypatch):
    """nerfstudio's eval_setup (torch.load without weights_only) refuses a stock splatfacto run's
    numpy scalars on torch >= 2.6; eval_setup_any_run reads it and restores the environment."""
    pytest.importorskip("nerfstudio")
    import pickle

    from nerfstudio.utils.eval_utils import eval_setup

    from cagegs_ns.io.checkpoint import stock_checkpoints_loadable
    from cagegs_ns.ns.config_io import eval_setup_any_run

    monkeypatch.delenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", raising=False)
    monkeypatch.delenv("TORCH_FORCE_WEIGHTS_ONLY_LOAD", raising=False)
    with pytest.raises(pickle.UnpicklingError, match="numpy"):
        eval_setup(example_run, test_mode="inference")
    _, pipeline, ckpt_path, _ = eval_setup_any_run(example_run)
    assert pipeline.model.num_points == 2000 and ckpt_path.is_file()
    assert "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD" not in os.environ
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "0")
    with stock_checkpoints_loadable():
        assert os.environ["TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"] == "1"
    assert os.environ["TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"] == "0"
