"""The report PNGs' common parts, drawn with matplotlib's object API: a ``Figure`` on the Agg canvas
(never pyplot: no global figure state, so a figure may be drawn in a worker thread), each setting
given per figure or per artist (matplotlib's global ``rcParams`` are left as they are).

matplotlib is imported on the first drawing, not with the package (a job's figures are drawn in a
plotting process, which loads it while the job begins: :mod:`cagegs_ns.plotting_worker`). Before the
import,
:func:`cagegs_ns.io.cache_dirs.keep_tool_caches_private` points matplotlib's config and font-cache
folder at ours unless the user chose one (``MPLCONFIGDIR``), so that drawing writes nothing into
``~/.config`` or ``~/.cache/matplotlib``.
"""

from __future__ import annotations

import io
import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

CYCLE = (
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:gray",
    "tab:olive",
    "tab:cyan",
)
"""Colours given to curves in turn (matplotlib's default cycle, named here so that a user's style
file does not change the reports)."""

PNG_COMPRESS_LEVEL = 3
"""zlib level of the written PNGs (a little larger than the default level, and faster to write)."""

_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _use_private_caches() -> None:
    from cagegs_ns.io.cache_dirs import keep_tool_caches_private

    keep_tool_caches_private()


def _import_and_warm() -> None:
    """Imports what the figures use and draws a tiny one (loading the font and the PNG writer)."""
    fig = new_figure(0.2, 0.2, dpi=50)
    fig.text(0.5, 0.5, "0")
    segments(fig.add_axes((0.0, 0.0, 1.0, 1.0)), np.zeros((1, 2, 2)))
    log_y(fig.axes[0])
    png_bytes(fig)


def new_figure(width: float, height: float, dpi: float) -> Figure:
    """A white figure of ``width`` × ``height`` inches at ``dpi`` (each rounded to whole pixels), on
    its own Agg canvas."""
    _use_private_caches()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    size = (round(width * dpi) / dpi, round(height * dpi) / dpi)
    fig = Figure(figsize=size, dpi=dpi, facecolor="white", edgecolor="white")
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig: Figure) -> bytes:
    """The figure drawn at its own size and resolution, as PNG bytes."""
    buf = io.BytesIO()
    fig.canvas.print_png(buf, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return buf.getvalue()


def axes_at(fig: Figure, box: tuple[float, float, float, float]) -> Axes:
    """A panel filling ``box`` = (x0, y0, x1, y1), in pixels from the figure's top left."""
    w, h = fig.bbox.width, fig.bbox.height
    x0, y0, x1, y1 = box
    return fig.add_axes((x0 / w, 1.0 - y1 / h, (x1 - x0) / w, (y1 - y0) / h))


def panel_title(ax: Axes, text: str, size: float) -> None:
    """A panel title at its fixed place above the frame (a given place skips matplotlib's search
    for overlapping labels) and in plain text (a ``$`` in a file name starts no formula)."""
    ax.set_title(text, fontsize=size, y=1.0, parse_math=False)


def points(ax: Axes, xy: np.ndarray, color: str, alpha: float = 1.0, size: float = 1.0) -> None:
    """Round markers of diameter ``size`` (points) at ``xy`` [K, 2] (one marker stamp per point,
    which draws far faster than a scatter collection)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    ax.plot(xy[:, 0], xy[:, 1], ls="none", marker="o", ms=size, mew=0, color=color, alpha=alpha)


def segments(ax: Axes, seg: np.ndarray, color: str = "k", width: float = 1.0, alpha: float = 1.0) -> None:
    """Line segments ``seg`` [S, 2, 2] (start and end) of ``width`` points; they count towards the
    panel's autoscaled limits."""
    from matplotlib.collections import LineCollection

    ax.add_collection(
        LineCollection(np.asarray(seg, np.float64), colors=color, linewidths=width, alpha=alpha)
    )


def equal_limits(ax: Axes, xlim: tuple[float, float], ylim: tuple[float, float]) -> None:
    """Limits that hold ``xlim`` × ``ylim``, one of them widened about its centre so that a data unit
    is as long across as up the panel (what aspect ``"equal"`` with adjustable ``"datalim"`` does
    to autoscaled limits, for given ones)."""
    pos = ax.get_position()
    w_px, h_px = pos.width * ax.figure.bbox.width, pos.height * ax.figure.bbox.height
    (x0, x1), (y0, y1) = (float(v) for v in xlim), (float(v) for v in ylim)
    per_px = max((x1 - x0) / w_px, (y1 - y0) / h_px)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    ax.set_xlim(cx - per_px * w_px / 2, cx + per_px * w_px / 2)
    ax.set_ylim(cy - per_px * h_px / 2, cy + per_px * h_px / 2)


def decade_label(value: float) -> str:
    """``10⁻³`` for a power of ten, ``""`` otherwise: labels of a log axis in plain text
    (matplotlib's own labels are formulas, whose parser costs a noticeable part of a figure)."""
    exponent = round(math.log10(value)) if value > 0 else 0
    if value <= 0 or not math.isclose(value, 10.0**exponent, rel_tol=1e-9):
        return ""
    return "10" + str(exponent).translate(_SUPERSCRIPT)


def log_y(ax: Axes, limits: tuple[float, float] | None = None) -> None:
    """A log y axis labelled at its decades (:func:`decade_label`), its minor ticks unlabelled, with
    ``limits`` when given."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yscale("log")
    if limits is not None:
        ax.set_ylim(*limits)
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: decade_label(v)))
    ax.yaxis.set_minor_formatter(NullFormatter())
