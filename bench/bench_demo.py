"""Wall time of `make demo` from scratch; merged into bench/results.json and BENCHMARKS.md.

    python -m bench.bench_demo [--workdir DIR] [--keep] [--results bench/results.json]
                               [--report BENCHMARKS.md]

`make demo` is `make demo-data`, `make demo-train` and `make demo-fuse` (after `make setup`):
`data`, `train` and `fuse` at the demo's size. This runs those targets back to back, exactly
as `make demo` does, but with the simulated data, the run and the outputs in a fresh folder
(`DEMO_DIR`, `DEMO_RUN`, `DEMO_OUT` on the make command line), so nothing already on disk is
reused and the project's own `data/`, `runs/` and `results/` are untouched. Each stage is
timed on its own; the total is their sum. A stage that fails stops the run and is recorded as
such (no time is reported for an unfinished demo). The folder (about 5 GB) is deleted
afterwards unless `--keep`.

It takes about as long as `make demo` (minutes), so `make bench` does not run it; the date of
the measurement is stored with it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import _timing


def stages(workdir: Path) -> list[tuple[str, list[str]]]:
    """`make demo`'s own stages (demo-data, demo-train, demo-fuse), in `workdir`'s folders."""
    sim, run, out = workdir / "sim", workdir / "run", workdir / "out"
    common = [f"DEMO_DIR={sim}", f"DEMO_RUN={run}", f"DEMO_OUT={out}"]
    return [
        ("setup", ["make", "setup"]),
        ("data", ["make", "demo-data", *common]),
        ("train", ["make", "demo-train", *common]),
        ("fuse", ["make", "demo-fuse", *common]),
    ]


def run_demo(workdir: Path, log=print) -> dict:
    """Run the stages in `workdir`; a JSON-ready dict (with `error` if a stage failed)."""
    workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, EGOVEL_SIM_DATA=str(workdir / "sim"))
    result = {
        "date": _timing.now_utc(),
        "machine": _timing.machine_info(),
        "load_average_start": _timing.load_average(),
        "workdir": str(workdir),
        "stages": [],
        "total_s": None,
    }
    for name, cmd in stages(workdir):
        log(f"[demo] {name}: {' '.join(cmd)}")
        logfile = workdir / f"{name}.log"
        t0 = time.perf_counter()
        with logfile.open("w") as f:
            r = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, check=False)
        wall = time.perf_counter() - t0
        result["stages"].append(
            {
                "stage": name,
                "command": " ".join(cmd[:2]),
                "wall_s": wall,
                "exit_status": r.returncode,
            }
        )
        log(f"[demo] {name}: {wall:.0f} s (exit {r.returncode})")
        if r.returncode != 0:
            tail = logfile.read_text()[-2000:]
            result["error"] = f"stage {name!r} failed with exit status {r.returncode}"
            result["log_tail"] = tail
            break
    else:
        result["total_s"] = sum(s["wall_s"] for s in result["stages"])
    result["load_average_end"] = _timing.load_average()
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=None, help="default: a new temporary folder")
    ap.add_argument("--keep", action="store_true", help="keep the folder afterwards")
    ap.add_argument("--results", type=Path, default=Path("bench/results.json"))
    ap.add_argument("--report", type=Path, default=Path("BENCHMARKS.md"))
    a = ap.parse_args(argv)
    workdir = a.workdir or Path(tempfile.mkdtemp(prefix="egovel_demo_"))
    try:
        demo = run_demo(workdir)
    finally:
        if not a.keep:
            shutil.rmtree(workdir, ignore_errors=True)
    results = json.loads(a.results.read_text()) if a.results.is_file() else {}
    results["demo"] = demo
    _timing.write_json(a.results, results)
    from bench.report import write_report

    write_report(results, a.report)
    if demo["total_s"] is None:
        print(f"[demo] {demo.get('error')}", file=sys.stderr)
        return 1
    print(f"[demo] total {demo['total_s']:.0f} s; wrote {a.results} and {a.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
