"""Cold ``write`` stage: writing a run (``cagegs_ns.ns.run_writer.write_run``) in a fresh process.

Each repeat starts a new interpreter that reads a source run's checkpoint and then times the
``write_run`` call alone (config.yml, checkpoint, report), so the imports the write itself needs are
included. ``--compare PATH`` times another source tree of the package the same way, alternating with
this one (e.g. an older checkout, whose writer imported nerfstudio to load and dump the config).

Usage:
    python benchmarks/bench_write.py --config outputs/.../config.yml [--compare /path/to/old/tree]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from _machine import load_average, machine_info  # noqa: E402  (benchmarks/ is on sys.path as a script)

REPO = Path(__file__).resolve().parents[1]

_CHILD = """
import sys, time, uuid
from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
try:
    from cagegs_ns.ns.run_writer import write_run
except ImportError:
    from cagegs_ns.io.run_writer import write_run
cfg, out = sys.argv[1], sys.argv[2]
ckpt, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(cfg))
t = time.perf_counter()
write_run(cfg, out, "bench", splats, timestamp=uuid.uuid4().hex[:12], source_ckpt=ckpt, interpolation=1.0)
print(time.perf_counter() - t)
"""


def _time_once(tree: Path, config: Path, out: Path) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(config), str(out)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tempfile.gettempdir(),
        timeout=600,
        check=True,
    )
    return float(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, required=True, help="a source run's config.yml")
    ap.add_argument("--compare", type=Path, default=None, help="another source tree to time the same way")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "write_cpu.json")
    args = ap.parse_args()

    trees = {"this": REPO} | ({"compare": args.compare.resolve()} if args.compare else {})
    seconds: dict[str, list[float]] = {name: [] for name in trees}
    load_before = load_average()
    with tempfile.TemporaryDirectory(prefix="cagegs_bench_write_") as tmp:
        for _ in range(args.repeats):
            for name, tree in trees.items():
                seconds[name].append(_time_once(tree, args.config.resolve(), Path(tmp)))
    rows = {
        name: {"seconds": s, "min_s": min(s), "tree": "this checkout" if name == "this" else trees[name].name}
        for name, s in seconds.items()
    }
    for name, row in rows.items():
        print(
            f"{name:8s} write_run cold: min {row['min_s']:.3f} s  (all: {', '.join(f'{v:.3f}' for v in row['seconds'])})"
        )
    if "compare" in rows:
        print(f"compare / this: {rows['compare']['min_s'] / rows['this']['min_s']:.1f}x")
    result = {
        "machine": machine_info("cpu"),
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "command": "python benchmarks/bench_write.py --config SOURCE_RUN/config.yml"
        + (" --compare OTHER_TREE" if args.compare else "")
        + f" --repeats {args.repeats}",
        "source_run": "/".join(args.config.resolve().parent.parts[-3:]),
        "rows": rows,
        "cases": [{"tree": row["tree"], "write_run_cold_min_s": row["min_s"]} for row in rows.values()],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
