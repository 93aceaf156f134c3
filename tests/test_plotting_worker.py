"""The report PNGs drawn in a plotting process (cagegs_ns.plotting_worker): the same bytes as drawn in
the job's process, without torch in the plotting process, and drawn in the job's process instead when
the plotting process cannot start, dies or fails; it ends with the block that opened it."""

from __future__ import annotations

import sys
from functools import partial

import pytest
import torch
from conftest import private_home_env

pytest.importorskip("matplotlib")


def _cages():
    from cagegs_ns.cage.template import fit_template, icosphere

    pts = torch.randn(400, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    cage = fit_template(icosphere(42), pts, 0.1)
    return cage, cage.with_verts(cage.verts * torch.tensor([1.2, 1.0, 0.9], dtype=torch.float64)), pts


def _selection_png():
    from cagegs_ns.select.boxes import OrientedBox
    from cagegs_ns.select.objects import selection_png

    gen = torch.Generator().manual_seed(1)
    means = torch.randn(3000, 3, generator=gen)
    box = OrientedBox((0.1, 0.0, 0.0), (0.0, 0.0, 0.3), (1.0, 1.2, 0.8))
    moving = (means.abs() < 0.5).all(1)
    return selection_png(means, torch.randn(3000, generator=gen), box, moving, title="box $x$")


def _spy(monkeypatch, proc):
    """Records what the plotting process answers (None: it did not draw)."""
    answers = []
    draw = proc.draw

    def recorded(drawing):
        answers.append(draw(drawing))
        return answers[-1]

    monkeypatch.setattr(proc, "draw", recorded)
    return answers


def test_the_plotting_process_draws_the_same_bytes_without_torch(monkeypatch):
    from cagegs_ns.cage.report import render_cage_report
    from cagegs_ns.plotting_worker import plotting_process

    cage, moved, pts = _cages()
    here = render_cage_report(cage, moved, pts, title="a → b"), _selection_png()
    with plotting_process() as proc:
        assert proc is not None
        modules = proc.draw(partial(eval, "' '.join(sorted(__import__('sys').modules)).encode()"))
        answers = _spy(monkeypatch, proc)
        there = render_cage_report(cage, moved, pts, title="a → b"), _selection_png()
    assert len(answers) == 2 and all(a is not None for a in answers)  # drawn there, both
    assert there == here
    names = modules.decode().split()
    assert "matplotlib.backends.backend_agg" in names and "numpy" in names
    assert not [m for m in names if m.split(".")[0] == "torch"]
    assert not proc.alive  # closed with its block


def test_a_plotting_process_that_dies_or_cannot_start_leaves_the_drawing_here(monkeypatch):
    from cagegs_ns.cage.report import render_cage_report
    from cagegs_ns.plotting_worker import plotting_process

    cage, moved, pts = _cages()
    here = render_cage_report(cage, moved, pts)
    with plotting_process() as proc:
        proc._proc.kill()
        proc._proc.wait()
        answers = _spy(monkeypatch, proc)
        assert render_cage_report(cage, moved, pts) == here
        assert answers == [None]
    monkeypatch.setattr(sys, "executable", "/nonexistent/python")
    with plotting_process() as proc:
        assert proc is None
        assert render_cage_report(cage, moved, pts) == here
    monkeypatch.setattr(sys, "executable", "/bin/false")  # starts, and exits at once
    with plotting_process() as proc:
        assert render_cage_report(cage, moved, pts) == here


def test_a_drawing_that_fails_there_raises_here():
    from cagegs_ns.plotting_worker import draw_png, plotting_process

    with plotting_process() as proc:
        with pytest.raises(ZeroDivisionError):
            draw_png(partial(divmod, 1, 0))
        assert proc.alive  # it goes on with the next drawing
        assert draw_png(partial(bytes, 3)) == b"\0\0\0"


def test_blocks_share_one_process_and_an_error_kills_it():
    from cagegs_ns.plotting_worker import plotting_process

    with plotting_process() as outer:
        with plotting_process() as inner:
            assert inner is outer
        assert outer.alive
    assert not outer.alive
    with pytest.raises(KeyboardInterrupt):
        with plotting_process() as proc:
            raise KeyboardInterrupt
    assert not proc.alive
    with plotting_process(enabled=False) as none:
        assert none is None


def test_the_plotting_process_writes_nothing_into_home(tmp_path):
    """The plotting process keeps matplotlib's config and font list in our cache folder, like the job's
    own process, and the job's process then never imports matplotlib."""
    import subprocess

    env, home, cache = private_home_env(tmp_path)
    code = (
        "import sys, torch\n"
        "from cagegs_ns.cage.report import render_cage_report\n"
        "from cagegs_ns.cage.template import fit_template, icosphere\n"
        "from cagegs_ns.plotting_worker import plotting_process\n"
        "pts = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))\n"
        "cage = fit_template(icosphere(42), pts, 0.1)\n"
        "with plotting_process():\n"
        "    assert render_cage_report(cage, cage, pts)[:4] == b'\\x89PNG'\n"
        "assert 'matplotlib' not in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert list(home.rglob("*")) == []
    assert list((cache / "matplotlib").glob("fontlist-*.json"))


def test_a_drawing_that_cannot_be_pickled_is_drawn_here():
    from cagegs_ns.plotting_worker import draw_png, plotting_process

    with plotting_process() as proc:
        assert draw_png(lambda: b"here") == b"here"
        assert proc.alive  # and the process stays for the next drawing
