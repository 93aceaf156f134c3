"""Live cage editing in the `cagegs` viewer model: exact edits, undo/reset, folds, frozen Gaussians,
the selection box, concurrent updates and the in-process viewer scene. CPU.

The runs are written by `ns-cage-deform --source-cage/--deformed-cage` from the `example_run` fixture
(a real splatfacto run, 2,000 Gaussians of SH degree 3); the reference for any edited cage is the
float64 deformation of the source Gaussians by that cage (`compute_deformation` + `apply_deformation`,
what `ns-cage-deform` runs).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("nerfstudio")

from cagegs_ns.cage.template import icosphere  # noqa: E402
from cagegs_ns.io.mesh import read_cage, write_obj  # noqa: E402
from cagegs_ns.types import Cage  # noqa: E402


def _source_cage(means: torch.Tensor, scale: float = 1.5) -> Cage:
    lo, hi = means.double().amin(0), means.double().amax(0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    c = icosphere(42)
    return Cage(c.verts.double() * half * scale * 1.2 + centre, c.faces)


def _bent(cage: Cage, amount: float = 0.25, seed: int = 3) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    diag = float((cage.verts.amax(0) - cage.verts.amin(0)).norm())
    return cage.verts + amount * diag * 0.1 * torch.randn(
        cage.verts.shape, generator=gen, dtype=torch.float64
    )


def _deform_cli(example_run: Path, src: Path, dst: Path, out: Path, *extra: str) -> Path:
    cmd = [sys.executable, "-m", "cagegs_ns.cli.deform", "--load-config", str(example_run)]
    cmd += ["--source-cage", str(src), "--deformed-cage", str(dst), "--output-dir", str(out)]
    cmd += ["--device", "cpu", "--timestamp", "run", "--no-report-png", *extra]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    (config,) = out.rglob("config.yml")
    return config


@pytest.fixture(scope="module")
def manual_run(example_run, tmp_path_factory):
    """A cagegs run of the example Gaussians by a manual cage pair; and one whose source cage leaves
    some Gaussians outside (written with --outside keep). Returns (config, config_keep, source cage,
    deformed cage, source splats)."""
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    root = tmp_path_factory.mktemp("edit_runs")
    cage_s = _source_cage(splats.means)
    cage_d = Cage(_bent(cage_s), cage_s.faces)
    write_obj(root / "src.obj", cage_s.verts, cage_s.faces)
    write_obj(root / "dst.obj", cage_d.verts, cage_d.faces)
    config = _deform_cli(example_run, root / "src.obj", root / "dst.obj", root / "a")
    small = _source_cage(splats.means, scale=0.55)
    write_obj(root / "src_small.obj", small.verts, small.faces)
    write_obj(root / "dst_small.obj", _bent(small), small.faces)
    config_keep = _deform_cli(
        example_run, root / "src_small.obj", root / "dst_small.obj", root / "b", "--outside", "keep"
    )
    return config, config_keep, read_cage(root / "src.obj"), read_cage(root / "dst.obj"), splats


def _load(config_path: Path):
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(config_path, test_mode="inference")
    return pipeline.model


def _cov(quats: torch.Tensor, log_scales: torch.Tensor) -> torch.Tensor:
    from cagegs_ns.ops.covariance import quat_to_rotmat

    rot = quat_to_rotmat(torch.nn.functional.normalize(quats.double(), dim=-1))
    return rot @ torch.diag_embed(torch.exp(2 * log_scales.double())) @ rot.transpose(1, 2)


def _settle(model) -> None:
    assert model.wait_updates()
    assert model._updates.last_error is None, repr(model._updates.last_error)


def _reference(splats, cage_s: Cage, verts: torch.Tensor, lam: float = 1.0, outside: str = "deform"):
    from cagegs_ns.ops.deform import DeformSettings, apply_deformation, compute_deformation

    settings = DeformSettings(outside=outside)
    field = compute_deformation(splats.means, cage_s, Cage(verts.double(), cage_s.faces), settings)
    return apply_deformation(splats, field, lam, settings)[0], field


def _assert_model_is(model, ref, atol: float = 2e-5) -> None:
    for name in ("means", "quats", "scales", "features_rest"):
        got, exp = model.gauss_params[name].detach(), getattr(ref, name)
        if name == "quats":  # q and −q are the same rotation
            got = got * torch.sign((got * exp).sum(-1, keepdim=True))
        torch.testing.assert_close(got, exp, atol=atol, rtol=1e-4, msg=name)


def test_edit_starts_from_the_run_cage_and_is_exact(manual_run):
    config, _, cage_s, cage_d, splats = manual_run
    model = _load(config)
    editor = model.editor
    np.testing.assert_allclose(editor.session.verts, cage_d.verts.numpy(), atol=1e-6)
    assert editor.frozen_count == 0
    torch.testing.assert_close(model.cage_source_verts.double(), cage_s.verts, atol=1e-6, rtol=0)
    # a new cage: the Gaussians are those ns-cage-deform computes for it
    target = _bent(cage_s, amount=0.4, seed=11)
    model.set_cage(target)
    _settle(model)
    ref, field = _reference(splats, cage_s, target)
    _assert_model_is(model, ref)
    torch.testing.assert_close(model.cage_deformed_means.double(), field.deformed_means, atol=1e-5, rtol=0)
    torch.testing.assert_close(model.cage_jacobian.double(), field.jacobian, atol=1e-4, rtol=0)
    torch.testing.assert_close(model.cage_deformed_verts.double(), target, atol=1e-6, rtol=0)
    # λ keeps working on the edited deformation
    model.lambda_slider.value = 0.5
    model.lambda_slider.cb_hook(model.lambda_slider)
    _assert_model_is(model, _reference(splats, cage_s, target, lam=0.5)[0])


def test_select_move_undo_reset(manual_run):
    config, _, cage_s, cage_d, splats = manual_run
    model = _load(config)
    before = {k: v.detach().clone() for k, v in model.gauss_params.items()}
    sel = model.edit_select([0, 1])
    assert sel == [0, 1] and model.selection_text.value == "0, 1"
    model.edit_move([0.3, 0.0, -0.1])
    _settle(model)
    moved = cage_d.verts.clone()
    moved[[0, 1]] += torch.tensor([0.3, 0.0, -0.1], dtype=torch.float64)
    torch.testing.assert_close(model.cage_deformed_verts.double(), moved, atol=1e-6, rtol=0)
    _assert_model_is(model, _reference(splats, cage_s, moved)[0])
    assert not torch.equal(model.means.detach(), before["means"])
    model.edit_undo()
    _settle(model)
    torch.testing.assert_close(model.cage_deformed_verts.double(), cage_d.verts, atol=1e-6, rtol=0)
    for name, value in before.items():
        torch.testing.assert_close(model.gauss_params[name].detach(), value, atol=2e-5, rtol=1e-4)
    model.edit_move([0.0, 0.2, 0.0])
    model.edit_reset()
    _settle(model)
    for name, value in before.items():
        torch.testing.assert_close(model.gauss_params[name].detach(), value, atol=2e-5, rtol=1e-4)
    # the GUI way: typed selection, the move vector and the button
    model.selection_text.value = "2; 5"
    model.selection_text.cb_hook(model.selection_text)
    assert model.editor.session.selection == [2, 5]
    model.move_by_vec3.value = (0.0, 0.0, 0.25)
    model.move_button.cb_hook(model.move_button)
    assert model.cage_deformed_verts[5, 2] == pytest.approx(float(cage_d.verts[5, 2]) + 0.25, abs=1e-5)


def test_click_selects_within_radius_and_drag_follows_gizmo(manual_run):
    config, _, cage_s, cage_d, splats = manual_run
    model = _load(config)
    model.select_radius_number.value = 0.0
    assert model.edit_click(3) == [3]
    model.select_radius_number.value = 1e9
    assert model.edit_click(3) == list(range(42))
    model.select_radius_number.value = 0.0
    model.edit_select([])
    model.add_to_selection_checkbox.value = True
    model.edit_click(3)
    assert model.edit_click(7) == [3, 7] and model.edit_click(3) == [7]
    pivot = model.editor.session.pivot()
    for dx in (0.1, 0.2, 0.35):
        model.edit_drag(pivot + [dx, 0, 0])
    _settle(model)
    assert model.cage_deformed_verts[7, 0] == pytest.approx(float(cage_d.verts[7, 0]) + 0.35, abs=1e-5)
    moved = cage_d.verts.clone()
    moved[7, 0] += 0.35
    _assert_model_is(model, _reference(splats, cage_s, moved)[0])


def test_folding_edit_is_reported_and_not_written_silently(manual_run, tmp_path):
    config, _, cage_s, cage_d, _ = manual_run
    model = _load(config)
    model.run_dir = config.parent
    model.edit_select([4])
    centre = cage_s.verts.mean(0)
    model.edit_move((2.5 * (centre - cage_d.verts[4])).tolist())  # through the cage to the far side
    _settle(model)
    assert model.editor.folds > 0 and 4 in model.editor.fold_verts
    assert "FOLDED" in model.status_text.value
    before = set(config.parent.parent.iterdir())
    model.write_run_button.cb_hook(model.write_run_button)
    assert set(config.parent.parent.iterdir()) == before  # refused
    assert "not written" in model.status_text.value
    model.allow_folds_checkbox.value = True
    model.write_run_button.cb_hook(model.write_run_button)
    (new_run,) = set(config.parent.parent.iterdir()) - before
    reloaded = _load(new_run / "config.yml")
    torch.testing.assert_close(reloaded.cage_deformed_verts, model.cage_deformed_verts)
    torch.testing.assert_close(reloaded.means, model.means)
    assert (
        read_cage(new_run / "cage_deformed.obj").verts.float().allclose(model.cage_deformed_verts, atol=1e-6)
    )
    model.edit_undo()
    _settle(model)
    assert model.editor.folds == 0 and "no folds" in model.status_text.value


def test_save_cage_writes_obj_for_deformed_cage(manual_run, tmp_path):
    config, _, cage_s, _, _ = manual_run
    model = _load(config)
    model.edit_select([9])
    model.edit_move([0.1, 0.1, 0.1])
    _settle(model)
    path = model.save_cage(tmp_path / "edited.obj")
    cage = read_cage(path)
    torch.testing.assert_close(cage.verts.float(), model.cage_deformed_verts, atol=1e-6, rtol=0)
    assert torch.equal(cage.faces, cage_s.faces)


def test_gaussians_the_run_kept_stay_fixed(manual_run):
    _, config_keep, _, _, splats = manual_run
    model = _load(config_keep)
    eye = torch.eye(3)
    kept = (model.cage_deformed_means == model.cage_source_means).all(-1) & (model.cage_jacobian == eye).all(
        -1
    ).all(-1)
    assert 0 < int(kept.sum()) < splats.num
    assert model.editor.frozen_count == int(kept.sum())
    model.edit_select(list(range(0, 42, 2)))
    model.edit_move([0.2, -0.1, 0.15])
    _settle(model)
    assert torch.equal(model.cage_deformed_means[kept], model.cage_source_means[kept])
    assert torch.equal(model.cage_jacobian[kept], eye.expand(int(kept.sum()), 3, 3))
    torch.testing.assert_close(model.means[kept].detach(), splats.means[kept])
    cov = _cov(
        model.quats.detach(), model.scales.detach()
    )  # J = I: the same covariance (SVD may order axes anew)
    torch.testing.assert_close(cov[kept], _cov(splats.quats, splats.scales)[kept], atol=1e-6, rtol=1e-4)
    assert (model.means[~kept].detach() - splats.means[~kept]).abs().max() > 1e-3


def test_selection_box_buffers_load_travel_and_are_drawn(manual_run, tmp_path):
    """A run with the optional cage_obb_* buffers: loads, keeps them in a written run, draws the box."""
    from nerfstudio.utils.eval_utils import eval_setup
    from nerfstudio.viewer.viewer import Viewer

    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.ns.run_writer import write_run

    config, _, _, _, _ = manual_run
    ckpt, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config))
    buffers = {k[len("_model.") :]: v for k, v in ckpt["pipeline"].items() if k.startswith("_model.cage_")}
    box = {"center": torch.tensor([0.1, 0.0, -0.1]), "rotation": torch.tensor([0.1, 0.2, 0.3])}
    box["scale"] = torch.tensor([1.0, 2.0, 0.5])
    buffers.update({f"cage_obb_{k}": v for k, v in box.items()})
    written_config = write_run(
        config,
        tmp_path / "outputs",
        "example",
        splats,
        timestamp="box",
        extra_buffers=buffers,
        interpolation=1.0,
    )
    run = written_config.parent
    cfg, pipeline, _, _ = eval_setup(run / "config.yml", test_mode="test")
    model = pipeline.model
    assert set(model.selection_box) == {"center", "rotation", "scale"}
    torch.testing.assert_close(model.cage_obb_scale, box["scale"])
    written = model.write_run_at_current_lambda(run)
    again = _load(written)
    torch.testing.assert_close(again.cage_obb_rotation, box["rotation"])
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg.viewer.websocket_host, cfg.viewer.websocket_port = "127.0.0.1", port
    viewer = Viewer(
        cfg.viewer, log_filename=run / "viewer_log_filename.txt",
        datapath=pipeline.datamanager.get_datapath(), pipeline=pipeline, train_lock=threading.Lock(),
    )  # fmt: skip
    try:
        assert model._scene is not None and model._scene._box is not None
        installed = {element.name for _, element in viewer.viewer_elements}
        assert {"Edit cage", "Select radius", "Undo edit", "Reset cage", "Save cage (OBJ)"} <= installed
        # turning editing on draws one handle per vertex; a click on a handle selects; the gizmo drags
        model.edit_checkbox.gui_handle.value = True
        deadline = time.time() + 20
        while len(model._scene._handles) < 42 and time.time() < deadline:
            time.sleep(0.05)
        assert len(model._scene._handles) == 42 and model.interpolation == 1.0
        model._scene.on_click(6)
        assert model.editor.session.selection == [6] and model._scene._gizmo is not None
        start = model.cage_deformed_verts[6].clone()
        pivot = model.editor.session.pivot()
        model._scene.on_drag(pivot + np.array([0.0, 0.3, 0.0]), np.array([1.0, 0, 0, 0]))
        _settle(model)
        assert float(model.cage_deformed_verts[6, 1] - start[1]) == pytest.approx(0.3, abs=1e-5)
        assert model._scene._handles[6].position[1] == pytest.approx(
            float(model.cage_deformed_verts[6, 1]) * 10
        )
        # a folding drag: the offending vertex's handle turns red and the status says so
        from cagegs_ns.ns.editor import FOLD_COLOR, SELECTED_COLOR

        assert model._scene._colors[6] == SELECTED_COLOR
        centre = model.cage_source_verts.double().mean(0).cpu().numpy()
        model._scene.on_drag(pivot + 2.5 * (centre - pivot), np.array([1.0, 0, 0, 0]))
        _settle(model)
        assert model.editor.folds > 0 and 6 in model.editor.fold_verts
        assert model._scene._colors[6] == FOLD_COLOR and "FOLDED" in model.status_text.value
    finally:
        viewer.viser_server.stop()


def test_burst_of_concurrent_gui_updates_ends_in_the_last_state(manual_run):
    """Slider moves and cage drags from many threads at once: serialised, coalesced, and the final
    state equals one update to the last values."""
    config, _, cage_s, cage_d, splats = manual_run
    model = _load(config)
    model.edit_select([1, 8])
    pivot = model.editor.session.pivot()
    calls = []
    original = model.set_interpolation

    def counting(lam):
        calls.append(lam)
        original(lam)

    model.set_interpolation = counting  # type: ignore[method-assign]
    barrier = threading.Barrier(6)

    def slider(k):
        barrier.wait()
        for i in range(10):
            model.lambda_slider.value = 0.1 * k + 0.01 * i
            model.lambda_slider.cb_hook(model.lambda_slider)

    def drag(k):
        barrier.wait()
        for i in range(10):
            model.edit_drag(pivot + [0.01 * i * k, 0, 0])

    threads = [threading.Thread(target=slider, args=(k,)) for k in range(3)]
    threads += [threading.Thread(target=drag, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    _settle(model)
    model.lambda_slider.value = 0.8
    model.lambda_slider.cb_hook(model.lambda_slider)
    model.edit_drag(pivot + [0.05, 0.02, 0])
    _settle(model)
    assert len(calls) < 61
    final = cage_d.verts.clone()
    final[[1, 8]] += torch.tensor([0.05, 0.02, 0.0], dtype=torch.float64)
    torch.testing.assert_close(model.cage_deformed_verts.double(), final, atol=1e-6, rtol=0)
    assert model.interpolation == pytest.approx(0.8)
    _assert_model_is(model, _reference(splats, cage_s, final, lam=0.8)[0])


def test_cpu_preview_renders_points_and_changes_with_edits(manual_run):
    from nerfstudio.cameras.cameras import Cameras

    config, _, _, _, _ = manual_run
    model = _load(config)
    model.eval()
    model.cpu_preview = True  # what the viewer sets up (elsewhere a CPU render fails as in splatfacto)
    c2w = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4.0]])[None]
    cam = Cameras(camera_to_worlds=c2w, fx=200.0, fy=200.0, cx=100.0, cy=80.0, width=200, height=160)
    out = model.get_outputs_for_camera(cam)
    assert out["rgb"].shape == (160, 200, 3)
    hit = out["accumulation"][..., 0] > 0
    assert 100 < int(hit.sum()) <= 2000
    model.edit_select(list(range(42)))
    model.edit_move([0.5, 0.0, 0.0])
    _settle(model)
    out2 = model.get_outputs_for_camera(cam)
    assert not torch.equal(out["rgb"], out2["rgb"])
