"""Cage learning on one GPU in three step modes, in one process: CUDA graphs and two eager variants.

The problem is the end-to-end one of ``bench_e2e.py``: 30,000 opacity-weighted samples of the
package's procedural splat against 30,000 samples of its procedural target mesh, default
``CageLearnConfig`` (300 network steps + 200 refinement steps). Modes:

    graph            the default on CUDA: each stage's step captured once as a CUDA graph and
                     replayed, with the sync-free 3x3 kernels capture needs (closed-form
                     eigenvectors, adjugate inverse iteration)
    eager            the same steps launched op by op (``cuda_graph=False``), with
                     ``torch.linalg.eigh`` / ``solve`` for the patch normals
    eager_sync_free  eager, with the sync-free 3x3 kernels

(The committed H100 result was run before eager steps switched back to the solvers: there its
"eager" row is today's ``eager_sync_free`` and its "eager_eigh" row today's ``eager``.)

A first untimed run warms up the process (CUDA kernels, cuBLAS). Each mode then runs ``--repeats``
times; the median is reported with the Chamfer distance after learning (normalised frame).

Usage: ``python benchmarks/bench_learn_modes.py [--device cuda] [--repeats 2] [--out PATH]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from _machine import machine_info, machine_slug  # noqa: E402


def _problem(device: torch.device):
    import trimesh

    from cagegs_ns.example import make_procedural_splats, make_procedural_target_mesh
    from cagegs_ns.targets import sample_source_points

    splats = make_procedural_splats(n=200_000, sh_degree=0, seed=0).to(device)
    src = sample_source_points(splats, 30_000, seed=0)
    pts, _ = trimesh.sample.sample_surface(make_procedural_target_mesh(), 30_000, seed=7)
    return src, torch.as_tensor(pts, dtype=torch.float64, device=device)


def _run(src, tgt, mode: str) -> dict:
    from cagegs_ns.cage import losses as L
    from cagegs_ns.cage.learn import CageLearnConfig, learn_cages

    original = L._sync_free
    if mode == "eager_sync_free":
        L._sync_free = lambda t: t.is_cuda
    try:
        if src.is_cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        learned = learn_cages(src, tgt, CageLearnConfig(cuda_graph=mode == "graph"), progress=False)
        if src.is_cuda:
            torch.cuda.synchronize()
        seconds = time.perf_counter() - t0
    finally:
        L._sync_free = original
    return {
        "seconds": seconds,
        "timings": learned.timings,
        "cuda_graph": learned.cuda_graph,
        "chamfer_before": learned.chamfer_before,
        "chamfer_after": learned.chamfer_after,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--modes", nargs="+", default=["graph", "eager", "eager_sync_free"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    device = torch.device(args.device)
    src, tgt = _problem(device)
    t0 = time.perf_counter()
    first = _run(src, tgt, args.modes[0])
    first["mode"] = args.modes[0]
    first_s = time.perf_counter() - t0
    rows = []
    for mode in args.modes:
        runs = [_run(src, tgt, mode) for _ in range(args.repeats)]
        secs = [r["seconds"] for r in runs]
        row = {
            "mode": mode,
            "median_s": statistics.median(secs),
            "seconds": secs,
            "cuda_graph": runs[-1]["cuda_graph"],
            "per_network_step_s": runs[-1]["timings"]["per_step"],
            "refine_s": runs[-1]["timings"]["refine"],
            "setup_s": runs[-1]["timings"]["setup"],
            "chamfer_after": [r["chamfer_after"] for r in runs],
            "chamfer_before": runs[-1]["chamfer_before"],
        }
        rows.append(row)
        print(
            f"{mode:11s} median {row['median_s']:6.2f} s  network step {1e3 * row['per_network_step_s']:6.2f} ms  "
            f"refine {row['refine_s']:5.2f} s  graph {row['cuda_graph']}  chamfer after {row['chamfer_after']}",
            flush=True,
        )
    result = {"machine": machine_info(device), "first_run_s": first_s, "first_run": first, "rows": rows}
    out = args.out or REPO / "benchmarks" / "results" / f"learn_modes_{machine_slug(device)}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"first run (cold) {first_s:.2f} s; wrote {out}")


if __name__ == "__main__":
    main()
