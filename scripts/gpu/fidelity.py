"""Texture fidelity against exact ground truth (issue 7): a textured mesh, deformed by a known cage map.

Stages (``scripts/gpu/fidelity.sh`` runs them in order on the GPU machine):

    dataset   render the textured mesh (unlit, moderngl over EGL) from N views on a sphere into a
              nerfstudio dataset (RGBA PNGs + transforms.json, OPENCV cameras, OpenGL c2w), in the
              mesh's normalised frame (bbox centre at 0, largest half-extent 1);
    (ns-train splatfacto on that dataset, frame kept: --orientation-method none ...)
    cages     fit the 42-vertex template around the splat's centres and the mesh, and deform its
              vertices by a smooth known map (stretch along the length, bend, taper);
    (ns-cage-deform --source-cage A --deformed-cage B in each mode)
    evaluate  apply the same MVC cage map to the (refined) mesh vertices, render the deformed mesh and
              every deformed run from the same held-out cameras, and compare: PSNR, PSNR on the
              object, SSIM, LPIPS (when real weights are on the machine), Chamfer; the undeformed
              splat against the undeformed mesh is the ceiling. Writes JSON, Markdown and a PNG.

Usage:
    python scripts/gpu/fidelity.py dataset --mesh truck.glb --out DATA [--views 100 --size 400]
    python scripts/gpu/fidelity.py cages --data DATA --config SRC/config.yml --out CAGES
    python scripts/gpu/fidelity.py evaluate --data DATA --cages CAGES --ceiling SRC/config.yml \\
        --row "ours (exact J + SH)=RUNS/ours/config.yml" ... --out-json results/fidelity_h100.json

Everything but the splat renders runs on a CPU too (Mesa llvmpipe gives EGL).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from cagegs_ns.cage.known_map import known_cage_map as known_map  # noqa: E402
from cagegs_ns.eval.cameras import CameraSet, framing_distance, orbit_cameras, write_transforms  # noqa: E402
from cagegs_ns.eval.mesh_render import (  # noqa: E402
    MeshRenderer,
    TexturedMesh,
    composite,
    load_textured_mesh,
    refine_mesh,
    to_straight_u8,
)
from cagegs_ns.types import Cage  # noqa: E402

BENCH_FILE = "bench.json"
TRAIN_OFFSET, TEST_OFFSET = 0.5, 0.0
"""Orbit offsets of the training and held-out views (disjoint, interleaved spirals)."""


# --------------------------------------------------------------------------------------------------
# stage 1: dataset
# --------------------------------------------------------------------------------------------------


def prepare_mesh(meta: dict) -> TexturedMesh:
    """The benchmark mesh of a bench.json: loaded, normalised with the stored centre/scale, refined."""
    mesh = load_textured_mesh(meta["mesh"], meta.get("texture"))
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
    mesh_path: Path,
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

    raw = load_textured_mesh(mesh_path, texture)
    lo, hi = raw.bounds()
    center = 0.5 * (lo + hi)
    scale = 1.0 / float(0.5 * (hi - lo).max())
    meta = {
        "mesh": str(Path(mesh_path).resolve()),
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
    write_transforms(out, cams, names, extra={"cagegs_fidelity": "rendered by scripts/gpu/fidelity.py"})
    (out / BENCH_FILE).write_text(json.dumps(meta, indent=1))
    return meta


# --------------------------------------------------------------------------------------------------
# stage 2: the known cage map
# --------------------------------------------------------------------------------------------------


def make_cages(
    config: Path, data: Path, out: Path, margin: float = 0.1, axis: int = 0, up: int = 1, **map_kwargs: float
) -> tuple[Cage, Cage]:
    """Fit the template around the splat's opaque centres and the mesh (run frame); deform it; write both."""
    from cagegs_ns.cage.template import fit_template, icosphere
    from cagegs_ns.eval.render import points_to_run_frame
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.mesh import write_obj

    meta = json.loads((data / BENCH_FILE).read_text())
    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config))
    keep = (torch.sigmoid(splats.opacities[:, 0]) > 0.3) & torch.isfinite(splats.means).all(1)
    pts = splats.means[keep].double()
    if len(pts) == 0:
        raise ValueError(f"{config}: no opaque Gaussians to fit a cage around")
    med = pts.median(0).values
    r = (pts - med).norm(dim=1)
    core = pts[r <= torch.quantile(r, 0.995)]  # ignore the most distant floaters
    mesh_verts = torch.from_numpy(points_to_run_frame(prepare_mesh(meta).all_verts(), config))
    stride = max(1, len(mesh_verts) // 50_000)
    cage_s = fit_template(icosphere(42), torch.cat([core, mesh_verts[::stride]]), margin=margin)
    cage_d = Cage(known_map(cage_s.verts, axis, up, **map_kwargs), cage_s.faces)
    out.mkdir(parents=True, exist_ok=True)
    write_obj(out / "source_cage.obj", cage_s.verts, cage_s.faces)
    write_obj(out / "deformed_cage.obj", cage_d.verts, cage_d.faces)
    (out / "cage_map.json").write_text(
        json.dumps(
            {"axis": axis, "up": up, "margin": margin, **map_kwargs, "source_run": str(config)}, indent=1
        )
    )
    return cage_s, cage_d


# --------------------------------------------------------------------------------------------------
# stage 3: evaluation
# --------------------------------------------------------------------------------------------------


def mvc_map(points: np.ndarray, cage_s: Cage, cage_d: Cage, device: str = "cpu") -> np.ndarray:
    """Map points through the cage pair with mean value coordinates: x' = φ(x)·C_d (float64)."""
    from cagegs_ns.ops.mvc import default_chunk_elements, mean_value_coordinates_chunked

    dev = torch.device(device)
    p = torch.from_numpy(np.asarray(points, dtype=np.float64)).to(dev)
    phi, _ = mean_value_coordinates_chunked(
        p, cage_s.verts.to(dev), cage_s.faces.to(dev), chunk_elements=default_chunk_elements(dev)
    )
    return (phi @ cage_d.verts.to(dev, torch.float64)).cpu().numpy()


def eval_cameras(meshes: list[TexturedMesh], num: int, fov: float, size: int) -> CameraSet:
    """Held-out cameras around the union of the meshes' bounding boxes, framing all of them."""
    lo = np.min([m.bounds()[0] for m in meshes], axis=0)
    hi = np.max([m.bounds()[1] for m in meshes], axis=0)
    center = 0.5 * (lo + hi)
    radius = float(max(np.linalg.norm(m.all_verts() - center, axis=1).max() for m in meshes))
    dist = framing_distance(radius, fov, margin=1.05)
    return orbit_cameras(
        num, center, dist, fov, size, min_elevation_deg=-20.0, max_elevation_deg=75.0, offset=TEST_OFFSET
    )


def image_metrics(
    pred: torch.Tensor,
    acc: torch.Tensor,
    gt_rgba: np.ndarray,
    background: tuple[float, float, float],
    lpips=None,
) -> dict:
    """PSNR, PSNR on the object (GT alpha or render opacity > 0.01), SSIM and LPIPS, mean over views.

    Args:
        pred: [C, H, W, 3] renders in [0, 1], composited on ``background``.
        acc: [C, H, W] render opacity.
        gt_rgba: [C, H, W, 4] premultiplied ground truth (:class:`MeshRenderer`).
        background: RGB of the background.
        lpips: a :class:`cagegs_ns.eval.metrics.Lpips` or None.

    Returns:
        Means over views and the per-view PSNR list.
    """
    from cagegs_ns.eval.metrics import psnr, ssim

    gt = torch.from_numpy(composite(gt_rgba, background)).float()
    mask = torch.from_numpy(gt_rgba[..., 3] > 0.01) | (acc > 0.01)
    p = psnr(pred, gt)
    out = {
        "psnr": float(p.mean()),
        "psnr_object": float(psnr(pred, gt, mask=mask).mean()),
        "ssim": float(ssim(pred, gt).mean()),
        "lpips": float(lpips(pred, gt).mean()) if lpips is not None else None,
        "psnr_per_view": [float(v) for v in p],
    }
    return out


def mesh_chamfer(mesh: TexturedMesh, means: torch.Tensor, opacities: torch.Tensor) -> float:
    """Protocol Chamfer between the opaque Gaussian centres and the mesh surface (same frame)."""
    import trimesh

    from cagegs_ns.eval.metrics import protocol_chamfer, sample_gaussian_means, sample_mesh_surface

    offsets = np.cumsum([0] + [len(p.verts) for p in mesh.parts])[:-1]
    faces = np.concatenate([p.faces + o for p, o in zip(mesh.parts, offsets, strict=True)])
    tm = trimesh.Trimesh(mesh.all_verts(), faces, process=False)
    return protocol_chamfer(sample_gaussian_means(means, opacities, seed=0), sample_mesh_surface(tm, seed=1))


def gpu_slug() -> str:
    """A short name of the GPU for file names (h100, h200, ...; cpu without one)."""
    if not torch.cuda.is_available():
        return "cpu"
    name = torch.cuda.get_device_name(0).lower()
    for key in ("h200", "h100", "a100", "l40s", "a6000", "4090", "3090"):
        if key in name:
            return key
    return "".join(ch if ch.isalnum() else "_" for ch in name).strip("_")


def write_markdown(results: dict, path: Path) -> str:
    """The results table as Markdown (also returned)."""

    def f(v, fmt):
        return "—" if v is None else format(v, fmt)

    lines = [
        f"### Texture fidelity against exact ground truth — {Path(results['mesh']).name} ({results['device']})",
        "",
        f"Splatfacto trained {results['train_iterations']} steps on {results['train_views']} unlit renders "
        f"({results['size']}×{results['size']}) of the mesh; the same MVC cage map (stretch {results['cage_map']['stretch']}, "
        f"bend {results['cage_map']['bend']}, taper {results['cage_map']['taper']}) applied to the splat and to the "
        f"refined mesh ({results['mesh_faces']:,} faces); {results['test_views']} held-out cameras, "
        f"{results['background']} background. PSNR (object) counts only pixels covered by the mesh or the splat. "
        "Chamfer: pairs.json protocol, opaque Gaussian centres vs mesh surface.",
        "",
        "| | PSNR ↑ | PSNR (object) ↑ | SSIM ↑ | LPIPS ↓ | Chamfer ↓ |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in results["rows"]:
        lines.append(
            f"| {row['label']} | {row['psnr']:.2f} | {row['psnr_object']:.2f} | {row['ssim']:.4f} | "
            f"{f(row['lpips'], '.4f')} | {f(row.get('chamfer'), '.2e')} |"
        )
    if results.get("lpips_unavailable"):
        lines += ["", f"LPIPS: {results['lpips_unavailable']}"]
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


def comparison_png(
    path: Path, gt: list[np.ndarray], columns: list[tuple[str, np.ndarray]], views: list[int]
) -> None:
    """Rows: the chosen views, then a zoom of each; columns: ground truth then every row's renders."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [("ground truth (mesh)", np.stack(gt))] + columns
    nrow, ncol = 2 * len(views), len(cols)
    fig, axes = plt.subplots(nrow, ncol, figsize=(2.6 * ncol, 2.6 * nrow), squeeze=False)
    for r, v in enumerate(views):
        ref = np.asarray(cols[0][1][v])
        fg = np.abs(ref - ref[0, 0]).sum(-1) > 0.02  # pixels that differ from the corner's background
        ys, xs = np.nonzero(fg) if fg.any() else np.nonzero(np.ones(ref.shape[:2], dtype=bool))
        cy, cx = int(np.median(ys)), int(np.median(xs))
        half = max(8, ref.shape[0] // 8)
        y0, x0 = (
            np.clip(cy - half, 0, ref.shape[0] - 2 * half),
            np.clip(cx - half, 0, ref.shape[1] - 2 * half),
        )
        for c, (label, imgs) in enumerate(cols):
            img = np.clip(np.asarray(imgs[v]), 0, 1)
            axes[2 * r][c].imshow(img)
            axes[2 * r + 1][c].imshow(img[y0 : y0 + 2 * half, x0 : x0 + 2 * half], interpolation="nearest")
            for ax in (axes[2 * r][c], axes[2 * r + 1][c]):
                ax.set_xticks([])
                ax.set_yticks([])
            if r == 0:
                axes[0][c].set_title(label, fontsize=9)
        axes[2 * r][0].set_ylabel(f"view {v}")
        axes[2 * r + 1][0].set_ylabel(f"view {v}, zoom")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def evaluate(args: argparse.Namespace) -> dict:
    """Stage 3 (see the module docstring); writes JSON, Markdown and PNG; returns the results."""
    from cagegs_ns.eval.metrics import Lpips, lpips_status
    from cagegs_ns.eval.render import load_pipeline, points_to_run_frame, render_pipeline, require_cuda
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.config_peek import peek_config
    from cagegs_ns.io.mesh import read_cage

    require_cuda("rendering the splats for the fidelity benchmark")
    t0 = time.perf_counter()
    meta = json.loads((args.data / BENCH_FILE).read_text())
    cage_s, cage_d = read_cage(args.cages / "source_cage.obj"), read_cage(args.cages / "deformed_cage.obj")
    cage_map = json.loads((args.cages / "cage_map.json").read_text())
    bg = (1.0, 1.0, 1.0) if args.background == "white" else (0.0, 0.0, 0.0)

    mesh = prepare_mesh(meta)
    mesh = mesh.with_verts(points_to_run_frame(mesh.all_verts(), args.ceiling))
    mesh_d = mesh.with_verts(mvc_map(mesh.all_verts(), cage_s, cage_d, "cuda"))
    size = args.size or int(meta["size"])
    cams = eval_cameras([mesh, mesh_d], args.test_views, float(meta["fov"]), size)
    renderer = MeshRenderer(ssaa=int(meta.get("ssaa", 2)))
    gt_src, gt_dfm = renderer.render(mesh, cams), renderer.render(mesh_d, cams)
    renderer.release()

    ok, why = lpips_status()
    lpips = Lpips("cuda") if ok else None
    rows, columns = [], []
    specs = [("undeformed splat vs undeformed mesh (ceiling)", args.ceiling, gt_src, mesh)]
    specs += [(label, Path(cfg), gt_dfm, mesh_d) for label, cfg in (r.split("=", 1) for r in args.row)]
    for label, cfg, gt, ref_mesh in specs:
        pipeline = load_pipeline(cfg, args.background)
        t1 = time.perf_counter()
        rgb, acc = render_pipeline(pipeline, cams)  # cams are in the run frame already
        dt = time.perf_counter() - t1
        del pipeline
        torch.cuda.empty_cache()
        _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(cfg))
        row = {"label": label, "config": str(cfg), "num_gaussians": splats.num, "render_seconds": dt}
        row.update(image_metrics(rgb, acc, gt, bg, lpips))
        row["chamfer"] = mesh_chamfer(ref_mesh, splats.means, splats.opacities)
        rows.append(row)
        columns.append((label.split(" (")[0] if "ceiling" not in label else "undeformed splat", rgb.numpy()))
        print(
            f"{label}: PSNR {row['psnr']:.2f} (object {row['psnr_object']:.2f}) SSIM {row['ssim']:.4f}",
            flush=True,
        )

    src_cfg = peek_config(args.ceiling)
    slug = gpu_slug()
    results = {
        "benchmark": "texture fidelity against exact ground truth (issue 7)",
        "device": torch.cuda.get_device_name(0),
        "gpu": slug,
        "mesh": meta["mesh"],
        "mesh_faces": mesh.num_faces,
        "train_views": meta["views"],
        "train_iterations": src_cfg.get("max_num_iterations"),
        "size": size,
        "test_views": args.test_views,
        "background": args.background,
        "renderer": meta.get("renderer"),
        "cage_map": cage_map,
        "lpips_unavailable": None if ok else why,
        "rows": rows,
        "seconds": time.perf_counter() - t0,
    }
    out_json = args.out_json or REPO / "benchmarks" / "results" / f"fidelity_{slug}.json"
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(results, indent=1))
    print(write_markdown(results, out_json.with_suffix(".md")))
    views = [0, len(cams) // 2] if len(cams) > 1 else [0]
    # Deformed rows only: they share the deformed ground truth.
    comparison_png(out_json.with_suffix(".png"), list(composite(gt_dfm, bg)), columns[1:], views)
    return results


# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    d = sub.add_parser("dataset", help="render the textured mesh into a nerfstudio dataset")
    d.add_argument("--mesh", type=Path, required=True)
    d.add_argument("--texture", type=Path, default=None, help="texture image for parts with UVs (mujoco mug)")
    d.add_argument("--out", type=Path, required=True)
    d.add_argument("--views", type=int, default=100)
    d.add_argument("--size", type=int, default=400)
    d.add_argument("--fov", type=float, default=40.0)
    d.add_argument("--ssaa", type=int, default=2)
    d.add_argument(
        "--max-edge", type=float, default=0.03, help="refine edges to this length (normalised frame)"
    )
    c = sub.add_parser("cages", help="fit the cage around the trained splat and deform it by the known map")
    c.add_argument("--data", type=Path, required=True)
    c.add_argument("--config", type=Path, required=True)
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--margin", type=float, default=0.1)
    c.add_argument("--axis", default="x", choices=["x", "y", "z"])
    c.add_argument("--up", default="y", choices=["x", "y", "z"])
    c.add_argument("--stretch", type=float, default=1.3)
    c.add_argument("--bend", type=float, default=0.3)
    c.add_argument("--taper", type=float, default=0.25)
    e = sub.add_parser("evaluate", help="render and compare (CUDA)")
    e.add_argument("--data", type=Path, required=True)
    e.add_argument("--cages", type=Path, required=True)
    e.add_argument("--ceiling", type=Path, required=True, help="the undeformed source run's config.yml")
    e.add_argument("--row", action="append", default=[], help="label=config.yml of a deformed run")
    e.add_argument("--test-views", type=int, default=24)
    e.add_argument("--size", type=int, default=None, help="eval image size (default: the dataset's)")
    e.add_argument("--background", default="black", choices=["white", "black"])
    e.add_argument("--out-json", type=Path, default=None)
    args = ap.parse_args(argv)

    if args.stage == "dataset":
        meta = write_dataset(
            args.out, args.mesh, args.texture, args.views, args.size, args.fov, args.ssaa, args.max_edge
        )
        print(
            f"dataset {args.out}: {meta['views']} views {meta['size']}px, mesh {meta['faces'][0]:,} -> "
            f"{meta['faces'][1]:,} faces, rendered in {meta['render_seconds']:.1f}s on {meta['renderer']}"
        )
    elif args.stage == "cages":
        xyz = "xyz"
        cs, cd = make_cages(
            args.config, args.data, args.out, args.margin, xyz.index(args.axis), xyz.index(args.up),
            stretch=args.stretch, bend=args.bend, taper=args.taper,
        )  # fmt: skip
        ext = (cd.verts.amax(0) - cd.verts.amin(0)) / (cs.verts.amax(0) - cs.verts.amin(0))
        print(
            f"cages in {args.out}: {cs.num_verts} vertices, extent ratio {[round(float(x), 3) for x in ext]}"
        )
    else:
        evaluate(args)


if __name__ == "__main__":
    main()
