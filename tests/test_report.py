"""The report figure (cagegs_ns.cage.report): its log-axis labels and the PNG it renders."""

from __future__ import annotations

import io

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
