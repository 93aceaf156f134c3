"""The raster figure (cagegs_ns.figure): ticks and layout against matplotlib's, and the pixels it
paints for points, alpha, dashes, log axes and the legend."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from cagegs_ns.figure import Figure, nice_ticks, rgb, tick_labels


def _pixels(fig: Figure) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(fig.png())).convert("RGB")).astype(np.int64)


@pytest.mark.parametrize(
    "lo, hi, n",
    [(-1.2, 1.2, 6), (-0.63, 0.71, 6), (-25.0, 525.0, 9), (0.0, 1.0, 6), (-1.7, 1.65, 6), (3.1, 3.2, 4)],
)
def test_ticks_are_those_of_matplotlibs_max_n_locator(lo, hi, n):
    ticker = pytest.importorskip("matplotlib.ticker")

    ours = nice_ticks(lo, hi, n)
    ref = ticker.MaxNLocator(nbins=n, steps=[1, 2, 2.5, 5, 10]).tick_values(lo, hi)
    ref = ref[(ref >= lo - 1e-12) & (ref <= hi + 1e-12)]
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_tick_labels_share_their_decimals_and_use_a_typographic_minus():
    assert tick_labels(np.array([-1.0, -0.5, 0.0, 0.5, 1.0])) == ["−1.0", "−0.5", "0.0", "0.5", "1.0"]
    assert tick_labels(np.array([0.0, 100.0, 200.0])) == ["0", "100", "200"]
    assert tick_labels(np.array([-0.25, 0.0, 0.25])) == ["−0.25", "0.00", "0.25"]


def test_grid_cells_are_those_of_matplotlibs_gridspec():
    mfig = pytest.importorskip("matplotlib.figure")

    width, height, dpi = 13.0, 15.2, 80
    settings = dict(left=0.035, right=0.99, bottom=0.03, top=0.95, wspace=0.18, hspace=0.15)
    ratios = [1.0, 1.0, 1.0, 0.8]
    ours = Figure(width, height, dpi).grid(ratios, 3, **settings)
    grid = mfig.Figure(figsize=(width, height), dpi=dpi).add_gridspec(4, 3, height_ratios=ratios, **settings)
    for r in range(4):
        for c in range(3):
            x0, y0, x1, y1 = grid[r, c].get_position(None).extents  # figure fractions, y up
            want = (x0 * width * dpi, (1 - y1) * height * dpi, x1 * width * dpi, (1 - y0) * height * dpi)
            np.testing.assert_allclose(ours[r][c], want, atol=1e-9)


def test_a_point_lands_on_its_pixel_and_nothing_else_is_painted():
    fig = Figure(2.0, 2.0, dpi=100)  # 200 x 200 pixels
    ax = fig.add_axes((50, 50, 150, 150), xlim=(0.0, 1.0), ylim=(0.0, 1.0), max_intervals=1, tick_size=1)
    ax.points(np.array([[0.25, 0.75]]), (255, 0, 0), size=3.0)  # 4 px across
    img = _pixels(fig)
    assert tuple(img[75, 75]) == (255, 0, 0)  # x 0.25 → column 75; y 0.75 → row 75 (y down)
    inside = img[52:148, 52:148]
    red = (inside[..., 0] > 200) & (inside[..., 1] < 100)
    rows, cols = np.nonzero(red)
    assert rows.min() + 52 >= 72 and rows.max() + 52 <= 78 and cols.min() + 52 >= 72 and cols.max() + 52 <= 78


def test_overlapping_translucent_points_composite_once_each():
    fig = Figure(1.0, 1.0, dpi=100)
    ax = fig.add_axes((10, 10, 90, 90), xlim=(0.0, 1.0), ylim=(0.0, 1.0), max_intervals=1, tick_size=1)
    ax.points(np.array([[0.25, 0.5]]), (0, 0, 255), alpha=0.5, size=4.0)
    ax.points(np.array([[0.75, 0.5], [0.75, 0.5]]), (0, 0, 255), alpha=0.5, size=4.0)
    img = _pixels(fig)
    once, twice = img[50, 30], img[50, 70]
    np.testing.assert_allclose(once, (128, 128, 255), atol=1)  # 255 · (1 − 0.5)
    np.testing.assert_allclose(twice, (64, 64, 255), atol=1)  # 255 · (1 − 0.5)²


def test_equal_aspect_widens_the_shorter_range_about_its_centre():
    fig = Figure(4.0, 2.0, dpi=100)
    ax = fig.add_axes((0, 0, 300, 100), equal=True)
    ax.points(np.array([[0.0, 0.0], [1.0, 2.0]]), "k")
    _, (x0, x1), (y0, y1) = ax._mapper()
    assert (x1 - x0) / 300 == pytest.approx((y1 - y0) / 100)
    assert (y0, y1) == pytest.approx((-0.1, 2.1))  # the long range keeps its 5 % margins
    assert (x0 + x1) / 2 == pytest.approx(0.5)


def test_log_axis_maps_decades_evenly():
    fig = Figure(2.0, 4.0, dpi=100)
    ax = fig.add_axes((20, 0, 180, 300), ylog=True, ylim=(1e-3, 1.0), xlim=(0.0, 1.0))
    to_px, _, _ = ax._mapper()
    rows = to_px(np.array([[0.0, 1e-3], [0.0, 1e-2], [0.0, 1e-1], [0.0, 1.0]]))[:, 1]
    np.testing.assert_allclose(rows, [300, 200, 100, 0], atol=1e-9)


def test_dashed_curve_leaves_gaps_in_matplotlibs_proportion():
    fig = Figure(4.0, 1.0, dpi=100)
    ax = fig.add_axes((0, 0, 400, 100), xlim=(0.0, 1.0), ylim=(0.0, 1.0), max_intervals=1, tick_size=1)
    ax.curve(np.array([0.05, 0.95]), np.array([0.5, 0.5]), (255, 0, 0), width=2.0, dashed=True)
    row = _pixels(fig)[50, 25:375]
    on = (row[:, 0] > 200) & (row[:, 1] < 120)
    assert 0.6 < on.mean() < 0.8  # 3.7 on, 1.6 off
    assert np.count_nonzero(np.diff(on.astype(int)) == 1) >= 10  # many separate dashes


def test_legend_goes_to_the_corner_the_curves_leave_free():
    fig = Figure(4.0, 3.0, dpi=100)
    ax = fig.add_axes((40, 10, 390, 280), xlim=(0.0, 1.0), ylim=(0.0, 1.0), legend=True)
    x = np.linspace(0.0, 1.0, 50)
    ax.curve(x, 0.75 + 0.2 * np.cos(40 * x), (255, 0, 0), width=3.0, label="high")  # the top half
    ax.curve(x, np.where(x < 0.5, 0.03, np.nan), (0, 0, 255), width=3.0, label="low left")
    img = _pixels(fig)[12:278, 42:388]
    dark = (img.sum(-1) < 200).nonzero()  # legend text: black, inside the panel
    assert dark[0].size > 20
    assert dark[0].min() > 266 / 2 and dark[1].min() > 346 / 2  # lower right


def test_colours_are_named_or_given():
    assert rgb("tab:blue") == (31, 119, 180) and rgb("0.5") == (128, 128, 128) and rgb((1, 2, 3)) == (1, 2, 3)
    with pytest.raises(ValueError, match="unknown colour 'teal'"):
        rgb("teal")


def test_text_draws_without_matplotlibs_font(monkeypatch):
    import cagegs_ns.figure as figure

    monkeypatch.setattr(figure, "_font_path", lambda: None)
    figure.font.cache_clear()
    try:
        fig = Figure(2.0, 1.0, dpi=100)
        fig.suptitle("cage", 10.0)
        assert (_pixels(fig).sum(-1) < 300).any()
    finally:
        figure.font.cache_clear()


def test_non_finite_points_and_curve_values_are_left_out(recwarn):
    fig = Figure(1.0, 1.0, dpi=100)
    ax = fig.add_axes((10, 10, 90, 90), legend=True)
    ax.points(np.array([[0.2, 0.2], [np.nan, 0.5], [0.8, np.inf]]), "tab:blue", size=3.0)
    ax.curve(np.array([0.0, 0.5, 1.0]), np.array([np.nan, np.nan, np.nan]), "k", label="empty")
    img = _pixels(fig)
    assert (img[10:90, 10:90, 2] > img[10:90, 10:90, 0] + 50).any()  # the finite point
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_an_image_fills_its_panel_pixel_blocks_at_its_own_aspect_without_ticks():
    fig = Figure(2.0, 2.0, dpi=100)  # 200 x 200 pixels
    ax = fig.add_axes((20, 20, 180, 180))
    grey_and_colour = np.zeros((1, 2, 3))
    grey_and_colour[0, 0] = 0.5  # left pixel grey, right pixel red
    grey_and_colour[0, 1] = (1.0, 0.0, 0.0)
    ax.image(grey_and_colour)
    assert ax.box == (20.0, 60.0, 180.0, 140.0)  # 2:1, centred in the 160 x 160 cell
    img = _pixels(fig)
    assert tuple(img[100, 60]) == (128, 128, 128) and tuple(img[100, 140]) == (255, 0, 0)
    # nearest neighbour: one value per block, up to its edge
    assert (img[62:139, 22:99] == 128).all() and (img[62:139, 101:179] == (255, 0, 0)).all()
    # no ticks, no tick labels: outside the frame everything stays white
    assert (img[:59] == 255).all() and (img[141:] == 255).all()


def test_a_grey_image_is_shown_in_grey_levels_and_bad_shapes_are_refused():
    fig = Figure(1.0, 1.0, dpi=100)
    ax = fig.add_axes((0, 0, 100, 100))
    ax.image(np.array([[0.0, 0.25], [np.nan, 2.0]]))
    img = _pixels(fig)
    assert tuple(img[25, 75]) == (64, 64, 64) and tuple(img[75, 75]) == (255, 255, 255)
    assert tuple(img[75, 25]) == (0, 0, 0)  # NaN shows black
    with pytest.raises(ValueError, match=r"\[H, W\] or \[H, W, 3\]"):
        fig.add_axes((0, 0, 10, 10)).image(np.zeros((2, 2, 4)))


def test_legend_columns_wrap_its_entries_into_rows():
    fig = Figure(4.0, 3.0, dpi=100)
    ax = fig.add_axes((40, 10, 390, 280), xlim=(0.0, 1.0), ylim=(0.0, 1.0), legend=True, legend_columns=2)
    colours = [(255, 0, 0), (0, 0, 255), (0, 160, 0), (200, 0, 200)]
    for i, colour in enumerate(colours):  # curves off-panel: only their legend handles show
        ax.curve(np.array([0.0, 1.0]), np.array([5.0, 5.0]), colour, width=2.0, label=f"entry {i}")
    img = _pixels(fig)

    def where(colour):
        rows, cols = np.nonzero((np.abs(img - np.array(colour)) < 30).all(-1))
        return rows.mean(), cols.min()

    (r0, c0), (r1, c1), (r2, c2), (r3, c3) = (where(c) for c in colours)
    assert abs(r0 - r1) < 1 and abs(r2 - r3) < 1 and r2 > r0 + 5  # two rows
    assert abs(c0 - c2) < 1 and abs(c1 - c3) < 1 and c1 > c0 + 20  # two aligned columns


def test_log_axis_without_limits_pads_its_data_in_decades():
    fig = Figure(2.0, 2.0, dpi=100)
    ax = fig.add_axes((20, 20, 180, 180), ylog=True)
    ax.curve(np.arange(4.0), np.array([1e-3, 0.0, 1e-1, 1.0]), "k")  # the zero is left out
    (_, _), (y0, y1) = ax._limits()
    np.testing.assert_allclose(np.log10([y0, y1]), [-3.15, 0.15], atol=1e-12)


def test_figure_text_is_anchored_where_asked():
    fig = Figure(3.0, 1.0, dpi=100)
    fig.text(10, 50, "left", size=12, anchor="lm")
    dark_cols = np.nonzero((_pixels(fig).sum(-1) < 300).any(0))[0]
    assert 10 <= dark_cols.min() < 14 and dark_cols.max() < 150
