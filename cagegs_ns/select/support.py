"""The support: the plane an object stands on (floor, table top, mattress, the wall behind it).

:func:`fit_support_plane` runs RANSAC over the box's Gaussians for planes nearly perpendicular to
one of the box's axes and lying at that axis' low end, refined by least squares. Gaussians on or
under it (height <= its tolerance) are *support* and never move, so the support stays flat and in
place.

Conventions: M Gaussians of the box; geometry in float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from cagegs_ns.select.boxes import Box
from cagegs_ns.select.settings import UP_CHOICES

_ANY_TILT_DEG = 55.0
"""Every direction lies within this angle (> arccos(1/√3) = 54.7°) of one of the six box axes."""
_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


@dataclass
class SupportPlane:
    """The plane an object stands on: points x with n·x = offset.

    Attributes:
        normal: [3] float64 unit normal in the model's frame, pointing from the support to the object.
        offset: n·x of the plane's points.
        tolerance: half-thickness of the support layer: Gaussians with height n·x − offset <= this
            are support.
        inliers: Gaussians of the box within the RANSAC threshold of the plane.
        axis: the box axis the normal is closest to (``"+y"``, ``"-z"``, ...).
    """

    normal: Tensor
    offset: float
    tolerance: float
    inliers: int
    axis: str

    def height(self, points: Tensor) -> Tensor:
        """[N] float64 signed distance of points above the plane."""
        return points.detach().to(torch.float64) @ self.normal.to(points.device) - self.offset

    def as_json(self) -> dict[str, Any]:
        return {
            "normal": self.normal.tolist(),
            "offset": self.offset,
            "tolerance": self.tolerance,
            "inliers": self.inliers,
            "box_axis": self.axis,
        }


def _axis_candidates(up: str) -> list[tuple[str, int, float]]:
    """(name, axis index, sign) of the box axes the support normal may follow."""
    if up == "auto":
        return [(f"{'+' if s > 0 else '-'}{a}", i, s) for a, i in _AXIS_INDEX.items() for s in (1.0, -1.0)]
    key = up.lstrip("+")
    sign = -1.0 if key.startswith("-") else 1.0
    key = key.lstrip("-")
    return [(f"{'+' if sign > 0 else '-'}{key}", _AXIS_INDEX[key], sign)]


def _refit_plane(pts: Tensor, normal: Tensor, offset: float, axis: Tensor, t: float, cos_tilt: float):
    """Two least-squares refits of a plane on its inliers (within ``t``); None when it tilts away
    from ``axis`` by more than allowed. Returns (normal, offset, signed distances)."""
    for _ in range(2):
        d = pts @ normal - offset
        inl = pts[d.abs() < t]
        if inl.shape[0] < 3:
            break
        centre = inl.mean(0)
        _, _, vh = torch.linalg.svd(inl - centre, full_matrices=False)
        cand = vh[-1] if float(vh[-1] @ axis) >= 0 else -vh[-1]
        if float(cand @ axis) < cos_tilt:
            return None
        normal, offset = cand, float(centre @ cand)
    return normal, offset, pts @ normal - offset


def _section_spread(box: Box, normal: Tensor, offset: float, dirs: Tensor, seed: int, samples: int = 8192):
    """[2] extent along ``dirs`` ([3, 2], in the plane) of the plane's cross-section with the box:
    the 2 %-98 % quantile spread of points spread evenly over it, over 0.96 (the box's edges for a
    plane square to a box axis); None when the plane misses the box."""
    gen = torch.Generator().manual_seed(seed + 7919)
    rot, centre, size = box.rotation_matrix, box.center_tensor, box.size
    e1 = dirs[:, 0] / dirs[:, 0].norm()
    e2 = torch.linalg.cross(normal, e1)
    radius = float(size.norm()) / 2
    ab = (torch.rand(samples, 2, generator=gen, dtype=torch.float64) * 2 - 1) * radius
    origin = centre - (centre @ normal - offset) * normal
    p = origin + ab[:, :1] * e1 + ab[:, 1:] * e2
    q = p[(((p - centre) @ rot).abs() <= size / 2).all(1)] @ dirs
    if q.shape[0] < 16:
        return None
    return (torch.quantile(q, 0.98, dim=0) - torch.quantile(q, 0.02, dim=0)) / 0.96


def fit_support_plane(
    points: Tensor,
    box: Box,
    up: str = "auto",
    threshold: float = 0.015,
    max_tilt_deg: float = 30.0,
    low_fraction: float = 0.4,
    min_fraction: float = 0.01,
    min_points: int = 30,
    layer_contrast: float = 3.0,
    min_span: float = 0.85,
    trials: int = 256,
    top_planes: int = 16,
    max_points: int = 20_000,
    seed: int = 0,
) -> SupportPlane | None:
    """The support plane of the Gaussians in a box, or None when there is none.

    For each allowed box axis a (both signs with ``up="auto"``), RANSAC draws planes through three
    Gaussians of the lowest ``low_fraction`` of the box's height range along a, keeps those within
    ``max_tilt_deg`` of perpendicular to a, and counts the box's Gaussians within ``threshold`` x the
    box's extent along a, less twice the count in the slab just above it (a support is a dense
    layer, not a slice through a curved surface). The ``top_planes`` best draws are refitted by least
    squares on their inliers; a plane counts when it is such a layer and reaches across the box (an
    object's own flat face, a chair's seat or back, ends inside the box; the floor under it goes on
    beyond the box's faces: its inliers span the plane's cross-section with the box, however the
    plane is turned in the box); the lowest counting plane along a is that axis' support, and the
    axis with the best layer wins. With ``up="auto"`` and no support within ``max_tilt_deg`` of a
    box axis, planes of any orientation are tried (a wall behind a mounted object in a box turned
    against it). The support layer's tolerance is max(threshold x extent, 3 robust standard
    deviations of the inliers' residuals).

    Args:
        points: [M, 3] means of the box's Gaussians (model frame).
        box: the selection box (its axes and extents).
        up: ``"auto"`` or the box axis the support's normal follows (``"y"``, ``"-z"``, ...).
        threshold: RANSAC inlier distance as a fraction of the box's extent along the axis.
        max_tilt_deg: largest angle between the plane's normal and the axis.
        low_fraction: planes are drawn through Gaussians in this lowest fraction of the height range.
        min_fraction: fewest inliers, as a fraction of M, for a plane to count as a support.
        min_points: fewest inliers for a plane to count as a support.
        layer_contrast: a support holds at least this many times more Gaussians within the threshold
            than in the slab of the same thickness right above it (a curved surface or a blob does
            not).
        min_span: a support reaches across the box: its inliers span at least this fraction of the
            plane's cross-section with the box along both of the plane's directions nearest the
            box's other axes (2 %-98 % quantiles; the box's edges for a plane square to an axis).
        trials: RANSAC draws per axis.
        top_planes: distinct best-scoring draws per axis refitted and checked.
        max_points: at most this many Gaussians (a seeded random subset) are scored.
        seed: RANSAC seed.

    Returns:
        The plane, or None (too few Gaussians, or no plane with enough inliers).
    """
    if up not in UP_CHOICES and up.lstrip("+") not in UP_CHOICES:
        raise ValueError(f"up must be one of {UP_CHOICES}, got {up!r}")
    pts = points.detach().to("cpu", torch.float64)
    pts = pts[torch.isfinite(pts).all(1)]
    m_all = pts.shape[0]
    if m_all < max(min_points, 3):
        return None
    gen = torch.Generator().manual_seed(seed)
    if m_all > max_points:
        pts = pts[torch.randperm(m_all, generator=gen)[:max_points]]
    m = pts.shape[0]
    rot = box.rotation_matrix
    size = box.size
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    best: tuple[int, str, Tensor, float, float, int] | None = None
    for name, axis_idx, sign in _axis_candidates(up):
        a = rot[:, axis_idx] * sign
        h = pts @ a
        lo, hi = float(h.min()), float(h.max())
        if hi - lo <= 0:
            continue
        t = threshold * float(size[axis_idx])
        low = torch.nonzero(h <= lo + low_fraction * (hi - lo)).squeeze(1)
        if low.numel() < 3:
            continue
        pick = low[torch.randint(low.numel(), (trials, 3), generator=gen)]
        # Half the draws take their 2nd and 3rd point from the slab of the 1st one's height: a thin
        # support under a large object is then found as surely as a wide one.
        hs = h[low]
        order = torch.argsort(hs)
        hs_sorted = hs[order]
        half_n = trials // 2
        first = torch.randint(low.numel(), (half_n,), generator=gen)
        lo_i = torch.searchsorted(hs_sorted, hs[first] - t)
        hi_i = torch.searchsorted(hs_sorted, hs[first] + t)
        span_i = (hi_i - lo_i).clamp(min=1)
        for col in (1, 2):
            r = (torch.rand(half_n, generator=gen, dtype=torch.float64) * span_i).long()
            pick[:half_n, col] = low[order[(lo_i + r).clamp(max=low.numel() - 1)]]
        pick[:half_n, 0] = low[first]
        p0, p1, p2 = pts[pick[:, 0]], pts[pick[:, 1]], pts[pick[:, 2]]
        n = torch.linalg.cross(p1 - p0, p2 - p0)
        norm = n.norm(dim=1)
        ok = norm > 1e-12 * float(size.max()) ** 2
        n = n / norm.clamp(min=1e-300)[:, None]
        n = n * torch.sign(n @ a).masked_fill(n @ a == 0, 1.0)[:, None]
        ok = ok & ((n @ a) >= cos_tilt)
        if not bool(ok.any()):
            continue
        n, p0 = n[ok], p0[ok]
        dist = pts @ n.T - (p0 * n).sum(1)[None, :]  # [m, trials]
        # A support is a layer: far denser than the slab of the same thickness right above it.
        counts = (dist.abs() < t).sum(0) - 2 * ((dist >= t) & (dist < 3 * t)).sum(0)
        others = [i for i in range(3) if i != axis_idx]
        found = None
        seen: list[tuple[Tensor, float]] = []
        for k in torch.argsort(counts, descending=True).tolist():
            if len(seen) >= top_planes or int(counts[k]) <= 0:
                break
            off_k = float(p0[k] @ n[k])
            if any(float(n[k] @ sn) > 0.995 and abs(off_k - so) < t for sn, so in seen):
                continue  # the same plane drawn again
            seen.append((n[k], off_k))
            plane = _refit_plane(pts, n[k], off_k, a, t, cos_tilt)
            if plane is None:
                continue
            normal, offset, d = plane
            inl = d.abs() < t
            inliers = int(inl.sum())
            above = int(((d >= t) & (d < 3 * t)).sum())
            if inliers < max(min_points, min_fraction * m) or inliers < layer_contrast * above:
                continue
            # A support goes on beyond the object: the box's side faces cut it.
            dirs = rot[:, others] - normal[:, None] * (normal @ rot[:, others])[None, :]
            dirs = dirs / dirs.norm(dim=0, keepdim=True).clamp(min=1e-12)
            section = _section_spread(box, normal, offset, dirs, seed)
            local = pts[inl] @ dirs
            spread = torch.quantile(local, 0.98, dim=0) - torch.quantile(local, 0.02, dim=0)
            if section is None or bool((spread < min_span * section).any()):
                continue
            if found is None or offset < found[3] - t:  # the lowest such layer
                resid = d[inl]
                sigma = 1.4826 * float(resid.abs().median()) if resid.numel() else 0.0
                found = (inliers - 2 * above, name, normal, offset, max(t, 3.0 * sigma), inliers)
        if found is not None and (best is None or found[0] > best[0]):
            best = found
    if best is None and up == "auto" and max_tilt_deg < _ANY_TILT_DEG:
        return fit_support_plane(
            points, box, up, threshold, _ANY_TILT_DEG, low_fraction, min_fraction, min_points,
            layer_contrast, min_span, trials, top_planes, max_points, seed,
        )  # fmt: skip
    if best is None:
        return None
    _, name, normal, offset, tol, inliers = best
    # The normal points to the object: the side holding more of the box's Gaussians.
    height = pts @ normal - offset
    if int((height < -tol).sum()) > int((height > tol).sum()):
        normal, offset = -normal, -offset
    local_n = rot.T @ normal
    k = int(torch.argmax(local_n.abs()))
    name = f"{'+' if float(local_n[k]) > 0 else '-'}{'xyz'[k]}"
    scale_up = m_all / m
    return SupportPlane(normal.clone(), offset, tol, int(round(inliers * scale_up)), name)
