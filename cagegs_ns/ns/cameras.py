"""The nerfstudio side of the package's cameras (:mod:`cagegs_ns.cameras`): a run's cameras read
through its dataparser, and the conversions between :class:`~cagegs_ns.cameras.CameraSet` and
nerfstudio's ``Cameras`` (imports nerfstudio).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.cameras import CameraSet, PinholeCamera, look_at, resolve_data_path
from cagegs_ns.errors import CageGSError


def cameras_from_run(
    config_path: str | os.PathLike, indices: Sequence[int] | None = None, split: str = "train"
) -> list[tuple[PinholeCamera, Path | None]]:
    """Cameras of a source run's dataset, in the model's world frame (imports nerfstudio).

    Builds the run's dataparser from its config.yml (``pipeline.datamanager.dataparser``, with the
    datamanager's ``data`` path, as nerfstudio's datamanagers do) and reads
    ``get_dataparser_outputs(split).cameras``: those poses already carry the dataparser transform
    and scale the model was trained in. Images are not loaded.

    Args:
        config_path: the source run's config.yml.
        indices: camera indices into the split (nerfstudio's order of that split); None: all.
        split: ``"train"`` (default), ``"val"`` or ``"test"``.

    Returns:
        One (camera, image file of that camera or None) per index.

    Raises:
        CageGSError: the dataset is missing, an index is out of range, or a camera is not a
            perspective camera.
    """
    from cagegs_ns.ns.config_io import load_trainer_config

    config_path = Path(config_path)
    cfg = load_trainer_config(config_path)
    dm = cfg.pipeline.datamanager
    dp_cfg = dm.dataparser
    data = getattr(dm, "data", None) or getattr(dp_cfg, "data", None)
    if data is None:
        raise CageGSError(f"{config_path}: the run's config names no dataset; use --target-camera-json")
    data = resolve_data_path(Path(data), config_path)
    if not data.exists():
        raise CageGSError(
            f"the source run's dataset {data} was not found (relative paths in config.yml are relative to "
            "where ns-train ran: run from there, or give the camera with --target-camera-json)"
        )
    dp_cfg.data = data
    outputs = dp_cfg.setup().get_dataparser_outputs(split=split)
    cams = outputs.cameras
    from nerfstudio.cameras.cameras import CameraType

    num = int(cams.camera_to_worlds.shape[0])
    filenames = list(getattr(outputs, "image_filenames", None) or [])
    out = []
    for idx in range(num) if indices is None else indices:
        if not 0 <= int(idx) < num:
            raise CageGSError(
                f"--target-camera {idx} is out of range: the run's {split} split has {num} cameras"
            )
        i = int(idx)
        if int(cams.camera_type[i].item()) != CameraType.PERSPECTIVE.value:
            raise CageGSError(f"--target-camera {i} is not a perspective (pinhole) camera")
        cam = PinholeCamera.from_pose(
            cams.camera_to_worlds[i].detach().double(),
            float(cams.fx[i]),
            float(cams.fy[i]),
            float(cams.cx[i]),
            float(cams.cy[i]),
            int(cams.width[i]),
            int(cams.height[i]),
            convention="opengl",
            name=f"{split} camera {i}",
        )
        out.append((cam, Path(filenames[i]) if i < len(filenames) else None))
    return out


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


def orbit_path(center: Tensor, radius: float, count: int, width: int, height: int, turns: float = 1.0) -> Any:
    """``count`` nerfstudio cameras on a circle around ``center`` (z up, 20° above the horizon),
    looking at it, 50° vertical field of view (``ns-cage-animate``'s default path)."""
    c = center.detach().cpu().double().numpy()
    elev = math.radians(20.0)
    c2w = []
    for i in range(count):
        a = 2 * math.pi * turns * i / max(count, 1)
        eye = c + radius * np.array(
            [math.cos(a) * math.cos(elev), math.sin(a) * math.cos(elev), math.sin(elev)]
        )
        c2w.append(look_at(eye, c, up=(0.0, 0.0, 1.0)))
    fy = 0.5 * height / math.tan(math.radians(25.0))
    return nerfstudio_cameras(CameraSet(np.stack(c2w), fy, fy, width / 2, height / 2, width, height))
