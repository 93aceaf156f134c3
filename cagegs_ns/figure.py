"""A raster figure drawn with numpy and Pillow: panels with a frame, ticks and tick labels, point
sets, line segments, curves on linear or log axes, shaded spans, images, a legend and titles.

The cage report has ten panels and thousands of points; matplotlib needs about a second to draw it
(mostly creating its tick objects) and half a second to import. This draws the same kind of figure
in a few tens of milliseconds.

Drawing is deferred: panels collect what they show in data coordinates, and :meth:`Figure.png`
fixes each panel's limits, then paints in layers: shaded spans, points (alpha-blended, each point
composited once per stamp), lines (these three supersampled and reduced, so edges are smooth),
then images (nearest neighbour), frames, ticks and text at the final resolution, so they stay crisp.

Coordinates: figure boxes are ``(x0, y0, x1, y1)`` in pixels, y down; data y grows upwards.
"""

from __future__ import annotations

import importlib.util
import io
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

SUPERSAMPLE = 2
"""Geometry (spans, points, lines) is drawn at this many pixels per output pixel, then reduced."""

MARGIN = 0.05
"""Fraction of the data range added on each side of an autoscaled axis (matplotlib's default)."""

TAB10 = {
    "tab:blue": (31, 119, 180),
    "tab:orange": (255, 127, 14),
    "tab:green": (44, 160, 44),
    "tab:red": (214, 39, 40),
    "tab:purple": (148, 103, 189),
    "tab:brown": (140, 86, 75),
    "tab:pink": (227, 119, 194),
    "tab:gray": (127, 127, 127),
    "tab:olive": (188, 189, 34),
    "tab:cyan": (23, 190, 207),
}
CYCLE = tuple(TAB10)
"""Colours given to curves in turn (matplotlib's default cycle)."""

_MINUS = "\u2212"
_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")

Color = str | tuple[int, int, int]


def rgb(color: Color) -> tuple[int, int, int]:
    """An RGB triple from a triple, ``"k"``, ``"w"``, a ``"tab:…"`` name or a grey level string
    (``"0.92"``, as matplotlib)."""
    if isinstance(color, tuple):
        return color
    if color == "k":
        return (0, 0, 0)
    if color == "w":
        return (255, 255, 255)
    if color in TAB10:
        return TAB10[color]
    try:
        level = float(color)
    except ValueError:
        raise ValueError(
            f"unknown colour {color!r}: give an RGB triple, 'k', 'w', a tab: name or a grey level"
        ) from None
    v = round(255 * min(max(level, 0.0), 1.0))
    return (v, v, v)


@lru_cache(maxsize=1)
def _font_path() -> str | None:
    """DejaVu Sans, as matplotlib ships it (found without importing matplotlib)."""
    spec = importlib.util.find_spec("matplotlib")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        path = Path(folder) / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf"
        if path.is_file():
            return str(path)
    return None


@lru_cache(maxsize=16)
def font(size_px: int):
    """A TrueType font of ``size_px`` pixels: DejaVu Sans, else Pillow's own."""
    from PIL import ImageFont

    path = _font_path()
    if path is not None:
        return ImageFont.truetype(path, size_px)
    try:
        return ImageFont.load_default(size_px)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def points_to_px(points: float, dpi: float) -> float:
    """Typographic points (1/72 inch) in pixels at ``dpi``."""
    return points * dpi / 72.0


def font_px(size: float, dpi: float) -> int:
    """A font size in points as whole pixels (at least one) at ``dpi``."""
    return max(1, round(points_to_px(size, dpi)))


def nice_ticks(lo: float, hi: float, max_intervals: int = 6) -> np.ndarray:
    """Ticks inside ``[lo, hi]`` at the smallest round step (1, 2, 2.5 or 5 × 10^k) of at least
    ``(hi - lo) / max_intervals`` that leaves two ticks in the range (matplotlib's ``MaxNLocator``)."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.array([lo]) if math.isfinite(lo) else np.zeros(0)
    raw = (hi - lo) / max_intervals
    base = 10.0 ** math.floor(math.log10(raw))
    values = np.zeros(0)
    for mult in (1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 25.0, 50.0):
        step = mult * base
        if step < raw:
            continue
        values = np.arange(math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9) + 1) * step
        if values.size >= 2:
            break
    return np.where(np.abs(values) < base * 1e-9, 0.0, values)


def tick_labels(values: np.ndarray) -> list[str]:
    """Labels with as many decimals as the smallest step between ticks needs, the same for all, with
    a typographic minus (``−0.5``, ``0.0``, ``0.5``)."""
    if values.size == 0:
        return []
    step = float(np.min(np.diff(values))) if values.size > 1 else abs(float(values[0])) or 1.0
    decimals = 0
    while decimals < 10 and abs(round(step * 10**decimals) - step * 10**decimals) > 1e-6 * 10**decimals:
        decimals += 1
    out = []
    for v in values:
        text = f"{v:.{decimals}f}"
        if float(text) == 0.0:
            text = text.lstrip("-")
        out.append(text.replace("-", _MINUS))
    return out


def decade_label(value: float) -> str:
    """``10⁻³`` for a power of ten, ``""`` otherwise (labels of a log axis)."""
    exponent = round(math.log10(value)) if value > 0 else 0
    if value <= 0 or not math.isclose(value, 10.0**exponent, rel_tol=1e-9):
        return ""
    return "10" + str(exponent).translate(_SUPERSCRIPT)


def _dash_runs(xy: np.ndarray, on: float, off: float) -> list[np.ndarray]:
    """The "on" pieces of a polyline ([K, 2] pixels) dashed with ``on``/``off`` lengths (pixels)."""
    seg = np.diff(xy, axis=0)
    length = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    period = on + off
    runs = []
    start = 0.0
    while start < length[-1]:
        stop = min(start + on, length[-1])
        inside = (length > start) & (length < stop)
        s = np.concatenate([[start], length[inside], [stop]])
        pts = np.stack([np.interp(s, length, xy[:, 0]), np.interp(s, length, xy[:, 1])], axis=1)
        runs.append(pts)
        start += period
    return runs


def _resample(xy: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` pixels along a polyline ([K, 2] pixels, NaN rows break it)."""
    out = []
    for a, b in zip(xy[:-1], xy[1:], strict=True):
        if np.isfinite(a).all() and np.isfinite(b).all():
            n = max(1, int(np.hypot(*(b - a)) / spacing))
            out.append(a + (b - a) * (np.arange(n) / n)[:, None])
    finite = xy[np.isfinite(xy).all(1)]
    out.append(finite[-1:])
    return np.concatenate(out)


@dataclass
class _Points:
    xy: np.ndarray
    color: tuple[int, int, int]
    alpha: float
    size_px: float


@dataclass
class _Curve:
    xy: np.ndarray  # [K, 2] data; NaN breaks the curve
    color: tuple[int, int, int]
    width_px: float
    dash: tuple[float, float] | None = None
    label: str | None = None


@dataclass
class _Text:
    x: float  # data x
    y: float  # axes fraction
    text: str
    size_px: int


@dataclass
class Axes:
    """One panel. Add what it shows, then let :meth:`Figure.png` draw it. Sizes are in points."""

    box: tuple[float, float, float, float]
    dpi: float
    title: str | None = None
    title_size: float = 9.0
    xlabel: str | None = None
    label_size: float = 10.0
    tick_size: float = 10.0
    equal: bool = False
    ylog: bool = False
    max_intervals: int | None = None
    xlim: tuple[float, float] | None = None
    ylim: tuple[float, float] | None = None
    legend: bool = False
    legend_size: float = 8.0
    legend_columns: int | None = None
    """Legend entries per row (None: all in one row)."""
    ticks: bool = True
    """Tick marks and tick labels on both axes (:meth:`image` turns them off)."""
    _image: np.ndarray | None = None
    _points: list[_Points] = field(default_factory=list)
    _segments: list[tuple[np.ndarray, tuple[int, int, int], float, float]] = field(default_factory=list)
    _curves: list[_Curve] = field(default_factory=list)
    _spans: list[tuple[float, float, tuple[int, int, int]]] = field(default_factory=list)
    _texts: list[_Text] = field(default_factory=list)

    def points(self, xy: np.ndarray, color: Color, alpha: float = 1.0, size: float = 1.0) -> None:
        """Round markers of diameter ``size`` (points) at ``xy`` [K, 2]."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        self._points.append(_Points(xy, rgb(color), alpha, points_to_px(size, self.dpi)))

    def segments(self, seg: np.ndarray, color: Color = "k", width: float = 1.0, alpha: float = 1.0) -> None:
        """Line segments ``seg`` [S, 2, 2] (start and end) of ``width`` points."""
        seg = np.asarray(seg, dtype=np.float64).reshape(-1, 2, 2)
        self._segments.append((seg, rgb(color), points_to_px(width, self.dpi), alpha))

    def curve(
        self,
        x: np.ndarray,
        y: np.ndarray,
        color: Color,
        width: float = 1.0,
        dashed: bool = False,
        label: str | None = None,
    ) -> None:
        """A polyline through (x, y) of ``width`` points; NaNs break it. ``dashed`` draws matplotlib's
        dash pattern (3.7 on, 1.6 off, in line widths); ``label`` enters it in the legend."""
        xy = np.stack([np.asarray(x, np.float64), np.asarray(y, np.float64)], axis=1)
        w = points_to_px(width, self.dpi)
        dash = (3.7 * w, 1.6 * w) if dashed else None
        self._curves.append(_Curve(xy, rgb(color), w, dash, label))

    def span_x(self, x0: float, x1: float, color: Color) -> None:
        """A shaded band from x0 to x1 over the panel's height."""
        self._spans.append((x0, x1, rgb(color)))

    def text(self, x: float, y_fraction: float, text: str, size: float) -> None:
        """Text whose top left is at data x and at ``y_fraction`` of the panel's height."""
        self._texts.append(_Text(x, y_fraction, text, font_px(size, self.dpi)))

    def image(self, img: np.ndarray) -> None:
        """Show ``img`` ([H, W] grey levels or [H, W, 3] RGB, in [0, 1]) over the whole panel, each
        pixel a block (nearest neighbour), without ticks. The panel shrinks about its centre to the
        image's aspect ratio, as matplotlib's ``imshow`` does."""
        img = np.asarray(img, dtype=np.float64)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        if img.ndim != 3 or img.shape[2] != 3 or 0 in img.shape:
            raise ValueError(f"an image is [H, W] or [H, W, 3], got shape {img.shape}")
        self._image = np.rint(np.clip(np.nan_to_num(img), 0.0, 1.0) * 255).astype(np.uint8)
        x0, y0, x1, y1 = self.box
        h, w = img.shape[:2]
        scale = min((x1 - x0) / w, (y1 - y0) / h)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        self.box = (cx - w * scale / 2, cy - h * scale / 2, cx + w * scale / 2, cy + h * scale / 2)
        self.ticks = False

    def px(self, size: float) -> int:
        """A font size in points as whole pixels at the panel's resolution."""
        return font_px(size, self.dpi)

    def intervals(self, axis: int) -> int:
        """The most tick intervals on an axis (0: x, 1: y): ``max_intervals``, else as many as fit
        labels three (x) or two (y) label heights apart, between 1 and 9 (matplotlib's "auto")."""
        if self.max_intervals is not None:
            return self.max_intervals
        length_pt = (self.box[2 + axis] - self.box[axis]) * 72.0 / self.dpi
        return int(min(max(length_pt // (self.tick_size * (3 if axis == 0 else 2)), 1), 9))

    # -- limits and mapping

    def _data_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        chunks = [p.xy for p in self._points]
        chunks += [s[0].reshape(-1, 2) for s in self._segments]
        chunks += [c.xy for c in self._curves]
        if not chunks:
            return np.array([0.0, 0.0]), np.array([1.0, 1.0])
        xy = np.concatenate(chunks)
        xy = xy[np.isfinite(xy).all(1)]
        if xy.size == 0:
            return np.array([0.0, 0.0]), np.array([1.0, 1.0])
        return xy.min(0), xy.max(0)

    def _limits(self) -> tuple[tuple[float, float], tuple[float, float]]:
        lo, hi = self._data_bounds()
        lims = []
        for i, given in enumerate((self.xlim, self.ylim)):
            if given is not None:
                lims.append((float(given[0]), float(given[1])))
                continue
            a, b = float(lo[i]), float(hi[i])
            if i == 1 and self.ylog:
                lims.append(self._log_limits())
                continue
            if b <= a:
                pad = abs(a) * 0.05 or 0.05
                a, b = a - pad, b + pad
            pad = (b - a) * MARGIN
            lims.append((a - pad, b + pad))
        (x0, x1), (y0, y1) = lims
        if self.equal and not self.ylog:
            # matplotlib's aspect "equal", adjustable "datalim": widen one range about its centre
            w_px, h_px = self.box[2] - self.box[0], self.box[3] - self.box[1]
            per_px = max((x1 - x0) / w_px, (y1 - y0) / h_px)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            x0, x1 = cx - per_px * w_px / 2, cx + per_px * w_px / 2
            y0, y1 = cy - per_px * h_px / 2, cy + per_px * h_px / 2
        return (x0, x1), (y0, y1)

    def _log_limits(self) -> tuple[float, float]:
        """Autoscaled log-axis limits: the positive data padded by :data:`MARGIN` in decades."""
        ys = np.concatenate([c.xy[:, 1] for c in self._curves] + [p.xy[:, 1] for p in self._points] + [[]])
        ys = ys[np.isfinite(ys) & (ys > 0)]
        if ys.size == 0:
            return 0.1, 10.0
        a, b = math.log10(float(ys.min())), math.log10(float(ys.max()))
        if b <= a:
            a, b = a - 0.5, b + 0.5
        pad = (b - a) * MARGIN
        return 10.0 ** (a - pad), 10.0 ** (b + pad)

    def _mapper(self):
        (x0, x1), (y0, y1) = self._limits()
        bx0, by0, bx1, by1 = self.box
        ty = np.log10 if self.ylog else (lambda v: v)
        ly0, ly1 = (math.log10(y0), math.log10(y1)) if self.ylog else (y0, y1)

        def to_px(xy: np.ndarray) -> np.ndarray:
            xy = np.asarray(xy, dtype=np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                yv = ty(xy[..., 1])
            px = bx0 + (xy[..., 0] - x0) / (x1 - x0) * (bx1 - bx0)
            py = by1 - (yv - ly0) / (ly1 - ly0) * (by1 - by0)
            return np.stack([px, py], axis=-1)

        return to_px, (x0, x1), (y0, y1)


class Figure:
    """A white figure of ``width`` × ``height`` inches at ``dpi``."""

    def __init__(self, width: float, height: float, dpi: float = 80.0):
        self.dpi = dpi
        self.size = (round(width * dpi), round(height * dpi))
        self.axes: list[Axes] = []
        self._texts: list[tuple[float, float, str, int, str]] = []

    def grid(
        self,
        height_ratios: list[float],
        ncols: int,
        *,
        left: float,
        right: float,
        bottom: float,
        top: float,
        wspace: float,
        hspace: float,
    ) -> list[list[tuple[float, float, float, float]]]:
        """Cell boxes (pixels) of a grid laid out as matplotlib's ``GridSpec``: edges as figure
        fractions from the bottom left, gaps as fractions of the mean cell size."""
        w, h = self.size
        nrows = len(height_ratios)
        cell_w = (right - left) * w / (ncols + wspace * (ncols - 1))
        mean_h = (top - bottom) * h / (nrows + hspace * (nrows - 1))
        heights = [mean_h * nrows * r / sum(height_ratios) for r in height_ratios]
        boxes, y = [], (1.0 - top) * h
        for rh in heights:
            row = []
            for c in range(ncols):
                x = left * w + c * cell_w * (1 + wspace)
                row.append((x, y, x + cell_w, y + rh))
            boxes.append(row)
            y += rh + hspace * mean_h
        return boxes

    def add_axes(self, box: tuple[float, float, float, float], **settings) -> Axes:
        """A panel filling ``box`` (pixels); ``settings`` are :class:`Axes` fields."""
        ax = Axes(box=box, dpi=self.dpi, **settings)
        self.axes.append(ax)
        return ax

    def suptitle(self, text: str, y_px: float, size: float = 12.0) -> None:
        """A centred title whose top is ``y_px`` below the figure's top."""
        self.text(self.size[0] / 2, y_px, text, size)

    def text(self, x_px: float, y_px: float, text: str, size: float = 10.0, anchor: str = "ma") -> None:
        """Text at pixel (x_px, y_px) of the figure; ``anchor`` as Pillow's (default: its top
        centre)."""
        self._texts.append((x_px, y_px, text, font_px(size, self.dpi), anchor))

    # -- drawing

    def png(self) -> bytes:
        """The figure as PNG bytes."""
        from PIL import Image, ImageDraw

        w, h = self.size
        ss = SUPERSAMPLE
        canvas = np.full((h * ss, w * ss, 3), 255, dtype=np.uint8)
        mapped = [ax._mapper() for ax in self.axes]
        for ax, (to_px, _, _) in zip(self.axes, mapped, strict=True):
            self._spans_and_points(canvas, ax, to_px)
        image = Image.fromarray(canvas, "RGB")
        draw = ImageDraw.Draw(image, "RGBA")
        for ax, (to_px, _, _) in zip(self.axes, mapped, strict=True):
            self._lines(draw, ax, to_px)
        image = image.reduce(ss)
        for ax in self.axes:
            if ax._image is not None:
                x0, y0, x1, y1 = (round(v) for v in ax.box)
                block = Image.fromarray(ax._image, "RGB").resize((x1 - x0, y1 - y0), Image.NEAREST)
                image.paste(block, (x0, y0))
        draw = ImageDraw.Draw(image, "RGBA")
        for ax, (to_px, xlim, ylim) in zip(self.axes, mapped, strict=True):
            self._frame(draw, ax, to_px, xlim, ylim)
        for x_px, y_px, text, size, anchor in self._texts:
            draw.text((x_px, y_px), text, fill=(0, 0, 0), font=font(size), anchor=anchor)
        buf = io.BytesIO()
        image.save(buf, format="PNG", compress_level=3)
        return buf.getvalue()

    def _spans_and_points(self, canvas: np.ndarray, ax: Axes, to_px) -> None:
        ss = SUPERSAMPLE
        bx0, by0, bx1, by1 = (round(v * ss) for v in ax.box)
        for x0, x1, color in ax._spans:
            a = to_px(np.array([[x0, 1.0], [x1, 1.0]]))[:, 0] * ss
            c0, c1 = max(bx0, round(a.min())), min(bx1, round(a.max()))
            canvas[by0:by1, c0:c1] = color
        ww = canvas.shape[1]
        flat = canvas.reshape(-1, 3)
        for p in ax._points:
            px = to_px(p.xy) * ss
            px = px[np.isfinite(px).all(1)]
            d = max(1, round(p.size_px * ss))
            offs = np.arange(d) - (d - 1) / 2.0
            oy, ox = np.meshgrid(offs, offs, indexing="ij")
            keep = ox**2 + oy**2 <= (d / 2.0) ** 2 + 0.25 if d > 2 else np.ones_like(ox, dtype=bool)
            cols = np.floor(px[:, None, 0] + ox[keep][None]).astype(np.int64).ravel()
            rows = np.floor(px[:, None, 1] + oy[keep][None]).astype(np.int64).ravel()
            inside = (cols >= bx0) & (cols < bx1) & (rows >= by0) & (rows < by1)
            hit, counts = np.unique(rows[inside] * ww + cols[inside], return_counts=True)
            # each stamp composites once: n stamps of alpha a leave (1 - a)^n of what was there
            keep_frac = ((1.0 - p.alpha) ** counts).astype(np.float32)[:, None]
            blended = flat[hit] * keep_frac + np.asarray(p.color, np.float32) * (1.0 - keep_frac)
            flat[hit] = np.rint(blended).astype(np.uint8)

    def _lines(self, draw, ax: Axes, to_px) -> None:
        ss = SUPERSAMPLE
        for seg, color, width, alpha in ax._segments:
            px = to_px(seg) * ss
            fill = (*color, round(255 * alpha))
            lw = max(1, math.ceil(width * ss))
            for (xa, ya), (xb, yb) in px:
                draw.line([(xa, ya), (xb, yb)], fill=fill, width=lw)
        for c in ax._curves:
            px = to_px(c.xy) * ss
            fill = (*c.color, 255)
            lw = max(1, round(c.width_px * ss))
            finite = np.isfinite(px).all(1)
            breaks = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
            for start, stop in zip(breaks[::2], breaks[1::2], strict=True):
                piece = px[start:stop]
                runs = [piece] if c.dash is None else _dash_runs(piece, c.dash[0] * ss, c.dash[1] * ss)
                for run in runs:
                    if len(run) == 1:
                        draw.point([tuple(run[0])], fill=fill)
                    else:
                        draw.line([tuple(q) for q in run], fill=fill, width=lw, joint="curve")

    def _frame(self, draw, ax: Axes, to_px, xlim, ylim) -> None:
        x0, y0, x1, y1 = ax.box
        tick_len = points_to_px(3.5, self.dpi)
        pad = points_to_px(3.5, self.dpi)
        tick_font = font(ax.px(ax.tick_size))

        def x_px(values: np.ndarray) -> np.ndarray:
            return to_px(np.stack([values, np.ones_like(values)], 1))[:, 0]

        def y_px(values: np.ndarray) -> np.ndarray:
            return to_px(np.stack([np.full_like(values, xlim[0]), values], 1))[:, 1]

        xt = nice_ticks(*xlim, ax.intervals(0)) if ax.ticks else np.zeros(0)
        for value, label in zip(x_px(xt), tick_labels(xt), strict=True):
            draw.line([(value, y1), (value, y1 + tick_len)], fill=(0, 0, 0), width=1)
            draw.text((value, y1 + tick_len + pad), label, fill=(0, 0, 0), font=tick_font, anchor="mt")
        # y ticks
        if not ax.ticks:
            yt, labels = np.zeros(0), []
        elif ax.ylog:
            lo, hi = math.floor(math.log10(ylim[0])), math.ceil(math.log10(ylim[1]))
            decades = [10.0**e for e in range(lo, hi + 1) if ylim[0] <= 10.0**e <= ylim[1]]
            minor = [
                m * 10.0**e
                for e in range(lo, hi + 1)
                for m in range(2, 10)
                if ylim[0] <= m * 10.0**e <= ylim[1]
            ]
            for py in y_px(np.array(minor)):
                draw.line([(x0 - tick_len * 0.57, py), (x0, py)], fill=(0, 0, 0), width=1)
            yt = np.array(decades)
            labels = [decade_label(v) for v in decades]
        else:
            yt = nice_ticks(*ylim, ax.intervals(1))
            labels = tick_labels(yt)
        for py, label in zip(y_px(yt), labels, strict=True):
            draw.line([(x0 - tick_len, py), (x0, py)], fill=(0, 0, 0), width=1)
            draw.text((x0 - tick_len - pad, py), label, fill=(0, 0, 0), font=tick_font, anchor="rm")
        draw.rectangle([x0, y0, x1, y1], outline=(0, 0, 0), width=1)
        for t in ax._texts:
            px = float(x_px(np.array([t.x]))[0])
            py = y1 - t.y * (y1 - y0)
            draw.text((px, py), t.text, fill=(0, 0, 0), font=font(t.size_px), anchor="la")
        if ax.title:
            draw.text(((x0 + x1) / 2, y0 - points_to_px(6.0, self.dpi)), ax.title, fill=(0, 0, 0),
                      font=font(ax.px(ax.title_size)), anchor="md")  # fmt: skip
        if ax.xlabel:
            below = y1 + (tick_len + pad + ax.px(ax.tick_size) if ax.ticks else 0.0) + pad
            draw.text(
                ((x0 + x1) / 2, below),
                ax.xlabel,
                fill=(0, 0, 0),
                font=font(ax.px(ax.label_size)),
                anchor="mt",
            )
        if ax.legend:
            self._legend(draw, ax, to_px)

    def _legend(self, draw, ax: Axes, to_px) -> None:
        entries = [c for c in ax._curves if c.label]
        if not entries:
            return
        em = ax.px(ax.legend_size)
        f = font(em)
        handle = 2.0 * em
        widths = [handle + 0.8 * em + draw.textlength(c.label, font=f) for c in entries]
        ncols = min(len(entries), ax.legend_columns or len(entries))
        nrows = math.ceil(len(entries) / ncols)
        col_w = [max(widths[j::ncols]) for j in range(ncols)]
        box_w = 0.4 * em + sum(col_w) + em * (ncols - 1) + 0.4 * em
        box_h = 1.6 * em * nrows - 0.2 * em * (nrows - 1)  # rows 1.4 em apart
        x0, y0, x1, y1 = ax.box
        inset = 0.5 * em
        corners = {
            "upper right": (x1 - inset - box_w, y0 + inset),
            "upper left": (x0 + inset, y0 + inset),
            "lower left": (x0 + inset, y1 - inset - box_h),
            "lower right": (x1 - inset - box_w, y1 - inset - box_h),
        }
        # matplotlib's "best": the corner whose box covers the least of the curves (sampled along
        # their length, so that a straight stretch across a box counts too)
        verts = np.concatenate([_resample(to_px(c.xy), 2.0) for c in ax._curves])

        def covered(corner: tuple[float, float]) -> int:
            cx, cy = corner
            inside = (verts[:, 0] >= cx) & (verts[:, 0] <= cx + box_w)
            return int((inside & (verts[:, 1] >= cy) & (verts[:, 1] <= cy + box_h)).sum())

        bx, by = min(corners.values(), key=covered)
        draw.rounded_rectangle([bx, by, bx + box_w, by + box_h], radius=3, fill=(255, 255, 255, 204),
                               outline=(204, 204, 204), width=1)  # fmt: skip
        for i, c in enumerate(entries):
            row, col = divmod(i, ncols)
            x = bx + 0.4 * em + sum(col_w[:col]) + em * col
            mid = by + 0.8 * em + 1.4 * em * row
            lw = max(1, round(c.width_px))
            if c.dash is None:
                draw.line([(x, mid), (x + handle, mid)], fill=(*c.color, 255), width=lw)
            else:
                for run in _dash_runs(np.array([[x, mid], [x + handle, mid]]), *c.dash):
                    draw.line([tuple(q) for q in run], fill=(*c.color, 255), width=lw)
            draw.text((x + handle + 0.8 * em, mid), c.label, fill=(0, 0, 0), font=f, anchor="lm")
