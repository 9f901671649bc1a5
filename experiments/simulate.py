"""Write simulated Coloradar sequences (the embedded default data, docs/design.md §9).

    python -m experiments.simulate --seq longboard2 [--duration S] [--seed N] [--out DIR] [--force]
    python -m experiments.simulate --default-set [--duration-scale X] [--workers N] [--out DIR]

`--default-set` writes the paper's training, validation and test sequences to `data/sim/`
(`make data`); existing sequences made with the same parameters are reused unless `--force`.
The test sequences have the paper's lengths (100-170 s): the set is 12.1 GB of ADC frames, and
it is refused up front where the disk cannot hold it (docs/simulator.md, the disk plan).
Each sequence folder has the real Coloradar layout plus `sim_truth.npz` (the simulator's exact
truth, not part of Coloradar); `calib/` beside them is shared by the whole set.
"""

from __future__ import annotations

import os

# One BLAS thread per process: the simulator parallelises itself (threads over the frame
# synthesis, processes over sequences) and a multi-threaded BLAS on top oversubscribes the
# cores. Set before NumPy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from egovel_jax.coloradar import sim_data_root  # noqa: E402
from egovel_jax.sim import (  # noqa: E402
    DEFAULT_TRAIN_DURATION,
    SimConfig,
    default_set,
    parse_sequence,
    simulate_default_set,
    simulate_sequence,
)

from .common import run_reporting_errors, setup_logging  # noqa: E402


def _summary(results, seconds: float) -> str:
    made = [r for r in results if not r.reused]
    frames = sum(r.frames for r in made)
    size = sum(r.bytes for r in results)
    lines = [
        f"{r.path}: {r.frames} frames, {r.bytes / 1e6:.0f} MB"
        + (" (reused)" if r.reused else f", {r.seconds:.1f} s")
        for r in results
    ]
    rate = f", {frames / seconds:.1f} frames/s" if made and seconds > 0 else ""
    lines.append(
        f"{len(results)} sequences ({len(made)} generated, {frames} frames) "
        f"{size / 1e9:.2f} GB in {seconds:.1f} s{rate}"
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--seq", nargs="+", help="sequence name(s): outdoor0, longboard2, ...")
    what.add_argument(
        "--default-set",
        action="store_true",
        help="the paper's train/val/test sequences (what `make data` writes)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="seconds of radar data per --seq sequence (default: its duration in the default "
        f"set, so that `make data` reuses it; {DEFAULT_TRAIN_DURATION} for other sequences)",
    )
    p.add_argument(
        "--duration-scale", type=float, default=1.0, help="scale of the default set's durations"
    )
    p.add_argument("--seed", type=int, default=0, help="world and run seed")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"output root (default {sim_data_root()}, $EGOVEL_SIM_DATA)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes for --default-set (default: 2, the target machine's cores)",
    )
    p.add_argument("--force", action="store_true", help="regenerate existing sequences")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    setup_logging()
    out = args.out if args.out is not None else sim_data_root()
    start = time.perf_counter()

    def simulate():
        results = _run(args, out)
        print(_summary(results, time.perf_counter() - start))
        print(f"source: sim (simulated Coloradar layout under {out})")

    # Bad names, parameters, existing or unwritable folders: one line and exit code 2.
    return run_reporting_errors(simulate)


def _run(args, out: Path):
    if args.default_set:
        results = simulate_default_set(
            out,
            seed=args.seed,
            duration_scale=args.duration_scale,
            workers=args.workers,
            force=args.force,
            progress=not args.no_progress,
        )
    else:
        durations = dict(default_set())
        results = []
        for name in args.seq:
            full, _, _ = parse_sequence(name)
            duration = args.duration or durations.get(full, DEFAULT_TRAIN_DURATION)
            config = SimConfig(duration=duration, seed=args.seed)
            results.append(
                simulate_sequence(
                    name, out, config, force=args.force, progress=not args.no_progress
                )
            )
    return results


if __name__ == "__main__":
    raise SystemExit(main())
