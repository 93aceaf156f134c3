"""A built-in procedural example, no downloads: a textured chair of Gaussians, a target mesh, a run.

- `make_procedural_splats`: flat anisotropic Gaussians on the surface of a chair made of boxes
  (seat, back, four legs), oriented along the surface, with a checkerboard colour in features_dc
  and small random SH rest coefficients.
- `make_procedural_target_mesh`: the same chair with a taller back, longer legs and a wider seat.
- `make_example_run`: a small nerfstudio dataset of point-splat renders of the Gaussians and a real
  splatfacto source run (config.yml + nerfstudio_models/step-*.ckpt written by nerfstudio's own
  `Trainer.save_checkpoint`), on the CPU.

Frame: y up, the chair centred on the origin, about 1.4 units tall. Importing this module does not
import nerfstudio (only `make_example_run` does).
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cagegs_ns.eval.cameras import focal_from_fov, framing_distance, look_at
from cagegs_ns.offline_weights import ALEXNET_FILE, ensure_offline_alexnet
from cagegs_ns.ops.quaternion import rotmat_to_quat
from cagegs_ns.types import GAUSS_PARAM_NAMES, Splats

logger = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814

__all__ = [
    "ChairShape",
    "ensure_offline_alexnet",
    "make_example_run",
    "make_procedural_splats",
    "make_procedural_target_mesh",
    "render_point_splat",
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


def _sample_box_surfaces(
    boxes: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform samples on the surfaces of boxes.

    Returns:
        points [N, 3], normal axis [N] (0..2), normal sign [N] (+-1).
    """
    centre, half = boxes[:, 0], boxes[:, 1]  # [B, 3]
    b_idx, axis, sign = np.meshgrid(np.arange(len(boxes)), np.arange(3), np.array([-1.0, 1.0]), indexing="ij")
    b_idx, axis, sign = b_idx.ravel(), axis.ravel(), sign.ravel()  # one row per face [6B]
    ax_b, ax_c = (axis + 1) % 3, (axis + 2) % 3
    area = 4.0 * half[b_idx, ax_b] * half[b_idx, ax_c]
    face = rng.choice(len(area), size=n, p=area / area.sum())
    bi, a, s, ab, ac = b_idx[face], axis[face], sign[face], ax_b[face], ax_c[face]
    rows = np.arange(n)
    pts = centre[bi].copy()
    pts[rows, a] += s * half[bi, a]
    pts[rows, ab] += rng.uniform(-1, 1, n) * half[bi, ab]
    pts[rows, ac] += rng.uniform(-1, 1, n) * half[bi, ac]
    return pts, a, s


def _checker_rgb(pts: np.ndarray, rng: np.random.Generator, cell: float = 0.15) -> np.ndarray:
    """[N, 3] checkerboard colours (two colours plus a stripe tint along y) in [0, 1]."""
    parity = np.floor(pts / cell).astype(np.int64).sum(axis=1) % 2
    a = np.array([0.80, 0.22, 0.15])
    b = np.array([0.95, 0.88, 0.70])
    rgb = np.where(parity[:, None] == 1, a, b)
    stripe = 0.08 * np.sin(pts[:, 1:2] * 40.0)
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
    boxes = (shape or ChairShape()).boxes()
    pts, axis, sign = _sample_box_surfaces(boxes, n, rng)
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
    half = boxes[:, 1]
    area = (8 * (half[:, 0] * half[:, 1] + half[:, 1] * half[:, 2] + half[:, 0] * half[:, 2])).sum()
    spacing = math.sqrt(area / n)
    tangent = spacing * rng.uniform(0.5, 0.9, (n, 2))
    scales = np.log(np.concatenate([tangent, tangent[:, :1] * 0.1], axis=1))
    rgb = _checker_rgb(pts, rng)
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


# --------------------------------------------------------------------------------------------------
# a real splatfacto source run
# --------------------------------------------------------------------------------------------------


def _ensure_lpips_weights() -> None:
    """Make sure torch.hub finds AlexNet weights (splatfacto builds LPIPS); write the stub if absent."""
    hub = Path(torch.hub.get_dir())
    if not (hub / "checkpoints" / ALEXNET_FILE).exists():
        logger.warning(
            "no AlexNet weights under %s: writing an offline stub (LPIPS values are meaningless)", hub
        )
        ensure_offline_alexnet(hub.parent)


def splatfacto_example_config(
    data_dir: Path, output_dir: Path, experiment_name: str, timestamp: str, sh_degree: int
):
    """nerfstudio's stock splatfacto `TrainerConfig` (a deep copy) set up for the example on the CPU."""
    from cagegs_ns.ns.config_io import stock_splatfacto_config

    config = stock_splatfacto_config(data_dir, sh_degree)
    config.machine.device_type = "cpu"
    config.output_dir = output_dir
    config.experiment_name = experiment_name
    config.timestamp = timestamp
    config.vis = "tensorboard"
    config.logging.local_writer.enable = False
    config.logging.profiler = "none"
    return config


def make_example_run(
    root: str | os.PathLike,
    n: int = 2000,
    seed: int = 0,
    sh_degree: int = 3,
    experiment_name: str = "example",
    timestamp: str = "2000-01-01_000000",
    step: int = 29999,
) -> Path:
    """Write a dataset and a real splatfacto run holding the procedural Gaussians, on the CPU.

    Layout: `<root>/data/` (transforms.json, images/) and
    `<root>/outputs/<experiment_name>/splatfacto/<timestamp>/` (config.yml, dataparser_transforms.json,
    nerfstudio_models/step-XXXXXXXXX.ckpt, a tensorboard events file). The run is made by nerfstudio
    itself: the stock splatfacto config, `Trainer.setup()` on the CPU, the model's Gaussian parameters
    overwritten with `make_procedural_splats(n, sh_degree, seed)`, one zero-gradient optimizer and
    scheduler step (so the checkpoint holds Adam state and the scheduler's numpy learning rates, like
    a trained run), then `Trainer.save_checkpoint(step)`. No training iteration is run (that needs
    CUDA). Needs AlexNet weights for LPIPS; an offline stub is written under torch.hub's folder if
    they are missing.

    Args:
        root: folder to write into (created).
        n: number of Gaussians.
        seed: random seed of the Gaussians.
        sh_degree: 0..3.
        experiment_name: experiment folder name.
        timestamp: run folder name.
        step: step number of the checkpoint.

    Returns:
        The run's config.yml path.
    """
    root = Path(root).absolute()
    splats = make_procedural_splats(n=n, sh_degree=sh_degree, seed=seed)
    data_dir = root / "data"
    write_views_dataset(data_dir, splats)
    _ensure_lpips_weights()

    config = splatfacto_example_config(data_dir, root / "outputs", experiment_name, timestamp, sh_degree)
    from nerfstudio.utils import writer  # after the configs: importing it first is a circular import

    config.pipeline.model.num_random = max(n, 16)  # only the initial (discarded) random cloud
    config.save_config()
    n_writers = len(writer.EVENT_WRITERS)
    trainer = config.setup(local_rank=0, world_size=1)
    try:
        trainer.setup()
        model = trainer.pipeline.model
        values = splats.as_dict()
        if sh_degree == 0:  # splatfacto sh_degree=0 stores logit RGB
            rgb = (values["features_dc"].double() * SH_C0 + 0.5).clamp(1e-6, 1 - 1e-6)
            values["features_dc"] = torch.logit(rgb).float()
        with torch.no_grad():
            for name in GAUSS_PARAM_NAMES:
                model.gauss_params[name].data = values[name].to(model.gauss_params[name].dtype).clone()
        for name in GAUSS_PARAM_NAMES:
            p = model.gauss_params[name]
            p.grad = torch.zeros_like(p)
            trainer.optimizers.optimizers[name].step()  # zero gradient: Adam leaves the values unchanged
            p.grad = None
        for scheduler in trainer.optimizers.schedulers.values():
            scheduler.step()  # the learning rates become numpy scalars, as in a trained run
        trainer.save_checkpoint(step)
        outputs = getattr(trainer.pipeline.datamanager, "train_dataparser_outputs", None)
        if outputs is not None:
            outputs.save_dataparser_transform(trainer.base_dir / "dataparser_transforms.json")
    finally:
        for w in writer.EVENT_WRITERS[n_writers:]:
            tb = getattr(w, "tb_writer", None)
            if tb is not None:
                tb.close()
        del writer.EVENT_WRITERS[n_writers:]
    return config.get_base_dir() / "config.yml"
