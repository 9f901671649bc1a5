"""BENCHMARKS.md from a minimal results file: the per-update table of the filter benchmark.

The full report is rendered from real (tiny) benchmark runs in test_bench; this one needs no
benchmark run, only the shape of `bench_filter.run`'s `updates` entry.
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # bench/ is a folder of scripts next to the package
    sys.path.insert(0, str(ROOT))

from bench import report  # noqa: E402


def _timing(median_s):
    return {"median_s": median_s, "iqr_s": 0.0, "min_s": median_s, "max_s": median_s, "repeats": 3}


def _update(steps_per_s, over_ekf, grad_over_forward):
    return {
        "options": {},
        "run_filter": _timing(0.01),
        "imu_steps_per_s": steps_per_s,
        "imu_steps_per_s_over_ekf": over_ekf,
        "forward": _timing(0.01),
        "gradient": _timing(0.01 * grad_over_forward),
        "gradient_over_forward": grad_over_forward,
        "max_abs_velocity_diff_vs_reference": 2e-5,
    }


def _results(updates=None):
    workload = {
        "duration_s": 60.0,
        "imu_rate_hz": 200.0,
        "radar_rate_hz": 5.0,
        "imu_steps": 12000,
        "radar_frames": 300,
        "steps_per_interval": 41,
    }
    filt = {"workload": workload}
    if updates is not None:
        filt["updates"] = updates
    return {"benchmarks": {"filter": filt}}


def test_report_prints_the_per_update_table(tmp_path):
    updates = {
        "what": "run_filter, the loss forward and the gradient with each radar update",
        "timed": "interleaved",
        "ekf": _update(1.5e6, 1.0, 3.2),
        "iekf": _update(6.0e5, 0.4, 4.1),
        "ukf": _update(2.5e5, 0.17, 6.0),
    }
    text = report.write_report(_results(updates), tmp_path / "BENCHMARKS.md")
    assert "### Radar updates" in text
    lines = text.splitlines()
    header = next(i for i, x in enumerate(lines) if x.startswith("| update | IMU steps/s"))
    assert "gradient x forward" in lines[header]
    rows = lines[header + 2 : header + 5]
    assert [r.split(" | ")[0] for r in rows] == ["| ekf", "| iekf", "| ukf"]
    assert rows[0] == "| ekf | 1.50 M | x1.00 | x3.20 | 2.0e-05 m/s |"
    assert rows[1].startswith("| iekf | 600.0 k | x0.40 | x4.10 |")
    assert rows[2].startswith("| ukf | 250.0 k | x0.17 | x6.00 |")


def test_report_without_updates_has_no_update_table(tmp_path):
    text = report.write_report(_results(), tmp_path / "BENCHMARKS.md")
    assert "## Filter" in text and "### Radar updates" not in text


def test_report_keeps_the_training_memory_section(tmp_path):
    """`make bench` regenerates the page but keeps what `bench.bench_train_memory` wrote."""
    page = tmp_path / "BENCHMARKS.md"
    section = ["## Training memory", "", "| config | step |", "|---|---|", "| `cpu` | 2.09 s |"]
    page.write_text("\n".join(["# old page", "", *section, "", "## Notes", "", "old"]) + "\n")
    text = report.write_report(_results(), page)
    lines = text.splitlines()
    start = lines.index("## Training memory")
    assert lines[start : start + len(section)] == section
    assert lines.index("## Notes") > start and "old" not in lines and "# old page" not in lines
