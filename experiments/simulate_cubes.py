"""Simulate a cube-only training set: `python -m experiments.simulate_cubes --out PATH.h5`.

Thin CLI over `egovel_jax.cube_dataset`: `--train-frames` (default 20,000, the paper's scale)
and `--val-frames` frames in sequences of `--duration` s, each with its own randomised simulator
(ADC level, noise floor, SNR, antenna pattern, scene density, multipath, calibration, IMU grade
and mounting). A killed run keeps its finished sequences; run it again to continue.
`--set cube.FIELD=VALUE ...` changes the stored input from `CubeConfig.cpu()` (e.g.
`--set cube.alias_hypotheses=-1,-2`); train on it with the same `--set`.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from .common import run_reporting_errors, setup_logging


@dataclasses.dataclass(frozen=True)
class SimulateCubesArgs:
    out: Path
    train_frames: int = 20_000
    val_frames: int = 2_000
    duration: float = 40.0
    seed: int = 0
    workers: int | None = None
    force: bool = False
    progress: bool = True
    assemble_finished: bool = False
    cube_overrides: tuple[tuple[str, object], ...] = ()

    def cube_config(self):
        """The `cpu` preset's input (`CubeConfig.cpu()`) with the `--set cube.*` fields
        replaced (`overrides.apply_overrides`)."""
        from egovel_jax.inference import get_config
        from egovel_jax.overrides import apply_overrides

        return apply_overrides(get_config("cpu"), dict(self.cube_overrides)).cube


def parse_args(argv: list[str] | None = None) -> SimulateCubesArgs:
    p = argparse.ArgumentParser(prog="python -m experiments.simulate_cubes", description=__doc__)
    p.add_argument("--out", type=Path, required=True, help="the .h5 file to write")
    p.add_argument("--train-frames", type=int, default=20_000, help="training frames (20000)")
    p.add_argument("--val-frames", type=int, default=2_000, help="validation frames (2000)")
    p.add_argument("--duration", type=float, default=40.0, help="seconds per sequence (40)")
    p.add_argument("--seed", type=int, default=0, help="seed of the plan (worlds, simulators)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: up to 2)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument(
        "--assemble-finished",
        action="store_true",
        help="write --out from the sequences finished so far (a stopped or running build's "
        "parts; they are kept, so the build can go on)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        nargs="+",
        default=[],
        metavar="cube.FIELD=VALUE",
        help="override fields of the stored input, CubeConfig.cpu() (e.g. --set "
        "cube.alias_hypotheses=-1,-2); only the cube section",
    )
    a = p.parse_args(argv)
    from egovel_jax.overrides import OverrideError, parse_overrides

    try:
        overrides = parse_overrides(a.overrides)
    except OverrideError as e:
        p.error(str(e))
    other = [k for k in overrides if not k.startswith("cube.")]
    if other:
        p.error(f"--set: only cube.FIELD overrides apply to a cube set, found {', '.join(other)}")
    if a.train_frames < 1 or a.val_frames < 0:
        p.error(f"--train-frames >= 1 and --val-frames >= 0, got {a.train_frames}, {a.val_frames}")
    if not a.duration > 0:
        p.error(f"--duration must be > 0 s, got {a.duration}")
    args = SimulateCubesArgs(a.out, a.train_frames, a.val_frames, a.duration, a.seed, a.workers,
                             a.force, a.progress, a.assemble_finished,
                             tuple(overrides.items()))  # fmt: skip
    try:
        args.cube_config()
    except OverrideError as e:
        p.error(str(e))
    return args


def run(args: SimulateCubesArgs) -> None:
    from egovel_jax.cube_dataset import assemble_finished, simulate_cube_dataset, training_plan

    plan = training_plan(args.train_frames, args.val_frames, args.duration, args.seed)
    if args.assemble_finished:
        path = assemble_finished(
            args.out, plan, cube_config=args.cube_config(), progress=args.progress
        )
        print(f"{path}: the finished sequences, {path.stat().st_size / 1e9:.2f} GB")
        return
    if args.out.exists() and not args.force:
        print(f"{args.out}: exists, reused (pass --force to rebuild)")
        return
    path = simulate_cube_dataset(
        args.out,
        plan,
        cube_config=args.cube_config(),
        workers=args.workers,
        overwrite=args.force,
        progress=args.progress,
    )
    print(f"{path}: {len(plan)} sequences, {path.stat().st_size / 1e9:.2f} GB")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(fmt="%(asctime)s %(name)s: %(message)s")
    return run_reporting_errors(lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
