"""``ns-cage-eval``: numbers for a deformed run — Chamfer to the target, per-Gaussian statistics,
render metrics against reference images (CUDA), and the paper's DINO directional similarity.

The target is brought into the frame the run recorded in its deform_report.json (ns-cage-deform's
--target-up, --target-yaw, including the yaw --target-yaw auto picked, --target-transform and
--source-up), and the command says which frame it used; each flag given overrides its part.

Examples:
    ns-cage-eval --load-config outputs/chair/cagegs/2025-01-01_000000/config.yml --target chair9.obj
    ns-cage-eval --load-config RUN/config.yml --target plane.obj --target-up z --target-yaw 90 \\
        --source-config SRC/config.yml --output-json eval.json
    ns-cage-eval --load-config RUN/config.yml --render --reference gt/transforms.json
    ns-cage-eval --load-config RUN/config.yml --dino-images src_renders/ target.png dfm_renders/
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import tyro

from cagegs_ns.eval.evaluate import EvalSettings, evaluate


@dataclass
class EvalCommand(EvalSettings):
    """Evaluate a deformed run (or any splatfacto run): geometry, Gaussian statistics, renders, DINO."""

    output_json: Optional[Path] = None
    """Write every number here (default: eval.json in the run folder)."""
    verbose: bool = False
    """Show full tracebacks on errors."""

    def main(self) -> int:
        from rich.console import Console

        from cagegs_ns.ns.render import render_metrics

        results = evaluate(self, render=render_metrics)
        out = self.output_json or Path(self.load_config).parent / "eval.json"
        _write_json(out, results)
        Console().print(results_table(results))
        Console(stderr=True).print(f"[bold green]wrote[/bold green] {out}")
        return 0


# --------------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.3e}"
    return str(v)


def _rows(results: dict[str, Any]) -> list[tuple[str, str]]:
    rows = [("Gaussians", _fmt(results["num_gaussians"]))]
    cham = results.get("chamfer")
    if cham and cham.get("selection"):
        rows.append(("scored Gaussians (in the run's box)", _fmt(cham["selection"]["count"])))
    if cham:
        rows.append(("Chamfer (deformed → target)", _fmt(cham["deformed"])))
        if "source" in cham:
            rows.append(("Chamfer (source → target)", _fmt(cham["source"])))
            if cham.get("reduction") is not None:
                rows.append(("Chamfer reduction", f"{100 * cham['reduction']:.1f} %"))
    st = results.get("statistics") or {}
    for key, label in (
        ("elongation", "elongation max/min, median"),
        ("elongation_source", "source elongation, median"),
        ("scale_ratio_max", "scale ratio (largest), median"),
        ("scale_ratio_min", "scale ratio (smallest), median"),
        ("volume_ratio", "volume ratio, median"),
        ("stretch_max", "largest stretch of J, p95"),
    ):
        if key in st and st[key].get("count"):
            q = "p95" if label.endswith("p95") else "median"
            rows.append((label, _fmt(st[key][q])))
    if "det_nonpositive" in st:
        rows.append(("det J <= 0", _fmt(st["det_nonpositive"])))
    if "outside_count" in st:
        rows.append(
            ("outside the source cage", f"{_fmt(st['outside_count'])} ({100 * st['outside_fraction']:.2f} %)")
        )
    rend = results.get("render")
    if rend:
        if not rend.get("available"):
            rows.append(("render metrics", "unavailable (needs CUDA)"))
        else:
            for key in ("psnr", "ssim", "lpips"):
                if key in rend:
                    rows.append((key.upper(), _fmt(rend[key]) if rend[key] is not None else "unavailable"))
            rows.append(("render seconds", _fmt(rend["render_seconds"])))
    dino = results.get("dino")
    if dino:
        rows.append(
            ("DINO directional similarity", _fmt(dino["mean"]) if dino.get("available") else "unavailable")
        )
    return rows


def results_table(results: dict[str, Any]) -> Any:
    """A rich Table of the headline numbers."""
    from rich.table import Table

    table = Table(title=f"ns-cage-eval: {results['run']}", title_justify="left")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in _rows(results):
        table.add_row(k, v)
    return table


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _write_json(path: Path, results: dict[str, Any]) -> None:
    from cagegs_ns.io.atomic import atomic_write_text

    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"folder of --output-json does not exist: {path.parent}")
    atomic_write_text(path, json.dumps(_jsonable(results), indent=1) + "\n")


def entrypoint() -> None:
    """Console script entry point."""
    from cagegs_ns.cli._common import run_cli

    cmd = tyro.cli(EvalCommand)
    sys.exit(run_cli(cmd.main, verbose=cmd.verbose))


if __name__ == "__main__":
    entrypoint()
