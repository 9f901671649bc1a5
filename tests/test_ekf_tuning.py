"""Tuning by gradient through the filter: the gradient is right and fitting recovers the truth."""

from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egovel_jax import ekf
from egovel_jax.ekf.tuning import NoiseModel, batch_loss, fit

_COMPILER_OPTIONS = (
    {"compiler_options": ekf.CPU_COMPILER_OPTIONS} if jax.default_backend() == "cpu" else {}
)


def _sequence(rng, true_sigma, duration=6.0):
    """Constant-velocity straight motion, IMU level and noise-free, radar with true_sigma noise."""
    t_imu = np.arange(0.0, duration, 0.005)
    t_radar = np.arange(0.1, duration - 0.1, 0.2)
    v_W = np.array([1.0, 0.3, 0.0])
    gyro = np.zeros((t_imu.size, 3))
    accel = np.tile([0.0, 0.0, 9.81], (t_imu.size, 1))
    z = v_W + true_sigma * rng.normal(size=(t_radar.size, 3))
    inputs = ekf.make_filter_inputs(
        t_imu, gyro, accel, t_radar, z, np.tile(np.eye(3) * 0.01, (t_radar.size, 1, 1))
    )
    init = ekf.init_from_groundtruth(np.array([0.0, 0.0, 0.0, 1.0]), v_W + 0.2)
    return inputs, init, np.tile(v_W, (t_radar.size, 1))


def _stack(rng, n, true_sigma):
    seqs = [_sequence(rng, true_sigma, duration=3.0 + 0.5 * i) for i in range(n)]
    inputs = ekf.stack_filter_inputs([s[0] for s in seqs])
    init = jax.tree.map(lambda *x: jnp.stack(x), *[s[1] for s in seqs])
    n_max = inputs.radar_timestamps.shape[1]
    truth = np.stack(
        [np.pad(s[2], ((0, n_max - s[2].shape[0]), (0, 0)), constant_values=np.nan) for s in seqs]
    )
    return inputs, init, truth


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_gradient_matches_finite_differences(x64, rng):
    inputs, init, truth = _stack(rng, 2, 0.05)
    base = ekf.make_params(measurement_covariance=0.2**2)
    noise = NoiseModel.from_params(base)
    # Compiling is nearly all of this test's time. One program per loss serves both sides: the
    # central differences read the loss value of the same value-and-gradient executable (the
    # primal output of its forward pass), compiled with the filter's CPU options as `fit` does.
    # XLA compiles outside the GIL, so the two programs compile side by side on two cores.
    value_and_grad = jax.jit(
        jax.value_and_grad(batch_loss), static_argnames="loss", **_COMPILER_OPTIONS
    )
    losses = ("velocity", "nll")
    lowered = [value_and_grad.lower(noise, base, inputs, init, truth, loss=x) for x in losses]
    with ThreadPoolExecutor(len(lowered)) as pool:
        compiled = list(pool.map(lambda program: program.compile(), lowered))
    for loss_value_and_grad in compiled:
        _, g = loss_value_and_grad(noise, base, inputs, init, truth)
        for field in ("log_measurement_sigma", "log_accel_noise_density"):
            h = 1e-5
            up = noise._replace(**{field: getattr(noise, field) + h})
            dn = noise._replace(**{field: getattr(noise, field) - h})
            fd = (
                loss_value_and_grad(up, base, inputs, init, truth)[0]
                - loss_value_and_grad(dn, base, inputs, init, truth)[0]
            ) / (2 * h)
            assert np.isfinite(float(getattr(g, field)))
            assert float(getattr(g, field)) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_nll_fit_recovers_the_measurement_noise(rng):
    true_sigma = 0.08
    inputs, init, truth = _stack(rng, 4, true_sigma)
    base = ekf.make_params(measurement_covariance=0.3**2)
    res = fit(
        base,
        inputs,
        init,
        truth,
        loss="nll",
        steps=40,
        learning_rate=0.1,
        trainable=("log_measurement_sigma",),
        progress=False,
    )
    assert res.history[-1] < res.history[0]
    learned = res.noise.describe()["measurement_sigma"]
    assert learned == pytest.approx(true_sigma, rel=0.2)  # maximum likelihood finds the truth
    # frozen fields did not move
    assert res.noise.log_gyro_noise_density == NoiseModel.from_params(base).log_gyro_noise_density
    with pytest.raises(ValueError, match="unknown fields"):
        fit(base, inputs, init, truth, trainable=("sigma",), progress=False)
