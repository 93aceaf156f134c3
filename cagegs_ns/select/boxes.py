"""The selection box: nerfstudio's oriented box (``--obb-*``) and the axis-aligned ``--crop-box``.

:class:`OrientedBox` has exactly the semantics of ``ns-export gaussian-splat``'s
``--obb-center/--obb-rotation/--obb-scale`` (the values of ``ns-viewer``'s crop controls): the
rotation is built from roll-pitch-yaw like nerfstudio's ``OrientedBox.from_params`` (viser's
``SO3.from_rpy_radians``: R = Rz(yaw) Ry(pitch) Rx(roll), via quaternions) and ``within`` is the
same computation (the box's 4x4 pose inverted in the points' dtype, strict inequalities), applied
to the checkpoint means as ``ns-export`` does. :class:`AxisBox` is ``--crop-box`` (inclusive
bounds). Everything outside the box is left bitwise as it is.

Conventions: N Gaussians; geometry in float64 except the box test, which follows nerfstudio's
arithmetic in the means' dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError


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


def buffers_of(box: Box) -> dict[str, Tensor]:
    """The box as the viewer's ``cage_obb_center/rotation/scale`` values ([3] each; rotation as
    roll-pitch-yaw radians, nerfstudio's convention)."""
    return {
        "center": torch.tensor(box.center, dtype=torch.float64),
        "rotation": torch.tensor(box.rotation, dtype=torch.float64),
        "scale": torch.tensor(box.scale, dtype=torch.float64),
    }
