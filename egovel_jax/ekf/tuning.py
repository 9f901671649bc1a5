"""Learning the filter's noise model by gradient descent through `run_filter` (issue 5).

The filter is a pure function of its parameters, so a loss on its outputs can be differentiated
end to end with `jax.grad` and minimised with optax. What is learned is a `NoiseModel` of log
standard-deviation-like scalars (log keeps every density positive without constraints):

- the four IMU densities (gyro and accelerometer white noise, their bias random walks);
- the fixed measurement sigma of the `ekf_vm` mode, `R = sigma^2 I`;
- the scale s of the network covariance in the `ekf_vm_sigma` mode, `R_k = s Sigma_k`.

Losses (`loss=`):
- "velocity": mean squared error of the filter's radar-frame velocity at the radar stamps
  against ground truth (supervised; needs truth);
- "nll": the negative innovation log-likelihood per applied update (self-supervised; needs no
  truth, the classical maximum-likelihood tuning of a Kalman filter).

Several sequences are fitted together: stack them with `stack_filter_inputs` and the loss is
`jax.vmap`-ed over the leading axis (padded IMU samples and radar frames are masked).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from egovel_jax.ekf.filter import CPU_COMPILER_OPTIONS, FilterInit, FilterParams, run_filter
from egovel_jax.ekf.inputs import FilterInputs


class NoiseModel(NamedTuple):
    """Log-parameters learned by `fit` (natural logs of the SI values)."""

    log_gyro_noise_density: Array
    log_accel_noise_density: Array
    log_gyro_bias_random_walk: Array
    log_accel_bias_random_walk: Array
    log_measurement_sigma: Array
    log_network_cov_scale: Array

    @classmethod
    def from_params(cls, params: FilterParams) -> NoiseModel:
        dtype = params.gyro_noise_density.dtype
        r = jnp.sqrt(jnp.trace(params.measurement_covariance) / 3.0)
        return cls(
            *(
                jnp.log(jnp.mean(x)).astype(dtype)
                for x in (
                    params.gyro_noise_density,
                    params.accel_noise_density,
                    params.gyro_bias_random_walk,
                    params.accel_bias_random_walk,
                    r,
                    params.network_cov_scale,
                )
            )
        )

    def apply(self, params: FilterParams) -> FilterParams:
        """`params` with these noise values (scalars broadcast over the three axes)."""
        ones = jnp.ones((3,), params.gyro_noise_density.dtype)
        eye = jnp.eye(3, dtype=params.measurement_covariance.dtype)
        return params._replace(
            gyro_noise_density=jnp.exp(self.log_gyro_noise_density) * ones,
            accel_noise_density=jnp.exp(self.log_accel_noise_density) * ones,
            gyro_bias_random_walk=jnp.exp(self.log_gyro_bias_random_walk) * ones,
            accel_bias_random_walk=jnp.exp(self.log_accel_bias_random_walk) * ones,
            measurement_covariance=jnp.exp(2.0 * self.log_measurement_sigma) * eye,
            network_cov_scale=jnp.exp(self.log_network_cov_scale),
        )

    def describe(self) -> dict[str, float]:
        return {k.removeprefix("log_"): float(np.exp(v)) for k, v in self._asdict().items()}


def _one_sequence_loss(
    noise: NoiseModel,
    base: FilterParams,
    inputs: FilterInputs,
    init: FilterInit,
    truth: Array,
    loss: str,
    update: str = "ekf",
) -> tuple[Array, Array]:
    """(sum of the per-frame loss, number of frames it is over) for one sequence."""
    out = run_filter(noise.apply(base), inputs, init, update=update)
    if loss == "velocity":
        ok = jnp.all(jnp.isfinite(truth), axis=-1) & inputs.radar_valid
        err = jnp.where(ok[:, None], out.radar_velocity - jnp.where(ok[:, None], truth, 0.0), 0.0)
        return jnp.sum(err * err) / 3.0, jnp.sum(ok)
    if loss == "nll":
        return -out.log_likelihood, jnp.sum(out.radar_applied)
    raise ValueError(f"loss: expected 'velocity' or 'nll', found {loss!r}")


def batch_loss(
    noise: NoiseModel,
    base: FilterParams,
    inputs: FilterInputs,
    init: FilterInit,
    truth: Array,
    loss: str = "velocity",
    update: str = "ekf",
) -> Array:
    """Mean per-frame loss over a stack of sequences (leading axis), `jax.vmap` inside.

    `update` is the filter's radar update (`run_filter(..., update=...)`), static.
    """
    total, count = jax.vmap(_one_sequence_loss, in_axes=(None, None, 0, 0, 0, None, None))(
        noise, base, inputs, init, truth, loss, update
    )
    return jnp.sum(total) / jnp.maximum(jnp.sum(count), 1).astype(total.dtype)


def _compiler_options() -> dict:
    return {"compiler_options": CPU_COMPILER_OPTIONS} if jax.default_backend() == "cpu" else {}


class FitResult(NamedTuple):
    noise: NoiseModel
    params: FilterParams
    history: list  # loss per step


def fit(
    base: FilterParams,
    inputs: FilterInputs,
    init: FilterInit,
    truth,
    *,
    loss: str = "velocity",
    steps: int = 50,
    learning_rate: float = 0.05,
    trainable: tuple[str, ...] | None = None,
    progress: bool = True,
    update: str = "ekf",
) -> FitResult:
    """Minimise `batch_loss` over the noise model with Adam.

    Args:
        base: starting FilterParams (extrinsics, gravity, gate and the mode weight are kept).
        inputs, init, truth: stacked over sequences (`stack_filter_inputs`; init fields and
            truth (S, N, 3) with NaN rows where there is no truth).
        loss: "velocity" or "nll" (module docstring).
        steps, learning_rate: Adam on the log-parameters.
        trainable: NoiseModel field names to learn (default: all); the others stay fixed.
        update: the filter's radar update, "ekf" (default), "iekf" or "ukf".
    """
    from tqdm.auto import tqdm

    noise = NoiseModel.from_params(base)
    names = NoiseModel._fields if trainable is None else tuple(trainable)
    unknown = set(names) - set(NoiseModel._fields)
    if unknown:
        raise ValueError(
            f"trainable: unknown fields {sorted(unknown)}; expected some of {NoiseModel._fields}"
        )
    mask = NoiseModel(*(n in names for n in NoiseModel._fields))
    truth = jnp.asarray(truth, base.gyro_noise_density.dtype)
    value_and_grad = jax.jit(
        jax.value_and_grad(batch_loss), static_argnames=("loss", "update"), **_compiler_options()
    )
    opt = optax.adam(learning_rate)  # a zero gradient gives Adam a zero step: frozen fields stay
    state = opt.init(noise)
    history = []
    for _ in tqdm(range(steps), desc=f"tuning ({loss})", disable=not progress):
        value, grad = value_and_grad(noise, base, inputs, init, truth, loss=loss, update=update)
        grad = NoiseModel(
            *(g if keep else jnp.zeros_like(g) for g, keep in zip(grad, mask, strict=True))
        )
        if not np.isfinite(float(value)):
            raise FloatingPointError(f"tuning loss became {float(value)}; lower learning_rate")
        with jax.numpy_dtype_promotion("standard"):  # optax's bias correction mixes dtypes
            updates, state = opt.update(grad, state, noise)
            noise = optax.apply_updates(noise, updates)
        history.append(float(value))
    return FitResult(noise, noise.apply(base), history)
