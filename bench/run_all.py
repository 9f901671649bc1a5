"""Run the benchmark suite, write bench/results.json and regenerate BENCHMARKS.md (`make bench`).

    python -m bench.run_all [--out bench/results.json] [--report BENCHMARKS.md] [--quick]
                            [--only filter cube ...]

Each benchmark runs in its own Python process (a clean JIT cache and its own XLA flags), in
this order: `filter` (bench_filter), `filter_small_loops` (the same with XLA:CPU compiling each
while loop into one kernel, see below), `cube`, `network`, `sim`. A benchmark that fails is
recorded with its error and the others still run; the exit status is then 1. The `demo` entry
(`bench.bench_demo`, run separately: `make demo` takes longer than the suite) is kept from the
previous results file, and so are the benchmarks that `--only` leaves out (not after a
`--quick` run: smoke figures never mix with real ones).

`filter_small_loops` sets `XLA_FLAGS=--xla_backend_extra_options=
xla_cpu_small_while_loop_byte_threshold=1000000000` for its process. XLA:CPU runs every fused
kernel of a compiled program as a separate task ("thunk"); a `lax.scan` over 12,000 tiny steps
is then dominated by the per-kernel cost. Above this threshold (default 1 kB per iteration) the
compiler emits a whole while loop as one kernel instead. It is a process-wide flag (it cannot be
passed per function through `jax.jit(compiler_options=...)`), so it is measured here, not set by
the library.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import _timing

SMALL_LOOPS_FLAG = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"

#: name -> (module, full arguments, quick arguments, extra environment)
BENCHMARKS = {
    "filter": ("bench.bench_filter", [], ["--duration", "2", "--batches", "2", "--repeats", "1",
               "--baseline-repeats", "1"], {}),
    "filter_small_loops": ("bench.bench_filter", ["--batches", "8"], ["--duration", "2",
                           "--batches", "2", "--repeats", "1", "--baseline-repeats", "1"],
                           {"XLA_FLAGS": SMALL_LOOPS_FLAG}),
    "cube": ("bench.bench_cube", [], ["--batches", "1", "--repeats", "1", "--sizes", "cpu"], {}),
    "network": ("bench.bench_network", [], ["--configs", "cpu", "--train-repeats", "1",
                "--inference-batches", "1", "--peak-batch", "1"], {}),
    "sim": ("bench.bench_sim", [], ["--frames", "1", "--duration", "0.4", "--places",
            "outdoors0"], {}),
}  # fmt: skip


def _git_state() -> dict:
    def git(*args):
        r = subprocess.run(["git", *args], capture_output=True, text=True, check=False)
        return r.stdout.strip() if r.returncode == 0 else None

    status = git("status", "--porcelain")
    dirty = bool(status) if status is not None else None
    return {"commit": git("rev-parse", "HEAD"), "dirty": dirty}


def run_one(name: str, quick: bool, log=print) -> dict:
    """Run one benchmark in a subprocess; its JSON, or {"error": ...} if it failed."""
    module, full, quick_args, env_extra = BENCHMARKS[name]
    env = dict(os.environ)
    for k, v in env_extra.items():
        env[k] = (env.get(k, "") + " " + v).strip()
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / f"{name}.json"
        cmd = [sys.executable, "-m", module, *(quick_args if quick else full), "--json", str(out)]
        log(f"[bench] {name}: {' '.join(cmd[1:])}")
        t0 = time.perf_counter()
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - t0
        log(r.stdout.rstrip())
        if r.returncode != 0 or not out.is_file():
            log(r.stderr[-3000:])
            return {
                "benchmark": name,
                "error": f"exit status {r.returncode}",
                "stderr_tail": r.stderr[-3000:],
                "wall_s": wall,
            }
        res = json.loads(out.read_text())
    res["command"] = " ".join(cmd[1:-2])
    res["env"] = env_extra
    res["process_wall_s"] = wall
    return res


def run_suite(names, quick: bool, previous: dict | None = None, log=print) -> dict:
    results = {
        "generated": _timing.now_utc(),
        "quick": quick,
        "machine": _timing.machine_info(),
        "git": _git_state(),
        "load_average_start": _timing.load_average(),
        "benchmarks": {},
    }
    t0 = time.perf_counter()
    for name in names:
        results["benchmarks"][name] = run_one(name, quick, log)
    results["load_average_end"] = _timing.load_average()
    results["suite_wall_s"] = time.perf_counter() - t0
    if previous and "demo" in previous:
        results["demo"] = previous["demo"]
    # `--only` re-runs some benchmarks: the others keep their previous figures (each carries
    # its own date, and the report lists which were kept).
    kept = {k: v for k, v in ((previous or {}).get("benchmarks") or {}).items() if k not in names}
    if kept and not quick:
        results["benchmarks"] = {**kept, **results["benchmarks"]}
        results["kept_from_previous"] = sorted(kept)
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results.json"))
    ap.add_argument("--report", type=Path, default=Path("BENCHMARKS.md"))
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke run, not figures)")
    ap.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), default=list(BENCHMARKS))
    a = ap.parse_args(argv)
    previous = json.loads(a.out.read_text()) if a.out.is_file() else None
    results = run_suite(a.only, a.quick, previous)
    _timing.write_json(a.out, results)
    from bench.report import write_report

    write_report(results, a.report)
    print(f"[bench] wrote {a.out} and {a.report} in {results['suite_wall_s']:.0f} s")
    failed = [k for k, v in results["benchmarks"].items() if "error" in v]
    if failed:
        print(f"[bench] failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
