"""Make a target with a KNOWN cage deformation of a splatfacto run (for the GPU end-to-end run).

Fits the 42-vertex template around the run's opacity-filtered Gaussian centres, deforms the cage by
a smooth known map (stretch along the up axis, a bend and a taper), and maps the centres through it
with mean value coordinates. Writes ``known_source_cage.obj``, ``known_deformed_cage.obj`` and the
target point cloud ``known_target.npy`` into OUT_DIR.

Usage: python benchmarks/gpu/known_target.py CONFIG.yml OUT_DIR [--up z] [--stretch 1.35]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from cagegs_ns.cage.known_map import known_cage_map
from cagegs_ns.cage.template import fit_template, icosphere
from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
from cagegs_ns.io.mesh import write_obj
from cagegs_ns.ops.mvc import mean_value_coordinates_chunked
from cagegs_ns.types import Cage


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--up", default="z", choices=["x", "y", "z"])
    ap.add_argument("--stretch", type=float, default=1.35)
    ap.add_argument("--opacity", type=float, default=0.3)
    args = ap.parse_args()
    up = "xyz".index(args.up)
    args.out.mkdir(parents=True, exist_ok=True)

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(args.config))
    keep = torch.sigmoid(splats.opacities[:, 0]) > args.opacity
    keep &= torch.isfinite(splats.means).all(1)
    pts = splats.means[keep].double()
    # Robust extent: ignore the 0.5 % most distant floaters when fitting the cage.
    c = pts.median(0).values
    r = (pts - c).norm(dim=1)
    core = pts[r <= torch.quantile(r, 0.995)]
    cage_s = fit_template(icosphere(42), core, margin=0.1)
    cage_d = Cage(
        known_cage_map(cage_s.verts, up, (up + 1) % 3, args.stretch, bend=0.25, taper=-0.2, bend_offset=1.0),
        cage_s.faces,
    )
    phi, w = mean_value_coordinates_chunked(core, cage_s.verts, cage_s.faces)
    target = (phi @ cage_d.verts).float().numpy()
    write_obj(args.out / "known_source_cage.obj", cage_s.verts, cage_s.faces)
    write_obj(args.out / "known_deformed_cage.obj", cage_d.verts, cage_d.faces)
    np.save(args.out / "known_target.npy", target)
    print(f"known target: {target.shape[0]} points, {(w <= 0).sum().item()} outside the cage, up={args.up}")


if __name__ == "__main__":
    main()
