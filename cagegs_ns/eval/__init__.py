"""Evaluation: geometry (Chamfer), per-Gaussian statistics, image metrics, DINO similarity, renderers.

Layers as in the rest of the package:
    - ``metrics``: pure tensor maths (Chamfer protocol, Gaussian statistics, PSNR/SSIM, LPIPS gate).
    - ``dino``: DINOv2 loading (offline) and the paper's directional similarity.
    - ``cameras``: camera maths and nerfstudio ``transforms.json`` (no nerfstudio import).
    - ``mesh_render``: textured meshes, adaptive refinement, an OpenGL (moderngl/EGL) renderer.
    - ``render``: the nerfstudio edge (render a run from given cameras); imports nerfstudio lazily.

Importing this package imports none of nerfstudio, moderngl or DINOv2.
"""

from cagegs_ns.eval.metrics import (
    gaussian_statistics,
    protocol_chamfer,
    psnr,
    ssim,
)

__all__ = ["gaussian_statistics", "protocol_chamfer", "psnr", "ssim"]
