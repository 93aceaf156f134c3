"""The report figures (cagegs_ns.cage.report, cagegs_ns.image.report, drawn with matplotlib through
cagegs_ns.plotting): their log-axis labels, the PNGs they render, and what drawing one imports and
writes."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from conftest import private_home_env


def test_decade_labels_are_plain_text_superscripts():
    from cagegs_ns.plotting import decade_label

    assert decade_label(1e-3) == "10⁻³"
    assert decade_label(1.0) == "10⁰"
    assert decade_label(100.0) == "10²"
    assert decade_label(3e-3) == "" and decade_label(0.0) == ""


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
    assert len(np.unique(np.asarray(img.convert("L")))) > 10  # something was drawn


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


def test_loss_panel_shows_every_curve():
    """The log axis spans the curves' meaningful values, not 1e-33 ... 1: a term that is ~0 sits on
    the floor, and a small but real term (1e-4) is inside the axis."""
    from cagegs_ns.drawings import LOSS_RANGE_DECADES, _loss_panel
    from cagegs_ns.plotting import new_figure

    steps = 50
    losses = [
        {"total": 1.0 - 0.01 * i, "chamfer": 0.5 - 0.005 * i, "mvc": 1e-33, "p2f": 1e-4 + 1e-6 * i}
        for i in range(steps)
    ]
    ax = new_figure(6, 4, dpi=80).add_subplot()
    _loss_panel(ax, losses, "loss")
    lo, hi = ax.get_ylim()
    assert ax.get_yscale() == "log" and lo <= 1e-4 and hi >= 1.0
    assert hi / lo <= 10 ** (LOSS_RANGE_DECADES + 1)
    assert [line.get_label() for line in ax.get_lines()] == ["chamfer", "mvc", "p2f", "total"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["chamfer", "mvc", "p2f", "total"]


def _fresh_process(code: str) -> list[str]:
    """The lines ``code`` prints when run in a fresh interpreter (which must succeed)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split("\n")


_MATPLOTLIB_MODULES = "print(sorted(m for m in sys.modules if m.split('.')[0] == 'matplotlib'))\n"
"""Prints the matplotlib modules imported so far (none, before anything is drawn)."""


def test_report_modules_import_no_matplotlib_and_the_png_shows_points_and_cage():
    """Importing the package, the job and the report modules imports no matplotlib (it is imported
    when a figure is drawn, and never pyplot); the drawn report shows the source's points and the
    cage."""
    code = (
        "import io, sys, numpy as np, torch\n"
        "import cagegs_ns, cagegs_ns.job, cagegs_ns.objects, cagegs_ns.image.report\n"
        "from PIL import Image\n"
        "from cagegs_ns.cage.report import render_cage_report\n"
        "from cagegs_ns.cage.template import fit_template, icosphere\n"
        + _MATPLOTLIB_MODULES
        + "pts = torch.randn(500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))\n"
        "cage = fit_template(icosphere(42), pts, 0.1)\n"
        "png = render_cage_report(cage, cage.with_verts(cage.verts * 1.1), pts, title='a → b')\n"
        "img = np.asarray(Image.open(io.BytesIO(png)).convert('RGB')).astype(int)\n"
        "dark = (img.sum(-1) < 150).sum()\n"
        "bluish = ((img[..., 2] > 150) & (img[..., 0] < 150)).sum()\n"
        "print(dark > 1000, bluish > 300, 'matplotlib.pyplot' in sys.modules)\n"
    )
    lines = _fresh_process(code)
    assert lines[:2] == ["[]", "True True False"], lines


def test_drawing_a_report_writes_nothing_into_home(tmp_path):
    """matplotlib keeps its config and font list in our cache folder (CAGEGS_CACHE), not in HOME's
    ~/.config or ~/.cache, when the user has not chosen a folder (MPLCONFIGDIR)."""
    import subprocess
    import sys

    env, home, cache = private_home_env(tmp_path)
    code = (
        "import torch\n"
        "from cagegs_ns.cage.report import render_cage_report\n"
        "from cagegs_ns.cage.template import fit_template, icosphere\n"
        "pts = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))\n"
        "cage = fit_template(icosphere(42), pts, 0.1)\n"
        "assert render_cage_report(cage, cage, pts)[:4] == b'\\x89PNG'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert list(home.rglob("*")) == []
    assert list((cache / "matplotlib").glob("fontlist-*.json"))  # its font list went to our folder


def test_silhouette_report_shows_the_masks(tmp_path):
    """The silhouette fit's report: each of the first four views' rows shows the target, before,
    after and agreement images at the views' own (wide) aspect, across the figure's width."""
    from PIL import Image

    from cagegs_ns.image.fit import SilhouetteFitReport
    from cagegs_ns.image.report import silhouette_report_png

    h, w = 30, 60
    target = np.zeros((h, w))
    target[5:25, 10:50] = 1.0
    before = np.zeros((h, w))
    before[5:25, 20:40] = 1.0
    curve = [
        {
            "step": float(s),
            "loss": 1.0 / (1 + s),
            "silhouette": 0.5 / (1 + s),
            "mvc": 0.0,
            "iou": 0.5 + 0.04 * s,
        }
        for s in range(0, 11, 2)
    ]
    r = SilhouetteFitReport(views=[f"v{i}" for i in range(5)], resolution=[(h, w)] * 5, iou_before=[0.5] * 5,
                            iou_after=[0.9] * 5, loss_before=1.0, loss_after=0.1, curve=curve, num_gaussians=100,
                            num_outside=0, backend="torch", seconds=1.0, max_offset=0.1, config={},
                            targets=[target] * 5, before=[before] * 5, after=[target] * 5)  # fmt: skip
    img = np.asarray(Image.open(io.BytesIO(silhouette_report_png(r))).convert("RGB")).astype(np.int64)
    black = img.sum(-1) == 0
    assert img.shape[1] == 1100 and black.any()
    cols = np.nonzero(black.any(0))[0]
    assert cols.min() < 100 and cols.max() > 900  # the four panels span the figure's width
    # four rows of 2:1 images, each about 245 px wide, so about 4 x 122 rows hold black pixels
    assert 4 * 100 < np.count_nonzero(black.sum(1) > 50) < 4 * 140
