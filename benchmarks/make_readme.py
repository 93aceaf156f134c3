"""Write ``benchmarks/README.md`` from the result files ``benchmarks/results/*.json``.

Every table in that README is generated here from the JSON a benchmark wrote; run this after a
benchmark has written new results::

    python benchmarks/make_readme.py            # rewrites benchmarks/README.md
    python benchmarks/make_readme.py --check    # exit 1 if the README is not up to date

A result file whose name matches no known benchmark still gets a generic table (its scalar fields
and its ``rows``/``cases`` list).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
README = HERE / "README.md"

Table = list[str]


# --------------------------------------------------------------------------------------------------
# formatting
# --------------------------------------------------------------------------------------------------


def _num(x: Any, digits: int = 4) -> str:
    """A number with ``digits`` significant digits ("—" for None)."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return f"{x:,}"
    if isinstance(x, float):
        if x == 0:
            return "0"
        if abs(x) >= 10**digits:
            return f"{x:,.0f}"
        if abs(x) < 1e-4:
            return f"{x:.{digits - 1}e}"
        return f"{x:.{digits}g}"
    return str(x)


def _table(header: list[str], rows: list[list[Any]]) -> Table:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(c if isinstance(c, str) else _num(c) for c in row) + " |" for row in rows]
    return out


def _count(n: int) -> str:
    return (
        f"{n // 1_000_000}M"
        if n >= 1_000_000 and n % 1_000_000 == 0
        else f"{n // 1000}k"
        if n >= 1000
        else str(n)
    )


def _machine(d: dict[str, Any]) -> str:
    """One line: device, threads, torch, load average (whatever the file recorded)."""
    m = d.get("machine") if isinstance(d.get("machine"), dict) else d.get("meta") or {}
    if not isinstance(m, dict):
        m = {}
    device = m.get("gpu") or d.get("device") if m.get("gpu") or "NVIDIA" in str(d.get("device", "")) else None
    cpu = m.get("cpu_model") or m.get("cpu") or m.get("device_name")
    parts = []
    if device:
        parts.append(str(device))
    elif cpu:
        cores = m.get("cpu_cores") or m.get("cores") or m.get("cpu_count")
        parts.append(f"{cpu}" + (f", {cores} cores" if cores else ""))
    threads = m.get("torch_threads")
    if threads and not device:
        parts.append(f"{threads} torch thread{'s' if threads != 1 else ''}")
    torch_version = m.get("torch") or d.get("torch")
    if torch_version:
        parts.append(f"torch {torch_version}")
    load = m.get("load_average_1_5_15min") or m.get("load_average")
    if load:
        parts.append("load average " + " / ".join(f"{x:.2f}" for x in load))
    line = "; ".join(parts) if parts else "machine not recorded"
    command = d.get("command") or m.get("command")
    note = d.get("note")
    return (
        f"Machine: {line}."
        + (f" Command: `{command}`." if command else "")
        + (f" Note: {note}" if note else "")
    )


# --------------------------------------------------------------------------------------------------
# one renderer per benchmark
# --------------------------------------------------------------------------------------------------


def _deform(d: dict[str, Any]) -> Table:
    scheme_names = {
        "exact": "exact J, fused kernel",
        "exact_torch": "exact J, PyTorch AD",
        "sampled": "sampled J (paper)",
    }
    rows = []
    for r in d["runs"]:
        st = r["stages"]
        sec = {k: v["seconds"] for k, v in st.items()}
        rows.append(
            [
                _count(r["n"]),
                r["device"],
                scheme_names.get(r["scheme"], r["scheme"]),
                sec.get("mvc"),
                sec.get("field"),
                sec.get("cov_sh"),
                sec.get("fast"),
            ]
        )
    return _table(
        [
            "N",
            "device",
            "Jacobian",
            "MVC alone",
            "MVC + J",
            "covariance + SH, float64",
            "viewer fast path, float32",
        ],
        rows,
    )


def _e2e(d: dict[str, Any]) -> Table:
    rows = []
    for r in d["rows"]:
        graph = r.get("learn_cuda_graph")
        rows.append(
            [
                r["case"],
                r["num_gaussians"],
                r["jacobian"],
                r.get("jacobian_backend", "—"),
                "—" if graph is None else ("CUDA graphs" if graph else "eager"),
                r["total_s"],
                r.get("cold_total_s"),
                r["stages_s"].get("learn_cages"),
                r["deformation_stages_s"],
                r.get("peak_gpu_memory_gib"),
                r.get("chamfer_after"),
            ]
        )
    return _table(
        [
            "case",
            "N",
            "Jacobian",
            "backend",
            "learning steps",
            "total s (warm)",
            "total s (first run)",
            "learn s",
            "deformation stages s",
            "peak GPU GiB",
            "Chamfer after",
        ],
        rows,
    )


def _pairs(d: dict[str, Any]) -> Table:
    rows = [
        [
            r["pair"],
            r["target_yaw_deg"],
            r["cd_identity_baseline"],
            r["cd_after"],
            f"{r['ratio']:.2f}×",
            r.get("folds", "—"),
            r.get("min_det_j", "—"),
            r.get("folds_interior", "—"),
            r["seconds_learn"],
        ]
        for r in d["rows"]
    ]
    ratios = [r["ratio"] for r in d["rows"]]
    head = [
        "pair",
        "target yaw",
        "CD identity baseline",
        "CD after",
        "ratio",
        "folded Gaussians",
        "min det J",
        "folded points inside the cage",
    ]
    out = _table([*head, "seconds"], rows)
    subdiv = (d.get("meta", {}).get("config") or {}).get("refine_subdivisions")
    if subdiv:
        out = [
            f"With `--learn.refine-subdivisions {subdiv}` (the refinement on cages split 1-to-4).",
            "",
        ] + out
    summary = f"Mean ratio {statistics.mean(ratios):.2f}×, worst {max(ratios):.2f}× (lower is better)"
    if all("folds" in r for r in d["rows"]):
        folded = sum(r["folds"] > 0 for r in d["rows"])
        summary += f"; {folded} of {len(ratios)} pairs with a folded Gaussian (det J <= 0)"
    if all("folds_interior" in r for r in d["rows"]):
        inside = sum(r["folds_interior"] > 0 for r in d["rows"])
        summary += f", {inside} with a folded point anywhere inside the source cage (20k random points)"
    return out + ["", summary + "."]


def _learn(d: dict[str, Any]) -> Table:
    meta = d["meta"]
    out = [f"{_count(meta['num_gaussians'])} Gaussians, {meta['source']} → {meta['target']}.", ""]
    return out + _table(["stage", "seconds"], [[k, v] for k, v in d["seconds"].items()])


def _learn_modes(d: dict[str, Any]) -> Table:
    rows = [
        [r["mode"], r["median_s"], 1000 * r["per_network_step_s"], r["refine_s"], r["chamfer_after"][0]]
        for r in d["rows"]
    ]
    return _table(
        ["learning steps", "all steps s", "per network step ms", "refinement s", "Chamfer after"], rows
    )


def _scale(d: dict[str, Any]) -> Table:
    return _table(
        [
            "N",
            "device",
            "MVC + exact J s",
            "covariance + SH s",
            "total s",
            "peak RSS GiB",
            "peak GPU GiB",
            "all finite",
        ],
        [
            [
                _count(d["n"]),
                d["device"],
                d["mvc_and_exact_jacobian_s"],
                d["covariance_and_sh_s"],
                d["total_deformation_s"],
                d["peak_rss_gib"],
                d.get("peak_gpu_gib"),
                d["all_outputs_finite"],
            ]
        ],
    )


def _slider(d: dict[str, Any]) -> Table:
    rows = [
        [_count(c["N"]), c["sh_degree"], c["precision"], c.get("cuda_graph", "—"), 1000 * c["median_s"]]
        for c in d["cases"]
    ]
    return _table(["N", "SH degree", "precision", "CUDA graph", "median ms per update"], rows)


def _edit(d: dict[str, Any]) -> Table:
    goals = d.get("goal_ms", {})
    names = [k for k in ("eager", "graphed", "reference") if any(k in c["paths"] for c in d["cases"])]
    rows = []
    for c in d["cases"]:
        goal = goals.get(str(c["N"]))
        rows.append(
            [_count(c["N"]), _num(c["precompute_s"], 3)]
            + [_num(1e3 * c["paths"][k]["median_s"], 3) if k in c["paths"] else "" for k in names]
            + [goal if goal is not None else ""]
        )
    header = ["N", "cage field (s, once)"] + [f"{k} update (ms, median)" for k in names] + ["goal (ms, GPU)"]
    return _table(header, rows)


def _fidelity_summary(o: dict[str, Any]) -> list[str]:
    """The object's checks and what its rows say, as sentences (the README's fidelity paragraph is
    written from these)."""
    c = o["ceiling"]["psnr_object"]
    ch = o.get("checks")
    src = o["source"]
    out = []
    steps = src.get("train_steps")
    if steps is not None:
        planned = src.get("planned_steps")
        full = src.get("full_resolution_step")
        out.append(
            f"- Steps: {steps:,} reached"
            + (f" of {planned:,} planned" if planned else "")
            + (f", full resolution from step {full:,}" if full is not None else "")
            + (f", {src['train_seconds']:.0f} s" if src.get("train_seconds") else "")
            + "."
        )
    if ch is None:
        out.append("- Checks: not recorded (this result predates the ceiling and convergence checks).")
    else:
        b, s = ch["bound"], ch["source"]
        out.append(
            "- **Valid**: every row within 1 dB of the ceiling or below it."
            if b["valid"]
            else "- **INVALID**: " + "; ".join(b["reasons"]) + "."
        )
        out.append(
            f"- Source converged (train-view ceiling {s['train_view_ceiling_db']:.2f} dB, floor {s['floor_db']:g})."
            if s["converged"]
            else "- **Source not converged**: " + "; ".join(s["reasons"]) + "."
        )
        if b.get("affine_minus_ceiling_db") is not None:
            out.append(
                f"- Affine map (exact for ours): ours − ceiling {b['affine_minus_ceiling_db']:+.2f} dB."
            )
    vs_pos, below, ties = [], [], []
    for name, d in o["deformations"].items():
        diff = d.get("differences", {})
        if "ours_minus_position_db" in diff:
            vs_pos.append(f"{name} {diff['ours_minus_position_db']:+.2f}")
            if diff["ours_minus_position_db"] <= 0:
                below.append(name)
        if "ours_minus_sampled_db" in diff and abs(diff["ours_minus_sampled_db"]) < 0.1:
            ties.append(name)
    if vs_pos:
        out.append("- Ours − position-only (dB, object mask): " + ", ".join(vs_pos) + ".")
        out.append(
            "- Ours does not beat position-only: " + ", ".join(below) + "."
            if below
            else "- Ours beats position-only under every deformation."
        )
    if ties:
        out.append("- Ours ties the paper's sampled J (within 0.1 dB): " + ", ".join(ties) + ".")
    framed = [
        f"{name} {d['ceiling_at_this_framing']['psnr_object']:.2f}"
        for name, d in o["deformations"].items()
        if "ceiling_at_this_framing" in d
    ]
    if framed:
        out.append(
            f"- Ceiling at each deformation's framing (dB; {c:.2f} at its own): " + ", ".join(framed) + "."
        )
    finer = [
        f"{name} {d['finer_ground_truth']['ours_change_db']:+.2f}"
        for name, d in o["deformations"].items()
        if "finer_ground_truth" in d
    ]
    if finer:
        out.append("- Ours against a finer ground-truth mesh (change, dB): " + ", ".join(finer) + ".")
    return out


def _fidelity(d: dict[str, Any]) -> Table:
    out: Table = []
    if "valid" in d:
        out += [
            "All objects valid." if d["valid"] else "**INVALID RESULT**: see the objects' checks below.",
            "",
        ]
    for o in d["objects"]:
        src, c = o["source"], o["ceiling"]
        how = "" if src.get("kind") == "reference" else f", trained on {o['train_views']} unlit renders"
        out += [
            f"**{o['name']}**: {src['description']}{how}"
            + ("" if src.get("kind") == "reference" else f" ({o['train_size']}²) of the mesh")
            + f"; {o['test_views']} held-out views at {o.get('size', o['train_size'])}², {d['background']} background. "
            f"Ceiling (undeformed splat vs undeformed mesh): PSNR {c['psnr_object']:.2f} dB, SSIM "
            f"{c['ssim_object']:.4f} in the object mask.",
            "",
            *_fidelity_summary(o),
            "",
        ]
        rows = [
            [
                name,
                r["label"],
                r["psnr_object"],
                r["ssim_object"],
                r.get("psnr_union"),
                r["psnr"],
                r.get("lpips"),
            ]
            for name, dfm in o["deformations"].items()
            for r in dfm["rows"]
        ]
        out += _table(
            [
                "deformation",
                "method",
                "PSNR (object) ↑",
                "SSIM (object) ↑",
                "PSNR (union) ↑",
                "PSNR ↑",
                "LPIPS ↓",
            ],
            rows,
        )
        out.append("")
    if d.get("lpips_unavailable"):
        out.append(f"LPIPS: {d['lpips_unavailable']}")
    if d.get("peak_rss_gib") is not None:
        out += ["", f"Peak resident memory of the evaluation: {d['peak_rss_gib']:.2f} GiB."]
    return out


def _sampled_jacobian(d: dict[str, Any]) -> Table:
    e = d["relative_error"]
    return [
        f"{d['mesh']}, {d['deformation']} ({d['description']}): {d['points']:,} surface points, "
        f"{d['samples']:,} of them sampled; relative error ‖J_sampled − J‖_F / ‖J‖_F.",
        "",
    ] + _table(
        ["median", "p90", "p99", "max", "fraction > 0.1"],
        [[e["p50"], e["p90"], e["p99"], e["max"], e["fraction_above_0.1"]]],
    )


def _silhouette(d: dict[str, Any]) -> Table:
    return _table(
        ["", "before", "after"],
        [
            ["mean IoU", d["mean_iou_before"], d["mean_iou_after"]],
            [
                "Gaussian centres' RMS error / cage half-diagonal",
                d["means_rms_error_rel_before"],
                d["means_rms_error_rel_after"],
            ],
            [
                "cage vertices' RMS error / cage half-diagonal",
                d["cage_rms_error_rel_before"],
                d["cage_rms_error_rel_after"],
            ],
        ],
    ) + [
        "",
        f"{d['steps']} steps, {1000 * d['seconds_per_step']:.0f} ms each, {d['num_gaussians']:,} Gaussians.",
    ]


def _stage_names(rows: list[dict[str, Any]]) -> list[str]:
    """The job stages timed in any of the command runs ``rows`` (their ``stages_s``), in order."""
    names: list[str] = []
    for r in rows:
        names += [k for k in r.get("stages_s", {}) if k not in names]
    return names


def _stage_cells(row: dict[str, Any], names: list[str]) -> list[str]:
    """One command run's stage seconds under ``names`` (blank where it did not time that stage)."""
    stages = row.get("stages_s", {})
    return [_num(stages[k], 3) if k in stages else "" for k in names]


def _cli(d: dict[str, Any]) -> Table:
    stages = _stage_names(d["rows"])
    chamfer = any("chamfer_after" in r for r in d["rows"])
    rows = [
        [r["case"], _count(r["num_gaussians"]), _num(r["wall_s"], 3), _num(r["imports_s"], 3)]
        + _stage_cells(r, stages)
        + [_num(r["other_s"], 3)]
        + ([f"{_num(r.get('chamfer_before'))} → {_num(r.get('chamfer_after'))}"] if chamfer else [])
        for r in d["rows"]
    ]
    header = ["from", "N", "wall (s)", "interpreter + imports (s)", *stages, "other (s)"]
    return _table(header + (["Chamfer before → after"] if chamfer else []), rows)


def _paper(d: dict[str, Any]) -> Table:
    stages = _stage_names(list(d["rows"].values()))
    flags = " ".join(d.get("paper_flags", []))
    rows = [
        [f"{label} (`{flags}`)" if label == "paper" else "ours (defaults)", _num(r["wall_s"], 3)]
        + _stage_cells(r, stages)
        for label, r in d["rows"].items()
    ]
    return _table(["settings", "wall (s)", *stages], rows) + [
        "",
        f"{_count(d['num_gaussians'])} Gaussians, a fresh process each; the paper's settings take "
        f"{_num(d['paper_over_ours_wall'], 3)}× our wall clock here. The paper reports about "
        f"{d['paper_reported_s'] / 60:.0f} min on an {d['paper_reported_hardware']}.",
    ]


def _cold_start(d: dict[str, Any]) -> Table:
    rows = [[k, _num(v, 3)] for k, v in d.get("phases_s", {}).items()]
    rows += [[f"  {k}", _num(v, 3)] for k, v in d.get("learn_timings_s", {}).items()]
    return _table(["phase of a fresh process", "seconds"], rows)


def _batch(d: dict[str, Any]) -> Table:
    sides = d.get("sides", {})
    names = {
        "fresh": "fresh `ns-cage-deform` processes",
        "warm": "`ns-cage-batch`, one warm worker",
        "ray": "`ns-cage-batch --backend ray`, local Ray",
    }
    rows = []
    for name in d.get("order", list(sides)):
        s = sides[name]
        per_job = s.get("per_job_s") or []
        rows.append(
            [
                names.get(name, name),
                s.get("jobs", d.get("jobs")),
                _num(s["wall_s"], 3),
                _num(s["jobs_per_minute"], 3),
                _num(statistics.mean(per_job), 3) if per_job else "—",
                _num(s.get("first_job_s"), 3) if "first_job_s" in s else "—",
                _num(s.get("later_jobs_mean_s"), 3) if "later_jobs_mean_s" in s else "—",
            ]
        )
    out = _table(
        ["", "jobs", "wall (s)", "jobs / min", "per job (s)", "first job (s)", "later jobs (s)"], rows
    )
    speedup = d.get("speedup_warm_over_fresh")
    what = f"{_count(d['gaussians'])} Gaussians, preset `{d.get('preset')}`, {d.get('device')}"
    out += ["", f"{what}; warm / fresh: **{_num(speedup, 3)}×** the jobs per minute." if speedup else what]
    return out


def _scene_example(d: dict[str, Any]) -> Table:
    c = d["checks"]
    rows = [
        ["Gaussians (in the box)", f"{c['gaussians']:,} ({c['in_box']:,})"],
        ["outside the box, changed", c["outside_box_changed"]],
        ["floor in the box, largest move / box height", _num(c["floor_in_box_max_move_of_box_height"], 3)],
        ["the chair's lowest point, move / box height", _num(c["object_lowest_point_move_of_box_height"], 3)],
        ["Chamfer before → after", f"{_num(c['chamfer_before'])} → {_num(c['chamfer_after'])}"],
        ["job (s)", _num(c["job_seconds"], 3)],
    ]
    return _table(["check", "value"], rows)


def _scene_capture(d: dict[str, Any]) -> Table:
    box = d["box"]
    rows = []
    for label, r in d["runs"].items():
        c = r["checks"]
        learned = r.get("chamfer_after") is not None
        rows.append(
            [
                label,
                "yes" if c["outside_box_bitwise_equal"] else "**no**",
                _num(c["support_max_displacement_over_box_height"], 3),
                _num(c["object_lowest_moved_over_box_height"], 3),
                f"{_num(c['object_height_before'], 3)} → {_num(c['object_height_after'], 3)}",
                f"{_num(r['chamfer_before'])} → {_num(r['chamfer_after'])}" if learned else "(manual cage)",
                len(r.get("warnings", [])),
            ]
        )
    return _table(
        ["run", "outside the box bitwise", "support in the box, largest move / box height",
         "object's lowest point, move / box height", "object height", "Chamfer", "warnings"],
        rows,
    ) + [
        "",
        f"{d['capture']}; splatfacto {d['train_iterations']:,} iterations, {_count(d['num_gaussians'])} "
        f"Gaussians. The box (found by `scene_capture.py find-box`, pick `{d.get('pick', 'round')}`): "
        f"`{box['flags']}`. ns-export: {d['ns_export']}.",
    ]  # fmt: skip


def _gib(x: Any) -> str:
    return "—" if x is None else f"{x / 1024**3:.2f}"


def _proxy(d: dict[str, Any]) -> Table:
    rows = []
    for r in d.get("rows", []):
        st = r.get("job_stages_s", {})
        rows.append(
            [
                f"{r['size']} ({r['weights']} weights)",
                r.get("parameters"),
                r.get("dtype", "—"),
                _num(r.get("load_s"), 3),
                _num(r.get("generator_s"), 3),
                _gib(r.get("generator_peak_gpu_bytes")),
                _num(st.get("resolve_target"), 3),
                _num(st.get("cage"), 3),
                _num(st.get("deform"), 3),
                _num(st.get("write"), 3),
                _num(r.get("job_s"), 3),
                _gib(r.get("job_peak_gpu_bytes")),
            ]
        )
    head = (
        f"Prompt {d.get('prompt')!r}, {d.get('steps')} denoising steps, a procedural source of "
        f"{_count(int(d.get('num_gaussians', 0)))} Gaussians; seconds, GiB."
    )
    return [head, ""] + _table(
        ["pipeline", "parameters", "dtype", "load", "load + generate", "peak GPU", "job: target (proxy)",
         "cage", "deform", "write", "job total", "job peak GPU"],
        rows,
    )  # fmt: skip


def _outside_object(v: Any) -> str:
    if v is None:
        return "—"
    return "none left" if isinstance(v, float) and math.isnan(v) else _num(v, 3)


def _real_captures(d: dict[str, Any]) -> Table:
    rows = []
    for r in d["runs"]:
        guard = r.get("guard") or {}
        if r.get("exit_code"):
            verdict = "refused: " + (r.get("error") or f"exit {r['exit_code']}")[:90]
        else:
            verdict = "ok" if not guard.get("borderline") else f"{len(guard['borderline'])} borderline"
        fit = (
            f"IoU {_num(r.get('iou_before'), 3)} → {_num(r.get('iou_after'), 3)}"
            if r.get("iou_before") is not None
            else f"{_num(r.get('chamfer_before'))} → {_num(r.get('chamfer_after'))}"
            if r.get("chamfer_before") is not None
            else "—"
        )
        rows.append(
            [
                r["source"],
                r["target"],
                r.get("found_by") or "—",
                f"{_num(r.get('object'))} of {_num(r.get('num_gaussians'))}" if r.get("object") else "—",
                "yes" if r.get("support_plane") else "no" if "support_plane" in r else "—",
                fit,
                _num(r.get("outside_box_changed")) if "outside_box_changed" in r else "—",
                _num(r.get("psnr_outside_box"), 3) if "psnr_outside_box" in r else "—",
                _outside_object(r.get("psnr_outside_object")),
                verdict,
                "—" if r.get("export_exit_code") is None
                else f"ok, {_num(r.get('export_num_gaussians'))}" if r["export_exit_code"] == 0
                else f"exit {r['export_exit_code']}",
            ]
        )  # fmt: skip
    return _table(
        ["source", "target", "object found by", "Gaussians that move", "support", "Chamfer / IoU",
         "outside the box changed", "PSNR outside the box (dB)", "… and outside the reshaped object's box (dB)",
         "result guard", "ns-export"],
        rows,
    ) + ["", f"splatfacto trained {d.get('train_iterations', 3000):,} steps; default flags (`--source-up z`, "
         "meshes `--target-up y`). \"Outside the box changed\" counts the Gaussians outside the object's "
         "box that differ bitwise from the source; the PSNR is over the pixels whose rays miss that box, "
         "so it also drops where the reshaped object itself reaches out of its source box (inf: identical); "
         "the next column also leaves out the pixels whose rays meet the box around the reshaped object "
         "(around its moved Gaussians; in the runs that predate it, around the deformed cage, which can "
         "cover every pixel of every view: none left). ns-export: `ns-export "
         "gaussian-splat` of the written run and the Gaussians in its .ply (— : not exported; ns-export "
         "leaves out nearly transparent Gaussians, opacity below 1/255: one of the lego's)."
    ] + [f"Not collected: {m['source']} → {m['target']} ({m['why']})." for m in d.get("runs_missing", [])]  # fmt: skip


def _generic(d: Any) -> Table:
    if not isinstance(d, dict):
        return ["(not a JSON object)"]
    scalars = [
        [k, v]
        for k, v in d.items()
        if isinstance(v, int | float | str | bool) and "/" not in str(v) and k not in ("note", "command")
    ]
    out = _table(["field", "value"], scalars) if scalars else []
    for key in ("rows", "cases", "runs"):
        items = d.get(key)
        if isinstance(items, list) and items and isinstance(items[0], dict):
            cols = [k for k, v in items[0].items() if isinstance(v, int | float | str | bool)]
            out += ["", *_table(cols, [[it.get(c) for c in cols] for it in items])]
    return out


Renderer = Callable[[dict[str, Any]], Table]

SECTIONS: list[tuple[str, str, str, Renderer]] = [
    (
        "deform_*.json",
        "Deformation stages",
        "`benchmarks/bench_deform.py`: the deformation of N Gaussians (SH degree 3) by a 42-vertex cage "
        "under a smooth non-linear map, each (N, Jacobian) in its own process; seconds. The J columns "
        "include the MVC.",
        _deform,
    ),
    (
        "e2e_*.json",
        "End to end",
        "`benchmarks/bench_e2e.py`: the whole `ns-cage-deform` job (load, learn the cages, MVC, J, "
        "covariance + SH, write); the warm total is the second of two runs in one process.",
        _e2e,
    ),
    (
        "pairs_*.json",
        "Cage learning on the dev pairs",
        "`benchmarks/bench_pairs.py`: every pair of the shared `pairs.json`, scored with its protocol "
        "(bounding-box-diagonal normalisation, squared L2 Chamfer summed both ways), default settings.",
        _pairs,
    ),
    (
        "unseen_pairs_*.json",
        "Cage learning on unseen pairs",
        "`benchmarks/bench_pairs.py --pairs-file benchmarks/unseen_pairs.json`: other meshes of the same "
        "categories, never used for tuning; the quarter turn chosen by `--target-yaw auto`'s search.",
        _pairs,
    ),
    (
        "learn_cpu*.json",
        "A 200k-Gaussian source",
        "`benchmarks/bench_learn.py`: cage learning for a mesh turned into flat Gaussians, then the "
        "deformation of all of them.",
        _learn,
    ),
    (
        "learn_modes_*.json",
        "Cage-learning step modes on CUDA",
        "`benchmarks/bench_learn_modes.py`: the same 500 learning steps captured as CUDA graphs or run eagerly.",
        _learn_modes,
    ),
    (
        "scale_*.json",
        "Scale",
        "`benchmarks/bench_scale.py`: synthetic Gaussians, SH degree 3, the whole deformation in float64, chunked.",
        _scale,
    ),
    (
        "slider_*.json",
        "Viewer slider update",
        "`benchmarks/bench_slider.py`: one λ-slider update (means, covariance, SH) of N Gaussians.",
        _slider,
    ),
    (
        "scene_example_*.json",
        "An object in a scene",
        "`benchmarks/scene_example.py`: the built-in scene (chair, floor, wall, crate) with the chair selected "
        "by the example's oriented box, deformed onto the example's target (the example's settings).",
        _scene_example,
    ),
    (
        "scene_capture_*.json",
        "An object in a real capture",
        "`benchmarks/gpu/scene_capture.sh`: splatfacto trained on a phone capture, one fruit's box found from "
        "the cameras and the support, then deformed twice with that box: onto a mesh by a learned cage and by "
        "a hand-squashed cage. The checks: every Gaussian outside the box bitwise unchanged, how far the "
        "support's Gaussians in the box and the object's lowest point moved.",
        _scene_capture,
    ),
    (
        "real_captures*.json",
        "Real captures with default flags",
        "`benchmarks/gpu/real_captures.sh`: splatfacto trained on the Blender lego and on a phone capture "
        "(fruit on a mattress), floaters and all, then `ns-cage-deform` with default flags onto three meshes and "
        "a chair's silhouette from a training camera. The object is found from the training cameras; every "
        "Gaussian outside its box is compared bitwise with the source, and the pixels of the training views "
        "whose rays miss the box are compared with the source's render (`ns-render dataset`).",
        _real_captures,
    ),
    (
        "cli_*.json",
        "The command's own wall clock",
        "`benchmarks/bench_cli.py`: the real `ns-cage-deform` in a fresh process, from launch to exit, "
        "split into interpreter and imports, each stage of the job (its report's timings) and the rest "
        "(argument parsing, exit).",
        _cli,
    ),
    (
        "batch_*.json",
        "Many jobs: a warm worker against fresh processes",
        "`benchmarks/bench_batch.py`: the same jobs (the procedural splat as a splatfacto run onto the "
        "procedural target, one seed each) as fresh `ns-cage-deform` processes one after another, and as one "
        "`ns-cage-batch` command (its start, the rows' checks, one worker's start included); the Ray side runs "
        "them on a local Ray instance, one actor per GPU (without GPUs, one per CPU, so several jobs share the "
        "cores). Per job: seconds inside the command (fresh: the whole process; warm: the job in its worker).",
        _batch,
    ),
    (
        "paper_*.json",
        "The paper's settings against ours",
        "`benchmarks/bench_paper.py`: the same job (the procedural splat as a .ply, the procedural target), "
        "the real command, with the paper's settings and with ours.",
        _paper,
    ),
    (
        "cold_start_*.json",
        "A fresh process, phase by phase",
        "`benchmarks/bench_cold_start.py`: what a first run in a new process pays before and during cage "
        "learning (CUDA context, kernel load, template fit, network, optimiser, first steps, graph capture).",
        _cold_start,
    ),
    (
        "edit_*.json",
        "Live cage editing",
        "`benchmarks/bench_edit.py`: one update of the viewer's live cage edit (a new cage in; μ', J, the "
        "fold count, covariance and SH out), after the cage field (φ and ∇φ of every centre) is built once; "
        "`graphed` replays the update as a CUDA graph.",
        _edit,
    ),
    (
        "fidelity_*.json",
        "Texture fidelity against exact ground truth",
        "`benchmarks/gpu/fidelity.sh` (see `docs/evaluation.md`).",
        _fidelity,
    ),
    (
        "sampled_jacobian_*.json",
        "Sampled Jacobian against the exact one",
        "`benchmarks/sampled_jacobian_map.py`: the paper's nearest-sample Jacobian compared with the exact "
        "one over a mesh's surface, under one of the fidelity benchmark's cage maps.",
        _sampled_jacobian,
    ),
    (
        "proxy_*.json",
        "Text targets: Shap-E proxy, cage, run",
        "`benchmarks/bench_proxy.py`: `--target-text` with the shap-e generator, first the generator alone "
        "(the pipeline's load; load + generation + the mesh written), then the whole job (text → proxy → "
        "cage → deform → write). Tiny: the tests' randomly initialised pipeline. Random weights: the "
        "published model's size with random weights, where the real ones were not on the machine (a random "
        "proxy: the job runs with `--force`, so that the result guard does not stop it before it is timed).",
        _proxy,
    ),
    (
        "silhouette_*.json",
        "Silhouette fit",
        "`benchmarks/gpu/silhouette.py`: three target silhouettes rendered under a known cage map, fitted by "
        "gsplat alpha.",
        _silhouette,
    ),
]

IMAGES = [
    (
        "grid_known_cage.png",
        "A known cage deformation of a trained splatfacto scene, rendered by each run's model.",
    ),
    ("grid_learned.png", "Learned cages on the same scene (`--source-filter density --outside keep`)."),
    (
        "scene_example.png",
        "The built-in scene: only the selected chair changes (Gaussian centres, drawn on the CPU).",
    ),
    (
        "scene_capture_renders.jpg",
        "The real capture: the apple (box drawn in yellow) deformed by a learned cage onto a mug and by a "
        "hand-squashed cage, each run rendered by its own model from training cameras.",
    ),
    (
        "scene_capture_zoom.jpg",
        "The same renders, zoomed onto the apple and where it meets the banana and the mattress.",
    ),
    (
        "scene_capture_box.png",
        "The box find-box chose: top and side views of the opaque Gaussians, those inside in red.",
    ),
    (
        "real_captures_lego.jpg",
        "The lego (splatfacto, 3000 steps) with default flags: source, then each target; 8 training views.",
    ),
    (
        "real_captures_fruit.jpg",
        "The phone capture (splatfacto, 3000 steps) with default flags: source, then each target.",
    ),
    ("lambda_strip.png", "The viewer's λ slider, driven as the viewer does (−0.25 … 1.25)."),
    *[
        (f"fidelity_{obj}_{size}px.png", f"Texture fidelity at {size}², {what}: where the pixels differ.")
        for size in (512, 384)
        for obj, what in (("truck", "the milk truck"), ("box", "the textured box"))
    ],
    (
        "fidelity_truck_sharp.png",
        "Texture fidelity: the milk truck bent sharply, each method against the mesh.",
    ),
    ("fidelity_box_strong.png", "Texture fidelity: the textured box stretched 2× and twisted."),
    (
        "sampled_jacobian_truck_sharp.png",
        "Where the sampled Jacobian departs from the exact one (sharp bend).",
    ),
    ("silhouette_cuda.png", "The silhouette fit."),
]


# --------------------------------------------------------------------------------------------------
# the README
# --------------------------------------------------------------------------------------------------


def render(results: Path = RESULTS) -> str:
    """The README text for the result files in ``results``."""
    lines = [
        "# Benchmarks",
        "",
        "<!-- Generated by benchmarks/make_readme.py from benchmarks/results/*.json: do not edit by hand. -->",
        "",
        "Each `bench_*.py` prints its numbers and writes a JSON file to `benchmarks/results/` with the "
        "machine, its load average and the settings; `python benchmarks/make_readme.py` turns those "
        "files into the tables below. Timings taken on a shared or loaded machine are upper bounds. "
        "The GPU scripts are in `benchmarks/gpu/`.",
    ]
    files = sorted(p for p in results.glob("*.json"))
    used: set[Path] = set()
    for pattern, title, what, renderer in SECTIONS:
        matched = [p for p in files if p.match(pattern) and p not in used]
        if pattern == "pairs_*.json":
            matched = [p for p in matched if not p.name.startswith("unseen_")]
        if not matched:
            continue
        lines += ["", f"## {title}", "", what]
        for path in matched:
            used.add(path)
            d = json.loads(path.read_text())
            lines += ["", f"`results/{path.name}` — {_machine(d)}", "", *renderer(d)]
    rest = [p for p in files if p not in used]
    if rest:
        lines += ["", "## Other results"]
        for path in rest:
            d = json.loads(path.read_text())
            lines += [
                "",
                f"### `results/{path.name}`",
                "",
                _machine(d) if isinstance(d, dict) else "",
                "",
                *_generic(d),
            ]
    pictures = [(name, caption) for name, caption in IMAGES if (results / name).is_file()]
    if pictures:
        lines += ["", "## Renders"]
        for name, caption in pictures:
            lines += ["", caption, "", f"![{name}](results/{name})"]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if benchmarks/README.md is not up to date"
    )
    args = parser.parse_args()
    text = render()
    if args.check:
        sys.exit(0 if README.is_file() and README.read_text() == text else 1)
    README.write_text(text)
    print(f"wrote {README} ({len(text)} characters)")


if __name__ == "__main__":
    main()
