"""A triangle mesh as a Splats model of flat Gaussians (a stand-in for a trained splatfacto scene in
tests and benchmarks)."""

from __future__ import annotations

import math

import numpy as np
import torch

from cagegs_ns.io.ply import splats_from_numpy
from cagegs_ns.ops.quaternion import rotmat_to_quat
from cagegs_ns.types import Splats


def mesh_to_splats(
    vertices: np.ndarray,
    faces: np.ndarray,
    num: int = 20000,
    seed: int = 0,
    sh_degree: int = 0,
    opacity: float = 0.9,
    thickness: float = 0.05,
) -> Splats:
    """A Splats model of a mesh surface: flat Gaussians lying in the faces.

    Means are area-weighted surface samples (``trimesh.sample.sample_surface(mesh, num,
    seed=seed)``, so with the same seed they equal the ``pairs.json`` protocol's samples). Each
    Gaussian's first two axes span the sampled face (the first along the face's longest edge) and
    its third axis is the face normal; the in-plane scale is the mean sample spacing
    ``sqrt(area / num)`` and the normal scale ``thickness`` times that. Colours vary smoothly with
    position; opacities are ``logit(opacity)``; SH coefficients of degree >= 1 are small and
    seeded.

    Args:
        vertices: [V, 3] mesh vertices.
        faces: [F, 3] triangle indices.
        num: number of Gaussians N.
        seed: sampling seed.
        sh_degree: SH degree of ``features_rest`` (0..3).
        opacity: opacity of every Gaussian, in (0, 1).
        thickness: normal scale relative to the in-plane scale.
    """
    import trimesh

    mesh = trimesh.Trimesh(
        np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False
    )
    points, face_idx = trimesh.sample.sample_surface(mesh, num, seed=seed)
    tri = mesh.vertices[mesh.faces[face_idx]]  # [N, 3, 3]
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)
    longest = e[np.arange(num), np.argmax(np.linalg.norm(e, axis=2), 1)]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.clip(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300, None)
    x_axis = longest / np.clip(np.linalg.norm(longest, axis=1, keepdims=True), 1e-300, None)
    y_axis = np.cross(normal, x_axis)
    rot = np.stack([x_axis, y_axis, normal], 2)  # columns are the Gaussian's axes
    quats = rotmat_to_quat(torch.from_numpy(rot)).numpy()

    spacing = math.sqrt(max(float(mesh.area), 1e-300) / num)
    scales = np.log(np.tile([spacing, spacing, thickness * spacing], (num, 1)))
    lo, hi = points.min(0), points.max(0)
    rgb = (points - lo) / np.clip(hi - lo, 1e-12, None)
    sh_c0 = 0.28209479177387814
    features_dc = (rgb - 0.5) / sh_c0
    k = (sh_degree + 1) ** 2
    rng = np.random.default_rng(seed)
    features_rest = 0.05 * rng.standard_normal((num, k - 1, 3))
    opac = np.full((num, 1), math.log(opacity / (1.0 - opacity)))
    return splats_from_numpy(points, quats, scales, opac, features_dc, features_rest)


def load_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a mesh file as ``trimesh.load`` reads it (scenes concatenated)."""
    import trimesh

    loaded = trimesh.load(str(path))
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_mesh() if hasattr(loaded, "to_mesh") else loaded.dump(concatenate=True)
    return np.asarray(loaded.vertices), np.asarray(loaded.faces)
