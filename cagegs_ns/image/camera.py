"""Cameras for image targets: from a camera JSON file or from the source run's dataset.

The camera type itself, :class:`~cagegs_ns.eval.cameras.PinholeCamera`, lives in ``cagegs_ns.eval.cameras``.

Conventions:
    ``PinholeCamera.camera_to_world`` is stored in the **OpenCV** convention (camera x right,
    y down, z forward), which is what gsplat's ``viewmats`` (world-to-camera) use. nerfstudio and
    Blender poses are **OpenGL** (x right, y up, z backward); the two differ by
    ``diag(1, -1, -1)`` on the camera axes (``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``, as
    splatfacto's ``get_viewmat`` does).
    Pixel (row i, column j) has its centre at image coordinates (j + 0.5, i + 0.5), and a camera
    point (x, y, z) projects to ``(fx x / z + cx, fy y / z + cy)`` (nerfstudio, gsplat).
    Cameras live in the source **model's** world frame (the frame of the checkpoint's Gaussians,
    i.e. after nerfstudio's dataparser transform and scale).

Camera JSON (``--target-camera-json``), one object or ``{"cameras": [obj, ...]}`` (one per image)::

    {
      "fx": 1111.1, "fy": 1111.1,          # focal lengths in pixels ("fl_x"/"fl_y" accepted)
      "cx": 400.0, "cy": 400.0,            # principal point in pixels
      "width": 800, "height": 800,         # image size the intrinsics refer to ("w"/"h" accepted)
      "camera_to_world": [[...4...], ...], # 4x4 (or 3x4) pose ("transform_matrix" accepted)
      "convention": "opengl",              # "opengl" (nerfstudio/Blender, default) or "opencv"
      "frame": "model"                     # "model" (default) or "dataset": then the pose is in
    }                                      # the dataset's frame and the run's
                                           # dataparser_transforms.json is applied
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError
from cagegs_ns.eval.cameras import (
    DATAPARSER_TRANSFORMS,
    GL_TO_CV,
    PinholeCamera,
    focal_from_fov,
    look_at,
    read_dataparser_transform,
)

_ALIASES = {"fl_x": "fx", "fl_y": "fy", "w": "width", "h": "height", "transform_matrix": "camera_to_world"}


def _dataparser_transform(run_config: Path | None, where: str) -> tuple[Tensor, float]:
    """(transform [4, 4], scale) from ``dataparser_transforms.json`` beside a run's config.yml."""
    if run_config is None:
        raise CageGSError(f"{where}: frame 'dataset' needs the source run (its dataparser_transforms.json)")
    found = read_dataparser_transform(run_config)
    if found is None:
        path = Path(run_config).parent / DATAPARSER_TRANSFORMS
        raise CageGSError(f"{where}: frame 'dataset' needs {path}, which does not exist")
    return torch.from_numpy(found[0]), found[1]


def camera_from_dict(
    data: dict[str, Any], name: str = "camera", run_config: Path | None = None
) -> PinholeCamera:
    """A camera from one JSON object of the schema in the module docstring.

    Args:
        data: the object (aliases fl_x, fl_y, w, h, transform_matrix accepted).
        name: label used in messages and reports.
        run_config: the source run's config.yml (only for ``"frame": "dataset"``).

    Raises:
        ValueError: missing or invalid fields (the message names them).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{name}: a camera must be a JSON object, got {type(data).__name__}")
    d = {_ALIASES.get(k, k): v for k, v in data.items()}
    required = ("fx", "fy", "cx", "cy", "width", "height", "camera_to_world")
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"{name}: camera JSON lacks {missing} (needs {list(required)})")
    convention = str(d.get("convention", "opengl")).lower()
    frame = str(d.get("frame", "model")).lower()
    if frame not in ("model", "dataset"):
        raise ValueError(f"{name}: frame must be 'model' or 'dataset', got {frame!r}")
    try:
        c2w = torch.as_tensor(d["camera_to_world"], dtype=torch.float64)
        values = {k: float(d[k]) for k in ("fx", "fy", "cx", "cy", "width", "height")}
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: camera JSON has a non-numeric field ({e})") from None
    if c2w.shape not in ((4, 4), (3, 4)):
        raise ValueError(f"{name}: camera_to_world must be 4x4 or 3x4, got {tuple(c2w.shape)}")
    if frame == "dataset":
        tf, scale = _dataparser_transform(run_config, name)
        c2w4 = torch.eye(4, dtype=torch.float64)
        c2w4[: c2w.shape[0]] = c2w
        c2w4 = tf @ c2w4
        c2w4[:3, 3] *= scale
        c2w = c2w4
    if values["width"] != int(values["width"]) or values["height"] != int(values["height"]):
        raise ValueError(
            f"{name}: width and height must be integers, got {values['width']}, {values['height']}"
        )
    return PinholeCamera.from_pose(
        c2w,
        values["fx"],
        values["fy"],
        values["cx"],
        values["cy"],
        int(values["width"]),
        int(values["height"]),
        convention=convention,
        name=str(d.get("name", name)),
    )


def load_camera_json(path: str | os.PathLike, run_config: Path | None = None) -> list[PinholeCamera]:
    """Cameras from a ``--target-camera-json`` file: one object, a list, or ``{"cameras": [...]}``.

    Args:
        path: the JSON file.
        run_config: the source run's config.yml (needed only for ``"frame": "dataset"``).

    Returns:
        The cameras, in file order.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: not JSON or a camera is invalid.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--target-camera-json not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a JSON file ({e})") from None
    items = data.get("cameras", data) if isinstance(data, dict) else data
    if isinstance(items, dict):
        items = [items]
    if not isinstance(items, list) or not items:
        raise ValueError(f"{path}: expected a camera object, a list of them or {{'cameras': [...]}}")
    names = [path.name] if len(items) == 1 else [f"{path.name}[{i}]" for i in range(len(items))]
    return [camera_from_dict(item, name, run_config) for item, name in zip(items, names, strict=True)]


def _resolve_data_path(data: Path, config_path: Path) -> Path:
    """A run's dataset path: as given (relative to the cwd), else relative to a parent of the run."""
    if data.is_absolute() or data.exists():
        return data
    for parent in config_path.resolve().parents:
        cand = parent / data
        if cand.exists():
            return cand
    return data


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
    data = _resolve_data_path(Path(data), config_path)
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


def look_at_camera(
    eye: Sequence[float] | Tensor,
    target: Sequence[float] | Tensor,
    up: Sequence[float] | Tensor = (0.0, 1.0, 0.0),
    fov_deg: float = 50.0,
    width: int = 64,
    height: int = 64,
    name: str = "look-at camera",
) -> PinholeCamera:
    """A camera at ``eye`` looking at ``target`` (square pixels, principal point at the centre).

    Args:
        eye: [3] camera centre.
        target: [3] point seen at the image centre.
        up: [3] world direction that appears upwards in the image (not parallel to the view).
        fov_deg: horizontal field of view in degrees.
        width: image width in pixels.
        height: image height in pixels.
        name: label.
    """
    as_np = [torch.as_tensor(v, dtype=torch.float64).numpy() for v in (eye, target, up)]
    try:
        c2w = torch.from_numpy(look_at(*as_np)) @ GL_TO_CV
    except ValueError as e:
        raise ValueError(f"look_at_camera: {e}") from None
    focal = focal_from_fov(fov_deg, width)
    return PinholeCamera(focal, focal, width / 2, height / 2, width, height, c2w, name)


def orbit_cameras(
    center: Sequence[float] | Tensor,
    radius: float,
    num: int,
    size: int = 64,
    fov_deg: float = 50.0,
    elevation_deg: float = 20.0,
    up_axis: int = 1,
    start_deg: float = 0.0,
) -> list[PinholeCamera]:
    """``num`` cameras on a circle about ``center`` (all looking at it), spread evenly in azimuth.

    Args:
        center: [3] orbit centre.
        radius: distance of the cameras from ``center``.
        num: number of cameras.
        size: image width = height.
        fov_deg: field of view.
        elevation_deg: elevation above the plane normal to ``up_axis``.
        up_axis: world up axis (0, 1, 2).
        start_deg: azimuth of the first camera.
    """
    c = torch.as_tensor(center, dtype=torch.float64)
    a, b = (up_axis + 1) % 3, (up_axis + 2) % 3
    up = torch.zeros(3, dtype=torch.float64)
    up[up_axis] = 1.0
    elev = math.radians(elevation_deg)
    cams = []
    for i in range(num):
        az = math.radians(start_deg) + 2 * math.pi * i / num
        d = torch.zeros(3, dtype=torch.float64)
        d[a] = math.cos(elev) * math.sin(az)
        d[b] = math.cos(elev) * math.cos(az)
        d[up_axis] = math.sin(elev)
        cams.append(look_at_camera(c + radius * d, c, up, fov_deg, size, size, name=f"orbit {i}"))
    return cams
