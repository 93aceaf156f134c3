"""Time one live cage-edit update of the viewer: a new cage in, the Gaussians of that cage out.

What the `cagegs` viewer runs when a cage vertex is dragged (`cagegs_ns.ns.editor.CageEditor` and
`CageGSModel.set_interpolation`), on N synthetic Gaussians (SH degree 3) inside a 42-vertex
icosphere cage:

1. the precomputation, once per loaded model: `CageField`, φ and ∇φ of every centre w.r.t. the
   source cage (one pass of the fused kernel where it builds, else ⌈V/3⌉ exact-Jacobian passes);
2. per edit: μ' and J of the edited cage by one matmul (written into the model's λ = 1 buffers),
   the fold count (det J ≤ 0), then the covariance and SH update and the copy into the Gaussians:
   "eager" = `apply_deformation_fast` launched kernel by kernel; "graphed" = the same update
   replayed as a CUDA graph (`FastDeformGraph`, CUDA only); "reference" = the float64
   `apply_deformation` (what the viewer runs on the CPU).

Each edit moves a different vertex (so nothing is cached); median of the repeats after one warm-up
update; CUDA timings are synchronised.

Usage:
    python benchmarks/bench_edit.py [--device cpu|cuda] [--sizes 100000 1000000] [--repeats 10]
        [--paths eager graphed reference] [--out FILE]

Writes benchmarks/results/edit_<device>.json (or --out).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from _machine import machine_info, portable_command  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

RESULTS = Path(__file__).resolve().parent / "results"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _inputs(n: int, device: torch.device, seed: int = 0):
    from cagegs_ns.cage.template import icosphere
    from cagegs_ns.types import Cage, Splats

    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    means = d * 0.85 * torch.rand(n, 1, generator=g) ** (1 / 3)
    splats = Splats(
        means=means,
        quats=torch.randn(n, 4, generator=g),
        scales=torch.randn(n, 3, generator=g) * 0.5 - 4.0,
        opacities=torch.randn(n, 1, generator=g),
        features_dc=torch.randn(n, 3, generator=g),
        features_rest=torch.randn(n, 15, 3, generator=g) * 0.2,
    ).to(device)
    cage = icosphere(42)
    return splats, Cage(cage.verts.double().to(device), cage.faces.to(device))


def _edits(cage, count: int, seed: int = 1) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(count):
        verts = cage.verts.clone()
        verts[i % verts.shape[0]] += (0.1 * torch.randn(3, generator=g, dtype=torch.float64)).to(verts.device)
        out.append(verts)
    return out


def bench(n: int, device: torch.device, paths: list[str], repeats: int) -> dict:
    from cagegs_ns.cage.edit import CageField
    from cagegs_ns.ops import native
    from cagegs_ns.ops.deform import DeformField, FastDeformGraph, apply_deformation, apply_deformation_fast
    from cagegs_ns.ops.jacobian import exact_jacobian

    splats, cage = _inputs(n, device)
    native.available(device)  # the kernel is built and loaded once per process, not per model
    _sync(device)
    t0 = time.perf_counter()
    field = CageField(splats.means, cage.verts, cage.faces, dtype=torch.float32)
    _sync(device)
    precompute = time.perf_counter() - t0
    t0 = time.perf_counter()
    exact_jacobian(splats.means, cage.verts, cage.verts * 1.01, cage.faces)  # one pass, for scale
    _sync(device)
    one_pass = time.perf_counter() - t0
    deformed = torch.empty(n, 3, device=device)
    jac = torch.empty(n, 3, 3, device=device)
    params = {k: v.clone() for k, v in splats.as_dict().items()}
    every = torch.ones(n, dtype=torch.bool, device=device)
    case = {
        "N": n,
        "sh_degree": 3,
        "cage_verts": int(cage.verts.shape[0]),
        "precompute_s": precompute,
        "exact_jacobian_pass_s": one_pass,
        "field_mib": field._basis.numel() * field._basis.element_size() / 2**20,
        "paths": {},
    }
    for path in paths:
        if path == "graphed" and device.type != "cuda":
            continue
        graph = None
        if path == "graphed":
            field.evaluate(cage.verts, out_means=deformed, out_jacobian=jac)
            graph = FastDeformGraph(splats, deformed, jac)
        edits = _edits(cage, repeats + 1)

        def update(verts: torch.Tensor, graph=graph, path=path) -> None:
            field.evaluate(verts, out_means=deformed, out_jacobian=jac)
            field.folds(jac, verts)  # det J <= 0 count (one host sync)
            if graph is not None:
                out = graph(1.0)
            elif path == "eager":
                out = apply_deformation_fast(splats, deformed, jac, 1.0)
            else:
                ref = DeformField(deformed.double(), jac.double(), every, every)
                out = apply_deformation(splats, ref, 1.0)[0]
            for name in ("means", "quats", "scales", "features_rest"):
                params[name].copy_(getattr(out, name))

        times = []
        for i, verts in enumerate(edits):
            _sync(device)
            t0 = time.perf_counter()
            update(verts)
            _sync(device)
            if i > 0:
                times.append(time.perf_counter() - t0)
        case["paths"][path] = {
            "median_s": statistics.median(times),
            "min_s": min(times),
            "times_s": times,
        }
        print(
            f"N={n:>9,} {path:>9}: one edit update {1e3 * statistics.median(times):8.2f} ms median "
            f"(min {1e3 * min(times):.2f}); precompute {precompute:.2f} s",
            flush=True,
        )
        del graph
    return case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--paths", nargs="+", default=["eager", "graphed", "reference"])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    device = torch.device(args.device)
    sizes = args.sizes or ([100_000, 1_000_000] if device.type == "cuda" else [2_000, 20_000])
    cases = [bench(n, device, args.paths, args.repeats) for n in sizes]
    result = {
        "machine": {"device": device.type, **machine_info(device)},
        "command": portable_command(["python", *sys.argv]),
        "goal_ms": {"100000": 10, "1000000": 50},
        "cases": cases,
    }
    out = args.out or RESULTS / f"edit_{device.type}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
