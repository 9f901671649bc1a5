"""A trained run as a model: its configuration, loading it from a run directory, prediction.

This module exists so that using a trained network does not import training. Fusion
(`egovel_jax.fusion`), the source-noise calibration and the experiments only need to rebuild a
run's model and run it forward; they import this module and never `egovel_jax.train` (its
optimiser, steps, data sources and training loop).

It holds:

- the run configuration (`TrainConfig`, `RunConfig`, the `CONFIGS` presets, `get_config`): a
  run directory stores its `RunConfig`, and loading it back needs the class; the training
  settings are part of it, so they live here too and `egovel_jax.train` imports them;
- `TrainedModel`, `load_trained_model(run_dir)` and `predict(model, cubes)`, which maps
  network-ready cubes to the velocity mean and covariance in m/s.

"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from . import checkpoint as ckpt
from .dataset import NormStats
from .nn.config import CPU, PAPER, ModelConfig
from .nn.head import covariance_from_cholesky, denormalise_cholesky
from .nn.model import CVRDCNet
from .parallel import map_batches
from .radar import CubeConfig

# --- configuration ------------------------------------------------------------------------


LOSSES = ("nll", "beta_nll")
SELECTIONS = ("loss", "mae", "mae_skill")
LR_SCHEDULES = ("constant", "cosine")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper: Adam, lr 1e-2, batch 128, 150 epochs, early stopping).

    Attributes:
        batch_size: global batch (split over the devices; must be a multiple of their count).
        learning_rate: Adam step size.
        epochs: maximum number of epochs.
        patience: stop after this many epochs without a validation-loss improvement.
        min_delta: an improvement must lower the best validation loss by more than this.
        lambda1: weight of the variance regulariser in the loss (`nn.loss`).
        regulariser_eps: eps on Sigma's diagonal in the regulariser.
        grad_clip_norm: clip the global gradient norm to this (None: no clipping).
        augment_range_phase: multiply each training frame's range bins by independent random
            phases `exp(j phi_r)`, phi_r ~ U[0, 2 pi). The label is exactly invariant to it: the
            absolute phase of a range bin depends on its scatterers' ranges to a fraction of a
            wavelength, while the velocity is in the phase *progressions* over chirps and channels
            inside each bin, which the rotation keeps. It stops the network from memorising the
            phase pattern of the few training scenes. Drawn on the device from the step's key.
            It also removes the fixed sign pattern the range window puts between adjacent bins
            of every real cube, so training and evaluation inputs differ in distribution (batch
            statistics included): kept for comparison, off in the presets.
        augment_global_phase: multiply each training frame by one random phase `exp(j phi)`.
            A scatterer's reflectivity phase is arbitrary, so every frame's global phase is;
            the label is invariant and the relative phases between cells (and the range
            window's pattern) are kept, so the input distribution does not shift.
        loss: "nll" (the paper's) or "beta_nll" (`nn.loss.beta_nll`, weight `beta`).
        beta: beta-NLL's exponent (0 is the NLL, 1 gives the mean a squared-error gradient).
        selection: the validation figure that picks the best checkpoint and drives early
            stopping: "loss" (the training loss on validation), "mae" (the sum of the per-axis
            MAE in m/s) or "mae_skill" (the sum over axes of the MAE divided by the MAE of
            predicting the training mean, `train.mean_predictor_mae`: each axis counts by how
            much of the trivial error it removes, so x's metres per second do not outweigh
            y's and z's centimetres). All are recorded every epoch either way.
        mean_warmup_epochs: for this many first epochs the mean head is fitted by squared error
            and the covariance head by the NLL of the *detached* mean,
            `|v - mu|^2 + NLL(sg(mu), L)`; afterwards the paper's NLL trains both. Why: with
            the NLL from the start, Sigma grows to absorb the early residuals and scales the mean's
            gradient by Sigma^-1, so the mean stalls at the target average (observed on the
            simulated set); the warm-up lets the mean learn first while Sigma follows the real
            errors. Early stopping does not stop a run inside the warm-up.
        microbatches: cut each batch into this many microbatches, run one after the other,
            and accumulate their gradients (`optax.MultiSteps`) into one Adam step on the whole
            batch: the effective batch stays `batch_size` (the paper's 128) while the
            activations held are those of `batch_size / microbatches` frames. Batch norm
            normalises each microbatch with its own statistics and updates its running
            statistics once per step, with the frame-weighted mean of the microbatches'
            statistics (docs/training.md, "Microbatches"). 1 (default): the unsplit step. Runs
            written before the option read as 1.
        lr_schedule: "constant" (the paper's Adam step) or "cosine": the step decays from
            `learning_rate` to `learning_rate * lr_final_fraction` over `epochs` epochs,
            `lr_k = lr (f + (1 - f) (1 + cos(pi k / K)) / 2)`, K = epochs x steps per epoch
            (`optax.cosine_decay_schedule`). Extending a run with `--epochs` stretches K, so
            the step rises again from where the longer cosine stands. Runs written before the
            option read as "constant".
        lr_final_fraction: f above, in (0, 1].
    """

    batch_size: int = 128
    learning_rate: float = 1e-2
    epochs: int = 150
    patience: int = 15
    min_delta: float = 0.0
    lambda1: float = 1e-5
    regulariser_eps: float = 1e-6
    grad_clip_norm: float | None = None
    augment_range_phase: bool = False
    mean_warmup_epochs: int = 0
    augment_global_phase: bool = False
    loss: str = "nll"
    beta: float = 0.5
    selection: str = "loss"
    microbatches: int = 1
    lr_schedule: str = "constant"
    lr_final_fraction: float = 0.05

    def __post_init__(self):
        if int(self.mean_warmup_epochs) < 0:
            raise ValueError(
                f"TrainConfig.mean_warmup_epochs must be >= 0, got {self.mean_warmup_epochs}"
            )
        for f in ("batch_size", "epochs", "patience"):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"TrainConfig.{f} must be >= 1, got {getattr(self, f)}")
        if not self.learning_rate > 0:
            raise ValueError(f"TrainConfig.learning_rate must be > 0, got {self.learning_rate}")
        if self.lambda1 < 0 or self.min_delta < 0:
            raise ValueError("TrainConfig.lambda1 and min_delta must be >= 0")
        if self.loss not in LOSSES:
            raise ValueError(f"TrainConfig.loss must be one of {LOSSES}, got {self.loss!r}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"TrainConfig.beta must be in [0, 1], got {self.beta}")
        if int(self.microbatches) < 1 or int(self.batch_size) % int(self.microbatches):
            raise ValueError(
                f"TrainConfig.microbatches must be >= 1 and divide batch_size {self.batch_size}, "
                f"got {self.microbatches}"
            )
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )
        if not 0.0 < self.lr_final_fraction <= 1.0:
            raise ValueError(
                f"TrainConfig.lr_final_fraction must be in (0, 1], got {self.lr_final_fraction}"
            )
        if self.selection not in SELECTIONS:
            raise ValueError(
                f"TrainConfig.selection must be one of {SELECTIONS}, got {self.selection!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig fields {unknown}; known: {sorted(known)}")
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Architecture, optimisation and the radar preprocessing the network reads.

    `cube` is part of the run: the checkpoint's network only makes sense on cubes formed the
    same way, so `experiments.fuse` rebuilds its cube function from the stored config.
    """

    name: str
    model: ModelConfig
    train: TrainConfig
    cube: CubeConfig = CubeConfig()

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "model": self.model.to_dict(),
            "train": self.train.to_dict(),
            "cube": dataclasses.asdict(self.cube),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunConfig:
        for key in ("name", "model", "train"):
            if key not in d:
                raise ValueError(f"run config is missing {key!r}; has {sorted(d)}")
        return cls(
            name=str(d["name"]),
            model=ModelConfig.from_dict(d["model"]),
            train=TrainConfig.from_dict(d["train"]),
            cube=CubeConfig(**d.get("cube", {})),
        )


def with_defaults(stored: Mapping[str, Any]) -> dict[str, Any]:
    """A run's stored config dict with every field its version lacked at today's default.

    Runs keep their config.json from when they were started; fields added since (a new
    `TrainConfig` option, say) read as their defaults, which is the behaviour the run was
    trained with, so an old run resumes and compares equal to the same config today. Keys
    outside the config (the seed, the recorded overrides) are kept as they are.
    """
    return {**stored, **RunConfig.from_dict(stored).to_dict()}


CONFIGS: dict[str, RunConfig] = {
    "paper": RunConfig("paper", PAPER, TrainConfig(batch_size=128, learning_rate=1e-2)),
    # The CPU preset (docs/training.md): lr 1e-3 with the gradient norm clipped at 1 (the
    # paper's 1e-2 diverged on the simulated set), the mean warm-up and beta-NLL so that the
    # NLL's Sigma cannot stall the mean, global-phase augmentation (label- and
    # distribution-preserving), checkpoints picked on validation MAE, the step decayed by a
    # cosine over the run (docs/training.md: at equal epochs the validation MAE fell from
    # 0.68 / 0.11 / 0.13 to 0.51 / 0.10 / 0.11 m/s). Sized for the 20,000-frame
    # cube set (`make data`): an epoch is 625 steps, 814-841 s on 2 cores to itself, and
    # `make train` took 78.5 min with two of its five epochs sharing the machine (runs/cpu20k,
    # docs/training.md) and 85 min with half of it shared (runs/cpu20k_speed), inside its 90
    # min budget; as many steps as the ten over 10,000 frames there.
    "cpu": RunConfig(
        "cpu",
        CPU,
        TrainConfig(
            batch_size=32,
            learning_rate=1e-3,
            epochs=5,
            patience=3,
            grad_clip_norm=1.0,
            augment_global_phase=True,
            mean_warmup_epochs=1,
            loss="beta_nll",
            beta=0.5,
            selection="mae",
            lr_schedule="cosine",
        ),
        CubeConfig.cpu(),
    ),
}


def get_config(name: str | RunConfig) -> RunConfig:
    """A preset by name ("paper", "cpu"), or the RunConfig itself."""
    if isinstance(name, RunConfig):
        return name
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; choose one of {sorted(CONFIGS)}")
    return CONFIGS[name]


# --- the trained model ------------------------------------------------------------------


class TrainedModel(NamedTuple):
    """A model ready to predict: structure, weights, statistics, config and NormStats."""

    graphdef: nnx.GraphDef
    params: dict
    batch_stats: dict
    config: ModelConfig
    norm: NormStats
    cube: CubeConfig = CubeConfig()  # how the cubes it reads are formed


def abstract_model(config: ModelConfig) -> tuple[nnx.GraphDef, dict, dict]:
    """(graphdef, params, batch_stats) as ShapeDtypeStructs, without allocating weights."""
    model = nnx.eval_shape(lambda: CVRDCNet(config, seed=0))
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return graphdef, nnx.to_pure_dict(params), nnx.to_pure_dict(batch_stats)


# --- prediction ---------------------------------------------------------------------------


def _predict_fn(graphdef, params, batch_stats, cube, span, vmin):
    model = nnx.merge(graphdef, params, batch_stats)
    mean_n, chol_n = model(cube, train=False)
    mean = mean_n * span[None, :] + vmin[None, :]
    cov = covariance_from_cholesky(denormalise_cholesky(chol_n, span))
    return mean, cov


_predict_batch = jax.jit(_predict_fn, static_argnums=(0,))


def load_trained_model(
    run_dir: str | Path,
    *,
    which: int | str = "best",
    expected_config: ModelConfig | RunConfig | str | None = None,
) -> TrainedModel:
    """Load a run's model for prediction.

    Args:
        run_dir: a directory written by `train`.
        which: "best" (lowest validation loss), "latest", or an epoch number.
        expected_config: if given (a preset name, RunConfig or ModelConfig), the stored model
            config must match it (input-shape fields left open in the preset are not compared);
            otherwise ConfigMismatchError names both configs.
    """
    stored, norm = ckpt.load_run_metadata(run_dir)
    run_config = RunConfig.from_dict(stored)
    model_config = run_config.model
    if expected_config is not None:
        expected = expected_config
        if isinstance(expected, str):
            expected = get_config(expected)
        if isinstance(expected, RunConfig):
            expected = expected.model
        expected = expected.with_input_shape(model_config.input_shape)
        ckpt.check_config(
            run_dir,
            {"name": model_config.name, "model": model_config.to_dict()},
            {"name": expected.name, "model": expected.to_dict()},
        )
    graphdef, params, batch_stats = abstract_model(model_config)
    with ckpt.RunCheckpoints(run_dir, read_only=True) as store:
        restored = store.restore(which, model_target={"params": params, "batch_stats": batch_stats})
    model = restored["model"]
    return TrainedModel(
        graphdef, model["params"], model["batch_stats"], model_config, norm, run_config.cube
    )


def predict(
    model: TrainedModel | str | Path,
    cubes: np.ndarray,
    *,
    batch_size: int = 32,
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity mean (N, 3) in m/s and covariance (N, 3, 3) in (m/s)^2 for network-ready cubes.

    Args:
        model: a `TrainedModel` or a run directory (its best checkpoint is loaded).
        cubes: (N, range_bins, doppler_bins, angle_bins) complex, normalised exactly as the
            training batches were (`Batch.cube`, i.e. divided by `norm.cube_scale` per range bin).
        batch_size: frames per jitted call; a short tail is zero-padded (one compilation).

    The mean is un-normalised with the run's NormStats, `v = span * v_n + v_min`, and the
    covariance with the same affine map, `Sigma = D Sigma_n D`, D = diag(span).
    """
    if not isinstance(model, TrainedModel):
        model = load_trained_model(model)
    cubes = np.asarray(cubes)
    expected = model.config.input_shape
    if cubes.ndim != 4 or tuple(cubes.shape[1:]) != expected or not np.iscomplexobj(cubes):
        raise ValueError(
            f"predict expects complex cubes of shape (N, {expected[0]}, {expected[1]}, "
            f"{expected[2]}) for model config {model.config.name!r}, got {cubes.dtype} "
            f"{cubes.shape}"
        )
    n = cubes.shape[0]
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3, 3), np.float32)
    span = jnp.asarray(model.norm.velocity_span, jnp.float32)
    vmin = jnp.asarray(model.norm.velocity_min, jnp.float32)

    def forward(chunk: np.ndarray):
        return _predict_batch(
            model.graphdef, model.params, model.batch_stats, jnp.asarray(chunk), span, vmin
        )

    return map_batches(forward, cubes.astype(np.complex64), min(batch_size, n))
