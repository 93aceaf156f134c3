"""GPU check of image targets: recover a KNOWN cage deformation of a splatfacto run from silhouettes.

1. Fit the 42-vertex template around the run's opaque Gaussian centres (C) and deform it by a
   smooth known map (stretch along the up axis, a bend, a taper; as benchmarks/gpu/known_target.py)
   into C*.
2. Render the target silhouettes of the source deformed by C* with gsplat from 2-3 training
   cameras of the run (nerfstudio dataparser; orbit cameras if the dataset is not there), and
   write them as RGBA PNGs with camera JSON files.
3. Run the user path on them: ``resolve_image_or_text_target(images, target_camera_json=...)``
   and ``run_silhouette_fit`` (gsplat renders, Adam on the deformed-cage offsets).
4. Report, as JSON: IoU per view before/after, the recovered cage's RMS vertex error relative to
   the cage half-diagonal (before = C vs C*, after = C' vs C*), the RMS error of the deformed
   Gaussian centres, timings, and an agreement check of the gsplat and pure-torch renderers
   (alpha and gradient w.r.t. the cage). The fit's report PNG is written beside the JSON.

Usage: python benchmarks/gpu/silhouette.py CONFIG.yml OUT.json [--cameras 0 40 80] [--up z] [--steps 300]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from cagegs_ns.cage.known_map import known_cage_map
from cagegs_ns.cage.template import fit_template, icosphere
from cagegs_ns.cameras import PinholeCamera, circle_cameras
from cagegs_ns.image.fit import SilhouetteFitConfig, cage_scale, relative_cage_error, render_silhouettes
from cagegs_ns.image.linear_deform import LinearCageDeformer
from cagegs_ns.image.target import resolve_image_or_text_target, run_silhouette_fit, source_cage_points
from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
from cagegs_ns.io.mesh import write_obj
from cagegs_ns.ns.cameras import cameras_from_run
from cagegs_ns.types import Cage


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _write_rgba(path: Path, alpha: np.ndarray) -> None:
    from PIL import Image

    img = np.zeros(alpha.shape + (4,), np.uint8)
    img[..., :3] = 180
    img[..., 3] = np.clip(alpha * 255 + 0.5, 0, 255).astype(np.uint8)
    Image.fromarray(img).save(path)


def _pick_cameras(config: Path, indices: list[int] | None, cage: Cage, up: int, size: int, notes: list[str]):
    """Training cameras of the run (default: 3 spread over the split), else orbit cameras."""
    try:
        if indices is None:
            num = len(cameras_from_run(config))
            indices = [0, num // 3, (2 * num) // 3]
        cams = [c for c, _ in cameras_from_run(config, indices)]
        return cams, {"source": "run", "indices": indices}
    except Exception as e:  # noqa: BLE001 - fall back to synthetic cameras, say why
        notes.append(f"run cameras unavailable ({type(e).__name__}: {e}); using orbit cameras")
    center = (cage.verts.amax(0) + cage.verts.amin(0)) / 2
    radius = 2.2 * cage_scale(cage)
    cams = circle_cameras(
        center, radius, 3, size=size, fov_deg=50, elevation_deg=25, up_axis=up, start_deg=20
    )
    return cams, {"source": "orbit", "radius": radius}


def _backend_check(deformer: LinearCageDeformer, cage: Cage, cam: PinholeCamera, n: int = 5000) -> dict:
    """gsplat vs pure-torch renderer on a subset: alpha difference and gradient cosine w.r.t. the cage."""
    idx = torch.randperm(deformer.num, generator=torch.Generator().manual_seed(0))[:n].to(deformer.phi.device)
    sub = deformer.index(idx)
    small = cam.resized(64, max(1, round(64 * cam.height / cam.width)))
    dev = deformer.phi.device
    verts = cage.verts.to(dev)
    with torch.no_grad():
        target = render_silhouettes(sub, verts * 1.03 + 0.01, [small], backend="gsplat")[0].float()
    out, grads = {}, {}
    for backend in ("torch", "gsplat"):
        off = torch.zeros_like(verts, requires_grad=True)
        alpha = render_silhouettes(sub, verts + off, [small], backend=backend)[0].float()
        (alpha - target).square().mean().backward()
        out[backend], grads[backend] = alpha.detach(), off.grad.detach()
    cos = torch.nn.functional.cosine_similarity(grads["torch"].flatten(), grads["gsplat"].flatten(), dim=0)
    return {
        "gaussians": int(sub.num),
        "resolution": [small.height, small.width],
        "alpha_max_abs_diff": float((out["torch"] - out["gsplat"]).abs().max()),
        "alpha_mean_abs_diff": float((out["torch"] - out["gsplat"]).abs().mean()),
        "grad_cosine": float(cos),
        "grad_norm_ratio": float(grads["gsplat"].norm() / grads["torch"].norm().clamp(min=1e-30)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path, help="splatfacto run config.yml")
    ap.add_argument("out", type=Path, help="JSON report path (the PNG and target files go beside it)")
    ap.add_argument("--cameras", type=int, nargs="+", default=None, help="training camera indices")
    ap.add_argument("--up", default="z", choices=["x", "y", "z"], help="up axis of the run (Blender lego: z)")
    ap.add_argument("--stretch", type=float, default=1.25)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--resolution", type=int, default=256, help="longest side of the target silhouettes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--device", default="cuda", help="cpu: a smoke run with the pure-torch renderer (tiny only)"
    )
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("this check needs a CUDA GPU (gsplat renders); --device cpu runs a tiny smoke test")
    dev = torch.device(args.device)
    backend = "gsplat" if dev.type == "cuda" else "torch"
    up = "xyz".index(args.up)
    out_dir = args.out.parent / (args.out.stem + "_files")
    out_dir.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    _, splats, step = load_splatfacto_checkpoint(find_latest_checkpoint(args.config))
    times["load"] = time.perf_counter() - t0
    cage_src = fit_template(icosphere(42), source_cage_points(splats), margin=0.1)
    lo, hi = cage_src.verts.amin(0), cage_src.verts.amax(0)
    scale = float((hi - lo).max() / 2)
    cage_true = Cage(
        known_cage_map(
            cage_src.verts, up, (up + 1) % 3, args.stretch, bend=0.25, taper=-0.2, bend_offset=1.0
        ),
        cage_src.faces,
    )
    write_obj(out_dir / "cage_source.obj", cage_src.verts, cage_src.faces)
    write_obj(out_dir / "cage_known.obj", cage_true.verts, cage_true.faces)

    cams, cam_info = _pick_cameras(args.config, args.cameras, cage_src, up, args.resolution, notes)
    cams = [c.resized(*_fit_size(c, args.resolution)) for c in cams]

    _sync()
    t0 = time.perf_counter()
    deformer = LinearCageDeformer.from_splats(splats, cage_src, dtype=torch.float32, device=dev)
    _sync()
    times["mvc_gradients"] = time.perf_counter() - t0
    cfg = SilhouetteFitConfig(num_steps=args.steps, max_resolution=args.resolution)
    keep = (deformer.opacities >= cfg.min_opacity) & deformer.inside
    with torch.no_grad():
        targets = render_silhouettes(deformer.index(keep), cage_true.verts.to(dev), cams, backend=backend)
    images, cam_files = [], []
    for i, (alpha, cam) in enumerate(zip(targets, cams, strict=True)):
        img = out_dir / f"target_{i}.png"
        _write_rgba(img, alpha.float().cpu().numpy())
        cj = out_dir / f"camera_{i}.json"
        cj.write_text(json.dumps(cam.to_json(), indent=2))
        images.append(img)
        cam_files.append(cj)

    spec = resolve_image_or_text_target(images, target_camera_json=cam_files, config=cfg)
    _sync()
    t0 = time.perf_counter()
    fit = run_silhouette_fit(
        splats, spec, cfg, device=dev, progress=True, title="known cage deformation", seed=args.seed
    )
    _sync()
    times["fit_total"] = time.perf_counter() - t0
    times["fit_steps"] = fit.report.seconds
    (args.out.with_suffix(".png")).write_bytes(fit.png or b"")
    write_obj(out_dir / "cage_fitted.obj", fit.cage_dst.verts, fit.cage_dst.faces)

    # run_silhouette_fit refits C from the same points, so it equals cage_src; check it.
    same_source = float((fit.cage_src.verts - cage_src.verts).abs().max())
    means_true = deformer.means(cage_true.verts.to(dev)).double()
    inside = deformer.inside

    def means_err(cage: Cage) -> float:
        d = (deformer.means(cage.verts.to(dev)).double() - means_true)[inside]
        return float(d.norm(dim=1).square().mean().sqrt()) / scale

    result = {
        "config": str(args.config),
        "step": step,
        "device": torch.cuda.get_device_name(0) if dev.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "python": platform.python_version(),
        "num_gaussians": splats.num,
        "num_rendered": fit.report.num_gaussians,
        "num_outside_cage": fit.report.num_outside,
        "known_map": {"up": args.up, "stretch": args.stretch, "bend": 0.25, "taper": 0.2},
        "cameras": cam_info | {"resolution": [[c.height, c.width] for c in cams]},
        "iou_before": fit.report.iou_before,
        "iou_after": fit.report.iou_after,
        "mean_iou_before": fit.report.mean_iou_before,
        "mean_iou_after": fit.report.mean_iou_after,
        "cage_rms_error_rel_before": relative_cage_error(cage_src, cage_true, cage_src),
        "cage_rms_error_rel_after": relative_cage_error(fit.cage_dst, cage_true, cage_src),
        "cage_half_diagonal": cage_scale(cage_src),
        "means_rms_error_rel_before": means_err(cage_src),
        "means_rms_error_rel_after": means_err(fit.cage_dst),
        "source_cage_max_diff": same_source,
        "loss_before": fit.report.loss_before,
        "loss_after": fit.report.loss_after,
        "steps": args.steps,
        "seconds": times,
        "seconds_per_step": fit.report.seconds / max(1, args.steps),
        "peak_gpu_memory_bytes": int(torch.cuda.max_memory_allocated()) if dev.type == "cuda" else 0,
        "backend_check": _backend_check(deformer, cage_src, cams[0]) if dev.type == "cuda" else None,
        "notes": notes + spec.notes,
        "fit_config": fit.report.config,
    }
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in result if k not in ("fit_config",)}, indent=2))


def _fit_size(cam: PinholeCamera, longest: int) -> tuple[int, int]:
    s = min(1.0, longest / max(cam.width, cam.height))
    return max(1, round(cam.width * s)), max(1, round(cam.height * s))


if __name__ == "__main__":
    main()
