"""``ns-cage-eval``: numbers for a deformed run — Chamfer to the target, per-Gaussian statistics,
render metrics against reference images (CUDA), and the paper's DINO directional similarity.

Examples:
    ns-cage-eval --load-config outputs/chair/cagegs/2025-01-01_000000/config.yml --target chair9.obj
    ns-cage-eval --load-config RUN/config.yml --target plane.obj --target-up z --target-yaw 90 \\
        --source-config SRC/config.yml --output-json eval.json
    ns-cage-eval --load-config RUN/config.yml --render --reference gt/transforms.json
    ns-cage-eval --load-config RUN/config.yml --dino-images src_renders/ target.png dfm_renders/
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional, Tuple

import tyro

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


@dataclass
class EvalCommand:
    """Evaluate a deformed run (or any splatfacto run): geometry, Gaussian statistics, renders, DINO."""

    load_config: Path
    """The run to evaluate: its config.yml (the latest checkpoint beside it is read)."""
    target: Optional[Path] = None
    """Target shape for the Chamfer distance: mesh, point cloud (.ply .npy .xyz), 3DGS .ply or config.yml."""
    target_type: Literal["auto", "mesh", "points", "gaussians", "config"] = "auto"
    """How to read --target; auto detects from the file."""
    target_up: Literal["x", "y", "z", "-x", "-y", "-z"] = "y"
    """Up axis of the target; z-up files are rotated by (x, y, z) -> (x, z, -y) as in pairs.json."""
    target_yaw: float = 0.0
    """Rotation of the target about +y in degrees, after --target-up."""
    target_transform: Optional[Tuple[float, ...]] = None
    """Row-major 4x4 matrix (16 numbers) applied to the target after up/yaw."""
    run_up: Literal["x", "y", "z", "-x", "-y", "-z"] = "y"
    """Up axis of the evaluated run's world frame (and of --source-config's)."""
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
    output_json: Optional[Path] = None
    """Write every number here (default: eval.json in the run folder)."""
    verbose: bool = False
    """Show full tracebacks on errors."""

    def main(self) -> int:
        from rich.console import Console

        from cagegs_ns.io.cache_dirs import keep_tool_caches_private

        keep_tool_caches_private()
        results = evaluate(self)
        out = self.output_json or Path(self.load_config).parent / "eval.json"
        _write_json(out, results)
        Console().print(results_table(results))
        Console(stderr=True).print(f"[bold green]wrote[/bold green] {out}")
        return 0


# --------------------------------------------------------------------------------------------------
# the job
# --------------------------------------------------------------------------------------------------


def _warn(msg: str) -> None:
    from cagegs_ns.cli._common import CONSOLE

    CONSOLE.print(f"[yellow]warning:[/yellow] {msg}", highlight=False, soft_wrap=True)


def _check(cmd: EvalCommand) -> None:
    from cagegs_ns.io.checkpoint import find_latest_checkpoint

    if not Path(cmd.load_config).is_file():
        raise FileNotFoundError(f"--load-config not found: {cmd.load_config}")
    find_latest_checkpoint(cmd.load_config)
    for flag, p in (
        ("--target", cmd.target),
        ("--source-config", cmd.source_config),
        ("--reference", cmd.reference),
    ):
        if p is not None and not Path(p).exists():
            raise FileNotFoundError(f"{flag} not found: {p}")
    if cmd.num_samples < 100:
        raise ValueError(f"--num-samples must be at least 100, got {cmd.num_samples}")
    if not 0.0 < cmd.opacity_threshold < 1.0:
        raise ValueError(f"--opacity-threshold must be in (0, 1), got {cmd.opacity_threshold}")
    if cmd.target_transform is not None and len(cmd.target_transform) != 16:
        raise ValueError(
            f"--target-transform needs 16 numbers (row-major 4x4), got {len(cmd.target_transform)}"
        )
    if not math.isfinite(cmd.target_yaw):
        raise ValueError(f"--target-yaw must be finite, got {cmd.target_yaw}")
    if cmd.dino_images is not None:
        for p in cmd.dino_images:
            if not Path(p).exists():
                raise FileNotFoundError(f"--dino-images: {p} not found")


def evaluate(cmd: EvalCommand) -> dict[str, Any]:
    """Runs every requested evaluation and returns the JSON-able results."""
    import torch

    import cagegs_ns
    from cagegs_ns.eval import metrics as M
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint

    _check(cmd)
    t0 = time.perf_counter()
    ckpt_path = find_latest_checkpoint(cmd.load_config)
    ckpt, splats, step = load_splatfacto_checkpoint(ckpt_path)
    results: dict[str, Any] = {
        "run": str(cmd.load_config),
        "checkpoint": str(ckpt_path),
        "step": step,
        "num_gaussians": splats.num,
        "cagegs_ns_version": cagegs_ns.__version__,
    }
    report_path = Path(cmd.load_config).parent / "deform_report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else None

    src_splats = None
    if cmd.source_config is not None:
        _, src_splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(cmd.source_config))

    if cmd.target is not None:
        tgt, kind = M.load_protocol_points(
            cmd.target, cmd.target_type, cmd.num_samples, cmd.seed + 1, cmd.opacity_threshold
        )
        tgt = M.to_protocol_frame(tgt, cmd.target_up, cmd.target_yaw, cmd.target_transform)
        pts = M.sample_gaussian_means(
            splats.means, splats.opacities, cmd.num_samples, cmd.seed, cmd.opacity_threshold
        )
        pts = M.to_protocol_frame(pts, cmd.run_up)
        cham: dict[str, Any] = {
            "target": str(cmd.target),
            "target_kind": kind,
            "points": [int(pts.shape[0]), int(tgt.shape[0])],
            "deformed": M.protocol_chamfer(pts, tgt),
        }
        if src_splats is not None:
            sp = M.sample_gaussian_means(
                src_splats.means, src_splats.opacities, cmd.num_samples, cmd.seed, cmd.opacity_threshold
            )
            cham["source"] = M.protocol_chamfer(M.to_protocol_frame(sp, cmd.run_up), tgt)
            cham["reduction"] = 1.0 - cham["deformed"] / cham["source"] if cham["source"] > 0 else None
        results["chamfer"] = cham

    if cmd.statistics:
        from cagegs_ns.io.mesh import read_cage

        cage_file = Path(cmd.load_config).parent / "cage_source.obj"
        verts = faces = None
        if cage_file.is_file():
            cage = read_cage(cage_file)
            verts, faces = cage.verts, cage.faces
        src_scales = None
        if src_splats is not None and src_splats.num == splats.num:
            src_scales = src_splats.scales
        stats = M.run_state_statistics(
            ckpt["pipeline"], verts, faces, src_scales, cmd.outside_samples, cmd.seed
        )
        if "outside_count" not in stats and report is not None and "outside_source_cage" in report:
            stats["outside_count"] = int(report["outside_source_cage"])
            stats["outside_fraction"] = stats["outside_count"] / max(1, splats.num)
            stats["outside_from_report"] = True
        results["statistics"] = stats

    if cmd.render:
        results["render"] = _render_metrics(cmd)
    if cmd.dino_images is not None:
        results["dino"] = _dino_metric(cmd, torch.device("cuda" if torch.cuda.is_available() else "cpu"))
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


def _composite(img: Any, background: str) -> Any:
    if img.shape[-1] == 4:
        bg = 1.0 if background == "white" else 0.0
        return img[..., :3] * img[..., 3:] + bg * (1.0 - img[..., 3:])
    return img


def _render_metrics(cmd: EvalCommand) -> dict[str, Any]:
    import torch

    from cagegs_ns.eval import metrics as M

    if not torch.cuda.is_available():
        why = "render metrics need a CUDA GPU (gsplat rasterises on CUDA only); skipped on this CPU machine"
        _warn(why)
        return {"available": False, "reason": why}
    from cagegs_ns.eval.cameras import read_transforms
    from cagegs_ns.eval.render import load_pipeline, render_pipeline, to_run_frame, train_cameras

    pipeline = load_pipeline(cmd.load_config, cmd.background)
    refs = None
    if cmd.reference is not None:
        cams, files = read_transforms(cmd.reference)
        cams = to_run_frame(cams, cmd.load_config)
        refs = [_composite(load_image(f), cmd.background) for f in files]
        names = [f.stem for f in files]
    else:
        all_cams = train_cameras(pipeline)
        bad = [i for i in cmd.render_cameras if not 0 <= i < len(all_cams)]
        if bad:
            raise ValueError(
                f"--render-cameras {bad} out of range: the run has {len(all_cams)} training cameras"
            )
        cams = all_cams.subset(list(cmd.render_cameras))
        names = [f"camera_{i:05d}" for i in cmd.render_cameras]
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    rgb, acc = render_pipeline(pipeline, cams)
    torch.cuda.synchronize()
    out: dict[str, Any] = {"available": True, "views": len(cams), "render_seconds": time.perf_counter() - t0}
    if cmd.render_dir is not None:
        from PIL import Image

        Path(cmd.render_dir).mkdir(parents=True, exist_ok=True)
        for name, img in zip(names, rgb, strict=True):
            Image.fromarray((img.numpy() * 255 + 0.5).astype("uint8")).save(
                Path(cmd.render_dir) / f"{name}.png"
            )
    if refs is not None:
        ref = torch.stack(refs).float()
        if tuple(ref.shape) != tuple(rgb.shape):
            raise ValueError(f"reference images are {tuple(ref.shape[1:3])}, renders {tuple(rgb.shape[1:3])}")
        out["psnr"] = float(M.psnr(rgb, ref).mean())
        out["ssim"] = float(M.ssim(rgb, ref).mean())
        ok, why = M.lpips_status()
        out["lpips"] = float(M.Lpips("cuda")(rgb, ref).mean()) if ok else None
        if not ok:
            out["lpips_unavailable"] = why
    del pipeline
    torch.cuda.empty_cache()
    return out


def _dino_metric(cmd: EvalCommand, device: Any) -> dict[str, Any]:
    from cagegs_ns.eval.dino import DinoUnavailable, dino_directional_similarity, load_dino

    assert cmd.dino_images is not None
    try:
        extractor = load_dino(cmd.dino_model, cmd.dino_weights, cmd.dino_hub_dir, device)
    except DinoUnavailable as e:
        _warn(str(e))
        return {"available": False, "reason": str(e)}
    src, tgt, dfm = ([load_image(f) for f in image_files(p)] for p in cmd.dino_images)
    res = dino_directional_similarity(extractor, src, tgt, dfm)
    return {"available": True, "model": cmd.dino_model, **res.as_dict()}


# --------------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.3e}"
    return str(v)


def _rows(results: dict[str, Any]) -> list[tuple[str, str]]:
    rows = [("Gaussians", _fmt(results["num_gaussians"]))]
    cham = results.get("chamfer")
    if cham:
        rows.append(("Chamfer (deformed → target)", _fmt(cham["deformed"])))
        if "source" in cham:
            rows.append(("Chamfer (source → target)", _fmt(cham["source"])))
            if cham.get("reduction") is not None:
                rows.append(("Chamfer reduction", f"{100 * cham['reduction']:.1f} %"))
    st = results.get("statistics") or {}
    for key, label in (
        ("elongation", "elongation max/min, median"),
        ("elongation_source", "source elongation, median"),
        ("scale_ratio_max", "scale ratio (largest), median"),
        ("scale_ratio_min", "scale ratio (smallest), median"),
        ("volume_ratio", "volume ratio, median"),
        ("stretch_max", "largest stretch of J, p95"),
    ):
        if key in st and st[key].get("count"):
            q = "p95" if label.endswith("p95") else "median"
            rows.append((label, _fmt(st[key][q])))
    if "det_nonpositive" in st:
        rows.append(("det J <= 0", _fmt(st["det_nonpositive"])))
    if "outside_count" in st:
        rows.append(
            ("outside the source cage", f"{_fmt(st['outside_count'])} ({100 * st['outside_fraction']:.2f} %)")
        )
    rend = results.get("render")
    if rend:
        if not rend.get("available"):
            rows.append(("render metrics", "unavailable (needs CUDA)"))
        else:
            for key in ("psnr", "ssim", "lpips"):
                if key in rend:
                    rows.append((key.upper(), _fmt(rend[key]) if rend[key] is not None else "unavailable"))
            rows.append(("render seconds", _fmt(rend["render_seconds"])))
    dino = results.get("dino")
    if dino:
        rows.append(
            ("DINO directional similarity", _fmt(dino["mean"]) if dino.get("available") else "unavailable")
        )
    return rows


def results_table(results: dict[str, Any]) -> Any:
    """A rich Table of the headline numbers."""
    from rich.table import Table

    table = Table(title=f"ns-cage-eval: {results['run']}", title_justify="left")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in _rows(results):
        table.add_row(k, v)
    return table


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _write_json(path: Path, results: dict[str, Any]) -> None:
    from cagegs_ns.io.atomic import atomic_write_text

    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"folder of --output-json does not exist: {path.parent}")
    atomic_write_text(path, json.dumps(_jsonable(results), indent=1) + "\n")


def entrypoint() -> None:
    """Console script entry point."""
    from cagegs_ns.cli._common import run_cli

    cmd = tyro.cli(EvalCommand)
    sys.exit(run_cli(cmd.main, verbose=cmd.verbose))


if __name__ == "__main__":
    entrypoint()
