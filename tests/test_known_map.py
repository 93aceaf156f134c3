"""The known cage map (cagegs_ns.cage.known_map) against the formulas written out naively."""

from __future__ import annotations

import pytest
import torch

from cagegs_ns.cage.known_map import known_cage_map, wavy_cage_map
from cagegs_ns.cage.template import icosphere

F64 = torch.float64


def _verts() -> torch.Tensor:
    return icosphere(162).verts * torch.tensor([2.0, 1.0, 0.5], dtype=F64) + torch.tensor([1.0, -2.0, 3.0])


def test_neutral_parameters_give_the_identity():
    v = _verts()
    torch.testing.assert_close(known_cage_map(v, stretch=1.0, bend=0.0, taper=0.0), v, atol=1e-12, rtol=0)


@pytest.mark.parametrize("offset", [0.0, 1.0])
def test_matches_the_formula_per_vertex(offset):
    v = _verts()
    out = known_cage_map(v, axis=2, bend_axis=0, stretch=1.4, bend=0.2, taper=-0.3, bend_offset=offset)
    c = [0.5 * (float(v[:, i].min()) + float(v[:, i].max())) for i in range(3)]
    h = max(0.5 * (float(v[:, i].max()) - float(v[:, i].min())) for i in range(3))
    for p, q in zip(v.tolist(), out.tolist(), strict=True):
        x = [(p[i] - c[i]) / h for i in range(3)]
        want = [
            x[0] + 0.2 * ((x[2] + offset) ** 2 - offset**2),
            x[1] * (1 - 0.3 * x[2]),
            1.4 * x[2],
        ]
        assert q == pytest.approx([w * h + ci for w, ci in zip(want, c, strict=True)], abs=1e-12)


def test_bad_axes_raise():
    with pytest.raises(ValueError, match="two different axes"):
        known_cage_map(_verts(), axis=1, bend_axis=1)


def test_wavy_map_matches_the_formula_per_vertex():
    import math

    v = _verts()
    out = wavy_cage_map(v)
    for p, q in zip(v.tolist(), out.tolist(), strict=True):
        want = [p[i] + 0.25 * math.sin(2.5 * p[(i + 1) % 3]) + 0.1 * p[i] ** 2 for i in range(3)]
        assert q == pytest.approx(want, abs=1e-12)
