"""A small randomly initialised vision transformer with DINOv2's hub interface, for tests."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class TinyViT(nn.Module):
    """A small vision transformer: patch embedding, CLS token, pre-norm blocks, CLS features.

    Same interface as DINOv2's hub models: ``forward`` takes [B, 3, h, w] (h, w multiples of
    ``patch_size``) and returns the normalised CLS token [B, dim]; position embeddings are
    interpolated (bicubic) to the input's patch grid.

    Args:
        patch_size: patch side in pixels.
        dim: token size D.
        depth: number of blocks.
        heads: attention heads (must divide dim).
        mlp_ratio: hidden size of the MLPs over dim.
        grid: patch grid side the position embeddings are stored for.
    """

    def __init__(
        self,
        patch_size: int = 14,
        dim: int = 64,
        depth: int = 2,
        heads: int = 4,
        mlp_ratio: float = 2.0,
        grid: int = 4,
    ) -> None:
        super().__init__()
        if dim % heads != 0:
            raise ValueError(f"heads ({heads}) must divide dim ({dim})")
        self.patch_size = patch_size
        self.embed_dim = dim
        self.grid = grid
        self.patch_embed = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)
        self.cls_token = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + grid * grid, dim) * 0.02)
        self.blocks = nn.ModuleList([_Block(dim, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def _pos(self, gh: int, gw: int) -> Tensor:
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        if (gh, gw) != (self.grid, self.grid):
            p = patch_pos.reshape(1, self.grid, self.grid, -1).permute(0, 3, 1, 2)
            p = torch.nn.functional.interpolate(p, size=(gh, gw), mode="bicubic", align_corners=False)
            patch_pos = p.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat([cls_pos, patch_pos], 1)

    def forward(self, x: Tensor) -> Tensor:
        """[B, 3, h, w] -> [B, dim] normalised CLS token."""
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"input must be [B, 3, h, w], got {tuple(x.shape)}")
        if x.shape[2] % self.patch_size or x.shape[3] % self.patch_size:
            raise ValueError(
                f"input size {tuple(x.shape[2:])} is not a multiple of the patch size {self.patch_size}"
            )
        t = self.patch_embed(x)  # [B, D, gh, gw]
        gh, gw = t.shape[2], t.shape[3]
        t = t.flatten(2).transpose(1, 2)
        t = torch.cat([self.cls_token.expand(t.shape[0], -1, -1), t], 1) + self._pos(gh, gw)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t[:, 0])
