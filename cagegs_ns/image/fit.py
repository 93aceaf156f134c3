"""Fit the deformed cage to target silhouettes (image targets).

The source cage C is fixed; the deformed cage C' = C + δ is optimised with Adam on the vertex
offsets δ [V, 3]. Every step renders the alpha of the deformed source Gaussians (μ' = φ C',
Σ' = (J R S)(J R S)ᵀ with J = Σ_i C'_i ⊗ ∇φ_i, see :mod:`cagegs_ns.image.linear_deform`) from each
target camera and compares it with the target mask. Loss terms (each weight is a config field):

- ``silhouette``: mean squared difference of rendered alpha and target mask, both blurred by a
  Gaussian whose width shrinks from ``blur_start_px`` to 0 over the first ``blur_fraction`` of
  the steps (coarse to fine: a wider basin early, exact edges at the end).
- ``chamfer2d``: symmetric 2D Chamfer distance (squared, over the image diagonal²) between the
  projected centres of opaque Gaussians and the target's foreground pixels. It pulls the shape
  towards target regions that no Gaussian covers yet, where the alpha term has no gradient.
- ``laplacian``: cage smoothness, mean squared uniform Laplacian of δ over the cage's edges
  (over the cage half-diagonal²).
- ``mvc``: MVC positivity of the deformed Gaussians in the deformed cage, mean relu(-φ(μ'; C'))²
  on a random subset: zero while C' stays a valid cage around the deformed shape, positive
  where it folds over it (NeuralCage's regulariser, with the roles of the learned cage and the
  fixed points swapped).
- ``offset``: mean squared δ (over the cage half-diagonal²), a weak prior towards the source.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.cameras import PinholeCamera
from cagegs_ns.image.linear_deform import LinearCageDeformer
from cagegs_ns.image.mask import resize_mask
from cagegs_ns.image.render import pick_backend, render_alpha
from cagegs_ns.ops.mvc import mean_value_coordinates
from cagegs_ns.types import Cage, Splats


@dataclass
class SilhouetteFitConfig:
    """Settings of the silhouette fit (image targets)."""

    num_steps: int = 300
    """Adam steps."""
    lr: float = 0.01
    """Adam learning rate, in units of the source cage's bounding-box half-diagonal."""
    lr_final_fraction: float = 0.1
    """The learning rate decays exponentially to this fraction of ``lr`` at the last step."""
    silhouette_weight: float = 1.0
    """Weight of the (blurred) alpha-vs-mask squared error."""
    blur_start_px: float = 2.0
    """Blur (Gaussian sigma, pixels at the fit resolution) of both silhouettes at the first step."""
    blur_fraction: float = 0.5
    """Fraction of the steps over which the blur shrinks linearly to 0."""
    chamfer2d_weight: float = 0.5
    """Weight of the 2D Chamfer term between projected opaque centres and target pixels."""
    chamfer2d_samples: int = 2048
    """Centres and target pixels (each) drawn per view and step for the 2D Chamfer term."""
    chamfer2d_min_opacity: float = 0.5
    """Only Gaussians at least this opaque take part in the 2D Chamfer term."""
    laplacian_weight: float = 1.0
    """Weight of the cage smoothness term (uniform Laplacian of the offsets)."""
    mvc_weight: float = 0.1
    """Weight of the MVC positivity term (NeuralCage's value)."""
    mvc_samples: int = 512
    """Deformed Gaussians per step whose coordinates in the deformed cage are checked."""
    offset_weight: float = 0.0
    """Weight of the squared-offset prior."""
    max_resolution: int = 256
    """Target masks and cameras are scaled down so that the longer side is at most this."""
    min_opacity: float = 0.01
    """Gaussians below this opacity are left out of the renders (they hardly change the alpha)."""
    inside_only: bool = True
    """Render only Gaussians inside the source cage (floaters outside it would be extrapolated)."""
    background: tuple[float, float, float] | None = None
    """Background colour of target images without alpha (RGB in [0, 1]); None: the border median."""
    background_tolerance: float = 0.1
    """Per-channel colour difference from the background still counted as background."""
    use_alpha: bool = True
    """Use the alpha channel of RGBA target images as the mask."""
    iou_threshold: float = 0.5
    """Alpha and mask are binarised at this value for the IoU."""
    backend: Literal["auto", "gsplat", "torch"] = "auto"
    """Renderer: gsplat on CUDA (auto), or the pure-torch one (any device, small images)."""
    eps2d: float = 0.3
    """2D dilation of the projected Gaussians in pixels² (gsplat's default)."""
    log_every: int = 5
    """Record the loss terms and IoU every this many steps."""
    patience: int = 60
    """Stop when the mean IoU has not improved by ``min_iou_gain`` for this many steps (0: run all
    ``num_steps``); the cage of the step with the best IoU is returned either way."""
    min_iou_gain: float = 0.002
    """Smallest rise of the best mean IoU that resets the patience count."""
    coverage_warning: float = 0.5
    """Warn when the source's alpha covers more than this fraction of a target camera's frame and
    more of it than the target's mask does (floaters or background in front of the camera)."""

    def __post_init__(self) -> None:
        if self.num_steps < 0:
            raise ValueError(f"num_steps must be >= 0, got {self.num_steps}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0 < self.lr_final_fraction <= 1:
            raise ValueError(f"lr_final_fraction must be in (0, 1], got {self.lr_final_fraction}")
        if self.patience < 0:
            raise ValueError(f"patience must be >= 0, got {self.patience}")
        if not 0 < self.coverage_warning <= 1:
            raise ValueError(f"coverage_warning must be in (0, 1], got {self.coverage_warning}")
        if self.max_resolution < 8:
            raise ValueError(f"max_resolution must be at least 8, got {self.max_resolution}")
        for name in (
            "silhouette_weight",
            "chamfer2d_weight",
            "laplacian_weight",
            "mvc_weight",
            "offset_weight",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class SilhouetteTarget:
    """One target view.

    Attributes:
        mask: [H, W] target silhouette in [0, 1].
        camera: the camera it was seen from (same H × W), in the source model's frame.
        name: label for reports.
    """

    mask: Tensor
    camera: PinholeCamera
    name: str = "view"

    def __post_init__(self) -> None:
        if self.mask.dim() != 2:
            raise ValueError(f"target {self.name}: mask must have shape [H, W], got {tuple(self.mask.shape)}")
        if tuple(self.mask.shape) != (self.camera.height, self.camera.width):
            raise ValueError(
                f"target {self.name}: mask is {tuple(self.mask.shape)} (H, W) but its camera is "
                f"{self.camera.height}x{self.camera.width}; resize the camera with camera.resized(W, H)"
            )

    def downscaled(self, max_resolution: int) -> SilhouetteTarget:
        """The target with its longer side at most ``max_resolution`` (area-averaged mask)."""
        h, w = self.mask.shape
        scale = max_resolution / max(h, w)
        if scale >= 1:
            return self
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        return SilhouetteTarget(resize_mask(self.mask, nh, nw), self.camera.resized(nw, nh), self.name)


@dataclass
class SilhouetteFitReport:
    """What a silhouette fit did.

    Attributes:
        views: view names.
        resolution: per view (H, W) of the fit.
        iou_before: per view IoU of the source's silhouette (C' = C) with the target.
        iou_after: per view IoU of the returned cage (the step with the best mean IoU).
        loss_before: total loss at step 0.
        loss_after: total loss of the returned cage.
        curve: every ``log_every`` steps, the best and the last step: step, total loss, each term,
            mean IoU.
        num_gaussians: Gaussians rendered.
        num_outside: Gaussians of the source (of the object, when one is given) outside its cage.
        backend: the renderer used.
        seconds: wall time of the fit.
        max_offset: largest vertex offset |δ| over the cage half-diagonal.
        config: the settings.
        targets: per view [H, W] target masks (numpy, for the PNG; not in the JSON).
        before: per view [H, W] rendered alpha before.
        after: per view [H, W] rendered alpha after.
        cage_error_before: relative cage error to a known cage (set by callers that have one).
        cage_error_after: likewise after the fit.
        best_step: the step whose cage is returned (the best mean IoU; 0: the source cage).
        steps_run: optimisation steps taken (fewer than ``num_steps`` when the IoU stopped improving).
        stopped_early: whether the patience ran out before ``num_steps``.
        iou_history: mean IoU at every step 0..``steps_run``.
        iou_last: per view IoU of the last step's cage.
        source_coverage: per view fraction of the frame the source's alpha covers before the fit.
        target_coverage: per view fraction of the frame the target's mask covers.
        num_not_object: Gaussians of the source left out of the renders as not the object.
        warnings: what the user should know (a frame full of floaters, an IoU that did not rise).
    """

    views: list[str]
    resolution: list[tuple[int, int]]
    iou_before: list[float]
    iou_after: list[float]
    loss_before: float
    loss_after: float
    curve: list[dict[str, float]]
    num_gaussians: int
    num_outside: int
    backend: str
    seconds: float
    max_offset: float
    config: dict[str, Any]
    targets: list[np.ndarray] = field(default_factory=list, repr=False)
    before: list[np.ndarray] = field(default_factory=list, repr=False)
    after: list[np.ndarray] = field(default_factory=list, repr=False)
    cage_error_before: float | None = None
    cage_error_after: float | None = None
    best_step: int = 0
    steps_run: int = 0
    stopped_early: bool = False
    iou_history: list[float] = field(default_factory=list)
    iou_last: list[float] = field(default_factory=list)
    source_coverage: list[float] = field(default_factory=list)
    target_coverage: list[float] = field(default_factory=list)
    num_not_object: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def mean_iou_before(self) -> float:
        return float(np.mean(self.iou_before)) if self.iou_before else float("nan")

    @property
    def mean_iou_after(self) -> float:
        return float(np.mean(self.iou_after)) if self.iou_after else float("nan")

    def to_json(self) -> dict[str, Any]:
        """The report without the images, as JSON-ready data."""
        out = {k: v for k, v in asdict(self).items() if k not in ("targets", "before", "after")}
        out["resolution"] = [list(r) for r in self.resolution]
        out["mean_iou_before"] = self.mean_iou_before
        out["mean_iou_after"] = self.mean_iou_after
        out["mean_iou_last"] = float(np.mean(self.iou_last)) if self.iou_last else float("nan")
        return out


def cage_scale(cage: Cage) -> float:
    """Half of the bounding-box diagonal of a cage (the unit of offsets and cage errors)."""
    v = cage.verts.detach().to(torch.float64)
    return float((v.amax(0) - v.amin(0)).norm() / 2)


def relative_cage_error(cage: Cage, reference: Cage, scale_of: Cage | None = None) -> float:
    """RMS vertex distance of two cages with the same vertex order, over the half-diagonal of
    ``scale_of`` (default: ``reference``)."""
    if cage.verts.shape != reference.verts.shape:
        raise ValueError(f"cages have {tuple(cage.verts.shape)} and {tuple(reference.verts.shape)} vertices")
    d = (cage.verts.detach().double().cpu() - reference.verts.detach().double().cpu()).norm(dim=1)
    return float(d.square().mean().sqrt()) / cage_scale(scale_of or reference)


def uniform_laplacian(faces: Tensor, num_verts: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """[V, V] uniform Laplacian ``L = I - D⁻¹A`` of a triangle mesh's edge graph."""
    f = faces.long().cpu()
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = torch.zeros(num_verts, num_verts, dtype=dtype)
    adj[edges[:, 0], edges[:, 1]] = 1.0
    adj[edges[:, 1], edges[:, 0]] = 1.0
    deg = adj.sum(1, keepdim=True).clamp(min=1.0)
    return torch.eye(num_verts, dtype=dtype) - adj / deg


def _gaussian_blur(img: Tensor, sigma: float) -> Tensor:
    """Separable Gaussian blur of [H, W] (zero padding), differentiable."""
    if sigma <= 0.05:
        return img
    radius = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=img.dtype, device=img.device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    out = img[None, None]
    out = torch.nn.functional.conv2d(out, k.view(1, 1, 1, -1), padding=(0, radius))
    out = torch.nn.functional.conv2d(out, k.view(1, 1, -1, 1), padding=(radius, 0))
    return out[0, 0]


def iou(alpha: Tensor, mask: Tensor, threshold: float = 0.5) -> float:
    """Intersection over union of two [H, W] silhouettes binarised at ``threshold``."""
    a, m = alpha.detach() > threshold, mask.detach() > threshold
    union = int((a | m).sum())
    return float(int((a & m).sum()) / union) if union else 1.0


def _foreground_pixels(mask: Tensor, threshold: float) -> Tensor:
    ij = torch.nonzero(mask > threshold)
    return torch.stack([ij[:, 1], ij[:, 0]], -1).to(mask.dtype) + 0.5  # [Q, 2] (x, y) pixel centres


def _pick(num: int, size: int, gen: torch.Generator, device: torch.device) -> Tensor:
    if num <= size:
        return torch.arange(num, device=device)
    return torch.randperm(num, generator=gen)[:size].to(device)


def _chamfer2d(uv: Tensor, pixels: Tensor, diag: float) -> Tensor:
    if uv.shape[0] == 0 or pixels.shape[0] == 0:
        return uv.new_zeros(())
    d2 = torch.cdist(uv, pixels).square()
    return (d2.min(1).values.mean() + d2.min(0).values.mean()) / diag**2


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]silhouette fit[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[terms]}"),
        disable=not enabled,
        transient=False,
    )


def render_silhouettes(
    deformer: LinearCageDeformer,
    cage_verts: Tensor,
    cameras: Sequence[PinholeCamera],
    backend: Literal["auto", "gsplat", "torch"] = "auto",
    eps2d: float = 0.3,
) -> list[Tensor]:
    """Alpha of the Gaussians of ``deformer`` deformed by ``cage_verts`` [V, 3], one [H, W] per camera."""
    means, covs = deformer.deform(cage_verts)
    return [render_alpha(means, covs, deformer.opacities, cam, backend, eps2d) for cam in cameras]


Renderer = Callable[[Tensor, Tensor, Tensor, PinholeCamera], Tensor]
"""``(means [N, 3], covariances [N, 3, 3], opacities [N], camera) -> alpha [H, W]``, differentiable."""


def object_mask_of(objects: Tensor | None, num: int) -> Tensor | None:
    """[N] bool mask of the object's Gaussians from a bool mask or an index set over N (None: all).

    Raises:
        ValueError: a mask of the wrong length or an index out of range.
    """
    if objects is None:
        return None
    obj = torch.as_tensor(objects).detach().cpu()
    if obj.dtype == torch.bool:
        if obj.shape != (num,):
            raise ValueError(f"the object mask has shape {tuple(obj.shape)}, the source has {num} Gaussians")
        return obj
    idx = obj.reshape(-1).long()
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= num):
        raise ValueError(f"object indices must be in [0, {num}), got {int(idx.min())}..{int(idx.max())}")
    mask = torch.zeros(num, dtype=torch.bool)
    mask[idx] = True
    return mask


def _coverage(img: Tensor, threshold: float) -> float:
    return float((img.detach() > threshold).double().mean())


def fit_cage_to_silhouettes(
    splats: Splats | LinearCageDeformer,
    cage_src: Cage,
    targets: Sequence[SilhouetteTarget],
    config: SilhouetteFitConfig | None = None,
    device: torch.device | str | None = None,
    progress: bool = False,
    seed: int = 0,
    objects: Tensor | None = None,
    renderer: Renderer | None = None,
) -> tuple[Cage, SilhouetteFitReport]:
    """Optimise the deformed cage so that the deformed source's silhouettes match the targets.

    Every step's mean IoU is recorded; the cage of the step with the best one is returned, and the
    fit stops once it has not improved for ``config.patience`` steps.

    Args:
        splats: the N source Gaussians (φ, ∇φ are computed in float64 and kept in float32), or a
            prepared :class:`LinearCageDeformer` for them in ``cage_src`` (any dtype; reuses φ, ∇φ).
        cage_src: the source cage C (it should enclose the Gaussians).
        targets: one or more target views (mask + camera in the source model's frame).
        config: settings (defaults: ``SilhouetteFitConfig()``).
        device: where to run (default: the splats' device).
        progress: show a rich progress bar.
        seed: seed of the per-step subsets.
        objects: the object's Gaussians, an [N] bool mask or an index set over ``splats``: only they
            are rendered (floaters and background neither cover the frame nor pull the cage);
            None: every Gaussian.
        renderer: draws the alpha instead of :func:`render_alpha` with ``config.backend`` (tests).

    Returns:
        cage_dst: the deformed cage C' of the best step (float64, on the CPU, faces of ``cage_src``).
        report: IoU before/after per view, IoU history, loss curve, and the silhouettes for the PNG.

    Raises:
        ValueError: no targets, or no Gaussian left to render.
    """
    cfg = config or SilhouetteFitConfig()
    if not targets:
        raise ValueError("fit_cage_to_silhouettes needs at least one target view")
    t0 = time.perf_counter()
    num = splats.num
    obj = object_mask_of(objects, num)
    num_not_object = 0 if obj is None else int((~obj).sum())
    if isinstance(splats, LinearCageDeformer):
        dev = torch.device(device) if device is not None else splats.phi.device
        full = splats.to(dev)
        if obj is not None:
            full = full.index(obj.to(dev))
    else:
        dev = torch.device(device) if device is not None else splats.means.device
        if obj is not None:  # the cage coordinates of the object's Gaussians only
            splats = splats.index(torch.nonzero(obj).squeeze(1).to(splats.means.device))
        full = LinearCageDeformer.from_splats(splats, cage_src, dtype=torch.float32, device=dev)
    backend = pick_backend(cfg.backend, dev) if renderer is None else "custom"
    num_outside = int((~full.inside).sum())
    keep = full.opacities >= cfg.min_opacity
    if cfg.inside_only:
        keep &= full.inside
    deformer = full.index(keep)
    if deformer.num == 0:
        raise ValueError(
            f"no Gaussian to render: {full.num} in the source, {num_outside} outside the cage, "
            f"{num_not_object} not the object, none left with opacity >= {cfg.min_opacity}"
        )
    if renderer is None:

        def renderer(means: Tensor, covs: Tensor, opacities: Tensor, cam: PinholeCamera) -> Tensor:
            return render_alpha(means, covs, opacities, cam, backend, cfg.eps2d)

    dtype = deformer.phi.dtype
    views = [t.downscaled(cfg.max_resolution) for t in targets]
    masks = [v.mask.to(dev, dtype) for v in views]
    cams = [v.camera for v in views]
    diags = [math.hypot(c.width, c.height) for c in cams]
    fg_pixels = [_foreground_pixels(m, 0.5) for m in masks]

    verts0 = cage_src.verts.detach().to(dev, torch.float64)
    scale = cage_scale(cage_src)
    lap = uniform_laplacian(cage_src.faces, cage_src.num_verts).to(dev)
    faces = cage_src.faces.to(dev)
    offsets = torch.zeros_like(verts0, requires_grad=True)
    opt = torch.optim.Adam([offsets], lr=cfg.lr * scale)
    gamma = cfg.lr_final_fraction ** (1.0 / max(1, cfg.num_steps))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
    gen = torch.Generator().manual_seed(seed)
    opaque = torch.nonzero(deformer.opacities >= cfg.chamfer2d_min_opacity)[:, 0]
    if opaque.numel() == 0:
        opaque = torch.arange(deformer.num, device=dev)

    def losses(step: int) -> tuple[Tensor, dict[str, Tensor], list[Tensor]]:
        verts = verts0 + offsets
        means, covs = deformer.deform(verts)
        alphas = [renderer(means, covs, deformer.opacities, c) for c in cams]
        terms: dict[str, Tensor] = {}
        progress_frac = step / max(1, cfg.num_steps)
        sigma = cfg.blur_start_px * max(0.0, 1.0 - progress_frac / max(cfg.blur_fraction, 1e-9))
        if cfg.silhouette_weight > 0:
            sil = [
                (_gaussian_blur(a, sigma) - _gaussian_blur(m, sigma)).square().mean()
                for a, m in zip(alphas, masks, strict=True)
            ]
            terms["silhouette"] = torch.stack(sil).mean()
        if cfg.chamfer2d_weight > 0:
            cham = []
            idx = opaque[_pick(opaque.numel(), cfg.chamfer2d_samples, gen, dev)]
            for cam, pix, diag in zip(cams, fg_pixels, diags, strict=True):
                uv, depth = cam.project(means[idx])
                uv = uv[depth > 0]
                pix_s = pix[_pick(pix.shape[0], cfg.chamfer2d_samples, gen, dev)]
                cham.append(_chamfer2d(uv, pix_s, diag))
            terms["chamfer2d"] = torch.stack(cham).mean().to(dtype)
        if cfg.laplacian_weight > 0:
            terms["laplacian"] = (lap @ offsets).square().sum(1).mean() / scale**2
        if cfg.mvc_weight > 0:
            idx = _pick(deformer.num, cfg.mvc_samples, gen, dev)
            phi_d, _ = mean_value_coordinates(means[idx].to(torch.float64), verts, faces)
            terms["mvc"] = torch.relu(-phi_d).square().mean()
        if cfg.offset_weight > 0:
            terms["offset"] = offsets.square().sum(1).mean() / scale**2
        weights = {
            "silhouette": cfg.silhouette_weight,
            "chamfer2d": cfg.chamfer2d_weight,
            "laplacian": cfg.laplacian_weight,
            "mvc": cfg.mvc_weight,
            "offset": cfg.offset_weight,
        }
        total = sum(weights[k] * v.to(torch.float64) for k, v in terms.items())
        return total, terms, alphas

    curve: list[dict[str, float]] = []
    history: list[float] = []

    def record(step: int, total: Tensor, terms: dict[str, Tensor], mean_iou: float) -> None:
        if curve and curve[-1]["step"] == step:
            return
        row = {"step": float(step), "loss": float(total.detach()), "iou": mean_iou}
        row.update({k: float(v.detach()) for k, v in terms.items()})
        curve.append(row)

    best: dict[str, Any] = {}
    reference_iou, reference_step = -math.inf, 0
    step, stopped_early = 0, False
    with _progress(progress) as bar:
        task = bar.add_task("fit", total=cfg.num_steps, terms="")
        while True:
            last = step >= cfg.num_steps
            opt.zero_grad(set_to_none=True)
            with torch.set_grad_enabled(not last):
                total, terms, alphas = losses(step)
            ious = [iou(a, m, cfg.iou_threshold) for a, m in zip(alphas, masks, strict=True)]
            mean_iou = float(np.mean(ious))
            history.append(mean_iou)
            if step == 0:
                before = {"alphas": [a.detach().clone() for a in alphas], "ious": ious}
                before["loss"] = float(total.detach())
            if not best or mean_iou > best["iou"]:
                best = {
                    "iou": mean_iou,
                    "ious": ious,
                    "step": step,
                    "offsets": offsets.detach().clone(),
                    "alphas": [a.detach().clone() for a in alphas],
                    "loss": float(total.detach()),
                    "total": total.detach(),
                    "terms": {k: v.detach() for k, v in terms.items()},
                }
            if mean_iou > reference_iou + cfg.min_iou_gain:
                reference_iou, reference_step = mean_iou, step
            stop = last or (cfg.patience > 0 and step - reference_step >= cfg.patience)
            if step % max(1, cfg.log_every) == 0 or stop:
                record(step, total, terms, mean_iou)
                bar.update(task, terms=f"loss {float(total.detach()):.4g} IoU {mean_iou:.3f}")
            if stop:
                stopped_early = not last
                break
            total.backward()
            opt.step()
            sched.step()
            bar.advance(task)
            step += 1
    if not any(row["step"] == best["step"] for row in curve):
        record(best["step"], best["total"], best["terms"], best["iou"])
        curve.sort(key=lambda row: row["step"])
    last_ious = ious
    cage_dst = Cage((verts0 + best["offsets"]).detach().cpu(), cage_src.faces.cpu())
    source_cov = [_coverage(a, cfg.iou_threshold) for a in before["alphas"]]
    target_cov = [_coverage(m, 0.5) for m in masks]
    warnings: list[str] = []
    for name, s_cov, t_cov in zip([v.name for v in views], source_cov, target_cov, strict=True):
        if s_cov > cfg.coverage_warning and s_cov > t_cov:
            warnings.append(
                f"the source's alpha covers {s_cov:.0%} of the frame of {name} (the target {t_cov:.0%}): "
                "floaters or background in front of the camera hide the object's silhouette; select the "
                "object (--obb-* or --crop-box)"
            )
    if cfg.num_steps > 0 and best["step"] == 0:
        warnings.append(
            f"the silhouette fit did not raise the mean IoU above the source cage's {best['iou']:.3f}: "
            "the source cage is kept"
        )
    report = SilhouetteFitReport(
        views=[v.name for v in views],
        resolution=[(c.height, c.width) for c in cams],
        iou_before=before["ious"],
        iou_after=best["ious"],
        loss_before=before["loss"],
        loss_after=best["loss"],
        curve=curve,
        num_gaussians=deformer.num,
        num_outside=num_outside,
        backend=backend,
        seconds=time.perf_counter() - t0,
        max_offset=float(best["offsets"].norm(dim=1).max()) / scale,
        config=asdict(cfg),
        targets=[m.detach().float().cpu().numpy() for m in masks],
        before=[a.float().cpu().numpy() for a in before["alphas"]],
        after=[a.float().cpu().numpy() for a in best["alphas"]],
        best_step=best["step"],
        steps_run=step,
        stopped_early=stopped_early,
        iou_history=history,
        iou_last=last_ious,
        source_coverage=source_cov,
        target_coverage=target_cov,
        num_not_object=num_not_object,
        warnings=warnings,
    )
    return cage_dst, report
