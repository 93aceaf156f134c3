"""The whole job through the library API, several times in one process: cold, then warm.

``cagegs_ns.run(Job(...))`` on the same source and target ``--repeats`` times in this process (the
first pays the CUDA context, kernel loads and lazy imports; the later ones are what a warm process,
e.g. a notebook or a server, pays). The source is a splatfacto run (``--config``; a new run is
written each time) or a 3DGS .ply (``--ply``; a .ply is written). Writes a JSON with each run's
wall clock and stage timings, the machine, the load averages and the command.

Usage:
    python benchmarks/bench_warm.py --device cuda --config outputs/.../config.yml --target mesh.obj
    python benchmarks/bench_warm.py --device cpu --ply src.ply --target mesh.obj --steps 30 --refine-steps 10
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", type=Path, help="a splatfacto run's config.yml")
    src.add_argument("--ply", type=Path, help="a 3DGS .ply")
    ap.add_argument("--target", type=Path, required=True)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--steps", type=int, default=None, help="network steps (default: the preset's)")
    ap.add_argument("--refine-steps", type=int, default=None, help="refinement steps (default: the preset's)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    import torch
    from _machine import load_average, machine_info, machine_slug, portable_command

    from cagegs_ns import Job, Output, Runtime, Source, Target, run

    tmp = Path(tempfile.mkdtemp(prefix="cagegs_bench_warm_"))
    rows = []
    for r in range(args.repeats):
        output = (
            Output(output_dir=tmp / "runs", timestamp=f"warm_{r}", report_png=True)
            if args.config
            else Output(output_ply=tmp / f"out_{r}.ply")
        )
        job = Job.from_preset(
            args.preset,
            source=Source(config=args.config, ply=args.ply),
            target=Target(path=args.target),
            output=output,
            runtime=Runtime(device=args.device, threads=args.threads, progress=False),
        )
        learn = job.learn
        if args.steps is not None:
            learn = replace(learn, num_steps=args.steps)
        if args.refine_steps is not None:
            learn = replace(learn, refine_steps=args.refine_steps)
        job = replace(job, learn=learn)
        load = load_average()
        if args.device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        outcome = run(job)
        if args.device == "cuda":
            torch.cuda.synchronize()
        wall = time.perf_counter() - t0
        rows.append(
            {
                "repeat": r,
                "wall_s": wall,
                "stages_s": outcome.timings,
                "num_gaussians": outcome.report.get("num_gaussians"),
                "threads": outcome.report.get("runtime", {}).get("threads", outcome.report.get("threads")),
                "load_average_before": load,
                "chamfer_after": outcome.report.get("learning", {}).get("chamfer_after"),
            }
        )
        print(
            f"{'cold' if r == 0 else 'warm'} run {r}: {wall:7.2f}s "
            + " ".join(f"{k} {v:.2f}" for k, v in outcome.timings.items()),
            flush=True,
        )
    info = machine_info(args.device)
    out = args.out or REPO / "benchmarks" / "results" / f"warm_{machine_slug(args.device)}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": info,
        "device": args.device,
        "command": portable_command([sys.executable, *sys.argv]),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "rows": rows,
        "cold_s": rows[0]["wall_s"],
        "warm_s": min(r["wall_s"] for r in rows[1:]) if len(rows) > 1 else None,
    }
    out.write_text(json.dumps(payload, indent=1, default=str))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
