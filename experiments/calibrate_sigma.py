"""Calibrate the network's Sigma through the filter: `python -m experiments.calibrate_sigma`.

Thin CLI over `egovel_jax.sigma_calibration.calibrate_run`: learns the per-axis map from the
network's Sigma to the filter's measurement covariance (scale, floor and optionally a power) by
maximising the filter's log-likelihood over training and validation sequences, with the gradient
taken through `ekf.run_filter`, and stores it in the run directory (`sigma_map.json`).
`experiments.fuse` and `experiments.evaluate` then add the method `cvrdcnet_ekf_vm_sigma_cal`.
Prints the objective and the consistency (coverage, NEES, the filter's NIS) before and after.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from .common import run_reporting_errors, setup_logging


@dataclasses.dataclass(frozen=True)
class CalibrateSigmaArgs:
    checkpoint: Path = Path("runs/cpu")
    seqs: tuple[str, ...] = ()
    steps: int = 150
    learning_rate: float = 0.05
    fit_power: bool = True
    progress: bool = True


def parse_args(argv: list[str] | None = None) -> CalibrateSigmaArgs:
    from egovel_jax.sim.generate import TRAIN_SEQUENCES, VAL_SEQUENCES

    p = argparse.ArgumentParser(prog="python -m experiments.calibrate_sigma", description=__doc__)
    p.add_argument("--checkpoint", type=Path, default=CalibrateSigmaArgs.checkpoint)
    p.add_argument(
        "--seqs",
        nargs="+",
        default=list(TRAIN_SEQUENCES + VAL_SEQUENCES),
        help="sequences with ground truth to fit on (default: training + validation)",
    )
    p.add_argument("--steps", type=int, default=CalibrateSigmaArgs.steps, help="Adam steps")
    p.add_argument("--learning-rate", type=float, default=CalibrateSigmaArgs.learning_rate)
    p.add_argument(
        "--no-power",
        dest="fit_power",
        action="store_false",
        help="fit scale and floor only (the power stays 1)",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false")
    a = p.parse_args(argv)
    if a.steps < 1 or not a.learning_rate > 0:
        p.error(f"--steps >= 1 and --learning-rate > 0, got {a.steps}, {a.learning_rate}")
    return CalibrateSigmaArgs(a.checkpoint, tuple(a.seqs), a.steps, a.learning_rate, a.fit_power,
                              a.progress)  # fmt: skip


def run(args: CalibrateSigmaArgs) -> None:
    from egovel_jax.sigma_calibration import FitConfig, calibrate_run

    config = FitConfig(args.steps, args.learning_rate, args.fit_power)
    fitted, report = calibrate_run(args.checkpoint, args.seqs, config, progress=args.progress)
    print(json.dumps({"map": fitted.to_dict(), **report}))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(fmt="%(asctime)s %(name)s: %(message)s")
    return run_reporting_errors(lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
