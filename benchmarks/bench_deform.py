"""Time and peak memory of the deformation stages: MVC, Jacobian (exact vs sampled), covariance + SH.

Setup per N: N Gaussians (SH degree 3) uniformly inside the 42-vertex / 80-face icosphere cage
(trimesh ``icosphere(subdivisions=1)``), deformed by a smooth non-linear map of the cage vertices.
Each (N, scheme) runs in a fresh subprocess so that CPU peak RSS (``ru_maxrss``) is its own; on CUDA
the peak is ``torch.cuda.max_memory_allocated`` per stage.

Stages:
    mvc           chunked MVC of every centre (deformed means and W only, no Jacobian)
    field         ``compute_deformation``: means + J with the chosen scheme (exact: MVC included;
                  'exact' runs the fused kernel when it builds, 'exact_torch' PyTorch's reverse-mode AD)
    cov_sh        ``apply_deformation`` at λ = 1 (float64 SVD covariance update + SH rotation)
    fast          ``apply_deformation_fast`` in float32 (the viewer slider path)

Usage:
    python benchmarks/bench_deform.py [--sizes 10000 100000 1000000] [--device cpu|cuda]
        [--schemes exact sampled] [--threads N] [--out PATH]

Writes ``benchmarks/results/deform_<device-name>.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch
from _machine import machine_info, machine_slug  # noqa: E402  (benchmarks/ is on sys.path)

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]


def _problem(n: int, device: torch.device, seed: int = 0):
    import trimesh

    from cagegs_ns.cage.known_map import wavy_cage_map
    from cagegs_ns.types import Cage, Splats

    mesh = trimesh.creation.icosphere(subdivisions=1)
    verts = torch.tensor(mesh.vertices, dtype=torch.float64)
    faces = torch.tensor(mesh.faces, dtype=torch.int64)
    bent = wavy_cage_map(verts)
    g = torch.Generator().manual_seed(seed)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    means = dirs * 0.9 * torch.rand(n, 1, generator=g) ** (1 / 3)  # inside the inscribed sphere
    splats = Splats(
        means=means,
        quats=torch.randn(n, 4, generator=g),
        scales=torch.randn(n, 3, generator=g) - 4.0,
        opacities=torch.randn(n, 1, generator=g),
        features_dc=torch.randn(n, 3, generator=g),
        features_rest=torch.randn(n, 15, 3, generator=g) * 0.2,
    ).to(device)
    return splats, Cage(verts, faces).to(device), Cage(bent, faces).to(device)


def _worker(n: int, scheme: str, device_name: str) -> dict:
    from cagegs_ns.ops import native
    from cagegs_ns.ops.deform import (
        DeformSettings,
        _mvc_means,
        apply_deformation,
        apply_deformation_fast,
        compute_deformation,
    )

    device = torch.device(device_name)
    cuda = device.type == "cuda"
    splats, cage_s, cage_d = _problem(n, device)
    settings = DeformSettings(
        jacobian="exact" if scheme.startswith("exact") else scheme,
        jacobian_backend="torch" if scheme == "exact_torch" else "auto",
    )
    build_t0 = time.perf_counter()
    native_ok = scheme == "exact" and native.available(device)
    build_s = time.perf_counter() - build_t0
    if cuda:  # warm-up (kernels, cuBLAS/cuSOLVER handles) on a small problem
        small, _, _ = _problem(2048, device, seed=1)
        f = compute_deformation(small.means, cage_s, cage_d, settings)
        apply_deformation(small, f, 1.0, settings)
        apply_deformation_fast(small, f.deformed_means.float(), f.jacobian.float(), 1.0)
        torch.cuda.synchronize()
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out: dict = {"n": n, "scheme": scheme, "device": device_name, "stages": {}}
    if scheme == "exact":
        out["native_kernel"] = native_ok
        out["native_load_s"] = build_s  # the build itself when the cache was empty

    def stage(name, fn):
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            before = torch.cuda.memory_allocated()
        t0 = time.perf_counter()
        result = fn()
        if cuda:
            torch.cuda.synchronize()
        seconds = time.perf_counter() - t0
        rec = {"seconds": seconds, "us_per_gaussian": seconds / n * 1e6}
        if cuda:
            rec["peak_alloc_mib"] = torch.cuda.max_memory_allocated() / 2**20
            rec["peak_extra_mib"] = (torch.cuda.max_memory_allocated() - before) / 2**20
        else:
            rec["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        out["stages"][name] = rec
        return result

    if scheme == "exact":  # the bare MVC cost is the same for both schemes; measure it once
        stage("mvc", lambda: _mvc_means(splats.means, cage_s, cage_d, None))
    field = stage("field", lambda: compute_deformation(splats.means, cage_s, cage_d, settings))
    stage("cov_sh", lambda: apply_deformation(splats, field, 1.0, settings))
    dm, jac = field.deformed_means.float(), field.jacobian.float()
    stage("fast", lambda: apply_deformation_fast(splats, dm, jac, 1.0, settings))
    out["base_rss_mib"] = base_rss
    out["field_stats"] = {k: v for k, v in field.stats.items() if isinstance(v, (int, float, str))}
    return out


def _run(n: int, scheme: str, device: str, threads: int | None) -> dict:
    env = dict(os.environ)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    cmd = [sys.executable, __file__, "--worker", str(n), scheme, "--device", device]
    if threads:
        cmd += ["--threads", str(threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"worker N={n} {scheme} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _table(rows: list[dict], device: str) -> str:
    mem_key = "peak_alloc_mib" if device == "cuda" else "peak_rss_mib"
    lines = [
        f"{'N':>9} {'scheme':>11} {'stage':>7} {'seconds':>9} {'us/gauss':>9} {'peak MiB':>9}",
    ]
    for r in rows:
        for name, st in r["stages"].items():
            lines.append(
                f"{r['n']:>9,} {r['scheme']:>11} {name:>7} {st['seconds']:>9.3f} {st['us_per_gaussian']:>9.2f} "
                f"{st.get(mem_key, float('nan')):>9.0f}"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--schemes", nargs="+", default=["exact", "sampled"], choices=["exact", "exact_torch", "sampled"]
    )
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--worker", nargs=2, metavar=("N", "SCHEME"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.worker:
        sys.path.insert(0, str(REPO))
        res = _worker(int(args.worker[0]), args.worker[1], args.device)
        print(json.dumps(res))
        return
    rows = []
    for n in args.sizes:
        for scheme in args.schemes:
            rows.append(_run(n, scheme, args.device, args.threads))
            print(_table(rows[-1:], args.device).split("\n", 1)[1], flush=True)
    print(_table(rows, args.device))
    result = {
        "machine": machine_info(args.device),
        "cage": {"verts": 42, "faces": 80},
        "sh_degree": 3,
        "runs": rows,
    }
    out = args.out or RESULTS / f"deform_{machine_slug(args.device)}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
