"""Timing of cage learning (and the deformation it drives) for a 200k-Gaussian source.

The source is a mesh turned into N flat Gaussians with SH degree 3 (``cagegs_ns.eval.mesh_splats``); the
target is another mesh of the same category. Stages timed: opacity-weighted source sampling,
target loading, ``learn_cages`` (default settings; its own setup / learn / eval split), and
``cagegs_ns.ops.deform.deform_splats`` on all N Gaussians when that module is importable.

Run: ``python benchmarks/bench_learn.py [--num 200000] [--threads 2] [--device cpu] [--machine NAME]``.
Writes ``benchmarks/results/learn_<machine>.json`` (``benchmarks/make_readme.py`` turns it into the tables of
``benchmarks/README.md``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from _machine import load_average, machine_info, machine_slug  # noqa: E402

from cagegs_ns.cage.learn import CageLearnConfig, learn_cages  # noqa: E402
from cagegs_ns.eval.mesh_splats import load_mesh, mesh_to_splats  # noqa: E402
from cagegs_ns.targets import load_target, sample_source_points  # noqa: E402

DATA = REPO.parent / "shared" / "data"
SOURCE = "meshes/animal/cow_ajx.obj"
TARGET = "meshes/animal/spot_ajx.obj"
TARGET_YAW = 270.0


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num", type=int, default=200_000, help="Gaussians in the source")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--machine", default=None)
    parser.add_argument("--no-deform", action="store_true", help="skip deform_splats")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    load_start = load_average()
    device = torch.device(args.device)
    machine = args.machine or machine_slug(device)
    times: dict[str, float] = {}

    t = time.perf_counter()
    splats = mesh_to_splats(*load_mesh(DATA / SOURCE), num=args.num, seed=0, sh_degree=3).to(device)
    times["make_source_splats"] = time.perf_counter() - t

    _sync(device)
    t = time.perf_counter()
    src = sample_source_points(splats, 30000, seed=0)
    _sync(device)
    times["sample_source_points"] = time.perf_counter() - t

    t = time.perf_counter()
    tgt = load_target(DATA / TARGET, num_samples=30000, seed=7, yaw_deg=TARGET_YAW).points.to(device)
    times["load_target"] = time.perf_counter() - t

    cfg = CageLearnConfig()
    _sync(device)
    t = time.perf_counter()
    learned = learn_cages(src, tgt, cfg, progress=False)
    _sync(device)
    times["learn_cages"] = time.perf_counter() - t
    for k, v in learned.timings.items():
        times[f"learn_cages.{k}"] = v

    deform_stats = None
    if not args.no_deform:
        try:
            from cagegs_ns.ops.deform import DeformSettings, deform_splats
        except ImportError:
            deform_splats = None
        if deform_splats is not None:
            _sync(device)
            t = time.perf_counter()
            _, _, stats = deform_splats(splats, learned.cage_src, learned.cage_dst, DeformSettings())
            _sync(device)
            times["deform_splats"] = time.perf_counter() - t
            deform_stats = {k: v for k, v in stats.items() if isinstance(v, (int, float, str, dict))}

    times["learn_plus_deform"] = times["learn_cages"] + times.get("deform_splats", 0.0)
    meta = {
        "machine": machine,
        **machine_info(device),
        "load_average_1_5_15min": load_start,
        "load_average_at_end": load_average(),
        "num_gaussians": args.num,
        "source": SOURCE,
        "target": TARGET,
        "config": asdict(cfg),
        "chamfer_normalised_before_after": [learned.chamfer_before, learned.chamfer_after],
    }
    out = REPO / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"learn_{machine}.json").write_text(
        json.dumps({"meta": meta, "seconds": times, "deform_stats": deform_stats}, indent=1, default=str)
    )
    lines = [
        f"# Cage learning for {args.num} Gaussians — {machine} ({args.device}, {args.threads} threads)",
        "",
        f"Load average (1/5/15 min) at start {load_start}, at end {meta['load_average_at_end']}: on a shared",
        "machine the seconds are upper bounds.",
        "",
        "| stage | seconds |",
        "|---|---|",
    ] + [f"| {k} | {v:.2f} |" for k, v in times.items()]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
