"""A PNG report of a cage pair: point sets and cages from three views, plus the loss curve of a
learned pair."""

from __future__ import annotations

import io
import math
import queue
import weakref
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.cage.learn import LearnedCages
from cagegs_ns.ops.mvc import mean_value_coordinates_chunked
from cagegs_ns.threads import Background
from cagegs_ns.types import Cage

# (horizontal axis, vertical axis, title) in a y-up frame.
_VIEWS = ((0, 1, "front (x, y)"), (2, 1, "side (z, y)"), (0, 2, "top (x, z)"))


def _np(t: Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def _subsample(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    if points.shape[0] <= count:
        return points
    return points[np.random.default_rng(seed).choice(points.shape[0], count, replace=False)]


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


LOSS_RANGE_DECADES = 6.0
"""The loss panel spans at most this many decades below the largest value."""


def loss_limits(curves: list[np.ndarray]) -> tuple[float, float]:
    """Log-scale y limits that show every curve: from the lowest curve's typical values (its 5th
    percentile of positive values) up to the largest value, at most :data:`LOSS_RANGE_DECADES`
    decades apart (values below are drawn at the floor)."""
    positive = [c[np.isfinite(c) & (c > 0)] for c in curves]
    positive = [c for c in positive if c.size]
    if not positive:
        return 1e-3, 1.0
    hi = max(float(c.max()) for c in positive)
    lo = min(float(np.percentile(c, 5)) for c in positive)
    lo = max(lo, hi * 10.0**-LOSS_RANGE_DECADES)
    return lo / 1.5, hi * 1.5


def preload_drawing() -> None:
    """Imports what drawing a report needs (matplotlib: about half a second) and loads its font, so
    that a later drawing starts at once. Meant for a thread that runs while the cage is learned."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection  # noqa: F401
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter  # noqa: F401

    fig = Figure(figsize=(1, 1), dpi=10)
    FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, "0")
    fig.savefig(io.BytesIO(), format="png")  # also loads the image writer's plug-ins


def render_report(
    learned: LearnedCages,
    source_points: Tensor,
    target_points: Tensor,
    max_points: int = 4000,
    title: str | None = None,
) -> bytes:
    """Render the report of a learned cage pair as PNG bytes.

    Rows: source samples with C_s; target samples; deformed source samples with C_s→t over the
    target; each seen from the front, the side and the top (y up). A fourth row shows the loss
    curve (total and each term, log scale, see :func:`loss_limits`). Everything is drawn in the
    normalised frames used for learning, so source and target are comparable whatever their world
    placement.

    Args:
        learned: the result of ``learn_cages``.
        source_points: [P, 3] source samples in the source's world frame.
        target_points: [Q, 3] target samples (as passed to ``learn_cages``).
        max_points: points drawn per set.
        title: optional figure title.
    """
    return report_drawing(learned, source_points, target_points, max_points, title)()


def report_drawing(
    learned: LearnedCages,
    source_points: Tensor,
    target_points: Tensor,
    max_points: int = 4000,
    title: str | None = None,
) -> Callable[[], bytes]:
    """:func:`render_report` in two steps: what the figure shows is gathered on the CPU now, and the
    function returned draws it (PNG bytes). The drawing reads none of the caller's tensors, so it
    may run in another thread while the caller goes on. Arguments as for :func:`render_report`."""
    src = _subsample(_normalised(source_points, learned.source_center, learned.source_scale), max_points, 0)
    tgt = _subsample(_normalised(target_points, learned.target_center, learned.target_scale), max_points, 1)
    return partial(_render, src, tgt, *_learned_parts(learned), title)


def _normalised(points: Tensor, center: Tensor, scale: Tensor) -> np.ndarray:
    """``points`` in the frame ``(points - center) / scale``, in float64 on the CPU."""
    return _np((points.detach().cpu().to(torch.float64) - center.cpu()) / scale.cpu())


def _learned_parts(learned: LearnedCages) -> tuple[Cage, Cage, list[dict[str, float]], str]:
    """What the figure shows of a learned pair besides the samples: both cages in the normalised
    frames (on the CPU), the loss curve and the loss panel's title."""
    cage_src, cage_dst = (c.to("cpu") for c in learned.normalised_cages())
    loss_title = (
        f"loss — Chamfer (normalised) {learned.chamfer_before:.3g} → {learned.chamfer_after:.3g}, "
        f"{learned.timings.get('total', float('nan')):.1f} s"
    )
    return cage_src, cage_dst, [dict(rec) for rec in learned.losses], loss_title


class ReportDrawing:
    """The report of a cage pair that is still being learned (:func:`render_report`'s figure),
    drawn in a thread of its own in two phases so that most of the drawing overlaps the learning.

    The thread starts at once with matplotlib's imports (:func:`preload_drawing`). :meth:`start`
    hands it the source and target samples learning starts from; the thread then builds what does
    not depend on the cages (the figure, every panel with its title and ticks, the source and target
    samples in their normalised frames, as ``learn_cages`` computes them). :meth:`finish` hands it the
    learned pair; the thread adds the deformed samples, the cages and the loss panel and writes the
    PNG, which :meth:`result` waits for. Only that thread touches the figure.

    The PNG is the one :func:`render_report` draws from the same samples. Should the learned pair's
    normalisation differ from the one computed from the samples, the figure is drawn anew with the
    learned one.

    When no pair will come (learning failed), :meth:`cancel` ends the thread; dropping the drawing
    does the same, and the thread never keeps the interpreter from exiting.

    Args:
        max_points: points drawn per set.
        title: optional figure title.
    """

    def __init__(self, max_points: int = 4000, title: str | None = None) -> None:
        self._inbox: queue.SimpleQueue[tuple[str, Any] | None] = queue.SimpleQueue()
        # the thread holds the inbox, not this object, so that dropping the object cancels it
        self._thread = Background(
            partial(_draw_in_phases, self._inbox, max_points, title), name="cagegs-report-png"
        )
        weakref.finalize(self, self._inbox.put, None)
        self._state = "new"

    @property
    def started(self) -> bool:
        """Whether :meth:`start` has handed over the samples (and no :meth:`cancel` came)."""
        return self._state in ("started", "finished")

    def start(self, source_points: Tensor, target_points: Tensor) -> None:
        """Hands over the samples learning starts from; the cage-independent part of the figure is
        built from them meanwhile. The tensors must not change until :meth:`finish`.

        Args:
            source_points: [P, 3] source samples, as passed to ``learn_cages``.
            target_points: [Q, 3] target samples, as passed to ``learn_cages``.

        Raises:
            RuntimeError: the drawing was started or cancelled already.
        """
        if self._state != "new":
            raise RuntimeError(f"the report drawing cannot be started: it is {self._state}")
        self._state = "started"
        self._inbox.put(("samples", (source_points.detach().cpu(), target_points.detach().cpu())))

    def finish(self, learned: LearnedCages) -> Callable[[], bytes]:
        """Hands over the learned pair and returns :meth:`result`, which waits for the PNG bytes
        (the figure is completed in the drawing's thread meanwhile).

        Args:
            learned: the result of ``learn_cages`` for the samples given to :meth:`start`.

        Raises:
            RuntimeError: the drawing was not started, or was finished or cancelled already.
        """
        if self._state != "started":
            raise RuntimeError(f"the report drawing cannot be finished: it is {self._state}")
        self._state = "finished"
        frames = tuple(
            t.detach().cpu()
            for t in (
                learned.source_center,
                learned.source_scale,
                learned.target_center,
                learned.target_scale,
            )
        )
        self._inbox.put(("learned", (frames, _learned_parts(learned))))
        return self.result

    def cancel(self) -> None:
        """Ends the thread where it waits for what is still to come (a finished drawing is left to
        complete). :meth:`result` then returns None."""
        if self._state in ("new", "started"):
            self._state = "cancelled"
            self._inbox.put(None)

    def result(self) -> bytes | None:
        """The PNG bytes, once drawn (None after :meth:`cancel`).

        Raises:
            BaseException: whatever the drawing raised.
        """
        return self._thread.result()


def _draw_in_phases(
    inbox: queue.SimpleQueue[tuple[str, Any] | None], max_points: int, title: str | None
) -> bytes | None:
    """The thread of a :class:`ReportDrawing`: None where it is cancelled."""
    from cagegs_ns.ops.chamfer import normalise_points

    preload_drawing()
    message = inbox.get()
    if message is None:
        return None
    source_w, target_w = message[1]
    own_frames = [*normalise_points(source_w, "maxabs")[1:], *normalise_points(target_w, "maxabs")[1:]]
    src = _subsample(_normalised(source_w, *own_frames[:2]), max_points, 0)
    tgt = _subsample(_normalised(target_w, *own_frames[2:]), max_points, 1)
    figure = _Figure(src, tgt, with_loss=True, title=title, ticks_ahead=True)
    message = inbox.get()
    if message is None:
        return None
    frames, parts = message[1]
    if all(
        torch.equal(a.to(torch.float64), b.to(torch.float64)) for a, b in zip(frames, own_frames, strict=True)
    ):
        return figure.finish(*parts)
    src = _subsample(_normalised(source_w, *frames[:2]), max_points, 0)
    tgt = _subsample(_normalised(target_w, *frames[2:]), max_points, 1)
    return _render(src, tgt, *parts, title)


def render_cage_report(
    cage_src: Cage, cage_dst: Cage, source_points: Tensor, max_points: int = 4000, title: str | None = None
) -> bytes:
    """Render the report of a given (manual) cage pair as PNG bytes: the source samples with C_s and
    the deformed samples with C_s→t, from the front, the side and the top, in the source's
    normalised frame (centred on its bounding box, divided by its largest absolute coordinate).

    Args:
        cage_src: the source cage (world frame).
        cage_dst: the deformed cage (same faces).
        source_points: [P, 3] source samples in the world frame.
        max_points: points drawn.
        title: optional figure title.
    """
    return cage_report_drawing(cage_src, cage_dst, source_points, max_points, title)()


def cage_report_drawing(
    cage_src: Cage, cage_dst: Cage, source_points: Tensor, max_points: int = 4000, title: str | None = None
) -> Callable[[], bytes]:
    """:func:`render_cage_report` in two steps, like :func:`report_drawing`: the data gathered on the
    CPU now, the returned function draws it. Arguments as for :func:`render_cage_report`."""
    from cagegs_ns.ops.chamfer import normalise_points

    pts = source_points.detach().cpu().to(torch.float64)
    pts = pts[torch.isfinite(pts).all(1)]
    _, center, scale = normalise_points(pts, "maxabs")
    norm = lambda v: (v.detach().cpu().to(torch.float64) - center) / scale  # noqa: E731
    src = _subsample(_np(norm(pts)), max_points, 0)
    cs, cd = (
        Cage(norm(cage_src.verts), cage_src.faces.cpu()),
        Cage(norm(cage_dst.verts), cage_src.faces.cpu()),
    )
    return partial(_render, src, None, cs, cd, [], None, title)


def _render(
    src: np.ndarray,
    tgt: np.ndarray | None,
    cage_src: Cage,
    cage_dst: Cage,
    losses: list[dict[str, float]],
    loss_title: str | None,
    title: str | None,
) -> bytes:
    """The report's PNG in one go (see :class:`_Figure`)."""
    return _Figure(src, tgt, with_loss=loss_title is not None, title=title).finish(
        cage_src, cage_dst, losses, loss_title
    )


_PANEL_TICKS = 9
"""Major ticks made ready per axis while the figure is built (a panel with 6 bins shows at most 9).
matplotlib makes the ticks an axis lacks when it draws, and only draws as many as it needs: ticks
made beforehand change nothing in the image but take their cost out of the final rendering."""
_LOG_MINOR_TICKS = 64
"""Minor ticks made ready for the loss panel's log axis (8 a decade, :data:`LOSS_RANGE_DECADES`
and the margins)."""


class _Figure:
    """The report figure in two phases. Construction builds what needs no cages: the figure, its
    panels with titles and ticks, the source samples (first row) and the target samples (second and
    last rows, when there is a target). :meth:`finish` adds the deformed samples, the cages and the
    loss panel and renders the PNG.

    Each panel's limits are computed when the figure is rendered, from everything it holds then, so
    they are those of a figure drawn in one go. Not thread-safe: one thread builds and finishes it.

    Args:
        src: [P, 3] source samples in the source's normalised frame.
        tgt: [Q, 3] target samples in the target's normalised frame, or None (no target row).
        with_loss: leave room for the loss panel (the fourth row).
        title: optional figure title.
        ticks_ahead: also make the panels' tick objects now, which matplotlib would make while
            rendering (for a figure built ahead of its cages; it costs a little in one go, as some
            of them go unused).
    """

    def __init__(
        self,
        src: np.ndarray,
        tgt: np.ndarray | None,
        with_loss: bool,
        title: str | None,
        ticks_ahead: bool = False,
    ) -> None:
        # matplotlib's object API (no pyplot: no global figure state, safe off the main thread) and
        # fixed margins instead of tight_layout, which draws the whole figure once more.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.src = src
        rows = [("source + C_s", [(src, "tab:blue")])]
        if tgt is not None:
            rows.append(("target", [(tgt, "tab:orange")]))
            rows.append(("deformed + C_s→t over target", [(tgt, "tab:orange")]))
        else:
            rows.append(("deformed + C_s→t", []))
        heights = [1.0] * len(rows) + ([0.8] if with_loss else [])
        width, height = 13.0, 4.0 * sum(heights)  # inches
        self.fig = fig = Figure(figsize=(width, height), dpi=80)
        FigureCanvasAgg(fig)
        grid = fig.add_gridspec(
            len(heights),
            3,
            height_ratios=heights,
            left=0.45 / width,
            right=1.0 - 0.15 / width,
            bottom=0.5 / height,
            top=1.0 - (0.75 if title else 0.3) / height,
            wspace=0.18,
            hspace=0.6 / (height / len(heights)),
        )
        self.axes: list[list[Any]] = []
        for r, (name, sets) in enumerate(rows):
            self.axes.append([])
            for c, (ax_h, ax_v, view) in enumerate(_VIEWS):
                ax = fig.add_subplot(grid[r, c])
                for pts, color in sets:
                    _plot_points(ax, pts, ax_h, ax_v, color)
                ax.set_aspect("equal", adjustable="datalim")
                # a fixed title position (y given) skips matplotlib's search for overlapping labels
                ax.set_title(f"{name} — {view}", fontsize=9, y=1.0)
                ax.locator_params(nbins=6)
                ax.tick_params(labelsize=7)
                if ticks_ahead:
                    for axis in (ax.xaxis, ax.yaxis):
                        axis.get_major_ticks(_PANEL_TICKS)
                self.axes[r].append(ax)
        self.loss_ax = fig.add_subplot(grid[len(rows), :]) if with_loss else None
        if ticks_ahead and self.loss_ax is not None:
            self.loss_ax.xaxis.get_major_ticks(_PANEL_TICKS)
            self.loss_ax.yaxis.get_major_ticks(_PANEL_TICKS)
            self.loss_ax.yaxis.get_minor_ticks(_LOG_MINOR_TICKS)
        if title:
            fig.suptitle(title, y=1.0 - 0.15 / height, va="top")

    def finish(
        self, cage_src: Cage, cage_dst: Cage, losses: list[dict[str, float]], loss_title: str | None
    ) -> bytes:
        """Adds the source cage (first row), the samples deformed by the pair and the deformed cage
        (last row) and the loss panel, and returns the figure as PNG bytes.

        Args:
            cage_src: the source cage in the source's normalised frame.
            cage_dst: the deformed cage (same faces) in the same frame.
            losses: the loss curve (one record a step).
            loss_title: the loss panel's title (with a loss panel only).
        """
        from matplotlib.collections import LineCollection

        vs = cage_src.verts.detach().cpu().to(torch.float64)
        vd = cage_dst.verts.detach().cpu().to(torch.float64)
        faces = cage_src.faces.cpu()
        phi, _ = mean_value_coordinates_chunked(torch.from_numpy(self.src), vs, faces)
        deformed = _np(phi @ vd)
        edges = _edges(faces.numpy())
        last = self.axes[-1]
        for c, (ax_h, ax_v, _) in enumerate(_VIEWS):
            _plot_points(last[c], deformed, ax_h, ax_v, "tab:green")
        for row, cage_v in ((self.axes[0], _np(vs)), (last, _np(vd))):
            for c, (ax_h, ax_v, _) in enumerate(_VIEWS):
                seg = cage_v[edges][:, :, [ax_h, ax_v]]
                row[c].add_collection(LineCollection(seg, colors="k", linewidths=0.6, alpha=0.7))
                row[c].plot(cage_v[:, ax_h], cage_v[:, ax_v], ls="none", marker="o", ms=2.0, mew=0, c="k")
        if self.loss_ax is not None:
            _loss_panel(self.loss_ax, losses, loss_title or "")
        buf = io.BytesIO()
        self.fig.savefig(buf, format="png")
        return buf.getvalue()


def _plot_points(ax, pts: np.ndarray, ax_h: int, ax_v: int, color: str) -> None:
    # markers (one stamp per point) draw far faster than a scatter collection
    ax.plot(pts[:, ax_h], pts[:, ax_v], ls="none", marker="o", ms=0.8, mew=0, c=color, alpha=0.5)


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _decade_formatter():
    """Labels ``10⁻³`` for the decades of a log axis, in plain text (matplotlib's default labels are
    mathtext, whose parser costs a noticeable part of the figure's time)."""
    from matplotlib.ticker import FuncFormatter

    def label(value: float, _pos: int) -> str:
        exponent = round(math.log10(value)) if value > 0 else 0
        if value <= 0 or not math.isclose(value, 10.0**exponent, rel_tol=1e-9):
            return ""
        return "10" + str(exponent).translate(_SUPERSCRIPT)

    return FuncFormatter(label)


def _loss_panel(ax, losses: list[dict[str, float]], loss_title: str) -> None:
    if losses:
        keys = sorted({k for rec in losses for k in rec} - {"stage"})
        steps = np.arange(len(losses))
        refine = [i for i, rec in enumerate(losses) if rec.get("stage") == 2.0]
        if refine:  # the second stage: deformed-cage vertices optimised directly
            ax.axvspan(refine[0], refine[-1], color="0.92", lw=0)
            ax.text(
                refine[0], 1.0, " cage refinement", transform=ax.get_xaxis_transform(), va="top", fontsize=7
            )
        curves = [np.array([rec.get(k, np.nan) for rec in losses], dtype=np.float64) for k in keys]
        lo, hi = loss_limits(curves)
        for k, vals in zip(keys, curves, strict=True):
            style = dict(color="k", lw=1.6, ls="--") if k == "total" else dict(lw=1.0)
            shown = np.where(np.isfinite(vals) & (vals > 0), np.clip(vals, lo, hi), np.nan)
            ax.plot(steps, shown, label=k, **style)
        ax.set_yscale("log")
        ax.set_ylim(lo, hi)
        ax.yaxis.set_major_formatter(_decade_formatter())
        ax.legend(fontsize=8, ncol=len(keys))
    ax.set_xlabel("step")
    ax.set_title(loss_title, fontsize=9, y=1.0)
