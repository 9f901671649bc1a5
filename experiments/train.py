"""Train CV-RDCNet: `python -m experiments.train --config cpu|paper --data PATH.h5 --out DIR`.

Thin CLI over `egovel_jax.train.train` (docs/design.md §6). `--data` is a cube-only set
(`experiments.simulate_cubes`, what `make train` uses) or an ADC frame set
(`experiments.build_dataset`). `--resume` continues a killed run from its latest checkpoint in
DIR; `--epochs` overrides the preset's maximum; `--set SECTION.FIELD=VALUE ...` overrides any
field of the run config (`model`, `train`, `cube`; typed, recorded in DIR/config.json, refused
on `--resume` where it contradicts the run). After training, the sources' noise models are
fitted on the validation split of `--calibration-data` (an ADC frame set: the classical
Doppler LSQ needs raw frames; default `--data` when that is one) into DIR/source_noise.json.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from .common import run_reporting_errors, setup_logging


@dataclasses.dataclass(frozen=True)
class TrainArgs:
    config: str
    data: Path
    out: Path
    resume: bool = False
    epochs: int | None = None
    seed: int = 0
    progress: bool = True
    calibration_data: Path | None = None
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)  # --set, typed


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    from egovel_jax.inference import CONFIGS, get_config
    from egovel_jax.overrides import OverrideError, apply_overrides, parse_overrides

    p = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__)
    p.add_argument("--config", choices=sorted(CONFIGS), default="cpu", help="preset (default cpu)")
    p.add_argument("--data", type=Path, required=True, help="HDF5 frame dataset (make data)")
    p.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, metrics)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--epochs", type=int, default=None, help="maximum epochs (default: preset's)")
    p.add_argument("--seed", type=int, default=0, help="initialisation/dropout/data-order seed")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument(
        "--calibration-data",
        type=Path,
        default=None,
        help="ADC frame dataset whose validation split fits source_noise.json (default: --data)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        nargs="+",
        action="extend",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override fields of the preset, e.g. --set train.learning_rate=1e-3 "
        "model.block_channels=16 (typed by the config; recorded in the run's config.json)",
    )
    a = p.parse_args(argv)
    if a.epochs is not None and a.epochs < 1:
        p.error(f"--epochs must be >= 1, got {a.epochs}")
    try:
        overrides = parse_overrides(a.overrides)
        apply_overrides(get_config(a.config), overrides)  # the configs' own checks, up front
    except OverrideError as e:
        p.error(str(e))
    return TrainArgs(
        a.config, a.data, a.out, a.resume, a.epochs, a.seed, a.progress, a.calibration_data,
        overrides,
    )  # fmt: skip


def run(args: TrainArgs) -> None:
    if not args.data.exists():
        raise FileNotFoundError(f"--data {args.data}: not found (build it with `make data`)")

    from egovel_jax.cube_dataset import CubeDataset, is_cube_dataset
    from egovel_jax.dataset import open_dataset
    from egovel_jax.inference import get_config
    from egovel_jax.overrides import apply_overrides
    from egovel_jax.train import resolve_overrides, train

    # The run's overrides (on --resume, its recorded ones too) fix the cube config the data is
    # opened with, so they are resolved before the data.
    overrides = resolve_overrides(args.out, args.overrides, args.resume)
    run_config = apply_overrides(get_config(args.config), overrides)
    cube_only = is_cube_dataset(args.data)
    calibration = args.calibration_data or (None if cube_only else args.data)
    if calibration is not None and not calibration.exists():
        raise FileNotFoundError(f"--calibration-data {calibration}: not found (`make data`)")
    if calibration is not None and is_cube_dataset(calibration):
        raise ValueError(
            f"--calibration-data {calibration}: a cube-only set; the source-noise fit needs an "
            "ADC frame dataset (experiments.build_dataset)"
        )
    source = CubeDataset(args.data) if cube_only else open_dataset(args.data, run_config.cube)
    result = train(
        run_config,
        source,
        args.out,
        seed=args.seed,
        resume=args.resume,
        epochs=args.epochs,
        overrides=overrides,
        progress=args.progress,
    )
    source.close()
    # The sources' noise models on the validation split, stored with the run (fusion reads it).
    from egovel_jax.source_noise import calibrate_from_dataset

    if calibration is None:
        print(
            f"warning: {args.data} is cube-only and no --calibration-data was given: the run has "
            f"no source_noise.json; fit it with `python -m experiments.calibrate_sources "
            f"--data FRAMES.h5 --checkpoint {args.out}`"
        )
    else:
        calibrate_from_dataset(calibration, args.out, progress=args.progress)
    best = next((r for r in result.history if r["epoch"] == result.best_epoch), None)
    print(
        f"run {result.run_dir}: {result.epochs_completed} epochs"
        f"{' (early stop)' if result.stopped_early else ''}, best epoch {result.best_epoch}, "
        f"best validation {result.history[0]['selection'] if result.history else 'loss'} "
        f"{result.best_val_loss:.4f}"
        + (f", val MAE x/y/z {', '.join(f'{v:.3f}' for v in best['val_mae'])} m/s" if best else "")
        + (
            f" (predicting the training mean: "
            f"{', '.join(f'{v:.3f}' for v in best['val_mae_mean_predictor'])})"
            if best and best.get("val_mae_mean_predictor")
            else ""
        )
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(fmt="%(asctime)s %(name)s: %(message)s")
    # Bad input (a missing or damaged --data file, an unusable --out, a checkpoint of another
    # config): one `error:` line and exit code 2 instead of a traceback.
    return run_reporting_errors(lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
