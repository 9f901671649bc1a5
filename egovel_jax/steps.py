"""The jitted train and eval steps of CV-RDCNet, their state, loss and optimiser
(docs/design.md §6, paper Sec. III-A.3).

The steps are pure functions jitted with the model's `nnx.GraphDef` and what else fixes their
computation as static arguments: the optimiser (built once per setting by `make_optimizer`),
the loss (`Objective`), the augmentations and the microbatch count (`train_step_args(config)`
gives all four for a `TrainConfig`). The state they carry is a `TrainState` of pure dicts and
arrays (`nnx.split` -> `jax.jit` -> `nnx.merge`). Under a data mesh (`egovel_jax.parallel`) the
batch is split over the devices, parameters and optimiser state are replicated, and XLA inserts
the reductions: batch-norm statistics and gradients are over the *global* batch, so the loss is
the one a single device computes.

Rows of weight 0 (the padding of a short final batch) are excluded from the loss and from the
batch-norm statistics. With `TrainConfig.microbatches = k > 1` a step cuts its batch into k
microbatches and accumulates their gradients with `optax.MultiSteps` into one Adam step on the
whole batch; see `_accumulated_step` and docs/training.md ("Microbatches") for the batch-norm
statistics.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from .inference import TrainConfig
from .nn.config import ModelConfig
from .nn.loss import beta_nll, gaussian_nll, weighted_mean
from .nn.model import CVRDCNet

# --- model state --------------------------------------------------------------------------


class TrainState(NamedTuple):
    """Everything a train step reads and writes (a pytree of arrays)."""

    params: dict  # nnx.Param values, pure nested dict
    batch_stats: dict  # nnx.BatchStat values (complex batch-norm running statistics)
    opt_state: Any  # optax state of the raveled parameter vector (`make_optimizer`)
    rng: jax.Array  # raw PRNG key data (DROPOUT_PRNG_IMPL), split once per step for dropout
    step: jax.Array  # int32 number of optimiser steps taken


def create_model(config: ModelConfig, seed: int) -> tuple[nnx.GraphDef, dict, dict]:
    """Initialise CV-RDCNet from a seed; returns (graphdef, params, batch_stats)."""
    model = CVRDCNet(config, seed=seed)
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return graphdef, nnx.to_pure_dict(params), nnx.to_pure_dict(batch_stats)


class Objective(NamedTuple):
    """The training loss of a step (a static jit argument, so only what the loss reads: a
    change of epoch count or patience must not recompile the step).

    Attributes:
        lambda1, regulariser_eps: the variance regulariser (`nn.loss`).
        beta: beta-NLL's exponent; 0 is the paper's NLL.
        mean_warmup: this step uses the warm-up loss (`TrainConfig.mean_warmup_epochs`).
    """

    lambda1: float
    regulariser_eps: float
    beta: float = 0.0
    mean_warmup: bool = False

    @classmethod
    def of(cls, config: TrainConfig, *, mean_warmup: bool = False) -> Objective:
        beta = float(config.beta) if config.loss == "beta_nll" else 0.0
        return cls(float(config.lambda1), float(config.regulariser_eps), beta, bool(mean_warmup))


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


AUGMENTATIONS = {"range_phase": random_range_phase, "global_phase": random_global_phase}


def augmentations(config: TrainConfig) -> tuple[str, ...]:
    """The `AUGMENTATIONS` a train step applies, in the order their keys are drawn."""
    flags = (("range_phase", config.augment_range_phase),
             ("global_phase", config.augment_global_phase))  # fmt: skip
    return tuple(name for name, on in flags if on)


def make_optimizer(
    config: TrainConfig, steps_per_epoch: int | None = None
) -> optax.GradientTransformation:
    """Adam (paper), optionally after global-norm gradient clipping, with the gradient of
    `config.microbatches` microbatches accumulated by `optax.MultiSteps`, at the step size of
    `config.lr_schedule` (the cosine's length is `config.epochs * steps_per_epoch` steps).

    One object per distinct setting: the optimiser is a static argument of the jitted train
    step, hashed by identity, so building it again for the same config must not recompile.

    Raises:
        ValueError: a cosine schedule without `steps_per_epoch`.
    """
    clip = None if config.grad_clip_norm is None else float(config.grad_clip_norm)
    decay_steps = 0
    if config.lr_schedule == "cosine":
        if steps_per_epoch is None or int(steps_per_epoch) < 1:
            raise ValueError(
                f"TrainConfig.lr_schedule 'cosine' needs steps_per_epoch >= 1 to size its "
                f"decay, got {steps_per_epoch}"
            )
        decay_steps = int(config.epochs) * int(steps_per_epoch)
    schedule = (config.lr_schedule, decay_steps, float(config.lr_final_fraction))
    return _optimizer(float(config.learning_rate), clip, int(config.microbatches), schedule)


@functools.cache
def _optimizer(learning_rate: float, grad_clip_norm: float | None, microbatches: int,
               schedule: tuple[str, int, float] = ("constant", 0, 1.0)):  # fmt: skip
    kind, decay_steps, final_fraction = schedule
    if kind == "cosine":
        # A schedule adds its step count to Adam's state; the constant step keeps the state
        # the runs written before the option hold.
        tx = optax.adam(optax.cosine_decay_schedule(learning_rate, decay_steps, final_fraction))
    else:
        tx = optax.adam(learning_rate)
    if grad_clip_norm is not None:
        tx = optax.chain(optax.clip_by_global_norm(grad_clip_norm), tx)
    if microbatches > 1:
        # Clipping sits inside, so it applies to the accumulated (effective-batch) gradient.
        # With one microbatch the state stays Adam's alone, as the runs before the option.
        # The schedule counts Adam's steps, so it advances once per effective batch.
        tx = optax.MultiSteps(tx, every_k_schedule=microbatches).gradient_transformation()
    # Adam is elementwise, so it runs on all parameters raveled into one vector: the same
    # arithmetic as per leaf, but a few XLA fusions instead of several per parameter array
    # (which dominated the step's compile time on CPU). Its state is the vector's, as the
    # checkpoints written before `optax.flatten` was used hold it.
    return optax.flatten(tx)


def train_step_args(
    config: TrainConfig, *, mean_warmup: bool = False, steps_per_epoch: int | None = None
) -> tuple:
    """`train_step`'s static arguments after the graphdef for `config`:
    (optimiser, objective, augmentations, microbatches)."""
    objective = Objective.of(config, mean_warmup=mean_warmup)
    tx = make_optimizer(config, steps_per_epoch)
    return tx, objective, augmentations(config), int(config.microbatches)


# The dropout key stream; raw key data (not typed keys) are carried so that the state
# checkpoints as a plain uint32 array.
DROPOUT_PRNG_IMPL = "threefry2x32"


def init_train_state(graphdef: nnx.GraphDef, params, batch_stats, config: TrainConfig, seed,
                     steps_per_epoch: int | None = None):  # fmt: skip
    del graphdef  # the state is pure arrays; kept in the signature for symmetry with the steps
    opt_state = make_optimizer(config, steps_per_epoch).init(params)
    rng = jax.random.key_data(jax.random.key(seed, impl=DROPOUT_PRNG_IMPL))
    return TrainState(params, batch_stats, opt_state, rng, jnp.zeros((), jnp.int32))


# --- steps (pure, jitted with the graphdef static) ------------------------------------------


def _loss_and_stats(graphdef, objective: Objective, params, batch_stats, cube, velocity, weight,
                    key):  # fmt: skip
    model = nnx.merge(graphdef, params, batch_stats)
    mean, chol = model(cube, train=True, sample_weight=weight, dropout_key=key)
    lambda1, eps = objective.lambda1, objective.regulariser_eps
    if objective.mean_warmup:
        per_frame = jnp.sum(jnp.square(velocity - mean), axis=-1) + gaussian_nll(
            jax.lax.stop_gradient(mean), chol, velocity, lambda1=lambda1, eps=eps
        )
    else:
        per_frame = beta_nll(mean, chol, velocity, beta=objective.beta, lambda1=lambda1, eps=eps)
    new_stats = nnx.to_pure_dict(nnx.state(model, nnx.BatchStat))
    return weighted_mean(per_frame, weight), new_stats


def _grads(graphdef, objective, augment, params, batch_stats, cube, velocity, weight, key):
    """((loss, new batch statistics), gradient) of one (micro)batch in training mode."""
    for name in augment:
        key, augment_key = jax.random.split(key)
        cube = AUGMENTATIONS[name](augment_key, cube)

    def loss_fn(p):
        return _loss_and_stats(graphdef, objective, p, batch_stats, cube, velocity, weight, key)

    return jax.value_and_grad(loss_fn, has_aux=True)(params)


def _apply(tx: optax.GradientTransformation, grads, opt_state, params):
    # optax's Adam bias correction computes `float ** int32_count`, which strict dtype
    # promotion (used by the test suite) rejects; the optimiser's own arithmetic is standard.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state


def _accumulated_step(graphdef, tx, objective, augment, k, state, cube, velocity, weight, key):
    """Loss, batch statistics, gradient and updated parameters and optimiser state of a batch
    cut into `k` microbatches (`TrainConfig.microbatches`), scanned one at a time.

    Microbatch i holds rows i, i + k, i + 2k, ..., so that on a mesh it spans every device.
    Gradients: microbatch i's, of its own weighted mean loss, is scaled by
    `k max(W_i, 1) / max(W, 1)` (W_i its frame weight, W the batch's) before `optax.MultiSteps`
    averages the k of them, so the accumulated gradient is that of the whole batch's weighted
    mean loss whenever a frame's loss does not depend on the other frames of its batch (batch
    norm in eval mode; in training mode each microbatch is normalised with its own statistics,
    as in ghost batch norm). Batch-norm running statistics: every microbatch's moving-average
    update starts from the same running statistics r, and the step keeps their frame-weighted
    mean, `sum_i (W_i / W) (m r + (1 - m) s_i) = m r + (1 - m) sum_i (W_i / W) s_i`, i.e. one
    update per effective batch with the mean of the microbatches' statistics s_i. A microbatch
    of padding only (W_i = 0, statistics 0/0) contributes nothing.
    """

    def split(x):
        return jnp.swapaxes(x.reshape((x.shape[0] // k, k) + x.shape[1:]), 0, 1)

    total = jnp.sum(weight)

    def body(carry, xs):
        params, opt_state, loss, stats, grads = carry
        c, v, w, micro_key = xs
        (loss_i, stats_i), grads_i = _grads(
            graphdef, objective, augment, params, state.batch_stats, c, v, w, micro_key
        )
        w_i = jnp.sum(w)
        present = w_i > 0
        scale = jnp.where(present, jnp.maximum(w_i, 1.0) / jnp.maximum(total, 1.0), 0.0)
        share = jnp.where(present, w_i / jnp.maximum(total, 1e-30), 0.0)

        def add(acc, x, c):
            return acc + jnp.where(present, c * x, 0.0)

        grads_i = jax.tree.map(lambda g: jnp.where(present, scale * g, 0.0), grads_i)
        params, opt_state = _apply(tx, jax.tree.map(lambda g: k * g, grads_i), opt_state, params)
        carry = (
            params,
            opt_state,
            add(loss, loss_i, scale),
            jax.tree.map(lambda a, s: add(a, s, share), stats, stats_i),
            # Summed here as well for the step's grad_norm: MultiSteps empties its own
            # accumulator on the last microbatch.
            jax.tree.map(jnp.add, grads, grads_i),
        )
        return carry, None

    zeros = functools.partial(jax.tree.map, jnp.zeros_like)
    init = (state.params, state.opt_state, jnp.zeros((), jnp.float32),
            zeros(state.batch_stats), zeros(state.params))  # fmt: skip
    xs = (split(cube), split(velocity), split(weight), jax.random.split(key, k))
    # XLA:CPU runs a loop whose body holds the convolutions about 18x slower than the same
    # body unrolled (cpu preset, 4 microbatches of 8: 25.9 s against 1.4 s a step,
    # docs/training.md "Microbatches"), so on CPU the loop is unrolled. Unrolled, the
    # microbatches still run one after the other (each reads the parameters the previous
    # MultiSteps update returned), so one microbatch's activations are live at a time (XLA
    # temp buffers 190 MiB unrolled, 135 MiB looped, 438 MiB unsplit).
    unroll = jax.default_backend() == "cpu"
    (params, opt_state, loss, stats, grads), _ = jax.lax.scan(body, init, xs, unroll=unroll)
    return loss, stats, grads, params, opt_state


def train_step_fn(
    graphdef: nnx.GraphDef,
    tx: optax.GradientTransformation,
    objective: Objective,
    augment: tuple[str, ...],
    microbatches: int,
    state: TrainState,
    cube: jax.Array,
    velocity: jax.Array,
    weight: jax.Array,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One Adam step on the weighted mean loss; batch norm in training mode.

    The static arguments after the graphdef come from `train_step_args(config)`.

    Returns the new state and {"loss", "grad_norm"} (loss before the update).
    """
    rng, key = jax.random.split(jax.random.wrap_key_data(state.rng, impl=DROPOUT_PRNG_IMPL))
    if microbatches == 1:
        (loss, stats), grads = _grads(
            graphdef, objective, augment, state.params, state.batch_stats, cube, velocity,
            weight, key,
        )  # fmt: skip
        params, opt_state = _apply(tx, grads, state.opt_state, state.params)
    else:
        loss, stats, grads, params, opt_state = _accumulated_step(
            graphdef, tx, objective, augment, microbatches, state, cube, velocity, weight, key
        )
    new_state = TrainState(params, stats, opt_state, jax.random.key_data(rng), state.step + 1)
    return new_state, {"loss": loss, "grad_norm": optax.tree.norm(grads)}


def eval_step_fn(
    graphdef: nnx.GraphDef,
    objective: Objective,
    params,
    batch_stats,
    cube: jax.Array,
    velocity: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per-frame loss (the NLL and regulariser), mean and L with batch norm in eval mode."""
    model = nnx.merge(graphdef, params, batch_stats)
    mean, chol = model(cube, train=False)
    per_frame = gaussian_nll(
        mean, chol, velocity, lambda1=objective.lambda1, eps=objective.regulariser_eps
    )
    return per_frame, mean, chol


train_step = jax.jit(train_step_fn, static_argnums=(0, 1, 2, 3, 4), donate_argnums=(5,))
eval_step = jax.jit(eval_step_fn, static_argnums=(0, 1))
