"""Texture fidelity against exact ground truth: textured meshes and splats deformed by the same cage map.

Stages (``benchmarks/gpu/fidelity.sh`` runs them in order):

    dataset   render a textured mesh (unlit, moderngl over EGL) from N views on a sphere into a
              nerfstudio dataset (RGBA PNGs + transforms.json, OPENCV cameras, OpenGL c2w), in the
              mesh's normalised frame (bbox centre at 0, largest half-extent 1). The mesh is a file
              (glTF/GLB/OBJ with textures) or ``procedural:box``, a box with a high-frequency texture;
    (ns-train splatfacto on that dataset, frame kept: --orientation-method none ...)
    evaluate  fit the 162-vertex cage around the splat and the mesh; for each deformation (affine,
              mild, strong, sharp, squash) move the cage's vertices by a known map, apply the same mean
              value coordinate map to the (refined) mesh's vertices and deform the splat with each
              method (ours: exact J + SH rotation; the paper's sampled J; ours without SH rotation;
              position-only; bounding-box scaling; optionally ours with stretched Gaussians split
              first). Deformed mesh and deformed splats are rendered from the same held-out
              cameras and compared in the object mask (PSNR, SSIM, LPIPS when real weights exist);
              the undeformed splat against the undeformed mesh is the ceiling. The result checks
              itself: invalid when a row beats the ceiling by more than 1 dB or the affine row
              (exact for ours) misses it by more than 0.5 dB; the source not converged when it
              trained fewer steps than planned, too few at full resolution, or scores below a floor
              at training views. Writes a JSON, a Markdown table and an error-map figure per object
              (``--grids``: a picture grid per deformation too).

Usage:
    python benchmarks/gpu/fidelity.py dataset --mesh truck.glb --out DATA [--views 150 --size 512]
    python benchmarks/gpu/fidelity.py evaluate --data DATA --ceiling RUN/config.yml --out OUT_DIR
    python benchmarks/gpu/fidelity.py evaluate --data DATA --reference-splats 20000 --out OUT_DIR

``--reference-splats N`` stands in for a trained run with N small Gaussians sampled on the mesh
surface, and renders with a plain PyTorch rasteriser when no GPU is present, so that every stage
runs on a CPU (Mesa's llvmpipe gives EGL) at small sizes. The splats' deformations call the
package's own deformation (``cagegs_ns.ops.deform.deform_splats``), the code path of
``ns-cage-deform --source-cage A --deformed-cage B``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from cagegs_ns.cage.known_map import known_cage_map  # noqa: E402
from cagegs_ns.cameras import CameraSet, framing_distance, orbit_cameras, write_transforms  # noqa: E402
from cagegs_ns.eval.mesh_render import (  # noqa: E402
    MeshPart,
    MeshRenderer,
    TexturedMesh,
    composite,
    load_textured_mesh,
    refine_mesh,
    to_straight_u8,
)
from cagegs_ns.types import Cage, Splats  # noqa: E402

BENCH_FILE = "bench.json"
TRAIN_OFFSET, TEST_OFFSET = 0.5, 0.0
"""Orbit offsets of the training and held-out views (disjoint, interleaved spirals)."""
PROCEDURAL = "procedural:"
OBJECT_MASK_GROW = 3
"""Pixels, at 512² (scaled with the image width elsewhere), by which the mesh's coverage is grown
into the object mask: a disc of that radius, so that the mask covers the same part of the object at
every image size (counts splats spilling over its edges, not floaters elsewhere)."""
MASK_REFERENCE_WIDTH = 512
CEILING_FLOOR_DB = 25.0
"""A source whose train-view ceiling (PSNR in the object mask) is below this has not converged."""
INVALID_MARGIN_DB = 1.0
"""A deformed row more than this above the ceiling marks the object's result invalid."""
FULL_RESOLUTION_SHARE = 0.25
"""A source that trained fewer than this share of its steps at full resolution has not converged."""
AFFINE_TOLERANCE_DB = 0.5
"""Under the affine cage map our deformation is exact: its row must be within this of the ceiling."""
CAGE_VERTS = 162
"""Vertices of the icosphere cage (its faces are small enough for a hinge to bend sharply)."""
SH_C0 = 0.28209479177387814

# --------------------------------------------------------------------------------------------------
# meshes
# --------------------------------------------------------------------------------------------------


def pattern_texture(size: int = 1024, cells: int = 8, seed: int = 0) -> np.ndarray:
    """A high-frequency RGBA texture tile: a checkerboard of random saturated colours with dark
    lines (1/6 of a cell) and a diagonal hatching (bands of 1/5 of a cell) in every other cell."""
    rng = np.random.default_rng(seed)
    palette = rng.uniform(0.15, 1.0, size=(cells, cells, 3))
    palette[(np.add.outer(np.arange(cells), np.arange(cells)) % 2) == 1] *= 0.35
    idx = (np.arange(size) * cells) // size
    img = palette[idx[:, None], idx[None, :]]
    cell = size // cells
    y, x = np.mgrid[0:size, 0:size]
    lines = ((x % cell) < max(1, cell // 6)) | ((y % cell) < max(1, cell // 6))
    hatch = (((x + y) // max(1, cell // 5)) % 2 == 0) & ((idx[y] + idx[x]) % 2 == 0)
    img = np.where(hatch[..., None], img * 0.55, img)
    img = np.where(lines[..., None], 0.05, img)
    rgba = np.concatenate([img, np.ones((size, size, 1))], -1)
    return (np.clip(rgba, 0, 1) * 255 + 0.5).astype(np.uint8)


def procedural_box(
    extents: tuple[float, float, float] = (2.0, 0.8, 0.6), res: int = 48, tile: float = 0.5
) -> TexturedMesh:
    """A box made of six gridded faces textured with :func:`pattern_texture`, repeated every ``tile``
    units of length in both directions (the same texel size on every face)."""
    ext = np.asarray(extents, dtype=np.float64) / 2
    tex = pattern_texture()
    parts = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        for sign in (-1.0, 1.0):
            na = max(2, int(round(res * ext[a] / ext.max())))
            nb = max(2, int(round(res * ext[b] / ext.max())))
            u, v = np.meshgrid(np.linspace(0, 1, na + 1), np.linspace(0, 1, nb + 1), indexing="ij")
            verts = np.zeros((u.size, 3))
            verts[:, axis] = sign * ext[axis]
            verts[:, a] = (u.reshape(-1) * 2 - 1) * ext[a]
            verts[:, b] = (v.reshape(-1) * 2 - 1) * ext[b]
            ii = np.arange((na + 1) * (nb + 1)).reshape(na + 1, nb + 1)
            q = np.stack([ii[:-1, :-1], ii[1:, :-1], ii[1:, 1:], ii[:-1, 1:]], -1).reshape(-1, 4)
            faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
            uv = np.stack([u.reshape(-1) * 2 * ext[a], v.reshape(-1) * 2 * ext[b]], 1) / tile
            parts.append(MeshPart(verts, faces, np.ones((len(verts), 4)), uv.astype(np.float32), tex))
    return TexturedMesh(parts)


def load_mesh_spec(spec: str, texture: str | None = None) -> TexturedMesh:
    """A mesh file (with its textures, or ``texture`` for parts with UVs), or ``procedural:box``."""
    if spec.startswith(PROCEDURAL):
        name = spec[len(PROCEDURAL) :]
        if name != "box":
            raise ValueError(f"unknown procedural mesh {name!r} (known: box)")
        return procedural_box()
    return load_textured_mesh(spec, texture)


def prepare_mesh(meta: dict) -> TexturedMesh:
    """The benchmark mesh of a bench.json: loaded, normalised with the stored centre/scale, refined."""
    mesh = load_mesh_spec(meta["mesh"], meta.get("texture"))
    center, scale = np.asarray(meta["center"], dtype=np.float64), float(meta["scale"])
    mesh = mesh.map_verts(lambda v: (v - center) * scale)
    return refine_mesh(mesh, float(meta["max_edge"]), int(meta.get("max_faces", 4_000_000)))


def train_cameras_of(meta: dict) -> CameraSet:
    """The training cameras of a bench.json (orbit around the mesh's bounding sphere)."""
    dist = framing_distance(float(meta["radius"]), float(meta["fov"]), margin=1.05)
    return orbit_cameras(
        int(meta["views"]), np.zeros(3), dist, float(meta["fov"]), int(meta["size"]),
        min_elevation_deg=float(meta["min_elevation"]), max_elevation_deg=float(meta["max_elevation"]),
        offset=TRAIN_OFFSET,
    )  # fmt: skip


def write_dataset(
    out: Path,
    mesh_path: Path | str,
    texture: Path | None = None,
    views: int = 100,
    size: int = 400,
    fov: float = 40.0,
    ssaa: int = 2,
    max_edge: float = 0.03,
    min_elevation: float = -20.0,
    max_elevation: float = 75.0,
) -> dict:
    """Render the mesh into a nerfstudio dataset; returns the bench.json dict written beside it."""
    from PIL import Image

    spec = str(mesh_path)
    raw = load_mesh_spec(spec, str(texture) if texture is not None else None)
    lo, hi = raw.bounds()
    center = 0.5 * (lo + hi)
    scale = 1.0 / float(0.5 * (hi - lo).max())
    meta = {
        "mesh": spec if spec.startswith(PROCEDURAL) else str(Path(spec).resolve()),
        "texture": str(Path(texture).resolve()) if texture is not None else None,
        "center": center.tolist(),
        "scale": scale,
        "max_edge": max_edge,
        "views": views,
        "size": size,
        "fov": fov,
        "ssaa": ssaa,
        "min_elevation": min_elevation,
        "max_elevation": max_elevation,
        "shading": "unlit (texture x material colour)",
    }
    mesh = prepare_mesh(meta)
    nlo, nhi = mesh.bounds()
    meta["radius"] = float(np.linalg.norm(np.maximum(np.abs(nlo), np.abs(nhi))))
    meta["faces"] = [raw.num_faces, mesh.num_faces]
    cams = train_cameras_of(meta)
    out.mkdir(parents=True, exist_ok=True)
    (out / "images").mkdir(exist_ok=True)
    renderer = MeshRenderer(ssaa=ssaa)
    meta["renderer"] = renderer.info.get("GL_RENDERER", "?")
    names = []
    t0 = time.perf_counter()
    for start in range(0, len(cams), 16):
        idx = list(range(start, min(len(cams), start + 16)))
        for i, img in zip(idx, renderer.render(mesh, cams.subset(idx)), strict=True):
            name = f"images/frame_{i:05d}.png"
            Image.fromarray(to_straight_u8(img)).save(out / name)
            names.append(name)
    renderer.release()
    meta["render_seconds"] = time.perf_counter() - t0
    write_transforms(out, cams, names, extra={"cagegs_fidelity": "rendered by benchmarks/gpu/fidelity.py"})
    (out / BENCH_FILE).write_text(json.dumps(meta, indent=1))
    return meta


# --------------------------------------------------------------------------------------------------
# the known cage maps
# --------------------------------------------------------------------------------------------------


def _normalised(verts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
    v = verts.to(torch.float64)
    lo, hi = v.amin(0), v.amax(0)
    c, h = 0.5 * (lo + hi), float(0.5 * (hi - lo).max())
    return (v - c) / h, c, h


def twist_map(
    verts: torch.Tensor, axis: int = 0, up: int = 1, stretch: float = 2.0, twist_deg: float = 60.0
) -> torch.Tensor:
    """Stretch by ``stretch`` along ``axis`` and twist about it by ``twist_deg`` from end to end.

    The twist angle grows linearly along the axis, θ(x̂) = twist·x̂_axis / (x̂_max − x̂_min), so the
    cage's two ends turn by ±twist/2 about the axis.
    """
    if axis == up:
        raise ValueError("axis and up must differ")
    side = 3 - axis - up
    x, c, h = _normalised(verts)
    span = float(x[:, axis].max() - x[:, axis].min())
    theta = math.radians(twist_deg) * x[:, axis] / span
    y = x.clone()
    y[:, axis] = stretch * x[:, axis]
    y[:, up] = torch.cos(theta) * x[:, up] - torch.sin(theta) * x[:, side]
    y[:, side] = torch.sin(theta) * x[:, up] + torch.cos(theta) * x[:, side]
    return y * h + c


def hinge_map(
    verts: torch.Tensor, axis: int = 0, up: int = 1, angle_deg: float = 90.0, at: float = 0.0
) -> torch.Tensor:
    """A sharp bend: the cage vertices beyond ``at`` along ``axis`` turn by ``angle_deg`` towards
    ``up`` about the side axis through the hinge (x̂_axis = at, x̂_up = top of the cage); the others
    stay. The map of the points between the two cage rings next to the hinge changes quickly there
    (the cage faces that span the hinge)."""
    if axis == up:
        raise ValueError("axis and up must differ")
    x, c, h = _normalised(verts)
    pivot = torch.zeros(3, dtype=torch.float64)
    pivot[axis], pivot[up] = at, float(x[:, up].max())
    a = math.radians(angle_deg)
    d = x - pivot
    y = x.clone()
    turn = x[:, axis] > at
    y[turn, axis] = pivot[axis] + math.cos(a) * d[turn, axis] - math.sin(a) * d[turn, up]
    y[turn, up] = pivot[up] + math.sin(a) * d[turn, axis] + math.cos(a) * d[turn, up]
    return y * h + c


def squash_map(
    verts: torch.Tensor, axis: int = 0, up: int = 1, low: float = 0.4, high: float = 1.0, widen: float = 1.5
) -> torch.Tensor:
    """A non-uniform squash: ``up`` scaled from ``low`` at one end of ``axis`` to ``high`` at the
    other, and the side axis widened by up to ``widen`` where the squash is strongest."""
    if axis == up:
        raise ValueError("axis and up must differ")
    side = 3 - axis - up
    x, c, h = _normalised(verts)
    lo, hi = float(x[:, axis].min()), float(x[:, axis].max())
    t = (x[:, axis] - lo) / (hi - lo)
    s = low + (high - low) * t
    y = x.clone()
    y[:, up] = x[:, up] * s
    y[:, side] = x[:, side] * (1.0 + (widen - 1.0) * (1.0 - t))
    return y * h + c


def affine_map(
    verts: torch.Tensor,
    axis: int = 0,
    up: int = 1,
    angle_deg: float = 30.0,
    scale: tuple[float, float, float] = (1.0, 0.8, 1.3),
) -> torch.Tensor:
    """An affine map about the cage's centre: scale by ``scale`` along (``axis``, ``up``, side), then
    turn by ``angle_deg`` about ``up``.

    Mean value coordinates reproduce affine maps, so the map of every point inside the cage is this
    affine map and its Jacobian the same matrix A everywhere: J Σ Jᵀ, and hence our covariance
    update, is exact, and a deformed splat matches the deformed mesh as well as the source matches
    the source mesh (the known answer: the row equals the ceiling). The default scales the two
    shorter axes only, which leaves the bounding sphere, and so the cameras' framing, nearly as it was.
    """
    if axis == up:
        raise ValueError("axis and up must differ")
    side = 3 - axis - up
    x, c, h = _normalised(verts)
    y = x.clone()
    y[:, axis], y[:, up], y[:, side] = scale[0] * x[:, axis], scale[1] * x[:, up], scale[2] * x[:, side]
    a = math.radians(angle_deg)
    z = y.clone()  # about up: side -> axis turns by +angle
    z[:, side] = math.cos(a) * y[:, side] - math.sin(a) * y[:, axis]
    z[:, axis] = math.sin(a) * y[:, side] + math.cos(a) * y[:, axis]
    return z * h + c


DEFORMATIONS: dict[str, tuple[str, Callable[..., torch.Tensor], dict]] = {
    "affine": ("affine: height x0.8, width x1.3, turned 30 deg about up (exact: row = ceiling)", affine_map,
               {"angle_deg": 30.0, "scale": (1.0, 0.8, 1.3)}),
    "mild": ("stretch 1.3, bend 0.3, taper 0.25", known_cage_map, {"stretch": 1.3, "bend": 0.3, "taper": 0.25}),
    "strong": ("stretch 2x along the length with a 60 deg twist", twist_map, {"stretch": 2.0, "twist_deg": 60.0}),
    "sharp": ("sharp 90 deg bend at the middle (hinge)", hinge_map, {"angle_deg": 90.0, "at": 0.0}),
    "squash": ("non-uniform squash: height x0.4..1.0, width x1.5..1.0", squash_map,
               {"low": 0.4, "high": 1.0, "widen": 1.5}),
}  # fmt: skip
"""name -> (description, map of cage vertices, its parameters)."""


def fit_cage(points: torch.Tensor, margin: float = 0.1) -> Cage:
    """The icosphere template fitted around points (stretched to their bounding-box aspect)."""
    from cagegs_ns.cage.template import fit_template, icosphere

    return fit_template(icosphere(CAGE_VERTS), points, margin=margin, anisotropic=True, min_aspect=0.35)


def make_cages(
    config: Path, data: Path, out: Path, margin: float = 0.1, axis: int = 0, up: int = 1, **map_kwargs: float
) -> tuple[Cage, Cage]:
    """Fit the template around the splat's opaque centres and the mesh (run frame); deform it by
    :func:`known_cage_map`; write both cages and the map's parameters."""
    from cagegs_ns.cameras import points_to_run_frame
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.mesh import write_obj

    meta = json.loads((data / BENCH_FILE).read_text())
    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config))
    mesh_verts = torch.from_numpy(points_to_run_frame(prepare_mesh(meta).all_verts(), config))
    cage_s = fit_template_around(splats, mesh_verts, margin)
    cage_d = Cage(known_cage_map(cage_s.verts, axis, up, **map_kwargs), cage_s.faces)
    out.mkdir(parents=True, exist_ok=True)
    write_obj(out / "source_cage.obj", cage_s.verts, cage_s.faces)
    write_obj(out / "deformed_cage.obj", cage_d.verts, cage_d.faces)
    (out / "cage_map.json").write_text(
        json.dumps(
            {"axis": axis, "up": up, "margin": margin, **map_kwargs, "source_run": str(config)}, indent=1
        )
    )
    return cage_s, cage_d


def fit_template_around(splats: Splats, mesh_verts: torch.Tensor, margin: float = 0.1) -> Cage:
    """The cage around the splat's opaque centres (most distant 0.5 % dropped) and the mesh."""
    keep = (torch.sigmoid(splats.opacities[:, 0]) > 0.3) & torch.isfinite(splats.means).all(1)
    pts = splats.means[keep].double()
    if len(pts) == 0:
        raise ValueError("no opaque Gaussians to fit a cage around")
    med = pts.median(0).values
    r = (pts - med).norm(dim=1)
    core = pts[r <= torch.quantile(r, 0.995)]
    stride = max(1, len(mesh_verts) // 50_000)
    return fit_cage(torch.cat([core, mesh_verts[::stride].double()]), margin)


def mvc_weights(points: np.ndarray, cage_s: Cage, device: str = "cpu") -> torch.Tensor:
    """[P, V] mean value coordinates φ of points in the source cage (float64, on ``device``)."""
    from cagegs_ns.ops.mvc import default_chunk_elements, mean_value_coordinates_chunked

    dev = torch.device(device)
    p = torch.from_numpy(np.asarray(points, dtype=np.float64)).to(dev)
    phi, _ = mean_value_coordinates_chunked(
        p, cage_s.verts.to(dev), cage_s.faces.to(dev), chunk_elements=default_chunk_elements(dev)
    )
    return phi


def mvc_map(
    points: np.ndarray, cage_s: Cage, cage_d: Cage, device: str = "cpu", phi: torch.Tensor | None = None
) -> np.ndarray:
    """Map points through the cage pair with mean value coordinates: x' = φ(x)·C_d (float64);
    ``phi`` (:func:`mvc_weights` of the same points) saves computing φ again for another C_d."""
    phi = mvc_weights(points, cage_s, device) if phi is None else phi
    return (phi @ cage_d.verts.to(phi.device, torch.float64)).cpu().numpy()


# --------------------------------------------------------------------------------------------------
# splats: the stand-in source, the optional split, rendering
# --------------------------------------------------------------------------------------------------


def _sample_texture(part: MeshPart, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """[P, 3] colours (texture × vertex colour, nearest texel) at barycentric points of faces."""
    tri = part.faces[face]
    col = np.einsum("pk,pkc->pc", bary, part.colors[tri][..., :3])
    if part.uv is None:
        return col
    uv = np.einsum("pk,pkc->pc", bary, part.uv[tri])
    h, w = part.texture.shape[:2]
    px = np.clip((np.mod(uv[:, 0], 1.0) * w).astype(int), 0, w - 1)
    py = np.clip(((1.0 - np.mod(uv[:, 1], 1.0)) * h).astype(int), 0, h - 1)
    return col * part.texture[py, px, :3] / 255.0


def mesh_splats(mesh: TexturedMesh, num: int, seed: int = 0, sh_degree: int = 3) -> Splats:
    """N flat Gaussians sampled on the mesh surface (area-weighted), coloured by its texture.

    Each lies in its triangle's plane, two axes of the mean spacing and a thin normal axis; the
    stand-in for a trained splat in CPU dry runs.
    """
    from cagegs_ns.ops.covariance import rotmat_to_quat

    rng = np.random.default_rng(seed)
    areas = []
    for p in mesh.parts:
        t = p.verts[p.faces]
        areas.append(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1))
    total = float(sum(a.sum() for a in areas))
    spacing = math.sqrt(total / num)
    means, cols, frames = [], [], []
    for p, a in zip(mesh.parts, areas, strict=True):
        k = int(round(num * a.sum() / total))
        if k == 0:
            continue
        face = rng.choice(len(a), size=k, p=a / a.sum())
        r1, r2 = rng.random(k), rng.random(k)
        s = np.sqrt(r1)
        bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
        t = p.verts[p.faces[face]]
        means.append(np.einsum("pk,pkc->pc", bary, t))
        cols.append(_sample_texture(p, face, bary))
        e1 = t[:, 1] - t[:, 0]
        n = np.cross(e1, t[:, 2] - t[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True) + 1e-30
        frames.append(np.stack([e1, np.cross(n, e1), n], 2))  # columns: tangent, bitangent, normal
    means_t = torch.from_numpy(np.concatenate(means)).float()
    m = len(means_t)
    quats = rotmat_to_quat(torch.from_numpy(np.concatenate(frames))).float()
    scales = torch.log(torch.tensor([0.7 * spacing, 0.7 * spacing, 0.05 * spacing])).expand(m, 3).clone()
    dc = (torch.from_numpy(np.concatenate(cols)).float() - 0.5) / SH_C0
    rest = torch.zeros(m, (sh_degree + 1) ** 2 - 1, 3)
    return Splats(means_t, quats, scales, torch.full((m, 1), 4.0), dc, rest)


def split_stretched(splats: Splats, cage_s: Cage, cage_d: Cage, ratio: float) -> tuple[Splats, int]:
    """Split each Gaussian whose axis the cage map stretches by more than ``ratio`` (GSDeformer-style).

    The stretch of axis k is |J·R·e_k| at the centre (J the exact cage Jacobian). The most stretched
    axis of each such Gaussian is split into two children at μ ± s_k/2 along it, with s_k·√3/2, which
    keeps the parent's second moment; each child is then deformed with its own Jacobian.

    Returns:
        (the Gaussians with the split ones replaced by their children, number split).
    """
    from cagegs_ns.ops.covariance import quat_to_rotmat
    from cagegs_ns.ops.deform import DeformSettings, compute_deformation

    field_ = compute_deformation(splats.means, cage_s, cage_d, DeformSettings())
    rot = quat_to_rotmat(torch.nn.functional.normalize(splats.quats.double(), dim=-1))
    stretch = (field_.jacobian.to(rot) @ rot).norm(dim=1)  # [N, 3]: stretch of each local axis
    best, k = stretch.max(dim=1)
    sel = best > ratio
    if not bool(sel.any()):
        return splats, 0
    idx = sel.nonzero()[:, 0]
    s = torch.exp(splats.scales[idx].double())
    ks = k[idx]
    axis_dir = rot[idx].gather(2, ks.view(-1, 1, 1).expand(-1, 3, 1))[..., 0]  # [M, 3] world axis k
    sk = s.gather(1, ks.view(-1, 1))
    off = (0.5 * sk) * axis_dir
    new_scales = s.clone()
    new_scales.scatter_(1, ks.view(-1, 1), sk * math.sqrt(3.0) / 2.0)
    parent = splats.index(idx)
    dtype = splats.means.dtype
    child = parent.replace(scales=torch.log(new_scales).to(dtype))
    a = child.replace(means=(parent.means.double() + off).to(dtype))
    b = child.replace(means=(parent.means.double() - off).to(dtype))
    rest = splats.index((~sel).nonzero()[:, 0])
    merged = {
        name: torch.cat([getattr(rest, name), getattr(a, name), getattr(b, name)]) for name in rest.as_dict()
    }
    return Splats(**merged), int(sel.sum())


def _camera_matrices(cameras: CameraSet, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(viewmats [C, 4, 4] world → OpenCV camera, Ks [C, 3, 3]) as splatfacto builds them."""
    c2w = torch.from_numpy(cameras.c2w).to(device, torch.float32).clone()
    c2w[:, :3, 1:3] *= -1  # OpenGL (y up, looking along −z) → OpenCV (y down, looking along +z)
    viewmats = torch.linalg.inv(c2w)
    k = torch.tensor(
        [[cameras.fx, 0.0, cameras.cx], [0.0, cameras.fy, cameras.cy], [0.0, 0.0, 1.0]],
        dtype=torch.float32,
        device=device,
    )
    return viewmats, k.expand(len(cameras), 3, 3).contiguous()


def _reference_rasterize(
    means, quats, scales, opacities, coeffs, viewmat, k, width, height, eps2d=0.3, tile=16, chunk=4096,
    antialiased=False,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """gsplat's 'classic' (or, with ``antialiased``, 'antialiased') rasterisation of one camera in plain
    PyTorch (CPU dry runs and tests).

    The image is drawn in tiles of ``tile``² pixels; each tile blends, front to back in chunks of
    ``chunk``, only the Gaussians whose ellipse of visible alpha (opacity·exp(−m/2) ≥ 1/255, the
    cut-off below which a Gaussian adds nothing) overlaps it, so memory stays at tile² × chunk
    whatever the image size and the image equals the one blended from every Gaussian.

    Returns: rgb [H, W, 3] (not composited), alpha [H, W].
    """
    from cagegs_ns.ops.covariance import quat_to_rotmat
    from cagegs_ns.ops.sh import sh_basis

    f64 = torch.float64
    rot = quat_to_rotmat(torch.nn.functional.normalize(quats.to(f64), dim=-1))
    s = scales.to(f64)
    vm = viewmat.to(f64)
    pc = means.to(f64) @ vm[:3, :3].T + vm[:3, 3]
    ok = (pc[:, 2] > 0.01) & (opacities.to(f64) >= 1.0 / 255.0)
    pc, rot, s = pc[ok], rot[ok], s[ok]
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    jac = torch.zeros(len(z), 2, 3, dtype=f64)
    jac[:, 0, 0], jac[:, 0, 2] = fx / z, -fx * x / z**2
    jac[:, 1, 1], jac[:, 1, 2] = fy / z, -fy * y / z**2
    m3 = vm[:3, :3] @ rot
    cov_c = m3 @ torch.diag_embed(s * s) @ m3.transpose(1, 2)
    cov2 = jac @ cov_c @ jac.transpose(1, 2) + eps2d * torch.eye(2, dtype=f64)
    opac = opacities[ok].to(f64)
    if antialiased:  # gsplat's compensation: det of the footprint before the filter over after it
        det_blur = torch.linalg.det(cov2)
        opac = opac * torch.sqrt(
            torch.clamp_min(torch.linalg.det(cov2 - eps2d * torch.eye(2, dtype=f64)) / det_blur, 0.0)
        )
    prec = torch.linalg.inv(cov2)
    mu2 = torch.stack([fx * x / z + cx, fy * y / z + cy], 1)
    campos = -vm[:3, :3].T @ vm[:3, 3]
    dirs = means.to(f64)[ok] - campos
    degree = math.isqrt(coeffs.shape[1]) - 1
    color = torch.clamp_min((sh_basis(dirs, degree)[..., None] * coeffs[ok].to(f64)).sum(1) + 0.5, 0.0)
    # the ellipse where alpha >= 1/255: Mahalanobis m <= 2 ln(255 o); its bounding box
    mmax = 2.0 * torch.log(255.0 * opac)
    half = torch.sqrt(mmax[:, None] * torch.stack([cov2[:, 0, 0], cov2[:, 1, 1]], 1))
    lo, hi = mu2 - half, mu2 + half
    order = torch.argsort(z)
    mu2, prec, color, opac, lo, hi = (t[order] for t in (mu2, prec, color, opac, lo, hi))
    rgb = torch.zeros(height, width, 3, dtype=f64)
    trans_img = torch.ones(height, width, dtype=f64)
    for y0 in range(0, height, tile):
        for x0 in range(0, width, tile):
            y1, x1 = min(height, y0 + tile), min(width, x0 + tile)
            hit = (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
            idx = hit.nonzero()[:, 0]
            if len(idx) == 0:
                continue
            jj, ii = torch.meshgrid(
                torch.arange(x0, x1, dtype=f64) + 0.5, torch.arange(y0, y1, dtype=f64) + 0.5, indexing="xy"
            )
            pix = torch.stack([jj.reshape(-1), ii.reshape(-1)], 1)
            acc = torch.zeros(len(pix), 3, dtype=f64)
            trans = torch.ones(len(pix), dtype=f64)
            for start in range(0, len(idx), chunk):
                sl = idx[start : start + chunk]
                d = pix[:, None, :] - mu2[None, sl]
                p = prec[sl]
                m = (d[..., 0] ** 2 * p[None, :, 0, 0] + 2 * d[..., 0] * d[..., 1] * p[None, :, 0, 1]
                     + d[..., 1] ** 2 * p[None, :, 1, 1])  # fmt: skip
                a = torch.clamp(opac[None, sl] * torch.exp(-0.5 * m), max=0.999)
                a = torch.where(a < 1.0 / 255.0, torch.zeros_like(a), a)
                t = trans[:, None] * torch.cumprod(
                    torch.cat([torch.ones_like(a[:, :1]), 1 - a[:, :-1]], 1), 1
                )
                acc += ((a * t)[..., None] * color[None, sl]).sum(1)
                trans = trans * torch.prod(1 - a, 1)
            rgb[y0:y1, x0:x1] = acc.view(y1 - y0, x1 - x0, 3)
            trans_img[y0:y1, x0:x1] = trans.view(y1 - y0, x1 - x0)
    return rgb.float(), (1 - trans_img).float()


@torch.no_grad()
def render_splats(
    splats: Splats,
    cameras: CameraSet,
    background: tuple[float, float, float],
    device: torch.device,
    mode: str = "classic",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render Gaussians from every camera as splatfacto does (gsplat, full SH degree) in gsplat's
    rasterize_mode ``mode``: ``classic`` (splatfacto's default) or ``antialiased`` (Mip-Splatting's 2D
    filter, which scales each Gaussian's opacity by sqrt(det Σ₂ / det(Σ₂ + εI))).

    On CUDA this is gsplat's rasteriser with splatfacto's arguments; elsewhere a plain PyTorch
    version of the same maths.

    Returns:
        rgb [C, H, W, 3] composited on ``background`` (CPU), accumulation [C, H, W] (CPU).
    """
    g = splats.to(device=device, dtype=torch.float32)
    coeffs = torch.cat([g.features_dc[:, None, :], g.features_rest], 1)
    quats, scales = g.quats, torch.exp(g.scales)
    opac = torch.sigmoid(g.opacities[:, 0])
    viewmats, ks = _camera_matrices(cameras, device)
    bg = torch.tensor(background, dtype=torch.float32)
    rgbs, accs = [], []
    for i in range(len(cameras)):
        if device.type == "cuda":
            from gsplat import rasterization

            render, alpha, _ = rasterization(
                means=g.means, quats=quats, scales=scales, opacities=opac, colors=coeffs,
                viewmats=viewmats[i : i + 1], Ks=ks[i : i + 1], width=cameras.width, height=cameras.height,
                packed=False, near_plane=0.01, far_plane=1e10, render_mode="RGB", sh_degree=g.sh_degree,
                sparse_grad=False, absgrad=False, rasterize_mode=mode,
            )  # fmt: skip
            rgb, a = render[0].float().cpu(), alpha[0, ..., 0].float().cpu()
        else:
            rgb, a = _reference_rasterize(
                g.means, quats, scales, opac, coeffs, viewmats[i], ks[i], cameras.width, cameras.height,
                antialiased=mode == "antialiased",
            )  # fmt: skip
        rgbs.append(torch.clamp(rgb + (1 - a[..., None]) * bg, 0.0, 1.0))
        accs.append(a)
    return torch.stack(rgbs), torch.stack(accs)


# --------------------------------------------------------------------------------------------------
# metrics and pictures
# --------------------------------------------------------------------------------------------------


def eval_cameras(
    meshes: list[TexturedMesh], num: int, fov: float, size: int, distance: float | None = None
) -> CameraSet:
    """Held-out cameras around the union of the meshes' bounding boxes, framing all of them (or at
    ``distance`` from its centre)."""
    lo = np.min([m.bounds()[0] for m in meshes], axis=0)
    hi = np.max([m.bounds()[1] for m in meshes], axis=0)
    center = 0.5 * (lo + hi)
    if distance is None:
        radius = float(max(np.linalg.norm(m.all_verts() - center, axis=1).max() for m in meshes))
        distance = framing_distance(radius, fov, margin=1.05)
    return orbit_cameras(
        num, center, distance, fov, size, min_elevation_deg=-20.0, max_elevation_deg=75.0, offset=TEST_OFFSET
    )


def camera_distance(cameras: CameraSet, center: np.ndarray) -> float:
    """Distance of the first camera from ``center`` (an orbit's cameras share it)."""
    return float(np.linalg.norm(cameras.c2w[0, :3, 3] - np.asarray(center, dtype=np.float64)))


def mask_grow_pixels(width: int, grow: float = OBJECT_MASK_GROW) -> float:
    """The object mask's growth radius in pixels at ``width``: ``grow`` at 512², in proportion elsewhere."""
    return grow * width / MASK_REFERENCE_WIDTH


def object_mask(gt_rgba: np.ndarray, grow: float | None = None) -> torch.Tensor:
    """[C, H, W] bool: pixels the mesh covers (alpha > 0.01), grown by a disc of ``grow`` pixels
    (default :func:`mask_grow_pixels`: the same part of the image, so of the object, at every size)."""
    from scipy.ndimage import distance_transform_edt

    cover = gt_rgba[..., 3] > 0.01
    r = mask_grow_pixels(cover.shape[-1]) if grow is None else float(grow)
    if r <= 0:
        return torch.from_numpy(cover)
    # distance of each pixel centre to the nearest covered pixel centre, per image
    dist = np.stack([distance_transform_edt(~c) if c.any() else np.full(c.shape, np.inf) for c in cover])
    return torch.from_numpy(dist <= r + 1e-9)


def union_mask(gt_rgba: np.ndarray, acc: torch.Tensor) -> torch.Tensor:
    """[C, H, W] bool: pixels the mesh covers or the splat covers (opacity > 0.01)."""
    return torch.from_numpy(gt_rgba[..., 3] > 0.01) | (acc > 0.01)


def drop_outside(splats: Splats, cage: Cage) -> tuple[Splats, int]:
    """The Gaussians whose centres lie inside the cage (MVC weight sum > 0), and how many were dropped:
    floaters far from the object, which no deformation method is meant to place."""
    from cagegs_ns.ops.mvc import mean_value_coordinates_chunked

    _, wsum = mean_value_coordinates_chunked(splats.means.double(), cage.verts, cage.faces)
    keep = wsum > 0
    return splats.index(keep.nonzero()[:, 0]), int((~keep).sum())


def masked_ssim(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[C] SSIM (11-tap Gaussian window, σ 1.5) averaged over the masked pixels of each image."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    _, full = structural_similarity_index_measure(
        pred.permute(0, 3, 1, 2).double(), gt.permute(0, 3, 1, 2).double(), data_range=1.0,
        reduction="none", return_full_image=True,
    )  # fmt: skip
    smap = full.mean(1)  # [C, H, W]
    m = mask.to(smap.dtype)
    return (smap * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1)


def image_metrics(
    pred: torch.Tensor,
    acc: torch.Tensor,
    gt_rgba: np.ndarray,
    background: tuple[float, float, float],
    lpips=None,
) -> dict:
    """PSNR and SSIM over the image, in the object mask (:func:`object_mask`) and in the union of mesh
    and splat coverage (:func:`union_mask`), LPIPS; means over views.

    Args:
        pred: [C, H, W, 3] renders in [0, 1], composited on ``background``.
        acc: [C, H, W] render opacity.
        gt_rgba: [C, H, W, 4] premultiplied ground truth (:class:`MeshRenderer`).
        background: RGB of the background.
        lpips: a :class:`cagegs_ns.eval.metrics.Lpips` or None.
    """
    from cagegs_ns.eval.metrics import psnr, ssim

    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    gt = torch.from_numpy(composite(gt_rgba, background)).float().to(dev)
    mask = object_mask(gt_rgba).to(dev)
    union = union_mask(gt_rgba, acc).to(dev)
    pred = pred.to(dev)
    p = psnr(pred, gt)
    po = psnr(pred, gt, mask=mask)
    return {
        "psnr": float(p.mean()),
        "psnr_object": float(po.mean()),
        "psnr_union": float(psnr(pred, gt, mask=union).mean()),
        "ssim": float(ssim(pred, gt).mean()),
        "ssim_object": float(masked_ssim(pred, gt, mask).mean()),
        "lpips": float(lpips(pred, gt).mean()) if lpips is not None else None,
        "psnr_object_per_view": [round(float(v), 3) for v in po],
    }


def gpu_slug() -> str:
    """A short name of the GPU for file names (h100, h200, ...; cpu without one)."""
    if not torch.cuda.is_available():
        return "cpu"
    name = torch.cuda.get_device_name(0).lower()
    for key in ("h200", "h100", "a100", "l40s", "a6000", "4090", "3090"):
        if key in name:
            return key
    return "".join(ch if ch.isalnum() else "_" for ch in name).strip("_")


def check_lines(obj: dict) -> list[str]:
    """The object's checks as Markdown lines: validity, the source's convergence, the affine row,
    the framing and finer-ground-truth diagnostics per deformation."""
    ch = obj.get("checks")
    if not ch:
        return ["Checks: not run (a result file of an older version)."]
    src, bound = ch["source"], ch["bound"]
    out = []
    if bound["valid"]:
        out.append(f"- **Valid**: no deformed row above the ceiling by more than {INVALID_MARGIN_DB:g} dB.")
    else:
        out.append("- **INVALID**: " + "; ".join(bound["reasons"]) + ".")
    if src["converged"]:
        out.append(f"- Source converged: train-view ceiling {src['train_view_ceiling_db']:.2f} dB "
                   f"(floor {src['floor_db']:g} dB).")  # fmt: skip
    else:
        out.append("- **Source not converged**: " + "; ".join(src["reasons"]) + ".")
    if bound.get("affine_minus_ceiling_db") is not None:
        out.append(f"- Affine map (exact for ours): ours − ceiling = {bound['affine_minus_ceiling_db']:+.2f} dB "
                   f"(must be within ±{AFFINE_TOLERANCE_DB:g}).")  # fmt: skip
    diag = []
    for dname, d in obj["deformations"].items():
        bits = []
        if "ceiling_at_this_framing" in d:
            bits.append(f"ceiling at its framing {d['ceiling_at_this_framing']['psnr_object']:.2f} dB "
                        f"(cameras ×{d['camera_distance_ratio']:g} as far)")  # fmt: skip
        if "finer_ground_truth" in d:
            f = d["finer_ground_truth"]
            bits.append(
                f"ours against a finer mesh {f['ours_psnr_object']:.2f} dB ({f['ours_change_db']:+.2f})"
            )
        if bits:
            diag.append(f"{dname}: " + ", ".join(bits))
    if diag:
        out.append("- Diagnostics: " + "; ".join(diag) + ".")
    return out


def write_markdown(results: dict, path: Path) -> str:
    """The results as Markdown tables, one per object (also returned)."""

    def f(v, fmt):
        return "—" if v is None else format(v, fmt)

    lines = [f"### Texture fidelity against exact ground truth ({results['device']})", ""]
    if "valid" in results:
        lines += [
            (
                "All objects valid."
                if results["valid"]
                else "**INVALID RESULT**: a deformed row beats its "
                f"ceiling by more than {INVALID_MARGIN_DB:g} dB, or the affine row misses it (see below)."
            ),
            "",
        ]
    for obj in results["objects"]:
        src = obj["source"]
        lines += [
            f"**{obj['name']}** ({Path(obj['mesh']).name}): {src['description']}; {obj['test_views']} held-out "
            f"views at {obj['size']}², {results['background']} background; ceiling (undeformed splat vs "
            f"undeformed mesh): PSNR {obj['ceiling']['psnr_object']:.2f} dB, SSIM "
            f"{obj['ceiling']['ssim_object']:.4f} in the object mask.",
            "",
            *check_lines(obj),
            "",
            "| deformation | method | PSNR (object) ↑ | SSIM (object) ↑ | PSNR (union) ↑ | PSNR ↑ | LPIPS ↓ |",
            "|---|---|---:|---:|---:|---:|---:|",
        ]
        for dname, dres in obj["deformations"].items():
            for row in dres["rows"]:
                lines.append(
                    f"| {dname} | {row['label']} | {row['psnr_object']:.2f} | {row['ssim_object']:.4f} | "
                    f"{f(row.get('psnr_union'), '.2f')} | {row['psnr']:.2f} | {f(row['lpips'], '.4f')} |"
                )
        lines.append("")
    if results.get("lpips_unavailable"):
        lines += [f"LPIPS: {results['lpips_unavailable']}", ""]
    text = "\n".join(lines)
    path.write_text(text)
    return text


def error_panel(title: str, rows: list[dict], gt: np.ndarray, renders: dict[str, np.ndarray]) -> dict:
    """One row of :func:`error_png`: the view where ours scores lowest, its ground truth and the
    renders of ours and position-only there (other views are dropped)."""
    by = {r["method"]: r for r in rows}
    key = "ours" if "ours" in by else rows[0]["method"]
    v = int(np.argmin(by[key]["psnr_object_per_view"]))
    shown = {k: renders[k][v] for k in ("ours", "position") if k in renders}
    scores = {k: (by[k]["psnr_object"], by[k]["psnr_object_per_view"][v]) for k in shown}
    return {"title": title, "view": v, "gt": gt[v], "renders": shown, "scores": scores}


def error_png(path: Path, name: str, panels: list[dict]) -> None:
    """Where the pixels differ: per deformation (and the ceiling) one row, at the view where ours
    scores lowest: ground truth, ours, |ours − ground truth|, position-only and its error (mean
    absolute error over RGB, 0 … 0.5)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = 5
    fig, axes = plt.subplots(len(panels), ncol, figsize=(2.4 * ncol, 2.5 * len(panels)), squeeze=False)
    for r, pan in enumerate(panels):
        gt = np.clip(pan["gt"], 0, 1)
        cells = [("ground truth", gt, None)]
        for key, label in (("ours", "ours"), ("position", "position-only")):
            if key in pan["renders"]:
                img = np.clip(pan["renders"][key], 0, 1)
                mean, here = pan["scores"][key]
                cells += [(f"{label}: {here:.1f} dB here, {mean:.1f} mean", img, None),
                          (f"|{label} − truth|", np.abs(img - gt).mean(-1), "inferno")]  # fmt: skip
        for c in range(ncol):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c < len(cells):
                label, img, cmap = cells[c]
                ax.imshow(img, cmap=cmap, vmin=0 if cmap else None, vmax=0.5 if cmap else None)
                ax.set_title(label, fontsize=7)
            else:
                ax.axis("off")
        axes[r][0].set_ylabel(f"{pan['title'][:34]}\nview {pan['view']}", fontsize=7)
    fig.suptitle(
        f"{name}: where the pixels differ (the lowest-scoring view of ours per deformation)", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _crop_box(ref: np.ndarray, frac: int = 5) -> tuple[int, int, int]:
    fg = np.abs(ref - ref[0, 0]).sum(-1) > 0.02  # pixels that differ from the corner's background
    ys, xs = np.nonzero(fg) if fg.any() else np.nonzero(np.ones(ref.shape[:2], dtype=bool))
    cy, cx = int(np.median(ys)), int(np.median(xs))
    half = max(8, ref.shape[0] // (2 * frac))
    y0 = int(np.clip(cy - half, 0, ref.shape[0] - 2 * half))
    x0 = int(np.clip(cx - half, 0, ref.shape[1] - 2 * half))
    return y0, x0, half


def comparison_png(
    path: Path,
    gt: list[np.ndarray],
    columns: list[tuple[str, np.ndarray]],
    views: list[int],
    title: str | None = None,
    error_of: int | None = 0,
) -> None:
    """A grid: per view a row of images (ground truth, then each method), a row of zooms on the
    texture and, when ``error_of`` is set, a row of absolute-error maps of every method.

    Args:
        path: PNG file.
        gt: per-view ground truth images [H, W, 3].
        columns: (label, [V, H, W, 3] renders) per method.
        views: the view indices shown.
        title: figure title.
        error_of: unused index kept for callers that pass it; error maps are drawn for every method.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [("ground truth (mesh)", np.stack(gt))] + columns
    per_view = 3 if error_of is not None else 2
    nrow, ncol = per_view * len(views), len(cols)
    fig, axes = plt.subplots(nrow, ncol, figsize=(2.3 * ncol, 2.3 * nrow), squeeze=False)
    for r, v in enumerate(views):
        ref = np.asarray(cols[0][1][v])
        y0, x0, half = _crop_box(ref)
        for c, (label, imgs) in enumerate(cols):
            img = np.clip(np.asarray(imgs[v]), 0, 1)
            row0 = per_view * r
            axes[row0][c].imshow(img)
            axes[row0 + 1][c].imshow(img[y0 : y0 + 2 * half, x0 : x0 + 2 * half], interpolation="nearest")
            if error_of is not None:
                err = np.abs(img - ref).mean(-1)
                axes[row0 + 2][c].imshow(err, cmap="inferno", vmin=0, vmax=0.5)
                if c == 0:
                    axes[row0 + 2][c].set_ylabel(f"view {v}, |error|")
            for k in range(per_view):
                axes[row0 + k][c].set_xticks([])
                axes[row0 + k][c].set_yticks([])
            if r == 0:
                axes[0][c].set_title(label, fontsize=8)
        axes[per_view * r][0].set_ylabel(f"view {v}")
        axes[per_view * r + 1][0].set_ylabel(f"view {v}, zoom")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------------

METHODS: dict[str, tuple[str, dict]] = {
    "ours": ("ours (exact J + SH)", {}),
    "sampled": ("paper (sampled J)", {"jacobian": "sampled"}),
    "no_sh": ("ours without SH rotation", {"rotate_sh": False}),
    "position": ("position-only", {"covariance": "keep", "rotate_sh": False}),
    "bbox": ("bbox scaling", {"mode": "bbox"}),
}
"""key -> (label, DeformSettings fields); ``split`` adds ours on the Gaussians split first."""


def _axes_of(mesh: TexturedMesh) -> tuple[int, int]:
    """(length axis, up axis): the bounding box's longest axis, and y (or z where y is the longest)."""
    lo, hi = mesh.bounds()
    axis = int(np.argmax(hi - lo))
    return axis, (1 if axis != 1 else 2)


def _load_source(args: argparse.Namespace, mesh: TexturedMesh) -> tuple[Splats, dict]:
    if args.reference_splats:
        splats = mesh_splats(mesh, args.reference_splats, seed=0)
        return splats, {
            "kind": "reference",
            "description": f"stand-in splat: {splats.num:,} flat Gaussians sampled on the mesh (no training)",
            "num_gaussians": splats.num,
        }
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    ckpt = find_latest_checkpoint(args.ceiling)
    _, splats, step = load_splatfacto_checkpoint(ckpt)
    info = {"kind": "splatfacto", "config": str(args.ceiling), "checkpoint": ckpt.name, "step": step}
    info.update(run_schedule(Path(args.ceiling)))
    info["train_steps"] = step + 1
    log = Path(args.ceiling).parent / "train_info.json"
    if log.is_file():
        info.update(json.loads(log.read_text()))
    info["num_gaussians"] = splats.num
    planned = info.get("planned_steps")
    of = f" of {planned:,} planned" if planned else ""
    info["description"] = f"splatfacto, {step + 1:,}{of} steps, {splats.num:,} Gaussians"
    return splats, info


def run_schedule(config: Path) -> dict:
    """The training schedule a splatfacto run's config.yml states: the planned steps and the step
    from which it trains at full resolution (splatfacto starts at 1/2^num_downscales of the image
    size and doubles it every resolution_schedule steps)."""
    import re

    text = config.read_text() if config.is_file() else ""

    def field_(name: str) -> int | None:
        m = re.search(rf"^\s*{name}: (\d+)\s*$", text, re.M)
        return int(m.group(1)) if m else None

    out = {"planned_steps": field_("max_num_iterations"), "resolution_schedule": field_("resolution_schedule"),
           "num_downscales": field_("num_downscales"), "stop_split_at": field_("stop_split_at")}  # fmt: skip
    mode = re.search(r"^\s*rasterize_mode: (\w+)\s*$", text, re.M)
    out["rasterize_mode"] = mode.group(1) if mode else None
    if out["resolution_schedule"] is not None and out["num_downscales"] is not None:
        out["full_resolution_step"] = out["resolution_schedule"] * out["num_downscales"]
    return {k: v for k, v in out.items() if v is not None}


def source_checks(source: dict, ceiling_train: dict, size: int, train_size: int, floor: float) -> dict:
    """Whether the source converged: it reached its planned steps, trained at full resolution, and its
    ceiling at training views reaches ``floor`` dB; and whether it is evaluated at its training size.

    Returns:
        {"converged": bool, "reasons": [sentences], "floor_db", "train_view_ceiling_db"}.
    """
    reasons = []
    reached, planned = source.get("train_steps"), source.get("planned_steps")
    if reached is not None and planned and reached < planned:
        why = " (stopped by the time limit)" if source.get("stopped_by_time_limit") else ""
        reasons.append(f"trained {reached:,} of {planned:,} planned steps{why}")
    full = source.get("full_resolution_step")
    if reached is not None and full is not None and reached - full < FULL_RESOLUTION_SHARE * reached:
        sched = source.get("resolution_schedule"), source.get("num_downscales")
        how = (
            f" (splatfacto's resolution_schedule {sched[0]:,} x num_downscales {sched[1]})"
            if None not in sched
            else ""
        )
        what = "never trained" if reached <= full else f"only {reached - full:,} steps"
        reasons.append(
            f"{what} at full resolution: {reached:,} steps, full resolution from step {full:,}{how}"
        )
    tv = float(ceiling_train["psnr_object"])
    if tv < floor:
        reasons.append(f"train-view ceiling {tv:.2f} dB is below the floor of {floor:g} dB")
    if size != train_size:
        reasons.append(f"evaluated at {size}² but trained at {train_size}²")
    return {"converged": not reasons, "reasons": reasons, "floor_db": floor, "train_view_ceiling_db": tv}


def bound_checks(ceiling_db: float, deformations: dict, margin: float, affine_tol: float) -> dict:
    """The result's validity: no deformed row above the ceiling by more than ``margin`` dB, and the
    affine row (exact for ours) within ``affine_tol`` dB of the ceiling.

    Returns:
        {"valid": bool, "reasons": [sentences], "rows_above_ceiling": [{deformation, method, excess_db}],
        "affine_minus_ceiling_db": float or None}.
    """
    above = [
        {"deformation": d, "method": r["method"], "excess_db": round(r["psnr_object"] - ceiling_db, 3)}
        for d, v in deformations.items()
        for r in v["rows"]
        if r["psnr_object"] > ceiling_db + margin
    ]
    reasons = [
        f"{a['deformation']} / {a['method']} is {a['excess_db']:.2f} dB above the ceiling (> {margin:g} dB)"
        for a in above
    ]
    aff = None
    ours = [r for r in deformations.get("affine", {}).get("rows", []) if r["method"] == "ours"]
    if ours:
        aff = round(ours[0]["psnr_object"] - ceiling_db, 3)
        if abs(aff) > affine_tol:
            reasons.append(
                f"the affine row (exact for ours) is {aff:+.2f} dB off the ceiling (> {affine_tol:g} dB)"
            )
    return {
        "valid": not reasons,
        "reasons": reasons,
        "rows_above_ceiling": above,
        "affine_minus_ceiling_db": aff,
    }


def evaluate(args: argparse.Namespace) -> dict:
    """Stage 'evaluate' (see the module docstring); writes JSON, Markdown and PNGs; returns the results."""
    from cagegs_ns.errors import CageGSError
    from cagegs_ns.eval.metrics import Lpips, lpips_status
    from cagegs_ns.ops.deform import DeformSettings, deform_splats

    if torch.cuda.is_available():
        device = torch.device("cuda")
    elif args.reference_splats:
        device = torch.device("cpu")
    else:
        raise CageGSError(
            "rendering the splats for the fidelity benchmark needs a CUDA GPU (gsplat rasterises on "
            "CUDA only); none is available (--reference-splats N runs a CPU dry run)"
        )
    t0 = time.perf_counter()
    meta = json.loads((args.data / BENCH_FILE).read_text())
    bg = (1.0, 1.0, 1.0) if args.background == "white" else (0.0, 0.0, 0.0)
    mesh = prepare_mesh(meta)
    if args.ceiling is not None and not args.reference_splats:
        from cagegs_ns.cameras import points_to_run_frame

        mesh = mesh.with_verts(points_to_run_frame(mesh.all_verts(), args.ceiling))
    splats, source = _load_source(args, mesh)
    # gsplat's rasterize_mode of every splat render: the source run's (classic, splatfacto's default,
    # or antialiased: Mip-Splatting's 2D filter), unless --rasterize-mode says otherwise
    mode = source["rasterize_mode"] = args.rasterize_mode or source.get("rasterize_mode") or "classic"
    axis, up = _axes_of(mesh)
    cage_s = fit_template_around(splats, torch.from_numpy(mesh.all_verts()), margin=0.1)
    if not args.keep_outside:
        splats, dropped = drop_outside(splats, cage_s)
        source["dropped_outside_cage"] = dropped
        source["description"] += f" ({dropped:,} outside the cage dropped)"
    size = args.size or int(meta["size"])
    renderer = MeshRenderer(ssaa=int(meta.get("ssaa", 2)))
    ok, why = lpips_status()
    lpips = Lpips(str(device)) if ok else None
    name = args.name or Path(meta["mesh"]).stem.replace(PROCEDURAL.rstrip(":"), "").strip(":_") or "mesh"
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    views = [0, args.test_views // 2] if args.test_views > 1 else [0]

    # the ceiling
    cams0 = eval_cameras([mesh], args.test_views, float(meta["fov"]), size)
    center0 = 0.5 * (mesh.bounds()[0] + mesh.bounds()[1])
    gt0 = renderer.render(mesh, cams0)
    rgb0, acc0 = render_splats(splats, cams0, bg, device, mode)
    ceiling = image_metrics(rgb0, acc0, gt0, bg, lpips)
    print(
        f"[{name}] ceiling: PSNR (object) {ceiling['psnr_object']:.2f} SSIM {ceiling['ssim_object']:.4f}",
        flush=True,
    )
    # the training views too: a low value here means the source, not the deformation, is the limit
    tcams = train_cameras_of(meta).subset(list(range(0, int(meta["views"]), max(1, int(meta["views"]) // 8))))
    tcams = CameraSet(tcams.c2w, tcams.fx * size / tcams.width, tcams.fy * size / tcams.width,
                      tcams.cx * size / tcams.width, tcams.cy * size / tcams.width, size, size)  # fmt: skip
    if args.ceiling is not None and not args.reference_splats:
        from cagegs_ns.cameras import to_run_frame

        tcams = to_run_frame(tcams, args.ceiling)
    tgt = renderer.render(mesh, tcams)
    trgb, tacc = render_splats(splats, tcams, bg, device, mode)
    ceiling_train = image_metrics(trgb, tacc, tgt, bg, None)
    ceiling_train.pop("psnr_object_per_view")
    del tgt, trgb, tacc
    checks = {"source": source_checks(source, ceiling_train, size, int(meta["size"]), args.ceiling_floor)}
    print(f"[{name}] train-view ceiling: PSNR (object) {ceiling_train['psnr_object']:.2f}; source "
          + ("converged" if checks["source"]["converged"] else "NOT converged: " + "; ".join(checks["source"]["reasons"])),
          flush=True)  # fmt: skip
    if args.grids:
        comparison_png(
            out / f"fidelity_{name}_ceiling.png", list(composite(gt0, bg)), [("undeformed splat", rgb0.numpy())],
            views, title=f"{name}: undeformed splat vs mesh (ceiling)",
        )  # fmt: skip
    panels = [error_panel("ceiling (undeformed splat vs mesh)", [{"method": "ours", **ceiling}],
                          composite(gt0, bg), {"ours": rgb0.numpy()})]  # fmt: skip
    fine = None
    if args.finer_edge > 0:
        fine = prepare_mesh({**meta, "max_edge": args.finer_edge})
        if args.ceiling is not None and not args.reference_splats:
            from cagegs_ns.cameras import points_to_run_frame

            fine = fine.with_verts(points_to_run_frame(fine.all_verts(), args.ceiling))

    methods = [m for m in args.methods if m in METHODS or m == "split"]
    phi_mesh = mvc_weights(mesh.all_verts(), cage_s, str(device))  # the same for every deformation
    phi_fine = mvc_weights(fine.all_verts(), cage_s, str(device)) if fine is not None else None
    deformations = {}
    for dname in args.deformations:
        desc, fn, params = DEFORMATIONS[dname]
        cage_d = Cage(fn(cage_s.verts, axis, up, **params), cage_s.faces)
        mesh_d = mesh.with_verts(mvc_map(mesh.all_verts(), cage_s, cage_d, phi=phi_mesh))
        cams = eval_cameras([mesh_d], args.test_views, float(meta["fov"]), size)
        gt = renderer.render(mesh_d, cams)
        rows, columns = [], []
        renders = {}
        for key in methods:
            t1 = time.perf_counter()
            if key == "split":
                label = f"ours + split (stretch > {args.split_ratio:g})"
                src, num_split = split_stretched(
                    splats.to(device), cage_s.to(device), cage_d.to(device), args.split_ratio
                )
                settings = DeformSettings()
            else:
                label, fields = METHODS[key]
                src, num_split = splats.to(device), None
                settings = DeformSettings(**fields)
            dfm, _, stats = deform_splats(src, cage_s.to(device), cage_d.to(device), settings)
            dt = time.perf_counter() - t1
            rgb, acc = render_splats(dfm, cams, bg, device, mode)
            row = {"method": key, "label": label, "num_gaussians": dfm.num, "deform_seconds": round(dt, 3),
                   "det_nonpositive": stats.get("det_nonpositive"), "num_outside": stats.get("num_outside")}  # fmt: skip
            if num_split is not None:
                row["num_split"] = num_split
            row.update(image_metrics(rgb, acc, gt, bg, lpips))
            rows.append(row)
            renders[key] = rgb.numpy()
            if args.grids:
                columns.append((label, renders[key]))
            print(f"[{name}] {dname:7s} {label:32s} PSNR (object) {row['psnr_object']:.2f} "
                  f"SSIM {row['ssim_object']:.4f}", flush=True)  # fmt: skip
        by = {r["method"]: r["psnr_object"] for r in rows}
        goals = {}
        if "ours" in by and "position" in by:
            goals["ours_minus_position_db"] = round(by["ours"] - by["position"], 3)
        if "ours" in by and "sampled" in by:
            goals["ours_minus_sampled_db"] = round(by["ours"] - by["sampled"], 3)
        if "ours" in by:
            goals["ours_minus_ceiling_db"] = round(by["ours"] - ceiling["psnr_object"], 3)
        # the ceiling at this deformation's framing: the undeformed pair seen from the same distance,
        # so that the object's size in pixels matches the deformed one's
        dist = camera_distance(cams, 0.5 * (mesh_d.bounds()[0] + mesh_d.bounds()[1]))
        camf = eval_cameras([mesh], args.test_views, float(meta["fov"]), size, distance=dist)
        framed = image_metrics(
            *render_splats(splats, camf, bg, device, mode), renderer.render(mesh, camf), bg, None
        )
        entry = {
            "description": desc,
            "map": fn.__name__,
            "params": {"axis": axis, "up": up, **params},
            "deformed_cage_extent_ratio": [
                round(float(x), 3)
                for x in (cage_d.verts.amax(0) - cage_d.verts.amin(0))
                / (cage_s.verts.amax(0) - cage_s.verts.amin(0))
            ],
            "camera_distance_ratio": round(dist / camera_distance(cams0, center0), 3),
            "ceiling_at_this_framing": {k: framed[k] for k in ("psnr_object", "ssim_object")},
            "rows": rows,
            "differences": goals,
        }
        if fine is not None and "ours" in renders:
            # the ground truth refined further: a large change means the mesh, not the splat, limits the row
            fine_d = fine.with_verts(mvc_map(fine.all_verts(), cage_s, cage_d, phi=phi_fine))
            gtf = renderer.render(fine_d, cams)
            mf = image_metrics(
                torch.from_numpy(renders["ours"]), torch.ones(renders["ours"].shape[:3]), gtf, bg
            )
            entry["finer_ground_truth"] = {
                "max_edge": args.finer_edge, "faces": fine.num_faces, "ours_psnr_object": mf["psnr_object"],
                "ours_change_db": round(mf["psnr_object"] - by["ours"], 3),
            }  # fmt: skip
            del gtf, fine_d
        deformations[dname] = entry
        panels.append(error_panel(f"{dname}: {desc}", rows, composite(gt, bg), renders))
        if args.grids:
            comparison_png(
                out / f"fidelity_{name}_{dname}.png", list(composite(gt, bg)), columns, views,
                title=f"{name}, {dname}: {desc}",
            )  # fmt: skip
    renderer.release()
    checks["bound"] = bound_checks(
        ceiling["psnr_object"], deformations, INVALID_MARGIN_DB, AFFINE_TOLERANCE_DB
    )
    checks["valid"] = checks["bound"]["valid"]
    checks["converged"] = checks["source"]["converged"]
    error_png(out / f"fidelity_{name}{_suffix(args)}.png", name, panels)
    return {
        "name": name,
        "mesh": meta["mesh"],
        "mesh_faces": mesh.num_faces,
        "train_views": meta["views"],
        "train_size": meta["size"],
        "size": size,
        "test_views": args.test_views,
        "source": source,
        "cage": {"template": f"icosphere {CAGE_VERTS}, fitted to the bounding-box aspect", "margin": 0.1},
        "mask_grow_pixels": round(mask_grow_pixels(size), 3),
        "ceiling": ceiling,
        "ceiling_train_views": ceiling_train,
        "checks": checks,
        "deformations": deformations,
        "lpips_unavailable": None if ok else why,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _suffix(args: argparse.Namespace) -> str:
    return f"_{args.tag}" if getattr(args, "tag", None) else ""


def portable(text: str, places: dict[str, str]) -> str:
    """``text`` with each absolute folder of ``places`` (path -> name) written as its name, and the
    repository's own folder dropped, so that result files name no machine's folders."""
    for path, name in sorted(places.items(), key=lambda kv: -len(kv[0])):
        text = text.replace(path.rstrip("/") + "/", name + "/").replace(path.rstrip("/"), name)
    return text


def write_results(
    objects: list[dict], out_json: Path, command: str, background: str, places: dict[str, str] | None = None
) -> dict:
    """The self-describing results file (machine, GPU, command, per-object results) and its Markdown.

    Args:
        places: absolute folders to write by name in the files (see :func:`portable`).
    """
    sys.path.insert(0, str(REPO / "benchmarks"))
    from _machine import machine_info

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    results = {
        "benchmark": "texture fidelity against exact ground truth",
        "device": torch.cuda.get_device_name(0) if dev == "cuda" else "cpu",
        "gpu": gpu_slug(),
        "machine": machine_info(dev),
        "command": command,
        "background": background,
        "metrics": (
            f"PSNR and SSIM in the object mask (pixels the mesh covers, grown by a disc of {OBJECT_MASK_GROW} px "
            f"at {MASK_REFERENCE_WIDTH}², in proportion at other sizes; "
            "psnr_union: pixels the mesh or the splat covers), mean over views"
        ),
        "lpips_unavailable": next(
            (o["lpips_unavailable"] for o in objects if o.get("lpips_unavailable")), None
        ),
        "objects": objects,
        "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
        "valid": all(o.get("checks", {}).get("valid", False) for o in objects),
        "converged": all(o.get("checks", {}).get("converged", False) for o in objects),
    }
    places = {str(REPO): ".", os.environ.get("TORCH_HOME", str(Path.home() / ".cache/torch")): "TORCH_HOME",
              **(places or {})}  # fmt: skip
    shared = (REPO.parent / "shared").resolve()
    if shared.is_dir():  # the shared data beside the repository, however it is linked
        places.setdefault(str(shared), "../shared")
    results = json.loads(portable(json.dumps(results), places))
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(results, indent=1))
    write_markdown(results, out_json.with_suffix(".md"))
    return results


# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    d = sub.add_parser("dataset", help="render the textured mesh into a nerfstudio dataset")
    d.add_argument("--mesh", required=True, help="mesh file, or procedural:box")
    d.add_argument("--texture", type=Path, default=None, help="texture image for parts with UVs (mujoco mug)")
    d.add_argument("--out", type=Path, required=True)
    d.add_argument("--views", type=int, default=100)
    d.add_argument("--size", type=int, default=400)
    d.add_argument("--fov", type=float, default=40.0)
    d.add_argument("--ssaa", type=int, default=2)
    d.add_argument(
        "--max-edge", type=float, default=0.03, help="refine edges to this length (normalised frame)"
    )
    e = sub.add_parser("evaluate", help="deform mesh and splat by every map, render and compare")
    e.add_argument("--data", type=Path, required=True, action="append", help="a dataset folder (repeatable)")
    e.add_argument("--ceiling", type=Path, action="append", default=[],
                   help="the undeformed source run's config.yml, one per --data")  # fmt: skip
    e.add_argument("--reference-splats", type=int, default=0,
                   help="instead of a run: N Gaussians sampled on the mesh (CPU dry run)")  # fmt: skip
    e.add_argument("--deformations", nargs="+", default=list(DEFORMATIONS), choices=list(DEFORMATIONS))
    e.add_argument("--methods", nargs="+", default=[*METHODS, "split"], choices=[*METHODS, "split"])
    e.add_argument("--split-ratio", type=float, default=1.5)
    e.add_argument("--keep-outside", action="store_true", help="keep Gaussians outside the cage (floaters)")
    e.add_argument("--name", action="append", default=[], help="object name, one per --data")
    e.add_argument("--test-views", type=int, default=24)
    e.add_argument("--size", type=int, default=None, help="eval image size (default: the dataset's)")
    e.add_argument("--background", default="black", choices=["white", "black"])
    e.add_argument("--out", type=Path, required=True, help="folder of the JSON, Markdown and PNGs")
    e.add_argument("--out-json", type=Path, default=None, help="default: OUT/fidelity_<gpu>.json")
    e.add_argument("--ceiling-floor", type=float, default=CEILING_FLOOR_DB,
                   help="a train-view ceiling (dB, object mask) below this flags the source as not converged")  # fmt: skip
    e.add_argument("--finer-edge", type=float, default=0.0,
                   help="also score ours against the mesh refined to this edge length (normalised frame; 0: off)")  # fmt: skip
    e.add_argument("--rasterize-mode", choices=("classic", "antialiased"), default=None,
                   help="gsplat's rasterize_mode for the splats (default: the run's, else classic)")  # fmt: skip
    e.add_argument("--tag", default="", help="appended to the file names: fidelity_<gpu>_<tag>.json, ...")
    e.add_argument("--grids", action="store_true",
                   help="also write a picture grid per deformation (two views, every method, zooms, errors)")  # fmt: skip
    args = ap.parse_args(argv)

    if args.stage == "dataset":
        meta = write_dataset(
            args.out, args.mesh, args.texture, args.views, args.size, args.fov, args.ssaa, args.max_edge
        )
        print(
            f"dataset {args.out}: {meta['views']} views {meta['size']}px, mesh {meta['faces'][0]:,} -> "
            f"{meta['faces'][1]:,} faces, rendered in {meta['render_seconds']:.1f}s on {meta['renderer']}"
        )
        return
    if not args.reference_splats and len(args.ceiling) != len(args.data):
        ap.error("give one --ceiling per --data (or --reference-splats N)")
    out_json = args.out_json or args.out / f"fidelity_{gpu_slug()}{_suffix(args)}.json"
    command = "python benchmarks/gpu/fidelity.py " + " ".join(argv if argv is not None else sys.argv[1:])
    objects = []
    for i, data in enumerate(args.data):
        one = argparse.Namespace(**vars(args))
        one.data, one.name = data, (args.name[i] if i < len(args.name) else None)
        one.ceiling = args.ceiling[i] if args.ceiling else None
        objects.append(evaluate(one))
        places = {str(Path(x).resolve().parent): "WORK_DIR" for x in args.data}
        places[str(args.out.resolve())] = "OUT_DIR"
        results = write_results(objects, out_json, command, args.background, places)  # after each object
    print(out_json.with_suffix(".md").read_text())
    print(f"wrote {out_json} ({len(results['objects'])} objects)")


if __name__ == "__main__":
    main()
