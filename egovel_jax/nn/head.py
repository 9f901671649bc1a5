"""Cholesky covariance head: 6 reals -> L -> Sigma = L L^T (docs/design.md §6, paper III-A.3).

Raw layout of the 6 numbers: `[d_x, d_y, d_z, u_yx, u_zx, u_zy]` (three diagonal, then the
strictly-lower entries row by row).

`L = diag(l) U` with `l_i = softplus(d_i) + diag_eps` (the positive diagonal of L) and U unit
lower-triangular with `U_ij = b tanh(u_ij / b)`, b = `offdiag_bound`. So L is lower-triangular
with diagonal `softplus + eps` as in the paper, and its off-diagonal entries are expressed relative
to their row's diagonal and bounded. Why: Sigma = D (U U^T) D with cond(U U^T) bounded by a
constant of b alone, so Sigma stays symmetric positive definite *in floating point* for any head
output (1e6, -1e6, 0, ...), however wide the spread of the diagonal; free off-diagonals would let
Sigma become numerically singular (e.g. diag 1e-3 next to an off-diagonal 1e6). The price is a cap
on the correlation between axes, |rho_yx| <= b / sqrt(1 + b^2) (0.98 for b = 5).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

RAW_COVARIANCE_SIZE = 6


def cholesky_from_raw(
    raw: jax.Array, *, diag_eps: float = 1e-3, offdiag_bound: float = 5.0
) -> jax.Array:
    """Lower-triangular L with positive diagonal from the head's 6 raw outputs.

    Args:
        raw: (..., 6) real, layout `[d_x, d_y, d_z, u_yx, u_zx, u_zy]`.
        diag_eps: floor of L's diagonal (normalised velocity units).
        offdiag_bound: b, the bound on `|L_ij / L_ii|`.

    Returns:
        (..., 3, 3) L.
    """
    if raw.shape[-1] != RAW_COVARIANCE_SIZE:
        raise ValueError(f"raw covariance output must have last axis 6, got shape {raw.shape}")
    diag = jax.nn.softplus(raw[..., :3]) + diag_eps
    off = offdiag_bound * jnp.tanh(raw[..., 3:] / offdiag_bound)
    zero = jnp.zeros_like(diag[..., 0])
    one = jnp.ones_like(diag[..., 0])
    unit_lower = jnp.stack(
        [
            jnp.stack([one, zero, zero], axis=-1),
            jnp.stack([off[..., 0], one, zero], axis=-1),
            jnp.stack([off[..., 1], off[..., 2], one], axis=-1),
        ],
        axis=-2,
    )
    return diag[..., :, None] * unit_lower


def covariance_from_cholesky(chol: jax.Array) -> jax.Array:
    """Sigma = L L^T, symmetrised so it is exactly symmetric after rounding; (..., 3, 3)."""
    sigma = jnp.einsum("...ik,...jk->...ij", chol, chol)
    return 0.5 * (sigma + jnp.swapaxes(sigma, -1, -2))


def denormalise_cholesky(chol: jax.Array, velocity_span: jax.Array) -> jax.Array:
    """L in physical units: with v = span * v_n + min, Sigma = D Sigma_n D, so L_phys = D L_n.

    D = diag(span) is positive, so D L_n is again lower-triangular with a positive diagonal.
    """
    span = jnp.asarray(velocity_span, dtype=chol.dtype)
    return jnp.reshape(span, (1,) * (chol.ndim - 2) + (3, 1)) * chol
