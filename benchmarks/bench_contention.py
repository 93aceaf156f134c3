"""Cage learning and deformation on a CPU that another PyTorch job shares.

Runs the same job (the package's procedural example: N Gaussians, cage learning, deformation of all
of them) in a fresh process, once on the machine as it is ("quiet") and once beside a competing
PyTorch process with ``--competitor-threads`` intra-op threads ("loaded"), for each ``--threads``
setting (``auto`` = ``configure_threads(None)``; a number is used as given). The competitor stops
itself after ``--competitor-max-s`` and is stopped by the benchmark when the job ends. It runs in a
new process session by default, as a job started from another terminal would: where the kernel
shares CPU time between sessions first (Linux autogroup), one started in the job's own session
(``--competitor-session same``) takes its CPU time out of the job's share. Prints both
wall clocks and their ratio; writes ``benchmarks/results/contention_<machine>.json`` with the
machine, the load averages before each run, the thread count each job chose, and the commands.

The job's result hash (cages and loss curve) is printed too: at a fixed thread count it must not
change between code versions, and it shows which runs computed the same thing.

Usage:
    python benchmarks/bench_contention.py                      # auto and 2 threads
    python benchmarks/bench_contention.py --threads auto --num 20000 --steps 120 --refine-steps 60
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

COMPETITOR = r"""
import sys, time, torch
threads, max_s = int(sys.argv[1]), float(sys.argv[2])
torch.set_num_threads(threads)
deadline = time.monotonic() + max_s
a = torch.randn(384, 384)
b = torch.randn(200_000)
while time.monotonic() < deadline:
    for _ in range(20):
        (a @ a).tanh_().sum()
        b.mul_(0.999).add_(0.001).sin().sum()
"""


def _worker(args: argparse.Namespace) -> None:
    """The job itself, in this (fresh) process; prints one JSON line."""
    t_start = time.perf_counter()
    sys.path.insert(0, str(REPO))
    import torch

    from cagegs_ns.cage.learn import CageLearnConfig, learn_cages
    from cagegs_ns.example import make_procedural_splats, make_procedural_target_mesh
    from cagegs_ns.ops.deform import DeformSettings, deform_splats
    from cagegs_ns.targets import load_target, sample_source_points
    from cagegs_ns.threads import configure_threads, thread_choice

    t_import = time.perf_counter() - t_start
    requested = None if args.worker_threads == "auto" else int(args.worker_threads)
    choice = thread_choice(requested)
    threads = configure_threads(requested)
    t0 = time.perf_counter()
    splats = make_procedural_splats(n=args.num, sh_degree=3, seed=0)
    src = sample_source_points(splats, args.samples, seed=0)
    mesh_path = Path(args.tmp) / "target.obj"
    make_procedural_target_mesh().export(mesh_path)
    tgt = load_target(mesh_path, num_samples=args.samples, seed=1).points
    t_prepare = time.perf_counter() - t0
    cfg = CageLearnConfig(num_steps=args.steps, refine_steps=args.refine_steps)
    t1 = time.perf_counter()
    learned = learn_cages(src, tgt, cfg, progress=False)
    t_learn = time.perf_counter() - t1
    t2 = time.perf_counter()
    out, _, _ = deform_splats(splats, learned.cage_src, learned.cage_dst, DeformSettings())
    t_deform = time.perf_counter() - t2
    digest = hashlib.sha256()
    for tensor in (learned.cage_src.verts, learned.cage_dst.verts):
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    digest.update(json.dumps([row["total"] for row in learned.losses]).encode())
    deform_digest = hashlib.sha256(out.means.contiguous().numpy().tobytes()).hexdigest()[:16]
    print(
        "RESULT "
        + json.dumps(
            {
                "threads": threads,
                "choice": choice.reason,
                "torch_threads": torch.get_num_threads(),
                "import_s": t_import,
                "prepare_s": t_prepare,
                "learn_s": t_learn,
                "learn_timings": learned.timings,
                "deform_s": t_deform,
                "learn_hash": digest.hexdigest()[:16],
                "deform_hash": deform_digest,
                "chamfer_before_after": [learned.chamfer_before, learned.chamfer_after],
            }
        ),
        flush=True,
    )


def _load() -> dict:
    sys.path.insert(0, str(REPO))
    from cagegs_ns.threads import running_others

    return {"load_average_1_5_15min": list(os.getloadavg()), "running_other_threads": running_others()}


def _run_job(cmd: list[str], env: dict, max_s: float) -> dict:
    before = _load()
    t0 = time.perf_counter()
    try:
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=max_s)
    except subprocess.TimeoutExpired:
        return {"wall_s": None, "timed_out_after_s": max_s, **before, "load_after": _load()}
    wall = time.perf_counter() - t0
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if res.returncode != 0 or line is None:
        raise RuntimeError(f"job failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return {"wall_s": wall, **json.loads(line[len("RESULT ") :]), **before, "load_after": _load()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", nargs="+", default=["auto", "2"], help="'auto' or counts")
    ap.add_argument("--num", type=int, default=20_000, help="Gaussians of the procedural source")
    ap.add_argument("--samples", type=int, default=30_000, help="source and target samples")
    ap.add_argument("--steps", type=int, default=120, help="network steps of cage learning")
    ap.add_argument("--refine-steps", type=int, default=60, help="refinement steps")
    ap.add_argument("--competitor-threads", type=int, default=2)
    ap.add_argument("--competitor-max-s", type=float, default=900.0)
    ap.add_argument(
        "--competitor-session",
        choices=["new", "same"],
        default="new",
        help="start the competitor in a new process session (a job started elsewhere) or in this one",
    )
    ap.add_argument("--job-max-s", type=float, default=900.0, help="a job running longer is stopped")
    ap.add_argument("--skip-quiet", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--worker-threads", default="auto", help=argparse.SUPPRESS)
    ap.add_argument("--tmp", default="/tmp", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args)
        return

    import tempfile

    sys.path.insert(0, str(REPO / "benchmarks"))
    from _machine import machine_info, machine_slug, portable_command

    tmp = tempfile.mkdtemp(prefix="cagegs_contention_")
    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)  # the job chooses (auto) or is told (a count)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    rows = []
    for threads in args.threads:
        cmd = [
            sys.executable, __file__, "--worker", "--worker-threads", threads, "--tmp", tmp,
            "--num", str(args.num), "--samples", str(args.samples),
            "--steps", str(args.steps), "--refine-steps", str(args.refine_steps),
        ]  # fmt: skip
        row: dict = {"threads_requested": threads, "command": portable_command(cmd)}
        if not args.skip_quiet:
            row["quiet"] = _run_job(cmd, env, args.job_max_s)
            print(f"threads={threads:>4} quiet  {_fmt(row['quiet'])}", flush=True)
        comp_cmd = [
            sys.executable,
            "-c",
            COMPETITOR,
            str(args.competitor_threads),
            str(args.competitor_max_s),
        ]
        # own session: on Linux with autogroup scheduling, another job started elsewhere (another
        # terminal, another user) shares the CPUs with this one as a separate group
        competitor = subprocess.Popen(comp_cmd, env=env, start_new_session=args.competitor_session == "new")
        try:
            time.sleep(3.0)  # the competitor is running before the job starts
            row["loaded"] = _run_job(cmd, env, args.job_max_s)
        finally:
            competitor.terminate()
            try:
                competitor.wait(timeout=10)
            except subprocess.TimeoutExpired:
                competitor.kill()
                competitor.wait()
        row["competitor_command"] = portable_command(
            f"{sys.executable} -c <competitor> {args.competitor_threads} {args.competitor_max_s}"
        )
        print(f"threads={threads:>4} loaded {_fmt(row['loaded'])}", flush=True)
        if row.get("quiet", {}).get("wall_s") and row["loaded"].get("wall_s"):
            row["ratio_loaded_over_quiet"] = row["loaded"]["wall_s"] / row["quiet"]["wall_s"]
            row["learn_ratio_loaded_over_quiet"] = row["loaded"]["learn_s"] / row["quiet"]["learn_s"]
            print(
                f"threads={threads:>4} ratio loaded/quiet: wall {row['ratio_loaded_over_quiet']:.2f}, "
                f"learning {row['learn_ratio_loaded_over_quiet']:.2f}",
                flush=True,
            )
        rows.append(row)
    info = machine_info("cpu")
    out = args.out or REPO / "benchmarks" / "results" / f"contention_{machine_slug('cpu')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": info,
        "command": portable_command([sys.executable, *sys.argv]),
        "job": {
            "source": f"procedural example, {args.num} Gaussians, SH degree 3",
            "learning_steps": [args.steps, args.refine_steps],
            "samples": args.samples,
            "competitor": f"PyTorch loop with {args.competitor_threads} intra-op threads",
            "competitor_session": args.competitor_session,
            "sched_autogroup_enabled": _autogroup(),
        },
        "rows": rows,
    }
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out}")


def _autogroup() -> str | None:
    """The kernel's autogroup setting (1: CPU time is shared between sessions first), if any."""
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip()
    except OSError:
        return None


def _fmt(run: dict) -> str:
    if run.get("wall_s") is None:
        return f"stopped after {run['timed_out_after_s']:.0f} s"
    load = run["load_average_1_5_15min"][0]
    return (
        f"wall {run['wall_s']:7.2f}s  learn {run['learn_s']:7.2f}s  deform {run['deform_s']:6.2f}s  "
        f"threads {run['threads']}  load {load:.2f} (+{run['running_other_threads']} running)  "
        f"hash {run['learn_hash']}/{run['deform_hash']}"
    )


if __name__ == "__main__":
    main()
