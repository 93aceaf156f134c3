"""Render a nerfstudio run from given cameras (the nerfstudio edge of ``cagegs_ns.eval``; CUDA only).

Cameras are :class:`cagegs_ns.eval.cameras.CameraSet` in the world frame of the run's dataset
(``transforms.json``); the run's ``dataparser_transforms.json`` takes them into the frame its
Gaussians live in, as nerfstudio does for its own cameras.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError
from cagegs_ns.eval.cameras import CameraSet, read_dataparser_transform


def require_cuda(what: str = "rendering") -> torch.device:
    """The CUDA device, or a CageGSError saying that ``what`` needs one (gsplat has no CPU rasteriser)."""
    if not torch.cuda.is_available():
        raise CageGSError(f"{what} needs a CUDA GPU (gsplat rasterises on CUDA only); none is available")
    return torch.device("cuda")


def dataparser_transform(config_path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """(transform [3, 4], scale) of the run's ``dataparser_transforms.json`` (identity if absent)."""
    found = read_dataparser_transform(config_path)
    return (np.eye(4)[:3], 1.0) if found is None else (found[0][:3], found[1])


def to_run_frame(cameras: CameraSet, config_path: str | os.PathLike) -> CameraSet:
    """Cameras of the dataset's world frame, moved into the run's (dataparser) frame."""
    t, s = dataparser_transform(config_path)
    return cameras.transformed(t, s)


def points_to_run_frame(points: np.ndarray, config_path: str | os.PathLike) -> np.ndarray:
    """[P, 3] dataset-frame points -> the run's frame: ``scale · (R p + t)``."""
    t, s = dataparser_transform(config_path)
    return (np.asarray(points, dtype=np.float64) @ t[:, :3].T + t[:, 3]) * s


def load_pipeline(config_path: str | os.PathLike, background: str = "white") -> Any:
    """A run's pipeline via nerfstudio's ``eval_setup`` (inference mode), on CUDA, in eval mode;
    stock splatfacto runs too (their numpy scalars need ``weights_only=False``).

    Args:
        config_path: the run's config.yml.
        background: ``white`` or ``black``, set on the model for rendering.
    """
    if background not in ("white", "black"):
        raise ValueError(f"background must be 'white' or 'black', got {background!r}")
    require_cuda()
    from cagegs_ns.ns.config_io import eval_setup_any_run

    _, pipeline, _, _ = eval_setup_any_run(config_path, test_mode="inference")
    pipeline.model.eval()
    if hasattr(pipeline.model.config, "background_color"):
        pipeline.model.config.background_color = background
    return pipeline


def nerfstudio_cameras(cameras: CameraSet) -> Any:
    """A nerfstudio ``Cameras`` batch (perspective) of a CameraSet (c2w as given, OpenGL convention)."""
    from nerfstudio.cameras.cameras import Cameras, CameraType

    c = len(cameras)
    c2w = torch.from_numpy(cameras.c2w[:, :3, :4]).float()

    def col(v: float) -> Tensor:
        return torch.full((c, 1), float(v))

    return Cameras(
        camera_to_worlds=c2w,
        fx=col(cameras.fx),
        fy=col(cameras.fy),
        cx=col(cameras.cx),
        cy=col(cameras.cy),
        width=torch.full((c, 1), int(cameras.width), dtype=torch.long),
        height=torch.full((c, 1), int(cameras.height), dtype=torch.long),
        camera_type=CameraType.PERSPECTIVE,
    )


@torch.no_grad()
def render_pipeline(pipeline: Any, cameras: CameraSet) -> tuple[Tensor, Tensor]:
    """Render C cameras (already in the run's frame) with the pipeline's model.

    Returns:
        rgb: [C, H, W, 3] float32 in [0, 1] on the CPU (composited on the model's background).
        accumulation: [C, H, W] float32 opacity.
    """
    model = pipeline.model
    ns_cams = nerfstudio_cameras(cameras)
    rgbs, accs = [], []
    for i in range(len(cameras)):
        out = model.get_outputs_for_camera(ns_cams[i : i + 1].to(model.device))
        rgbs.append(out["rgb"].clamp(0, 1).float().cpu())
        acc = out.get("accumulation")
        accs.append(acc[..., 0].float().cpu() if acc is not None else torch.ones(out["rgb"].shape[:2]))
    return torch.stack(rgbs), torch.stack(accs)


def train_cameras(pipeline: Any) -> CameraSet:
    """The training cameras of a loaded pipeline (run frame) as a CameraSet (shared intrinsics of camera 0)."""
    cams = pipeline.datamanager.train_dataset.cameras
    c2w = cams.camera_to_worlds.detach().cpu().double().numpy()
    c2w = np.concatenate([c2w, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(c2w), 1, 1))], 1)
    return CameraSet(
        c2w,
        float(cams.fx[0]),
        float(cams.fy[0]),
        float(cams.cx[0]),
        float(cams.cy[0]),
        int(cams.width[0]),
        int(cams.height[0]),
    )
