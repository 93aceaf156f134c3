"""Cold start of cage learning and deformation in a fresh process, phase by phase.

Times, in this one fresh process and CUDA-synchronised on a GPU: ``import torch``, the CUDA
context (first kernel), the package's imports, the inputs (the procedural splat of N Gaussians,
its samples and the procedural target; not part of a real job's cold start), the fused kernel's
load (or build), then ``learn_cages`` with its own phases (template fit, network creation,
optimiser, first MVC of the sample pool, each stage's first step and CUDA-graph capture) and
``deform_splats`` twice (cold, then warm). Writes ``benchmarks/results/cold_start_<machine>.json``.

Usage:
    python benchmarks/bench_cold_start.py --device cuda --n 200000
    python benchmarks/bench_cold_start.py --device cpu --n 20000 --steps 30 --refine-steps 10
"""

from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    ap.add_argument("--n", type=int, default=200_000, help="Gaussians of the procedural source")
    ap.add_argument("--steps", type=int, default=None, help="network steps (default: the learning default)")
    ap.add_argument("--refine-steps", type=int, default=None, help="refinement steps (default: the default)")
    ap.add_argument(
        "--threads", type=int, default=None, help="CPU threads (default: configure_threads' choice)"
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    phases: dict[str, float] = {}

    def lap(name: str, t0: float) -> float:
        if args.device == "cuda" and "torch" in sys.modules and sys.modules["torch"].cuda.is_initialized():
            sys.modules["torch"].cuda.synchronize()
        now = time.perf_counter()
        phases[name] = now - t0
        print(f"{name:32s} {phases[name]:8.3f} s", flush=True)
        return now

    t = time.perf_counter()
    phases["interpreter_to_main"] = t - T_START
    import torch

    t = lap("import_torch", t)
    if args.device == "cuda":
        torch.cuda.init()
        torch.zeros(1, device="cuda").add_(1)
        t = lap("cuda_context_first_kernel", t)
    sys.path.insert(0, str(REPO))
    from dataclasses import replace

    from cagegs_ns.cage.learn import CageLearnConfig, learn_cages
    from cagegs_ns.example import make_procedural_splats, make_procedural_target_mesh
    from cagegs_ns.ops import native
    from cagegs_ns.ops.deform import DeformSettings, deform_splats
    from cagegs_ns.targets import load_target, sample_source_points
    from cagegs_ns.threads import configure_threads

    threads = configure_threads(args.threads)
    t = lap("import_cagegs_ns", t)
    splats = make_procedural_splats(n=args.n, sh_degree=3, seed=0)
    src = sample_source_points(splats, 30_000, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        make_procedural_target_mesh().export(Path(tmp) / "target.obj")
        tgt = load_target(Path(tmp) / "target.obj", num_samples=30_000, seed=1).points
    splats = splats.to(args.device)
    t = lap("inputs_not_a_job_cost", t)
    kernel = native.available(args.device)
    t = lap("native_kernel_load_or_build", t)
    cfg = CageLearnConfig()
    if args.steps is not None:
        cfg = replace(cfg, num_steps=args.steps)
    if args.refine_steps is not None:
        cfg = replace(cfg, refine_steps=args.refine_steps)
    learned = learn_cages(src.to(args.device), tgt.to(args.device), cfg, progress=False)
    t = lap("learn_cages", t)
    for key, value in learned.timings.items():
        print(f"  learn_cages.{key:28s} {value:8.3f} s", flush=True)
    _, _, _ = deform_splats(splats, learned.cage_src, learned.cage_dst, DeformSettings())
    t = lap("deform_splats_cold", t)
    _, _, _ = deform_splats(splats, learned.cage_src, learned.cage_dst, DeformSettings())
    t = lap("deform_splats_warm", t)
    phases["total_since_interpreter_start"] = time.perf_counter() - T_START
    print(f"{'total_since_interpreter_start':32s} {phases['total_since_interpreter_start']:8.3f} s")

    sys.path.insert(0, str(REPO / "benchmarks"))
    from _machine import machine_info, machine_slug, portable_command

    out = args.out or REPO / "benchmarks" / "results" / f"cold_start_{machine_slug(args.device)}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": machine_info(args.device),
        "command": portable_command([sys.executable, *sys.argv]),
        "device": args.device,
        "num_gaussians": args.n,
        "threads": threads,
        "native_kernel": kernel,
        "learning_steps": [cfg.num_steps, cfg.refine_steps],
        "cuda_graph": learned.cuda_graph,
        "phases_s": phases,
        "learn_timings_s": learned.timings,
    }
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
