"""`ns-cage-animate`: keyframed cages, the PLY sequence, and the video plumbing (CPU; CUDA video
skipped without a GPU).

Frame 0 at λ = 0 must be the source Gaussians, a λ = 1 keyframe the run itself, and a cage keyframe
what `ns-cage-deform --source-cage/--deformed-cage` writes for that cage.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("nerfstudio")

from cagegs_ns.cage.animate import cage_at, frame_times, parse_keyframe, sort_keyframes  # noqa: E402
from cagegs_ns.cage.template import icosphere  # noqa: E402
from cagegs_ns.io.mesh import read_cage, write_obj  # noqa: E402
from cagegs_ns.io.ply import read_gaussian_ply  # noqa: E402
from cagegs_ns.types import Cage  # noqa: E402


def _source_cage(means: torch.Tensor) -> Cage:
    lo, hi = means.double().amin(0), means.double().amax(0)
    c = icosphere(42)
    return Cage(c.verts.double() * (hi - lo) / 2 * 1.8 + (lo + hi) / 2, c.faces)


def _bent(cage: Cage, amount: float, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    diag = float((cage.verts.amax(0) - cage.verts.amin(0)).norm())
    return cage.verts + amount * diag * 0.1 * torch.randn(
        cage.verts.shape, generator=gen, dtype=torch.float64
    )


def _env() -> dict:
    return {**os.environ, "CUDA_VISIBLE_DEVICES": "", "OMP_NUM_THREADS": "1"}


def _deform_cli(example_run: Path, src: Path, dst: Path, out: Path) -> Path:
    cmd = [sys.executable, "-m", "cagegs_ns.cli.deform", "--load-config", str(example_run)]
    cmd += ["--source-cage", str(src), "--deformed-cage", str(dst), "--output-dir", str(out)]
    cmd += ["--device", "cpu", "--timestamp", "run", "--no-report-png"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=_env())
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    (config,) = out.rglob("config.yml")
    return config


@pytest.fixture(scope="module")
def runs(example_run, tmp_path_factory):
    """(run by cage pair src→dst, run by src→other, other.obj, source splats)."""
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    root = tmp_path_factory.mktemp("anim_runs")
    src = _source_cage(splats.means)
    write_obj(root / "src.obj", src.verts, src.faces)
    write_obj(root / "dst.obj", _bent(src, 0.25, 3), src.faces)
    write_obj(root / "other.obj", _bent(src, 0.3, 8), src.faces)
    run_a = _deform_cli(example_run, root / "src.obj", root / "dst.obj", root / "a")
    run_b = _deform_cli(example_run, root / "src.obj", root / "other.obj", root / "b")
    return run_a, run_b, root / "other.obj", splats


def _ckpt_splats(config: Path):
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    return load_splatfacto_checkpoint(find_latest_checkpoint(config))[1]


def _assert_same(a, b, atol: float = 1e-5) -> None:
    for name in ("means", "scales", "opacities", "features_dc", "features_rest"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=atol, rtol=1e-4, msg=name)
    qa, qb = a.quats / a.quats.norm(dim=-1, keepdim=True), b.quats / b.quats.norm(dim=-1, keepdim=True)
    qa = qa * torch.sign((qa * qb).sum(-1, keepdim=True))
    torch.testing.assert_close(qa, qb, atol=atol, rtol=1e-4)


def test_keyframes_parse_sort_and_interpolate(tmp_path):
    cage = icosphere(42)
    cage = Cage(cage.verts.double(), cage.faces)
    deformed = cage.verts * 2
    k0 = parse_keyframe("0:0", cage, deformed)
    k1 = parse_keyframe("2:1", cage, deformed)
    torch.testing.assert_close(k0.verts, cage.verts)
    torch.testing.assert_close(k1.verts, deformed)
    write_obj(tmp_path / "c.obj", cage.verts * 3, cage.faces)
    k2 = parse_keyframe(f"3:{tmp_path / 'c.obj'}", cage, deformed)
    keys = sort_keyframes([k2, k0, k1])
    assert [k.time for k in keys] == [0, 2, 3]
    torch.testing.assert_close(cage_at(keys, 1.0), cage.verts * 1.5)
    torch.testing.assert_close(cage_at(keys, 2.5), cage.verts * 2.5)
    torch.testing.assert_close(cage_at(keys, -1.0), cage.verts)
    torch.testing.assert_close(cage_at(keys, 9.0), cage.verts * 3)
    assert frame_times(0, 1, 4) == [0, 0.25, 0.5, 0.75, 1.0]
    other = icosphere(162)
    write_obj(tmp_path / "bad.obj", other.verts, other.faces)
    with pytest.raises(ValueError, match="source cage's 42 vertices"):
        parse_keyframe(f"1:{tmp_path / 'bad.obj'}", cage, deformed)
    with pytest.raises(ValueError, match="two keyframes at time"):
        sort_keyframes([k0, parse_keyframe("0:0.5", cage, deformed)])
    with pytest.raises(ValueError, match="not TIME:LAMBDA"):
        parse_keyframe("0.5", cage, deformed)


def test_ply_sequence_source_run_and_cage_keyframes(runs, tmp_path):
    from cagegs_ns.cli.animate import AnimateCommand, run_animation

    run_a, run_b, other, source = runs
    out = tmp_path / "anim"
    cmd = AnimateCommand(
        load_config=run_a, keyframes=["0:0", "0.5:1", f"1:{other}"], output_dir=out, fps=4, video=False,
        device="cpu",
    )  # fmt: skip
    summary = run_animation(cmd)
    assert summary["frames"] == 5
    names = sorted(p.name for p in out.glob("frame_*.ply"))
    assert names == [f"frame_{i:04d}.ply" for i in range(5)]
    frame0 = read_gaussian_ply(out / "frame_0000.ply")
    for name, value in source.as_dict().items():  # λ = 0: the source, exactly
        assert torch.equal(getattr(frame0, name), value), name
    _assert_same(read_gaussian_ply(out / "frame_0002.ply"), _ckpt_splats(run_a))  # λ = 1: the run
    _assert_same(read_gaussian_ply(out / "frame_0004.ply"), _ckpt_splats(run_b))  # the other cage's run
    mid = read_gaussian_ply(out / "frame_0001.ply")  # t = 0.25: λ = 0.5 of the run's pair
    assert not torch.equal(mid.means, frame0.means)
    from cagegs_ns.ops.deform import DeformSettings, apply_deformation, compute_deformation

    src_cage = read_cage(run_a.parent / "cage_source.obj")
    dst_cage = read_cage(run_a.parent / "cage_deformed.obj")
    field = compute_deformation(source.means, src_cage, dst_cage, DeformSettings())
    _assert_same(mid, apply_deformation(source, field, 0.5)[0])


def test_video_along_an_orbit_with_the_cpu_preview(runs, tmp_path):
    """The video plumbing (cameras, per-frame Gaussians, encoder) with the viewer's CPU preview as
    the renderer; on CUDA the same code renders with gsplat."""
    av = pytest.importorskip("av")

    from cagegs_ns.cli.animate import AnimateCommand, FrameRenderer, run_animation
    from cagegs_ns.ns.cameras import orbit_path
    from cagegs_ns.ns.config_io import eval_setup_any_run

    run_a, _, _, source = runs
    _, pipeline, _, _ = eval_setup_any_run(run_a, test_mode="inference")
    model = pipeline.model.eval()
    model.cpu_preview = True  # the viewer's CPU preview as the renderer
    means = source.means.double()
    cams = orbit_path(means.mean(0).float(), 3 * float(means.std(0).norm()), 4, 96, 64)
    assert cams.shape[0] == 4
    cmd = AnimateCommand(load_config=run_a, keyframes=["0:0", "1:1"], output_dir=tmp_path, fps=3, ply=False)
    summary = run_animation(cmd, renderer=FrameRenderer(model, cams, 4))
    assert summary["frames"] == 4 and Path(summary["video"]).is_file()
    with av.open(summary["video"]) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 4 and frames[0].shape == (64, 96, 3)
    assert any((f != frames[0]).any() for f in frames[1:])
    assert not list(tmp_path.glob("frame_*.ply"))


def test_cli_writes_a_sequence(runs, tmp_path):
    run_a, _, _, _ = runs
    cmd = [sys.executable, "-m", "cagegs_ns.cli.animate", "--load-config", str(run_a)]
    cmd += ["--keyframes", "0:0", "1:1", "--fps", "2", "--output-dir", str(tmp_path / "o"), "--device", "cpu"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=_env())
    assert res.returncode == 0, res.stderr[-3000:]
    assert sorted(p.name for p in (tmp_path / "o").glob("*.ply")) == [f"frame_{i:04d}.ply" for i in range(3)]
    assert "video skipped: rendering needs CUDA" in res.stderr
    bad = subprocess.run(
        cmd[:5] + ["--keyframes", "0:nope.obj", "--output-dir", str(tmp_path / "x")],
        capture_output=True, text=True, timeout=300, env=_env(),
    )  # fmt: skip
    assert bad.returncode == 2 and "error:" in bad.stderr


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_video_along_default_orbit(runs, tmp_path):
    pytest.importorskip("av")
    from cagegs_ns.cli.animate import AnimateCommand, run_animation

    run_a, _, _, _ = runs
    cmd = AnimateCommand(
        load_config=run_a, keyframes=["0:0", "1:1"], output_dir=tmp_path, fps=4, resolution=(160, 120),
        device="cuda",
    )  # fmt: skip
    summary = run_animation(cmd)
    assert Path(summary["video"]).is_file() and summary["frames"] == 5
    frame0 = read_gaussian_ply(tmp_path / "frame_0000.ply")
    assert frame0.num == 2000


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_png_frames_along_default_orbit(runs, tmp_path):
    """gsplat renders of the animated Gaussians along the default orbit: the picture changes."""
    import numpy as np
    from PIL import Image

    from cagegs_ns.cli.animate import AnimateCommand, run_animation

    run_a, _, _, _ = runs
    cmd = AnimateCommand(
        load_config=run_a, keyframes=["0:0", "1:1"], output_dir=tmp_path, fps=2, resolution=(160, 120),
        device="cuda", output_format="images", orbit_turns=0.0,
    )  # fmt: skip
    summary = run_animation(cmd)
    frames = [np.asarray(Image.open(tmp_path / f"frame_{i:04d}.png")) for i in range(summary["frames"])]
    assert len(frames) == 3 and frames[0].shape == (120, 160, 3)
    assert frames[0].std() > 1  # something was rendered
    assert (frames[-1] != frames[0]).any()  # the deformation shows (the camera stands still)


def test_video_without_pyav_is_a_clear_error_before_anything_is_written(runs, tmp_path, monkeypatch):
    from cagegs_ns.cli.animate import AnimateCommand, FrameRenderer, run_animation

    run_a, _, _, _ = runs
    monkeypatch.setitem(sys.modules, "av", None)  # import av now fails as if PyAV were missing
    cmd = AnimateCommand(load_config=run_a, keyframes=["0:0", "1:1"], output_dir=tmp_path / "o", fps=2)
    with pytest.raises(ValueError, match="needs PyAV"):
        run_animation(cmd, renderer=FrameRenderer(None, None, 3))
    assert not (tmp_path / "o").exists()


def test_png_frames_need_no_pyav(runs, tmp_path, monkeypatch):
    """--output-format images: the rendered frames as PNGs beside the PLYs (no video encoder)."""
    import numpy as np
    from PIL import Image

    from cagegs_ns.cli.animate import AnimateCommand, FrameRenderer, run_animation
    from cagegs_ns.ns.cameras import orbit_path
    from cagegs_ns.ns.config_io import eval_setup_any_run

    run_a, _, _, source = runs
    _, pipeline, _, _ = eval_setup_any_run(run_a, test_mode="inference")
    model = pipeline.model.eval()
    model.cpu_preview = True
    means = source.means.double()
    cams = orbit_path(means.mean(0).float(), 3 * float(means.std(0).norm()), 3, 80, 48)
    monkeypatch.setitem(sys.modules, "av", None)
    cmd = AnimateCommand(
        load_config=run_a, keyframes=["0:0", "1:1"], output_dir=tmp_path, fps=2, output_format="images"
    )
    summary = run_animation(cmd, renderer=FrameRenderer(model, cams, 3))
    pngs = sorted(tmp_path.glob("frame_*.png"))
    assert [p.name for p in pngs] == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    assert summary["images"] == str(tmp_path) and "video" not in summary
    frames = [np.asarray(Image.open(p)) for p in pngs]
    assert frames[0].shape == (48, 80, 3)
    assert any((f != frames[0]).any() for f in frames[1:])
    assert len(list(tmp_path.glob("frame_*.ply"))) == 3 and not list(tmp_path.glob("*.mp4"))
