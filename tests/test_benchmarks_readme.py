"""benchmarks/make_readme.py renders every result file into benchmarks/README.md."""

from __future__ import annotations

import importlib.util
import json

from conftest import REPO


def _make_readme():
    spec = importlib.util.spec_from_file_location("make_readme", REPO / "benchmarks" / "make_readme.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_result_file_gets_a_section():
    text = _make_readme().render()
    for path in (REPO / "benchmarks" / "results").glob("*.json"):
        assert f"`results/{path.name}`" in text, path.name
    assert "/work/" not in text and "/tmp/" not in text  # no paths of the machines that ran them


def test_unknown_results_get_a_generic_table(tmp_path):
    (tmp_path / "contention_x.json").write_text(
        json.dumps(
            {"machine": {"cpu_model": "CPU", "cpu_cores": 4}, "rows": [{"case": "quiet", "seconds": 1.5}]}
        )
    )
    (tmp_path / "slider_y.json").write_text(
        json.dumps({"cases": [{"N": 1000, "sh_degree": 3, "precision": "float32", "median_s": 0.002}]})
    )
    text = _make_readme().render(tmp_path)
    assert "## Other results" in text and "| quiet | 1.5 |" in text and "CPU, 4 cores" in text
    assert "## Viewer slider update" in text and "| 1k | 3 | float32 | — | 2 |" in text


def test_paper_comparison_shows_both_wall_clocks(tmp_path):
    row = {"wall_s": 31.7, "stages_s": {"cage": 23.7, "deform": 5.03}}
    (tmp_path / "paper_x.json").write_text(
        json.dumps(
            {
                "machine": {"cpu_model": "CPU", "cpu_cores": 2},
                "num_gaussians": 200_000,
                "paper_flags": ["--preset", "paper"],
                "paper_reported_s": 480.0,
                "paper_reported_hardware": "RTX 3090",
                "paper_over_ours_wall": 0.946,
                "rows": {"ours": row, "paper": {"wall_s": 30.0, "stages_s": {"cage": 21.8}}},
            }
        )
    )
    text = _make_readme().render(tmp_path)
    assert "## The paper's settings against ours" in text
    assert "| ours (defaults) | 31.7 | 23.7 | 5.03 |" in text
    assert "| paper (`--preset paper`) | 30 | 21.8 |  |" in text
    assert "0.946× our wall clock" in text and "8 min on an RTX 3090" in text


def test_batch_section_shows_jobs_per_minute_of_both_sides(tmp_path):
    (tmp_path / "batch_x.json").write_text(
        json.dumps(
            {
                "machine": {"cpu_model": "CPU", "cpu_cores": 2},
                "gaussians": 20_000,
                "jobs": 4,
                "preset": "preview",
                "device": "cpu",
                "order": ["fresh", "warm"],
                "sides": {
                    "fresh": {"jobs": 4, "wall_s": 80.0, "jobs_per_minute": 3.0, "per_job_s": [20.0] * 4},
                    "warm": {
                        "jobs": 4,
                        "wall_s": 40.0,
                        "jobs_per_minute": 6.0,
                        "per_job_s": [12.0, 6.0, 6.0, 6.0],
                        "first_job_s": 12.0,
                        "later_jobs_mean_s": 6.0,
                    },
                },
                "speedup_warm_over_fresh": 2.0,
            }
        )
    )
    text = _make_readme().render(tmp_path)
    assert "## Many jobs: a warm worker against fresh processes" in text
    assert "| fresh `ns-cage-deform` processes | 4 | 80 | 3 | 20 | — | — |" in text
    assert "| `ns-cage-batch`, one warm worker | 4 | 40 | 6 | 7.5 | 12 | 6 |" in text
    assert "warm / fresh: **2×**" in text
