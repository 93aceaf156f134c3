"""The report figures' common parts (cagegs_ns.plotting): panels where they are asked to be, equal
data units across and up, whole-pixel PNGs, plain-text titles, and matplotlib's global settings
left alone."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("matplotlib")


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int64)


def test_png_has_the_figure_size_in_whole_pixels():
    from cagegs_ns.plotting import new_figure, png_bytes

    img = Image.open(io.BytesIO(png_bytes(new_figure(13.0, 4.0 * 4.8, dpi=80))))
    assert img.format == "PNG" and img.size == (1040, 1536)
    img = Image.open(io.BytesIO(png_bytes(new_figure(2.004, 1.006, dpi=100))))
    assert img.size == (200, 101)


def test_axes_fill_the_pixel_box_they_are_given():
    """A panel at (x0, y0, x1, y1) pixels from the top left: its red face covers that box only."""
    from cagegs_ns.plotting import axes_at, new_figure, png_bytes

    fig = new_figure(2.0, 2.0, dpi=100)
    ax = axes_at(fig, (50, 20, 150, 120))
    ax.set_facecolor((1.0, 0.0, 0.0))
    ax.set_xticks([])
    ax.set_yticks([])
    img = _pixels(png_bytes(fig))
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    rows, cols = np.nonzero(red)
    assert abs(rows.min() - 20) <= 1 and abs(rows.max() - 119) <= 1
    assert abs(cols.min() - 50) <= 1 and abs(cols.max() - 149) <= 1


def test_equal_limits_hold_the_given_ones_with_one_data_unit_as_long_both_ways():
    from cagegs_ns.plotting import axes_at, equal_limits, new_figure

    fig = new_figure(4.0, 2.0, dpi=100)
    ax = axes_at(fig, (20, 20, 380, 140))  # 360 x 120 pixels
    equal_limits(ax, (-1.0, 1.0), (0.0, 4.0))
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 <= -1.0 and x1 >= 1.0 and y0 <= 0.0 and y1 >= 4.0
    assert (x1 - x0) / 360 == pytest.approx((y1 - y0) / 120)
    assert (x0 + x1) / 2 == pytest.approx(0.0) and (y0, y1) == pytest.approx((0.0, 4.0))


def test_a_point_lands_on_its_pixel():
    from cagegs_ns.plotting import axes_at, new_figure, png_bytes, points

    fig = new_figure(2.0, 2.0, dpi=100)
    ax = axes_at(fig, (50, 50, 150, 150))
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.0)
    points(ax, np.array([[0.25, 0.75]]), "tab:red", size=4.0)
    img = _pixels(png_bytes(fig))
    inside = img[52:148, 52:148]
    red = (inside[..., 0] > 150) & (inside[..., 1] < 100)
    rows, cols = np.nonzero(red)
    # x 0.25 is column 75, y 0.75 row 75 (y down); nothing red elsewhere
    assert abs(rows.mean() + 52 - 75) < 1.5 and abs(cols.mean() + 52 - 75) < 1.5
    assert np.ptp(rows) < 8 and np.ptp(cols) < 8


def test_titles_are_plain_text():
    """A ``$`` in a title (a file name, say) is drawn as it is, not parsed as a formula."""
    from cagegs_ns.plotting import new_figure, panel_title, png_bytes

    fig = new_figure(3.0, 2.0, dpi=80)
    ax = fig.add_subplot()
    panel_title(ax, "run $1 → a_b $x^", 9)
    png_bytes(fig)  # a formula parser would fail on the unbalanced "$x^"
    assert ax.title.get_text() == "run $1 → a_b $x^"


def test_drawing_leaves_matplotlibs_global_settings_alone():
    import matplotlib
    import torch

    from cagegs_ns.cage.report import render_cage_report
    from cagegs_ns.cage.template import fit_template, icosphere

    before = dict(matplotlib.rcParams)
    pts = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    cage = fit_template(icosphere(42), pts, 0.1)
    render_cage_report(cage, cage.with_verts(cage.verts * 1.1), pts, title="a")
    assert dict(matplotlib.rcParams) == before
