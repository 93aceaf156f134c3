"""Known smooth, non-affine maps of cage vertices: the ground truth of benchmarks and tests.

:func:`known_cage_map` stretches along one axis, bends a second axis quadratically along it and
tapers the third linearly along it; because the map is known, a cage learned or fitted towards its
result can be compared with it. :func:`wavy_cage_map` is a strongly non-linear map for the
deformation maths (MVC, Jacobians, covariances).
"""

from __future__ import annotations

import torch
from torch import Tensor


def known_cage_map(
    verts: Tensor,
    axis: int = 0,
    bend_axis: int = 1,
    stretch: float = 1.3,
    bend: float = 0.3,
    taper: float = 0.25,
    bend_offset: float = 0.0,
) -> Tensor:
    """Stretch, bend and taper cage vertices in their own normalised frame.

    With the bounding-box centre c and largest half-extent h of ``verts``, x̂ = (v − c)/h and s the
    third axis:
    x̂_axis' = stretch·x̂_axis, x̂_bend' = x̂_bend + bend·(x̂_axis + o)² − bend·o²,
    x̂_s' = x̂_s·(1 + taper·x̂_axis), and v' = x̂'·h + c.

    Args:
        verts: [V, 3] cage vertices.
        axis: index of the stretched axis (the bend and the taper vary along it).
        bend_axis: index of the axis bent (≠ axis).
        stretch: stretch factor along ``axis``.
        bend: bend amount.
        taper: taper amount (negative: narrower towards +axis).
        bend_offset: o above; 1 keeps the bend's vertex at x̂_axis = −1 (the low end) instead of 0.

    Returns:
        [V, 3] mapped vertices, float64.

    Raises:
        ValueError: if ``axis`` and ``bend_axis`` are equal or not in 0..2.
    """
    if axis == bend_axis or not {axis, bend_axis} <= {0, 1, 2}:
        raise ValueError(f"axis and bend_axis must be two different axes in 0..2, got {axis}, {bend_axis}")
    side = 3 - axis - bend_axis
    v = verts.to(torch.float64)
    lo, hi = v.amin(0), v.amax(0)
    c, h = 0.5 * (lo + hi), float(0.5 * (hi - lo).max())
    x = (v - c) / h
    y = x.clone()
    y[:, axis] = stretch * x[:, axis]
    y[:, bend_axis] = x[:, bend_axis] + bend * (x[:, axis] + bend_offset) ** 2 - bend * bend_offset**2
    y[:, side] = x[:, side] * (1.0 + taper * x[:, axis])
    return y * h + c


def wavy_cage_map(verts: Tensor) -> Tensor:
    """A smooth, clearly non-linear map of cage vertices near the unit sphere: each coordinate moves
    by 0.25·sin(2.5·(the next coordinate)) + 0.1·(itself)², v' = v + 0.25 sin(2.5 v_(y,z,x)) + 0.1 v².

    Args:
        verts: [V, 3] cage vertices.

    Returns:
        [V, 3] mapped vertices (same dtype).
    """
    return verts + 0.25 * torch.sin(2.5 * verts[:, [1, 2, 0]]) + 0.1 * verts**2
