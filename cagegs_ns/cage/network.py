"""NeuralCage-style network that predicts a source cage and its deformation (docs/design.md).

Layout (Yifan et al., CVPR 2020, ``NetworkFull`` with the PointNet encoder and per-vertex
decoders):

- a PointNet encoder shared by source and target: per point 3 → 64 → 128 → b, max-pool over the
  points, then Linear b → b;
- a source-cage decoder: per template vertex, MLP([code_s ⊕ C0_v]) → offset, C_s = C0 + offset;
- a merger: Linear 2b → 2b on [code_s ⊕ code_t];
- a deformed-cage decoder: per vertex, MLP([merged ⊕ C_s_v]) → offset, C_s→t = C_s + offset.

The last layer of each decoder is zero-initialised, so at step 0 ``C_s == C0`` and
``C_s→t == C_s`` exactly (the identity deformation).

The network runs in float32 (or whatever dtype it is cast to); the offsets are added to the
float64 template so cage geometry stays float64.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PointNetEncoder(nn.Module):
    """Global code of a point set: per-point MLP 3 → 64 → 128 → b, max-pool, Linear b → b.

    Args:
        bottleneck: code size b.
    """

    def __init__(self, bottleneck: int = 256) -> None:
        super().__init__()
        self.point_mlp = nn.Sequential(
            nn.Linear(3, 64),
            nn.ReLU(),
            nn.Linear(64, 128),
            nn.ReLU(),
            nn.Linear(128, bottleneck),
        )
        self.head = nn.Sequential(nn.Linear(bottleneck, bottleneck), nn.LeakyReLU(0.2))

    def forward(self, points: Tensor) -> Tensor:
        """points: [P, 3] → code [b]."""
        feats = self.point_mlp(points)  # [P, b]
        return self.head(feats.amax(0))


class VertexOffsetDecoder(nn.Module):
    """Per-vertex MLP on [code ⊕ vertex] → 3D offset, last layer zero-initialised.

    Hidden widths follow NeuralCage's ``PointGenCon``: (c + 3) → c/2 → c/4 → 3, LeakyReLU.

    Args:
        code_dim: size c of the conditioning code.
    """

    def __init__(self, code_dim: int) -> None:
        super().__init__()
        h1, h2 = max(code_dim // 2, 16), max(code_dim // 4, 8)
        self.mlp = nn.Sequential(
            nn.Linear(code_dim + 3, h1),
            nn.LeakyReLU(0.2),
            nn.Linear(h1, h2),
            nn.LeakyReLU(0.2),
            nn.Linear(h2, 3),
        )
        last = self.mlp[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, code: Tensor, verts: Tensor) -> Tensor:
        """code: [c], verts: [V, 3] → offsets [V, 3]."""
        x = torch.cat([code[None, :].expand(verts.shape[0], -1), verts], dim=1)
        return self.mlp(x)


class CageNetwork(nn.Module):
    """Predicts (C_s, C_s→t) from a source and a target point set.

    Args:
        template_verts: [V, 3] template cage C0 in the normalised frame (kept as a float64
            buffer).
        bottleneck: encoder code size b (NeuralCage's ShapeNet setting: 256).
    """

    def __init__(self, template_verts: Tensor, bottleneck: int = 256) -> None:
        super().__init__()
        if template_verts.dim() != 2 or template_verts.shape[1] != 3:
            raise ValueError(f"template_verts must have shape [V, 3], got {tuple(template_verts.shape)}")
        self.register_buffer("template_verts", template_verts.detach().to(torch.float64).clone())
        self.encoder = PointNetEncoder(bottleneck)
        self.source_decoder = VertexOffsetDecoder(bottleneck)
        self.merger = nn.Sequential(nn.Linear(2 * bottleneck, 2 * bottleneck), nn.LeakyReLU(0.2))
        self.deform_decoder = VertexOffsetDecoder(2 * bottleneck)

    @property
    def net_dtype(self) -> torch.dtype:
        return self.merger[0].weight.dtype

    def source_cage(self, code_s: Tensor) -> Tensor:
        """C_s [V, 3] (float64) from the source code."""
        c0 = self.template_verts
        offset = self.source_decoder(code_s, c0.to(self.net_dtype))
        return c0 + offset.to(c0.dtype)

    def deformed_cage(self, code_s: Tensor, code_t: Tensor, cage_src: Tensor) -> Tensor:
        """C_s→t [V, 3] (float64) from both codes and the source cage."""
        merged = self.merger(torch.cat([code_s, code_t]))
        offset = self.deform_decoder(merged, cage_src.to(self.net_dtype))
        return cage_src + offset.to(cage_src.dtype)

    def forward(self, source_points: Tensor, target_points: Tensor) -> tuple[Tensor, Tensor]:
        """Both cages for one pair.

        Args:
            source_points: [P, 3] normalised source samples.
            target_points: [Q, 3] normalised target samples.

        Returns:
            cage_src: [V, 3] C_s (float64).
            cage_dst: [V, 3] C_s→t (float64).
        """
        dt = self.net_dtype
        code_s = self.encoder(source_points.to(dt))
        code_t = self.encoder(target_points.to(dt))
        cage_src = self.source_cage(code_s)
        return cage_src, self.deformed_cage(code_s, code_t, cage_src)
