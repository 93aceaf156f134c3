"""Evaluating a deformed run (``ns-cage-eval``): Chamfer to the target in the frame the run recorded,
per-Gaussian statistics, and the paper's DINO directional similarity; the render metrics, which need
nerfstudio, come from :func:`cagegs_ns.ns.render.render_metrics`.

The target is brought into the frame the run recorded in its deform_report.json (ns-cage-deform's
--target-up, --target-yaw, including the yaw --target-yaw auto picked, --target-transform and
--source-up); each setting given overrides its part.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Tuple, Union

from rich.console import Console

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
"""Image files that a folder of ``--dino-images`` contributes."""

CONSOLE = Console(stderr=True)


@dataclass
class EvalSettings:
    """What to evaluate in a deformed run (or any splatfacto run), and how."""

    load_config: Path
    """The run to evaluate: its config.yml (the latest checkpoint beside it is read)."""
    target: Optional[Path] = None
    """Target shape for the Chamfer distance: mesh, point cloud (.ply .npy .xyz), 3DGS .ply or config.yml."""
    target_type: Literal["auto", "mesh", "points", "gaussians", "config"] = "auto"
    """How to read --target; auto detects from the file's content."""
    target_up: Optional[Literal["x", "y", "z", "-x", "-y", "-z"]] = None
    """Up axis of the target; it is rotated to the run's frame. Default: what the run recorded in its
    deform_report.json (ns-cage-deform's --target-up), else y."""
    target_yaw: Union[float, Literal["auto"], None] = None
    """Rotation of the target about its up axis in degrees, after --target-up; auto tries 0/90/180/270
    against the source (--source-config) or else the run. Default: what the run recorded, including
    the yaw that ns-cage-deform's --target-yaw auto picked, else 0."""
    target_transform: Optional[Tuple[float, ...]] = None
    """Row-major 4x4 matrix (16 numbers) applied to the target after up/yaw. Default: the run's."""
    run_up: Optional[Literal["x", "y", "z", "-x", "-y", "-z"]] = None
    """Up axis of the evaluated run's world frame (and of --source-config's). Default: the run's
    recorded --source-up, else y."""
    run_frame: bool = True
    """Take the target frame the run recorded in deform_report.json for every flag above not given;
    --no-run-frame uses the plain defaults instead."""
    selection: Literal["run", "all"] = "run"
    """Gaussians the Chamfer distance scores. run: those whose source centres lie in the box the run
    was deformed with (ns-cage-deform's --crop-box or --obb-*, from deform_report.json) and above the
    support plane it found there, the object of a scene; all Gaussians when the run recorded no box.
    all: every Gaussian."""
    source_config: Optional[Path] = None
    """The source run: adds its Chamfer to the target (the no-deformation baseline) and its scales when the
    run has no cage buffers."""
    num_samples: int = 20_000
    """Points per set for the Chamfer distance (pairs.json: 20,000)."""
    opacity_threshold: float = 0.3
    """Gaussians with sigmoid(opacity) above this are surface points (pairs.json: 0.3)."""
    seed: int = 0
    """Sampling seed of the run's points; the target uses seed + 1 (pairs.json: 0 and 1)."""
    statistics: bool = True
    """Per-Gaussian statistics: scale ratios, elongation, det J <= 0, fraction outside the cage."""
    outside_samples: int = 500_000
    """Test at most this many Gaussians against the source cage (random subset beyond that)."""
    render: bool = False
    """Render the run (CUDA only): against --reference images if given, else --render-cameras of its dataset."""
    reference: Optional[Path] = None
    """transforms.json (nerfstudio format, the run's dataset frame) whose images are the references."""
    render_cameras: Tuple[int, ...] = (0,)
    """Training cameras to render when there is no --reference."""
    render_dir: Optional[Path] = None
    """Write the renders here as PNG."""
    background: Literal["white", "black"] = "white"
    """Background of the renders; references with alpha are composited on it."""
    dino_images: Optional[Tuple[Path, Path, Path]] = None
    """SOURCE TARGET DEFORMED: images or folders of images (sorted by name; one target image may serve all
    views) for the DINO directional similarity."""
    dino_model: str = "dinov2_vits14"
    """DINOv2 hub entry point."""
    dino_weights: Optional[Path] = None
    """DINOv2 checkpoint (default: $TORCH_HOME/hub/checkpoints/<model>_pretrain.pth)."""
    dino_hub_dir: Optional[Path] = None
    """Folder with DINOv2's hubconf.py (default: $TORCH_HOME/hub/facebookresearch_dinov2_main)."""


def _warn(msg: str) -> None:
    CONSOLE.print(f"[yellow]warning:[/yellow] {msg}", highlight=False, soft_wrap=True)


def _note(msg: str) -> None:
    CONSOLE.print(msg, highlight=False, soft_wrap=True, markup=False)


@dataclass
class TargetFrame:
    """How the target is brought into the evaluated run's frame, as ns-cage-deform brought it.

    The target file is turned from ``target_up`` to +y, by ``yaw`` about +y and by ``transform``
    (`cagegs_ns.targets.load_target`); then from +y to the run's up axis ``run_up`` (only when
    ``target_up`` is set: without it the file is taken to be in the run's frame already); then, for
    a yaw that ``--target-yaw auto`` picked, by ``auto_yaw`` about ``run_up`` through its bounding-box
    centre. The protocol then turns run and target from ``run_up`` to +y together.
    """

    target_up: Optional[str]
    """The target file's up axis (None: already in the run's frame)."""
    yaw: float
    """Yaw about +y applied while loading, degrees."""
    transform: Optional[Tuple[float, ...]]
    """Row-major 4x4 matrix applied while loading."""
    run_up: str
    """Up axis of the run's world frame."""
    auto_yaw: Optional[float] = None
    """Yaw picked by a search (recorded in the run or searched here), degrees."""
    search: bool = False
    """Search the yaw here (``--target-yaw auto``)."""
    origin: dict[str, str] = field(default_factory=dict)
    """Where each setting came from: ``flag``, ``run`` (deform_report.json) or ``default``."""

    def describe(self) -> str:
        """The frame as ns-cage-eval flags."""
        parts = []
        if self.target_up is not None:
            parts.append(f"--target-up {self.target_up}")
        yaw = self.auto_yaw if self.auto_yaw is not None else self.yaw
        picked = " (picked by auto)" if self.auto_yaw is not None else ""
        parts.append(f"--target-yaw {yaw:g}{picked}")
        if self.transform is not None:
            parts.append("--target-transform " + " ".join(f"{v:g}" for v in self.transform))
        parts.append(f"--run-up {self.run_up}")
        return " ".join(parts)

    def describe_origin(self) -> str:
        used = set(self.origin.values())
        if "run" in used:
            return "as the run recorded in deform_report.json; flags override"
        return "from the flags" if used == {"flag"} else "defaults; the run recorded none"

    def as_json(self) -> dict[str, Any]:
        return {
            "target_up": self.target_up,
            "target_yaw": self.auto_yaw if self.auto_yaw is not None else self.yaw,
            "yaw_picked_by_auto": self.auto_yaw is not None,
            "target_transform": None if self.transform is None else list(self.transform),
            "run_up": self.run_up,
            "origin": dict(self.origin),
        }


def recorded_frame(report: Optional[dict[str, Any]]) -> tuple[dict[str, Any], Optional[float]]:
    """The target frame a run recorded in its deform_report.json, as ``{source_up, target_up,
    target_yaw, target_transform}`` (only what it recorded), and the yaw --target-yaw auto picked."""
    if not report:
        return {}, None
    target = report.get("target") or {}
    chosen = (target.get("yaw_search") or {}).get("chosen_deg")
    frame = target.get("frame")
    if isinstance(frame, dict):
        rec = {
            "target_up": frame.get("up"),
            "target_yaw": "auto" if chosen is not None else frame.get("yaw_deg", 0.0),
            "target_transform": frame.get("transform"),
        }
        if frame.get("source_up") is not None:
            rec["source_up"] = frame["source_up"]
        return rec, chosen
    settings = report.get("settings") or {}  # reports with flat settings
    keys = ("source_up", "target_up", "target_yaw", "target_transform")
    return {k: settings[k] for k in keys if k in settings}, chosen


def _setting(settings: dict[str, Any], key: str) -> Any:
    """A recorded setting, at the top of the report's settings or in one of its groups."""
    if key in settings:
        return settings[key]
    for group in settings.values():
        if isinstance(group, dict) and key in group:
            return group[key]
    return None


def resolve_target_frame(settings: EvalSettings, report: Optional[dict[str, Any]]) -> TargetFrame:
    """The target frame: each flag given, else what the run's deform_report.json recorded (ns-cage-deform's
    --target-up, --target-yaw and the yaw auto picked, --target-transform, --source-up), else the
    default."""
    rec: dict[str, Any] = {}
    chosen = None
    if settings.run_frame:
        rec, chosen = recorded_frame(report)
    origin: dict[str, str] = {}

    def pick(name: str, flag: Any, key: str, default: Any) -> Any:
        if flag is not None:
            origin[name] = "flag"
            return flag
        if key in rec:
            origin[name] = "run"
            return rec[key]
        origin[name] = "default"
        return default

    run_up = pick("run_up", settings.run_up, "source_up", "y") or "y"
    target_up = pick("target_up", settings.target_up, "target_up", "y")
    transform = pick("target_transform", settings.target_transform, "target_transform", None)
    yaw_value = pick("target_yaw", settings.target_yaw, "target_yaw", 0.0)
    frame = TargetFrame(
        target_up=target_up,
        yaw=0.0,
        transform=None if transform is None else tuple(float(v) for v in transform),
        run_up=str(run_up),
        origin=origin,
    )
    if yaw_value == "auto":
        if origin["target_yaw"] == "run" and chosen is not None:
            frame.auto_yaw = float(chosen)
        else:
            frame.search = True
    else:
        frame.yaw = float(yaw_value)
    return frame


def recorded_box(report: Optional[dict[str, Any]]) -> Optional[tuple[str, Any]]:
    """The selection box a run was deformed with, from its deform_report.json: ("obb", (center,
    rotation, scale)) for --obb-*, ("crop_box", (min xyz, max xyz)) for --crop-box, or None."""
    settings = (report or {}).get("settings") or {}
    obb = [_setting(settings, k) for k in ("obb_center", "obb_rotation", "obb_scale")]
    if all(v is not None for v in obb):
        return "obb", tuple(tuple(float(x) for x in v) for v in obb)
    crop = _setting(settings, "crop_box")
    if crop is not None and len(crop) == 6:
        return "crop_box", (tuple(float(x) for x in crop[:3]), tuple(float(x) for x in crop[3:]))
    return None


def _in_box(kind: str, box: Any, points: Any) -> Any:
    import torch

    from cagegs_ns.example import OrientedBoxParams

    x = points.detach().cpu().double()
    if kind == "obb":
        return torch.from_numpy(OrientedBoxParams(*box).within(x.numpy()))
    lo, hi = (torch.tensor(v, dtype=torch.float64) for v in box)
    return ((x >= lo) & (x <= hi)).all(1)


def select_scored(
    settings: EvalSettings,
    report: Optional[dict[str, Any]],
    state: dict[str, Any],
    splats: Any,
    src_splats: Any,
) -> tuple[Any, Any, Optional[dict[str, Any]]]:
    """The Gaussians of the run (and of the source) that the Chamfer distance scores (--selection).

    A Gaussian is selected when its source centre lies in the run's recorded box: the run's
    ``cage_source_means`` buffer, else the --source-config run's centres (same count), else its own
    centre. Returns (run Gaussians, source Gaussians or None, a JSON description or None for all).
    """
    box = recorded_box(report) if settings.selection == "run" else None
    if box is None:
        return splats, src_splats, None
    kind, params = box
    n = splats.num
    centres, whose = None, "the run's own centres (it holds no source centres; give --source-config)"
    for key in ("_model.cage_source_means", "module._model.cage_source_means"):
        t = state.get(key)
        if t is not None and tuple(t.shape) == (n, 3):
            centres, whose = t, "their source centres"
            break
    if centres is None and src_splats is not None and src_splats.num == n:
        centres, whose = src_splats.means, "their centres in --source-config"
    if centres is None:
        centres = splats.means
    mask = _in_box(kind, params, centres)
    plane = ((report or {}).get("selection") or {}).get("support_plane")
    on_support = ""
    if kind == "obb" and plane:  # the support under the object (floor, table top) is not the object
        import torch

        normal = torch.tensor(plane["normal"], dtype=torch.float64)
        height = centres.detach().cpu().double() @ normal - float(plane["offset"])
        mask = mask & (height > float(plane["tolerance"]))
        on_support = ", above its support plane"
    count = int(mask.sum())
    if count == 0:
        raise ValueError(f"no Gaussian of the run lies in its recorded {kind} box; use --selection all")
    flag = "--crop-box" if kind == "crop_box" else "--obb-center/--obb-rotation/--obb-scale"
    src = None
    if src_splats is not None:
        src = (
            src_splats.index(mask)
            if src_splats.num == n
            else src_splats.index(_in_box(kind, params, src_splats.means))
        )
    description = f"in the run's {flag} box{on_support}, by {whose} (--selection all scores every Gaussian)"
    return splats.index(mask), src, {"box": kind, "count": count, "description": description}


def target_in_run_frame(settings: EvalSettings, frame: TargetFrame, reference: Any) -> tuple[Any, str]:
    """The target's protocol samples in the run's frame (see `TargetFrame`), and the kind of file read.

    Args:
        settings: the evaluation settings (target, type, sample count, seed, opacity threshold).
        frame: the frame; with ``frame.search`` the yaw is searched here and stored in ``frame``.
        reference: [P, 3] points in the run's frame that an auto yaw is matched against.
    """
    import torch

    from cagegs_ns.eval import metrics as M
    from cagegs_ns.targets import rotate_target_about_up, search_yaw, up_rotation

    assert settings.target is not None
    target = M.load_target_samples(
        settings.target,
        settings.target_type,
        settings.num_samples,
        settings.seed + 1,
        settings.opacity_threshold,
        up=frame.target_up,
        yaw_deg=frame.yaw,
        transform=None
        if frame.transform is None
        else torch.tensor(frame.transform, dtype=torch.float64).reshape(4, 4),
    )
    if frame.target_up is not None and frame.run_up not in ("y", "+y"):
        rot = torch.as_tensor(up_rotation(frame.run_up), dtype=target.points.dtype)
        target.points = target.points @ rot  # +y -> the run's up axis
    if frame.search:
        frame.auto_yaw, scores = search_yaw(reference, target.points, up=frame.run_up, seed=settings.seed)
        listing = ", ".join(f"{k:g}°: {v:.5f}" for k, v in scores.items())
        _note(f"target yaw auto → {frame.auto_yaw:g}° (Chamfer by yaw: {listing})")
    if frame.auto_yaw is not None:
        target = rotate_target_about_up(target, frame.auto_yaw, up=frame.run_up)
    return target.points, target.kind


def check_settings(settings: EvalSettings) -> None:
    from cagegs_ns.io.checkpoint import find_latest_checkpoint

    if not Path(settings.load_config).is_file():
        raise FileNotFoundError(f"--load-config not found: {settings.load_config}")
    find_latest_checkpoint(settings.load_config)
    for flag, p in (
        ("--target", settings.target),
        ("--source-config", settings.source_config),
        ("--reference", settings.reference),
    ):
        if p is not None and not Path(p).exists():
            raise FileNotFoundError(f"{flag} not found: {p}")
    if settings.num_samples < 100:
        raise ValueError(f"--num-samples must be at least 100, got {settings.num_samples}")
    if not 0.0 < settings.opacity_threshold < 1.0:
        raise ValueError(f"--opacity-threshold must be in (0, 1), got {settings.opacity_threshold}")
    if settings.target_transform is not None and len(settings.target_transform) != 16:
        raise ValueError(
            f"--target-transform needs 16 numbers (row-major 4x4), got {len(settings.target_transform)}"
        )
    if settings.target_yaw not in (None, "auto") and not math.isfinite(settings.target_yaw):
        raise ValueError(
            f"--target-yaw must be a finite number of degrees or auto, got {settings.target_yaw}"
        )
    if settings.dino_images is not None:
        for p in settings.dino_images:
            if not Path(p).exists():
                raise FileNotFoundError(f"--dino-images: {p} not found")


def evaluate(
    settings: EvalSettings, render: Optional[Callable[[EvalSettings], dict[str, Any]]] = None
) -> dict[str, Any]:
    """Runs every requested evaluation and returns the JSON-able results.

    Args:
        settings: what to evaluate and how.
        render: the render metrics of ``settings`` (``settings.render``; they need nerfstudio, so
            the caller passes :func:`cagegs_ns.ns.render.render_metrics`).
    """
    import torch

    from cagegs_ns._version import __version__
    from cagegs_ns.eval import metrics as M
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    check_settings(settings)
    t0 = time.perf_counter()
    ckpt_path = find_latest_checkpoint(settings.load_config)
    ckpt, splats, step = load_splatfacto_checkpoint(ckpt_path)
    results: dict[str, Any] = {
        "run": str(settings.load_config),
        "checkpoint": str(ckpt_path),
        "step": step,
        "num_gaussians": splats.num,
        "cagegs_ns_version": __version__,
    }
    report_path = Path(settings.load_config).parent / "deform_report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else None

    src_splats = None
    if settings.source_config is not None:
        _, src_splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(settings.source_config))

    frame = resolve_target_frame(settings, report)
    if settings.target is not None:
        scored, scored_src, selection = select_scored(settings, report, ckpt["pipeline"], splats, src_splats)
        if selection is not None:
            _note(f"scoring {selection['count']:,} of {splats.num:,} Gaussians: {selection['description']}")
        pts = M.sample_gaussian_means(
            scored.means, scored.opacities, settings.num_samples, settings.seed, settings.opacity_threshold
        )
        sp = None
        if scored_src is not None:
            sp = M.sample_gaussian_means(
                scored_src.means,
                scored_src.opacities,
                settings.num_samples,
                settings.seed,
                settings.opacity_threshold,
            )
        tgt, kind = target_in_run_frame(settings, frame, pts if sp is None else sp)
        _note(f"target frame ({frame.describe_origin()}): {frame.describe()}")
        tgt = M.to_protocol_frame(tgt, frame.run_up)
        pts = M.to_protocol_frame(pts, frame.run_up)
        cham: dict[str, Any] = {
            "target": str(settings.target),
            "target_kind": kind,
            "frame": frame.as_json(),
            "selection": selection,
            "points": [int(pts.shape[0]), int(tgt.shape[0])],
            "deformed": M.protocol_chamfer(pts, tgt),
        }
        if sp is not None:
            cham["source"] = M.protocol_chamfer(M.to_protocol_frame(sp, frame.run_up), tgt)
            cham["reduction"] = 1.0 - cham["deformed"] / cham["source"] if cham["source"] > 0 else None
        results["chamfer"] = cham

    if settings.statistics:
        from cagegs_ns.io.mesh import read_cage

        cage_file = Path(settings.load_config).parent / "cage_source.obj"
        verts = faces = None
        if cage_file.is_file():
            cage = read_cage(cage_file)
            verts, faces = cage.verts, cage.faces
        src_scales = None
        if src_splats is not None and src_splats.num == splats.num:
            src_scales = src_splats.scales
        stats = M.run_state_statistics(
            ckpt["pipeline"], verts, faces, src_scales, settings.outside_samples, settings.seed
        )
        if "outside_count" not in stats and report is not None and "outside_source_cage" in report:
            stats["outside_count"] = int(report["outside_source_cage"])
            stats["outside_fraction"] = stats["outside_count"] / max(1, splats.num)
            stats["outside_from_report"] = True
        results["statistics"] = stats

    if settings.render:
        if render is None:
            raise ValueError("render metrics need a renderer (cagegs_ns.ns.render.render_metrics)")
        results["render"] = render(settings)
    if settings.dino_images is not None:
        results["dino"] = dino_metric(settings, torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    results["seconds"] = time.perf_counter() - t0
    return results


def load_image(path: Path) -> Any:
    """An image file as a float tensor [H, W, C] in [0, 1] (C = 3, or 4 with alpha)."""
    import numpy as np
    import torch
    from PIL import Image

    img = Image.open(path)
    img = img.convert("RGBA" if img.mode in ("RGBA", "LA", "P") else "RGB")
    return torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0)


def image_files(path: Path) -> list[Path]:
    """An image file, or the image files of a folder sorted by name."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{path}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        return files
    return [path]


def composite(img: Any, background: str) -> Any:
    if img.shape[-1] == 4:
        bg = 1.0 if background == "white" else 0.0
        return img[..., :3] * img[..., 3:] + bg * (1.0 - img[..., 3:])
    return img


def dino_metric(settings: EvalSettings, device: Any) -> dict[str, Any]:
    from cagegs_ns.eval.dino import DinoUnavailable, dino_directional_similarity, load_dino

    assert settings.dino_images is not None
    try:
        extractor = load_dino(settings.dino_model, settings.dino_weights, settings.dino_hub_dir, device)
    except DinoUnavailable as e:
        _warn(str(e))
        return {"available": False, "reason": str(e)}
    src, tgt, dfm = ([load_image(f) for f in image_files(p)] for p in settings.dino_images)
    res = dino_directional_similarity(extractor, src, tgt, dfm)
    return {"available": True, "model": settings.dino_model, **res.as_dict()}
