"""Smoke tests of the benchmark suite (bench/): every script runs at tiny sizes, its figures are
finite and positive, the baselines compute the same thing as the filter, the results serialise to
well-formed JSON and the report renders them (issue 7).

These check the machinery, not the speeds: the sizes are far too small for the figures to mean
anything.
"""

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # bench/ is a folder of scripts next to the package
    sys.path.insert(0, str(ROOT))

from bench import (  # noqa: E402
    _timing,
    bench_cube,
    bench_demo,
    bench_filter,
    bench_network,
    bench_sim,
    report,
    run_all,
)


def _timings(tree):
    """Every Timing-like dict in a nested result."""
    if isinstance(tree, dict):
        if "median_s" in tree:
            yield tree
        for v in tree.values():
            yield from _timings(v)
    elif isinstance(tree, list):
        for v in tree:
            yield from _timings(v)


def _check_json(tmp_path, name, res):
    path = tmp_path / f"{name}.json"
    _timing.write_json(path, res)
    back = json.loads(path.read_text())
    assert back == json.loads(json.dumps(res))
    timings = list(_timings(back))
    assert timings, f"{name}: no timings in the result"
    for t in timings:
        assert 0 < t["min_s"] <= t["median_s"] <= t["max_s"] and t["iqr_s"] >= 0, t
        assert t["repeats"] >= 1
    return back


def test_timing_helpers(tmp_path):
    calls = []
    t = _timing.time_call(lambda: calls.append(1), repeats=4, warmup=2)
    assert len(calls) == 6 and t["repeats"] == 4 and t["first_call_s"] is not None
    assert t["min_s"] <= t["q1_s"] <= t["median_s"] <= t["q3_s"] <= t["max_s"]
    order = []
    ti = _timing.time_interleaved(
        {"a": lambda: order.append("a"), "b": lambda: order.append("b")}, repeats=3, warmup=1
    )
    assert order == ["a", "b"] * 4 and set(ti) == {"a", "b"} and ti["a"]["repeats"] == 3
    with pytest.raises(ValueError, match="repeats"):
        _timing.time_call(lambda: None, repeats=0)
    with pytest.raises(ValueError):  # every figure must be a number
        _timing.write_json(tmp_path / "x.json", {"x": math.nan})
    info = _timing.machine_info()
    assert info["logical_cores"] >= 1 and len(_timing.load_average()) == 3


@pytest.fixture(scope="module")
def results():
    """One tiny run of every benchmark, shared by the tests below."""
    rc = bench_network.inference.get_config("cpu")
    tiny_model = dataclasses.replace(
        bench_network.model_config(rc),
        range_bins=8,
        angle_bins=8,
        num_blocks=1,
        block_channels=2,
        extractor_channels=4,
        head_channels=2,
    )
    tiny = dataclasses.replace(
        rc, model=tiny_model, train=dataclasses.replace(rc.train, batch_size=2)
    )
    return {
        "filter": _timing.wrap(
            "filter",
            lambda: bench_filter.run(
                duration=1.0, batches=(2,), repeats=1, baseline_repeats=1, gradient=False
            ),
        ),
        "cube": _timing.wrap(
            "cube", lambda: bench_cube.run(batches=(1,), repeats=1, sizes=("cpu",))
        ),
        "network": _timing.wrap(
            "network",
            lambda: bench_network.run(
                configs=("cpu",),
                overrides={"cpu": tiny},
                train_repeats=1,
                inference_batches=(1,),
                peak_batch=1,
            ),
        ),
        "sim": _timing.wrap(
            "sim", lambda: bench_sim.run(frames=1, duration=0.4, places=("outdoors0",))
        ),
    }


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_filter_bench_compares_the_same_filter(results, tmp_path):
    r = _check_json(tmp_path, "filter", results["filter"])
    assert r["workload"]["imu_steps"] == 200 and r["workload"]["radar_frames"] == 5
    # filterpy driven with the same model reproduces the float64 reference exactly; JAX in
    # float32 to float32 accuracy; all three apply the same frames.
    assert r["filterpy"]["max_abs_velocity_diff_vs_reference"] < 1e-9
    assert r["jax"]["max_abs_velocity_diff_vs_reference"] < 1e-3
    assert r["jax"]["applied_frames"] == r["numpy_reference"]["applied_frames"] >= 4
    for key in ("speedup_vs_numpy_reference", "speedup_vs_filterpy"):
        assert r["jax"][key] > 0
    # The realistic schedule: chunked (near 1 slot per step), the same filter as unchunked.
    real = r["realistic"]
    rw, ru = real["workload"], real["unchunked"]
    assert rw["imu_steps"] == 200 and rw["intervals"] >= rw["radar_frames"] + 1
    assert rw["slots"] == rw["intervals"] * rw["steps_per_interval"]
    assert rw["padding_ratio"] < ru["padding_ratio"] and ru["intervals"] == rw["radar_frames"] + 1
    assert real["max_abs_velocity_diff_vs_unchunked"] < 1e-3 and real["applied_frames"] >= 2
    assert real["imu_steps_per_s"] > 0 and ru["imu_steps_per_s"] > 0
    (v,) = r["jax"]["vmap"]
    assert v["batch"] == 2 and v["imu_steps_per_s"] > 0
    # (the gradient's numerics are tested in test_ekf_optimized; its compilation is too slow here)
    assert "gradient" not in r
    assert r["versions"]["jax"] and r["load_average_start"] and r["machine"]["cpu_model"]


@pytest.mark.slow  # its fixture runs every benchmark, 40-60 s on 2 cores: `make test-slow`
def test_cube_bench_matches_numpy(results, tmp_path):
    r = _check_json(tmp_path, "cube", results["cube"])
    (row,) = r["results"]
    assert row["cube_shape"] == [128, 16, 64] and row["batch"] == 1
    assert row["max_abs_diff_over_max"] < 1e-5 and row["speedup"] > 0
    with pytest.raises(ValueError, match="sizes"):
        bench_cube.run(sizes=("huge",))


@pytest.mark.slow  # its fixture runs every benchmark, 40-60 s on 2 cores: `make test-slow`
def test_network_bench_counts_flops(results, tmp_path):
    r = _check_json(tmp_path, "network", results["network"])
    c = r["configs"]["cpu"]
    assert c["input_shape"] == [8, 16, 8] and c["parameters"] > 0
    inf = c["inference"]
    # XLA's count and the layer-by-layer count agree (convolutions dominate both).
    ratio = inf["xla_flops_per_frame"] / inf["analytic_flops_per_frame"]["total"]
    assert 0.7 < ratio < 1.3, ratio
    t = c["train"]
    assert t["loss_finite"] and t["samples_per_s"] > 0
    # A train step (forward, backward, Adam) costs a few forwards.
    assert 2.0 < t["xla_flops_per_step"] / (2 * inf["xla_flops_per_frame"]) < 5.0
    assert 0 < t["fraction_of_conv_peak"] and r["conv_peak"]["flops_per_s"] > 0


@pytest.mark.slow  # its fixture runs every benchmark, 40-60 s on 2 cores: `make test-slow`
def test_sim_bench(results, tmp_path):
    r = _check_json(tmp_path, "sim", results["sim"])
    (s,) = r["synthesis"]
    assert s["sequence"] == "outdoors_run0" and s["frames_per_s"] > 0
    assert r["write"]["frames"] == 2 and r["write"]["bytes"] > 2 * 3_145_728
    with pytest.raises(ValueError, match="frames"):
        bench_sim.run(frames=0)


@pytest.mark.slow  # its fixture runs every benchmark, 40-60 s on 2 cores: `make test-slow`
def test_report_renders_every_section(results, tmp_path):
    suite = {
        "generated": "2026-01-01T00:00:00Z",
        "machine": _timing.machine_info(),
        "load_average_start": [1.0, 1.0, 1.0],
        "load_average_end": [9.0, 1.0, 1.0],
        "benchmarks": {
            **results,
            "filter_small_loops": results["filter"],
            "broken": {"benchmark": "broken", "error": "exit status 1"},
        },
    }
    text = report.write_report(suite, tmp_path / "BENCHMARKS.md")
    assert (tmp_path / "BENCHMARKS.md").read_text() == text
    for heading in ("Targets (docs/design.md §10)", "Before / after", "Filter", "Radar cube",
                    "Network", "Simulator", "`make demo`", "Failed benchmarks"):  # fmt: skip
        assert f"## {heading}" in text, heading
    assert "shared with other jobs" in text  # the load went above the core count
    assert "Not measured yet" in text  # no demo figure is made up
    rate = results["filter"]["jax"]["single"]["imu_steps_per_s"]
    assert report._m(rate) in text
    suite["demo"] = {
        "date": "2026-01-01T00:00:00Z",
        "total_s": 600.0,
        "load_average_start": [1.0] * 3,
        "load_average_end": [2.0] * 3,
        "stages": [{"stage": "data", "command": "make data", "wall_s": 600.0}],
    }
    assert "10.0 min" in report.write_report(suite, tmp_path / "B2.md")


def test_run_all_records_a_failing_benchmark_and_keeps_the_demo(monkeypatch, tmp_path):
    # A benchmark runs as `python -m <module> ... --json PATH` in its own process; a failure is
    # recorded with its error, never as a figure.
    monkeypatch.setitem(run_all.BENCHMARKS, "missing", ("bench.no_such_module", [], [], {}))
    bad = run_all.run_one("missing", quick=True, log=lambda *a: None)
    assert bad["error"].startswith("exit status") and "No module named" in bad["stderr_tail"]
    # The suite keeps the separately measured demo figure from the previous results.
    monkeypatch.setattr(run_all, "run_one", lambda name, quick, log: {"benchmark": name})
    out = run_all.run_suite(["cube"], quick=True, previous={"demo": {"total_s": 1.0}}, log=print)
    assert out["demo"] == {"total_s": 1.0} and out["benchmarks"] == {"cube": {"benchmark": "cube"}}
    assert out["load_average_end"] and out["machine"]["logical_cores"] >= 1
    # `--only sim` keeps the other benchmarks' previous figures, and the report says so; a
    # quick (smoke) run never mixes with them.
    previous = {"benchmarks": {"cube": {"benchmark": "cube", "date": "D0"},
                               "sim": {"benchmark": "sim", "date": "D0"}}}  # fmt: skip
    out = run_all.run_suite(["sim"], quick=False, previous=previous, log=print)
    assert out["benchmarks"] == {"cube": {"benchmark": "cube", "date": "D0"},
                                 "sim": {"benchmark": "sim"}}  # fmt: skip
    assert out["kept_from_previous"] == ["cube"]
    kept_line = "- Kept from an earlier run (`--only` did not re-run them): `cube` D0."
    assert kept_line in report._header(out)
    quick = run_all.run_suite(["sim"], quick=True, previous=previous, log=print)
    assert (
        quick["benchmarks"] == {"sim": {"benchmark": "sim"}} and "kept_from_previous" not in quick
    )


def test_demo_timer_reports_no_total_when_a_stage_fails(monkeypatch, tmp_path):
    real = bench_demo.stages(tmp_path)
    assert [name for name, _ in real] == ["setup", "data", "train", "fuse"]
    for _, cmd in real[1:]:  # fresh folders, never the project's data/, runs/, results/
        assert cmd[1].startswith("demo-")
        assert f"DEMO_DIR={tmp_path / 'sim'}" in cmd and f"DEMO_RUN={tmp_path / 'run'}" in cmd
    monkeypatch.setattr(
        bench_demo, "stages", lambda w: [("a", ["true"]), ("b", ["false"]), ("c", ["true"])]
    )
    res = bench_demo.run_demo(tmp_path / "w", log=lambda *a: None)
    assert res["total_s"] is None and "'b'" in res["error"]
    assert [s["stage"] for s in res["stages"]] == ["a", "b"]
    monkeypatch.setattr(bench_demo, "stages", lambda w: [("a", ["true"]), ("b", ["true"])])
    res = bench_demo.run_demo(tmp_path / "w2", log=lambda *a: None)
    assert "error" not in res
    np.testing.assert_allclose(res["total_s"], sum(s["wall_s"] for s in res["stages"]))


def test_make_demo_stays_in_its_own_folders(tmp_path):
    """`make demo`'s commands (make -n: printed, not run) read and write only the demo's data,
    run and output folders, at the demo's size."""
    import shutil
    import subprocess

    if shutil.which("make") is None:
        pytest.skip("no make on this machine")
    root = Path(__file__).resolve().parents[1]
    dirs = [f"DEMO_DIR={tmp_path}/sim", f"DEMO_RUN={tmp_path}/run", f"DEMO_OUT={tmp_path}/out"]
    printed = subprocess.run(["make", "-n", "-s", "demo", *dirs], cwd=root, check=True,
                             capture_output=True, text=True).stdout  # fmt: skip
    commands = [c for c in printed.replace("\\\n", " ").splitlines() if "experiments." in c]
    assert [c.split("-m ")[1].split()[0] for c in commands] == [
        "experiments.simulate", "experiments.build_dataset", "experiments.simulate_cubes",
        "experiments.train", "experiments.fuse",
    ]  # fmt: skip
    for c in commands:
        assert "data/sim" not in c and "runs/" not in c and "results/" not in c, c
    assert "--train-frames 1600" in commands[2] and "--epochs 5" in commands[3]
    assert f"EGOVEL_SIM_DATA={tmp_path}/sim" in commands[4]
