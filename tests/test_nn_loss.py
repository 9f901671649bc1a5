"""Cholesky head and Gaussian NLL (paper III-A.3): scipy reference, gradients, SPD extremes."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.stats
from jax.test_util import check_grads

from egovel_jax.dataset import NormStats
from egovel_jax.nn.head import cholesky_from_raw, covariance_from_cholesky, denormalise_cholesky
from egovel_jax.nn.loss import beta_nll, forward_substitution, gaussian_nll, gaussian_nll_terms


def test_cholesky_structure(rng):
    raw = jnp.asarray(rng.standard_normal((5, 6)))
    chol = np.asarray(cholesky_from_raw(raw, diag_eps=1e-3, offdiag_bound=5.0))
    assert chol.shape == (5, 3, 3)
    np.testing.assert_array_equal(np.triu(chol, 1), 0)
    diag = np.diagonal(chol, axis1=1, axis2=2)
    np.testing.assert_allclose(diag, np.log1p(np.exp(np.asarray(raw[:, :3]))) + 1e-3, rtol=1e-6)
    np.testing.assert_allclose(
        chol[:, 1, 0] / diag[:, 1], 5 * np.tanh(np.asarray(raw[:, 3]) / 5), rtol=1e-5
    )


def test_sigma_spd_for_extreme_head_outputs():
    """Every combination of {1e6, -1e6, 0} in the 6 raw outputs gives a finite SPD Sigma."""
    raw = np.array(list(itertools.product([1e6, -1e6, 0.0], repeat=6)), np.float32)
    chol = cholesky_from_raw(jnp.asarray(raw))
    sigma = np.asarray(covariance_from_cholesky(chol))
    assert sigma.dtype == np.float32 and np.all(np.isfinite(sigma))
    np.testing.assert_array_equal(sigma, np.swapaxes(sigma, 1, 2))
    sigma64 = sigma.astype(np.float64)
    # Positive definite as stored (float32 rounding included): Cholesky succeeds for every one,
    # and the smallest eigenvalue of the diagonally scaled matrix is bounded away from zero.
    for s in sigma64:
        np.linalg.cholesky(s)
    d = np.sqrt(np.diagonal(sigma64, axis1=1, axis2=2))
    corr = sigma64 / (d[:, :, None] * d[:, None, :])
    assert np.linalg.eigvalsh(corr).min() > 1e-4
    # And the loss on them is finite, as is its gradient.
    target = jnp.zeros((raw.shape[0], 3), jnp.float32)

    def loss(r):
        return gaussian_nll(target, cholesky_from_raw(r), target + 0.1, lambda1=1e-3)

    values, grads = jax.jit(lambda r: (loss(r), jax.grad(lambda q: loss(q).sum())(r)))(raw)
    assert np.all(np.isfinite(np.asarray(values))) and np.all(np.isfinite(np.asarray(grads)))


def test_forward_substitution_matches_scipy(rng):
    chol = np.tril(rng.standard_normal((4, 3, 3))) + 3 * np.eye(3)
    rhs = rng.standard_normal((4, 3))
    z = np.asarray(forward_substitution(jnp.asarray(chol), jnp.asarray(rhs)))
    for i in range(4):
        np.testing.assert_allclose(
            z[i], scipy.linalg.solve_triangular(chol[i], rhs[i], lower=True), rtol=1e-5
        )


def test_loss_equals_scipy_logpdf_plus_regulariser(rng, x64):
    """nll = -logpdf(v; mu, Sigma) - 3/2 log(2 pi) + lambda1 mean_i 1/(Sigma_ii + eps).

    The Gaussian normalising constant 3/2 log(2 pi) is dropped in the loss (as in the paper).
    """
    n, lam, eps = 32, 0.05, 1e-6
    raw = rng.standard_normal((n, 6)) * 2.0
    mean = rng.standard_normal((n, 3))
    target = rng.standard_normal((n, 3)) * 1.5
    chol = cholesky_from_raw(jnp.asarray(raw))
    terms = gaussian_nll_terms(jnp.asarray(mean), chol, jnp.asarray(target), lambda1=lam, eps=eps)
    total = np.asarray(
        gaussian_nll(jnp.asarray(mean), chol, jnp.asarray(target), lambda1=lam, eps=eps)
    )
    sigma = np.asarray(chol) @ np.swapaxes(np.asarray(chol), 1, 2)
    for i in range(n):
        logpdf = scipy.stats.multivariate_normal.logpdf(target[i], mean[i], sigma[i])
        reg = lam * np.mean(1.0 / (np.diag(sigma[i]) + eps))
        np.testing.assert_allclose(total[i], -logpdf - 1.5 * math.log(2 * math.pi) + reg, rtol=1e-8)
        np.testing.assert_allclose(float(terms.regulariser[i]), reg, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(terms.total), total, rtol=1e-14)


def test_loss_gradients_check_grads(rng, x64):
    raw = jnp.asarray(rng.standard_normal((4, 6)))
    mean = jnp.asarray(rng.standard_normal((4, 3)))
    target = jnp.asarray(rng.standard_normal((4, 3)))

    def loss(raw, mean, target):
        return gaussian_nll(mean, cholesky_from_raw(raw), target, lambda1=0.1).sum()

    check_grads(jax.jit(loss), (raw, mean, target), order=1, modes=("fwd", "rev"), eps=1e-5)


@pytest.mark.parametrize("batched", [False, True])
def test_denormalised_covariance_matches_normstats(rng, batched):
    norm = NormStats(
        cube_scale=np.ones(4, np.float32),
        velocity_min=np.array([-3.0, -1.0, -0.5], np.float32),
        velocity_max=np.array([4.0, 1.0, 0.25], np.float32),
    )
    raw = rng.standard_normal((7, 6) if batched else (6,)).astype(np.float32)
    chol_n = cholesky_from_raw(jnp.asarray(raw))
    sigma_n = np.asarray(covariance_from_cholesky(chol_n))
    chol_phys = denormalise_cholesky(chol_n, jnp.asarray(norm.velocity_span))
    np.testing.assert_allclose(
        np.asarray(covariance_from_cholesky(chol_phys)),
        norm.denormalise_covariance(sigma_n),
        rtol=1e-5,
    )
    # L_phys stays a valid Cholesky factor: lower-triangular, positive diagonal.
    chol_phys = np.asarray(chol_phys)
    np.testing.assert_array_equal(np.triu(chol_phys, 1), 0)
    assert np.all(np.diagonal(chol_phys, axis1=-2, axis2=-1) > 0)


def test_physical_nll_is_normalised_nll_plus_log_jacobian(rng, x64):
    """Min-max normalisation is affine: NLL_phys = NLL_norm + sum log(span) (lambda1 = 0)."""
    span = np.array([7.0, 2.0, 0.75])
    vmin = np.array([-3.0, -1.0, -0.5])
    chol_n = cholesky_from_raw(jnp.asarray(rng.standard_normal((5, 6))))
    mean_n, target_n = rng.uniform(size=(5, 3)), rng.uniform(size=(5, 3))
    nll_n = np.asarray(
        gaussian_nll(jnp.asarray(mean_n), chol_n, jnp.asarray(target_n), lambda1=0.0)
    )
    chol_p = denormalise_cholesky(chol_n, jnp.asarray(span))
    nll_p = np.asarray(
        gaussian_nll(
            jnp.asarray(mean_n * span + vmin),
            chol_p,
            jnp.asarray(target_n * span + vmin),
            lambda1=0.0,
        )
    )
    np.testing.assert_allclose(nll_p, nll_n + np.log(span).sum(), rtol=1e-12)


def test_beta_nll_is_the_nll_at_zero_and_weights_frames_by_their_variance(rng, x64):
    mean = jnp.asarray(rng.normal(size=(4, 3)))
    target = jnp.asarray(rng.normal(size=(4, 3)))
    chol = cholesky_from_raw(jnp.asarray(rng.normal(size=(4, 6))))
    nll = gaussian_nll(mean, chol, target, lambda1=1e-3)
    np.testing.assert_allclose(beta_nll(mean, chol, target, beta=0.0, lambda1=1e-3), nll)
    det = np.linalg.det(np.asarray(covariance_from_cholesky(chol)))
    np.testing.assert_allclose(
        beta_nll(mean, chol, target, beta=0.7, lambda1=1e-3), det ** (0.7 / 3) * nll, rtol=1e-10
    )


@pytest.mark.parametrize("sigma", [0.01, 1.0, 30.0])
def test_beta_one_gives_the_mean_the_squared_error_gradient(rng, x64, sigma):
    """For Sigma = sigma^2 I: d/dmu [sg(sigma^2) NLL] = -(v - mu), whatever sigma (Seitzer et
    al.'s motivation); the NLL's own gradient is that divided by sigma^2."""
    mean = jnp.asarray(rng.normal(size=(3,)))
    target = jnp.asarray(rng.normal(size=(3,)))
    chol = sigma * jnp.eye(3)
    g = jax.grad(lambda m: beta_nll(m, chol, target, beta=1.0, lambda1=0.0))(mean)
    np.testing.assert_allclose(g, -(target - mean), rtol=1e-10)
    g0 = jax.grad(lambda m: beta_nll(m, chol, target, beta=0.0, lambda1=0.0))(mean)
    np.testing.assert_allclose(g0, -(target - mean) / sigma**2, rtol=1e-10)
