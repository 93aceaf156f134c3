"""The paper's settings against ours: the same job, the real command, a fresh process each.

CAGE-GS (ICCV 2025) reports about 8 minutes for a deformation on an RTX 3090. Its scheme is run
here as ``--preset paper`` when the command has presets, else as the paper's flags
(``--jacobian sampled --jacobian-samples 10000 --learn.refine-steps 0``: an autograd Jacobian on
10,000 sampled Gaussians, nearest neighbour for the others, no refinement stage); ours is the
command's defaults (exact Jacobian for every Gaussian by the fused kernel, refinement on). Both
run on the same source (the package's procedural splat of N Gaussians, as a .ply) and target.
Prints both wall clocks, their ratio and the paper's reported time beside them; writes
``benchmarks/results/paper_<machine>.json`` with the machine, the load averages and the commands.

Usage:
    python benchmarks/bench_paper.py --device cuda --n 200000
    python benchmarks/bench_paper.py --device cpu --n 50000
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_cli  # noqa: E402

PAPER_FLAGS = ["--jacobian", "sampled", "--jacobian-samples", "10000", "--learn.refine-steps", "0"]
PAPER_REPORTED_S = 8 * 60.0
"""About 8 minutes per deformation on an RTX 3090, as the paper reports."""


def paper_flags(env: dict) -> list[str]:
    """``--preset paper`` where the command has presets, else the paper's flags."""
    res = subprocess.run(
        [*bench_cli.command_prefix(), "--help"], env=env, capture_output=True, text=True, timeout=300
    )
    if re.search(r"--preset\b", res.stdout + res.stderr) and "paper" in res.stdout + res.stderr:
        return ["--preset", "paper"]
    return list(PAPER_FLAGS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--n", type=int, default=200_000, help="Gaussians of the source")
    ap.add_argument(
        "--threads", type=int, default=None, help="OMP_NUM_THREADS of the commands (default: unset)"
    )
    ap.add_argument("--extra", default="", help="more flags for both commands, as one string")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--work-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from _machine import machine_info, machine_slug, portable_command

    env = bench_cli.child_env(args.threads)
    tmp = args.work_dir or Path(tempfile.mkdtemp(prefix="cagegs_bench_paper_"))
    tmp.mkdir(parents=True, exist_ok=True)
    extra = shlex.split(args.extra)
    base = bench_cli.baselines(env)
    paths = bench_cli.prepare(tmp, args.n, ["ply"], env)
    flags = paper_flags(env)
    rows = {}
    for name, more in (("ours", []), ("paper", flags)):
        cmd = bench_cli.case_command("ply", paths, tmp, args.n, args.device, more + extra)
        rows[name] = bench_cli.run_case(cmd, env, base, args.timeout, importtime=False)
        stages = " ".join(f"{k} {v:.2f}" for k, v in rows[name]["stages_s"].items())
        print(f"{name:5s} N={args.n:,} wall {rows[name]['wall_s']:7.2f}s [{stages}]", flush=True)
    ratio = rows["paper"]["wall_s"] / rows["ours"]["wall_s"]
    print(
        f"paper's settings / ours: {ratio:.2f}x wall ({rows['paper']['wall_s']:.1f}s vs {rows['ours']['wall_s']:.1f}s "
        f"on {args.device}); the paper reports ~{PAPER_REPORTED_S / 60:.0f} min on an RTX 3090",
        flush=True,
    )
    info = machine_info(args.device)
    slug = machine_slug(args.device)
    out = args.out or Path(__file__).parent / "results" / f"paper_{slug}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": info,
        "device": args.device,
        "command": portable_command([sys.executable, *sys.argv]),
        "num_gaussians": args.n,
        "paper_flags": flags,
        "paper_reported_s": PAPER_REPORTED_S,
        "paper_reported_hardware": "RTX 3090",
        "rows": rows,
        "paper_over_ours_wall": ratio,
        "baselines": base,
    }
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
