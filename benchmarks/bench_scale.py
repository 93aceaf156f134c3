"""Scale benchmark: a synthetic source of N Gaussians (default 10M, SH degree 3) through the whole
deformation (MVC + exact J + covariance + SH), chunked, reporting time and peak memory.

Peak memory is the process's maximum resident set (``ru_maxrss``) on CPU and
``torch.cuda.max_memory_allocated`` on CUDA. The point is that memory stays bounded by the output
(N × (3 + 9) float64 for the field plus the splats themselves), never N × V MVC weights.

Usage:
    python benchmarks/bench_scale.py --n 10000000 --device cpu
    python benchmarks/bench_scale.py --n 10000000 --device cuda
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import torch
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


def rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from cagegs_ns.cage.template import icosphere
    from cagegs_ns.ops.deform import DeformSettings, apply_deformation, compute_deformation
    from cagegs_ns.types import Cage, Splats

    dev = torch.device(args.device)
    n = args.n
    g = torch.Generator().manual_seed(0)
    base_rss = rss_gib()
    t0 = time.perf_counter()
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    splats = Splats(
        means=dirs * torch.rand(n, 1, generator=g) * 0.9,
        quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        scales=torch.rand(n, 3, generator=g) * 2 - 6,
        opacities=torch.randn(n, 1, generator=g),
        features_dc=torch.randn(n, 3, generator=g),
        features_rest=torch.randn(n, 15, 3, generator=g) * 0.1,
    ).to(dev)
    t_gen = time.perf_counter() - t0
    cage = icosphere(42)
    v = cage.verts
    dst = Cage(
        v + 0.15 * torch.sin(2.5 * v[:, [1, 2, 0]]) + torch.tensor([0.0, 0.2, 0.0]) * v[:, :1] ** 2,
        cage.faces,
    )
    cfg = DeformSettings()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    field = compute_deformation(splats.means, cage.to(dev), dst.to(dev), cfg)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t_field = time.perf_counter() - t0
    t0 = time.perf_counter()
    out, stats = apply_deformation(splats, field, 1.0, cfg)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t_apply = time.perf_counter() - t0
    finite = all(bool(torch.isfinite(t).all()) for t in out.as_dict().values())
    row = {
        "n": n,
        "device": str(dev),
        "generate_s": t_gen,
        "mvc_and_exact_jacobian_s": t_field,
        "covariance_and_sh_s": t_apply,
        "total_deformation_s": t_field + t_apply,
        "peak_rss_gib": rss_gib(),
        "base_rss_gib": base_rss,
        "peak_gpu_gib": torch.cuda.max_memory_allocated() / 2**30 if dev.type == "cuda" else None,
        "all_outputs_finite": finite,
        "num_outside": int(field.num_outside),
        "det_nonpositive": stats.get("det_nonpositive"),
        "machine": {
            "cpu": cpu_model(),
            "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if dev.type == "cuda" else None,
            "load_average": os.getloadavg(),
        },
    }
    print(json.dumps(row, indent=2))
    out_path = args.out or Path(__file__).parent / "results" / f"scale_{n}_{dev.type}.json"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()
