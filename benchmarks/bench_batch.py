"""Jobs per minute: ``ns-cage-batch`` (one warm local worker) against fresh ``ns-cage-deform``
processes, the same jobs side by side in one run.

The inputs are made once (not timed): the package's procedural splat of N Gaussians written as a
stock splatfacto run, and the procedural target mesh. The fused kernel is built (or found in its
cache) in a child process first, as a machine's first run does once, so that neither side pays it.
The jobs are that run onto that target with seeds 0 … J−1 (distinct jobs of equal work). Then, in
the order given by ``--order``:

- ``fresh``: each job as its own ``ns-cage-deform`` process, one after another (every process pays
  the interpreter, the imports, the CUDA context and the kernel loads);
- ``warm``: all of them as one ``ns-cage-batch`` command (its own start, the rows' checks and
  input digests, one worker's start, then the jobs one after another in that worker; the source is
  loaded once);
- ``ray`` (optional): the first ``--ray-jobs`` of them as ``ns-cage-batch --backend ray`` (a local
  Ray instance started by the command, one actor per GPU; needs Ray).

Each side's wall clock is from the first launch to the last exit; jobs per minute = 60·J / wall.
The warm side also records each job's seconds inside its worker (the first pays the warm-up).
Writes ``benchmarks/results/batch_<machine>.json`` (or ``--out``) with the machine, the load
averages and the command lines.

Usage:
    python benchmarks/bench_batch.py --device cuda --n 200000 --jobs 20
    python benchmarks/bench_batch.py --device cpu --n 20000 --jobs 4 --preset preview
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_cli import timed  # noqa: E402  (a command in a fresh process, its wall clock)


def command(name: str, module: str) -> list[str]:
    """The console script beside this interpreter, else the module run by this interpreter."""
    script = Path(sys.executable).with_name(name)
    return [str(script)] if script.exists() else [sys.executable, "-m", module]


def shown(cmd: list[str]) -> list[str]:
    """``cmd`` as a result file records it: a console script by its name."""
    return [Path(cmd[0]).name, *cmd[1:]] if cmd[0] != sys.executable else cmd


def child_env(threads: int | None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


def native_kernel(env: dict[str, str], device: str) -> dict:
    """Builds the fused kernel (or finds it in its cache) in a child process, as a machine's first
    run does once, so that neither side pays it; returns whether it is available and the seconds."""
    code = (
        "import time; t = time.perf_counter(); from cagegs_ns.ops import native; "
        f"ok = native.available({device!r}); print(ok, time.perf_counter() - t)"
    )
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    words = res.stdout.split()
    if res.returncode != 0 or len(words) < 2:
        return {"available": False, "seconds": None, "error": res.stderr[-500:]}
    return {"available": words[-2] == "True", "seconds": float(words[-1])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    ap.add_argument("--n", type=int, default=200_000, help="Gaussians of the procedural source")
    ap.add_argument("--jobs", type=int, default=20)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads of every job")
    ap.add_argument("--order", default="fresh,warm", help="the sides, in order: fresh, warm, ray")
    ap.add_argument("--ray-jobs", type=int, default=None, help="jobs of the ray side (default: --jobs)")
    ap.add_argument("--extra", default="", help="more ns-cage-deform flags for every job")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    order = [s.strip() for s in args.order.split(",") if s.strip()]
    if not order:
        raise SystemExit("--order names no side (fresh, warm, ray)")

    import yaml
    from _machine import load_average, portable_command

    from cagegs_ns.example import make_procedural_target_mesh
    from cagegs_ns.ns.example_run import make_example_run

    tmp = Path(tempfile.mkdtemp(prefix="cagegs_bench_batch_"))
    target = tmp / "target.obj"
    make_procedural_target_mesh().export(target)
    config = make_example_run(tmp / "source", n=args.n, seed=0, timestamp="2000-01-01_000000")
    extra = shlex.split(args.extra)
    common = ["--load-config", str(config), "--target", str(target), "--preset", args.preset]
    common += ["--device", args.device, "--no-progress", *extra]
    if args.threads is not None:
        common += ["--threads", str(args.threads)]
    env = child_env(args.threads)
    kernel = native_kernel(env, args.device)
    load_before = load_average()

    sides: dict[str, dict] = {}
    for side in order:
        if side == "fresh":
            deform = command("ns-cage-deform", "cagegs_ns.cli.deform")
            walls = []
            t0 = time.perf_counter()
            for i in range(args.jobs):
                cmd = [*deform, *common, "--seed", str(i), "--output-dir", str(tmp / "fresh")]
                walls.append(timed(cmd + ["--timestamp", f"fresh_{i}"], env, args.timeout)[0])
                print(f"fresh {i + 1}/{args.jobs}: {walls[-1]:.1f}s", flush=True)
            wall = time.perf_counter() - t0
            sides["fresh"] = {
                "jobs": args.jobs,
                "wall_s": wall,
                "per_job_s": walls,
                "command": portable_command(shown(deform + common)),
            }
        elif side in ("warm", "ray"):
            flags = {}
            it = iter(common)
            for flag in it:  # the same flags as columns (flag names without the dashes)
                name = flag[2:]
                if name == "no-progress":
                    continue
                flags["source" if name == "load-config" else name] = next(it)
            count = args.jobs if side == "warm" else min(args.jobs, args.ray_jobs or args.jobs)
            jobs = [{**flags, "seed": i, "name": f"{side}_{i}"} for i in range(count)]
            jobs_file = tmp / f"{side}.yaml"
            jobs_file.write_text(yaml.safe_dump({"jobs": jobs}), encoding="utf-8")
            batch = command("ns-cage-batch", "cagegs_ns.cli.batch")
            backend = ["--backend", "ray"] if side == "ray" else []
            out = tmp / side
            cmd = [*batch, str(jobs_file), "--output-dir", str(out), "--no-progress", *backend]
            wall = timed(cmd, env, args.timeout)[0]
            summary = json.loads((out / f"{side}_summary.json").read_text())
            per_job = [j["seconds"] for j in summary["jobs"]]
            done = summary["counts"]["done"]
            if done != count:
                raise RuntimeError(f"ns-cage-batch finished {done} of {count} jobs: {summary['counts']}")
            sides[side] = {
                "jobs": count,
                "wall_s": wall,
                "batch_wall_s": summary["wall_seconds"],
                "per_job_s": per_job,
                "first_job_s": per_job[0],
                "later_jobs_mean_s": sum(per_job[1:]) / max(1, len(per_job) - 1),
                "source_cached": sum(bool(j["source_cached"]) for j in summary["jobs"]),
                # the kind of worker (cpu0, gpu0; Ray: cpu, gpu0), not the node's address or the pid
                "workers": sorted({j["worker"].split(" (pid")[0].split()[-1] for j in summary["jobs"]}),
                "command": portable_command(shown([*batch, f"{side}.yaml", "--no-progress", *backend])),
            }
        else:
            raise SystemExit(f"unknown side {side!r} (fresh, warm, ray)")
        s = sides[side]
        s["jobs_per_minute"] = 60.0 * s["jobs"] / s["wall_s"]
        print(
            f"{side}: {s['jobs']} jobs in {s['wall_s']:.1f}s = {s['jobs_per_minute']:.2f} jobs/min",
            flush=True,
        )
        # written after every side: a run cut off keeps the sides it measured
        out, result = write_result(args, sides, extra, kernel, load_before)
    if result["speedup_warm_over_fresh"]:
        print(f"warm / fresh: {result['speedup_warm_over_fresh']:.2f}x")
    print(f"wrote {out}")


def write_result(args, sides: dict, extra: list[str], kernel: dict, load_before) -> tuple[Path, dict]:
    """Write the sides measured so far; returns the result file and what it holds."""
    import torch
    from _machine import load_average, machine_info, machine_slug, portable_command

    result = {
        "benchmark": "batch",
        "device": args.device,
        "gaussians": args.n,
        "jobs": args.jobs,
        "preset": args.preset,
        "extra_flags": extra,
        "native_kernel": kernel,
        "order": list(sides),
        "sides": sides,
        "speedup_warm_over_fresh": (
            sides["warm"]["jobs_per_minute"] / sides["fresh"]["jobs_per_minute"]
            if "warm" in sides and "fresh" in sides
            else None
        ),
        "machine": machine_info(torch.device(args.device)),
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "command": portable_command(sys.argv),
    }
    out = (
        args.out or REPO / "benchmarks" / "results" / f"batch_{machine_slug(torch.device(args.device))}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return out, result


if __name__ == "__main__":
    main()
