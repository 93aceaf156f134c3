"""The report figure (cagegs_ns.cage.report): its log-axis labels and the PNG it renders."""

from __future__ import annotations

import io

import pytest
import torch


def test_decade_labels_are_plain_text_superscripts():
    from cagegs_ns.cage.report import _decade_formatter

    fmt = _decade_formatter()
    assert fmt(1e-3, 0) == "10⁻³"
    assert fmt(1.0, 0) == "10⁰"
    assert fmt(100.0, 0) == "10²"
    assert fmt(3e-3, 0) == "" and fmt(0.0, 0) == ""


def test_cage_report_is_a_png_of_the_figure_size():
    from PIL import Image

    from cagegs_ns.cage.report import render_cage_report
    from cagegs_ns.cage.template import fit_template, icosphere

    pts = torch.randn(500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    cage = fit_template(icosphere(42), pts, 0.1)
    moved = cage.with_verts(cage.verts * torch.tensor([1.2, 1.0, 0.9], dtype=torch.float64))
    png = render_cage_report(cage, moved, pts, title="a → b")
    img = Image.open(io.BytesIO(png))
    assert img.format == "PNG" and img.size == (13 * 80, 8 * 80)
    assert len(set(img.convert("L").getdata())) > 10  # something was drawn


@pytest.fixture(scope="module")
def manual_cages(example_run, tmp_path_factory):
    """A template cage around the example's Gaussians and a stretched copy, as OBJ files."""
    from cagegs_ns.cage.template import fit_template, icosphere
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.mesh import write_obj

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    cage = fit_template(icosphere(42), splats.means.double(), 0.1)
    folder = tmp_path_factory.mktemp("cages")
    write_obj(folder / "src.obj", cage.verts, cage.faces)
    write_obj(folder / "dst.obj", cage.verts * torch.tensor([1.2, 1.0, 0.9], dtype=torch.float64), cage.faces)
    return folder / "src.obj", folder / "dst.obj"


def _deform_args(example_run, cages, out):
    src, dst = cages
    return ["--load-config", str(example_run), "--source-cage", str(src), "--deformed-cage", str(dst),
            "--output-dir", str(out), "--timestamp", "png", "--device", "cpu"]  # fmt: skip


def test_failing_background_png_fails_the_command_and_writes_no_run(
    example_run, manual_cages, tmp_path, monkeypatch
):
    """The report PNG is drawn in a thread while the Gaussians are deformed and the run is written:
    an error there is still the command's error, and no run directory is left behind."""
    import tyro

    import cagegs_ns.cage.report as report_mod
    from cagegs_ns.cli._common import run_cli
    from cagegs_ns.cli.deform import DeformCommand

    def broken(*args, **kwargs):
        def draw():
            raise RuntimeError("figure broke")

        return draw

    monkeypatch.setattr(report_mod, "cage_report_drawing", broken)
    cmd = tyro.cli(DeformCommand, args=_deform_args(example_run, manual_cages, tmp_path))
    assert run_cli(cmd.main, verbose=False) != 0
    assert not list(tmp_path.rglob("config.yml"))
    assert not list(tmp_path.rglob("deform_report.png"))


def test_background_png_is_complete_when_the_command_returns(example_run, manual_cages, tmp_path):
    import tyro
    from PIL import Image

    from cagegs_ns.cli._common import run_cli
    from cagegs_ns.cli.deform import DeformCommand

    cmd = tyro.cli(DeformCommand, args=_deform_args(example_run, manual_cages, tmp_path))
    assert run_cli(cmd.main, verbose=False) == 0
    (png,) = tmp_path.rglob("deform_report.png")
    Image.open(png).load()  # a truncated file raises


def test_preload_drawing_imports_matplotlib_off_the_main_thread():
    import sys

    from cagegs_ns.cage.report import preload_drawing
    from cagegs_ns.threads import Background

    Background(preload_drawing).result()
    assert "matplotlib.figure" in sys.modules and "matplotlib.backends.backend_agg" in sys.modules
