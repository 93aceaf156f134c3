"""Wall clock of the real ``ns-cage-deform`` command in a fresh process, start to exit.

The command runs as its console script does (import the entry point, call it), under
``python -c`` so that it can note when the interpreter was up and the imports done; ``python -c
pass`` and a bare import in fresh processes are kept as ``baselines``. Inputs are made once (not
timed): the package's procedural splat of N Gaussians as a 3DGS .ply (``--load-ply ...
--output-ply ...``) and/or as a stock splatfacto run (``--load-config ...``, the
new run written), and the procedural target mesh. Each case then runs the console command in a
fresh process and is broken into:

- ``interpreter_s``: from launch until the interpreter runs the entry-point script;
- ``imports_s``: the import of the command's module (torch, tyro, the package);
- the command's own stage timings (the ``timings`` line it prints; ``write`` / ``write_ply`` is the
  write);
- ``other_s``: the rest of the wall clock (argument parsing, imports done inside stages that the
  stage timer does not see, exit).

On CUDA the fused kernel of ``cagegs_ns.ops.native`` is built (or found in its cache) in a child
process first, as a user's first run on a machine does once; that time is kept apart as
``native_kernel`` and is in no row.

``--importtime`` runs each case once more under ``python -X importtime`` and keeps the slowest
imports (cumulative). ``--extra`` passes more flags to every command (e.g. the paper's settings).
Writes ``benchmarks/results/cli_<machine>_<device>.json`` (or ``--out``) with the machine, the load
averages and every command line.

Usage:
    python benchmarks/bench_cli.py --device cpu --n 200000
    python benchmarks/bench_cli.py --device cuda --n 200000 1000000 --cases ply config --importtime
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

_TIMINGS = re.compile(r"timings (.*) \(total ([0-9.]+)s\)")
_CHAMFER = re.compile(r"Chamfer \(normalised frame\) (\S+) → (\S+)")


def command_prefix() -> list[str]:
    """The console script beside this interpreter, else the module run by this interpreter."""
    script = Path(sys.executable).with_name("ns-cage-deform")
    if script.exists():
        return [str(script)]
    found = shutil.which("ns-cage-deform")
    if found:
        return [found]
    return [sys.executable, "-m", "cagegs_ns.cli.deform"]


def child_env(threads: int | None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["COLUMNS"] = "400"  # one line per message: the timings line is parsed
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


LAUNCHER = """import sys, time
t0 = time.time()
from cagegs_ns.cli.deform import entrypoint
sys.stderr.write(f"\\nBENCH_CLI_START {t0!r} {time.time()!r}\\n")
sys.stderr.flush()
sys.argv[0] = "ns-cage-deform"
sys.exit(entrypoint())
"""
"""What the ``ns-cage-deform`` console script runs (import the entry point, call it), plus a line
with the times at which the interpreter reached it and the imports were done."""


def launched(cmd: list[str]) -> list[str]:
    """``cmd`` (a console-script command line) as the same call under :data:`LAUNCHER`."""
    return [sys.executable, "-c", LAUNCHER, *cmd[1:]]


def start_times(stderr: str, launch: float) -> tuple[float | None, float | None]:
    """Interpreter start-up and import seconds of a :data:`LAUNCHER` run begun at ``launch``."""
    for line in stderr.splitlines():
        if line.startswith("BENCH_CLI_START "):
            t0, t1 = (float(v) for v in line.split()[1:3])
            return t0 - launch, t1 - t0
    return None, None


def timed(cmd: list[str], env: dict, timeout: float) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(
            f"{shlex.join(cmd)} failed ({res.returncode}):\n{(res.stderr or res.stdout)[-4000:]}"
        )
    return wall, res


def parse_timings(stdout: str) -> tuple[dict[str, float], float | None]:
    """The stage seconds of the command's ``timings`` line."""
    for line in reversed(stdout.splitlines()):
        match = _TIMINGS.search(line)
        if match:
            stages = {}
            for part in match.group(1).split(", "):
                name, _, value = part.rpartition(" ")
                stages[name] = float(value.rstrip("s"))
            return stages, float(match.group(2))
    return {}, None


def parse_chamfer(stdout: str) -> tuple[float | None, float | None]:
    """Chamfer before and after of the command's ``cage learned`` line (what was timed must have
    learned something: a NaN here is a failed run, whatever its wall clock)."""
    match = _CHAMFER.search(stdout)
    return (float(match.group(1)), float(match.group(2))) if match else (None, None)


def slowest_imports(stderr: str, top: int = 15) -> list[dict]:
    """The slowest imports of a ``-X importtime`` log that the command itself triggers: top-level
    ones (imported at start-up or inside a function at run time) and the outside modules that a
    cagegs_ns module imports, by cumulative seconds."""
    entries = []
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        parts = line[len("import time:") :].split("|")
        if len(parts) != 3:
            continue
        name = parts[2][1:]  # one space after the bar, then two per level
        depth = (len(name) - len(name.lstrip(" "))) // 2
        entries.append((name.strip(), int(parts[1]) / 1e6, depth))
    rows = []
    for k, (name, cum, depth) in enumerate(entries):
        parent = next((e[0] for e in entries[k + 1 :] if e[2] < depth), None)  # children come first
        ours = name.startswith("cagegs_ns")
        if depth == 0 or (parent is not None and parent.startswith("cagegs_ns") and not ours):
            rows.append({"module": name, "cumulative_s": cum, "imported_by": parent})
    rows.sort(key=lambda r: -r["cumulative_s"])
    return rows[:top]


def load_now() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def native_kernel(env: dict, device: str) -> dict | None:
    """On CUDA: builds the fused kernel (or loads it from its cache) in a child process and returns
    whether it is available and the seconds it took; None on the CPU, where no kernel is built."""
    if device != "cuda":
        return None
    code = (
        "import time; t = time.perf_counter(); from cagegs_ns.ops import native; "
        "ok = native.available('cuda'); print(ok, time.perf_counter() - t)"
    )
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    words = res.stdout.split()
    if res.returncode != 0 or len(words) < 2:
        return {"available": False, "seconds": float("nan"), "error": res.stderr[-500:]}
    return {"available": words[-2] == "True", "seconds": float(words[-1])}


def prepare(tmp: Path, n: int, cases: list[str], env: dict) -> dict[str, Path]:
    """Makes the inputs (a .ply and/or a splatfacto run of n Gaussians, the target mesh) in a child
    process, so that this process imports nothing heavy."""
    code = f"""
import sys
from pathlib import Path
from cagegs_ns.example import make_procedural_splats, make_procedural_target_mesh
from cagegs_ns.io.ply import write_gaussian_ply
tmp, n = Path({str(tmp)!r}), {n}
if not (tmp / "target.obj").exists():
    make_procedural_target_mesh().export(tmp / "target.obj")
if {"ply" in cases} and not (tmp / f"src_{{n}}.ply").exists():
    write_gaussian_ply(tmp / f"src_{{n}}.ply", make_procedural_splats(n=n, sh_degree=3, seed=0))
if {"config" in cases}:
    try:
        from cagegs_ns.ns.example_run import make_example_run
    except ImportError:
        from cagegs_ns.example import make_example_run
    cfg = make_example_run(tmp / f"run_{{n}}", n=n, seed=0, timestamp="2000-01-01_000000")
    (tmp / f"config_{{n}}.txt").write_text(str(cfg))
"""
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
    paths = {"target": tmp / "target.obj"}
    if "ply" in cases:
        paths["ply"] = tmp / f"src_{n}.ply"
    if "config" in cases:
        paths["config"] = Path((tmp / f"config_{n}.txt").read_text())
    return paths


def case_command(
    case: str, paths: dict[str, Path], tmp: Path, n: int, device: str, extra: list[str]
) -> list[str]:
    cmd = [*command_prefix(), "--target", str(paths["target"]), "--device", device]
    if case == "ply":
        out = tmp / f"out_{n}.ply"
        cmd += ["--load-ply", str(paths["ply"]), "--output-ply", str(out)]
    else:
        cmd += [
            "--load-config",
            str(paths["config"]),
            "--output-dir",
            str(tmp / "runs"),
            "--timestamp",
            f"bench_{n}",
        ]
    return cmd + extra


def run_case(cmd: list[str], env: dict, base: dict, timeout: float, importtime: bool) -> dict:
    from _machine import portable_command

    out_ply = next((cmd[i + 1] for i, a in enumerate(cmd) if a == "--output-ply"), None)
    runs_dir = next((cmd[i + 1] for i, a in enumerate(cmd) if a == "--output-dir"), None)
    _clear(runs_dir, out_ply)
    load = load_now()
    launch = time.time()
    wall, res = timed(launched(cmd), env, timeout)
    interpreter, imports = start_times(res.stderr, launch)
    stages, stage_total = parse_timings(res.stdout + res.stderr)
    row = {
        "command": portable_command(cmd),
        "run_as": "the console script's entry point under python -c (same call), timed from launch",
        "wall_s": wall,
        "load_average_before": load,
        "load_average_after": load_now(),
        "interpreter_s": interpreter if interpreter is not None else base["interpreter_s"],
        "imports_s": imports if imports is not None else base["imports_s"],
        "stages_s": stages,
        "stages_total_s": stage_total,
        "write_s": sum(v for k, v in stages.items() if k.startswith("write")),
    }
    row["chamfer_before"], row["chamfer_after"] = parse_chamfer(res.stdout + res.stderr)
    row["other_s"] = wall - row["interpreter_s"] - row["imports_s"] - (stage_total or 0.0)
    if importtime:
        _clear(runs_dir, out_ply)
        # the console script is a Python file: run it by this interpreter with -X importtime
        icmd = [sys.executable, "-X", "importtime"] + (cmd if cmd[0] != sys.executable else cmd[1:])
        t0 = time.perf_counter()
        ires = subprocess.run(icmd, env=env, capture_output=True, text=True, timeout=timeout)
        row["importtime_wall_s"] = time.perf_counter() - t0
        row["slowest_imports"] = slowest_imports(ires.stderr)
    return row


def _clear(runs_dir: str | None, out_ply: str | None) -> None:
    """Removes what an earlier run of the same command wrote (the command refuses to overwrite)."""
    if runs_dir:
        shutil.rmtree(runs_dir, ignore_errors=True)
    if out_ply:
        Path(out_ply).unlink(missing_ok=True)


def baselines(env: dict) -> dict:
    t_int = min(timed([sys.executable, "-c", "pass"], env, 120)[0] for _ in range(3))
    t_imp = min(timed([sys.executable, "-c", "import cagegs_ns.cli.deform"], env, 300)[0] for _ in range(2))
    return {"interpreter_s": t_int, "imports_s": t_imp - t_int}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--n", type=int, nargs="+", default=[200_000], help="Gaussians of the source")
    ap.add_argument("--cases", nargs="+", default=["ply", "config"], choices=["ply", "config"])
    ap.add_argument(
        "--threads", type=int, default=None, help="OMP_NUM_THREADS of the command (default: unset)"
    )
    ap.add_argument("--extra", default="", help="more flags for every command, as one string")
    ap.add_argument("--label", default="", help="suffix of the result file name")
    ap.add_argument("--importtime", action="store_true", help="also profile imports (-X importtime)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds before a command is stopped")
    ap.add_argument(
        "--work-dir", type=Path, default=None, help="where inputs and outputs go (default: a temp dir)"
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from _machine import machine_info, machine_slug, portable_command

    env = child_env(args.threads)
    tmp = args.work_dir or Path(tempfile.mkdtemp(prefix="cagegs_bench_cli_"))
    tmp.mkdir(parents=True, exist_ok=True)
    extra = shlex.split(args.extra)
    base = baselines(env)
    print(
        f"interpreter {base['interpreter_s']:.2f}s, imports of the command {base['imports_s']:.2f}s",
        flush=True,
    )
    kernel = native_kernel(env, args.device)
    if kernel is not None:
        print(
            f"fused kernel {'ready' if kernel['available'] else 'unavailable'} in {kernel['seconds']:.2f}s "
            "(built once per machine, not timed in the rows)",
            flush=True,
        )
    rows = []
    for n in args.n:
        t0 = time.perf_counter()
        paths = prepare(tmp, n, args.cases, env)
        print(f"inputs for N={n:,} made in {time.perf_counter() - t0:.1f}s (not timed)", flush=True)
        for case in args.cases:
            cmd = case_command(case, paths, tmp, n, args.device, extra)
            row = {
                "case": case,
                "num_gaussians": n,
                **run_case(cmd, env, base, args.timeout, args.importtime),
            }
            rows.append(row)
            stages = " ".join(f"{k} {v:.2f}" for k, v in row["stages_s"].items())
            print(
                f"{case:6s} N={n:>9,} wall {row['wall_s']:7.2f}s = interpreter {row['interpreter_s']:.2f} + "
                f"imports {row['imports_s']:.2f} + stages {row['stages_total_s'] or 0:.2f} "
                f"[{stages}] + other {row['other_s']:.2f}  load {row['load_average_before']}  "
                f"Chamfer {row['chamfer_before']} -> {row['chamfer_after']}",
                flush=True,
            )
            for imp in row.get("slowest_imports", [])[:8]:
                by = f" (by {imp['imported_by']})" if imp["imported_by"] else ""
                print(f"         import {imp['module']:40s} {imp['cumulative_s']:6.2f}s{by}", flush=True)
    info = machine_info(args.device)
    label = f"_{args.label}" if args.label else ""
    out = args.out or REPO / "benchmarks" / "results" / f"cli_{machine_slug('cpu')}_{args.device}{label}.json"
    if args.device == "cuda" and args.out is None and info.get("gpu"):
        out = (
            REPO
            / "benchmarks"
            / "results"
            / f"cli_{re.sub(r'[^a-z0-9]+', '-', info['gpu'].lower())}{label}.json"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": info,
        "device": args.device,
        "command": portable_command([sys.executable, *sys.argv]),
        "omp_num_threads": args.threads,
        "baselines": base,
        "native_kernel": kernel,
        "rows": rows,
    }
    out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
