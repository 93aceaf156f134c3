"""Differentiable alpha (silhouette) rendering of 3D Gaussians given by means and covariances.

Two backends with the same maths (EWA splatting as in gsplat's ``classic`` mode):

- ``"gsplat"``: :func:`gsplat.rasterization` with ``covars=`` (CUDA only; gradients flow into
  the means and the covariances).
- ``"torch"``: a pure-PyTorch dense version for small images on any device (tests, CPU):
  perspective projection with gsplat's Jacobian (including its frustum clamp), ``eps2d`` added
  to the 2D covariance, per-pixel ``α = min(0.999, o·exp(-σ))`` with contributions below 1/255
  dropped, and ``alpha = 1 - Π(1 - α)`` (order-independent, so no depth sort is needed). It does
  not reproduce gsplat's 3-sigma tile culling nor its early stop at transmittance 1e-4, which
  change the alpha by well under 1e-2.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from cagegs_ns.cameras import PinholeCamera

Backend = Literal["auto", "gsplat", "torch"]

DEFAULT_EPS2D = 0.3
"""gsplat's default low-pass dilation of the 2D covariances, in pixels²."""

NEAR_PLANE = 0.01
"""Gaussians closer than this camera depth are not drawn (gsplat's default)."""

_MIN_ALPHA = 1.0 / 255.0
_MAX_ALPHA = 0.999
_PAIR_BUDGET = 4_000_000


def pick_backend(backend: Backend, device: torch.device) -> str:
    """``auto`` → gsplat on CUDA, torch elsewhere; gsplat off CUDA is an error."""
    if backend == "auto":
        return "gsplat" if device.type == "cuda" else "torch"
    if backend == "gsplat" and device.type != "cuda":
        raise ValueError("the gsplat renderer needs CUDA tensors; use backend 'torch' on the CPU")
    if backend not in ("gsplat", "torch"):
        raise ValueError(f"renderer backend must be 'auto', 'gsplat' or 'torch', got {backend!r}")
    return backend


def project_gaussians(
    means: Tensor, covars: Tensor, camera: PinholeCamera, eps2d: float = DEFAULT_EPS2D
) -> tuple[Tensor, Tensor, Tensor]:
    """EWA projection of 3D Gaussians to the image plane (gsplat's ``_persp_proj``).

    Args:
        means: [N, 3] world centres.
        covars: [N, 3, 3] world covariances.
        camera: the camera.
        eps2d: dilation added to the 2D covariances (pixels²).

    Returns:
        means2d: [N, 2] image coordinates of the centres.
        conics: [N, 3] upper triangle (a, b, c) of the inverse 2D covariance.
        depth: [N] camera-space depth (Gaussians with depth <= NEAR_PLANE must be dropped).
    """
    dtype, device = means.dtype, means.device
    w2c = camera.world_to_camera().to(device, dtype)
    rot, t = w2c[:3, :3], w2c[:3, 3]
    mc = means @ rot.T + t
    cov_c = rot @ covars @ rot.T
    tx, ty, tz = mc.unbind(-1)
    tz = torch.where(tz > NEAR_PLANE, tz, torch.full_like(tz, 1.0))  # dropped later; keeps grads finite
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    w, h = camera.width, camera.height
    tan_x, tan_y = 0.5 * w / fx, 0.5 * h / fy
    lim_xp, lim_xn = (w - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_yp, lim_yn = (h - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    txc = tz * torch.clamp(tx / tz, min=-lim_xn, max=lim_xp)
    tyc = tz * torch.clamp(ty / tz, min=-lim_yn, max=lim_yp)
    zero = torch.zeros_like(tz)
    jac = torch.stack([fx / tz, zero, -fx * txc / tz**2, zero, fy / tz, -fy * tyc / tz**2], -1).reshape(
        -1, 2, 3
    )
    cov2 = jac @ cov_c @ jac.transpose(-1, -2)
    a = cov2[:, 0, 0] + eps2d
    b = 0.5 * (cov2[:, 0, 1] + cov2[:, 1, 0])
    c = cov2[:, 1, 1] + eps2d
    det = (a * c - b * b).clamp(min=1e-10)
    conics = torch.stack([c / det, -b / det, a / det], -1)
    means2d = torch.stack([fx * tx / tz + cx, fy * ty / tz + cy], -1)
    return means2d, conics, mc[:, 2]


def _render_torch(
    means: Tensor, covars: Tensor, opacities: Tensor, camera: PinholeCamera, eps2d: float
) -> Tensor:
    means2d, conics, depth = project_gaussians(means, covars, camera, eps2d)
    keep = depth > NEAR_PLANE
    means2d, conics, opac = means2d[keep], conics[keep], opacities[keep]
    h, w = camera.height, camera.width
    dtype, device = means.dtype, means.device
    ys = torch.arange(h, dtype=dtype, device=device) + 0.5
    xs = torch.arange(w, dtype=dtype, device=device) + 0.5
    py, px = torch.meshgrid(ys, xs, indexing="ij")
    px, py = px.reshape(-1), py.reshape(-1)  # [HW]
    log_t = torch.zeros(h * w, dtype=dtype, device=device)
    step = max(1, _PAIR_BUDGET // max(1, h * w))
    for start in range(0, means2d.shape[0], step):
        m2, co, op = means2d[start : start + step], conics[start : start + step], opac[start : start + step]
        dx = px[None, :] - m2[:, 0:1]
        dy = py[None, :] - m2[:, 1:2]
        sigma = 0.5 * (co[:, 0:1] * dx * dx + co[:, 2:3] * dy * dy) + co[:, 1:2] * dx * dy
        alpha = torch.clamp(op[:, None] * torch.exp(-sigma.clamp(min=0.0)), max=_MAX_ALPHA)
        alpha = torch.where((sigma >= 0) & (alpha >= _MIN_ALPHA), alpha, torch.zeros_like(alpha))
        log_t = log_t + torch.log1p(-alpha).sum(0)
    return (1.0 - torch.exp(log_t)).reshape(h, w)


def _render_gsplat(
    means: Tensor, covars: Tensor, opacities: Tensor, camera: PinholeCamera, eps2d: float
) -> Tensor:
    from gsplat import rasterization

    device = means.device
    f32 = torch.float32
    n = means.shape[0]
    _, alphas, _ = rasterization(
        means.to(f32),
        None,
        None,
        opacities.to(f32),
        torch.zeros(n, 1, dtype=f32, device=device),
        camera.world_to_camera().to(device, f32)[None],
        camera.intrinsics().to(device, f32)[None],
        camera.width,
        camera.height,
        near_plane=NEAR_PLANE,
        eps2d=eps2d,
        packed=False,
        rasterize_mode="classic",
        covars=covars.to(f32),
    )
    return alphas[0, :, :, 0].to(means.dtype)


def render_alpha(
    means: Tensor,
    covars: Tensor,
    opacities: Tensor,
    camera: PinholeCamera,
    backend: Backend = "auto",
    eps2d: float = DEFAULT_EPS2D,
) -> Tensor:
    """Rendered alpha (accumulated opacity) of Gaussians seen by one camera; differentiable.

    Args:
        means: [N, 3] world centres.
        covars: [N, 3, 3] world covariances (symmetric positive semi-definite).
        opacities: [N] activated opacities in [0, 1].
        camera: the camera; the image is ``camera.height × camera.width``.
        backend: ``"gsplat"`` (CUDA), ``"torch"`` (any device, small images) or ``"auto"``.
        eps2d: 2D dilation in pixels² (gsplat's default 0.3).

    Returns:
        [H, W] alpha in [0, 1], in the dtype of ``means`` (gsplat computes in float32).
    """
    n = means.shape[0]
    if means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"means must have shape [N, 3], got {tuple(means.shape)}")
    if covars.shape != (n, 3, 3):
        raise ValueError(f"covars must have shape [N, 3, 3] = [{n}, 3, 3], got {tuple(covars.shape)}")
    if opacities.shape != (n,):
        raise ValueError(f"opacities must have shape [N] = [{n}], got {tuple(opacities.shape)}")
    which = pick_backend(backend, means.device)
    if n == 0:
        return means.new_zeros(camera.height, camera.width)
    if which == "gsplat":
        return _render_gsplat(means, covars, opacities, camera, eps2d)
    return _render_torch(means, covars, opacities, camera, eps2d)
