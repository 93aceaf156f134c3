"""Atomic writes: all or nothing, and the permissions the user's umask gives (like `open`/`mkdir`)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

from cagegs_ns.io.atomic import (
    atomic_directory,
    atomic_open,
    atomic_path,
    atomic_write_text,
    current_umask,
)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture(params=[0o022, 0o027], ids=["umask022", "umask027"])
def umask(request):
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def test_current_umask_reads_without_changing(umask):
    assert current_umask() == umask
    assert current_umask() == umask


def test_files_and_folders_get_the_umask_modes(tmp_path, umask):
    atomic_write_text(tmp_path / "a.txt", "x")
    with atomic_open(tmp_path / "b.bin", "wb") as f:
        f.write(b"y")
    with atomic_path(tmp_path / "c.bin") as tmp:
        tmp.write_bytes(b"z")
    plain = tmp_path / "plain.txt"
    plain.write_text("p")  # what open() gives under this umask
    for name in ("a.txt", "b.bin", "c.bin"):
        assert _mode(tmp_path / name) == 0o666 & ~umask == _mode(plain), name
    with atomic_directory(tmp_path / "new" / "run") as folder:
        (folder / "f.txt").write_text("f")
    assert _mode(tmp_path / "new" / "run") == 0o777 & ~umask
    assert _mode(tmp_path / "new") == 0o777 & ~umask
    assert _mode(tmp_path / "new" / "run" / "f.txt") == 0o666 & ~umask
    assert not [p for p in (tmp_path / "new").iterdir() if p.name.startswith(".")]


def test_replacing_a_file_keeps_its_mode(tmp_path, umask):
    path = tmp_path / "kept.txt"
    path.write_text("old")
    os.chmod(path, 0o600)
    atomic_write_text(path, "new")
    assert path.read_text() == "new" and _mode(path) == 0o600


def test_failed_writes_leave_nothing(tmp_path):
    with pytest.raises(RuntimeError), atomic_open(tmp_path / "x.txt", "w") as f:
        f.write("half")
        raise RuntimeError("boom")
    with pytest.raises(RuntimeError), atomic_directory(tmp_path / "a" / "b") as folder:
        (folder / "f").write_text("f")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def _tree_modes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): _mode(p) for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("mask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_cli_run_and_eval_follow_the_umask(example_run, tmp_path, mask):
    """ns-cage-deform (manual cage) and ns-cage-eval under `umask 022` / `umask 027`: every file and
    folder they write has the mode a plain open/mkdir gives, as nerfstudio's own files do."""
    import torch
    import trimesh

    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.mesh import write_obj

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    lo, hi = splats.means.amin(0).double(), splats.means.amax(0).double()
    box = trimesh.creation.box(extents=[2, 2, 2])
    verts = torch.tensor(box.vertices) * float((hi - lo).max()) * 0.7 + (lo + hi) / 2
    faces = torch.tensor(box.faces)
    write_obj(tmp_path / "src.obj", verts, faces)
    write_obj(tmp_path / "dst.obj", verts * torch.tensor([1.0, 1.2, 1.0], dtype=verts.dtype), faces)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}

    def run(*args: str) -> None:
        proc = subprocess.run(
            [sys.executable, *args],
            env=env,
            capture_output=True,
            text=True,
            preexec_fn=lambda: os.umask(mask),
            timeout=600,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]

    run(
        "-m", "cagegs_ns.cli.deform", "--load-config", str(example_run), "--source-cage",
        str(tmp_path / "src.obj"), "--deformed-cage", str(tmp_path / "dst.obj"), "--output-dir", str(out),
        "--timestamp", "t0", "--output-ply", str(tmp_path / "out.ply"),
    )  # fmt: skip
    config = next(out.rglob("config.yml"))
    run("-m", "cagegs_ns.cli.evaluate", "--load-config", str(config), "--num-samples", "500")
    modes = _tree_modes(out)
    modes["out.ply"] = _mode(tmp_path / "out.ply")
    assert (config.parent / "eval.json").is_file() and "nerfstudio_models" in str(modes)
    want = {name: (0o777 if (out / name).is_dir() else 0o666) & ~mask for name in modes if name != "out.ply"}
    want["out.ply"] = 0o666 & ~mask
    wrong = {k: oct(v) for k, v in modes.items() if v != want[k]}
    assert not wrong, f"modes not as umask {oct(mask)} gives: {wrong}"
