"""Core data types.

Conventions (see DESIGN.md §2):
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
