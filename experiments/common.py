"""What the evaluation entry points share: logging, checkpoint check, sequence on demand, errors."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path

from egovel_jax import coloradar


def setup_logging(
    level: int = logging.INFO, fmt: str = "%(levelname)s %(name)s: %(message)s"
) -> None:
    """The project's messages at `level`; libraries' (jax's backend probing, orbax's per-file
    log) only from WARNING, so a user sees results and progress, not developer diagnostics.

    Importing orbax logs through absl, and that first module-level `logging.log` call installs
    Python's default root handler (format "INFO:name:message"): it gets our format. Other
    handlers (a test runner's capture) are left alone."""
    for handler in logging.getLogger().handlers:
        if handler.formatter is not None and handler.formatter._fmt == logging.BASIC_FORMAT:
            handler.setFormatter(logging.Formatter(fmt))
    logging.basicConfig(format=fmt)
    logging.getLogger().setLevel(logging.WARNING)
    for name in ("egovel_jax", "experiments", "bench"):
        logging.getLogger(name).setLevel(level)


def require_checkpoint(run_dir: Path) -> None:
    """Stop with the command that makes a checkpoint when `run_dir` holds none."""
    if not (run_dir / "config.json").is_file():
        raise SystemExit(
            f"no trained model in {run_dir}: train one with `make train` "
            f"(or `python -m experiments.train --config cpu --data data/sim/dataset.h5 "
            f"--out {run_dir}`)"
        )


def ensure_sequence(name: str) -> None:
    """Simulate a known sequence that is neither real nor simulated yet (docs/design.md §3)."""
    try:
        coloradar.resolve_sequence(name)
    except FileNotFoundError:
        if Path(name).exists() or len(Path(name).parts) > 1:
            raise
        from egovel_jax.sim import simulate_sequence

        full = coloradar.canonical_name(name)
        print(f"{full}: no real or simulated copy; simulating it into {coloradar.sim_data_root()}")
        simulate_sequence(full, coloradar.sim_data_root())


def run_reporting_errors(fn: Callable[[], object]) -> int:
    """Run `fn`; bad input is one `error: ...` line on stderr and exit code 2 (docs/design.md §11).

    Bad input is what the package raises for it: an unknown sequence name, a missing or
    unreadable file or folder (`OSError`: FileNotFoundError, PermissionError, h5py's errors, a
    full disk), a malformed file or value (`ValueError`: the Coloradar format, dataset and
    checkpoint errors derive from it). Their messages name the file and what was expected.
    Ctrl-C ends with "interrupted" and exit code 130. Anything else is a bug and keeps its
    traceback; so does everything when `EGOVEL_TRACEBACK=1` is set (for debugging).
    """
    try:
        fn()
    except KeyboardInterrupt:
        if os.environ.get("EGOVEL_TRACEBACK"):
            raise
        print("interrupted", file=sys.stderr)
        return 130
    except (coloradar.UnknownSequenceError, OSError, ValueError) as e:
        if os.environ.get("EGOVEL_TRACEBACK"):
            raise
        print(f"error: {e or type(e).__name__}", file=sys.stderr)
        return 2
    return 0


def add_filter_arguments(p) -> None:
    """--init, --imu, --imu-noise, --update, --correlated-noise and --no-robust: the filter
    settings of fuse and evaluate (`filter_config` reads them back)."""
    from egovel_jax.ekf import UPDATES
    from egovel_jax.ekf.imu_presets import IMU_PRESETS
    from egovel_jax.fusion import CORRELATED_NOISE_MODES, IMU_NOISE_MODES, FuseConfig

    p.add_argument(
        "--init",
        choices=["data", "groundtruth"],
        default=FuseConfig.init,
        help="start the filter from the data (default) or from the exact truth (the paper's)",
    )
    p.add_argument(
        "--imu",
        choices=sorted(IMU_PRESETS),
        default=FuseConfig.imu,
        help="IMU noise preset of the filter, from datasheets (default %(default)s)",
    )
    p.add_argument(
        "--imu-noise",
        choices=list(IMU_NOISE_MODES),
        default=FuseConfig.imu_noise,
        help="white IMU noise of the filter: 'data' raises the preset's densities to the floor "
        "the sequence's own IMU stream shows (vibration, a noisier unit), 'preset' uses the "
        "datasheet preset alone (default %(default)s)",
    )
    p.add_argument(
        "--update",
        choices=list(UPDATES),
        default=FuseConfig.update,
        help="radar update of every filter method: ekf, iekf (iterated) or ukf (unscented); "
        "docs/filter_updates.md (default %(default)s)",
    )
    p.add_argument(
        "--correlated-noise",
        choices=list(CORRELATED_NOISE_MODES),
        default=FuseConfig.correlated_noise,
        help="inflate a source's covariance by its errors' correlation time over the frame "
        "interval (source_noise.json; docs/fusion.md): the network's (default), both sources' "
        "('both': Doppler LSQ's too, whose correlation comes from the scene) or none ('off')",
    )
    p.add_argument(
        "--no-robust",
        dest="robust",
        action="store_false",
        help="the paper's plain EKF (chi-square gate) instead of the robust fusion rules",
    )


def filter_config(a, **fields):
    """The `FuseConfig` of the arguments `add_filter_arguments` added, plus `fields`."""
    from egovel_jax.fusion import FuseConfig

    flags = ("init", "imu", "imu_noise", "robust", "update", "correlated_noise")
    return FuseConfig(**{name: getattr(a, name) for name in flags}, **fields)
