"""Text → Shap-E proxy → cage → run: time and peak memory, with tiny and real-size pipelines.

Pipelines (``--sizes``):

- ``tiny``: the tests' randomly initialised Shap-E pipeline (``tests/_tiny_shap_e.py``): the cost
  of everything around the model.
- ``real``: ``openai/shap-e`` from the Hugging Face cache when it is there (``"weights": "real"``);
  otherwise a pipeline of the published model's size (24-layer prior, CLIP ViT-L/14 text tower,
  256-wide renderer) with random weights (``"weights": "random"``): the same computation, not
  the same mesh. The parameter count is recorded either way.

For each, the generator alone (the pipeline's load from its folder, then load + generation +
the mesh written), then the whole job (``cagegs_ns.job.run``: text → proxy → cage → deform →
write) on the procedural example run of N Gaussians, each with its seconds and peak GPU memory
(``torch.cuda.max_memory_allocated``). Nothing is downloaded (``HF_HUB_OFFLINE=1``).

Usage:
    python benchmarks/bench_proxy.py --device cuda
    python benchmarks/bench_proxy.py --device cpu --sizes tiny --steps 2 --n 5000 --learn-steps 50

Writes ``benchmarks/results/proxy_<machine>.json`` (``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"
REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests"), str(REPO / "benchmarks")]

import torch  # noqa: E402
from _machine import machine_info, machine_slug, portable_command  # noqa: E402


def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak(device: torch.device) -> int | None:
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    return int(torch.cuda.max_memory_allocated(device))


def _pipeline(size: str, work: Path, device: torch.device) -> tuple[str, str, float]:
    """(model folder or id, weights, seconds to build it) for ``size``."""
    from _tiny_shap_e import save_text_pipeline

    from cagegs_ns.generators.shap_e import TEXT_MODEL, weights_cached

    if size == "real" and weights_cached(TEXT_MODEL):
        return TEXT_MODEL, "real", 0.0
    t0 = time.perf_counter()
    dtype = torch.float16 if device.type == "cuda" and size == "real" else torch.float32
    folder = save_text_pipeline(work / f"shap_e_{size}", size=size, dtype=dtype)
    return str(folder), "random", time.perf_counter() - t0


def bench_size(size: str, args, work: Path, run_config: Path, device: torch.device) -> dict:
    from cagegs_ns.generators.shap_e import ShapEGenerator
    from cagegs_ns.job import Job, Output, Runtime, Source, Target, run
    from cagegs_ns.proxy import ProxySettings, make_proxy_target

    model, weights, build_s = _pipeline(size, work, device)
    settings = ProxySettings(seed=0, steps=args.steps, model=model)
    row: dict = {"size": size, "weights": weights, "model": model if weights == "real" else f"random {size}"}
    row["build_random_pipeline_s"] = build_s if weights == "random" else None

    _peak_reset(device)
    gen = ShapEGenerator()
    gen.configure(settings, str(device))
    t0 = time.perf_counter()
    pipe = gen.load_pipeline(model, image=False, device=str(device))
    row["load_s"] = time.perf_counter() - t0
    row["parameters"] = sum(
        p.numel() for c in pipe.components.values() if isinstance(c, torch.nn.Module) for p in c.parameters()
    )
    row["dtype"] = str(pipe.dtype).replace("torch.", "")
    del pipe
    _peak_reset(device)

    report: dict = {}
    t0 = time.perf_counter()
    make_proxy_target("shap-e", args.prompt, None, work / f"proxy_{size}", settings, str(device), report)
    row["generator_s"] = time.perf_counter() - t0
    row["generator_peak_gpu_bytes"] = _peak(device)
    row["proxy_faces"] = report.get("faces")
    print(f"[{size}] load {row['load_s']:.2f} s, load + generate {row['generator_s']:.2f} s, "
          f"{row['parameters']:,} parameters ({weights} weights)", flush=True)  # fmt: skip

    _peak_reset(device)
    job = Job.from_preset(
        "default",
        source=Source(config=run_config),
        target=Target(text=args.prompt),
        proxy=settings,
        # random weights give a random proxy: time the whole job even when the guard would refuse it
        output=Output(output_dir=work / f"runs_{size}", timestamp=f"bench_{size}", force=True),
        runtime=Runtime(device=device.type, progress=False),
    )
    if args.learn_steps is not None:
        job.learn.num_steps = args.learn_steps
        job.learn.refine_steps = 0
    t0 = time.perf_counter()
    outcome = run(job)
    row["job_s"] = time.perf_counter() - t0
    row["job_stages_s"] = outcome.timings
    row["job_peak_gpu_bytes"] = _peak(device)
    row["chamfer_before_after"] = [
        outcome.report["learning"]["chamfer_before"],
        outcome.report["learning"]["chamfer_after"],
    ]
    row["run_has_target_proxy_obj"] = (Path(outcome.config_path).parent / "target_proxy.obj").is_file()
    print(
        f"[{size}] job {row['job_s']:.2f} s: " + ", ".join(f"{k} {v:.2f}" for k, v in outcome.timings.items())
    )
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    ap.add_argument("--sizes", nargs="+", default=["tiny", "real"], choices=["tiny", "real"])
    ap.add_argument("--prompt", default="a tall chair")
    ap.add_argument("--steps", type=int, default=64, help="denoising steps (--proxy-steps)")
    ap.add_argument("--n", type=int, default=200_000, help="Gaussians of the procedural source run")
    ap.add_argument(
        "--learn-steps", type=int, default=None, help="cage learning steps (default: the preset's)"
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    device = torch.device(args.device)
    from cagegs_ns.ns.example_run import make_example_run

    with tempfile.TemporaryDirectory(prefix="cagegs_bench_proxy_") as tmp:
        work = Path(tmp)
        run_config = make_example_run(work / "source", n=args.n, seed=0, sh_degree=3, like_trained=True)
        rows = [bench_size(size, args, work, run_config, device) for size in args.sizes]
    result = {
        "machine": machine_info(device),
        "command": portable_command(sys.argv),
        "device": str(device),
        "prompt": args.prompt,
        "steps": args.steps,
        "num_gaussians": args.n,
        "rows": rows,
        "note": "random weights: a pipeline of that size with random weights (the real ones were not in "
        "the Hugging Face cache); its mesh is not Shap-E's, its cost is.",
    }
    out = args.out or REPO / "benchmarks" / "results" / f"proxy_{machine_slug(device)}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
