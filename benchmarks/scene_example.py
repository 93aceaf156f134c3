"""The built-in scene deformed by box selection, measured and drawn (CPU; no nerfstudio needed).

Runs the job of ``ns-cage-example`` through the library on the same procedural scene (a textured chair
on a floor, beside a wall and a crate; 24,000 Gaussians), as a .ply in and a .ply out, with the chair
selected by the example's oriented box, then measures what the scene selection promises:

- Gaussians outside the box: bitwise unchanged (count of those that differ);
- floor Gaussians inside the box: largest displacement, as a fraction of the box height;
- the chair's lowest point: its move along the floor's normal, as a fraction of the box height;
- Chamfer distance (the job's normalised frame) of the chair to the target before and after.

Writes ``benchmarks/results/scene_example_cpu.json`` and ``scene_example.png``: the scene's Gaussian
centres, coloured by their base colour, before and after, from one camera, with the box drawn (a point
plot, not a splat render: gsplat needs CUDA).

Usage:
    python benchmarks/scene_example.py [--steps 150 --refine-steps 100] [--out-dir benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_info, portable_command  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
SH_C0 = 0.28209479177387814


def _box_edges(center, rot: np.ndarray, size: np.ndarray) -> list[np.ndarray]:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    corners = np.asarray(center) + (signs * size / 2) @ rot.T
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if int(np.abs(signs[i] - signs[j]).sum()) == 2:  # corners differing in one axis
                edges.append(corners[[i, j]])
    return edges


def _view(
    points: np.ndarray, yaw_deg: float = 35.0, pitch_deg: float = 22.0
) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic screen coordinates [P, 2] and depth [P] (y up scene, camera yawed and tilted down)."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    ry = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
    rx = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
    cam = points @ (rx @ ry).T
    return cam[:, :2], cam[:, 2]


def draw(before, after, box, path: Path, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rot = box.rotation_matrix.double().numpy()
    size = box.size.double().numpy()
    center = box.center_tensor.double().numpy()
    fig = Figure(figsize=(11, 4.6), dpi=110)
    FigureCanvasAgg(fig)
    for k, (splats, name) in enumerate(
        ((before, "source scene"), (after, "deformed (only the box's content moves)"))
    ):
        ax = fig.add_subplot(1, 2, k + 1)
        means = splats.means.double().numpy()
        colour = np.clip(SH_C0 * splats.features_dc.double().numpy() + 0.5, 0, 1)
        xy, depth = _view(means)
        order = np.argsort(depth)  # far first
        ax.scatter(xy[order, 0], xy[order, 1], c=colour[order], s=2.5, marker=".", linewidths=0)
        for e in _box_edges(center, rot, size):
            exy, _ = _view(e)
            ax.plot(exy[:, 0], exy[:, 1], color="tab:red", lw=0.8)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(name, fontsize=10)
    fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.88, wspace=0.02)
    fig.savefig(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150, help="cage-learning steps (the example's)")
    ap.add_argument("--refine-steps", type=int, default=100, help="refinement steps (the example's)")
    ap.add_argument("--out-dir", type=Path, default=RESULTS)
    args = ap.parse_args()

    from cagegs_ns import Job, Output, Runtime, Source, Target, run
    from cagegs_ns.example import make_procedural_scene, make_procedural_target_mesh
    from cagegs_ns.io.ply import write_gaussian_ply
    from cagegs_ns.select import OrientedBox
    from cagegs_ns.threads import configure_threads

    configure_threads(None)
    scene = make_procedural_scene(n=24_000, seed=0)
    params = scene.object_box
    with tempfile.TemporaryDirectory() as tmp:
        src, target, out = Path(tmp) / "scene.ply", Path(tmp) / "target.obj", Path(tmp) / "deformed.ply"
        write_gaussian_ply(src, scene.splats)
        make_procedural_target_mesh().export(target)
        job = Job(source=Source(ply=src), target=Target(path=target), runtime=Runtime(device="cpu", seed=0))
        job.selection.obb_center, job.selection.obb_rotation, job.selection.obb_scale = (
            params.center,
            params.rotation,
            params.scale,
        )
        job.learn.num_steps, job.learn.refine_steps = args.steps, args.refine_steps
        job.output = Output(output_ply=out, report_png=False)
        t0 = time.perf_counter()
        outcome = run(job)
        seconds = time.perf_counter() - t0
    before, after = scene.splats, outcome.splats
    box = OrientedBox.from_flags(params.center, params.rotation, params.scale)
    inside = box.within(before.means.float()).numpy()
    height = float(box.size[1])  # the box's y axis is the scene's up (the example's box is not rotated)
    same = np.ones(before.num, dtype=bool)
    for name, a in before.as_dict().items():
        b = after.as_dict()[name]
        same &= (a == b).reshape(a.shape[0], -1).all(1).numpy()
    floor_in = scene.floor_mask & inside
    move = (after.means.double() - before.means.double()).norm(dim=1).numpy()
    obj = scene.object_mask
    low_before = float(before.means[obj, 1].min())
    low_after = float(after.means[obj, 1].min())
    learning = outcome.report.get("learning", {})
    checks = {
        "gaussians": int(before.num),
        "in_box": int(inside.sum()),
        "outside_box_changed": int((~same & ~inside).sum()),
        "floor_in_box": int(floor_in.sum()),
        "floor_in_box_max_move_of_box_height": float(move[floor_in].max() / height)
        if floor_in.any()
        else 0.0,
        "object_lowest_point_move_of_box_height": abs(low_after - low_before) / height,
        "chamfer_before": learning.get("chamfer_before"),
        "chamfer_after": learning.get("chamfer_after"),
        "job_seconds": seconds,
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    ch = (
        f"Chamfer {checks['chamfer_before']:.4f} → {checks['chamfer_after']:.4f}; "
        if checks["chamfer_before"] is not None and checks["chamfer_after"] is not None
        else ""
    )
    title = (
        f"{ch}outside the box: {checks['outside_box_changed']} of {before.num - int(inside.sum()):,} Gaussians "
        f"changed; floor in the box moved ≤ {100 * checks['floor_in_box_max_move_of_box_height']:.2f} % of the "
        f"box height; chair's base {100 * checks['object_lowest_point_move_of_box_height']:.2f} %"
    )
    draw(before, after, box, args.out_dir / "scene_example.png", title)
    payload = {
        "machine": {"device": "cpu", **machine_info(torch.device("cpu"))},
        "command": portable_command(["python", *sys.argv]),
        "steps": [args.steps, args.refine_steps],
        "checks": checks,
    }
    (args.out_dir / "scene_example_cpu.json").write_text(json.dumps(payload, indent=2))
    print(json.dumps(checks, indent=2))


if __name__ == "__main__":
    main()
