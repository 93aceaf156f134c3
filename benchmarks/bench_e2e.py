"""End-to-end timing of ``ns-cage-deform`` (load → cage learning → MVC → J → covariance → write).

Runs the job in-process, split by stage, for a real run (``--load-config``) and/or synthetic
sources of N Gaussians (the package's procedural splat written to a .ply), with the exact Jacobian
and the paper's sampled scheme in the same process. Each case runs twice; the second (warm) run is
reported and the first (cold: CUDA context, kernels) is kept as ``cold_total_s`` and
``cold_stages_s``. ``--torch-exact`` adds the exact J by PyTorch's reverse-mode AD instead of the
fused kernel (``CAGEGS_NATIVE=0`` for that case); ``--eager-learn`` adds cage learning without
CUDA graphs (``CageLearnConfig.cuda_graph=False``).

Usage:
    python benchmarks/bench_e2e.py --device cuda --n 200000 1000000 --target mesh.obj
    python benchmarks/bench_e2e.py --device cpu --n 20000 --config outputs/.../config.yml
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import torch
from _machine import machine_info  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


def run_case(label: str, cmd_kwargs: dict, device: str, repeats: int = 2) -> dict:
    from cagegs_ns.ops import native

    scheme = cmd_kwargs.get("jacobian", "exact")
    torch_only = scheme == "exact_torch"
    saved_env = os.environ.get("CAGEGS_NATIVE")
    if torch_only:
        os.environ["CAGEGS_NATIVE"] = "0"
    try:
        results = _repeat(cmd_kwargs, device, repeats)
        backend = "native" if native.available(device) else "torch"
    finally:
        if torch_only:
            if saved_env is None:
                os.environ.pop("CAGEGS_NATIVE", None)
            else:
                os.environ["CAGEGS_NATIVE"] = saved_env
    total, outcome, peak = results[-1]
    row = {
        "case": label,
        "num_gaussians": outcome.report.get("num_gaussians"),
        "jacobian": scheme,
        "jacobian_backend": "torch" if scheme in ("exact_torch", "sampled") else backend,
        "learn_cuda_graph": bool(outcome.report.get("learning", {}).get("cuda_graph", False)),
        "total_s": total,
        "cold_total_s": results[0][0],
        "stages_s": outcome.timings,
        "cold_stages_s": results[0][1].timings,
        "deformation_stages_s": outcome.report["deformation"]["timings"]["total"],
        "peak_gpu_memory_gib": None if peak is None else peak / 2**30,
        "chamfer_before": outcome.report.get("learning", {}).get("chamfer_before"),
        "chamfer_after": outcome.report.get("learning", {}).get("chamfer_after"),
    }
    print(
        f"{label:40s} N={row['num_gaussians']:>9,} J={row['jacobian']:11s} total {total:7.2f}s "
        f"(cold {results[0][0]:.2f}s) deform-stages {row['deformation_stages_s']:.3f}s "
        + " ".join(f"{k}={v:.2f}" for k, v in outcome.timings.items())
        + ("" if peak is None else f" peak {peak / 2**30:.2f} GiB")
    )
    return row


def _flags(kwargs: dict) -> list[str]:
    """``ns-cage-deform`` flags of keyword settings (``load_config=p`` -> ``--load-config p``)."""
    out: list[str] = []
    for key, value in kwargs.items():
        if value is None:
            continue
        if value is False or value is True:
            group, _, name = key.rpartition(".")
            flag = ("" if value else "no-") + name.replace("_", "-")
            out.append(f"--{group}.{flag}" if group else f"--{flag}")
        else:
            out += [f"--{key.replace('_', '-')}", str(value)]
    return out


def _repeat(cmd_kwargs: dict, device: str, repeats: int) -> list:
    from cagegs_ns.cli.deform import parse_command
    from cagegs_ns.job import run

    results = []
    for r in range(repeats):
        kwargs = dict(cmd_kwargs)
        if kwargs.get("jacobian") == "exact_torch":
            kwargs["jacobian"] = "exact"
        if kwargs.get("jacobian") == "exact_eager_learn":
            kwargs["jacobian"] = "exact"
            kwargs["learn.cuda_graph"] = False
        if "timestamp" in kwargs:
            kwargs["timestamp"] = f"{kwargs['timestamp']}_{r}"
        if "output_ply" in kwargs:
            kwargs["output_ply"] = Path(str(kwargs["output_ply"]).replace(".ply", f"_{r}.ply"))
        job = parse_command(_flags({**kwargs, "device": device, "report_png": False})).to_job()
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        outcome = run(job)
        if device == "cuda":
            torch.cuda.synchronize()
        total = time.perf_counter() - t0
        peak = torch.cuda.max_memory_allocated() if device == "cuda" else None
        results.append((total, outcome, peak))
    return results


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--n", type=int, nargs="*", default=[])
    ap.add_argument("--config", type=Path, default=None, help="a real splatfacto run")
    ap.add_argument("--target", type=Path, default=None, help="target (default: the procedural mesh)")
    ap.add_argument("--target-up", default=None)
    ap.add_argument("--source-up", default="y")
    ap.add_argument("--sampled", action="store_true", help="also time the paper's sampled Jacobian")
    ap.add_argument(
        "--torch-exact", action="store_true", help="also time the exact J in PyTorch (CAGEGS_NATIVE=0)"
    )
    ap.add_argument("--eager-learn", action="store_true", help="also time cage learning without CUDA graphs")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()

    from cagegs_ns.example import make_procedural_splats, make_procedural_target_mesh
    from cagegs_ns.io.ply import write_gaussian_ply

    tmp = Path(tempfile.mkdtemp(prefix="cagegs_bench_"))
    target = args.target
    if target is None:
        target = tmp / "target.obj"
        make_procedural_target_mesh().export(target)
    common = {"target": target, "target_up": args.target_up, "source_up": args.source_up}
    rows = []
    jac_modes = (
        ["exact"]
        + (["exact_eager_learn"] if args.eager_learn else [])
        + (["exact_torch"] if args.torch_exact else [])
        + (["sampled"] if args.sampled else [])
    )
    if args.config is not None:
        for jac in jac_modes:
            rows.append(
                run_case(
                    f"run {args.config.parent.name}",
                    dict(
                        common,
                        load_config=args.config,
                        jacobian=jac,
                        output_dir=tmp / "runs",
                        timestamp=f"b_{jac}",
                    ),
                    args.device,
                    args.repeats,
                )
            )
    for n in args.n:
        ply = tmp / f"src_{n}.ply"
        write_gaussian_ply(ply, make_procedural_splats(n=n, sh_degree=3, seed=0))
        for jac in jac_modes:
            rows.append(
                run_case(
                    f"procedural ply {n}",
                    dict(common, load_ply=ply, jacobian=jac, output_ply=tmp / f"out_{n}_{jac}.ply"),
                    args.device,
                    args.repeats,
                )
            )
    for row in rows:
        ref = next((r for r in rows if r["case"] == row["case"] and r["jacobian"] == "exact"), None)
        if ref and row["jacobian"] != "exact":
            row[f"{row['jacobian']}_over_exact_deformation_time"] = row["deformation_stages_s"] / max(
                ref["deformation_stages_s"], 1e-9
            )
    info = machine_info(args.device)
    name = info.get("gpu", "cpu").replace(" ", "_") if args.device == "cuda" else "cpu"
    out = args.out or Path(__file__).parent / "results" / f"e2e_{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": info, "device": args.device, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
