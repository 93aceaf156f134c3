"""Render runs with their own model (gsplat on CUDA) from the same training cameras into a grid.

Usage:
    python benchmarks/gpu/render_grid.py OUT.png --cams 0 17 42 --run "source=A/config.yml" --run "ours=B/config.yml"
    python benchmarks/gpu/render_grid.py STRIP.png --cams 17 --run "ours=B/config.yml" --lambdas 0 0.25 0.5 0.75 1

Columns are runs (or, with --lambdas, the slider values of the one cagegs run, set through the model's
``set_interpolation`` as the viewer slider does); rows are cameras.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402


def load(config: Path):
    from cagegs_ns.ns.config_io import eval_setup_any_run

    _, pipeline, _, _ = eval_setup_any_run(config, test_mode="inference")
    pipeline.model.eval()
    return pipeline


@torch.no_grad()
def render(pipeline, cams: list[int]) -> list:
    model = pipeline.model
    cameras = pipeline.datamanager.train_dataset.cameras
    out = []
    for i in cams:
        cam = cameras[i : i + 1].to(model.device)
        rgb = model.get_outputs_for_camera(cam)["rgb"]
        out.append(rgb.clamp(0, 1).cpu().numpy())
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--cams", type=int, nargs="+", default=[0, 17, 42])
    ap.add_argument("--run", action="append", required=True, help="label=config.yml")
    ap.add_argument("--lambdas", type=float, nargs="*", default=None)
    ap.add_argument("--title", default="")
    args = ap.parse_args()

    columns: list[tuple[str, list]] = []
    timings = []
    for spec in args.run:
        label, cfg = spec.split("=", 1)
        pipeline = load(Path(cfg))
        if args.lambdas:
            for lam in args.lambdas:
                torch.cuda.synchronize()
                t0 = time.perf_counter()
                pipeline.model.set_interpolation(lam)
                torch.cuda.synchronize()
                timings.append((lam, time.perf_counter() - t0))
                columns.append((f"{label} λ={lam:g}", render(pipeline, args.cams)))
        else:
            columns.append((label, render(pipeline, args.cams)))
        del pipeline
        torch.cuda.empty_cache()

    rows, cols = len(args.cams), len(columns)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for c, (label, imgs) in enumerate(columns):
        for r, img in enumerate(imgs):
            ax = axes[r][c]
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(label, fontsize=11)
            if c == 0:
                ax.set_ylabel(f"camera {args.cams[r]}")
    if args.title:
        fig.suptitle(args.title)
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out} ({rows}x{cols})")
    for lam, dt in timings:
        print(f"set_interpolation({lam:g}) took {dt * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
