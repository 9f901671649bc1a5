"""Training and evaluation of CV-RDCNet (docs/design.md §6, paper Sec. III-A.3).

This module is the training loop: evaluation of a split, the epochs with checkpoints and early
stopping, the learning curve. What it builds on lives in modules of their own, so that their
users need not import training:

- `egovel_jax.steps`: `TrainState`, the optimiser, the loss and the jitted train and eval
  steps (with gradient accumulation over microbatches);
- `egovel_jax.dataset`: the data sources (`BatchSource`, `ArraySource`, `synthetic_source`,
  `FrameDataset`);
- `egovel_jax.inference`: the run configuration (`TrainConfig`, `RunConfig`, `CONFIGS`,
  `get_config`), `TrainedModel`, `load_trained_model` and `predict`;
- `egovel_jax.parallel`: the data mesh, replication, batch sharding, padding, the batch loop.

`train(...)` is a sequence of named steps in the manner of the Flax examples'
`train_and_evaluate`: resolve the config against the data (`resolve_config`), open the run
directory (or check it, on resume), initialise or restore the state, then per epoch
`train_epoch`, `evaluate` on the validation split, early stopping on the figure of
`TrainConfig.selection` (loss or MAE) and a checkpoint (the best and the two latest are kept,
`egovel_jax.checkpoint`). A short final batch is padded with zero cubes of weight 0, so a run
compiles one train step and one eval step. `resume=True` continues a killed run from its
latest checkpoint (parameters, batch statistics, optimiser state, RNG, epoch, early-stopping
state) and, the data order being a function of (seed, epoch), ends exactly like an
uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from flax import nnx
from jax.sharding import Mesh
from tqdm.auto import tqdm

from . import checkpoint as ckpt
from .dataset import BatchSource, NormStats, synthetic_source
from .inference import RunConfig, TrainConfig, TrainedModel, get_config, with_defaults
from .overrides import apply_overrides, check_resume_overrides, to_json
from .parallel import data_mesh, pad_batch, replicate, shard_batch, to_host
from .steps import (
    Objective,
    TrainState,
    create_model,
    eval_step,
    init_train_state,
    train_step,
    train_step_args,
)

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "learning_curve.png"


# --- data parallelism ---------------------------------------------------------------------


def data_parallel_check(
    run_config: RunConfig | str,
    devices,
    *,
    cube_shape: tuple[int, int, int] = (4, 8, 8),
    steps: int = 3,
    seed: int = 0,
) -> dict[str, Any]:
    """A few train steps and one eval step on a synthetic batch over a mesh of `devices`.

    For checking a multi-device (or, after `jax.distributed.initialize`, multi-host) setup
    against one device: the returned losses and parameters should agree to float rounding.
    The batch has 2 padded rows so the weight mask is exercised too.

    Returns:
        {"devices", "batch_shards", "params_replicated", "losses", "eval_loss", "params"}
        with `params` a subsample (<= 2000 values) of the raveled parameters after the steps.
    """
    run_config = get_config(run_config)
    model_config = run_config.model
    if model_config.range_bins is not None:
        cube_shape = model_config.input_shape
    model_config = model_config.with_input_shape(cube_shape)
    batch_size = run_config.train.batch_size
    statics = train_step_args(run_config.train, steps_per_epoch=1)
    mesh = data_mesh(devices)
    frames = max(batch_size - 2, 1)
    source = synthetic_source(frames, cube_shape, seed=seed, split_fractions=(1.0, 0.0))
    batch = next(source.batches("train", frames, shuffle=False, seed=seed, epoch=0))
    cube, velocity, weight = shard_batch(mesh, *pad_batch(batch, batch_size)[:3])
    graphdef, params, stats = create_model(model_config, seed)
    state = init_train_state(graphdef, params, stats, run_config.train, seed, steps_per_epoch=1)
    state = replicate(state, mesh)
    losses = []
    for _ in range(steps):
        state, metrics = train_step(graphdef, *statics, state, cube, velocity, weight)
        losses.append(float(metrics["loss"]))
    per_frame, _, _ = eval_step(
        graphdef, statics[1], state.params, state.batch_stats, cube, velocity
    )
    flat = np.concatenate([np.ravel(x) for x in jax.tree.leaves(state.params)])
    leaf = jax.tree.leaves(state.params)[0]
    return {
        "devices": int(mesh.devices.size),
        "batch_shards": len(cube.sharding.device_set),
        "params_replicated": bool(leaf.sharding.is_fully_replicated),
        "losses": losses,
        "eval_loss": np.asarray(per_frame)[:frames].tolist(),
        "params": flat[:: max(1, flat.size // 2000)].tolist(),
    }


# --- evaluation ---------------------------------------------------------------------------


class EvalResult(NamedTuple):
    """Metrics of one split (loss in normalised units; errors in m/s)."""

    loss: float  # mean training objective (normalised units), the early-stopping criterion
    nll: float  # mean NLL in physical units, including 3/2 log(2 pi), nats
    mae: np.ndarray  # (3,) m/s
    rmse: np.ndarray  # (3,) m/s
    mean: np.ndarray  # (N, 3) m/s
    cov: np.ndarray  # (N, 3, 3) (m/s)^2
    velocity: np.ndarray  # (N, 3) m/s, the targets


def evaluate(
    model: TrainedModel,
    source: BatchSource,
    split: str,
    *,
    batch_size: int,
    train_config: TrainConfig | None = None,
    mesh: Mesh | None = None,
) -> EvalResult:
    """Loss and per-axis errors of `model` on one split, batch norm in eval mode."""
    config = train_config or TrainConfig()
    mesh = mesh or data_mesh(jax.devices()[:1])
    objective = Objective.of(config)
    losses, means, chols, targets = [], [], [], []
    for batch in source.batches(split, batch_size, shuffle=False, seed=0, epoch=0):
        cube, velocity, _, n = pad_batch(batch, batch_size)
        cube_d, velocity_d = shard_batch(mesh, cube, velocity)
        per, mean, chol = eval_step(
            model.graphdef, objective, model.params, model.batch_stats, cube_d, velocity_d
        )
        losses.append(to_host(per)[:n])
        means.append(to_host(mean)[:n])
        chols.append(to_host(chol)[:n])
        targets.append(np.asarray(batch.velocity))
    if not losses:
        raise ValueError(f"split {split!r} has no frames to evaluate")
    loss = np.concatenate(losses).astype(np.float64)
    norm = model.norm
    span = np.asarray(norm.velocity_span, np.float64)
    mean_phys = np.asarray(norm.denormalise_velocity(np.concatenate(means).astype(np.float64)))
    target_phys = np.asarray(norm.denormalise_velocity(np.concatenate(targets).astype(np.float64)))
    chol_n = np.concatenate(chols).astype(np.float64)
    cov_n = chol_n @ np.swapaxes(chol_n, -1, -2)
    cov_phys = cov_n * span[None, :, None] * span[None, None, :]
    err = mean_phys - target_phys
    # The regulariser is not part of a likelihood; recompute the physical NLL from L:
    # -log N = 1/2 |L^-1 r|^2 + sum log L_ii + 3/2 log 2 pi, with L_phys = diag(span) L_n.
    chol_phys = span[None, :, None] * chol_n
    z = np.linalg.solve(chol_phys, err[..., None])[..., 0]
    nll = (
        0.5 * np.sum(z**2, axis=-1)
        + np.sum(np.log(np.diagonal(chol_phys, axis1=-2, axis2=-1)), axis=-1)
        + 1.5 * math.log(2 * math.pi)
    )
    return EvalResult(
        loss=float(loss.mean()),
        nll=float(nll.mean()),
        mae=np.abs(err).mean(axis=0),
        rmse=np.sqrt((err**2).mean(axis=0)),
        mean=mean_phys,
        cov=cov_phys,
        velocity=target_phys,
    )


class TrainResult(NamedTuple):
    run_dir: Path
    epochs_completed: int
    best_epoch: int
    best_val_loss: float
    stopped_early: bool
    history: list  # one metrics dict per epoch (as in metrics.jsonl)
    final: TrainedModel  # the model after the last epoch run (the best is on disk)


def _write_metrics(run_dir: Path, history: list[dict]) -> None:
    tmp = run_dir / (METRICS_FILE + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in history))
    tmp.replace(run_dir / METRICS_FILE)


def plot_learning_curve(history: list[dict], path: str | Path) -> None:
    """Train/validation loss per epoch and validation MAE per axis, as a PNG (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in history]
    fig, (ax_loss, ax_mae) = plt.subplots(1, 2, figsize=(10, 4))
    ax_loss.plot(epochs, [r["train_loss"] for r in history], label="train")
    ax_loss.plot(epochs, [r["val_loss"] for r in history], label="validation")
    warm = [r["epoch"] for r in history if r.get("train_objective") == "mean_warmup"]
    if warm:  # another loss there: the train curve jumps where it ends
        ax_loss.axvspan(min(warm) - 0.5, max(warm) + 0.5, color="0.9",
                        label="mean warm-up (another train loss)")  # fmt: skip
    best = [r["epoch"] for r in history if r.get("best")]
    if best:
        ax_loss.axvline(best[-1], color="gray", ls=":", label=f"best (epoch {best[-1]})")
    ax_loss.set_xlabel("epoch")
    ax_loss.set_ylabel("loss (NLL + reg., normalised units)")
    ax_loss.legend()
    baseline = history[-1].get("val_mae_mean_predictor") if history else None
    for i, axis in enumerate("xyz"):
        line = ax_mae.plot(epochs, [r["val_mae"][i] for r in history], label=f"v_{axis}")[0]
        if baseline is not None:
            ax_mae.axhline(baseline[i], color=line.get_color(), ls="--", lw=0.8,
                           label=f"v_{axis}, training mean")  # fmt: skip
    ax_mae.set_xlabel("epoch")
    ax_mae.set_ylabel("validation MAE (m/s)")
    ax_mae.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


class EarlyStopping(NamedTuple):
    """Early-stopping state on the validation loss (stored in every checkpoint)."""

    best_val_loss: float = math.inf
    best_epoch: int = 0
    epochs_without_improvement: int = 0
    stopped: bool = False


def update_early_stopping(
    state: EarlyStopping,
    epoch: int,
    val_loss: float,
    *,
    patience: int,
    min_delta: float,
    min_epochs: int = 0,
) -> tuple[EarlyStopping, bool]:
    """One epoch's update: an improvement is `val_loss < best - min_delta` (a NaN never is);
    stop once `patience` epochs in a row bring none, but never within the first `min_epochs`
    (the mean warm-up). Returns (new state, improved)."""
    improved = bool(val_loss < state.best_val_loss - min_delta)
    if improved:
        state = EarlyStopping(float(val_loss), int(epoch), 0, False)
    else:
        state = state._replace(epochs_without_improvement=state.epochs_without_improvement + 1)
    stop = state.epochs_without_improvement >= patience and epoch > min_epochs
    return state._replace(stopped=stop), improved


def _run_config_dict(run_config: RunConfig, seed: int, overrides: Mapping[str, Any]) -> dict:
    d = run_config.to_dict()
    d["seed"] = int(seed)
    if overrides:  # what `--set` changed on top of the preset (docs/training.md)
        d["overrides"] = {k: to_json(v) for k, v in overrides.items()}
    return d


class _Run(NamedTuple):
    """What every epoch of one training run reads."""

    config: RunConfig  # the input shape resolved from the data
    source: BatchSource
    run_dir: Path
    seed: int
    mesh: Mesh
    graphdef: nnx.GraphDef
    writer: bool  # this process writes the run's JSON, JSONL and PNG (process 0)
    progress: bool
    steps_per_epoch: int  # sizes a cosine learning-rate schedule
    baseline_mae: list | None  # `mean_predictor_mae(source)`: fixed for the run


class _Progress(NamedTuple):
    """Where a run stands after an epoch (stored in every checkpoint)."""

    epoch: int = 0
    stopping: EarlyStopping = EarlyStopping()
    history: tuple = ()  # one metrics dict per epoch, as in metrics.jsonl


def train(
    config: RunConfig | str,
    source: BatchSource,
    out_dir: str | Path,
    *,
    seed: int = 0,
    resume: bool = False,
    epochs: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    devices=None,
    progress: bool = True,
) -> TrainResult:
    """Train CV-RDCNet on `source`, checkpointing into `out_dir` (docs/design.md §6).

    Args:
        config: a preset name ("cpu", "paper") or a RunConfig. Its model input shape, where
            left open, is taken from `source.cube_shape`; where fixed, it must match.
        source: a `BatchSource` with "train" and "val" splits.
        out_dir: the run directory (created). An existing run is continued only with `resume`.
        seed: parameter initialisation, dropout and data order; a resumed run must use the
            seed it was started with.
        resume: continue from the latest checkpoint in `out_dir` (a fresh start if there is
            none yet).
        epochs: override the config's maximum number of epochs (e.g. to extend a run).
        overrides: dotted field -> value (`egovel_jax.overrides`, `--set`) applied on top of
            `config` and recorded in the run's config.json; on resume the run's recorded
            overrides apply again, and one that contradicts the run is refused
            (`resolve_overrides`).
        devices: devices of the data-parallel mesh (default: all).
        progress: show a tqdm progress bar.

    Raises:
        FileExistsError: `out_dir` holds a run and `resume` is False.
        ConfigMismatchError: resuming a run written with a different config or seed.
        CheckpointError: the dataset's normalisation statistics differ from the run's.
        FloatingPointError: the training loss became NaN/inf.
    """
    run_dir = Path(out_dir)
    overrides = resolve_overrides(run_dir, overrides or {}, resume)
    run_config = resolve_config(apply_overrides(get_config(config), overrides), source, epochs)
    mesh = _training_mesh(run_config.train, devices)
    _open_run_dir(run_dir, _run_config_dict(run_config, seed, overrides), source.norm, resume)
    steps_per_epoch = math.ceil(source.num_frames("train") / run_config.train.batch_size)
    graphdef, state = _initial_state(run_config, seed, mesh, steps_per_epoch)
    run = _Run(run_config, source, run_dir, int(seed), mesh, graphdef,
               jax.process_index() == 0, progress, steps_per_epoch,
               mean_predictor_mae(source))  # fmt: skip
    store = ckpt.RunCheckpoints(run_dir)
    try:
        state, done = _restore(store, state, resume, run_dir)
        if run.writer:
            _write_metrics(run_dir, list(done.history))
        for epoch in range(done.epoch + 1, run_config.train.epochs + 1):
            if done.stopping.stopped:
                break
            state, done = _run_epoch(run, store, state, done, epoch)
    finally:
        store.close()
    return TrainResult(
        run_dir=run_dir,
        epochs_completed=done.epoch,
        best_epoch=done.stopping.best_epoch,
        best_val_loss=done.stopping.best_val_loss,
        stopped_early=done.stopping.stopped,
        history=list(done.history),
        final=_trained_model(run, state),
    )


def resolve_config(run_config: RunConfig, source: BatchSource, epochs: int | None) -> RunConfig:
    """`run_config` with the data's input shape and `epochs`, checked against the source."""
    if epochs is not None:
        run_config = dataclasses.replace(
            run_config, train=dataclasses.replace(run_config.train, epochs=int(epochs))
        )
    source_cube = getattr(source, "cube_config", None)
    if source_cube is not None and source_cube != run_config.cube:
        raise ValueError(
            f"config {run_config.name!r} reads cubes formed by {run_config.cube}, but the data "
            f"source makes {source_cube}; open the dataset with cube_config=config.cube"
        )
    for split in ("train", "val"):
        if source.num_frames(split) == 0:
            raise ValueError(f"the data source has no {split!r} frames; training needs both")
    if run_config.train.selection == "mae_skill" and mean_predictor_mae(source) is None:
        raise ValueError(
            'TrainConfig.selection="mae_skill" needs a data source that exposes its labels '
            "(velocity and split_rows, as FrameDataset and CubeDataset do)"
        )
    return dataclasses.replace(
        run_config, model=run_config.model.with_input_shape(source.cube_shape)
    )


def _training_mesh(tc: TrainConfig, devices) -> Mesh:
    mesh = data_mesh(devices)
    n_dev = mesh.devices.size
    if (tc.batch_size // tc.microbatches) % n_dev:
        raise ValueError(
            f"batch_size {tc.batch_size} / microbatches {tc.microbatches} is not a multiple of "
            f"the {n_dev} devices of the mesh"
        )
    return mesh


def resolve_overrides(
    run_dir: str | Path, overrides: Mapping[str, Any], resume: bool
) -> dict[str, Any]:
    """The overrides a run is trained with: `overrides`, and on resume the run's recorded ones
    updated by them, after refusing (ConfigMismatchError) any that contradicts the run's
    recorded config; `train.epochs` may change, as `--epochs` may."""
    run_dir = Path(run_dir)
    if not (resume and ckpt.has_run_metadata(run_dir)):
        return dict(overrides)
    stored, _ = ckpt.load_run_metadata(run_dir)
    check_resume_overrides(run_dir, with_defaults(stored), overrides, allowed=("train.epochs",))
    return {**stored.get("overrides", {}), **overrides}


def _open_run_dir(run_dir: Path, config_dict: dict, norm: NormStats, resume: bool) -> None:
    """Write the run's config and statistics; an existing run must be resumed and match."""
    if ckpt.has_run_metadata(run_dir):
        if not resume:
            raise FileExistsError(
                f"{run_dir} already holds a training run; pass resume=True (--resume) to "
                f"continue it, or choose another output directory"
            )
        stored, stored_norm = ckpt.load_run_metadata(run_dir)
        # Fields added since the run was written compare at their defaults (`with_defaults`);
        # the overrides themselves are compared through the fields they set.
        stored = {k: v for k, v in with_defaults(stored).items() if k != "overrides"}
        requested = {k: v for k, v in config_dict.items() if k != "overrides"}
        ckpt.check_config(run_dir, stored, requested, ignore=("train.epochs",))
        if not ckpt.norm_equal(stored_norm, norm):
            raise ckpt.CheckpointError(
                f"{run_dir / ckpt.NORM_FILE}: the run was trained with other normalisation "
                f"statistics than the data source's; is this the same dataset?"
            )
    if jax.process_index() == 0:
        ckpt.save_run_metadata(run_dir, config_dict, norm)


def _initial_state(
    run_config: RunConfig, seed: int, mesh: Mesh, steps_per_epoch: int
) -> tuple[nnx.GraphDef, Any]:
    graphdef, params, batch_stats = create_model(run_config.model, seed)
    state = init_train_state(graphdef, params, batch_stats, run_config.train, seed,
                             steps_per_epoch)  # fmt: skip
    return graphdef, replicate(state, mesh)


def _restore(store: ckpt.RunCheckpoints, state: TrainState, resume: bool, run_dir: Path):
    """(state, progress) from the latest checkpoint when resuming one, else as given."""
    if not resume or store.latest_step() is None:
        if resume:
            log.info("no checkpoint in %s yet; starting a new run", run_dir)
        return state, _Progress()
    restored = store.restore(
        "latest",
        model_target={"params": state.params, "batch_stats": state.batch_stats},
        train_target={"opt_state": state.opt_state, "rng": state.rng, "step": state.step},
    )
    m, t = restored["model"], restored["train"]
    state = TrainState(m["params"], m["batch_stats"], t["opt_state"], t["rng"], t["step"])
    saved = restored["progress"]
    done = _Progress(
        int(saved["epoch"]), EarlyStopping(**saved["early_stopping"]), tuple(saved["history"])
    )
    log.info("resuming %s after epoch %d (step %d)", run_dir, done.epoch, int(state.step))
    return state, done


def _trained_model(run: _Run, state: TrainState) -> TrainedModel:
    c = run.config
    return TrainedModel(
        run.graphdef, state.params, state.batch_stats, c.model, run.source.norm, c.cube
    )


def train_epoch(run: _Run, state: TrainState, epoch: int) -> tuple[TrainState, float]:
    """One pass over the shuffled training split; returns the state and the frame-weighted
    mean training loss (raises FloatingPointError when it is not finite)."""
    tc = run.config.train
    statics = train_step_args(tc, mean_warmup=train_objective(tc, epoch) == "mean_warmup",
                              steps_per_epoch=run.steps_per_epoch)  # fmt: skip
    steps = run.steps_per_epoch
    bar = tqdm(total=steps, desc=f"epoch {epoch}/{tc.epochs}", disable=not run.progress,
               leave=False)  # fmt: skip
    losses, counts = [], []
    batches = run.source.batches("train", tc.batch_size, shuffle=True, seed=run.seed, epoch=epoch)
    for batch in batches:
        cube, velocity, weight, n = pad_batch(batch, tc.batch_size)
        arrays = shard_batch(run.mesh, cube, velocity, weight)
        state, step_metrics = train_step(run.graphdef, *statics, state, *arrays)
        losses.append(step_metrics["loss"])
        counts.append(n)
        bar.update(1)
        if bar.n % 10 == 0 or bar.n == steps:
            bar.set_postfix(loss=f"{float(step_metrics['loss']):.3f}")
    bar.close()
    step_losses = np.asarray(jax.device_get(losses), np.float64)
    train_loss = float(np.sum(step_losses * np.asarray(counts)) / np.sum(counts))
    if not math.isfinite(train_loss):
        raise FloatingPointError(
            f"training loss is {train_loss} in epoch {epoch}; the run diverged (try a lower "
            f"learning_rate or grad_clip_norm); last good checkpoint in {run.run_dir}"
        )
    return state, train_loss


def mean_predictor_mae(source: BatchSource) -> list[float] | None:
    """Validation MAE per axis (m/s) of predicting the training split's mean velocity for every
    frame: the trivial baseline a network has to beat. None for a source that does not expose
    its labels (`velocity` and `split_rows`, as `FrameDataset` and `CubeDataset` do)."""
    velocity, rows = getattr(source, "velocity", None), getattr(source, "split_rows", None)
    if velocity is None or rows is None:
        return None
    v = np.asarray(velocity, np.float64)
    return np.abs(v[rows["val"]] - v[rows["train"]].mean(axis=0)).mean(axis=0).tolist()


def _selection_value(selection: str, val: EvalResult, baseline_mae: list | None) -> float:
    """The figure `TrainConfig.selection` names (lower is better). `baseline_mae` is present
    for "mae_skill" (`resolve_config` checked the source)."""
    if selection == "loss":
        return float(val.loss)
    if selection == "mae":
        return float(np.sum(val.mae))
    return float(np.sum(np.asarray(val.mae) / np.maximum(baseline_mae, 1e-9)))


def train_objective(tc, epoch: int) -> str:
    """The loss epoch `epoch` trains on: "mean_warmup" for the first `mean_warmup_epochs`,
    then `tc.loss`."""
    return "mean_warmup" if epoch <= tc.mean_warmup_epochs else tc.loss


def _run_epoch(run: _Run, store, state: TrainState, done: _Progress, epoch: int):
    """Train one epoch, validate, update early stopping, checkpoint and report."""
    tc = run.config.train
    t0 = time.perf_counter()
    state, train_loss = train_epoch(run, state, epoch)
    train_time = time.perf_counter() - t0
    val = evaluate(_trained_model(run, state), run.source, "val", batch_size=tc.batch_size,
                   train_config=tc, mesh=run.mesh)  # fmt: skip
    selected = _selection_value(tc.selection, val, run.baseline_mae)
    stopping, improved = update_early_stopping(
        done.stopping, epoch, selected, patience=tc.patience, min_delta=tc.min_delta,
        min_epochs=tc.mean_warmup_epochs,
    )  # fmt: skip
    record = {
        "epoch": epoch,
        "step": int(state.step),
        "train_loss": train_loss,
        # the warm-up's loss is another function: its train_loss is not comparable to later ones
        "train_objective": train_objective(tc, epoch),
        "val_loss": val.loss,
        "val_nll": val.nll,
        "val_mae": val.mae.tolist(),
        "val_rmse": val.rmse.tolist(),
        "val_mae_mean_predictor": run.baseline_mae,
        "selection": tc.selection,
        "selection_value": selected,
        "best": bool(improved),
        "train_seconds": train_time,
        "train_samples_per_s": run.source.num_frames("train") / train_time,
        "epoch_seconds": time.perf_counter() - t0,
    }
    done = _Progress(epoch, stopping, (*done.history, record))
    _save_epoch(run, store, state, done, selected)
    log.info(
        "epoch %d: train %.4f  val %.4f  val MAE (m/s) %s%s", epoch, train_loss, val.loss,
        np.array2string(val.mae, precision=3), "  *" if improved else "",
    )  # fmt: skip
    if stopping.stopped:
        log.info(
            "early stop after epoch %d: no improvement for %d epochs (best epoch %d)",
            epoch, tc.patience, stopping.best_epoch,
        )  # fmt: skip
    return state, done


def _save_epoch(run: _Run, store, state: TrainState, done: _Progress, selected: float) -> None:
    history = list(done.history)
    store.save(
        done.epoch,
        model={"params": state.params, "batch_stats": state.batch_stats},
        train={"opt_state": state.opt_state, "rng": state.rng, "step": state.step},
        progress={
            "epoch": done.epoch,
            "early_stopping": done.stopping._asdict(),
            "history": history,
            "seed": run.seed,
        },
        val_loss=selected,  # what "best" means for retention (TrainConfig.selection)
    )
    if run.writer:
        _write_metrics(run.run_dir, history)
        plot_learning_curve(history, run.run_dir / CURVE_FILE)
