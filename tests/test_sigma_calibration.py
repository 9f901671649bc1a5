"""Sigma calibrated through the filter (`egovel_jax.sigma_calibration`): the map's algebra, its
gradient through `run_filter` against finite differences, and recovery of a known
miscalibration from the filter's likelihood alone."""

from __future__ import annotations

import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egovel_jax import sigma_calibration as sc
from egovel_jax.fusion import FuseConfig, filter_problem
from egovel_jax.sim import SimConfig
from egovel_jax.sim.generate import SequenceSimulator


def _sequence(seed: int, duration: float):
    sim = SequenceSimulator("outdoors_run0", SimConfig(duration=duration, seed=seed))
    imu, _ = sim.imu()
    gt, _, _ = sim.groundtruth()
    truth = sim.radar_kinematics(sim.radar_times)
    v = (truth.R_world_sensor.transpose(0, 2, 1) @ truth.velocity[..., None])[..., 0]
    seq = types.SimpleNamespace(name="outdoors_run0", calib=sim.calib, imu=imu, groundtruth=gt,
                                radar_timestamps=sim.t0 + sim.radar_times,
                                path=Path("/nonexistent"))  # fmt: skip
    return seq, v


def _problem(true_sigma, claimed_sigma, seeds=(1, 2), duration=12.0):
    """Sources with errors of std `true_sigma` (per axis) claiming `claimed_sigma`."""
    cfg = FuseConfig(init="groundtruth", robust=False)
    inputs, inits, params = [], [], None
    for seed in seeds:
        seq, v = _sequence(seed, duration)
        rng = np.random.default_rng(seed)
        z = v + rng.normal(size=v.shape) * np.asarray(true_sigma)
        cov = np.broadcast_to(np.diag(np.square(claimed_sigma)), (v.shape[0], 3, 3)).copy()
        p = filter_problem(seq, z, cov, cfg)
        inputs.append(p.inputs)
        inits.append(p.init)
        params = p.params._replace(network_cov_scale=p.params.network_cov_scale * 0 + 1.0)
    return sc.stack_problem(inputs, inits, params)


def test_identity_map_and_closed_form(rng):
    a = rng.normal(size=(5, 3, 3))
    cov = jnp.asarray(a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3), jnp.float32)
    ident = sc.SigmaMap.identity(floor=1e-6)
    np.testing.assert_allclose(sc.apply_map(ident, cov), cov, rtol=1e-4, atol=1e-6)
    m = sc.SigmaMap(jnp.log(jnp.array([4.0, 1.0, 9.0])), jnp.log(jnp.array([0.1, 0.2, 0.3])),
                    jnp.array([1.0, 0.5, 2.0]))  # fmt: skip
    got = np.asarray(sc.apply_map(m, cov), np.float64)
    c = np.asarray(cov, np.float64)
    s = np.sqrt(np.diagonal(c, axis1=1, axis2=2))
    new = np.array([2.0, 1.0, 3.0]) * s ** np.array([1.0, 0.5, 2.0])
    want = c / (s[:, :, None] * s[:, None, :]) * new[:, :, None] * new[:, None, :]
    want = want + np.diag([0.01, 0.04, 0.09])
    np.testing.assert_allclose(got, want, rtol=2e-4)
    assert np.all(np.linalg.eigvalsh(got) > 0)
    assert sc.SigmaMap.from_dict(m.to_dict())._asdict().keys() == m._asdict().keys()
    with pytest.raises(ValueError, match="three finite"):
        sc.SigmaMap.from_dict({**m.to_dict(), "power": [1.0, np.nan, 1.0]})


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_gradient_through_the_filter_matches_finite_differences(x64):
    problem = _problem([0.1, 0.1, 0.1], [0.05, 0.05, 0.05], seeds=(1,), duration=3.0)

    def to64(x):
        x = jnp.asarray(x)
        return x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x

    problem = jax.tree.map(to64, problem)
    m = sc.SigmaMap(jnp.array([0.3, -0.2, 0.1]), jnp.log(jnp.array([0.02, 0.03, 0.01])),
                    jnp.array([1.0, 1.1, 0.9]))  # fmt: skip
    grad = jax.grad(sc.negative_log_likelihood)(m, problem)
    flat, unravel = jax.flatten_util.ravel_pytree(m)
    g = jax.flatten_util.ravel_pytree(grad)[0]
    f = jax.jit(lambda x: sc.negative_log_likelihood(unravel(x), problem))
    h = 1e-5
    for i in range(flat.size):
        e = jnp.zeros_like(flat).at[i].set(h)
        fd = (f(flat + e) - f(flat - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=2e-4, atol=1e-7)


def test_fit_makes_an_overconfident_source_consistent_in_the_filter():
    """Errors of 0.12 m/s claimed as 0.03 (variance 16x too small) in x and y, honest in z.

    What the likelihood recovers is the R the *filter* needs: with the datasheet IMU model the
    prior H P H^T already explains part of each innovation, so the fitted sigma lands below the
    error's own 0.12 (measured 0.072-0.11 for x, y; the objective is flat between 0.06 and
    0.12 on these 120 frames). What must hold: the innovations become much more consistent
    (mean NIS towards 3 from far above), x and y grow by more than 2x, z stays near its honest
    value."""
    true_sigma, claimed = np.array([0.12, 0.12, 0.05]), np.array([0.03, 0.03, 0.05])
    problem = _problem(true_sigma, claimed)
    start = sc.SigmaMap.identity(floor=1e-3)
    # 40 Adam steps of 0.15 travel as far in log sigma as 120 of 0.05 (the fit keeps the best
    # map seen), at a third of the steps' time (the step compiles once either way).
    config = sc.FitConfig(steps=40, learning_rate=0.15, fit_power=False)
    fitted, history = sc.fit_sigma_map(problem, start, config)
    assert min(history) < history[0] - 0.5
    sigma_fit = np.sqrt(np.diagonal(np.asarray(sc.apply_map(
        fitted, jnp.asarray(np.diag(claimed**2), jnp.float32)))))  # fmt: skip
    assert np.all(sigma_fit[:2] > 2 * claimed[:2]) and abs(sigma_fit[2] - 0.05) < 0.02
    nis_before, nis_after = sc.filter_nis(start, problem), sc.filter_nis(fitted, problem)
    # Measured 8.55 -> 3.0-4.2 (3 is consistent): the likelihood's optimum also weighs log det S.
    assert nis_before > 6.0 and abs(nis_after - 3.0) < 0.5 * abs(nis_before - 3.0)
