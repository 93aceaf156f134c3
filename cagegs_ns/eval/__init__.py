"""Evaluation: geometry (Chamfer), per-Gaussian statistics, image metrics, DINO similarity, renderers.

Layers as in the rest of the package:
    - ``metrics``: pure tensor maths (Chamfer protocol, Gaussian statistics, PSNR/SSIM, LPIPS gate).
    - ``dino``: DINOv2 loading (offline) and the paper's directional similarity.
    - ``evaluate``: ``ns-cage-eval``'s evaluation of a run (target frame, scored Gaussians, results).
    - ``mesh_render``: textured meshes, adaptive refinement, an OpenGL (moderngl/EGL) renderer.
    - the cameras are :mod:`cagegs_ns.cameras`; rendering a run with nerfstudio (and the render
      metrics) is :mod:`cagegs_ns.ns.render`.

Importing this package imports none of nerfstudio, moderngl or DINOv2.
"""

from cagegs_ns.eval.metrics import (
    gaussian_statistics,
    protocol_chamfer,
    psnr,
    ssim,
)

__all__ = ["gaussian_statistics", "protocol_chamfer", "psnr", "ssim"]
