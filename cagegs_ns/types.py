"""Core data types.

Conventions (docs/design.md):
    N gaussians, P sampled points, V cage vertices, F cage faces.
    quats are wxyz (not necessarily unit in a checkpoint; normalise on read),
    scales are log, opacities are logit, features_rest uses gsplat/nerfstudio real-SH ordering
    with K = (degree + 1)^2 coefficients per channel ([N, K-1, 3]).
    Cage faces are wound outward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

GAUSS_PARAM_NAMES = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")


@dataclass
class Splats:
    """A set of N 3D Gaussians in splatfacto's parameterisation.

    Attributes:
        means: [N, 3] centres.
        quats: [N, 4] rotations, wxyz.
        scales: [N, 3] log scales.
        opacities: [N, 1] logit opacities.
        features_dc: [N, 3] degree-0 SH coefficients.
        features_rest: [N, K-1, 3] SH coefficients of degrees 1..d (K = (d+1)^2; K-1 may be 0).
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    features_dc: Tensor
    features_rest: Tensor

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expect = {
            "means": (n, 3),
            "quats": (n, 4),
            "scales": (n, 3),
            "opacities": (n, 1),
            "features_dc": (n, 3),
        }
        for name, shape in expect.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"Splats.{name} must have shape {shape}, got {tuple(t.shape)}")
        fr = self.features_rest
        if fr.dim() != 3 or fr.shape[0] != n or fr.shape[2] != 3:
            raise ValueError(f"Splats.features_rest must have shape [N, K-1, 3], got {tuple(fr.shape)}")
        k = fr.shape[1] + 1
        d = math.isqrt(k) - 1
        if (d + 1) ** 2 != k or d > 3:
            raise ValueError(f"features_rest has {fr.shape[1]} coefficients: not (d+1)^2-1 for d in 0..3")

    @property
    def num(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return math.isqrt(self.features_rest.shape[1] + 1) - 1

    def as_dict(self) -> dict[str, Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def to(self, *args, **kwargs) -> Splats:
        return Splats(**{k: v.to(*args, **kwargs) for k, v in self.as_dict().items()})

    def replace(self, **changes: Tensor) -> Splats:
        return replace(self, **changes)

    def index(self, idx: Tensor) -> Splats:
        return Splats(**{k: v[idx] for k, v in self.as_dict().items()})

    def normalized_quats(self) -> Tensor:
        return torch.nn.functional.normalize(self.quats, dim=-1)


@dataclass
class Cage:
    """A closed, outward-wound triangle cage.

    Attributes:
        verts: [V, 3] vertex positions (float64 for geometry maths).
        faces: [F, 3] vertex indices (int64), counter-clockwise seen from outside.
    """

    verts: Tensor
    faces: Tensor

    def __post_init__(self) -> None:
        if self.verts.dim() != 2 or self.verts.shape[1] != 3:
            raise ValueError(f"Cage.verts must have shape [V, 3], got {tuple(self.verts.shape)}")
        if self.faces.dim() != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"Cage.faces must have shape [F, 3], got {tuple(self.faces.shape)}")
        self.faces = self.faces.long()

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    def with_verts(self, verts: Tensor) -> Cage:
        if verts.shape != self.verts.shape:
            raise ValueError(
                f"deformed cage has {tuple(verts.shape)} vertices, source cage has {tuple(self.verts.shape)}"
            )
        return Cage(verts, self.faces)

    def to(self, *args, **kwargs) -> Cage:
        verts = self.verts.to(*args, **kwargs)
        return Cage(verts, self.faces.to(device=verts.device))


# ---------------------------------------------------------------------------------------------
# viewer buffers: what a cagegs run stores next to the Gaussians (read by `cagegs_ns.ns.model`)
# ---------------------------------------------------------------------------------------------

CAGE_BUFFERS: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "cage_source_means": ((0, 3), torch.float32),
    "cage_deformed_means": ((0, 3), torch.float32),
    "cage_jacobian": ((0, 3, 3), torch.float32),
    "cage_source_quats": ((0, 4), torch.float32),
    "cage_source_scales": ((0, 3), torch.float32),
    "cage_source_features_rest": ((0, 0, 3), torch.float32),
    "cage_source_verts": ((0, 3), torch.float32),
    "cage_deformed_verts": ((0, 3), torch.float32),
    "cage_faces": ((0, 3), torch.int64),
    "cage_lambda": ((), torch.float32),
}
"""Checkpoint buffers (``_model.<name>``) of a cagegs run: name -> (shape of the empty buffer of a
model without a cage, dtype). The first six are per Gaussian ([N, ...]); the checkpoint is the
source of truth for their shapes."""

PER_GAUSSIAN_BUFFERS = (
    "cage_source_means",
    "cage_deformed_means",
    "cage_jacobian",
    "cage_source_quats",
    "cage_source_scales",
    "cage_source_features_rest",
)
"""The :data:`CAGE_BUFFERS` with one row per Gaussian."""

SELECTION_BOX_PREFIX = "cage_obb_"
"""Prefix of the :data:`SELECTION_BUFFERS` names (the rest is the box field: center, rotation, scale)."""

SELECTION_BUFFERS: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "cage_obb_center": ((3,), torch.float32),
    "cage_obb_rotation": ((3,), torch.float32),
    "cage_obb_scale": ((3,), torch.float32),
}
"""Optional buffers of a run deformed within an object selection box (absent otherwise): the box
centre [3], its rotation as roll, pitch, yaw in radians [3] (as nerfstudio's
``OrientedBox.from_params``) and its full extents [3], in the run's world frame."""


def viewer_buffers(
    source: Splats,
    deformed_means: Tensor,
    jacobian: Tensor,
    cage_src: Cage,
    cage_dst: Cage,
    lam: float,
    position_only: bool = False,
    selection_box: dict[str, Tensor] | None = None,
) -> dict[str, Tensor]:
    """The :data:`CAGE_BUFFERS` (and, with a selection box, :data:`SELECTION_BUFFERS`) of a run.

    They let the viewer re-evaluate the deformation at any λ without MVC.

    Args:
        source: the N source Gaussians.
        deformed_means: [N, 3] centres at λ = 1.
        jacobian: [N, 3, 3] J at λ = 1. With ``position_only`` the identity is stored instead, so
            the viewer's slider moves centres only, like the run itself.
        cage_src: source cage.
        cage_dst: deformed cage at λ = 1 (same faces).
        lam: the λ the run is written at.
        position_only: the run keeps rotations and scales (covariance ``keep``).
        selection_box: optional ``{"center", "rotation", "scale"}`` tensors of shape [3].

    Returns:
        Buffer name -> CPU tensor in the schema's dtype.
    """
    f32 = torch.float32
    jac = jacobian.detach().to("cpu", f32)
    if position_only:
        jac = torch.eye(3, dtype=f32).expand_as(jac).contiguous()
    values = {
        "cage_source_means": source.means,
        "cage_deformed_means": deformed_means,
        "cage_jacobian": jac,
        "cage_source_quats": source.quats,
        "cage_source_scales": source.scales,
        "cage_source_features_rest": source.features_rest,
        "cage_source_verts": cage_src.verts,
        "cage_deformed_verts": cage_dst.verts,
        "cage_faces": cage_src.faces,
        "cage_lambda": torch.tensor(float(lam)),
    }
    out = {name: values[name].detach().to("cpu", dtype) for name, (_, dtype) in CAGE_BUFFERS.items()}
    if selection_box is not None:
        for key, (shape, dtype) in SELECTION_BUFFERS.items():
            t = torch.as_tensor(selection_box[key.removeprefix("cage_obb_")]).detach().to("cpu", dtype)
            if tuple(t.shape) != shape:
                raise ValueError(f"selection box {key} must have shape {shape}, got {tuple(t.shape)}")
            out[key] = t
    return out
