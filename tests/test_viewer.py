"""The `cagegs` nerfstudio method: discovery, checkpoint loading, the λ slider, export and the viewer.

Runs on CPU. Cagegs runs are written with `write_run` from the `example_run` fixture (a real stock
splatfacto run, 2,000 Gaussians of SH degree 3); their cage buffers hold a known affine map
x -> A·x + b, so the expected Gaussians at any λ follow in closed form: μ(λ) = λ(Aμ + b) + (1−λ)μ,
Σ(λ) = J(λ) Σ J(λ)ᵀ with J(λ) = λA + (1−λ)I, and the SH colour rotated by the polar rotation of J(λ).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _net import free_port, http_ok, stop_process_group
from _reference import covariance as _covariance
from _reference import polar_rotation as _polar

pytest.importorskip("nerfstudio")

N = 2000
SH_DEGREE = 3
RUN_LAMBDA = 0.75
A = torch.tensor([[1.3, 0.2, -0.1], [0.0, 0.7, 0.25], [0.15, -0.05, 1.1]], dtype=torch.float64)
B = torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64)
BIN = Path(sys.executable).parent


# ---------------------------------------------------------------------- naive references


def _jac(lam: float) -> torch.Tensor:
    return lam * A + (1 - lam) * torch.eye(3, dtype=torch.float64)


def _sh(coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Degrees 1..3 part of an SH colour, coeffs [N, 15, 3], dirs [N, S, 3] -> [N, S, 3]."""
    from gsplat.cuda._torch_impl import _eval_sh_bases_fast

    return _eval_sh_bases_fast(16, dirs.double())[..., 1:] @ coeffs.double()


def _expected(src: dict[str, torch.Tensor], lam: float) -> dict[str, torch.Tensor]:
    """Expected means, covariances and (a function of) SH at λ for the affine test map."""
    mu = src["means"].double()
    return {
        "means": lam * (mu @ A.T + B) + (1 - lam) * mu,
        "cov": _jac(lam) @ _covariance(src["quats"], src["scales"]) @ _jac(lam).T,
        "rot": _polar(_jac(lam)),
    }


def _assert_at_lambda(model, src: dict[str, torch.Tensor], lam: float, cov_rtol: float = 1e-6) -> None:
    exp = _expected(src, lam)
    torch.testing.assert_close(model.means.double(), exp["means"], atol=1e-5, rtol=1e-5)
    cov = _covariance(model.quats.detach(), model.scales.detach())
    scale = exp["cov"].abs().amax(dim=(1, 2), keepdim=True)  # per-Gaussian size of the covariance
    torch.testing.assert_close(cov / scale, exp["cov"] / scale, atol=cov_rtol, rtol=0)
    torch.testing.assert_close(
        torch.linalg.norm(model.quats.detach(), dim=-1), torch.ones(N), atol=1e-5, rtol=0
    )
    gen = torch.Generator().manual_seed(1)
    dirs = torch.nn.functional.normalize(torch.randn(N, 5, 3, generator=gen, dtype=torch.float64), dim=-1)
    rotated_dirs = dirs @ exp["rot"].T
    torch.testing.assert_close(
        _sh(model.features_rest.detach(), rotated_dirs), _sh(src["features_rest"], dirs), atol=1e-4, rtol=1e-4
    )
    # opacities and features_dc never change
    torch.testing.assert_close(model.opacities.detach(), src["opacities"])
    torch.testing.assert_close(model.features_dc.detach(), src["features_dc"])


# ---------------------------------------------------------------------- fixtures

CAGE_VERTS = torch.tensor(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
    dtype=torch.float32,
)
CAGE_FACES = torch.tensor(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4]]
    + [[2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [0, 4, 7], [0, 7, 3]],
    dtype=torch.int64,
)


@pytest.fixture(scope="module")
def cage_run(example_run, tmp_path_factory):
    """Two cagegs runs made from the example splatfacto run with `write_run`.

    The first holds the affine test map in its `cage_*` buffers and the Gaussians at λ = RUN_LAMBDA;
    the second is a cagegs run without cage buffers. Returns (cage config, source Gaussians dict,
    cage checkpoint's pipeline state, plain config).
    """
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.ns.run_writer import write_run
    from cagegs_ns.ops.deform import deform_at_lambda

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    assert splats.num == N and splats.sh_degree == SH_DEGREE
    src = splats.as_dict()
    deformed = (src["means"].double() @ A.T + B).float()
    jac = A.float().expand(N, 3, 3).clone()
    at_run = deform_at_lambda(RUN_LAMBDA, splats, deformed, jac)
    buffers = {
        "cage_source_means": src["means"],
        "cage_deformed_means": deformed,
        "cage_jacobian": jac,
        "cage_source_quats": src["quats"],
        "cage_source_scales": src["scales"],
        "cage_source_features_rest": src["features_rest"],
        "cage_source_verts": CAGE_VERTS,
        "cage_deformed_verts": (CAGE_VERTS.double() @ A.T + B).float(),
        "cage_faces": CAGE_FACES,
        "cage_lambda": torch.tensor(RUN_LAMBDA),
    }
    out = tmp_path_factory.mktemp("cage_runs") / "outputs"
    cage_config = write_run(
        example_run,
        out,
        "scene",
        at_run,
        timestamp="2025-01-01_000000",
        extra_buffers=buffers,
        files={"cage_source.obj": "# test cage\n"},
        interpolation=RUN_LAMBDA,
    )
    plain_config = write_run(example_run, out, "scene", splats, timestamp="2025-01-01_000001")
    state = torch.load(find_latest_checkpoint(cage_config), map_location="cpu")["pipeline"]
    return cage_config, src, state, plain_config


def _load(config_path: Path):
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(config_path, test_mode="inference")
    return pipeline


def _env() -> dict[str, str]:
    return {**os.environ, "CUDA_VISIBLE_DEVICES": ""}


# ---------------------------------------------------------------------- tests


def test_method_is_discovered():
    from nerfstudio.plugins.registry import discover_methods

    from cagegs_ns.ns.method import cagegs_method
    from cagegs_ns.ns.model import CageGSModel, CageGSModelConfig

    methods, descriptions = discover_methods()
    assert "cagegs" in methods and descriptions["cagegs"]
    config = methods["cagegs"]
    assert isinstance(config.pipeline.model, CageGSModelConfig)
    assert config.pipeline.model._target is CageGSModel
    assert cagegs_method.config.method_name == "cagegs"
    # mirrors splatfacto: same optimizers and datamanager
    from nerfstudio.configs.method_configs import all_methods, method_configs

    assert all_methods["cagegs"] is cagegs_method.config
    assert set(config.optimizers) == set(method_configs["splatfacto"].optimizers)
    assert type(config.pipeline.datamanager) is type(method_configs["splatfacto"].pipeline.datamanager)


@pytest.mark.slow
def test_method_module_imported_first_registers_itself():
    """Importing cagegs_ns.ns.method before nerfstudio's method_configs (the entry point re-enters it)."""
    code = (
        "import cagegs_ns.ns.method as m\n"
        "from nerfstudio.configs.method_configs import all_methods\n"
        "assert all_methods['cagegs'] is m.cagegs_method.config\n"
        "assert type(all_methods['cagegs'].pipeline.model).__name__ == 'CageGSModelConfig'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120, env=_env())


@pytest.mark.slow
def test_ns_train_help_lists_cagegs(alexnet_stub):
    out = subprocess.run(
        [str(BIN / "ns-train"), "--help"], env=_env(), capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "cagegs" in out.stdout


def test_eval_setup_loads_checkpoint_as_is(cage_run):
    from cagegs_ns.ns.model import CageGSModel

    config_path, _, state, _ = cage_run
    model = _load(config_path).model
    assert isinstance(model, CageGSModel) and model.has_cage
    for name in ("means", "quats", "scales", "features_dc", "features_rest", "opacities"):
        torch.testing.assert_close(model.gauss_params[name].detach(), state[f"_model.gauss_params.{name}"])
    assert model.cage_faces.dtype == torch.int64 and model.cage_faces.shape == (12, 3)
    assert model.interpolation == pytest.approx(RUN_LAMBDA)
    assert model.lambda_slider.default_value == pytest.approx(RUN_LAMBDA)
    assert model.lambda_slider.visible and not model.lambda_slider.disabled
    assert (model.lambda_slider.min, model.lambda_slider.max, model.lambda_slider.step) == (-0.5, 1.5, 0.01)


def test_slider_gives_source_deformed_and_halfway(cage_run):
    config_path, src, _, _ = cage_run
    model = _load(config_path).model
    for lam in (0.0, 1.0, 0.5):
        model.set_interpolation(lam)
        assert model.interpolation == lam
        _assert_at_lambda(model, src, lam)
    # the way the viewer drives it: set the element's value, then call its hook with the element
    slider = model.lambda_slider
    for lam in (1.0, -0.25):
        slider.value = lam
        slider.cb_hook(slider)
        _assert_at_lambda(model, src, lam)
    torch.testing.assert_close(model.cage_verts_at(0.0), model.cage_source_verts)
    torch.testing.assert_close(model.cage_verts_at(1.0), model.cage_deformed_verts)
    with pytest.raises(ValueError, match="must be finite"):
        model.set_interpolation(float("nan"))


def test_inconsistent_cage_buffers_raise(cage_run):
    config_path, _, _, _ = cage_run
    model = _load(config_path).model
    state = model.state_dict()
    state["cage_jacobian"] = state["cage_jacobian"][:, 0]
    with pytest.raises(ValueError, match="checkpoint buffer cage_jacobian has shape"):
        model.load_state_dict(state)


def test_checkpoint_load_leaves_the_callers_state_dict_alone(cage_run):
    """Loading reads the caller's dict only: a plain splatfacto state (no `cage_*` keys) loads strict
    and keeps its keys; a cagegs state keeps its keys and tensors, and the selection buffers come and
    go with the checkpoint."""
    config_path, _, _, _ = cage_run
    model = _load(config_path).model
    state = {k: v.clone() for k, v in model.state_dict().items()}
    state["cage_obb_center"] = torch.tensor([0.1, 0.2, 0.3])
    keys, ids = list(state), {k: id(v) for k, v in state.items()}
    model.load_state_dict(state)
    assert list(state) == keys and {k: id(v) for k, v in state.items()} == ids
    assert model.has_cage and set(model.selection_box) == {"center"}
    torch.testing.assert_close(model.selection_box["center"], torch.tensor([0.1, 0.2, 0.3]))
    plain = {k: v for k, v in state.items() if not k.startswith("cage_")}
    keys = list(plain)
    model.load_state_dict(plain)  # strict
    assert list(plain) == keys
    assert not model.has_cage and model.selection_box is None and "cage_obb_center" not in model.state_dict()
    assert model.cage_source_means.shape == (0, 3) and not model.lambda_slider.visible


def test_slider_fast_float32_path(cage_run):
    config_path, src, _, _ = cage_run
    model = _load(config_path).model
    model.config.slider_precision = "float32"
    for lam in (0.0, 1.0, 0.5):
        model.set_interpolation(lam)
        _assert_at_lambda(model, src, lam, cov_rtol=1e-5)
    assert model.lam_state.graph is None  # CUDA graphs are for CUDA only


def test_slider_falls_back_to_eager_when_capture_fails(cage_run, monkeypatch, capsys):
    """A CUDA graph that cannot be captured leaves the slider working eagerly, with one warning."""
    import cagegs_ns.ops.deform as deform_ops

    config_path, src, _, _ = cage_run
    model = _load(config_path).model
    model.config.slider_precision = "float32"
    calls = []

    def refuse(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("capture refused")

    from cagegs_ns.cage.lambda_state import LambdaState

    monkeypatch.setattr(LambdaState, "graph_wanted", lambda self, *args: True)
    monkeypatch.setattr(deform_ops, "FastDeformGraph", refuse)
    for lam in (0.5, 1.0):
        model.set_interpolation(lam)
        _assert_at_lambda(model, src, lam, cov_rtol=1e-5)
    assert len(calls) == 1 and model.lam_state.graph_failed and model.lam_state.graph is None
    assert "CUDA graph capture failed (RuntimeError: capture refused)" in capsys.readouterr().out


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_slider_replays_a_cuda_graph(cage_run):
    """On CUDA the float32 λ update is captured once and replayed; same Gaussians as the eager
    update, and a reload (new buffers) captures again."""
    config_path, src, _, _ = cage_run
    model = _load(config_path).model.to("cuda")
    model.config.slider_precision = "float32"
    eager = {}
    model.config.slider_cuda_graph = False
    for lam in (0.3, 1.2):
        model.set_interpolation(lam)
        eager[lam] = {k: v.detach().clone() for k, v in model.gauss_params.items()}
    assert model.lam_state.graph is None
    model.config.slider_cuda_graph = True
    for lam in (0.3, 1.2, 0.3):
        model.set_interpolation(lam)
        for name, value in eager[lam].items():
            assert torch.allclose(model.gauss_params[name], value, rtol=0, atol=1e-6), (lam, name)
    first = model.lam_state.graph
    assert first is not None
    model.load_state_dict({k: v.clone() for k, v in model.state_dict().items()})
    model.set_interpolation(0.3)
    assert model.lam_state.graph is not None and model.lam_state.graph is not first
    for name, value in eager[0.3].items():
        assert torch.allclose(model.gauss_params[name], value, rtol=0, atol=1e-6), name


@pytest.mark.parametrize("fast", [False, True])
def test_slider_keeps_sh_of_runs_written_without_sh_rotation(cage_run, example_run, tmp_path, fast):
    """A run written with rotate_sh=False (`--no-rotate-sh`, `--covariance keep`) records it in its
    model config, and the slider then moves centres and covariances but leaves the SH as they are."""
    import yaml

    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.ns.run_writer import write_run

    _, _, state, _ = cage_run
    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    buffers = {k[len("_model.") :]: v for k, v in state.items() if k.startswith("_model.cage_")}
    config = write_run(
        example_run, tmp_path / "o", "scene", splats, timestamp="t", extra_buffers=buffers,
        interpolation=RUN_LAMBDA, rotate_sh=False,
    )  # fmt: skip
    assert "rotate_sh: false" in config.read_text()
    yaml.load(config.read_text(), Loader=yaml.Loader)  # still a loadable config
    model = _load(config).model
    assert model.config.rotate_sh is False
    model.config.slider_precision = "float32" if fast else "float64"
    src_rest = model.cage_source_features_rest.clone()
    model.set_interpolation(0.5)
    exp = _expected({k: v for k, v in splats.as_dict().items()}, 0.5)
    torch.testing.assert_close(model.means.double(), exp["means"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(model.features_rest.detach(), src_rest)
    model.config.rotate_sh = True  # the same model with rotation on does change them
    model.set_interpolation(0.25)
    assert (model.features_rest.detach() - src_rest).abs().max() > 1e-3


def test_runs_written_with_lambda_in_their_config_still_open(cage_run):
    """Older runs also stored λ as the model config's `interpolation`: they open with the λ of their
    `cage_lambda` buffer, and a run written from them no longer carries the field."""
    import re

    from cagegs_ns.ns.config_io import edit_output_config

    config_path, src, _, _ = cage_run
    text = config_path.read_text()
    assert "interpolation" not in text
    model_target = r"(?m)^( +)(_target: !!python/name:cagegs_ns\.ns\.model\.CageGSModel\b.*)$"
    old_text, count = re.subn(model_target, r"\1\2\n\1interpolation: 0.25", text)
    assert count == 1
    old = config_path.with_name("config_old.yml")
    old.write_text(old_text)
    try:
        model = _load(old).model
    finally:
        old.unlink()
    assert model.config.interpolation == 0.25  # read back as a plain attribute, and ignored
    assert model.interpolation == pytest.approx(RUN_LAMBDA)
    _assert_at_lambda(model, src, RUN_LAMBDA)
    assert "interpolation" not in edit_output_config(old_text, "/tmp/out", "scene", "cagegs", "t0", None)


def test_plain_splatfacto_checkpoint_loads_with_cage_controls_hidden(cage_run):
    _, src, _, plain_path = cage_run
    model = _load(plain_path).model
    assert not model.has_cage
    torch.testing.assert_close(model.means.detach(), src["means"])
    assert not model.lambda_slider.visible and model.lambda_slider.disabled
    assert not model.write_run_button.visible
    model.lambda_slider.cb_hook(model.lambda_slider)  # a stray callback is a no-op
    with pytest.raises(ValueError, match="no cage_\\* buffers"):
        model.set_interpolation(0.5)


def test_viewer_installs_controls_draws_cages_and_writes_run(cage_run, tmp_path):
    """nerfstudio's Viewer, in process on loopback: GUI elements, wireframes, slider and button."""
    from nerfstudio.viewer.viewer import Viewer

    config_path, src, _, _ = cage_run
    from nerfstudio.utils.eval_utils import eval_setup

    config, pipeline, _, _ = eval_setup(config_path, test_mode="test")
    model = pipeline.model
    config.viewer.websocket_host = "127.0.0.1"
    config.viewer.websocket_port = free_port()
    viewer = Viewer(
        config.viewer,
        log_filename=config.get_base_dir() / config.viewer.relative_log_filename,
        datapath=pipeline.datamanager.get_datapath(),
        pipeline=pipeline,
        train_lock=threading.Lock(),
    )
    try:
        installed = {element.name for _, element in viewer.viewer_elements}
        assert {"Deformation λ", "Show cages", "Write run at current λ"} <= installed
        assert model.viewer_control.viser_server is viewer.viser_server
        assert model.run_dir == config.get_base_dir()
        assert set(model._cage_nodes) == {"/cagegs/source_cage", "/cagegs/deformed_cage"}
        # moving the slider in the GUI runs the (lock-wrapped) callback on viser's thread pool
        model.lambda_slider.gui_handle.value = 0.0
        deadline = time.time() + 20
        while model.interpolation != 0.0 and time.time() < deadline:
            time.sleep(0.05)
        _assert_at_lambda(model, src, 0.0)
        model.show_cages_checkbox.gui_handle.value = False
        deadline = time.time() + 20
        while model._cage_nodes and time.time() < deadline:
            time.sleep(0.05)
        assert not model._cage_nodes
        # "Write run at current λ" writes a sibling run that loads at that λ
        model.set_interpolation(0.5)
        before = set(config.get_base_dir().parent.iterdir())
        model.write_run_button.cb_hook(model.write_run_button)
        (new_run,) = set(config.get_base_dir().parent.iterdir()) - before
        assert not new_run.name.startswith(".")
        assert (new_run / "cage_source.obj").read_text() == "# test cage\n"
        reloaded = _load(new_run / "config.yml").model
        assert reloaded.interpolation == pytest.approx(0.5)
        assert "interpolation" not in (new_run / "config.yml").read_text()  # λ is stored once
        _assert_at_lambda(reloaded, src, 0.5)
        reloaded.set_interpolation(1.0)  # the cage buffers travel with the new run
        _assert_at_lambda(reloaded, src, 1.0)
        shutil.rmtree(new_run)
    finally:
        viewer.viser_server.stop()


def test_ns_export_gaussian_splat_equals_checkpoint(cage_run, tmp_path):
    from plyfile import PlyData

    config_path, _, state, _ = cage_run
    out = subprocess.run(
        [
            str(BIN / "ns-export"),
            "gaussian-splat",
            "--load-config",
            str(config_path),
            "--output-dir",
            str(tmp_path),
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    v = PlyData.read(str(tmp_path / "splat.ply"))["vertex"]
    assert v.count == N

    def cols(prefix: str, count: int) -> np.ndarray:
        return np.stack([np.asarray(v[f"{prefix}{i}"]) for i in range(count)], axis=1)

    gp = {k[len("_model.gauss_params.") :]: t.numpy() for k, t in state.items() if "gauss_params" in k}
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], axis=1), gp["means"])
    np.testing.assert_array_equal(cols("f_dc_", 3), gp["features_dc"])
    np.testing.assert_array_equal(cols("f_rest_", 45), gp["features_rest"].transpose(0, 2, 1).reshape(N, -1))
    np.testing.assert_array_equal(np.asarray(v["opacity"])[:, None], gp["opacities"])
    np.testing.assert_array_equal(cols("scale_", 3), gp["scales"])
    np.testing.assert_array_equal(cols("rot_", 4), gp["quats"])


@pytest.mark.slow
def test_ns_viewer_starts_and_answers_on_its_port(cage_run, tmp_path):
    config_path, _, _, _ = cage_run
    port = free_port()
    log = open(tmp_path / "viewer.log", "wb")
    proc = subprocess.Popen(
        [str(BIN / "ns-viewer"), "--load-config", str(config_path)]
        + ["--viewer.websocket-port", str(port), "--viewer.websocket-host", "127.0.0.1"],
        env=_env(),
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 90
        ok = False
        while time.time() < deadline and proc.poll() is None:
            if http_ok(port):
                ok = True
                break
            time.sleep(0.5)
        assert ok, (tmp_path / "viewer.log").read_text(errors="replace")[-3000:]
    finally:
        stop_process_group(proc)
        log.close()
