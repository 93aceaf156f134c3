"""Silhouette masks of target images: the alpha channel, else a background-colour threshold."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
"""File suffixes read as image targets."""


@dataclass
class TargetMask:
    """A target silhouette.

    Attributes:
        mask: [H, W] float32 in [0, 1] (soft where it came from an alpha channel).
        method: ``"alpha"`` or ``"background"``.
        background: the RGB background colour used (``"background"`` only), in [0, 1].
    """

    mask: Tensor
    method: str
    background: tuple[float, float, float] | None = None


def _as_float_image(image: np.ndarray | Tensor) -> np.ndarray:
    arr = image.detach().cpu().numpy() if isinstance(image, Tensor) else np.asarray(image)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"image must have shape [H, W] or [H, W, C] with C in 1..4, got {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float64) / 255.0
    if arr.dtype == np.uint16:
        return arr.astype(np.float64) / 65535.0
    arr = arr.astype(np.float64)
    if arr.size and (arr.min() < -1e-6 or arr.max() > 1 + 1e-6):
        raise ValueError(f"float images must be in [0, 1], got values in [{arr.min():.3g}, {arr.max():.3g}]")
    return np.clip(arr, 0.0, 1.0)


def border_colour(rgb: np.ndarray) -> tuple[float, float, float]:
    """Median colour of the one-pixel image border (the background guess). ``rgb``: [H, W, 3]."""
    border = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]], 0)
    med = np.median(border, axis=0)
    return (float(med[0]), float(med[1]), float(med[2]))


def extract_mask(
    image: np.ndarray | Tensor,
    background: tuple[float, float, float] | None = None,
    tolerance: float = 0.1,
    use_alpha: bool = True,
) -> TargetMask:
    """The silhouette of an image.

    With an alpha channel that is not fully opaque (and ``use_alpha``), the mask is the alpha.
    Otherwise a pixel is foreground when any channel differs from the background colour by more
    than ``tolerance``.

    Args:
        image: [H, W] or [H, W, C] (C = 1 grey, 2 grey+alpha, 3 RGB, 4 RGBA); uint8, uint16 or
            float in [0, 1].
        background: RGB background in [0, 1]; None: the median colour of the image border.
        tolerance: largest per-channel difference from the background still counted as
            background, in [0, 1).
        use_alpha: use the alpha channel when there is a non-opaque one.

    Returns:
        The mask (float32 [H, W]) and how it was made.

    Raises:
        ValueError: bad shape/range/tolerance, or the mask is empty or covers the whole image.
    """
    if not 0.0 <= tolerance < 1.0:
        raise ValueError(f"background tolerance must be in [0, 1), got {tolerance}")
    arr = _as_float_image(image)
    channels = arr.shape[2]
    has_alpha = channels in (2, 4)
    if has_alpha and use_alpha and float(arr[:, :, -1].min()) < 1.0 - 1e-6:
        mask = arr[:, :, -1]
        method, bg = "alpha", None
    else:
        colour = arr[:, :, : 3 if channels >= 3 else 1]
        if colour.shape[2] == 1:
            colour = np.repeat(colour, 3, axis=2)
        if background is not None:
            if len(background) != 3 or not all(0.0 <= float(c) <= 1.0 for c in background):
                raise ValueError(f"background must be 3 numbers in [0, 1], got {background}")
            bg = (float(background[0]), float(background[1]), float(background[2]))
        else:
            bg = border_colour(colour)
        diff = np.abs(colour - np.asarray(bg)[None, None, :]).max(axis=2)
        mask = (diff > tolerance).astype(np.float64)
        method = "background"
    fg = float((mask > 0.5).mean())
    how = "alpha channel" if method == "alpha" else f"background {bg} ± {tolerance}"
    if fg == 0.0:
        raise ValueError(f"the target image has no foreground ({how}); check the background colour/tolerance")
    if fg == 1.0:
        raise ValueError(
            f"the whole target image is foreground ({how}); give an RGBA image or the background colour"
        )
    return TargetMask(torch.from_numpy(mask.astype(np.float32)), method, bg)


def load_mask(
    path: str | os.PathLike,
    background: tuple[float, float, float] | None = None,
    tolerance: float = 0.1,
    use_alpha: bool = True,
) -> TargetMask:
    """:func:`extract_mask` of an image file (anything Pillow reads).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an image, or see :func:`extract_mask`.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"target image not found: {path}")
    try:
        with Image.open(path) as img:
            if img.mode in ("P", "PA"):
                img = img.convert("RGBA")
            elif img.mode not in ("L", "LA", "RGB", "RGBA", "I;16"):
                img = img.convert("RGBA" if "A" in img.mode else "RGB")
            arr = np.asarray(img)
    except (UnidentifiedImageError, OSError) as e:
        raise ValueError(f"{path}: not a readable image ({e})") from None
    if arr.dtype not in (np.uint8, np.uint16):
        arr = arr.astype(np.float64) / max(float(arr.max()), 1.0)
    try:
        return extract_mask(arr, background, tolerance, use_alpha)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def resize_mask(mask: Tensor, height: int, width: int) -> Tensor:
    """Area-resample a [H, W] mask to [height, width] (soft values where it is shrunk)."""
    if mask.shape == (height, width):
        return mask
    out = torch.nn.functional.interpolate(
        mask[None, None].float(), size=(height, width), mode="area" if height <= mask.shape[0] else "bilinear"
    )
    return out[0, 0].clamp(0.0, 1.0)
