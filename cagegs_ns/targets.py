"""Target shapes (docs/design.md, "Targets") and source samples for cage learning.

``load_target`` reads a mesh, a point cloud or a 3DGS model and returns surface samples, brought
into a y-up frame and turned about +y like ``pairs.json``'s protocol:

- up axis: a file whose up axis is ``"z"`` is rotated by (x, y, z) → (x, z, -y); the other axes use
  the analogous quarter/half turns (see ``UP_ROTATIONS``);
- yaw about +y by θ: (x, z) → (x cos θ + z sin θ, -x sin θ + z cos θ), y unchanged;
- then an optional 4×4 transform (applied last, to homogeneous column vectors).

The kind of file is found from its content (magic bytes, PLY header, text structure), so a mesh
saved with a wrong extension still loads; the extension is only a fallback.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.io.mesh import read_triangle_obj
from cagegs_ns.types import Splats

TargetKind = Literal["mesh", "points", "gaussians"]

UP_ROTATIONS: dict[str, np.ndarray] = {
    "y": np.eye(3),
    "z": np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64),  # (x, y, z) -> (x, z, -y)
    "-z": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64),  # (x, y, z) -> (x, -z, y)
    "x": np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=np.float64),  # (x, y, z) -> (-y, x, z)
    "-x": np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], dtype=np.float64),  # (x, y, z) -> (y, -x, z)
    "-y": np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64),  # (x, y, z) -> (x, -y, -z)
}
"""Rotations (applied as ``R @ p``) taking a file's up axis to +y; proper rotations (det +1)."""

DEFAULT_MIN_OPACITY = 0.3
"""Opacity threshold for 3DGS targets: keep Gaussians with sigmoid(opacity) > 0.3 (the protocol's)."""

_MESH_FORMATS = ("obj", "ply", "stl", "off", "glb", "gltf")


@dataclass
class TargetShape:
    """Samples of a target, in the frame the options asked for.

    Attributes:
        points: [P, 3] float64 samples.
        normals: [P, 3] float64 unit normals (meshes: the sampled face's normal; point clouds
            with nx, ny, nz), or None.
        kind: ``"mesh"``, ``"points"`` or ``"gaussians"``.
        path: the file read.
    """

    points: Tensor
    normals: Tensor | None
    kind: str
    path: Path | None = None


# --------------------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------------------


def up_rotation(up: str | None) -> np.ndarray:
    """[3, 3] rotation taking the given up axis to +y (identity for None or ``"y"``)."""
    if up is None:
        return np.eye(3)
    key = up.strip().lower().lstrip("+")
    if key not in UP_ROTATIONS:
        raise ValueError(f"up must be one of {sorted(UP_ROTATIONS)} or None, got {up!r}")
    return UP_ROTATIONS[key]


def yaw_rotation(yaw_deg: float) -> np.ndarray:
    """[3, 3] rotation about +y: (x, z) → (x cos θ + z sin θ, -x sin θ + z cos θ)."""
    t = math.radians(float(yaw_deg))
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _check_transform(transform) -> np.ndarray:
    m = np.asarray(transform.detach().cpu() if isinstance(transform, Tensor) else transform, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"transform must be a 4x4 matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError("transform contains non-finite values")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError(f"transform must be affine (last row 0 0 0 1), got last row {m[3].tolist()}")
    if abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise ValueError("transform is singular (its 3x3 part has zero determinant)")
    return m


def apply_frame(
    points: np.ndarray,
    normals: np.ndarray | None,
    up: str | None = None,
    yaw_deg: float = 0.0,
    transform=None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Apply up-axis conversion, then yaw about +y, then a 4×4 transform.

    Args:
        points: [P, 3] points.
        normals: [P, 3] normals or None (transformed by the inverse transpose, renormalised).
        up: the file's up axis (see ``UP_ROTATIONS``), None for y-up.
        yaw_deg: rotation about +y in degrees.
        transform: optional 4×4 affine matrix applied last.
    """
    rot = yaw_rotation(yaw_deg) @ up_rotation(up)
    lin, shift = rot, np.zeros(3)
    if transform is not None:
        m = _check_transform(transform)
        lin, shift = m[:3, :3] @ rot, m[:3, 3]
    out = points @ lin.T + shift
    if normals is not None:
        n = normals @ np.linalg.inv(lin)  # (lin^-T n) as rows
        normals = n / np.clip(np.linalg.norm(n, axis=1, keepdims=True), 1e-300, None)
    return out, normals


# --------------------------------------------------------------------------------------------------
# detecting the kind of file
# --------------------------------------------------------------------------------------------------

_OFF_MAGIC = re.compile(rb"^\s*(ST)?(C)?(N)?(4)?(n)?OFF\b")
_NUM_ROW = re.compile(
    r"^\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?([\s,;]+[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?){2,}\s*$"
)


def _first_content_line(text: str) -> str:
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith(("#", "//", "%")):
            return s
    return ""


def detect_target(path: str | os.PathLike) -> tuple[TargetKind, str]:
    """Find what a target file holds from its content.

    Args:
        path: a file, or a splatfacto run folder holding config.yml.

    Returns:
        (kind, fmt): kind is ``"mesh"``, ``"points"`` or ``"gaussians"``; fmt is how to read it
        (``obj ply stl off glb gltf`` for trimesh, ``npy``, ``xyz``, ``ply_points``, ``obj_points``,
        ``gaussian_ply`` or ``splatfacto``).

    Raises:
        ValueError: missing or empty file, or content that is none of the supported kinds.
    """
    path = Path(path)
    if path.is_dir():
        if (path / "config.yml").is_file():
            return "gaussians", "splatfacto"
        raise ValueError(f"target folder {path} holds no config.yml (expected a splatfacto run)")
    if not path.exists():
        raise ValueError(f"target file not found: {path}")
    if path.stat().st_size == 0:
        raise ValueError(f"target file is empty: {path}")
    with open(path, "rb") as f:
        head = f.read(4096)

    if head.startswith(b"ply"):
        from cagegs_ns.io.ply import ply_kind

        kind = ply_kind(path)
        if kind in ("gaussian", "compressed_gaussian"):
            return "gaussians", "gaussian_ply"
        return ("mesh", "ply") if kind == "mesh" else ("points", "ply_points")
    if head.startswith(b"\x93NUMPY"):
        return "points", "npy"
    if head.startswith(b"glTF"):
        return "mesh", "glb"
    if _OFF_MAGIC.match(head):
        return "mesh", "off"
    size = path.stat().st_size
    if len(head) >= 84:  # binary STL: 80-byte header (may itself start with "solid"), count, 50 B/face
        n_tri = int(np.frombuffer(head[80:84], dtype="<u4")[0])
        if n_tri > 0 and size == 84 + 50 * n_tri:
            return "mesh", "stl"

    if b"\x00" in head:
        raise ValueError(f"cannot tell what {path} holds: binary content with no known signature")
    text = head.decode("utf-8", errors="replace")
    stripped = text.lstrip()
    if stripped.startswith("solid") and "facet" in text:
        return "mesh", "stl"
    if stripped.startswith("{") and '"asset"' in text:
        return "mesh", "gltf"
    if "!!python/object:nerfstudio" in text or re.search(r"^method_name:\s*\S*splatfacto", text, re.M):
        return "gaussians", "splatfacto"
    if re.search(r"^\s*v\s+[-+.\d]", text, re.M):
        with open(path, "rb") as f:
            has_faces = re.search(rb"^\s*f\s+\d", f.read(), re.M) is not None
        return ("mesh", "obj") if has_faces else ("points", "obj_points")
    if _NUM_ROW.match(_first_content_line(text)):
        return "points", "xyz"

    ext = path.suffix.lower().lstrip(".")
    if ext in _MESH_FORMATS:
        return "mesh", ext
    raise ValueError(
        f"cannot tell what {path} holds: not a mesh (obj/ply/stl/off/glb), point cloud (ply/xyz/txt/npy) "
        "or Gaussian splat (3DGS ply, splatfacto config.yml)"
    )


# --------------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------------


def _check_finite_and_spread(points: np.ndarray, what: str) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{what}: expected [P, 3] coordinates, got shape {points.shape}")
    if points.shape[0] == 0:
        raise ValueError(f"{what}: no points")
    bad = int((~np.isfinite(points)).any(1).sum())
    if bad:
        raise ValueError(f"{what}: {bad} of {points.shape[0]} points have NaN or infinite coordinates")
    if points.shape[0] == 1:
        raise ValueError(f"{what}: only one point; a target needs a spatial extent")
    extent = float((points.max(0) - points.min(0)).max())
    if extent <= 1e-12 * max(1.0, float(np.abs(points).max())):
        raise ValueError(f"{what}: all points are equal (zero extent); a target needs a spatial extent")


def _load_trimesh(path: Path, fmt: str):
    import trimesh

    ext = path.suffix.lower().lstrip(".")
    try:
        if ext == fmt or (fmt == "glb" and ext == "gltf"):
            loaded = trimesh.load(str(path))
        else:
            with open(path, "rb") as f:
                loaded = trimesh.load(f, file_type=fmt)
    except Exception as e:  # trimesh raises many kinds of errors for broken files
        raise ValueError(f"{path}: could not read as {fmt} mesh ({type(e).__name__}: {e})") from e
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise ValueError(f"{path}: the {fmt} scene holds no geometry")
        to_mesh = getattr(loaded, "to_mesh", None)
        loaded = to_mesh() if to_mesh is not None else loaded.dump(concatenate=True)
    return loaded


def sample_surface(
    verts: np.ndarray, faces: np.ndarray, count: int, seed: int, areas: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples of a triangle mesh's surface.

    The draws are those of ``trimesh.sample.sample_surface(mesh, count, seed=seed)`` and the
    arithmetic is done in the same order, so the samples are bitwise the same (without importing
    trimesh): ``count`` uniform numbers pick faces by their area (``numpy.random.default_rng(seed)``,
    cumulative areas searched), then two per sample give a point of the triangle, folded back
    into it when they sum to more than 1.

    Args:
        verts: [V, 3] float64 positions.
        faces: [F, 3] int64 vertex indices.
        count: number of samples.
        seed: the generator's seed.
        areas: the faces' areas [F] when already computed (:func:`face_areas`).

    Returns:
        (points [count, 3] float64, face index of each sample [count] int64).
    """
    tri = verts[faces]
    cum = np.cumsum(face_areas(tri) if areas is None else areas)
    rng = np.random.default_rng(seed)
    face_index = np.searchsorted(cum, rng.random(count) * cum[-1])
    origins = tri[:, 0]
    edges = tri[:, 1:] - origins[:, None, :]
    origins, edges = origins[face_index], edges[face_index]
    lengths = rng.random((len(edges), 2, 1))
    lengths[lengths.sum(axis=1).reshape(-1) > 1.0] -= 1.0
    lengths = np.abs(lengths)
    return (edges * lengths).sum(axis=1) + origins, face_index


def _face_cross(tri: np.ndarray) -> np.ndarray:
    edges = tri[:, 1:, :] - tri[:, :2, :]  # (b - a, c - b), as trimesh.triangles.cross
    return np.cross(edges[:, 0], edges[:, 1])


def face_areas(tri: np.ndarray, cross: np.ndarray | None = None) -> np.ndarray:
    """Areas [F] of triangles [F, 3, 3] (float64; as ``trimesh.Trimesh.area_faces``, bitwise).
    ``cross``: their edge cross products when already computed."""
    c = _face_cross(tri) if cross is None else cross
    return np.sqrt((c**2).sum(axis=1)) / 2.0


def face_normals(tri: np.ndarray, cross: np.ndarray | None = None) -> np.ndarray:
    """Unit normals [F, 3] of triangles [F, 3, 3], zero for degenerate faces (as trimesh's).
    ``cross``: their edge cross products when already computed."""
    c = _face_cross(tri) if cross is None else cross
    norm = np.sqrt(np.dot(c * c, [1.0, 1.0, 1.0]))
    valid = norm > 1e-13  # trimesh's tol.zero
    out = np.zeros_like(c)
    out[valid] = c[valid] * (norm[valid] ** -1).reshape((-1, 1))
    return out


def _sample_mesh(
    verts: np.ndarray, faces: np.ndarray, path: Path, num_samples: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    used = verts[np.unique(faces)]
    _check_finite_and_spread(used, f"target mesh {path}")
    tri = verts[faces]
    cross = _face_cross(tri)  # once, for the areas and the normals
    areas = face_areas(tri, cross)
    diag = float(np.linalg.norm(used.max(0) - used.min(0)))
    if not float(areas.sum()) > 1e-14 * diag * diag:
        raise ValueError(f"target mesh {path}: zero surface area (all {len(faces)} faces are degenerate)")
    points, face_idx = sample_surface(verts, faces, num_samples, seed, areas=areas)
    return points, face_normals(tri, cross)[face_idx]


def _subsample(n: int, num_samples: int | None, seed: int) -> np.ndarray | None:
    if num_samples is None or n <= num_samples:
        return None
    return np.random.default_rng(seed).choice(n, num_samples, replace=False)


def _read_points(path: Path, fmt: str) -> tuple[np.ndarray, np.ndarray | None]:
    normals = None
    if fmt == "npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as e:
            raise ValueError(f"{path}: unreadable .npy file ({e})") from e
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise ValueError(f"{path}: .npy point cloud must have shape [P, >=3], got {arr.shape}")
        pts = np.asarray(arr[:, :3], dtype=np.float64)
    elif fmt == "xyz":
        pts = None
        for delimiter in (None, ",", ";"):
            try:
                arr = np.loadtxt(path, comments=("#", "//", "%"), delimiter=delimiter, ndmin=2)
                break
            except ValueError:
                continue
        else:
            raise ValueError(f"{path}: could not parse as a text point cloud (rows of x y z ...)")
        if arr.shape[1] < 3:
            raise ValueError(f"{path}: text point cloud rows need at least 3 columns, got {arr.shape[1]}")
        pts = np.asarray(arr[:, :3], dtype=np.float64)
    elif fmt == "ply_points":
        from plyfile import PlyData

        vertex = PlyData.read(str(path))["vertex"]
        names = vertex.data.dtype.names
        pts = np.stack([np.asarray(vertex[c], dtype=np.float64) for c in ("x", "y", "z")], 1)
        if all(c in names for c in ("nx", "ny", "nz")):
            normals = np.stack([np.asarray(vertex[c], dtype=np.float64) for c in ("nx", "ny", "nz")], 1)
    elif fmt == "obj_points":
        rows = []
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("v "):
                    rows.append([float(x) for x in line.split()[1:4]])
        pts = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    else:
        mesh = _load_trimesh(path, fmt)
        pts = np.asarray(mesh.vertices, dtype=np.float64)
    return pts, normals


def _read_gaussians(path: Path, fmt: str) -> Splats:
    if fmt == "splatfacto":
        from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

        config = path / "config.yml" if path.is_dir() else path
        try:
            ckpt_path = find_latest_checkpoint(config)
        except FileNotFoundError as e:
            raise ValueError(f"target splatfacto run {config}: {e}") from e
        _, splats, _ = load_splatfacto_checkpoint(ckpt_path)
        return splats
    from cagegs_ns.io.ply import read_gaussian_ply

    return read_gaussian_ply(path)


def gaussian_points(
    splats: Splats,
    num_samples: int | None,
    seed: int,
    min_opacity: float = DEFAULT_MIN_OPACITY,
    what: str = "target",
) -> np.ndarray:
    """Means of the Gaussians with sigmoid(opacity) > min_opacity, ``num_samples`` drawn at random.

    Draws with ``numpy.random.default_rng(seed).choice(n, num_samples, replace=False)`` as the
    ``pairs.json`` protocol does; Gaussians with non-finite means or opacities are dropped first.
    """
    means = splats.means.detach().cpu().to(torch.float64).numpy()
    opac = splats.opacities.detach().cpu().to(torch.float64).numpy()[:, 0]
    finite = np.isfinite(means).all(1) & np.isfinite(opac)
    keep = finite & (1.0 / (1.0 + np.exp(-np.clip(opac, -700, 700))) > min_opacity)
    if splats.num == 0:
        raise ValueError(f"{what}: the Gaussian model is empty")
    if not keep.any():
        raise ValueError(
            f"{what}: no Gaussian has sigmoid(opacity) > {min_opacity} ({splats.num} Gaussians, {int(finite.sum())} finite)"
        )
    pts = means[keep]
    sel = _subsample(pts.shape[0], num_samples, seed)
    return pts if sel is None else pts[sel]


def load_target(
    path: str | os.PathLike,
    target_type: Literal["auto", "mesh", "points", "gaussians"] = "auto",
    num_samples: int | None = 30000,
    up: str | None = None,
    yaw_deg: float = 0.0,
    transform=None,
    seed: int = 0,
    min_opacity: float = DEFAULT_MIN_OPACITY,
) -> TargetShape:
    """Read a target shape and sample it.

    Args:
        path: a mesh (.obj .ply .stl .off .glb/.gltf), a point cloud (.ply without faces, .xyz /
            .txt rows, .npy [P, >=3]), a 3DGS model (.ply with Gaussian properties, plain or
            compressed) or a splatfacto run (its config.yml or its folder). The kind is found from
            the content (see :func:`detect_target`).
        target_type: ``"auto"`` or a forced kind (``"points"`` on a mesh uses its vertices).
        num_samples: samples to return. Meshes: area-weighted surface samples
            (:func:`sample_surface`, the draws of ``trimesh.sample.sample_surface``); point clouds and
            3DGS: a random subset without replacement (``numpy.random.default_rng(seed)``), or all
            points when there are fewer (None: all points; meshes need a count).
        up: the file's up axis (``"y"``, ``"z"``, ``"-z"``, ``"x"``, ...); converted to +y.
        yaw_deg: rotation about +y after the up conversion, in degrees.
        transform: optional 4×4 affine matrix (numpy, torch or nested lists) applied last.
        seed: sampling seed.
        min_opacity: 3DGS only: keep Gaussians with sigmoid(opacity) > min_opacity.

    Returns:
        A :class:`TargetShape` (float64 CPU tensors).

    Raises:
        ValueError: missing or empty file, unknown content, no points, NaN/inf coordinates, a
            single point, all points equal, a zero-area mesh, or bad options. Checked before
            sampling.
    """
    if target_type not in ("auto", "mesh", "points", "gaussians"):
        raise ValueError(f"target_type must be 'auto', 'mesh', 'points' or 'gaussians', got {target_type!r}")
    if num_samples is not None and num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    up_rotation(up)
    if transform is not None:
        _check_transform(transform)
    path = Path(path)
    kind, fmt = detect_target(path)

    wanted = kind if target_type == "auto" else target_type
    if wanted == "gaussians" and kind != "gaussians":
        raise ValueError(f"{path} holds a {kind}, not a Gaussian splat model")
    if wanted == "mesh" and kind != "mesh":
        raise ValueError(
            f"{path} holds {'a point cloud (no faces)' if kind == 'points' else 'a Gaussian splat model'}, not a mesh"
        )

    normals: np.ndarray | None = None
    if kind == "gaussians":
        # As points: every finite mean; as Gaussians: the opacity-filtered means.
        splats = _read_gaussians(path, fmt)
        threshold = min_opacity if wanted == "gaussians" else -1.0
        points = gaussian_points(splats, num_samples, seed, threshold, what=f"target {path}")
        _check_finite_and_spread(points, f"target {path}")
    elif wanted == "mesh":
        if num_samples is None:
            raise ValueError("num_samples must be set for a mesh target")
        # A plain triangle OBJ is read without trimesh (its import is most of this step's time).
        read = read_triangle_obj(path) if fmt == "obj" else None
        if read is None:
            mesh = _load_trimesh(path, fmt)
            if len(getattr(mesh, "faces", ())) == 0:
                raise ValueError(f"target mesh {path} has no faces")
            read = (mesh.vertices, mesh.faces)
        points, normals = _sample_mesh(*read, path, num_samples, seed)
    else:
        points, normals = _read_points(path, fmt)
        _check_finite_and_spread(points, f"target point cloud {path}")
        sel = _subsample(points.shape[0], num_samples, seed)
        if sel is not None:
            points = points[sel]
            normals = None if normals is None else normals[sel]
    out_kind = wanted

    points, normals = apply_frame(points, normals, up, yaw_deg, transform)
    return TargetShape(
        points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float64)),
        normals=None
        if normals is None
        else torch.from_numpy(np.ascontiguousarray(normals, dtype=np.float64)),
        kind=out_kind,
        path=path,
    )


def sample_source_points(
    splats: Splats,
    num_samples: int = 30000,
    crop_box=None,
    seed: int = 0,
    min_opacity: float = 0.0,
) -> Tensor:
    """Opacity-weighted samples of a splat model's means, for cage learning.

    Gaussians are drawn without replacement with probability proportional to sigmoid(opacity)
    (Efraimidis–Spirakis keys, exact for weighted sampling without replacement), so
    near-transparent floaters rarely shape the cage. When fewer candidates than ``num_samples``
    remain, all of them are returned.

    Args:
        splats: the source model.
        num_samples: points to return.
        crop_box: optional ``(min_xyz, max_xyz)`` (two length-3 sequences or a [2, 3] tensor) or
            the six numbers ``xmin ymin zmin xmax ymax zmax`` of ``--crop-box``: only Gaussians
            inside it are sampled, so a scene with background deforms only the object.
        seed: seed of the torch generator used for the draw.
        min_opacity: additionally drop Gaussians with sigmoid(opacity) <= min_opacity.

    Returns:
        [P, 3] float64 points on the splats' device.

    Raises:
        ValueError: no finite Gaussian, nothing inside the crop box, all samples equal.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    means = splats.means.detach()
    opac = splats.opacities.detach()[:, 0].to(torch.float64)
    keep = torch.isfinite(means).all(1) & torch.isfinite(opac)
    if splats.num == 0 or not bool(keep.any()):
        raise ValueError(
            f"source splats have no Gaussian with finite mean and opacity ({splats.num} Gaussians)"
        )
    if crop_box is not None:
        box = torch.as_tensor(
            np.asarray([np.asarray(b, dtype=np.float64) for b in crop_box])
            if not isinstance(crop_box, Tensor)
            else crop_box.detach().cpu().to(torch.float64).numpy(),
            dtype=torch.float64,
        )
        if box.shape == (6,):  # --crop-box's xmin ymin zmin xmax ymax zmax
            box = box.reshape(2, 3)
        if box.shape != (2, 3) or not torch.isfinite(box).all():
            raise ValueError(
                "crop_box must be (min_xyz, max_xyz) with 3 finite values each, or 6 finite numbers, "
                f"got shape {tuple(box.shape)}"
            )
        if bool((box[0] > box[1]).any()):
            raise ValueError(f"crop_box min {box[0].tolist()} exceeds max {box[1].tolist()}")
        box = box.to(means.device)
        m64 = means.to(torch.float64)
        inside = ((m64 >= box[0]) & (m64 <= box[1])).all(1)
        keep = keep & inside
        if not bool(keep.any()):
            raise ValueError(f"no source Gaussian lies inside the crop box {box.tolist()}")
    prob = torch.sigmoid(opac)
    keep = keep & (prob > min_opacity)
    if not bool(keep.any()):
        raise ValueError(f"no source Gaussian has sigmoid(opacity) > {min_opacity}")
    cand = torch.nonzero(keep).squeeze(1)
    if cand.numel() > num_samples:
        gen = torch.Generator(device="cpu").manual_seed(seed)
        u = torch.rand(cand.numel(), generator=gen, dtype=torch.float64).to(means.device)
        keys = torch.log(prob[cand].clamp(min=1e-300)) - torch.log(-torch.log(u.clamp(min=1e-300)))
        cand = cand[torch.topk(keys, num_samples).indices]
        cand = torch.sort(cand).values
    points = means[cand].to(torch.float64)
    _check_finite_and_spread(points.cpu().numpy(), "source samples")
    return points


YAW_CANDIDATES = (0.0, 90.0, 180.0, 270.0)
"""Yaws tried by :func:`search_yaw`: meshes from different sources usually differ by quarter turns
about their up axis (``pairs.json`` lists 0, 90 and 270), and a cage deformation cannot rotate."""


@dataclass
class DensitySplit:
    """Source samples split into a dense core (the object) and sparse scattered points (floaters,
    background Gaussians), by :func:`split_sparse_samples`."""

    dense: Tensor
    """[P] bool: samples of the dense core."""
    split: bool
    """Whether the k-NN spacing is clearly bimodal (sparse spacing >= ``ratio`` x dense spacing,
    and the sparse group holds between ``min_fraction`` and ``max_fraction`` of the samples); if
    not, ``dense`` is all True."""
    spacing_dense: float
    """Median k-NN distance of the dense samples."""
    spacing_sparse: float
    """Median k-NN distance of the sparse samples (nan without a split)."""
    bbox_dense: tuple[list[float], list[float]]
    """(min xyz, max xyz) of the dense samples: a --crop-box candidate."""

    @property
    def sparse_fraction(self) -> float:
        return float((~self.dense).double().mean()) if self.dense.numel() else 0.0


def _otsu_threshold(values: np.ndarray, bins: int = 128) -> float:
    """The threshold that maximises the between-class variance of ``values`` (Otsu 1979)."""
    hist, edges = np.histogram(values, bins=bins)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w = np.cumsum(hist).astype(np.float64)
    mu = np.cumsum(hist * centres)
    total_w, total_mu = w[-1], mu[-1]
    w1 = total_w - w
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (total_mu * w - mu * total_w) ** 2 / (w * w1)
    between[~np.isfinite(between)] = -1.0
    return float(edges[int(np.argmax(between)) + 1])


def kth_neighbour_distance(points: Tensor, k: int, tree: bool | None = None) -> np.ndarray:
    """[P] float64 distance of each of ``points`` [P, 3] to its k-th nearest other point.

    ``tree`` (default: on the CPU) asks scipy's k-d tree; otherwise the exhaustive search of
    :func:`cagegs_ns.ops.chamfer.knn_indices` runs on the points' device in float64 and the k + 1
    candidates' distances are taken exactly (on a GPU this also spares a fresh process the scipy
    import).
    """
    if tree if tree is not None else points.device.type == "cpu":
        from scipy.spatial import cKDTree

        pts = points.detach().to("cpu", torch.float64).numpy()
        return cKDTree(pts).query(pts, k=k + 1)[0][:, k]
    from cagegs_ns.ops.chamfer import knn_indices

    p = points.detach().to(torch.float64)
    idx = knn_indices(p, p, k + 1)
    return (p[:, None, :] - p[idx]).norm(dim=-1).amax(1).cpu().numpy()


def split_sparse_samples(
    points: Tensor, k: int = 8, ratio: float = 6.0, min_fraction: float = 0.01, max_fraction: float = 0.5
) -> DensitySplit:
    """Separate a dense object from sparsely scattered samples by their k-NN spacing.

    A trained splatfacto scene often holds, besides the object, Gaussians scattered around it
    (random-initialisation survivors, background): opaque enough to be sampled, they widen the
    source's bounding box so that the learned cage spends itself on them. Their spacing is many
    times the object's. The log k-NN distances are split in two by Otsu's threshold; the split
    counts only when the sparse group's median spacing is at least ``ratio`` times the dense one
    (a real object's spacing varies by less: large flat Gaussians next to fine detail).

    Args:
        points: [P, 3] source samples.
        k: neighbour whose distance is the spacing.
        ratio: smallest sparse / dense spacing ratio that counts as a split.
        min_fraction: smallest sparse fraction that counts as a split.
        max_fraction: largest sparse fraction that counts as a split (scattered points are a
            minority; a mostly sparse set is a scene, not an object with floaters).

    Returns:
        The split (see :class:`DensitySplit`).
    """
    pts = points.detach().to("cpu", torch.float64).numpy()
    n = len(pts)

    def whole(spacing: float) -> DensitySplit:
        every = torch.ones(n, dtype=torch.bool, device=points.device)
        return DensitySplit(every, False, spacing, float("nan"), (pts.min(0).tolist(), pts.max(0).tolist()))

    if n <= 4 * (k + 1):
        return whole(float("nan"))
    spacing = np.maximum(kth_neighbour_distance(points, k), 1e-300)
    logs = np.log(spacing)
    dense = logs <= _otsu_threshold(logs)
    frac_sparse = 1.0 - dense.mean()
    if dense.all() or not dense.any():
        return whole(float(np.median(spacing)))
    d_med, s_med = float(np.median(spacing[dense])), float(np.median(spacing[~dense]))
    if s_med < ratio * d_med or not (min_fraction <= frac_sparse <= max_fraction):
        return whole(float(np.median(spacing)))
    sel = pts[dense]
    bbox = (sel.min(0).tolist(), sel.max(0).tolist())
    return DensitySplit(torch.as_tensor(dense, device=points.device), True, d_med, s_med, bbox)


def rotation_about_up(yaw_deg: float, up: str | None = "y") -> np.ndarray:
    """[3, 3] rotation by ``yaw_deg`` about the axis ``up`` of a frame (y: :func:`yaw_rotation`)."""
    to_y = up_rotation(up)  # the frame's up axis → +y
    return to_y.T @ yaw_rotation(yaw_deg) @ to_y


def search_yaw(
    source: Tensor,
    target: Tensor,
    up: str | None = "y",
    candidates: tuple[float, ...] = YAW_CANDIDATES,
    num_points: int = 4000,
    seed: int = 0,
) -> tuple[float, dict[float, float]]:
    """The yaw of ``target`` about ``up`` that best matches ``source`` before any deformation.

    Both sets are centred on their bounding boxes and divided by the diagonal (the ``pairs.json``
    frame); each candidate yaw is scored by the Chamfer distance of ``num_points`` random points
    of each set. Rotation is about the target's own bounding-box centre.

    Args:
        source: [P, 3] source samples.
        target: [Q, 3] target points, already in the source's frame (up axis converted).
        up: the up axis of that frame.
        candidates: yaws in degrees.
        num_points: points of each set used for the score.
        seed: seed of the subset draw.

    Returns:
        (best yaw in degrees, {yaw: Chamfer distance}).
    """
    from cagegs_ns.ops.chamfer import chamfer_distance, normalise_points

    if not candidates:
        raise ValueError("search_yaw needs at least one candidate yaw")
    gen = torch.Generator().manual_seed(seed)

    def subset(x: Tensor) -> Tensor:
        x = x.detach().to("cpu", torch.float64)
        if x.shape[0] > num_points:
            x = x[torch.randperm(x.shape[0], generator=gen)[:num_points]]
        return normalise_points(x, mode="diagonal")[0]

    src, tgt = subset(source), subset(target)
    scores: dict[float, float] = {}
    for yaw in candidates:
        rot = torch.from_numpy(rotation_about_up(yaw, up))
        scores[float(yaw)] = float(chamfer_distance(src, normalise_points(tgt @ rot.T, mode="diagonal")[0]))
    best = min(scores, key=scores.__getitem__)
    return best, scores


def rotate_target_about_up(target: TargetShape, yaw_deg: float, up: str | None = "y") -> TargetShape:
    """``target`` turned by ``yaw_deg`` about the axis ``up`` through its bounding-box centre."""
    rot = torch.from_numpy(rotation_about_up(yaw_deg, up)).to(target.points.dtype)
    pts = target.points
    centre = 0.5 * (pts.amin(0) + pts.amax(0))
    normals = target.normals
    return replace(
        target,
        points=(pts - centre) @ rot.T + centre,
        normals=None if normals is None else normals @ rot.T.to(normals.dtype),
    )
