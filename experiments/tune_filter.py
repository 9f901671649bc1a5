"""Learn the filter's noise model by gradient descent through the EKF (a research example).

    python -m experiments.tune_filter [--train outdoor1 outdoor2 longboard0 ...]
        [--test outdoor0 longboard2] [--checkpoint runs/cpu] [--loss velocity|nll] [--steps 30]
        [--update ekf|iekf|ukf] [--xla-small-loops]

The trained network's velocities and covariances on the training sequences feed the EKF in its
network-covariance mode; `egovel_jax.ekf.tuning.fit` learns the IMU noise densities and the scale
of the network covariance by `jax.grad` through `run_filter`, vmapped over the (padded) training
sequences; the test error before and after is printed and written to OUT/tune_filter.json.

XLA small-loop flag: off by default. It makes XLA:CPU compile each while loop into one kernel
(`XLA_FLAGS=--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000`, the
`filter_small_loops` configuration of bench/run_all.py), which takes the gradient of ONE
sequence from x7.6 to x4.3 its forward (BENCHMARKS.md). This script's gradient is vmapped over
the training sequences, where each kernel already does a batch's work: measured on 4 simulated
60 s sequences (2 cores, load 3-4, EKF), a tuning step took 0.21-0.22 s with the flag and
0.22-0.23 s without (gradient x4.2-4.3 and x4.4-4.8 the forward), but compiling the gradient took
76-87 s instead of 16-27 s. For the default 30 steps that is a loss; `--xla-small-loops` turns it
on (for long runs, few sequences, or a single one).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from egovel_jax import coloradar, ekf, metrics
from egovel_jax.dataset import target_velocity
from egovel_jax.ekf.tuning import fit
from egovel_jax.fusion import FuseConfig, filter_problem
from egovel_jax.inference import load_trained_model
from egovel_jax.source_predictions import network_predictions

from .common import ensure_sequence, require_checkpoint, run_reporting_errors, setup_logging

#: The process-wide XLA:CPU option of `--xla-small-loops` (module docstring); the same as
#: bench/run_all.py's `filter_small_loops`.
SMALL_LOOPS_FLAG = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


def use_small_loops() -> None:
    """Add `SMALL_LOOPS_FLAG` to XLA_FLAGS; XLA reads them once, when JAX starts its backend.

    Raises:
        RuntimeError: JAX has already started its backend in this process.
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "--xla-small-loops: JAX has already started (XLA_FLAGS are read once); export "
            f"XLA_FLAGS={SMALL_LOOPS_FLAG} before starting Python instead"
        )
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_small_while_loop_byte_threshold" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {SMALL_LOOPS_FLAG}".strip()


@dataclass(frozen=True)
class TuneArgs:
    train: tuple[str, ...] = ("outdoor1", "outdoor2", "longboard0", "edgar_army0")
    test: tuple[str, ...] = ("outdoor0", "longboard2")
    checkpoint: Path = Path("runs/cpu")
    out: Path = Path("results")
    loss: str = "velocity"
    steps: int = 30
    learning_rate: float = 0.05
    update: str = "ekf"
    xla_small_loops: bool = False


def _problems(names, model, cfg):
    out = []
    for name in names:
        ensure_sequence(name)
        seq = coloradar.open_sequence(name)
        mean, cov = network_predictions(seq, model, progress=False)
        truth, ok, _ = target_velocity(seq)
        out.append(
            (seq.name, filter_problem(seq, mean, cov, cfg), np.where(ok[:, None], truth, np.nan))
        )
    return out


def _test_errors(problems, noise=None, update="ekf") -> dict:
    """Velocity errors on each problem with its own params, or with `noise` applied to them."""
    run = ekf.jit_filter(update=update)
    res = {}
    for name, prob, truth in problems:
        params = prob.params if noise is None else noise.apply(prob.params)
        out = run(params, prob.inputs, prob.init)
        res[name] = metrics.error_metrics(np.asarray(out.radar_velocity), truth)
    return res


def run(args: TuneArgs) -> dict:
    require_checkpoint(args.checkpoint)
    model = load_trained_model(args.checkpoint)
    cfg = FuseConfig()
    train = _problems(args.train, model, cfg)
    test = _problems(args.test, model, cfg)
    inputs = ekf.stack_filter_inputs([p.inputs for _, p, _ in train])
    init = jax.tree.map(lambda *x: jnp.stack(x), *[p.init for _, p, _ in train])
    n_max = inputs.radar_timestamps.shape[1]
    truth = np.stack(
        [np.pad(t, ((0, n_max - t.shape[0]), (0, 0)), constant_values=np.nan) for _, _, t in train]
    )
    base = train[0][1].params
    result = fit(
        base,
        inputs,
        init,
        truth,
        loss=args.loss,
        steps=args.steps,
        learning_rate=args.learning_rate,
        trainable=(
            "log_gyro_noise_density",
            "log_accel_noise_density",
            "log_gyro_bias_random_walk",
            "log_accel_bias_random_walk",
            "log_network_cov_scale",
        ),
        update=args.update,
    )
    before = _test_errors(test, update=args.update)
    after = _test_errors(test, result.noise, update=args.update)
    report = {
        "loss": args.loss,
        "update": args.update,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "train": [n for n, _, _ in train],
        "history": result.history,
        "noise_before": type(result.noise).from_params(base).describe(),
        "noise_after": result.noise.describe(),
        "test_before": before,
        "test_after": after,
    }
    print(f"tuning loss ({args.loss}): {result.history[0]:.5f} -> {result.history[-1]:.5f}")
    for k in report["noise_after"]:
        print(f"  {k:24s} {report['noise_before'][k]:.3e} -> {report['noise_after'][k]:.3e}")
    print(f"{'test sequence':18s} {'MAE before (x y z)':>28s} {'MAE after (x y z)':>28s}")
    for name in before:
        print(
            f"{name:18s} "
            + " ".join(f"{v:8.4f}" for v in before[name]["mae"])
            + "    "
            + " ".join(f"{v:8.4f}" for v in after[name]["mae"])
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tune_filter.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tune_filter",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--train", nargs="+", default=list(TuneArgs.train))
    p.add_argument("--test", nargs="+", default=list(TuneArgs.test))
    p.add_argument("--checkpoint", type=Path, default=TuneArgs.checkpoint)
    p.add_argument("--out", type=Path, default=TuneArgs.out)
    p.add_argument("--loss", choices=["velocity", "nll"], default=TuneArgs.loss)
    p.add_argument("--steps", type=int, default=TuneArgs.steps)
    p.add_argument("--learning-rate", type=float, default=TuneArgs.learning_rate)
    p.add_argument(
        "--update", choices=list(ekf.UPDATES), default=TuneArgs.update, help="the radar update"
    )
    p.add_argument(
        "--xla-small-loops",
        action="store_true",
        help="compile each XLA:CPU while loop into one kernel (process-wide XLA_FLAGS): about "
        "as fast per step for the vmapped gradient here, 3-5x the compile time (see above); "
        "default off",
    )
    a = p.parse_args(argv)
    if a.xla_small_loops:
        use_small_loops()
    setup_logging(logging.WARNING)
    args = TuneArgs(
        tuple(a.train),
        tuple(a.test),
        a.checkpoint,
        a.out,
        a.loss,
        a.steps,
        a.learning_rate,
        a.update,
        a.xla_small_loops,
    )
    return run_reporting_errors(lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
