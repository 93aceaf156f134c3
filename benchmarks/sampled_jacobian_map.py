"""Where the paper's sampled Jacobian goes wrong: its error against the exact one over an object's surface.

The paper evaluates the cage Jacobian at a random subset of the Gaussians (10,000) and gives every
other Gaussian the Jacobian of its nearest sample. This script places N points on a mesh's surface
(as many as a trained splat has Gaussians), deforms them by one of the fidelity benchmark's cage maps,
and compares the nearest-sample Jacobian with the exact one at every point: the relative error
‖J_sampled − J‖_F / ‖J‖_F, shown over the surface (side view) and summarised. Runs on a CPU.

Usage:
    python benchmarks/sampled_jacobian_map.py --mesh truck.glb --points 38434 --deformation sharp \\
        --out benchmarks/results/sampled_jacobian_map.png
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks" / "gpu"))
sys.path.insert(0, str(REPO / "benchmarks"))

import fidelity  # noqa: E402
from _machine import machine_info  # noqa: E402

from cagegs_ns.ops.jacobian import exact_jacobian, sampled_jacobian  # noqa: E402
from cagegs_ns.types import Cage  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", required=True, help="mesh file, or procedural:box")
    ap.add_argument("--points", type=int, default=38_434)
    ap.add_argument("--samples", type=int, default=10_000, help="the sampled scheme's samples")
    ap.add_argument("--deformation", default="sharp", choices=list(fidelity.DEFORMATIONS))
    ap.add_argument("--out", type=Path, required=True, help="PNG; the JSON goes beside it")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    raw = fidelity.load_mesh_spec(args.mesh)
    lo, hi = raw.bounds()
    meta = {"mesh": args.mesh, "center": (0.5 * (lo + hi)).tolist(), "scale": 1.0 / float(0.5 * (hi - lo).max()),
            "max_edge": 0.03}  # fmt: skip
    mesh = fidelity.prepare_mesh(meta)
    pts = fidelity.mesh_splats(mesh, args.points, seed=0).means.double()
    cage_s = fidelity.fit_cage(torch.cat([pts, torch.from_numpy(mesh.all_verts())[::20]]), 0.1)
    axis, up = fidelity._axes_of(mesh)
    desc, fn, params = fidelity.DEFORMATIONS[args.deformation]
    cage_d = Cage(fn(cage_s.verts, axis, up, **params), cage_s.faces)
    _, jac, _, _ = exact_jacobian(pts, cage_s.verts, cage_d.verts, cage_s.faces)
    jac_s, idx = sampled_jacobian(pts, cage_s.verts, cage_d.verts, cage_s.faces, num_samples=args.samples)
    err = ((jac_s - jac).flatten(1).norm(dim=1) / jac.flatten(1).norm(dim=1)).numpy()
    q = {f"p{p}": float(np.percentile(err, p)) for p in (50, 90, 99)}
    summary = {
        "benchmark": "sampled (nearest-sample) Jacobian against the exact one over a mesh's surface",
        "machine": machine_info("cpu"),
        "command": "python benchmarks/sampled_jacobian_map.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "mesh": Path(args.mesh).name,
        "deformation": args.deformation,
        "description": desc,
        "points": int(len(pts)),
        "samples": int(idx.numel()),
        "relative_error": {**q, "max": float(err.max()), "fraction_above_0.1": float((err > 0.1).mean())},
        "seconds": round(time.perf_counter() - t0, 1),
    }  # fmt: skip

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    side = 3 - axis - up
    p = pts.numpy()
    order = np.argsort(p[:, side])  # nearer points drawn last
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [2.2, 1]})
    sc = axes[0].scatter(
        p[order, axis], p[order, up], c=err[order], s=1.5, cmap="inferno", vmin=0, vmax=max(q["p99"], 1e-3)
    )
    cv = cage_s.verts.numpy()
    axes[0].scatter(cv[:, axis], cv[:, up], s=6, c="tab:cyan", label="cage vertices")
    axes[0].set_aspect("equal")
    axes[0].set_title(f"‖J_sampled − J‖ / ‖J‖ on the source surface ({args.deformation}: {desc})", fontsize=9)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.colorbar(sc, ax=axes[0], fraction=0.03)
    axes[1].hist(err, bins=80, color="tab:gray")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("relative Jacobian error")
    axes[1].set_title(
        f"{len(pts):,} points, {idx.numel():,} samples; median {q['p50']:.3f}, p99 {q['p99']:.3f}", fontsize=9
    )
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    plt.close(fig)
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary["relative_error"], indent=1))


if __name__ == "__main__":
    main()
