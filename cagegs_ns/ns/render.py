"""Rendering a run from given cameras with nerfstudio (the nerfstudio edge of ``cagegs_ns.eval``;
CUDA only), and ``ns-cage-eval``'s render metrics.

Cameras are :class:`cagegs_ns.cameras.CameraSet` in the world frame of the run's dataset
(``transforms.json``); the run's ``dataparser_transforms.json`` takes them into the frame its
Gaussians live in (:func:`cagegs_ns.cameras.to_run_frame`), as nerfstudio does for its own cameras.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from cagegs_ns.cameras import CameraSet, read_transforms, to_run_frame
from cagegs_ns.errors import CageGSError
from cagegs_ns.eval.evaluate import CONSOLE, EvalSettings, composite, load_image
from cagegs_ns.ns.cameras import nerfstudio_cameras, train_cameras


def require_cuda(what: str = "rendering") -> torch.device:
    """The CUDA device, or a CageGSError saying that ``what`` needs one (gsplat has no CPU rasteriser)."""
    if not torch.cuda.is_available():
        raise CageGSError(f"{what} needs a CUDA GPU (gsplat rasterises on CUDA only); none is available")
    return torch.device("cuda")


def load_pipeline(config_path: str | os.PathLike, background: str = "white") -> Any:
    """A run's pipeline via nerfstudio's ``eval_setup`` (inference mode), on CUDA, in eval mode;
    stock splatfacto runs too (their numpy scalars need ``weights_only=False``).

    Args:
        config_path: the run's config.yml.
        background: ``white`` or ``black``, set on the model for rendering.
    """
    if background not in ("white", "black"):
        raise ValueError(f"background must be 'white' or 'black', got {background!r}")
    require_cuda()
    from cagegs_ns.ns.config_io import eval_setup_any_run

    _, pipeline, _, _ = eval_setup_any_run(config_path, test_mode="inference")
    pipeline.model.eval()
    if hasattr(pipeline.model.config, "background_color"):
        pipeline.model.config.background_color = background
    return pipeline


@torch.no_grad()
def render_pipeline(pipeline: Any, cameras: CameraSet) -> tuple[Tensor, Tensor]:
    """Render C cameras (already in the run's frame) with the pipeline's model.

    Returns:
        rgb: [C, H, W, 3] float32 in [0, 1] on the CPU (composited on the model's background).
        accumulation: [C, H, W] float32 opacity.
    """
    model = pipeline.model
    ns_cams = nerfstudio_cameras(cameras)
    rgbs, accs = [], []
    for i in range(len(cameras)):
        out = model.get_outputs_for_camera(ns_cams[i : i + 1].to(model.device))
        rgbs.append(out["rgb"].clamp(0, 1).float().cpu())
        acc = out.get("accumulation")
        accs.append(acc[..., 0].float().cpu() if acc is not None else torch.ones(out["rgb"].shape[:2]))
    return torch.stack(rgbs), torch.stack(accs)


def render_metrics(settings: EvalSettings) -> dict[str, Any]:
    """``ns-cage-eval --render``: render the run (CUDA only) from the cameras of ``--reference``
    (whose images it is scored against: PSNR, SSIM, LPIPS) or from its training cameras
    ``--render-cameras``; the renders are written to ``--render-dir`` when given.

    Returns:
        The JSON-able results (``{"available": False, "reason": ...}`` without CUDA).
    """
    from cagegs_ns.eval import metrics as M

    if not torch.cuda.is_available():
        why = "render metrics need a CUDA GPU (gsplat rasterises on CUDA only); skipped on this CPU machine"
        CONSOLE.print(f"[yellow]warning:[/yellow] {why}", highlight=False, soft_wrap=True)
        return {"available": False, "reason": why}
    pipeline = load_pipeline(settings.load_config, settings.background)
    refs = None
    if settings.reference is not None:
        cams, files = read_transforms(settings.reference)
        cams = to_run_frame(cams, settings.load_config)
        refs = [composite(load_image(f), settings.background) for f in files]
        names = [f.stem for f in files]
    else:
        all_cams = train_cameras(pipeline)
        bad = [i for i in settings.render_cameras if not 0 <= i < len(all_cams)]
        if bad:
            raise ValueError(
                f"--render-cameras {bad} out of range: the run has {len(all_cams)} training cameras"
            )
        cams = all_cams.subset(list(settings.render_cameras))
        names = [f"camera_{i:05d}" for i in settings.render_cameras]
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    rgb, acc = render_pipeline(pipeline, cams)
    torch.cuda.synchronize()
    out: dict[str, Any] = {"available": True, "views": len(cams), "render_seconds": time.perf_counter() - t0}
    if settings.render_dir is not None:
        from PIL import Image

        Path(settings.render_dir).mkdir(parents=True, exist_ok=True)
        for name, img in zip(names, rgb, strict=True):
            Image.fromarray((img.numpy() * 255 + 0.5).astype("uint8")).save(
                Path(settings.render_dir) / f"{name}.png"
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
