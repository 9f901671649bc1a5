"""Gaussian negative log-likelihood with full covariance, from the Cholesky factor (paper III-A.3).

Per frame, with residual r = v - mu and Sigma = L L^T:

    loss = 1/2 log|Sigma| + 1/2 r^T Sigma^{-1} r + lambda1 * mean_i 1 / (Sigma_ii + eps)

computed from L directly: `log|Sigma| = 2 sum_i log L_ii` and `r^T Sigma^{-1} r = |z|^2` with
`L z = r` solved by forward substitution, so Sigma is never inverted. The constant
`3/2 log(2 pi)` of the Gaussian log-density is dropped (as in the paper), so
`nll = -log N(v; mu, Sigma) - 3/2 log(2 pi)`.

The regulariser penalises over-confident (small) variances: at the optimum of a frame's variance
along one axis, sigma^2 = r^2 + 2 lambda1, so lambda1 acts as a soft variance floor.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def forward_substitution(chol: jax.Array, rhs: jax.Array) -> jax.Array:
    """Solve `L z = r` for lower-triangular 3x3 L; (..., 3, 3), (..., 3) -> (..., 3).

    Written out for the 3x3 case: a batched `triangular_solve` on a 3x3 system spends more in
    dispatch than in arithmetic, and this form is transparent to autodiff.
    """
    z0 = rhs[..., 0] / chol[..., 0, 0]
    z1 = (rhs[..., 1] - chol[..., 1, 0] * z0) / chol[..., 1, 1]
    z2 = (rhs[..., 2] - chol[..., 2, 0] * z0 - chol[..., 2, 1] * z1) / chol[..., 2, 2]
    return jnp.stack([z0, z1, z2], axis=-1)


class NllTerms(NamedTuple):
    """Per-frame pieces of the loss, each (...,)."""

    half_logdet: jax.Array  # 1/2 log|Sigma|
    half_mahalanobis: jax.Array  # 1/2 r^T Sigma^-1 r
    regulariser: jax.Array  # lambda1 * mean_i 1/(Sigma_ii + eps)

    @property
    def total(self) -> jax.Array:
        return self.half_logdet + self.half_mahalanobis + self.regulariser


def gaussian_nll_terms(
    mean: jax.Array,
    chol: jax.Array,
    target: jax.Array,
    *,
    lambda1: float,
    eps: float = 1e-6,
) -> NllTerms:
    """The three terms of the loss for each frame (see the module docstring).

    Args:
        mean: (..., 3) predicted velocity.
        chol: (..., 3, 3) lower-triangular L with positive diagonal, Sigma = L L^T.
        target: (..., 3) true velocity (same units as mean).
        lambda1: weight of the variance regulariser.
        eps: added to Sigma's diagonal in the regulariser.
    """
    residual = target - mean
    z = forward_substitution(chol, residual)
    diag_l = jnp.diagonal(chol, axis1=-2, axis2=-1)
    half_logdet = jnp.sum(jnp.log(diag_l), axis=-1)
    half_mahalanobis = 0.5 * jnp.sum(jnp.square(z), axis=-1)
    sigma_diag = jnp.sum(jnp.square(chol), axis=-1)  # Sigma_ii = sum_k L_ik^2
    regulariser = lambda1 * jnp.mean(1.0 / (sigma_diag + eps), axis=-1)
    return NllTerms(half_logdet, half_mahalanobis, regulariser)


def gaussian_nll(
    mean: jax.Array,
    chol: jax.Array,
    target: jax.Array,
    *,
    lambda1: float,
    eps: float = 1e-6,
) -> jax.Array:
    """Per-frame loss `1/2 log|Sigma| + 1/2 r^T Sigma^-1 r + lambda1 mean_i 1/(Sigma_ii + eps)`."""
    return gaussian_nll_terms(mean, chol, target, lambda1=lambda1, eps=eps).total


def beta_nll(
    mean: jax.Array,
    chol: jax.Array,
    target: jax.Array,
    *,
    beta: float,
    lambda1: float,
    eps: float = 1e-6,
) -> jax.Array:
    """beta-NLL (Seitzer et al., ICLR 2022) for a full covariance: `sg(|Sigma|^(beta / 3)) * NLL`.

    The NLL's gradient on the mean is `Sigma^-1 r`: frames the network is unsure of barely
    train the mean, and the NLL can settle at a large Sigma with a poor mean. Weighting each
    frame by its (stopped) geometric-mean variance to the power beta interpolates between the
    NLL (beta = 0) and, for an isotropic Sigma, a mean gradient equal to the squared error's
    (beta = 1). The paper's loss is beta = 0.
    """
    nll = gaussian_nll(mean, chol, target, lambda1=lambda1, eps=eps)
    if beta == 0.0:
        return nll
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    return jax.lax.stop_gradient(jnp.exp(beta * log_det / 3.0)) * nll


def weighted_mean(values: jax.Array, weight: jax.Array) -> jax.Array:
    """`sum w v / sum w` over the batch: padded frames of a short final batch carry w = 0."""
    weight = weight.astype(values.dtype)
    return jnp.sum(weight * values) / jnp.maximum(jnp.sum(weight), 1.0)
