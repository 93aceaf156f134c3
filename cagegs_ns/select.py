"""Picking one object out of a scene: a box, the support under the object, and a scene-safe field.

A trained capture holds a room, a table, a garden; the user deforms one object in it. This module
decides which Gaussians move and how, on plain tensors (no nerfstudio):

1. **The box.** :class:`OrientedBox` has exactly the semantics of ``ns-export gaussian-splat``'s
   ``--obb-center/--obb-rotation/--obb-scale`` (the values of ``ns-viewer``'s crop controls): the
   rotation is built from roll-pitch-yaw like nerfstudio's ``OrientedBox.from_params`` (viser's
   ``SO3.from_rpy_radians``: R = Rz(yaw) Ry(pitch) Rx(roll), via quaternions) and ``within`` is the
   same computation (the box's 4x4 pose inverted in the points' dtype, strict inequalities), applied
   to the checkpoint means as ``ns-export`` does. :class:`AxisBox` is ``--crop-box`` (inclusive
   bounds). Everything outside the box is left bitwise as it is.
2. **The support.** :func:`fit_support_plane` finds the plane the object stands on (floor, table
   top, mattress): RANSAC over the box's Gaussians for planes nearly perpendicular to one of the
   box's axes and lying at that axis' low end, refined by least squares. Gaussians on or under it
   (height <= its tolerance) are *support* and never move, so the support stays flat and in place.
3. **The object.** The other Gaussians in the box *move*; the cage is learned from their dense
   core, in the object's frame (:class:`ObjectFrame`: y along the support's normal, so a y-up
   target stands on the support like the object did).
4. **The base.** :func:`pin_base` translates the learned deformed cage along the support normal so
   that the deformed object's lowest point stays where the source's was: MVC reproduces
   translations exactly, so the whole object moves by that shift and its base neither floats nor
   sinks.
5. **No seam.** :func:`scene_weights` gives every moving Gaussian a weight w in [0, 1] that is 1
   in the object, falls smoothly (smoothstep) to 0 over a thin band above the support and a thin
   band inside each box face; :func:`blend_field` turns the cage's map into
   μ'' = x + w (μ'(x) − x) with its exact Jacobian J'' = I + w (J − I) + (μ'(x) − x) ∇wᵀ. The
   displacement is therefore continuous everywhere: zero on the support and at the box faces,
   where the untouched Gaussians are, and the cage's (continuous, also extrapolated) map inside.

Conventions: N Gaussians, P samples; all geometry in float64 except the box test, which follows
nerfstudio's arithmetic in the means' dtype.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError

UP_CHOICES = ("auto", "x", "y", "z", "-x", "-y", "-z")
SUPPORT_THICKER = (1.0, 2.0, 4.0, 6.0)
"""Multiples of ``plane_threshold`` tried in turn for the support layer, until one finds a plane."""
SUPPORT_PASSES = ((3.0, 0.4), (2.0, 0.6))
"""(layer contrast, low fraction) of :func:`fit_support_plane` tried in turn, each with every thickness:
the second finds a soft support under an object that fills its box (the object's base sits in the slab
right above the layer, and the box reaches deep into the support's noisy underside)."""
_ANY_TILT_DEG = 55.0
"""Every direction lies within this angle (> arccos(1/√3) = 54.7°) of one of the six box axes."""
_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


# --------------------------------------------------------------------------------------------------
# boxes
# --------------------------------------------------------------------------------------------------


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """[3, 3] float64 rotation from roll-pitch-yaw radians, as nerfstudio's oriented box builds it.

    Same arithmetic as viser's ``SO3.from_rpy_radians(roll, pitch, yaw).as_matrix()``:
    ``exp`` of each axis rotation as a wxyz quaternion, the products Rz(yaw) Ry(pitch) Rx(roll) as
    quaternion products, then the quaternion's matrix.
    """

    def axis_quat(axis: int, theta: float) -> np.ndarray:
        tangent = np.zeros(3)
        tangent[axis] = theta
        theta_sq = np.sum(np.square(tangent), axis=-1)
        theta_4 = theta_sq * theta_sq
        taylor = theta_sq < 1e-10
        safe = np.sqrt(np.where(taylor, np.ones_like(theta_sq), theta_sq))
        half = 0.5 * safe
        real = np.where(taylor, 1.0 - theta_sq / 8.0 + theta_4 / 384.0, np.cos(half))
        imag = np.where(taylor, 0.5 - theta_sq / 48.0 + theta_4 / 3840.0, np.sin(half) / safe)
        return np.concatenate([real[None], imag * tangent], axis=-1)

    def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        w0, x0, y0, z0 = a
        w1, x1, y1, z1 = b
        return np.stack(
            [
                -x0 * x1 - y0 * y1 - z0 * z1 + w0 * w1,
                x0 * w1 + y0 * z1 - z0 * y1 + w0 * x1,
                -x0 * z1 + y0 * w1 + z0 * x1 + w0 * y1,
                x0 * y1 - y0 * x1 + z0 * w1 + w0 * z1,
            ],
            axis=-1,
        )

    roll, pitch, yaw = (np.float64(v) for v in (roll, pitch, yaw))
    wxyz = mul(mul(axis_quat(2, yaw), axis_quat(1, pitch)), axis_quat(0, roll))
    q = wxyz * np.sqrt(2.0 / np.sum(np.square(wxyz), axis=-1, keepdims=True))
    o = np.einsum("...i,...j->...ij", q, q)
    return np.stack(
        [
            1.0 - o[2, 2] - o[3, 3],
            o[1, 2] - o[3, 0],
            o[1, 3] + o[2, 0],
            o[1, 2] + o[3, 0],
            1.0 - o[1, 1] - o[3, 3],
            o[2, 3] - o[1, 0],
            o[1, 3] - o[2, 0],
            o[2, 3] + o[1, 0],
            1.0 - o[1, 1] - o[2, 2],
        ],
        axis=-1,
    ).reshape(3, 3)


def matrix_to_rpy(rot: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (radians) of a rotation R = Rz(yaw) Ry(pitch) Rx(roll) (inverse of
    :func:`rpy_to_matrix` away from pitch = ±90°)."""
    r = np.asarray(rot, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


def _three(values, flag: str) -> tuple[float, float, float]:
    vals = tuple(float(v) for v in values)
    if len(vals) != 3:
        raise CageGSError(f"{flag} needs 3 numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise CageGSError(f"{flag} must be finite numbers, got {' '.join(str(v) for v in vals)}")
    return vals  # type: ignore[return-value]


@dataclass(frozen=True)
class OrientedBox:
    """A box with ``ns-export gaussian-splat``'s ``--obb-*`` semantics (nerfstudio ``OrientedBox``).

    Attributes:
        center: (x, y, z) of the box's centre in the model's frame.
        rotation: (roll, pitch, yaw) in radians; R = Rz(yaw) Ry(pitch) Rx(roll), R's columns are the
            box's axes in the model's frame.
        scale: (sx, sy, sz) full edge lengths along the box's axes.
    """

    center: tuple[float, float, float]
    rotation: tuple[float, float, float]
    scale: tuple[float, float, float]

    @staticmethod
    def from_flags(center, rotation, scale) -> OrientedBox:
        """Checked box from the three flags' values (raises :class:`CageGSError` on bad values)."""
        c = _three(center, "--obb-center")
        r = _three(rotation, "--obb-rotation")
        s = _three(scale, "--obb-scale")
        if not all(v > 0 for v in s):
            raise CageGSError(f"--obb-scale needs three positive edge lengths, got {' '.join(map(str, s))}")
        return OrientedBox(c, r, s)

    @property
    def rotation_matrix(self) -> Tensor:
        """[3, 3] float64 R (columns: the box's axes)."""
        return torch.from_numpy(rpy_to_matrix(*self.rotation))

    @property
    def center_tensor(self) -> Tensor:
        """[3] float64 centre."""
        return torch.tensor(self.center, dtype=torch.float64)

    @property
    def size(self) -> Tensor:
        """[3] float64 edge lengths along the box's axes."""
        return torch.tensor(self.scale, dtype=torch.float64)

    def within(self, points: Tensor) -> Tensor:
        """[N] bool: strictly inside, computed as nerfstudio's ``OrientedBox.within`` does.

        The box pose H = [R T; 0 1] is assembled in the points' dtype (nerfstudio keeps T and S as
        float32 tensors made from the flag values), inverted with ``torch.inverse`` and applied to
        homogeneous points; a point is inside when -S/2 < local < S/2 on every axis.
        """
        pts = points.detach()
        rot = self.rotation_matrix
        trans = torch.tensor(self.center)  # float32, as torch.tensor(pos) in nerfstudio
        half = torch.tensor(self.scale).to(pts)
        pose = torch.eye(4, device=pts.device, dtype=pts.dtype)
        pose[:3, :3] = rot
        pose[:3, 3] = trans
        world_to_box = torch.inverse(pose)
        homo = torch.cat((pts, torch.ones_like(pts[..., :1])), dim=-1)
        local = torch.matmul(world_to_box, homo.T).T[..., :3]
        lo, hi = -half / 2, half / 2
        return torch.all(torch.concat([local > lo, local < hi], dim=-1), dim=-1)

    def describe(self) -> str:
        def fmt(v):
            return " ".join(f"{x:.4g}" for x in v)

        return f"--obb-center {fmt(self.center)} --obb-rotation {fmt(self.rotation)} --obb-scale {fmt(self.scale)}"


@dataclass(frozen=True)
class AxisBox:
    """``--crop-box``: an axis-aligned box with inclusive bounds (xmin ymin zmin xmax ymax zmax)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @staticmethod
    def from_flag(values) -> AxisBox:
        vals = tuple(float(v) for v in values)
        if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
            raise CageGSError(
                f"--crop-box needs 6 finite numbers xmin ymin zmin xmax ymax zmax, got {values}"
            )
        lo, hi = vals[:3], vals[3:]
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise CageGSError(f"--crop-box needs xmin ymin zmin xmax ymax zmax with min < max, got {values}")
        return AxisBox(lo, hi)  # type: ignore[arg-type]

    @property
    def rotation_matrix(self) -> Tensor:
        return torch.eye(3, dtype=torch.float64)

    @property
    def center_tensor(self) -> Tensor:
        return 0.5 * (torch.tensor(self.lo, dtype=torch.float64) + torch.tensor(self.hi, dtype=torch.float64))

    @property
    def size(self) -> Tensor:
        return torch.tensor(self.hi, dtype=torch.float64) - torch.tensor(self.lo, dtype=torch.float64)

    @property
    def center(self) -> tuple[float, float, float]:
        return tuple(self.center_tensor.tolist())  # type: ignore[return-value]

    @property
    def rotation(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    @property
    def scale(self) -> tuple[float, float, float]:
        return tuple(self.size.tolist())  # type: ignore[return-value]

    def within(self, points: Tensor) -> Tensor:
        """[N] bool: inside or on the box (float64 comparison, as ``--crop-box`` always did)."""
        m = points.detach().to(torch.float64)
        lo = torch.tensor(self.lo, dtype=torch.float64, device=m.device)
        hi = torch.tensor(self.hi, dtype=torch.float64, device=m.device)
        return ((m >= lo) & (m <= hi)).all(1)

    def describe(self) -> str:
        return "--crop-box " + " ".join(f"{v:.4g}" for v in (*self.lo, *self.hi))


Box = OrientedBox | AxisBox


def box_local(box: Box, points: Tensor) -> Tensor:
    """[N, 3] float64 coordinates of ``points`` along the box's axes, from its centre."""
    rot = box.rotation_matrix.to(points.device)
    return (points.detach().to(torch.float64) - box.center_tensor.to(points.device)) @ rot


# --------------------------------------------------------------------------------------------------
# support plane
# --------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------
# the object's frame
# --------------------------------------------------------------------------------------------------


@dataclass
class ObjectFrame:
    """The frame cage learning runs in: origin at the box's centre, y along the support's normal (or
    the chosen box axis), x along the box axis most perpendicular to it.

    ``local = (world − origin) @ rotation``; ``world = local @ rotation.T + origin``. MVC commutes
    with rigid motions, so cages learned here and mapped back deform the world exactly as if learned
    in the world.
    """

    rotation: Tensor
    """[3, 3] float64, columns: the frame's x, y, z axes in the model's frame."""
    origin: Tensor
    """[3] float64."""

    def to_local(self, points: Tensor) -> Tensor:
        return (points.to(torch.float64) - self.origin.to(points.device)) @ self.rotation.to(points.device)

    def to_world(self, points: Tensor) -> Tensor:
        return points.to(torch.float64) @ self.rotation.T.to(points.device) + self.origin.to(points.device)


def object_frame(box: Box, up_dir: Tensor) -> ObjectFrame:
    """:class:`ObjectFrame` of a box with the given up direction ([3], unit, model frame)."""
    rot = box.rotation_matrix
    y = up_dir.to(torch.float64) / up_dir.norm()
    # x: the box axis that precedes the up axis in the cycle x -> y -> z, so that the frame is the
    # box's own frame (no turn about up) whichever way the fitted normal tilts by a hair
    k = (int(torch.argmax((rot.T @ y).abs())) + 2) % 3
    x = rot[:, k] - (rot[:, k] @ y) * y
    x = x / x.norm()
    z = torch.linalg.cross(x, y)
    return ObjectFrame(torch.stack([x, y, z], 1), box.center_tensor.clone())


# --------------------------------------------------------------------------------------------------
# selection
# --------------------------------------------------------------------------------------------------


@dataclass
class SelectionSettings:
    """Which Gaussians of a scene are the object, and how the deformation meets the rest."""

    support: Literal["auto", "none"] = "auto"
    """auto: find the plane the object stands on in the box (floor, table, mattress) and keep it and
    everything under it in place; none: every Gaussian in the box belongs to the object."""
    support_up: Literal["auto", "x", "y", "z", "-x", "-y", "-z"] = "auto"
    """The box axis the support's normal follows (auto: the axis with the densest support layer)."""
    base: Literal["pin", "free"] = "pin"
    """pin: translate the deformed object along the support's normal so its lowest point stays on
    the support; free: leave the cage's placement as learned (the object's body may then rise or
    sink; the contact fade still holds its lowest layer at the support, --support none frees it)."""
    contact_band: float = 0.05
    """Height above the support layer, as a fraction of the object's height, over which the
    deformation fades in from zero (no seam where the object meets its support); 0: a hard edge."""
    face_band: float = 0.05
    """Depth inside each box face, as a fraction of the box's edge along that axis, over which the
    deformation fades out to zero (no seam at the box); 0: a hard edge."""
    plane_threshold: float = 0.015
    """RANSAC inlier distance of the support plane, as a fraction of the box's extent along its axis
    (2, 4 and 6 times it are tried in turn when no plane is found: a soft support is a thick layer)."""
    min_gaussians: int = 50
    """Fewest Gaussians of the object (in the box, above the support) to deform."""
    scattered_ratio: float = 6.0
    """The box is rejected as holding only scattered Gaussians when their k-NN spacing (among all of
    the model's Gaussians) is at least this many times the model's typical spacing."""
    cut_fraction: float = 0.02
    """Warn that the box cuts through the object when more than this fraction of the object's dense
    Gaussians lie within ``face_band`` of a side or top face."""
    max_fade_stretch: float = 3.0
    """The fade bands widen until no Gaussian in them is stretched more than this many times (the
    largest singular value of the faded map's Jacobian) beyond what the cage itself does."""

    def __post_init__(self) -> None:
        for name in ("contact_band", "face_band", "plane_threshold", "cut_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v < 0.5):
                raise CageGSError(f"selection {name.replace('_', '-')} must be in [0, 0.5), got {v}")
        if not (math.isfinite(self.max_fade_stretch) and self.max_fade_stretch > 1):
            raise CageGSError(f"selection max-fade-stretch must be > 1, got {self.max_fade_stretch}")
        if self.support not in ("auto", "none"):
            raise CageGSError(f"--support must be auto or none, got {self.support!r}")
        if self.base not in ("pin", "free"):
            raise CageGSError(f"--base must be pin or free, got {self.base!r}")
        if self.support_up not in UP_CHOICES:
            raise CageGSError(f"--support-up must be one of {', '.join(UP_CHOICES)}, got {self.support_up!r}")


@dataclass
class Selection:
    """The result of :func:`select_object`."""

    box: Box
    in_box: Tensor
    """[N] bool: the Gaussian is in the box."""
    moving: Tensor
    """[N] bool: the Gaussian belongs to the object (in the box, above the support layer)."""
    support: Tensor
    """[N] bool: in the box, on or under the support plane (never moves)."""
    plane: SupportPlane | None
    frame: ObjectFrame
    warnings: list[str] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def up(self) -> Tensor:
        """[3] float64 the object's up direction (model frame)."""
        return self.frame.rotation[:, 1]


def _spacing(queries: Tensor, tree, k: int) -> float:
    dist, _ = tree.query(queries.numpy(), k=k + 1)
    return float(np.median(dist[:, k]))


def select_object(
    means: Tensor,
    opacities: Tensor,
    box: Box,
    settings: SelectionSettings | None = None,
    seed: int = 0,
) -> Selection:
    """Split a model's Gaussians into untouched (outside the box), support and object.

    Args:
        means: [N, 3] the model's Gaussian centres (checkpoint dtype: the box test follows
            nerfstudio's arithmetic in it).
        opacities: [N, 1] or [N] logit opacities.
        box: the selection box.
        settings: options (defaults if None).
        seed: seed of the support plane's RANSAC and of the spacing estimate's subsets.

    Returns:
        The :class:`Selection` with counts and the support plane in ``report`` and any warnings.

    Raises:
        CageGSError: the box holds no Gaussian, only scattered ones, or fewer than
            ``settings.min_gaussians`` above the support.
    """
    settings = settings or SelectionSettings()
    n = int(means.shape[0])
    finite = torch.isfinite(means).all(1)
    in_box = box.within(means).cpu() & finite.cpu()
    n_in = int(in_box.sum())
    if n_in == 0:
        lo = means[finite].amin(0).tolist() if bool(finite.any()) else [float("nan")] * 3
        hi = means[finite].amax(0).tolist() if bool(finite.any()) else [float("nan")] * 3
        span = " ".join(f"{a:.3g}..{b:.3g}" for a, b in zip(lo, hi, strict=True))
        raise CageGSError(
            f"the box ({box.describe()}) holds none of the {n:,} Gaussians (they span x y z {span}): "
            "set it in the model's frame, e.g. copy ns-viewer's crop box values"
        )
    m64 = means.detach().to("cpu", torch.float64)
    pts_in = m64[in_box]
    opac = torch.sigmoid(opacities.detach().reshape(-1).to("cpu", torch.float64))

    from scipy.spatial import cKDTree

    gen = torch.Generator().manual_seed(seed)
    all_finite = m64[finite.cpu()]
    tree = cKDTree(all_finite.numpy())
    k = 8
    if all_finite.shape[0] > k + 1 and n_in > 0:
        sub_all = all_finite[torch.randperm(all_finite.shape[0], generator=gen)[:4000]]
        sub_in = pts_in[torch.randperm(n_in, generator=gen)[:4000]]
        model_spacing = _spacing(sub_all, tree, min(k, all_finite.shape[0] - 1))
        box_spacing = _spacing(sub_in, tree, min(k, all_finite.shape[0] - 1))
    else:
        model_spacing = box_spacing = float("nan")
    if n_in < settings.min_gaussians or (
        math.isfinite(model_spacing)
        and model_spacing > 0
        and box_spacing >= settings.scattered_ratio * model_spacing
    ):
        raise CageGSError(
            f"the box holds only {n_in:,} scattered Gaussians (k-NN spacing {box_spacing:.3g}, "
            f"{model_spacing:.3g} in the model's dense parts): move or grow the box onto the object"
        )

    plane = None
    if settings.support == "auto":
        # a soft support (a mattress, a cushion) is a thick layer: thicker inlier slabs in turn
        for (contrast, low), factor in itertools.product(SUPPORT_PASSES, SUPPORT_THICKER):
            threshold = min(settings.plane_threshold * factor, 0.45)
            plane = fit_support_plane(
                pts_in, box, settings.support_up, threshold=threshold, low_fraction=low,
                layer_contrast=contrast, seed=seed,
            )  # fmt: skip
            if plane is not None:
                break
    warnings: list[str] = []
    if plane is not None:
        height = plane.height(m64)
        support = in_box & (height <= plane.tolerance)
        up_dir = plane.normal
    else:
        support = torch.zeros(n, dtype=torch.bool)
        if settings.support == "auto":
            warnings.append(
                "no support plane under the object in the box: the whole box content is deformed and "
                "its base is not pinned (--support none to say so, or lower the box onto the floor)"
            )
        if settings.support_up == "auto":
            up_dir = box.rotation_matrix[:, 2]  # nerfstudio's frames are z-up
        else:
            name, idx, sign = _axis_candidates(settings.support_up)[0]
            up_dir = box.rotation_matrix[:, idx] * sign
    moving = in_box & ~support
    n_move = int(moving.sum())
    if n_move < settings.min_gaussians:
        raise CageGSError(
            f"only {n_move} Gaussians of the box lie above its support plane (of {n_in:,} in the box): "
            "the box holds no object; move it onto one or use --support none"
        )
    frame = object_frame(box, up_dir)

    # Does the box cut through the object? Dense object Gaussians at a side or top face.
    local = box_local(box, m64[moving])
    half = box.size / 2
    band = torch.clamp(box.size * max(settings.face_band, 0.01), min=1e-12)
    near_lo = (local + half) < band
    near_hi = (half - local) < band
    up_local = box.rotation_matrix.T @ frame.rotation[:, 1]
    down_axis = int(torch.argmax(up_local.abs()))
    down_is_lo = bool(up_local[down_axis] > 0)
    if down_is_lo:
        near_lo[:, down_axis] = False
    else:
        near_hi[:, down_axis] = False
    dense_move = opac[moving] > 0.5
    cut_faces = []
    names = "xyz"
    for axis in range(3):
        for side, near in (("-", near_lo), ("+", near_hi)):
            hit = near[:, axis] & dense_move
            frac = float(hit.double().mean()) if hit.numel() else 0.0
            if frac > settings.cut_fraction:
                cut_faces.append((f"{side}{names[axis]}", int(hit.sum()), frac))
    if cut_faces:
        listing = ", ".join(f"{c} {f:.0%}" for c, _, f in cut_faces)
        warnings.append(
            f"the box cuts through the object: {sum(c for _, c, _ in cut_faces):,} opaque Gaussians lie at "
            f"its faces ({listing} of the object): enlarge --obb-scale / the crop box on those faces "
            "(their deformation fades to zero there)"
        )
    report = {
        "box": {"center": list(box.center), "rotation_rpy": list(box.rotation), "scale": list(box.scale)},
        "num_gaussians": n,
        "in_box": n_in,
        "support": int(support.sum()),
        "object": n_move,
        "untouched_outside_box": n - n_in,
        "support_plane": None if plane is None else plane.as_json(),
        "object_height": float(
            (m64[moving] @ frame.rotation[:, 1]).max() - (m64[moving] @ frame.rotation[:, 1]).min()
        )
        if plane is None
        else float(plane.height(m64[moving]).max()),
        "spacing_box": box_spacing,
        "spacing_model": model_spacing,
        "box_faces_cut": [c for c, _, _ in cut_faces],
    }
    return Selection(box, in_box, moving, support, plane, frame, warnings, report)


# --------------------------------------------------------------------------------------------------
# base and blending
# --------------------------------------------------------------------------------------------------


@dataclass
class BasePin:
    """What :func:`pin_base` did."""

    shift: float
    """Translation of the deformed cage along the up direction (model units)."""
    source_base: float
    """Lowest height of the object samples along up, before."""
    deformed_base_unpinned: float
    """Their lowest height after the learned deformation, before the shift."""


def pin_base(cage_src, cage_dst, samples: Tensor, up: Tensor):
    """Translate the deformed cage along ``up`` so the deformed samples' lowest point stays put.

    MVC reproduces translations (Σφ = 1), so moving every deformed-cage vertex by s·up moves every
    deformed point by exactly s·up and leaves the Jacobians unchanged.

    Args:
        cage_src: source cage (model frame).
        cage_dst: deformed cage (same faces).
        samples: [P, 3] the object's samples the cage was learned from (model frame).
        up: [3] unit up direction.

    Returns:
        (the shifted deformed cage, :class:`BasePin`).
    """
    from cagegs_ns.ops.mvc import mean_value_coordinates_chunked
    from cagegs_ns.types import Cage

    up = up.to(torch.float64).cpu()
    x = samples.detach().to("cpu", torch.float64)
    phi, _ = mean_value_coordinates_chunked(x, cage_src.verts.to("cpu", torch.float64), cage_src.faces.cpu())
    deformed = phi @ cage_dst.verts.to("cpu", torch.float64)
    base_src = float((x @ up).min())
    base_def = float((deformed @ up).min())
    shift = base_src - base_def
    verts = cage_dst.verts + (shift * up).to(cage_dst.verts)
    return Cage(verts, cage_dst.faces), BasePin(shift, base_src, base_def)


def _smoothstep(t: Tensor) -> tuple[Tensor, Tensor]:
    """s(t) = 3t² − 2t³ clamped to [0, 1], and ds/dt."""
    tc = t.clamp(0.0, 1.0)
    s = tc * tc * (3.0 - 2.0 * tc)
    ds = torch.where((t > 0) & (t < 1), 6.0 * tc * (1.0 - tc), torch.zeros_like(t))
    return s, ds


def _fold_safe_width(t: Tensor, inward: Tensor, width: float, cap: float) -> float:
    """Widen a fade band until no Gaussian in it can fold.

    Across a band of width b the weight's slope is at most 1.5 / b, so a Gaussian moving by ``inward``
    (its displacement along the band coordinate's gradient) folds over its neighbours when
    1.5 · (−inward) / b >= 1. The band grows until 1.5 · max(−inward) / b <= 0.5 over the Gaussians
    in it (at most ``cap``)."""
    for _ in range(8):
        inside = (t >= 0) & (t < width)
        push = float((-inward[inside]).clamp(min=0).max()) if bool(inside.any()) else 0.0
        need = 3.0 * push
        if need <= width or width >= cap:
            break
        width = min(cap, max(need, 1.25 * width))
    return width


def fade_widths(
    points: Tensor, displacement: Tensor, selection: Selection, settings: SelectionSettings
) -> dict[str, Any]:
    """Widths of the fade bands (model units) for :func:`scene_weights`.

    The bands start at ``contact_band`` x the object's height above its support layer and
    ``face_band`` x the box's edge, and are widened where the cage pushes Gaussians towards the
    support or a face faster than a band of that width can fade without folding
    (:func:`_fold_safe_width`).

    Args:
        points: [M, 3] centres of the moving Gaussians.
        displacement: [M, 3] their displacement by the cage (μ' − x).
        selection: from :func:`select_object`.
        settings: the bands.

    Returns:
        ``{"contact": b or None, "faces": {"-x": b, "+x": b, ...} or None}``.
    """
    x = points.detach().to(torch.float64)
    disp = displacement.detach().to(torch.float64)
    out: dict[str, Any] = {"contact": None, "faces": None}
    plane = selection.plane
    if plane is not None and settings.contact_band > 0:
        h = plane.height(x) - plane.tolerance
        span = max(float(h.max()) if h.numel() else 0.0, 1e-12)
        width = max(settings.contact_band * span, 1e-12)
        out["contact"] = _fold_safe_width(h, disp @ plane.normal.to(x.device), width, 0.5 * span)
    if settings.face_band > 0:
        rot = selection.box.rotation_matrix.to(x.device)
        local = (x - selection.box.center_tensor.to(x.device)) @ rot
        half = selection.box.size / 2
        faces = {}
        for axis in range(3):
            for sign in (1.0, -1.0):
                depth = float(half[axis]) + sign * local[:, axis]  # distance inside the face
                inward = sign * (disp @ rot[:, axis])
                width = max(float(selection.box.size[axis]) * settings.face_band, 1e-12)
                faces[f"{'-' if sign > 0 else '+'}{'xyz'[axis]}"] = _fold_safe_width(
                    depth, inward, width, float(half[axis])
                )
        out["faces"] = faces
    return out


def scene_weights(points: Tensor, selection: Selection, widths: dict[str, Any]) -> tuple[Tensor, Tensor]:
    """Weights w in [0, 1] of the moving Gaussians and their gradients ∇w (model frame).

    w = w_contact · Π_faces w_face with w_contact = s((h − tol) / b_c), h the height above the
    support, and w_face = s(d / b_f) for each face at depth d inside the box; s is the smoothstep
    and the widths b come from :func:`fade_widths` (a missing band is no fade).

    Args:
        points: [M, 3] centres of the moving Gaussians.
        selection: from :func:`select_object`.
        widths: from :func:`fade_widths`.

    Returns:
        w: [M] float64; grad: [M, 3] float64.
    """
    x = points.detach().to(torch.float64)
    dev = x.device
    w = torch.ones(x.shape[0], dtype=torch.float64, device=dev)
    grad = torch.zeros(x.shape[0], 3, dtype=torch.float64, device=dev)
    plane = selection.plane
    if plane is not None and widths.get("contact"):
        width = float(widths["contact"])
        normal = plane.normal.to(dev)
        s, ds = _smoothstep((plane.height(x) - plane.tolerance) / width)
        grad = grad * s[:, None] + (w * ds / width)[:, None] * normal[None, :]
        w = w * s
    if widths.get("faces"):
        rot = selection.box.rotation_matrix.to(dev)
        local = (x - selection.box.center_tensor.to(dev)) @ rot
        half = selection.box.size.to(dev) / 2
        for axis in range(3):
            for sign in (1.0, -1.0):
                width = float(widths["faces"][f"{'-' if sign > 0 else '+'}{'xyz'[axis]}"])
                s, ds = _smoothstep((half[axis] + sign * local[:, axis]) / width)
                dworld = rot[:, axis] * (sign / width)
                grad = grad * s[:, None] + (w * ds)[:, None] * dworld[None, :]
                w = w * s
    return w, grad


def _widen_bands(widths: dict[str, Any], points: Tensor, selection: Selection, factor: float = 1.5) -> bool:
    """Widen (in place) every fade band that holds one of ``points`` (folded or stretched there) by
    ``factor``, up to its cap (half the object's height; the box's edge less the opposite face's
    band, at least half the edge). Returns whether any band grew."""
    x = points.detach().to(torch.float64)
    grew = False
    plane = selection.plane
    if plane is not None and widths.get("contact"):
        h = plane.height(x) - plane.tolerance
        cap = 0.5 * float(selection.report.get("object_height", widths["contact"] * 10))
        if bool(((h >= 0) & (h < widths["contact"])).any()) and widths["contact"] < cap:
            widths["contact"] = min(cap, factor * widths["contact"])
            grew = True
    if widths.get("faces"):
        rot = selection.box.rotation_matrix.to(x.device)
        local = (x - selection.box.center_tensor.to(x.device)) @ rot
        half = selection.box.size / 2
        for axis in range(3):
            for sign in (1.0, -1.0):
                key = f"{'-' if sign > 0 else '+'}{'xyz'[axis]}"
                opposite = f"{'+' if sign > 0 else '-'}{'xyz'[axis]}"
                depth = float(half[axis]) + sign * local[:, axis]
                # up to the opposite face's band: the whole edge is the most a fade can use
                cap = max(float(half[axis]), 2 * float(half[axis]) - widths["faces"][opposite])
                if bool((depth < widths["faces"][key]).any()) and widths["faces"][key] < cap:
                    widths["faces"][key] = min(cap, factor * widths["faces"][key])
                    grew = True
    return grew


def blend_field(means: Tensor, deformed: Tensor, jacobian: Tensor, w: Tensor, grad: Tensor):
    """The cage map faded by weights: μ'' = x + w (μ' − x), J'' = I + w (J − I) + (μ' − x) ∇wᵀ.

    Args:
        means: [M, 3] centres x.
        deformed: [M, 3] μ' (float64).
        jacobian: [M, 3, 3] J = dμ'/dx.
        w: [M] weights; grad: [M, 3] their gradients.

    Returns:
        (deformed [M, 3], jacobian [M, 3, 3]) float64.
    """
    x = means.detach().to(torch.float64)
    disp = deformed.to(torch.float64) - x
    eye = torch.eye(3, dtype=torch.float64, device=x.device)
    jac = eye + w[:, None, None] * (jacobian.to(torch.float64) - eye) + disp[:, :, None] * grad[:, None, :]
    return x + w[:, None] * disp, jac


def scatter_splats(full, moving: Tensor, deformed_subset):
    """``full`` with the rows ``moving`` replaced by ``deformed_subset``'s (every other row is the
    very same value: outside the selection nothing is recomputed)."""
    from cagegs_ns.types import Splats

    idx = torch.nonzero(moving.to(full.means.device)).squeeze(1)
    out = {}
    for name, t in full.as_dict().items():
        new = t.clone()
        new[idx] = getattr(deformed_subset, name).to(t)
        out[name] = new
    return Splats(**out)


def seam_metric(before: Tensor, after: Tensor, k: int = 8) -> dict[str, float]:
    """How continuous a displacement field is between neighbouring Gaussians.

    For every Gaussian that moved and each of its k nearest source neighbours, the jump
    |d_i − d_j| / |x_i − x_j| of the displacement d = after − before. Returns the median and the
    99th percentile of that ratio, and ``max_jump`` (the largest |d_i − d_j| between neighbours).
    """
    from scipy.spatial import cKDTree

    x = before.detach().to("cpu", torch.float64).numpy()
    d = (after.detach().to("cpu", torch.float64) - before.detach().to("cpu", torch.float64)).numpy()
    moved = np.linalg.norm(d, axis=1) > 0
    if not moved.any():
        return {"ratio_median": 0.0, "ratio_p99": 0.0, "max_jump": 0.0}
    dist, idx = cKDTree(x).query(x[moved], k=k + 1)
    jump = np.linalg.norm(d[moved][:, None, :] - d[idx[:, 1:]], axis=-1)
    ratio = jump / np.maximum(dist[:, 1:], 1e-300)
    return {
        "ratio_median": float(np.median(ratio)),
        "ratio_p99": float(np.quantile(ratio, 0.99)),
        "max_jump": float(jump.max()),
    }


# --------------------------------------------------------------------------------------------------
# the stages' helpers
# --------------------------------------------------------------------------------------------------


def object_samples(splats, selection: Selection, num_samples: int, seed: int = 0) -> Tensor:
    """Opacity-weighted samples of the object's Gaussians (model frame), for cage learning.

    Returns:
        [P, 3] float64 samples (``cagegs_ns.targets.sample_source_points`` of the moving Gaussians).
    """
    from cagegs_ns.targets import sample_source_points

    idx = torch.nonzero(selection.moving.to(splats.means.device)).squeeze(1)
    return sample_source_points(splats.index(idx), num_samples, seed=seed)


@dataclass
class SceneDeformation:
    """The scene after :func:`deform_scene`."""

    splats: Any
    """The whole model: the object's rows deformed, every other row the source's very values."""
    deformed_means: Tensor
    """[N, 3] float64 μ'' at λ = 1 of every Gaussian (the source centre where nothing moves)."""
    jacobian: Tensor
    """[N, 3, 3] float64 J'' at λ = 1 (the identity where nothing moves)."""
    stats: dict[str, Any]


def deform_scene(
    splats,
    selection: Selection,
    cage_src,
    cage_dst,
    deform_settings,
    settings: SelectionSettings,
    seed: int = 0,
):
    """Deform only the object's Gaussians of a scene, faded to zero at its support and box faces.

    Args:
        splats: the whole model (N Gaussians).
        selection: from :func:`select_object`.
        cage_src, cage_dst: the cage pair in the model frame (``cage_dst`` already base-pinned).
        deform_settings: ``cagegs_ns.ops.deform.DeformSettings`` (its ``outside`` policy applies to
            object Gaussians outside the source cage; ``interpolation`` is λ).
        settings: the selection's bands.
        seed: seed of the sampled Jacobian scheme.

    Returns:
        :class:`SceneDeformation`.
    """
    from cagegs_ns.ops.covariance import det3
    from cagegs_ns.ops.deform import DeformField, apply_deformation, compute_deformation

    device = splats.means.device
    moving = selection.moving.to(device)
    idx = torch.nonzero(moving).squeeze(1)
    sub = splats.index(idx)
    field_ = compute_deformation(
        sub.means, cage_src.to(device), cage_dst.to(device), deform_settings, seed=seed
    )
    widths = fade_widths(sub.means, field_.deformed_means - sub.means.double(), selection, settings)
    raw_ok = det3(field_.jacobian) > 0
    # a fade may stretch a Gaussian up to max_fade_stretch, or as much as the cage itself does
    stretch_cap = torch.linalg.matrix_norm(field_.jacobian.to(torch.float64), ord=2).clamp(
        min=settings.max_fade_stretch
    )
    for _ in range(16):
        w, grad = scene_weights(sub.means, selection, widths)
        mu, jac = blend_field(sub.means, field_.deformed_means, field_.jacobian, w, grad)
        bad = (det3(jac) <= 0) & raw_ok  # folded by a fade, not by the cage itself
        faded = torch.nonzero((w > 0) & (w < 1)).squeeze(1)
        if faded.numel():
            stretch = torch.linalg.matrix_norm(jac[faded], ord=2)
            bad[faded[stretch > stretch_cap[faded] * (1 + 1e-9)]] = True  # streaks at a band
        if not bool(bad.any()) or not _widen_bands(widths, sub.means[bad], selection):
            break
    blended = DeformField(mu, jac, field_.inside, field_.finite, dict(field_.stats))
    out_sub, stats = apply_deformation(sub, blended, deform_settings.interpolation, deform_settings)
    out = scatter_splats(splats, moving, out_sub)
    n = splats.num
    all_mu = splats.means.detach().to(torch.float64).clone()
    all_mu[idx] = mu
    all_jac = torch.eye(3, dtype=torch.float64, device=device).repeat(n, 1, 1)
    all_jac[idx] = jac
    stats = {
        **stats,
        "num_deformed": int(idx.numel()),
        "weight_one": int((w >= 1.0).sum()),
        "weight_faded": int(((w > 0) & (w < 1)).sum()),
        "weight_zero": int((w <= 0).sum()),
        "object_outside_source_cage": field_.num_outside,
        "fade_max_stretch": float(torch.linalg.matrix_norm(jac[faded], ord=2).max())
        if faded.numel()
        else 1.0,
        "fade_widths": widths,
    }
    return SceneDeformation(out, all_mu, all_jac, stats)


def place_cages(selection: Selection, samples: Tensor, cage_src, cage_dst, settings: SelectionSettings):
    """The deformed cage placed on the support: :func:`pin_base` when the box has a support plane
    and ``settings.base`` is ``"pin"``; otherwise the cage as it is.

    Args:
        selection: from :func:`select_object`.
        samples: [P, 3] the object's samples (model frame) the cage was made for.
        cage_src, cage_dst: the cage pair in the model frame.
        settings: the base policy.

    Returns:
        (deformed cage, the report's ``base`` entry).
    """
    if selection.plane is None or settings.base != "pin":
        why = "no support plane" if selection.plane is None else "--base free"
        return cage_dst, {"pinned": False, "why": why}
    pinned, pin = pin_base(cage_src, cage_dst, samples, selection.up)
    return pinned, {
        "pinned": True,
        "shift_along_up": pin.shift,
        "lowest_height_source": pin.source_base - selection.plane.offset,
        "lowest_height_unpinned": pin.deformed_base_unpinned - selection.plane.offset,
    }


def buffers_of(box: Box) -> dict[str, Tensor]:
    """The box as the viewer's ``cage_obb_center/rotation/scale`` values ([3] each; rotation as
    roll-pitch-yaw radians, nerfstudio's convention)."""
    return {
        "center": torch.tensor(box.center, dtype=torch.float64),
        "rotation": torch.tensor(box.rotation, dtype=torch.float64),
        "scale": torch.tensor(box.scale, dtype=torch.float64),
    }


def lowest_point_report(source_means: Tensor, deformed_means: Tensor, selection: Selection) -> dict[str, Any]:
    """Heights above the support (or along up) of the object's lowest Gaussian before and after, and
    the largest displacement of a support Gaussian (0 when nothing under the object moved)."""
    moving = selection.moving.to(source_means.device)
    up = selection.up.to(source_means.device)
    offset = selection.plane.offset if selection.plane is not None else 0.0
    before = source_means.detach().to(torch.float64) @ up - offset
    after = deformed_means.detach().to(torch.float64) @ up - offset
    support = selection.support.to(source_means.device)
    moved = (deformed_means.detach().to(torch.float64) - source_means.detach().to(torch.float64)).norm(dim=1)
    return {
        "object_lowest_before": float(before[moving].min()),
        "object_lowest_after": float(after[moving].min()),
        "object_top_before": float(before[moving].max()),
        "object_top_after": float(after[moving].max()),
        "support_max_displacement": float(moved[support].max()) if bool(support.any()) else 0.0,
    }
