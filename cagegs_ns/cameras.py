"""The package's cameras: one pinhole camera (:class:`PinholeCamera`), a set sharing intrinsics
(:class:`CameraSet`, with :meth:`CameraSet.camera` converting), look-at cameras and orbits,
projection, OpenGL matrices, nerfstudio ``transforms.json``, the run's ``dataparser_transforms.json``
and camera JSON files (``--target-camera-json``). Cameras of a run read through nerfstudio's
dataparser, and nerfstudio's own camera type, are :mod:`cagegs_ns.ns.cameras`.

Conventions:
    :class:`PinholeCamera` stores its pose in the **OpenCV** convention (camera x right, y down,
    z forward; gsplat's ``viewmats``); ``c2w_cv = c2w_gl @ GL_TO_CV`` (as splatfacto's
    ``get_viewmat`` does). A camera point (x, y, z) projects to ``(fx x / z + cx, fy y / z + cy)``.
    :class:`CameraSet` camera-to-world matrices [C, 4, 4] use the nerfstudio/OpenGL convention: the
    camera looks along its −z axis, +y is up in the image, +x is right. Pixel coordinates (u, v) run right and down
    from the image's top-left corner, pixel centres at half-integers (pixel (i, j) spans
    [j, j+1] × [i, i+1]), as in nerfstudio and gsplat; a camera point (x, y, z) with z < 0 lands
    at u = cx + fx·x/(−z), v = cy − fy·y/(−z). C cameras, P points.
    Cameras of image targets live in the source **model's** world frame (the frame of the
    checkpoint's Gaussians, i.e. after nerfstudio's dataparser transform and scale).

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

No nerfstudio import here: ``transforms.json`` and camera files are written and read as plain JSON.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))

DATAPARSER_TRANSFORMS = "dataparser_transforms.json"
"""The file beside a run's config.yml with the transform and scale nerfstudio's dataparser applied."""

GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
"""Right-multiplying a camera-to-world pose by this switches OpenGL ↔ OpenCV camera axes."""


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


@dataclass
class CameraSet:
    """C pinhole cameras sharing intrinsics.

    Attributes:
        c2w: [C, 4, 4] float64 camera-to-world (nerfstudio/OpenGL convention).
        fx: focal length along x in pixels.
        fy: focal length along y in pixels.
        cx: principal point x in pixels.
        cy: principal point y in pixels.
        width: image width in pixels.
        height: image height in pixels.
    """

    c2w: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        self.c2w = np.asarray(self.c2w, dtype=np.float64)
        if self.c2w.ndim != 3 or self.c2w.shape[1:] != (4, 4):
            raise ValueError(f"c2w must have shape [C, 4, 4], got {self.c2w.shape}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    def __len__(self) -> int:
        return int(self.c2w.shape[0])

    def subset(self, idx: list[int] | np.ndarray) -> CameraSet:
        """The cameras at the given indices."""
        return CameraSet(
            self.c2w[np.asarray(idx, dtype=np.int64)],
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.width,
            self.height,
        )

    def camera(self, index: int, name: str | None = None) -> PinholeCamera:
        """Camera ``index`` of the set as a :class:`PinholeCamera` (its pose turned to OpenCV axes)."""
        return PinholeCamera.from_pose(
            torch.from_numpy(self.c2w[index].copy()),
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.width,
            self.height,
            convention="opengl",
            name=f"camera {index}" if name is None else name,
        )

    def transformed(self, transform: np.ndarray, scale: float = 1.0) -> CameraSet:
        """The cameras after a nerfstudio dataparser transform: ``c2w ← T·c2w``, translation ``× scale``.

        Args:
            transform: [3, 4] or [4, 4] rigid transform (``dataparser_transforms.json``'s "transform").
            scale: its "scale".
        """
        t = np.asarray(transform, dtype=np.float64)
        if t.shape == (3, 4):
            t = np.concatenate([t, [[0.0, 0.0, 0.0, 1.0]]])
        if t.shape != (4, 4):
            raise ValueError(f"transform must be [3, 4] or [4, 4], got {t.shape}")
        out = t[None] @ self.c2w
        out[:, :3, 3] *= scale
        return CameraSet(out, self.fx, self.fy, self.cx, self.cy, self.width, self.height)


def read_dataparser_transform(config_path: str | os.PathLike) -> tuple[np.ndarray, float] | None:
    """The transform and scale nerfstudio's dataparser applied to a run's dataset.

    Args:
        config_path: the run's config.yml; ``dataparser_transforms.json`` is read beside it.

    Returns:
        (transform [4, 4] float64, scale), or None when the run has no such file.

    Raises:
        ValueError: the file's transform is not 3x4 or 4x4.
    """
    path = Path(config_path).parent / DATAPARSER_TRANSFORMS
    if not path.is_file():
        return None
    meta = json.loads(path.read_text())
    t = np.asarray(meta["transform"], dtype=np.float64)
    if t.shape == (3, 4):
        t = np.concatenate([t, [[0.0, 0.0, 0.0, 1.0]]])
    if t.shape != (4, 4):
        raise ValueError(f"{path}: transform must be 3x4 or 4x4, got {t.shape}")
    return t, float(meta.get("scale", 1.0))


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


def resolve_data_path(data: Path, config_path: Path) -> Path:
    """A run's dataset path: as given (relative to the cwd), else relative to a parent of the run."""
    if data.is_absolute() or data.exists():
        return data
    for parent in config_path.resolve().parents:
        cand = parent / data
        if cand.exists():
            return cand
    return data


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | tuple = (0.0, 1.0, 0.0)) -> np.ndarray:
    """[4, 4] camera-to-world of a camera at ``eye`` looking at ``target`` (OpenGL convention).

    Raises:
        ValueError: if eye equals target, or the view direction is parallel to ``up``.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    fwd = target - eye
    n = np.linalg.norm(fwd)
    if n < 1e-12:
        raise ValueError("camera eye and target coincide")
    fwd = fwd / n
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("view direction is parallel to the up vector")
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, -fwd, eye
    return c2w


def focal_from_fov(fov_deg: float, size: int) -> float:
    """Focal length in pixels of a field of view of ``fov_deg`` across ``size`` pixels."""
    if not 0 < fov_deg < 180:
        raise ValueError(f"field of view must be in (0, 180) degrees, got {fov_deg}")
    return size / 2.0 / math.tan(math.radians(fov_deg) / 2.0)


def framing_distance(radius: float, fov_deg: float, margin: float = 1.1) -> float:
    """Distance at which a sphere of ``radius`` fits a field of view of ``fov_deg`` (times ``margin``)."""
    return radius / math.sin(math.radians(fov_deg) / 2.0) * margin


def orbit_directions(
    num: int, min_elevation_deg: float = -30.0, max_elevation_deg: float = 80.0, offset: float = 0.5
) -> np.ndarray:
    """[C, 3] unit directions, a Fibonacci spiral over a band of elevations (y up).

    Args:
        num: number of directions C.
        min_elevation_deg: lowest elevation above the xz plane.
        max_elevation_deg: highest elevation (below 90 keeps ``look_at`` with y up well posed).
        offset: in (0, 1): where each direction sits in its band slot; another offset gives a
            disjoint, interleaved set (held-out views).
    """
    if num < 1:
        raise ValueError(f"num must be at least 1, got {num}")
    if not -90 < min_elevation_deg < max_elevation_deg < 90:
        raise ValueError(
            f"need -90 < min_elevation < max_elevation < 90, got {min_elevation_deg}, {max_elevation_deg}"
        )
    lo, hi = math.sin(math.radians(min_elevation_deg)), math.sin(math.radians(max_elevation_deg))
    i = np.arange(num, dtype=np.float64)
    y = lo + (hi - lo) * (i + offset) / num
    r = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    phi = GOLDEN_ANGLE * i + math.pi * offset
    return np.stack([r * np.sin(phi), y, r * np.cos(phi)], 1)


def orbit_cameras(
    num: int,
    center: np.ndarray,
    distance: float,
    fov_deg: float,
    width: int,
    height: int | None = None,
    min_elevation_deg: float = -30.0,
    max_elevation_deg: float = 80.0,
    offset: float = 0.5,
) -> CameraSet:
    """C cameras on a sphere of radius ``distance`` around ``center``, looking at it (y up).

    Args:
        num: number of cameras C.
        center: [3] point looked at.
        distance: camera distance from ``center``.
        fov_deg: horizontal field of view.
        width: image width in pixels.
        height: image height (default: width).
        min_elevation_deg: see :func:`orbit_directions`.
        max_elevation_deg: see :func:`orbit_directions`.
        offset: see :func:`orbit_directions`.
    """
    height = width if height is None else height
    center = np.asarray(center, dtype=np.float64)
    dirs = orbit_directions(num, min_elevation_deg, max_elevation_deg, offset)
    c2w = np.stack([look_at(center + distance * d, center) for d in dirs])
    f = focal_from_fov(fov_deg, width)
    return CameraSet(c2w, f, f, width / 2.0, height / 2.0, int(width), int(height))


def project_points(
    points: np.ndarray, c2w: np.ndarray, fx: float, fy: float, cx: float, cy: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of world points seen by one camera.

    Args:
        points: [P, 3] world points.
        c2w: [4, 4] camera-to-world (OpenGL convention).
        fx: focal length x.
        fy: focal length y.
        cx: principal point x.
        cy: principal point y.

    Returns:
        uv: [P, 2] pixel coordinates (u right, v down, pixel centres at half-integers).
        depth: [P] distance along the viewing direction (> 0 in front of the camera).
    """
    pts = np.asarray(points, dtype=np.float64)
    w2c = np.linalg.inv(np.asarray(c2w, dtype=np.float64))
    pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
    depth = -pc[:, 2]
    safe = np.where(np.abs(depth) > 1e-300, depth, 1e-300)
    uv = np.stack([cx + fx * pc[:, 0] / safe, cy - fy * pc[:, 1] / safe], 1)
    return uv, depth


def gl_projection(
    fx: float, fy: float, cx: float, cy: float, width: int, height: int, near: float, far: float
) -> np.ndarray:
    """[4, 4] OpenGL projection matrix of a pinhole camera, consistent with :func:`project_points`.

    NDC x = −1 is the left edge of pixel column 0 and NDC y = +1 the top edge of pixel row 0 (rows
    read back with ``glReadPixels`` come bottom first and must be flipped).
    """
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    return np.array(
        [
            [2.0 * fx / width, 0.0, 1.0 - 2.0 * cx / width, 0.0],
            [0.0, 2.0 * fy / height, 2.0 * cy / height - 1.0, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2.0 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def write_transforms(
    data_dir: str | os.PathLike, cameras: CameraSet, file_paths: list[str], extra: dict | None = None
) -> Path:
    """Write a nerfstudio ``transforms.json`` (camera_model OPENCV, no distortion).

    Args:
        data_dir: dataset folder (must exist); file paths are relative to it.
        cameras: the C cameras.
        file_paths: C image paths relative to ``data_dir``.
        extra: more top-level keys (e.g. a description of how the images were made).

    Returns:
        The transforms.json path.
    """
    if len(file_paths) != len(cameras):
        raise ValueError(f"{len(file_paths)} image paths for {len(cameras)} cameras")
    meta = {
        "camera_model": "OPENCV",
        "fl_x": float(cameras.fx),
        "fl_y": float(cameras.fy),
        "cx": float(cameras.cx),
        "cy": float(cameras.cy),
        "w": int(cameras.width),
        "h": int(cameras.height),
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": [
            {"file_path": fp, "transform_matrix": m.tolist()}
            for fp, m in zip(file_paths, cameras.c2w, strict=True)
        ],
    }
    meta.update(extra or {})
    path = Path(data_dir) / "transforms.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, path)
    return path


def read_transforms(path: str | os.PathLike) -> tuple[CameraSet, list[Path]]:
    """Read a nerfstudio ``transforms.json`` with shared pinhole intrinsics.

    Args:
        path: the transforms.json file, or its folder.

    Returns:
        (cameras, absolute image paths).

    Raises:
        ValueError: if intrinsics are missing, per frame, or the camera has distortion.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    if not path.is_file():
        raise FileNotFoundError(f"transforms file {path} does not exist")
    meta = json.loads(path.read_text())
    frames = meta.get("frames") or []
    if not frames:
        raise ValueError(f"{path}: no frames")
    missing = [k for k in ("fl_x", "fl_y", "cx", "cy", "w", "h") if k not in meta]
    if missing:
        raise ValueError(f"{path}: needs shared intrinsics at the top level; missing {missing}")
    if any(abs(float(meta.get(k, 0.0))) > 0 for k in ("k1", "k2", "k3", "k4", "p1", "p2")):
        raise ValueError(f"{path}: distorted cameras are not supported here (k1..p2 must be 0)")
    c2w = np.array([f["transform_matrix"] for f in frames], dtype=np.float64)
    cams = CameraSet(
        c2w,
        float(meta["fl_x"]),
        float(meta["fl_y"]),
        float(meta["cx"]),
        float(meta["cy"]),
        int(meta["w"]),
        int(meta["h"]),
    )
    return cams, [path.parent / f["file_path"] for f in frames]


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


def circle_cameras(
    center: Sequence[float] | Tensor,
    radius: float,
    num: int,
    size: int = 64,
    fov_deg: float = 50.0,
    elevation_deg: float = 20.0,
    up_axis: int = 1,
    start_deg: float = 0.0,
) -> list[PinholeCamera]:
    """``num`` cameras on a circle about ``center`` (all looking at it), spread evenly in azimuth
    (:func:`orbit_cameras` spreads a :class:`CameraSet` over a band of elevations instead).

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
