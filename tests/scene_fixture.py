"""A small procedural scene for the selection tests: an object standing on a floor, a wall and a
crate beside it (y up). The object is a rounded block whose base sits on the floor at y = 0."""

from __future__ import annotations

import math

import numpy as np
import torch

from cagegs_ns.types import Splats


def _quat_from_normal(n: np.ndarray) -> np.ndarray:
    """wxyz quaternions turning +z onto the normals (flat Gaussians lie in the surface)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(np.broadcast_to(z, n.shape), n)
    s = np.linalg.norm(axis, axis=1)
    c = n @ z
    ang = np.arctan2(s, c)
    axis = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], np.array([1.0, 0, 0]))
    return np.concatenate([np.cos(ang / 2)[:, None], axis * np.sin(ang / 2)[:, None]], 1)


def _plane(rng, n, origin, u, v, normal, size_u, size_v):
    a = rng.uniform(-0.5, 0.5, (n, 1)) * size_u
    b = rng.uniform(-0.5, 0.5, (n, 1)) * size_v
    pts = origin + a * u + b * v
    return pts, np.broadcast_to(normal, pts.shape).copy()


def _cube_surface(rng, n, centre, half):
    faces = rng.integers(0, 6, n)
    pts = rng.uniform(-1, 1, (n, 3))
    normals = np.zeros((n, 3))
    axis = faces // 2
    sign = np.where(faces % 2 == 0, 1.0, -1.0)
    pts[np.arange(n), axis] = sign
    normals[np.arange(n), axis] = sign
    return centre + pts * half, normals


def make_scene(seed: int = 0, sh_degree: int = 1):
    """The scene and the object's box.

    Returns:
        (splats, labels, box) — labels: [N] int (0 floor, 1 object, 2 wall, 3 crate); box: dict with
        ``center``, ``rotation`` (roll pitch yaw, radians) and ``scale`` of an oriented box holding
        the object and the floor under it (turned 20° about the up axis y).
    """
    rng = np.random.default_rng(seed)
    ex, ey, ez = np.eye(3)
    floor, floor_n = _plane(rng, 12000, np.zeros(3), ex, ez, ey, 3.0, 3.0)
    floor[:, 1] += rng.normal(0, 0.001, len(floor))
    wall, wall_n = _plane(rng, 3000, np.array([0.0, 0.75, -1.4]), ex, ey, ez, 3.0, 1.5)
    crate, crate_n = _cube_surface(rng, 2500, np.array([1.0, 0.2, 0.3]), np.array([0.2, 0.2, 0.2]))
    # The object: a squashed sphere sitting on the floor (radius 0.3 wide, 0.25 tall half-height).
    dirs = rng.normal(size=(6000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = np.array([0.3, 0.25, 0.22])
    obj = dirs * radii + np.array([0.0, 0.25, 0.0])
    obj_n = dirs / radii
    obj_n /= np.linalg.norm(obj_n, axis=1, keepdims=True)
    # A few floaters in the box above the object.
    pts = np.concatenate([floor, obj, wall, crate])
    normals = np.concatenate([floor_n, obj_n, wall_n, crate_n])
    labels = np.concatenate(
        [np.zeros(len(floor)), np.ones(len(obj)), np.full(len(wall), 2), np.full(len(crate), 3)]
    ).astype(np.int64)
    n = len(pts)
    quats = _quat_from_normal(normals)
    scales = np.log(np.concatenate([np.full((n, 2), 0.012), np.full((n, 1), 0.002)], 1))
    k = (sh_degree + 1) ** 2 - 1
    splats = Splats(
        means=torch.tensor(pts, dtype=torch.float32),
        quats=torch.tensor(quats, dtype=torch.float32),
        scales=torch.tensor(scales, dtype=torch.float32),
        opacities=torch.full((n, 1), 2.0),
        features_dc=torch.tensor(rng.uniform(-1, 1, (n, 3)), dtype=torch.float32),
        features_rest=torch.tensor(rng.normal(0, 0.1, (n, k, 3)), dtype=torch.float32),
    )
    box = {"center": (0.0, 0.25, 0.0), "rotation": (0.0, math.radians(20.0), 0.0), "scale": (0.9, 0.7, 0.9)}
    return splats, torch.from_numpy(labels), box
