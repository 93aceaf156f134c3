"""The built-in procedural example, no downloads: a textured chair of Gaussians in a small scene, a
target mesh.

- `make_procedural_splats`: flat anisotropic Gaussians on the surface of a chair made of boxes
  (seat, back, four legs), oriented along the surface, with a checkerboard colour in features_dc
  and small random SH rest coefficients.
- `make_procedural_scene`: the chair standing on a floor, with a wall and a crate, each textured;
  which Gaussians belong to which part, and an oriented box around the chair.
- `make_procedural_target_mesh`: the same chair with a taller back, longer legs and a wider seat.
- `write_views_dataset`: a small nerfstudio dataset of point-splat renders of Gaussians (the source
  run itself is written by `cagegs_ns.ns.example_run`).

Frame: y up, the chair centred on the origin, about 1.4 units tall, its feet on the floor.
Importing this module does not import nerfstudio.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cagegs_ns.cameras import focal_from_fov, framing_distance, look_at
from cagegs_ns.ops.quaternion import rotmat_to_quat
from cagegs_ns.types import GAUSS_PARAM_NAMES, Splats

SH_C0 = 0.28209479177387814

__all__ = [
    "PART_CLUTTER",
    "PART_FLOOR",
    "PART_OBJECT",
    "ChairShape",
    "OrientedBoxParams",
    "ProceduralScene",
    "make_procedural_scene",
    "make_procedural_splats",
    "make_procedural_target_mesh",
    "render_point_splat",
    "rpy_matrix",
    "write_views_dataset",
]


@dataclass(frozen=True)
class ChairShape:
    """Dimensions of the procedural chair (all lengths in scene units; y up)."""

    seat_width: float = 0.9
    """Seat size along x and z."""
    seat_thickness: float = 0.1
    """Seat thickness along y."""
    leg_height: float = 0.4
    """Leg length below the seat."""
    leg_width: float = 0.1
    """Leg cross-section size."""
    back_height: float = 0.9
    """Backrest height above the seat."""
    back_thickness: float = 0.1
    """Backrest thickness along z."""

    def boxes(self) -> np.ndarray:
        """[B, 2, 3] boxes as (centre, half extents), centred so the whole chair's bbox is at the origin."""
        w, t, lh, lw = self.seat_width, self.seat_thickness, self.leg_height, self.leg_width
        bh, bt = self.back_height, self.back_thickness
        seat_y = lh + t / 2
        boxes = [
            ((0.0, seat_y, 0.0), (w / 2, t / 2, w / 2)),
            ((0.0, lh + t + bh / 2, -(w - bt) / 2), (w / 2, bh / 2, bt / 2)),
        ]
        off = (w - lw) / 2
        for sx in (-1, 1):
            for sz in (-1, 1):
                boxes.append(((sx * off, lh / 2, sz * off), (lw / 2, lh / 2, lw / 2)))
        arr = np.array(boxes, dtype=np.float64)
        arr[:, 0, 1] -= (lh + t + bh) / 2  # centre vertically
        return arr


TARGET_SHAPE = ChairShape(seat_width=1.05, leg_height=0.55, back_height=1.4)
"""The default target: taller back, longer legs, wider seat."""


def _box_faces(boxes: np.ndarray, skip: tuple[tuple[int, float], ...] = ()):
    """The 6B faces of boxes: box index, normal axis, normal sign and area per face ([6B] each).

    Faces whose (axis, sign) is in ``skip`` get zero area (e.g. ``((1, -1.0),)``: no bottom faces).
    """
    half = boxes[:, 1]
    b_idx, axis, sign = np.meshgrid(np.arange(len(boxes)), np.arange(3), np.array([-1.0, 1.0]), indexing="ij")
    b_idx, axis, sign = b_idx.ravel(), axis.ravel(), sign.ravel()  # one row per face [6B]
    area = 4.0 * half[b_idx, (axis + 1) % 3] * half[b_idx, (axis + 2) % 3]
    for ax, sg in skip:
        area = np.where((axis == ax) & (sign == sg), 0.0, area)
    return b_idx, axis, sign, area


def _sample_box_surfaces(
    boxes: np.ndarray, n: int, rng: np.random.Generator, skip: tuple[tuple[int, float], ...] = ()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform samples on the surfaces of boxes (faces listed in ``skip`` left out, see `_box_faces`).

    Returns:
        points [N, 3], normal axis [N] (0..2), normal sign [N] (+-1).
    """
    centre, half = boxes[:, 0], boxes[:, 1]  # [B, 3]
    b_idx, axis, sign, area = _box_faces(boxes, skip)
    ax_b, ax_c = (axis + 1) % 3, (axis + 2) % 3
    face = rng.choice(len(area), size=n, p=area / area.sum())
    bi, a, s, ab, ac = b_idx[face], axis[face], sign[face], ax_b[face], ax_c[face]
    rows = np.arange(n)
    pts = centre[bi].copy()
    pts[rows, a] += s * half[bi, a]
    pts[rows, ab] += rng.uniform(-1, 1, n) * half[bi, ab]
    pts[rows, ac] += rng.uniform(-1, 1, n) * half[bi, ac]
    return pts, a, s


CHAIR_COLOURS = ((0.80, 0.22, 0.15), (0.95, 0.88, 0.70))
"""The chair's two checkerboard colours (red, cream)."""


def _checker_rgb(
    pts: np.ndarray,
    rng: np.random.Generator,
    cell: float = 0.15,
    colours: tuple[tuple[float, float, float], tuple[float, float, float]] = CHAIR_COLOURS,
    stripe_axis: int = 1,
) -> np.ndarray:
    """[N, 3] checkerboard colours (two colours plus a stripe tint along one axis) in [0, 1]."""
    parity = np.floor(pts / cell).astype(np.int64).sum(axis=1) % 2
    rgb = np.where(parity[:, None] == 1, np.array(colours[0]), np.array(colours[1]))
    stripe = 0.08 * np.sin(pts[:, stripe_axis : stripe_axis + 1] * 40.0)
    return np.clip(rgb + stripe + rng.normal(0, 0.02, rgb.shape), 0.02, 0.98)


def make_procedural_splats(
    n: int = 2000,
    sh_degree: int = 3,
    seed: int = 0,
    shape: ChairShape | None = None,
) -> Splats:
    """Flat, textured Gaussians on the surface of a procedural chair.

    Each Gaussian lies in the surface: its third local axis is the surface normal, with a scale 10x
    smaller than the two in-plane scales (which are about the sample spacing), and it is spun by a
    random angle about the normal. Colour is a 3D checkerboard; SH rest coefficients are small random
    values.

    Args:
        n: number of Gaussians N.
        sh_degree: 0..3.
        seed: random seed.
        shape: chair dimensions (default `ChairShape()`).

    Returns:
        Splats, float32 (quats wxyz unit, log scales, logit opacities, features_rest [N, K-1, 3]).
    """
    if not 0 <= sh_degree <= 3:
        raise ValueError(f"sh_degree must be in 0..3, got {sh_degree}")
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    rng = np.random.default_rng(seed)
    return _box_surface_gaussians((shape or ChairShape()).boxes(), n, sh_degree, rng)


def _box_surface_gaussians(
    boxes: np.ndarray,
    n: int,
    sh_degree: int,
    rng: np.random.Generator,
    skip: tuple[tuple[int, float], ...] = (),
    cell: float = 0.15,
    colours: tuple[tuple[float, float, float], tuple[float, float, float]] = CHAIR_COLOURS,
    stripe_axis: int = 1,
) -> Splats:
    """N flat textured Gaussians on the faces of boxes ([B, 2, 3] centre, half extents); see
    `make_procedural_splats`. ``skip`` leaves faces out (see `_box_faces`)."""
    pts, axis, sign = _sample_box_surfaces(boxes, n, rng, skip)
    rows = np.arange(n)
    normal = np.zeros((n, 3))
    normal[rows, axis] = sign
    t1 = np.zeros((n, 3))
    t1[rows, (axis + 1) % 3] = 1.0
    t2 = np.cross(normal, t1)
    theta = rng.uniform(0, 2 * np.pi, (n, 1))
    u1 = np.cos(theta) * t1 + np.sin(theta) * t2
    u2 = np.cross(normal, u1)
    rot = np.stack([u1, u2, normal], axis=2)  # columns: local axes
    spacing = math.sqrt(float(_box_faces(boxes, skip)[3].sum()) / n)
    tangent = spacing * rng.uniform(0.5, 0.9, (n, 2))
    scales = np.log(np.concatenate([tangent, tangent[:, :1] * 0.1], axis=1))
    rgb = _checker_rgb(pts, rng, cell, colours, stripe_axis)
    opacity = rng.uniform(0.6, 0.95, (n, 1))
    k = (sh_degree + 1) ** 2
    rest = rng.normal(0.0, 0.02, (n, k - 1, 3))

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    return Splats(
        means=t(pts),
        quats=rotmat_to_quat(torch.from_numpy(rot)).float(),
        scales=t(scales),
        opacities=t(np.log(opacity / (1 - opacity))),
        features_dc=t((rgb - 0.5) / SH_C0),
        features_rest=t(rest),
    )


def make_procedural_target_mesh(shape: ChairShape | None = None):
    """The target of the example: the procedural chair with a taller back, longer legs, wider seat.

    Args:
        shape: chair dimensions (default `TARGET_SHAPE`).

    Returns:
        A `trimesh.Trimesh`: the boxes of the chair concatenated (each box a closed, outward mesh),
        in the same frame as `make_procedural_splats`.
    """
    import trimesh

    parts = []
    for centre, half in (shape or TARGET_SHAPE).boxes():
        box = trimesh.creation.box(extents=2 * half)
        box.apply_translation(centre)
        parts.append(box)
    return trimesh.util.concatenate(parts)


# --------------------------------------------------------------------------------------------------
# a scene: the chair on a floor, with a wall and a crate
# --------------------------------------------------------------------------------------------------

PART_OBJECT, PART_FLOOR, PART_CLUTTER = 0, 1, 2
"""Labels of `ProceduralScene.part`: the object (the chair), the floor it stands on, other things."""


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """[3, 3] rotation of roll, pitch, yaw in radians: Rz(yaw) Ry(pitch) Rx(roll), as nerfstudio's
    ``OrientedBox.from_params`` builds it (viser's ``SO3.from_rpy_radians``)."""
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class OrientedBoxParams:
    """An oriented box in the parameters of nerfstudio's ``OrientedBox.from_params`` (and of
    ``ns-export``'s ``--obb-center --obb-rotation --obb-scale``)."""

    center: tuple[float, float, float]
    """Centre of the box (world frame)."""
    rotation: tuple[float, float, float]
    """Roll, pitch, yaw in radians (see `rpy_matrix`)."""
    scale: tuple[float, float, float]
    """Full side lengths along the box's own axes."""

    def within(self, points: np.ndarray | torch.Tensor) -> np.ndarray:
        """[P] bool: points strictly inside the box (as ``OrientedBox.within``)."""
        pts = np.asarray(points.detach().cpu() if isinstance(points, torch.Tensor) else points, np.float64)
        local = (pts - np.asarray(self.center)) @ rpy_matrix(self.rotation)  # R^T (p - c), as rows
        return (np.abs(local) < np.asarray(self.scale) / 2).all(axis=1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min xyz, max xyz) of the box's axis-aligned bounding box in the world frame."""
        half = np.abs(rpy_matrix(self.rotation)) @ (np.asarray(self.scale) / 2)
        return np.asarray(self.center) - half, np.asarray(self.center) + half


@dataclass
class ProceduralScene:
    """The built-in scene: a textured chair standing on a floor, with a wall and a crate.

    Every part is made of flat splatfacto Gaussians on its surfaces. The floor is the plane
    y = `floor_height` (y up); the chair stands on it with its feet.
    """

    splats: Splats
    """All Gaussians: the chair first, then the floor, the wall and the crate."""
    part: np.ndarray
    """[N] int8 label per Gaussian: `PART_OBJECT`, `PART_FLOOR` or `PART_CLUTTER`."""
    object_box: OrientedBoxParams
    """An oriented box around the chair that also holds a thin slice of the floor under it (as a box
    drawn around an object in ``ns-viewer`` would)."""
    floor_height: float
    """y of the floor's top surface."""

    @property
    def object_mask(self) -> np.ndarray:
        """[N] bool: Gaussians of the chair."""
        return self.part == PART_OBJECT

    @property
    def floor_mask(self) -> np.ndarray:
        """[N] bool: Gaussians of the floor."""
        return self.part == PART_FLOOR

    @property
    def clutter_mask(self) -> np.ndarray:
        """[N] bool: Gaussians of the wall and the crate."""
        return self.part == PART_CLUTTER

    def crop_box(self, clearance: float = 0.01) -> tuple[float, float, float, float, float, float]:
        """An axis-aligned ``--crop-box`` (xmin ymin zmin xmax ymax zmax) around the chair: the object
        box's bounds with its floor slice cut off (its bottom ``clearance`` above the floor), so
        that it selects chair Gaussians only."""
        lo, hi = self.object_box.bounds()
        lo = lo.copy()
        lo[1] = max(lo[1], self.floor_height + clearance)
        return (*(float(v) for v in lo), *(float(v) for v in hi))


def make_procedural_scene(
    n: int = 24_000,
    sh_degree: int = 3,
    seed: int = 0,
    shape: ChairShape | None = None,
) -> ProceduralScene:
    """The procedural chair (`make_procedural_splats`) on a floor, with a wall behind it and a crate
    beside it, each textured differently.

    The chair gets half of the Gaussians, the floor a quarter, the wall and the crate an eighth
    each. The floor has Gaussians on its top surface only and the crate none on its bottom, as a
    capture sees them.

    Args:
        n: total number of Gaussians N (at least 8).
        sh_degree: 0..3.
        seed: random seed.
        shape: chair dimensions (default `ChairShape()`).

    Returns:
        The scene (float32 Gaussians in the chair's frame: y up, the chair's bbox centred on the
        origin, its feet on the floor).
    """
    if n < 8:
        raise ValueError(f"a scene needs at least 8 Gaussians, got {n}")
    shape = shape or ChairShape()
    n_obj, n_floor, n_wall = n // 2, n // 4, n // 8
    n_crate = n - n_obj - n_floor - n_wall
    chair = make_procedural_splats(n_obj, sh_degree, seed, shape)
    boxes = shape.boxes()
    lo = (boxes[:, 0] - boxes[:, 1]).min(axis=0)
    hi = (boxes[:, 0] + boxes[:, 1]).max(axis=0)
    floor_y = float(lo[1])
    size = float((hi - lo).max())
    rng = np.random.default_rng([seed, 1])
    floor = np.array([[(0.0, floor_y - 0.05, 0.0), (1.5 * size, 0.05, 1.5 * size)]])
    wall = np.array([[(0.0, floor_y + 0.65 * size, -1.15 * size), (1.5 * size, 0.65 * size, 0.05)]])
    crate_half = 0.2 * size
    crate = np.array([[(0.95 * size, floor_y + crate_half, 0.45 * size), (crate_half,) * 3]])
    parts = [
        chair,
        _box_surface_gaussians(
            floor, n_floor, sh_degree, rng, skip=_ALL_BUT_TOP, cell=0.3, colours=_FLOOR_COLOURS, stripe_axis=0
        ),
        _box_surface_gaussians(wall, n_wall, sh_degree, rng, cell=0.25, colours=_WALL_COLOURS),
        _box_surface_gaussians(
            crate, n_crate, sh_degree, rng, skip=((1, -1.0),), cell=0.1, colours=_CRATE_COLOURS, stripe_axis=0
        ),
    ]
    splats = Splats(**{name: torch.cat([getattr(p, name) for p in parts]) for name in GAUSS_PARAM_NAMES})
    part = np.concatenate(
        [np.full(n_obj, PART_OBJECT), np.full(n_floor, PART_FLOOR), np.full(n_wall + n_crate, PART_CLUTTER)]
    ).astype(np.int8)
    margin = 0.06 * size
    box_lo = np.array([lo[0] - margin, floor_y - 0.5 * margin, lo[2] - margin])
    box_hi = hi + margin
    box = OrientedBoxParams(
        center=tuple(round(float(v), 4) for v in (box_lo + box_hi) / 2),
        rotation=(0.0, 0.0, 0.0),
        scale=tuple(round(float(v), 4) for v in box_hi - box_lo),
    )
    return ProceduralScene(splats=splats, part=part, object_box=box, floor_height=floor_y)


_ALL_BUT_TOP = ((0, -1.0), (0, 1.0), (1, -1.0), (2, -1.0), (2, 1.0))
_FLOOR_COLOURS = ((0.35, 0.40, 0.50), (0.62, 0.66, 0.72))
_WALL_COLOURS = ((0.55, 0.70, 0.55), (0.80, 0.88, 0.78))
_CRATE_COLOURS = ((0.50, 0.33, 0.16), (0.72, 0.52, 0.30))


# --------------------------------------------------------------------------------------------------
# a tiny dataset of point-splat renders
# --------------------------------------------------------------------------------------------------


def render_point_splat(
    splats: Splats,
    c2w: np.ndarray,
    focal: float,
    size: int,
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    radius_px: int = 1,
) -> np.ndarray:
    """A CPU z-buffered point render of the Gaussians' degree-0 colours (a preview, not a splat render).

    Args:
        splats: N Gaussians.
        c2w: [4, 4] camera-to-world, OpenGL convention.
        focal: focal length in pixels (square pixels, principal point at the centre).
        size: image width = height in pixels.
        background: RGB in [0, 1].
        radius_px: each point covers a (2r+1)^2 pixel square.

    Returns:
        [size, size, 3] uint8 image.
    """
    x = splats.means.detach().cpu().double().numpy()
    rgb = np.clip(splats.features_dc.detach().cpu().double().numpy() * SH_C0 + 0.5, 0, 1)
    w2c = np.linalg.inv(c2w)
    pc = x @ w2c[:3, :3].T + w2c[:3, 3]
    depth = -pc[:, 2]
    ok = depth > 1e-6
    u = size / 2 + focal * pc[ok, 0] / depth[ok]
    v = size / 2 - focal * pc[ok, 1] / depth[ok]
    d, col = depth[ok], rgb[ok]
    offs = np.arange(-radius_px, radius_px + 1)
    du, dv = np.meshgrid(offs, offs, indexing="ij")
    pu = (np.floor(u)[:, None] + du.ravel()[None]).ravel().astype(np.int64)
    pv = (np.floor(v)[:, None] + dv.ravel()[None]).ravel().astype(np.int64)
    rep = du.size
    dd, cc = np.repeat(d, rep), np.repeat(col, rep, axis=0)
    inside = (pu >= 0) & (pu < size) & (pv >= 0) & (pv < size)
    pix = pv[inside] * size + pu[inside]
    dd, cc = dd[inside], cc[inside]
    order = np.lexsort((dd, pix))  # by pixel, nearest first
    pix, cc = pix[order], cc[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    img = np.tile(np.asarray(background, dtype=np.float64), (size * size, 1))
    img[pix[first]] = cc[first]
    return (img.reshape(size, size, 3) * 255 + 0.5).astype(np.uint8)


def write_views_dataset(
    data_dir: str | os.PathLike,
    splats: Splats,
    n_views: int = 8,
    size: int = 64,
    fov_deg: float = 50.0,
    elevation_deg: float = 20.0,
) -> Path:
    """Write a nerfstudio-format dataset of `n_views` point-splat renders around the Gaussians.

    Cameras sit on a circle around the bbox centre (y up), looking at it, far enough to see the whole
    bbox. transforms.json uses the nerfstudio/OpenGL camera convention, has no `ply_file_path`, and
    its frames are in the Gaussians' frame (use orientation_method="none", center_method="none",
    auto_scale_poses=False to keep that frame in nerfstudio).

    Args:
        data_dir: dataset folder to create (images/ and transforms.json).
        splats: N Gaussians to render.
        n_views: number of views (at least 2: nerfstudio splits off eval images).
        size: image width = height in pixels.
        fov_deg: field of view.
        elevation_deg: camera elevation above the horizontal plane.

    Returns:
        The transforms.json path.
    """
    from PIL import Image

    if n_views < 2:
        raise ValueError(
            f"n_views must be at least 2 (nerfstudio needs train and eval images), got {n_views}"
        )
    data_dir = Path(data_dir)
    (data_dir / "images").mkdir(parents=True, exist_ok=True)
    x = splats.means.detach().cpu().double().numpy()
    lo, hi = (x.min(axis=0), x.max(axis=0)) if len(x) else (np.zeros(3), np.zeros(3))
    centre = (lo + hi) / 2
    radius_obj = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    focal = focal_from_fov(fov_deg, size)
    dist = framing_distance(radius_obj, fov_deg, margin=1.1)
    elev = math.radians(elevation_deg)
    frames = []
    for i in range(n_views):
        az = 2 * math.pi * i / n_views
        eye = centre + dist * np.array(
            [math.cos(elev) * math.sin(az), math.sin(elev), math.cos(elev) * math.cos(az)]
        )
        c2w = look_at(eye, centre, (0.0, 1.0, 0.0))
        img = render_point_splat(splats, c2w, focal, size)
        name = f"images/frame_{i:05d}.png"
        Image.fromarray(img).save(data_dir / name)
        frames.append({"file_path": name, "transform_matrix": c2w.tolist()})
    meta = {
        "camera_model": "OPENCV",
        "fl_x": focal,
        "fl_y": focal,
        "cx": size / 2,
        "cy": size / 2,
        "w": size,
        "h": size,
        "frames": frames,
    }
    path = data_dir / "transforms.json"
    path.write_text(json.dumps(meta, indent=2))
    return path
