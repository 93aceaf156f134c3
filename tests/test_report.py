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


# ------------------------------------------------------------------ the drawing in two phases


def _fast_learn():
    from cagegs_ns.cage.learn import CageLearnConfig

    return CageLearnConfig(
        num_steps=4, refine_steps=2, batch_size=128, encoder_points=128, eval_samples=200, bottleneck=32
    )


@pytest.fixture(scope="module")
def learned_pair():
    """Source and target samples (float32, as a job's samples may be) and a pair learned between
    them with a drawing started from the samples learning was given."""
    from cagegs_ns.cage.report import ReportDrawing
    from cagegs_ns.job import learn_cage

    g = torch.Generator().manual_seed(0)
    src = torch.rand(900, 3, generator=g) * torch.tensor([1.0, 0.6, 0.4]) - 0.5
    tgt = (torch.rand(800, 3, generator=g) - 0.5) * torch.tensor([1.4, 0.6, 0.3]) + 2.0
    drawing = ReportDrawing(max_points=500, title="a → b")
    cages = learn_cage(src, tgt, _fast_learn(), seed=0, progress=False, before_learning=drawing.start)
    assert drawing.started
    return src, cages.target_points, cages.learned, drawing


def _pixels(png: bytes):
    import numpy as np
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"), dtype=np.int16)


def _assert_same_image(a: bytes, b: bytes) -> None:
    """Same size, and at most 0.01 % of the pixels differ (by at most 2 levels): limits or artists
    that came out differently change thousands of pixels."""
    pa, pb = _pixels(a), _pixels(b)
    assert pa.shape == pb.shape
    differ = (abs(pa - pb).max(-1) > 2).sum()
    assert differ <= 1e-4 * pa.shape[0] * pa.shape[1], f"{differ} pixels differ"


def test_two_phase_drawing_is_the_one_shot_png(learned_pair):
    """The figure built while learning and finished after it is the one drawn in one go."""
    from cagegs_ns.cage.report import render_report

    src, tgt, learned, drawing = learned_pair
    png = drawing.finish(learned)()
    assert png[:4] == b"\x89PNG"
    _assert_same_image(png, render_report(learned, src, tgt, max_points=500, title="a → b"))


def test_two_phase_limits_are_those_of_all_the_data():
    """The panels' limits come from everything in them when the PNG is rendered: a deformed cage
    far larger than the source (added after the skeleton) widens the panels as in one go."""
    from cagegs_ns.cage.report import _Figure, _render
    from cagegs_ns.cage.template import fit_template, icosphere

    g = torch.Generator().manual_seed(1)
    src = (torch.rand(400, 3, generator=g, dtype=torch.float64) - 0.5).numpy()
    tgt = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5).numpy()
    cage = fit_template(icosphere(42), torch.from_numpy(src), 0.1)
    big = cage.with_verts(cage.verts * torch.tensor([3.0, 1.0, 2.0], dtype=torch.float64))
    losses = [{"total": 1.0 / (i + 1), "chamfer": 0.5 / (i + 1), "stage": 1.0 + (i >= 6)} for i in range(10)]
    one = _render(src, tgt, cage, big, losses, "loss", "t")
    figure = _Figure(src, tgt, with_loss=True, title="t", ticks_ahead=True)
    two = figure.finish(cage, big, losses, "loss")
    _assert_same_image(two, one)
    ax = figure.axes[-1][0]  # deformed, front (x, y): the cage's 3x width shows
    assert ax.get_xlim()[1] - ax.get_xlim()[0] > 2.5


def test_drawing_with_another_normalisation_is_drawn_anew(learned_pair):
    """A pair whose frames differ from those of the samples given to start is drawn in its own
    frames, as render_report draws it."""
    from dataclasses import replace

    from cagegs_ns.cage.report import ReportDrawing, render_report

    src, tgt, learned, _ = learned_pair
    moved = replace(learned, target_center=learned.target_center + 0.25)
    drawing = ReportDrawing(max_points=500)
    drawing.start(src, tgt)
    _assert_same_image(drawing.finish(moved)(), render_report(moved, src, tgt, max_points=500))


def test_drawing_errors_reach_the_caller(learned_pair, monkeypatch):
    import cagegs_ns.cage.report as report_mod

    src, tgt, learned, _ = learned_pair
    bad = report_mod.ReportDrawing()
    bad.start(src[:, :2], tgt)  # the skeleton fails in the thread
    with pytest.raises(ValueError, match="shape"):
        bad.finish(learned)()

    def broken(self, *args):
        raise RuntimeError("figure broke")

    monkeypatch.setattr(report_mod._Figure, "finish", broken)
    drawing = report_mod.ReportDrawing()
    drawing.start(src, tgt)
    waiter = drawing.finish(learned)
    with pytest.raises(RuntimeError, match="figure broke"):
        waiter()
    with pytest.raises(RuntimeError, match="cannot be finished"):
        drawing.finish(learned)


def _thread_of(drawing):
    return drawing._thread._thread


def test_cancelled_or_dropped_drawing_ends_its_thread(learned_pair):
    import gc

    from cagegs_ns.cage.report import ReportDrawing

    src, tgt, _, _ = learned_pair
    waiting = ReportDrawing()
    waiting.start(src, tgt)
    waiting.cancel()
    _thread_of(waiting).join(60)
    assert not _thread_of(waiting).is_alive() and waiting.result() is None
    assert not waiting.started

    dropped = ReportDrawing()
    dropped.start(src, tgt)
    thread = _thread_of(dropped)
    del dropped
    gc.collect()
    thread.join(60)
    assert not thread.is_alive()


def test_abandoned_drawing_does_not_block_exit():
    """A drawing that waits for a pair that never comes (learning failed, the job stopped) lets
    the interpreter exit."""
    import subprocess
    import sys

    from _subprocess import repo_env

    code = (
        "import torch\n"
        "from cagegs_ns.cage.report import ReportDrawing\n"
        "kept = ReportDrawing()\n"
        "kept.start(torch.rand(300, 3), torch.rand(200, 3))\n"
        "fresh = ReportDrawing()\n"
        "print('done')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env=repo_env(OMP_NUM_THREADS="1"),
    )
    assert proc.returncode == 0 and "done" in proc.stdout, proc.stderr[-2000:]


def test_report_files_finishes_a_started_drawing(learned_pair):
    """report_files hands a started drawing the learned pair (same PNG as drawing it anew) and
    cancels one it does not use."""
    from cagegs_ns.cage.report import ReportDrawing
    from cagegs_ns.job import CageResult, report_files

    src, tgt, learned, _ = learned_pair
    cages = CageResult("learn", learned.cage_src, learned.cage_dst, learned=learned, target_points=tgt)
    drawing = ReportDrawing(title="a → b")
    drawing.start(src, tgt)
    files = report_files(cages, 1.0, source_points=src, title="a → b", background=True, drawing=drawing)
    anew = report_files(cages, 1.0, source_points=src, title="a → b")
    _assert_same_image(files["deform_report.png"](), anew["deform_report.png"])

    unused = ReportDrawing()
    files = report_files(cages, 1.0, source_points=src, report_png=False, drawing=unused)
    assert "deform_report.png" not in files
    _thread_of(unused).join(60)
    assert unused.result() is None
