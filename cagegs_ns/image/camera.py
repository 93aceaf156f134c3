"""Pinhole cameras for image targets: from a camera JSON file or from the source run's dataset.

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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError

GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
"""Right-multiplying a camera-to-world pose by this switches OpenGL ↔ OpenCV camera axes."""

_ALIASES = {"fl_x": "fx", "fl_y": "fy", "w": "width", "h": "height", "transform_matrix": "camera_to_world"}


@dataclass
class PinholeCamera:
    """A pinhole camera in the source model's world frame.

    Attributes:
        fx: focal length along x, pixels.
        fy: focal length along y, pixels.
        cx: principal point x, pixels (pixel centres at j + 0.5).
        cy: principal point y, pixels.
        width: image width, pixels.
        height: image height, pixels.
        camera_to_world: [4, 4] float64 pose, OpenCV convention.
        name: a label for reports (file name or camera index).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    camera_to_world: Tensor
    name: str = field(default="camera")

    def __post_init__(self) -> None:
        for key in ("fx", "fy"):
            val = float(getattr(self, key))
            if not math.isfinite(val) or val <= 0:
                raise ValueError(f"camera {self.name}: {key} must be a positive finite number, got {val}")
        for key in ("cx", "cy"):
            if not math.isfinite(float(getattr(self, key))):
                raise ValueError(f"camera {self.name}: {key} must be finite, got {getattr(self, key)}")
        for key in ("width", "height"):
            val = getattr(self, key)
            if int(val) != val or int(val) <= 0:
                raise ValueError(f"camera {self.name}: {key} must be a positive integer, got {val}")
            setattr(self, key, int(val))
        c2w = torch.as_tensor(self.camera_to_world, dtype=torch.float64).cpu()
        if c2w.shape == (3, 4):
            c2w = torch.cat([c2w, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
        if c2w.shape != (4, 4):
            raise ValueError(
                f"camera {self.name}: camera_to_world must be 4x4 or 3x4, got {tuple(c2w.shape)}"
            )
        if not torch.isfinite(c2w).all():
            raise ValueError(f"camera {self.name}: camera_to_world has non-finite entries")
        rot = c2w[:3, :3]
        err = float((rot.T @ rot - torch.eye(3, dtype=torch.float64)).abs().max())
        if err > 1e-3 or float(torch.linalg.det(rot)) < 0:
            raise ValueError(
                f"camera {self.name}: the rotation part of camera_to_world is not a rotation "
                f"(|RᵀR - I| = {err:.2g}, det = {float(torch.linalg.det(rot)):.3g})"
            )
        self.camera_to_world = c2w

    @classmethod
    def from_pose(
        cls,
        camera_to_world: Tensor,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        convention: str = "opengl",
        name: str = "camera",
    ) -> PinholeCamera:
        """A camera from a pose in either convention (``"opengl"`` or ``"opencv"``)."""
        c2w = torch.as_tensor(camera_to_world, dtype=torch.float64).cpu()
        if c2w.shape == (3, 4):
            c2w = torch.cat([c2w, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
        if convention == "opengl":
            if c2w.shape == (4, 4):
                c2w = c2w @ GL_TO_CV
        elif convention != "opencv":
            raise ValueError(f"camera {name}: convention must be 'opengl' or 'opencv', got {convention!r}")
        return cls(float(fx), float(fy), float(cx), float(cy), int(width), int(height), c2w, name)

    def world_to_camera(self) -> Tensor:
        """[4, 4] float64 world-to-camera matrix, OpenCV convention (gsplat's ``viewmats``)."""
        rot = self.camera_to_world[:3, :3]
        t = self.camera_to_world[:3, 3]
        out = torch.eye(4, dtype=torch.float64)
        out[:3, :3] = rot.T
        out[:3, 3] = -rot.T @ t
        return out

    def intrinsics(self) -> Tensor:
        """[3, 3] float64 intrinsics matrix K."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=torch.float64
        )

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Project world points to image coordinates.

        Args:
            points: [P, 3] world points.

        Returns:
            uv: [P, 2] image coordinates (x right, y down; pixel (i, j) covers [j, j+1) × [i, i+1)).
            depth: [P] camera-space z (positive in front of the camera).
        """
        w2c = self.world_to_camera().to(points.device, points.dtype)
        pc = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        safe = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
        u = self.fx * pc[:, 0] / safe + self.cx
        v = self.fy * pc[:, 1] / safe + self.cy
        return torch.stack([u, v], -1), z

    def resized(self, width: int, height: int) -> PinholeCamera:
        """The same camera for an image of another size (intrinsics scaled per axis)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=self.cx * sx,
            cy=self.cy * sy,
            width=int(width),
            height=int(height),
            camera_to_world=self.camera_to_world.clone(),
        )

    def to_json(self) -> dict[str, Any]:
        """This camera in the JSON schema of the module docstring (OpenCV convention, model frame)."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "camera_to_world": self.camera_to_world.tolist(),
            "convention": "opencv",
            "frame": "model",
            "name": self.name,
        }


def _dataparser_transform(run_config: Path | None, where: str) -> tuple[Tensor, float]:
    """(transform [4, 4], scale) from ``dataparser_transforms.json`` beside a run's config.yml."""
    if run_config is None:
        raise CageGSError(f"{where}: frame 'dataset' needs the source run (its dataparser_transforms.json)")
    path = Path(run_config).parent / "dataparser_transforms.json"
    if not path.is_file():
        raise CageGSError(f"{where}: frame 'dataset' needs {path}, which does not exist")
    data = json.loads(path.read_text())
    tf = torch.as_tensor(data["transform"], dtype=torch.float64)
    if tf.shape == (3, 4):
        tf = torch.cat([tf, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
    return tf, float(data["scale"])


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
    eye_t = torch.as_tensor(eye, dtype=torch.float64)
    fwd = torch.as_tensor(target, dtype=torch.float64) - eye_t
    if float(fwd.norm()) == 0:
        raise ValueError("look_at_camera: eye and target coincide")
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, torch.as_tensor(up, dtype=torch.float64))
    if float(right.norm()) < 1e-9:
        raise ValueError("look_at_camera: up is parallel to the viewing direction")
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, fwd, eye_t
    focal = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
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
