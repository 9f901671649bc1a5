"""Training and evaluation of CV-RDCNet (docs/design.md §6, paper Sec. III-A.3).

This module is the training concern only: data sources, the optimiser, the jitted train and
eval steps, evaluation of a split and the epoch loop with checkpoints and early stopping. What
it builds on lives in modules of their own, so that their users need not import training:

- `egovel_jax.inference`: the run configuration (`TrainConfig`, `RunConfig`, `CONFIGS`,
  `get_config`), `TrainedModel`, `load_trained_model` and `predict`;
- `egovel_jax.parallel`: the data mesh, replication, batch sharding and padding.

Their names are re-exported here, so `from egovel_jax.train import predict, RunConfig` keeps
working.

The train and eval steps are pure functions jitted with the model's `nnx.GraphDef` as a static
argument (`nnx.split` -> `jax.jit` -> `nnx.merge`); the state they carry is a `TrainState` of
pure dicts and arrays. They run data-parallel over a 1-D `jax.sharding.Mesh`: each batch is split
along its first axis, parameters and optimiser state are replicated, and XLA inserts the
reductions (batch-norm statistics and gradients are over the *global* batch, so the loss is the
one a single device computes). Under `jax.distributed.initialize` every process feeds its slice
of the same global batch.

A short final batch is padded to the batch size with zero cubes of weight 0 (excluded from the
loss and from batch-norm statistics), so a run compiles one train step and one eval step.

`train(...)` runs epochs with Adam, early stopping on the validation figure of
`TrainConfig.selection` (loss or MAE), and keeps the best and the two latest checkpoints
(`egovel_jax.checkpoint`); `resume=True` continues a killed run from its
latest checkpoint (parameters, batch statistics, optimiser state, RNG, epoch, early-stopping
state) and, the data order being a function of (seed, epoch), ends exactly like an uninterrupted
run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh
from tqdm.auto import tqdm

from . import checkpoint as ckpt
from .dataset import Batch, NormStats
from .inference import (  # noqa: F401  (re-exported: `egovel_jax.train` keeps these names)
    CONFIGS,
    RunConfig,
    TrainConfig,
    TrainedModel,
    _predict_batch,
    _predict_fn,
    abstract_model,
    get_config,
    load_trained_model,
    predict,
)
from .nn.config import ModelConfig
from .nn.loss import beta_nll, gaussian_nll, weighted_mean
from .nn.model import CVRDCNet
from .parallel import (  # noqa: F401  (re-exported)
    data_mesh,
    pad_batch,
    replicate,
    shard_batch,
    to_host,
)

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "learning_curve.png"


# --- data sources -------------------------------------------------------------------------


@runtime_checkable
class BatchSource(Protocol):
    """What training reads: normalised batches of one split, plus the statistics used.

    `batches` yields every frame of the split once, in an order fixed by (seed, epoch) when
    shuffling; the last batch may be short.
    """

    norm: NormStats
    cube_shape: tuple[int, int, int]  # (range_bins, doppler_bins, angle_bins)

    def num_frames(self, split: str) -> int: ...

    def batches(
        self, split: str, batch_size: int, *, shuffle: bool, seed: int, epoch: int
    ) -> Iterator[Batch]: ...


def norm_stats_from_arrays(cubes: np.ndarray, velocities: np.ndarray) -> NormStats:
    """Training-split statistics as `dataset.NormStats` describes them.

    `cube_scale[r] = max over frames, Doppler, angle of max(|re|, |im|)` (1 where a range bin is
    all zero), `velocity_min/max` per axis (max = min + 1 where an axis is constant).
    """
    peak = np.maximum(np.abs(cubes.real), np.abs(cubes.imag)).max(axis=(0, 2, 3))
    cube_scale = np.where(peak > 0, peak, 1.0).astype(np.float32)
    vmin = velocities.min(axis=0).astype(np.float32)
    vmax = velocities.max(axis=0).astype(np.float32)
    vmax = np.where(vmax > vmin, vmax, vmin + 1.0).astype(np.float32)
    return NormStats(cube_scale=cube_scale, velocity_min=vmin, velocity_max=vmax)


class ArraySource:
    """In-memory `BatchSource` over numpy arrays.

    Args:
        cubes: (N, range_bins, doppler_bins, angle_bins) complex, un-normalised.
        velocities: (N, 3) radar-frame velocity, m/s.
        splits: split name -> array of frame indices (e.g. {"train": ..., "val": ..., "test": ...}).
        norm: statistics to normalise with; default computed from the "train" split.
    """

    def __init__(
        self,
        cubes: np.ndarray,
        velocities: np.ndarray,
        splits: Mapping[str, np.ndarray],
        norm: NormStats | None = None,
    ):
        cubes = np.asarray(cubes)
        velocities = np.asarray(velocities)
        if cubes.ndim != 4 or not np.iscomplexobj(cubes):
            raise ValueError(
                f"cubes must be complex (N, range_bins, doppler_bins, angle_bins), got "
                f"{cubes.dtype} {cubes.shape}"
            )
        if velocities.shape != (cubes.shape[0], 3):
            raise ValueError(
                f"velocities must be (N, 3) = ({cubes.shape[0]}, 3), got {velocities.shape}"
            )
        self._splits = {}
        for name, idx in splits.items():
            idx = np.asarray(idx, dtype=np.int64)
            if idx.ndim != 1 or (idx.size and (idx.min() < 0 or idx.max() >= cubes.shape[0])):
                raise ValueError(
                    f"split {name!r}: indices must be 1-D in [0, {cubes.shape[0]}), got "
                    f"shape {idx.shape}, range [{idx.min() if idx.size else '-'}, "
                    f"{idx.max() if idx.size else '-'}]"
                )
            self._splits[name] = idx
        if norm is None:
            train = self._splits.get("train")
            if train is None or train.size == 0:
                raise ValueError("ArraySource needs a non-empty 'train' split to compute norm")
            norm = norm_stats_from_arrays(cubes[train], velocities[train])
        if np.asarray(norm.cube_scale).shape != (cubes.shape[1],):
            raise ValueError(
                f"norm.cube_scale must have one entry per range bin ({cubes.shape[1]}), got "
                f"{np.asarray(norm.cube_scale).shape}"
            )
        self.norm = norm
        self.cube_shape = tuple(int(v) for v in cubes.shape[1:])
        scale = np.asarray(norm.cube_scale, np.float32)[None, :, None, None]
        self._cubes = (cubes / scale).astype(np.complex64)
        self._velocity = np.asarray(norm.normalise_velocity(velocities), np.float32)

    def _split(self, split: str) -> np.ndarray:
        if split not in self._splits:
            raise ValueError(f"unknown split {split!r}; this source has {sorted(self._splits)}")
        return self._splits[split]

    def num_frames(self, split: str) -> int:
        return int(self._split(split).size)

    def batches(
        self, split: str, batch_size: int, *, shuffle: bool, seed: int, epoch: int
    ) -> Iterator[Batch]:
        idx = self._split(split)
        if shuffle:
            idx = np.random.default_rng([seed, epoch]).permutation(idx)
        for start in range(0, idx.size, batch_size):
            rows = idx[start : start + batch_size]
            yield Batch(cube=self._cubes[rows], velocity=self._velocity[rows], frame_id=rows)


def synthetic_source(
    num_frames: int = 64,
    cube_shape: tuple[int, int, int] = (8, 16, 16),
    *,
    seed: int = 0,
    num_scatterers: int = 6,
    noise: float = 0.05,
    max_speed: float = 1.5,
    split_fractions: tuple[float, float] = (0.6, 0.2),
) -> ArraySource:
    """A small learnable stand-in for simulated frames (for tests and smoke runs).

    Each frame: velocity v ~ U(-max_speed, max_speed)^3 m/s and static point scatterers at
    random ranges and directions u (azimuth +-60 deg, elevation +-15 deg). A scatterer's
    radial velocity `v_r = -u . v` sets its Doppler phase per loop, `pi v_r / v_max` with
    v_max = 2 m/s; azimuth sets its phase across the channels, `pi u_y` per element; a range
    bin holds its returns. Doppler and channel axes are Fourier transformed, as in the real
    cube, and complex noise is added. Splits are contiguous: the first `split_fractions[0]` of
    the frames train, the next `split_fractions[1]` validate, the rest test.
    """
    rng = np.random.default_rng(seed)
    range_bins, doppler_bins, angle_bins = cube_shape
    v = rng.uniform(-max_speed, max_speed, size=(num_frames, 3))
    az = np.deg2rad(rng.uniform(-60, 60, size=(num_frames, num_scatterers)))
    el = np.deg2rad(rng.uniform(-15, 15, size=(num_frames, num_scatterers)))
    u = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    v_radial = -np.einsum("nkc,nc->nk", u, v)
    amplitude = rng.uniform(0.5, 1.5, size=(num_frames, num_scatterers))
    phase0 = rng.uniform(0, 2 * np.pi, size=(num_frames, num_scatterers))
    range_bin = rng.integers(0, range_bins, size=(num_frames, num_scatterers))
    loops = np.arange(doppler_bins)
    elements = np.arange(angle_bins)
    v_max = 2.0
    slow = np.exp(1j * np.pi * (v_radial / v_max)[..., None] * loops)  # (N, K, D)
    array = np.exp(1j * np.pi * u[..., 1][..., None] * elements)  # (N, K, A)
    returns = (
        (amplitude * np.exp(1j * phase0))[..., None, None]
        * slow[..., :, None]
        * array[..., None, :]
    )  # (N, K, D, A)
    signal = np.zeros((num_frames, range_bins, doppler_bins, angle_bins), np.complex128)
    for k in range(num_scatterers):
        np.add.at(signal, (np.arange(num_frames), range_bin[:, k]), returns[:, k])
    signal += noise * (rng.standard_normal(signal.shape) + 1j * rng.standard_normal(signal.shape))
    cubes = np.fft.fftshift(np.fft.fft2(signal, axes=(2, 3)), axes=(2, 3)).astype(np.complex64)
    n_train = int(round(split_fractions[0] * num_frames))
    n_val = int(round(split_fractions[1] * num_frames))
    order = np.arange(num_frames)
    splits = {
        "train": order[:n_train],
        "val": order[n_train : n_train + n_val],
        "test": order[n_train + n_val :],
    }
    return ArraySource(cubes, v.astype(np.float32), splits)


# --- model state --------------------------------------------------------------------------


class TrainState(NamedTuple):
    """Everything a train step reads and writes (a pytree of arrays)."""

    params: dict  # nnx.Param values, pure nested dict
    batch_stats: dict  # nnx.BatchStat values (complex batch-norm running statistics)
    opt_state: Any  # optax state of the raveled parameter vector
    rng: jax.Array  # raw PRNG key data (DROPOUT_PRNG_IMPL), split once per step for dropout
    step: jax.Array  # int32 number of optimiser steps taken


def create_model(config: ModelConfig, seed: int) -> tuple[nnx.GraphDef, dict, dict]:
    """Initialise CV-RDCNet from a seed; returns (graphdef, params, batch_stats)."""
    model = CVRDCNet(config, seed=seed)
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return graphdef, nnx.to_pure_dict(params), nnx.to_pure_dict(batch_stats)


class StepConfig(NamedTuple):
    """The part of TrainConfig a step depends on (its static jit argument: changing the epoch
    count or patience must not recompile the step)."""

    learning_rate: float
    lambda1: float
    regulariser_eps: float
    grad_clip_norm: float | None
    augment_range_phase: bool = False
    mean_warmup: bool = False  # this step uses the warm-up loss (TrainConfig.mean_warmup_epochs)
    augment_global_phase: bool = False
    beta: float = 0.0  # beta-NLL's exponent; 0 is the paper's NLL

    @classmethod
    def of(cls, config: TrainConfig | StepConfig) -> StepConfig:
        if isinstance(config, StepConfig):
            return config
        return cls(
            float(config.learning_rate),
            float(config.lambda1),
            float(config.regulariser_eps),
            None if config.grad_clip_norm is None else float(config.grad_clip_norm),
            bool(config.augment_range_phase),
            augment_global_phase=bool(config.augment_global_phase),
            beta=float(config.beta) if config.loss == "beta_nll" else 0.0,
        )


def random_range_phase(key: jax.Array, cube: jax.Array) -> jax.Array:
    """`cube[b, r] * exp(j phi_br)` with phi ~ U[0, 2 pi) per frame and range bin.

    See `TrainConfig.augment_range_phase` for why the velocity label is invariant to it.
    """
    phi = jax.random.uniform(key, cube.shape[:2], jnp.float32, 0.0, 2.0 * jnp.pi)
    rotation = jax.lax.complex(jnp.cos(phi), jnp.sin(phi)).astype(cube.dtype)
    return cube * rotation[:, :, None, None]


def random_global_phase(key: jax.Array, cube: jax.Array) -> jax.Array:
    """`cube[b] * exp(j phi_b)`, phi ~ U[0, 2 pi) per frame (`TrainConfig.augment_global_phase`)."""
    phi = jax.random.uniform(key, cube.shape[:1], jnp.float32, 0.0, 2.0 * jnp.pi)
    rotation = jax.lax.complex(jnp.cos(phi), jnp.sin(phi)).astype(cube.dtype)
    return cube * rotation[:, None, None, None]


def make_optimizer(config: TrainConfig | StepConfig) -> optax.GradientTransformation:
    """Adam (paper), optionally after global-norm gradient clipping."""
    adam = optax.adam(config.learning_rate)
    if config.grad_clip_norm is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adam)


# The dropout key stream; raw key data (not typed keys) are carried so that the state
# checkpoints as a plain uint32 array.
DROPOUT_PRNG_IMPL = "threefry2x32"


def init_train_state(graphdef: nnx.GraphDef, params, batch_stats, config: TrainConfig, seed):
    opt_state = make_optimizer(config).init(ravel_pytree(params)[0])
    rng = jax.random.key_data(jax.random.key(seed, impl=DROPOUT_PRNG_IMPL))
    return TrainState(params, batch_stats, opt_state, rng, jnp.zeros((), jnp.int32))


# --- steps (pure, jitted with the graphdef static) ------------------------------------------


def _loss_and_stats(graphdef, config: StepConfig, params, batch_stats, cube, velocity, weight, key):
    model = nnx.merge(graphdef, params, batch_stats)
    mean, chol = model(cube, train=True, sample_weight=weight, dropout_key=key)
    if config.mean_warmup:
        per_frame = jnp.sum(jnp.square(velocity - mean), axis=-1) + gaussian_nll(
            jax.lax.stop_gradient(mean),
            chol,
            velocity,
            lambda1=config.lambda1,
            eps=config.regulariser_eps,
        )
    else:
        per_frame = beta_nll(
            mean, chol, velocity, beta=config.beta, lambda1=config.lambda1,
            eps=config.regulariser_eps,
        )  # fmt: skip
    new_stats = nnx.to_pure_dict(nnx.state(model, nnx.BatchStat))
    return weighted_mean(per_frame, weight), new_stats


def train_step_fn(
    graphdef: nnx.GraphDef,
    config: StepConfig,
    state: TrainState,
    cube: jax.Array,
    velocity: jax.Array,
    weight: jax.Array,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One Adam step on the weighted mean NLL; batch norm in training mode.

    Returns the new state and {"loss", "grad_norm"} (loss before the update).
    """
    rng, key = jax.random.split(jax.random.wrap_key_data(state.rng, impl=DROPOUT_PRNG_IMPL))
    rng = jax.random.key_data(rng)
    if config.augment_range_phase:
        key, augment_key = jax.random.split(key)
        cube = random_range_phase(augment_key, cube)
    if config.augment_global_phase:
        key, augment_key = jax.random.split(key)
        cube = random_global_phase(augment_key, cube)

    def loss_fn(params):
        return _loss_and_stats(
            graphdef, config, params, state.batch_stats, cube, velocity, weight, key
        )

    (loss, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    # Adam is elementwise, so it runs on all parameters raveled into one vector: the same
    # arithmetic as per leaf, but a few XLA fusions instead of several per parameter array
    # (which dominated the step's compile time on CPU).
    flat_params, unravel = ravel_pytree(state.params)
    flat_grads, _ = ravel_pytree(grads)
    # optax's Adam bias correction computes `float ** int32_count`, which strict dtype
    # promotion (used by the test suite) rejects; the optimiser's own arithmetic is standard.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = make_optimizer(config).update(flat_grads, state.opt_state, flat_params)
    params = unravel(flat_params + updates)
    new_state = TrainState(params, new_stats, opt_state, rng, state.step + 1)
    return new_state, {"loss": loss, "grad_norm": jnp.sqrt(jnp.sum(jnp.square(flat_grads)))}


def eval_step_fn(
    graphdef: nnx.GraphDef,
    config: StepConfig,
    params,
    batch_stats,
    cube: jax.Array,
    velocity: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per-frame loss, mean and L with batch norm in eval mode (running statistics)."""
    model = nnx.merge(graphdef, params, batch_stats)
    mean, chol = model(cube, train=False)
    per_frame = gaussian_nll(
        mean, chol, velocity, lambda1=config.lambda1, eps=config.regulariser_eps
    )
    return per_frame, mean, chol


train_step = jax.jit(train_step_fn, static_argnums=(0, 1), donate_argnums=(2,))
eval_step = jax.jit(eval_step_fn, static_argnums=(0, 1))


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
    step_config = StepConfig.of(run_config.train)
    mesh = data_mesh(devices)
    frames = max(batch_size - 2, 1)
    source = synthetic_source(frames, cube_shape, seed=seed, split_fractions=(1.0, 0.0))
    batch = next(source.batches("train", frames, shuffle=False, seed=seed, epoch=0))
    cube, velocity, weight = shard_batch(mesh, *pad_batch(batch, batch_size)[:3])
    graphdef, params, stats = create_model(model_config, seed)
    state = replicate(init_train_state(graphdef, params, stats, run_config.train, seed), mesh)
    losses = []
    for _ in range(steps):
        state, metrics = train_step(graphdef, step_config, state, cube, velocity, weight)
        losses.append(float(metrics["loss"]))
    per_frame, _, _ = eval_step(
        graphdef, step_config, state.params, state.batch_stats, cube, velocity
    )
    flat = np.asarray(ravel_pytree(state.params)[0])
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
    losses, means, chols, targets = [], [], [], []
    for batch in source.batches(split, batch_size, shuffle=False, seed=0, epoch=0):
        cube, velocity, _, n = pad_batch(batch, batch_size)
        cube_d, velocity_d = shard_batch(mesh, cube, velocity)
        per, mean, chol = eval_step(
            model.graphdef,
            StepConfig.of(config),
            model.params,
            model.batch_stats,
            cube_d,
            velocity_d,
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


# --- the training loop --------------------------------------------------------------------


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
    best = [r["epoch"] for r in history if r.get("best")]
    if best:
        ax_loss.axvline(best[-1], color="gray", ls=":", label=f"best (epoch {best[-1]})")
    ax_loss.set_xlabel("epoch")
    ax_loss.set_ylabel("loss (NLL + reg., normalised units)")
    ax_loss.legend()
    for i, axis in enumerate("xyz"):
        ax_mae.plot(epochs, [r["val_mae"][i] for r in history], label=f"v_{axis}")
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


def _run_config_dict(run_config: RunConfig, seed: int) -> dict[str, Any]:
    d = run_config.to_dict()
    d["seed"] = int(seed)
    return d


def train(
    config: RunConfig | str,
    source: BatchSource,
    out_dir: str | Path,
    *,
    seed: int = 0,
    resume: bool = False,
    epochs: int | None = None,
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
        devices: devices of the data-parallel mesh (default: all).
        progress: show a tqdm progress bar.

    Raises:
        FileExistsError: `out_dir` holds a run and `resume` is False.
        ConfigMismatchError: resuming a run written with a different config or seed.
        CheckpointError: the dataset's normalisation statistics differ from the run's.
        FloatingPointError: the training loss became NaN/inf.
    """
    run_config = get_config(config)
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
    model_config = run_config.model.with_input_shape(source.cube_shape)
    run_config = dataclasses.replace(run_config, model=model_config)
    tc = run_config.train
    for split in ("train", "val"):
        if source.num_frames(split) == 0:
            raise ValueError(f"the data source has no {split!r} frames; training needs both")
    mesh = data_mesh(devices)
    n_dev = mesh.devices.size
    if tc.batch_size % n_dev:
        raise ValueError(
            f"batch_size {tc.batch_size} is not a multiple of the {n_dev} devices of the mesh"
        )

    step_config = StepConfig.of(tc)
    run_dir = Path(out_dir)
    config_dict = _run_config_dict(run_config, seed)
    if ckpt.has_run_metadata(run_dir):
        if not resume:
            raise FileExistsError(
                f"{run_dir} already holds a training run; pass resume=True (--resume) to "
                f"continue it, or choose another output directory"
            )
        stored, stored_norm = ckpt.load_run_metadata(run_dir)
        ckpt.check_config(run_dir, stored, config_dict, ignore=("train.epochs",))
        if not ckpt.norm_equal(stored_norm, source.norm):
            raise ckpt.CheckpointError(
                f"{run_dir / ckpt.NORM_FILE}: the run was trained with other normalisation "
                f"statistics than the data source's; is this the same dataset?"
            )
    writer = jax.process_index() == 0  # one process writes the run's JSON, JSONL and PNG
    if writer:
        ckpt.save_run_metadata(run_dir, config_dict, source.norm)

    graphdef, params, batch_stats = create_model(model_config, seed)
    state = init_train_state(graphdef, params, batch_stats, tc, seed)
    state = replicate(state, mesh)
    history: list[dict] = []
    epoch_done, stopping = 0, EarlyStopping()
    store = ckpt.RunCheckpoints(run_dir)
    try:
        if resume and store.latest_step() is not None:
            restored = store.restore(
                "latest",
                model_target={"params": state.params, "batch_stats": state.batch_stats},
                train_target={"opt_state": state.opt_state, "rng": state.rng, "step": state.step},
            )
            m, t = restored["model"], restored["train"]
            state = TrainState(m["params"], m["batch_stats"], t["opt_state"], t["rng"], t["step"])
            saved = restored["progress"]
            epoch_done = int(saved["epoch"])
            stopping = EarlyStopping(**saved["early_stopping"])
            history = list(saved["history"])
            log.info("resuming %s after epoch %d (step %d)", run_dir, epoch_done, int(state.step))
        elif resume:
            log.info("no checkpoint in %s yet; starting a new run", run_dir)
        if writer:
            _write_metrics(run_dir, history)

        n_train = source.num_frames("train")
        steps_per_epoch = math.ceil(n_train / tc.batch_size)
        for epoch in range(epoch_done + 1, tc.epochs + 1):
            if stopping.stopped:
                break
            t0 = time.perf_counter()
            losses, counts = [], []
            bar = tqdm(
                total=steps_per_epoch,
                desc=f"epoch {epoch}/{tc.epochs}",
                disable=not progress,
                leave=False,
            )
            epoch_step_config = step_config._replace(mean_warmup=epoch <= tc.mean_warmup_epochs)
            for batch in source.batches(
                "train", tc.batch_size, shuffle=True, seed=seed, epoch=epoch
            ):
                cube, velocity, weight, n = pad_batch(batch, tc.batch_size)
                state, step_metrics = train_step(
                    graphdef, epoch_step_config, state, *shard_batch(mesh, cube, velocity, weight)
                )
                losses.append(step_metrics["loss"])
                counts.append(n)
                bar.update(1)
                if bar.n % 10 == 0 or bar.n == steps_per_epoch:
                    bar.set_postfix(loss=f"{float(step_metrics['loss']):.3f}")
            bar.close()
            step_losses = np.asarray(jax.device_get(losses), np.float64)
            train_loss = float(np.sum(step_losses * np.asarray(counts)) / np.sum(counts))
            if not math.isfinite(train_loss):
                raise FloatingPointError(
                    f"training loss is {train_loss} in epoch {epoch}; the run diverged "
                    f"(try a lower learning_rate or grad_clip_norm); last good checkpoint "
                    f"in {run_dir}"
                )
            train_time = time.perf_counter() - t0
            current = TrainedModel(
                graphdef,
                state.params,
                state.batch_stats,
                model_config,
                source.norm,
                run_config.cube,
            )
            val = evaluate(
                current, source, "val", batch_size=tc.batch_size, train_config=tc, mesh=mesh
            )
            selected = val.loss if tc.selection == "loss" else float(np.sum(val.mae))
            stopping, improved = update_early_stopping(
                stopping,
                epoch,
                selected,
                patience=tc.patience,
                min_delta=tc.min_delta,
                min_epochs=tc.mean_warmup_epochs,
            )
            epoch_done = epoch
            record = {
                "epoch": epoch,
                "step": int(state.step),
                "train_loss": train_loss,
                "val_loss": val.loss,
                "val_nll": val.nll,
                "val_mae": val.mae.tolist(),
                "val_rmse": val.rmse.tolist(),
                "selection": tc.selection,
                "selection_value": selected,
                "best": bool(improved),
                "train_seconds": train_time,
                "train_samples_per_s": n_train / train_time,
                "epoch_seconds": time.perf_counter() - t0,
            }
            history.append(record)
            store.save(
                epoch,
                model={"params": state.params, "batch_stats": state.batch_stats},
                train={"opt_state": state.opt_state, "rng": state.rng, "step": state.step},
                progress={
                    "epoch": epoch,
                    "early_stopping": stopping._asdict(),
                    "history": history,
                    "seed": int(seed),
                },
                val_loss=selected,  # what "best" means for retention (TrainConfig.selection)
            )
            if writer:
                _write_metrics(run_dir, history)
                plot_learning_curve(history, run_dir / CURVE_FILE)
            log.info(
                "epoch %d: train %.4f  val %.4f  val MAE (m/s) %s%s",
                epoch,
                train_loss,
                val.loss,
                np.array2string(val.mae, precision=3),
                "  *" if improved else "",
            )
            if stopping.stopped:
                log.info(
                    "early stop after epoch %d: no improvement for %d epochs (best epoch %d)",
                    epoch,
                    tc.patience,
                    stopping.best_epoch,
                )
    finally:
        store.close()
    final = TrainedModel(
        graphdef, state.params, state.batch_stats, model_config, source.norm, run_config.cube
    )
    return TrainResult(
        run_dir=run_dir,
        epochs_completed=epoch_done,
        best_epoch=stopping.best_epoch,
        best_val_loss=stopping.best_val_loss,
        stopped_early=stopping.stopped,
        history=history,
        final=final,
    )
