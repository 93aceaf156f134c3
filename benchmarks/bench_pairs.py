"""Cage learning on every dev pair of ``pairs.json``, scored with that file's protocol.

For each pair: the source mesh becomes a Splats model (``tests/helpers_mesh.mesh_to_splats``, 60k
flat Gaussians; the donut pair reads its real 3DGS file), ``sample_source_points`` draws 30k
opacity-weighted samples, the target gets 30k surface samples (seed 7), and ``learn_cages`` runs
with default settings. The learned cage pair then deforms the protocol's own source samples
(trimesh seed 0 / Gaussian means with sigmoid(opacity) > 0.3, numpy seed 0), which are compared
with the protocol's target samples (seed 1) after up/yaw and bbox-diagonal normalisation.

Run: ``python benchmarks/bench_pairs.py [--machine NAME] [--pairs 0,3] [--threads 2] [--device cpu]``.
Writes ``benchmarks/results/pairs_<machine>.json`` and ``.md``.

``--pairs-file benchmarks/unseen_pairs.json`` runs pairs of the same categories that tuning never
saw (same protocol; paths relative to ``../shared/data``). Their ``target_yaw_deg`` is ``"auto"``:
the quarter turn is chosen blind by ``cagegs_ns.targets.search_yaw`` (what ``--target-yaw auto``
does) and used for both the identity baseline and ours; the identity baseline is computed here.
Writes ``benchmarks/results/<file stem>_<machine>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch
from _machine import load_average, machine_info, machine_slug  # noqa: E402  (benchmarks/ is on sys.path)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from helpers_mesh import load_mesh, mesh_to_splats  # noqa: E402

from cagegs_ns.cage.learn import CageLearnConfig, learn_cages  # noqa: E402
from cagegs_ns.eval.metrics import protocol_chamfer  # noqa: E402
from cagegs_ns.ops.mvc import mean_value_coordinates_chunked  # noqa: E402
from cagegs_ns.targets import apply_frame, load_target, sample_source_points, search_yaw  # noqa: E402

DATA = REPO.parent / "shared" / "data"


def run_pair(pair: dict, cfg: CageLearnConfig, device: torch.device) -> dict:
    t0 = time.perf_counter()
    if pair["source"].endswith(".ply"):
        from cagegs_ns.io.ply import read_gaussian_ply

        splats = read_gaussian_ply(DATA / pair["source"])
    else:
        splats = mesh_to_splats(*load_mesh(DATA / pair["source"]), num=60000, seed=123)
    learn_src = sample_source_points(splats, 30000, seed=0).numpy()
    learn_src = torch.from_numpy(apply_frame(learn_src, None, up=pair["source_up"])[0])
    yaw = pair["target_yaw_deg"]
    if yaw == "auto":
        eval_src0 = load_target(DATA / pair["source"], num_samples=8000, seed=0, up=pair["source_up"]).points
        eval_tgt0 = load_target(DATA / pair["target"], num_samples=8000, seed=1, up=pair["target_up"]).points
        yaw = search_yaw(eval_src0, eval_tgt0)[0]
    frame = dict(up=pair["target_up"], yaw_deg=yaw)
    learn_tgt = load_target(DATA / pair["target"], num_samples=30000, seed=7, **frame).points
    t_load = time.perf_counter() - t0

    result = learn_cages(learn_src.to(device), learn_tgt.to(device), cfg, progress=False)

    eval_src = load_target(DATA / pair["source"], num_samples=20000, seed=0, up=pair["source_up"]).points.to(
        device
    )
    eval_tgt = load_target(DATA / pair["target"], num_samples=20000, seed=1, **frame).points.to(device)
    phi, wsum = mean_value_coordinates_chunked(eval_src, result.cage_src.verts, result.cage_src.faces)
    deformed = phi @ result.cage_dst.verts
    cd_before = protocol_chamfer(eval_src, eval_tgt)
    return {
        "pair": f"{pair['category']}: {Path(pair['source']).stem} -> {Path(pair['target']).stem}",
        "target_yaw_deg": yaw,
        "cd_identity_baseline": pair.get("cd_identity_baseline", round(cd_before, 5)),
        "cd_before": cd_before,
        "cd_after": protocol_chamfer(deformed, eval_tgt),
        "seconds_learn": result.timings["total"],
        "seconds_load": t_load,
        "ms_per_step": 1000 * result.timings["per_step"],
        "outside_fraction": float((wsum <= 0).double().mean()),
        "cd_normalised_before": result.chamfer_before,
        "cd_normalised_after": result.chamfer_after,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--machine", default=None, help="name in the results file names (default: CPU/GPU model)"
    )
    parser.add_argument("--pairs", default=None, help="comma-separated pair indices (default: all)")
    parser.add_argument(
        "--pairs-file", type=Path, default=None, help="pairs JSON (default: ../shared/data/pairs.json)"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=None, help="override CageLearnConfig.num_steps")
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="override any CageLearnConfig field (Python literal), e.g. --set refine_steps=200",
    )  # fmt: skip
    parser.add_argument("--tag", default="", help="suffix of the results file names")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    load_start = load_average()
    device = torch.device(args.device)
    machine = args.machine or machine_slug(device)
    cfg = CageLearnConfig(device=args.device)
    if args.steps is not None:
        cfg.num_steps = args.steps
    for item in args.set:
        name, _, value = item.partition("=")
        if not hasattr(cfg, name):
            raise SystemExit(f"--set: CageLearnConfig has no field {name!r}")
        setattr(cfg, name, ast.literal_eval(value))
    pairs_file = args.pairs_file or DATA / "pairs.json"
    pairs = json.loads(pairs_file.read_text())["pairs"]
    stem = ("pairs" if args.pairs_file is None else pairs_file.stem) + args.tag
    indices = [int(i) for i in args.pairs.split(",")] if args.pairs else list(range(len(pairs)))

    rows = []
    for i in indices:
        row = {"index": i, **run_pair(pairs[i], cfg, device)}
        row["ratio"] = row["cd_after"] / row["cd_identity_baseline"]
        rows.append(row)
        print(
            f"{i:2d} {row['pair']:58s} base {row['cd_identity_baseline']:.5f} before {row['cd_before']:.5f} "
            f"after {row['cd_after']:.5f} ({row['ratio']:.2f}x) {row['seconds_learn']:.1f}s",
            flush=True,
        )

    out = REPO / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": machine,
        **machine_info(device),
        "load_average_1_5_15min": load_start,
        "load_average_at_end": load_average(),
        "device": args.device,
        "config": asdict(cfg),
        "protocol": "pairs.json: sampling seeds 0/1, up/yaw, bbox-diagonal normalisation, squared-L2 Chamfer (sum of means)",
    }
    (out / f"{stem}_{machine}.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = [
        f"# {'Dev pairs' if args.pairs_file is None else 'Pairs of ' + pairs_file.name} — {machine} ({args.device}, {args.threads} threads, torch {torch.__version__})",
        "",
        f"`CageLearnConfig` ({cfg.num_steps} network steps + {cfg.refine_steps} refinement steps, batch {cfg.batch_size}"
        + (f"; overrides {args.set}" if args.set else "")
        + "). CD: pairs.json protocol.",
        f"Load average (1/5/15 min) at start {meta['load_average_1_5_15min']}, at end {meta['load_average_at_end']}: "
        "seconds on a shared machine are upper bounds.",
        "",
        "| # | pair | yaw | CD identity (pairs.json) | CD before (ours) | CD after | after / identity | seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['index']} | {r['pair']} | {r['target_yaw_deg']:g} | {r['cd_identity_baseline']:.5f} | {r['cd_before']:.5f} | "
            f"{r['cd_after']:.5f} | {r['ratio']:.2f} | {r['seconds_learn']:.1f} |"
        )
    if rows:
        mean_ratio = sum(r["ratio"] for r in rows) / len(rows)
        lines += ["", f"Mean after / identity: {mean_ratio:.2f}; worst: {max(r['ratio'] for r in rows):.2f}."]
    (out / f"{stem}_{machine}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
