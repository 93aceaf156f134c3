"""The paper's DINO metric: directional similarity cos(f_tgt − f_src, f_dfm − f_src) of DINOv2 features.

f_src, f_tgt and f_dfm are CLS features of renders of the source, of the target and of the deformed
result (same cameras for source and deformed). A value near 1 means the deformation moved the
appearance in the direction of the target.

DINOv2 is loaded offline only: the hub code from a local folder (``torch.hub.load(...,
source='local')``, by default ``$TORCH_HOME/hub/facebookresearch_dinov2_main``, which a first
``torch.hub.load('facebookresearch/dinov2', ...)`` online leaves there) and the weights from a
checkpoint file (by default ``$TORCH_HOME/hub/checkpoints/<name>_pretrain.pth``). When either is
absent, :class:`DinoUnavailable` says which and how to get it.

Conventions: images are channels-last floats in [0, 1], [H, W, 3] or [B, H, W, 3]; B images, D
feature channels.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from cagegs_ns.errors import CageGSError

DINO_MODELS = {
    "dinov2_vits14": 384,
    "dinov2_vitb14": 768,
    "dinov2_vitl14": 1024,
    "dinov2_vitg14": 1536,
}
"""DINOv2 hub entry points and their feature sizes D."""
HUB_REPO_FOLDER = "facebookresearch_dinov2_main"
WEIGHTS_URL = "https://dl.fbaipublicfiles.com/dinov2/{arch}/{arch}_pretrain.pth"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class DinoUnavailable(CageGSError):
    """DINOv2's code or weights are not on this machine."""


def _torch_home() -> Path:
    return Path(os.environ.get("TORCH_HOME") or Path.home() / ".cache" / "torch")


def default_hub_dir() -> Path:
    """Where ``torch.hub`` keeps the DINOv2 code: ``$TORCH_HOME/hub/facebookresearch_dinov2_main``."""
    return _torch_home() / "hub" / HUB_REPO_FOLDER


def default_weights(name: str) -> Path:
    """Where ``torch.hub`` keeps a DINOv2 checkpoint: ``$TORCH_HOME/hub/checkpoints/<name>_pretrain.pth``."""
    return _torch_home() / "hub" / "checkpoints" / f"{name}_pretrain.pth"


def _missing_message(name: str, hub_dir: Path, weights: Path, what: str) -> str:
    return (
        f"the DINO metric needs DINOv2 ({name}) offline, but {what}. Get it once on a machine with "
        f"internet: `python -c \"import torch; torch.hub.load('facebookresearch/dinov2', '{name}')\"` "
        f"fills $TORCH_HOME/hub (code in {HUB_REPO_FOLDER}/, weights in checkpoints/); or "
        f"`git clone https://github.com/facebookresearch/dinov2 {hub_dir}` and download "
        f"{WEIGHTS_URL.format(arch=name)} to {weights}; or pass --dino-hub-dir / --dino-weights"
    )


def load_dino(
    name: str = "dinov2_vits14",
    weights: str | os.PathLike | None = None,
    hub_dir: str | os.PathLike | None = None,
    device: torch.device | str = "cpu",
) -> DinoFeatureExtractor:
    """Load DINOv2 from a local torch.hub folder and a checkpoint, never from the internet.

    Args:
        name: hub entry point, one of :data:`DINO_MODELS`.
        weights: checkpoint (a state dict saved with ``torch.save``); default
            :func:`default_weights`.
        hub_dir: folder holding DINOv2's ``hubconf.py``; default :func:`default_hub_dir`.
        device: where the model runs.

    Returns:
        A :class:`DinoFeatureExtractor` around the model (eval mode).

    Raises:
        ValueError: for an unknown model name.
        DinoUnavailable: when the code or the weights are absent (the message says how to get them),
            or the checkpoint does not fit the model.
    """
    if name not in DINO_MODELS:
        raise ValueError(f"unknown DINOv2 model {name!r}; choose one of {sorted(DINO_MODELS)}")
    hub = Path(hub_dir) if hub_dir is not None else default_hub_dir()
    wpath = Path(weights) if weights is not None else default_weights(name)
    if not (hub / "hubconf.py").is_file():
        raise DinoUnavailable(_missing_message(name, hub, wpath, f"its hub code {hub}/hubconf.py is absent"))
    if not wpath.is_file():
        raise DinoUnavailable(_missing_message(name, hub, wpath, f"its weights {wpath} are absent"))
    try:
        model = torch.hub.load(str(hub), name, source="local", pretrained=False, trust_repo=True)
    except TypeError:  # hub entry points that take no `pretrained` flag
        model = torch.hub.load(str(hub), name, source="local", trust_repo=True)
    state = torch.load(wpath, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise DinoUnavailable(f"{wpath} does not hold {name} weights: {first}") from e
    patch = int(getattr(model, "patch_size", 14))
    return DinoFeatureExtractor(model.to(device).eval(), patch_size=patch, device=device)


# --------------------------------------------------------------------------------------------------
# feature extraction
# --------------------------------------------------------------------------------------------------


def _as_batch(images: Tensor | list[Tensor]) -> list[Tensor]:
    if isinstance(images, Tensor):
        if images.dim() == 3:
            return [images]
        if images.dim() == 4:
            return list(images)
        raise ValueError(f"images must be [H, W, 3] or [B, H, W, 3], got {tuple(images.shape)}")
    return list(images)


class DinoFeatureExtractor:
    """CLS features of a ViT (DINOv2, or any model of its interface) on ImageNet-normalised images.

    Args:
        model: maps a [B, 3, h, w] normalised batch (h, w multiples of the patch size) to [B, D]
            CLS features, as DINOv2's hub models do.
        patch_size: the model's patch size.
        size: shorter image side before rounding to a multiple of the patch size (224 for DINOv2).
        device: where the model runs.
    """

    def __init__(
        self, model: nn.Module, patch_size: int = 14, size: int = 224, device: torch.device | str = "cpu"
    ):
        if patch_size < 1 or size < patch_size:
            raise ValueError(f"need 1 <= patch_size <= size, got patch_size={patch_size}, size={size}")
        self.model = model
        self.patch_size = int(patch_size)
        self.size = int(size)
        self.device = torch.device(device)

    def preprocess(self, image: Tensor) -> Tensor:
        """One [H, W, 3] (or [H, W, 4], composited on white) image in [0, 1] -> [1, 3, h, w] normalised.

        The shorter side is resized to ``size``, then each side to the nearest multiple of the patch.
        """
        if image.dim() != 3 or image.shape[-1] not in (3, 4):
            raise ValueError(f"an image must be [H, W, 3] or [H, W, 4], got {tuple(image.shape)}")
        img = image.float()
        if img.shape[-1] == 4:
            img = img[..., :3] * img[..., 3:] + (1.0 - img[..., 3:])
        h, w = img.shape[:2]
        s = self.size / min(h, w)
        p = self.patch_size
        nh, nw = max(p, round(h * s / p) * p), max(p, round(w * s / p) * p)
        x = img.permute(2, 0, 1)[None].to(self.device)
        x = torch.nn.functional.interpolate(
            x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True
        )
        mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
        return (x.clamp(0, 1) - mean) / std

    @torch.no_grad()
    def __call__(self, images: Tensor | list[Tensor]) -> Tensor:
        """CLS features [B, D] (float32, on the CPU) of B images (sizes may differ)."""
        feats = [self.model(self.preprocess(img)).reshape(1, -1).float().cpu() for img in _as_batch(images)]
        if not feats:
            raise ValueError("no images given")
        return torch.cat(feats)


def directional_similarity(f_src: Tensor, f_tgt: Tensor, f_dfm: Tensor, eps: float = 1e-8) -> Tensor:
    """The paper's DINO directional similarity cos(f_tgt − f_src, f_dfm − f_src).

    Args:
        f_src: [B, D] or [D] features of the source renders.
        f_tgt: [B, D] or [D] features of the target (a single [D] / [1, D] broadcasts).
        f_dfm: [B, D] or [D] features of the deformed renders.
        eps: norms below this count as zero (the cosine is then 0).

    Returns:
        [B] (or [] for [D] inputs) cosines in [-1, 1].
    """
    for nm, f in (("f_src", f_src), ("f_tgt", f_tgt), ("f_dfm", f_dfm)):
        if f.dim() not in (1, 2):
            raise ValueError(f"{nm} must be [D] or [B, D], got {tuple(f.shape)}")
    if not (f_src.shape[-1] == f_tgt.shape[-1] == f_dfm.shape[-1]):
        raise ValueError(
            f"feature sizes differ: f_src {f_src.shape[-1]}, f_tgt {f_tgt.shape[-1]}, f_dfm {f_dfm.shape[-1]}"
        )
    single = f_src.dim() == f_tgt.dim() == f_dfm.dim() == 1
    a = f_tgt.double().reshape(-1, f_tgt.shape[-1]) - f_src.double().reshape(-1, f_src.shape[-1])
    b = f_dfm.double().reshape(-1, f_dfm.shape[-1]) - f_src.double().reshape(-1, f_src.shape[-1])
    try:
        a, b = torch.broadcast_tensors(a, b)
    except RuntimeError as e:
        raise ValueError(f"feature batches do not broadcast: {tuple(a.shape)} vs {tuple(b.shape)}") from e
    na, nb = a.norm(dim=-1), b.norm(dim=-1)
    ok = (na > eps) & (nb > eps)
    cos = (a * b).sum(-1) / torch.where(ok, na * nb, torch.ones_like(na))
    cos = torch.where(ok, cos.clamp(-1.0, 1.0), torch.zeros_like(cos))
    return cos[0] if single else cos


@dataclass
class DinoResult:
    """Directional similarity per view and its mean."""

    per_view: list[float]
    mean: float

    def as_dict(self) -> dict[str, float | list[float]]:
        return {"mean": self.mean, "per_view": self.per_view}


def dino_directional_similarity(
    extractor: DinoFeatureExtractor,
    source_images: Tensor | list[Tensor],
    target_images: Tensor | list[Tensor],
    deformed_images: Tensor | list[Tensor],
) -> DinoResult:
    """The DINO metric on images: per view (source i, target i or the one target, deformed i).

    Args:
        extractor: a feature extractor (:func:`load_dino`, or one around another ViT).
        source_images: B renders of the source.
        target_images: B renders of the target, or a single one for all views.
        deformed_images: B renders of the deformed result from the source's cameras.

    Returns:
        The per-view cosines and their mean.
    """
    src, tgt, dfm = _as_batch(source_images), _as_batch(target_images), _as_batch(deformed_images)
    if len(src) != len(dfm):
        raise ValueError(f"{len(src)} source images but {len(dfm)} deformed images: they must pair up")
    if len(tgt) not in (1, len(src)):
        raise ValueError(f"{len(tgt)} target images: give one, or one per source image ({len(src)})")
    cos = directional_similarity(extractor(src), extractor(tgt), extractor(dfm))
    per_view = [float(c) for c in cos.reshape(-1)]
    return DinoResult(per_view=per_view, mean=float(sum(per_view) / len(per_view)))


# --------------------------------------------------------------------------------------------------
# a tiny ViT with DINOv2's interface (tests, smoke runs)
# --------------------------------------------------------------------------------------------------
