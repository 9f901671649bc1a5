"""Fuse one sequence: network on every frame, the EKF variants, metrics, plots.

    python -m experiments.fuse --seq outdoor0 [--out results/fuse] [--checkpoint runs/cpu]
        [--classical]

`--seq` takes a short or full Coloradar name (`outdoor0`, `longboard_run2`) or a path to any
folder in the Coloradar layout. A known name found nowhere is simulated first (into data/sim).
Writes OUT/<sequence>/{fuse.json, estimates.csv, *.png, trajectories/*.tum} and prints the
MSE/MAE table. `--classical` adds Doppler LSQ alone and fused, and the same point clouds
unfolded by the network's velocity (`cvrdcnet_lsq`, `cvrdcnet_lsq_ekf`), as `experiments.evaluate`
runs them.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from egovel_jax.fusion import FuseConfig, fuse_sequence
from egovel_jax.fusion_outputs import format_table

from .common import (
    add_filter_arguments,
    ensure_sequence,
    filter_config,
    require_checkpoint,
    run_reporting_errors,
    setup_logging,
)


@dataclasses.dataclass(frozen=True)
class FuseArgs:
    seq: str
    out: Path = Path("results/fuse")
    checkpoint: Path = Path("runs/cpu")
    fuse: FuseConfig = FuseConfig()
    progress: bool = True
    classical: bool = False


def run(args: FuseArgs):
    require_checkpoint(args.checkpoint)
    ensure_sequence(args.seq)
    res = fuse_sequence(
        args.seq,
        args.checkpoint,
        args.out,
        args.fuse,
        classical=args.classical,
        progress=args.progress,
    )
    print(format_table(res.summary))
    print(f"wrote {args.out / res.sequence}")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.fuse",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seq", required=True)
    p.add_argument("--out", type=Path, default=FuseArgs.out)
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=FuseArgs.checkpoint,
        help="run directory written by experiments.train",
    )
    p.add_argument(
        "--fixed-sigma",
        type=float,
        default=None,
        help="m/s, the fixed R of cvrdcnet_ekf_vm (default: from the run's validation residuals)",
    )
    p.add_argument(
        "--classical",
        action="store_true",
        help="also run doppler_lsq, doppler_lsq_ekf, cvrdcnet_lsq and cvrdcnet_lsq_ekf",
    )
    add_filter_arguments(p)
    p.add_argument("--no-progress", dest="progress", action="store_false")
    a = p.parse_args(argv)
    setup_logging()
    return run_reporting_errors(
        lambda: run(
            FuseArgs(
                a.seq,
                a.out,
                a.checkpoint,
                filter_config(a, fixed_sigma=a.fixed_sigma),
                a.progress,
                a.classical,
            )
        )
    )


if __name__ == "__main__":
    raise SystemExit(main())
