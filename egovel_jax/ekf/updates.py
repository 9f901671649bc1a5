"""The filter's radar update: EKF, iterated EKF or unscented, with one masked, robust wrapper.

Paper: Rai et al., arXiv 2506.14294, Sec. III-B and Algorithm 1 (the EKF update); its Sec. VI
names the unscented filter as the next one to try. `run_filter(..., update=...)` picks one:

- "ekf": the paper's update, linearised at the prior: H = dh/dx at x^-, S = H P H^T + R,
  K = P H^T S^-1, dx = K y, Joseph form P+ = (I - K H) P (I - K H)^T + K R K^T.
- "iekf": the iterated EKF (Gauss-Newton on the error state, in the chart of x^-): dx_0 = 0 and
  dx_{i+1} = K_i (z - h(x^- (+) dx_i) + H_i dx_i), H_i = d h(x^- (+) dx) / d dx at dx_i,
  K_i = P H_i^T (H_i P H_i^T + R)^-1, for `iekf_iterations` steps; P+ is the Joseph form
  with the last K_i, H_i. One iteration is the EKF update (bit-identical).
- "ukf": the unscented transform of the 12-dim error state (Julier and Uhlmann; van der
  Merwe's scaled sigma points): n = 12, lambda = alpha^2 (n + kappa) - n, sigma points
  dx_0 = 0, dx_{+-i} = +-(sqrt((n + lambda) P))_i (columns of the Cholesky factor), each
  retracted onto the nominal state and mapped through h; weights Wm_0 = lambda / (n + lambda),
  Wc_0 = Wm_0 + 1 - alpha^2 + beta, Wm_i = Wc_i = 1 / (2 (n + lambda)). Then
  z^ = sum Wm_i h_i, P_zz = sum Wc_i (h_i - z^)(h_i - z^)^T, P_xz = sum Wc_i dx_i (h_i - z^)^T,
  S = P_zz + R, K = P_xz S^-1, dx = K y, P+ = P - K S K^T. Defaults (`UKF_ALPHA`): alpha =
  0.3, beta = 2 (Gaussian prior), kappa = 0; see there for why.

All three share the rest (`radar_update`): the frame's noise R_k (fixed or network covariance,
times the per-axis noise scale), the chi-square gate on the NIS of the prior innovation, the
robust rules of `egovel_jax.ekf.robust` (their per-axis factors scale R; y and S come from the
chosen update), the error reset q <- Exp(dtheta) (x) q, P <- G P G^T, and the masking that keeps
NaNs out of outputs and gradients. The posterior velocity's covariance `velocity_cov` is
H+ P+ H+^T, linearised at the posterior, for all three.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from egovel_jax.ekf.linalg import mm as _mm
from egovel_jax.ekf.linalg import mv as _mv
from egovel_jax.ekf.linalg import spd3_inverse as _spd3_inverse
from egovel_jax.ekf.linalg import sym as _sym
from egovel_jax.ekf.linalg import transpose as _t
from egovel_jax.ekf.model import (
    ERROR_STATE_DIM,
    NavState,
    inject_error,
    measurement_and_jacobian,
    measurement_covariance,
    measurement_in_chart,
    reset_covariance,
)
from egovel_jax.ekf.params import FilterParams
from egovel_jax.ekf.robust import (
    SourceState,
    fade_covariance,
    fading_factors,
    robust_factors,
    update_source,
    usable_axes,
    with_residual,
)

__all__ = [
    "UPDATES",
    "UKF_ALPHA",
    "UpdateConfig",
    "UpdateInfo",
    "update_config",
    "unscented_weights",
    "radar_update",
]

#: The updates `run_filter(..., update=...)` offers.
UPDATES = ("ekf", "iekf", "ukf")

#: Default spread of the sigma points: sqrt(n + lambda) = alpha sqrt(12) = 1.04, i.e. about one
#: prior standard deviation from the mean. Measured with the NumPy reference on 6 s simulated
#: sequences (4 seeds) started with a tilt error: alpha = 1 (points at 3.5 sigma, 80 deg of
#: tilt for a 0.4 rad prior, where h has little to do with its shape near the mean) lost track
#: at 0.3 rad (velocity RMSE 6.1 m/s, a third of the frames applied), alpha = 0.5 at 0.6 rad
#: (3.6 m/s); alpha = 0.3 kept 0.05 and 0.11 m/s, the EKF 0.05 m/s and, at 0.6 rad, nothing
#: (every frame gated). Much smaller alpha (1e-3, a common choice) puts Wm_0 near -1e6: z^ is
#: then a float32 cancellation. At alpha = 0.3 Wm_0 = -10.1, a loss of about one digit.
UKF_ALPHA = 0.3


class UpdateConfig(NamedTuple):
    """The update and its settings: static (Python values, part of the traced program)."""

    kind: str = "ekf"
    iekf_iterations: int = 3
    ukf_alpha: float = UKF_ALPHA
    ukf_beta: float = 2.0
    ukf_kappa: float = 0.0


def update_config(
    update: str = "ekf",
    *,
    iekf_iterations: int = 3,
    ukf_alpha: float = UKF_ALPHA,
    ukf_beta: float = 2.0,
    ukf_kappa: float = 0.0,
) -> UpdateConfig:
    """Check and bundle the update options of `run_filter` (module docstring).

    Raises:
        ValueError: an unknown update, iterations < 1, alpha <= 0, or n + lambda <= 0.
    """
    if update not in UPDATES:
        raise ValueError(f"update: expected one of {UPDATES}, found {update!r}")
    if isinstance(iekf_iterations, bool) or not isinstance(iekf_iterations, int):
        raise ValueError(f"iekf_iterations: expected an int, found {iekf_iterations!r}")
    if iekf_iterations < 1:
        raise ValueError(f"iekf_iterations: expected >= 1, found {iekf_iterations}")
    if not float(ukf_alpha) > 0:
        raise ValueError(f"ukf_alpha: expected > 0, found {ukf_alpha}")
    if not float(ukf_alpha) ** 2 * (ERROR_STATE_DIM + float(ukf_kappa)) > 0:
        raise ValueError(
            f"ukf_kappa: expected n + kappa > 0 (n = {ERROR_STATE_DIM}), found {ukf_kappa}"
        )
    return UpdateConfig(
        update, iekf_iterations, float(ukf_alpha), float(ukf_beta), float(ukf_kappa)
    )


class _Prior(NamedTuple):
    """The measurement's moments before the frame's noise: what every update hands on."""

    predicted: Array  # (3,) h(x^-), or the sigma-point mean z^
    cross_cov: Array  # (12, 3) P H^T, or P_xz
    meas_cov: Array  # (3, 3) H P H^T, or P_zz
    H: Array | None  # (3, 12) the Jacobian at x^- (linearised updates only)
    ok: Array  # () bool, the moments could be formed (the UKF needs a Cholesky factor of P)


def _linearised_prior(predicted, H, P) -> _Prior:
    """The prior of h(x^-) = `predicted` with H = dh/dx there (`measurement_and_jacobian`)."""
    PHt = _mm(P, _t(H))  # (12, 3)
    return _Prior(predicted, PHt, _sym(_mm(H, PHt)), H, jnp.ones((), bool))


def unscented_weights(alpha: float, beta: float, kappa: float, n: int = ERROR_STATE_DIM):
    """(Wm, Wc, n + lambda) of the scaled sigma points, as Python floats (module docstring)."""
    c = alpha * alpha * (n + kappa)  # n + lambda
    w0 = (c - n) / c
    wi = 0.5 / c
    wm = [w0] + [wi] * (2 * n)
    wc = [w0 + 1.0 - alpha * alpha + beta] + [wi] * (2 * n)
    return wm, wc, c


def _unscented_prior(params, state, P, gyro, config: UpdateConfig) -> _Prior:
    wm, wc, c = unscented_weights(config.ukf_alpha, config.ukf_beta, config.ukf_kappa)
    eye = jnp.eye(ERROR_STATE_DIM, dtype=P.dtype)
    cP = _sym(c * P)
    # A P that is not positive definite has no factor (NaN): test it off the gradient path,
    # then factor a safe matrix, so that neither branch of the `where` below sees a NaN.
    ok = jnp.all(jnp.isfinite(jnp.linalg.cholesky(jax.lax.stop_gradient(cP))))
    L = jnp.linalg.cholesky(jnp.where(ok, cP, eye))
    sigmas = jnp.concatenate([jnp.zeros_like(eye[:1]), _t(L), -_t(L)], axis=0)  # (2n+1, n)

    def h(dx):
        return measurement_and_jacobian(params, inject_error(state, dx), gyro)[0]

    z = jax.vmap(h)(sigmas)  # (2n+1, 3)
    wm, wc = jnp.asarray(wm, P.dtype), jnp.asarray(wc, P.dtype)
    z_hat = jnp.sum(wm[:, None] * z, axis=0)
    dz = z - z_hat[None, :]
    P_zz = jnp.sum(wc[:, None, None] * (dz[:, :, None] * dz[:, None, :]), axis=0)
    P_xz = jnp.sum(wc[:, None, None] * (sigmas[:, :, None] * dz[:, None, :]), axis=0)
    return _Prior(z_hat, P_xz, _sym(P_zz), None, ok)


def _joseph(P, PHt, K, H, R):
    """(I - K H) P (I - K H)^T + K R K^T with the products by (I - K H) as rank-3 corrections:
    A = (I - K H) P = P - K (P H^T)^T and A (I - K H)^T = A - (A H^T) K^T (no dense 12x12
    factor)."""
    A = P - _mm(K, _t(PHt))
    return A - _mm(_mm(A, _t(H)), _t(K)) + _mm(_mm(K, R), _t(K))


def _iterate(params, state, P, gyro, z, prior: _Prior, R, S_inv, iterations: int):
    """The iterated update: (dx, P+) after `iterations` Gauss-Newton steps (module docstring).

    The first step is the EKF's (its gain from the prior's S, already robust-weighted); each
    later one relinearises h in the chart of x^- at the current iterate, in closed form
    (`model.measurement_in_chart`; by `jax.jacfwd` the filter's gradient took a third longer).
    A step whose S is not positive definite keeps the previous iterate. The later steps are a
    `fori_loop` (a scan: reverse-differentiable), so the compiled program does not grow with
    `iterations`.
    """
    PHt = prior.cross_cov
    K = _mm(PHt, S_inv)
    dx = _mv(K, z - prior.predicted)

    def step(_, carry):
        dx, PHt, H, K = carry
        h_i, H_i = measurement_in_chart(params, state, gyro, dx)
        PHt_i = _mm(P, _t(H_i))
        S_i_inv, _, pd = _spd3_inverse(_sym(_mm(H_i, PHt_i) + R))
        K_i = _mm(PHt_i, S_i_inv)
        new = (_mv(K_i, z - h_i + _mv(H_i, dx)), PHt_i, H_i, K_i)
        return tuple(jnp.where(pd, a, b) for a, b in zip(new, carry, strict=True))

    dx, PHt, H, K = jax.lax.fori_loop(0, iterations - 1, step, (dx, PHt, prior.H, K))
    return dx, _joseph(P, PHt, K, H, R)


def _correct(params, state, P, gyro, z, prior: _Prior, y, R, S, S_inv, config: UpdateConfig):
    """dx and the posterior P (before the reset) of the chosen update."""
    if config.kind == "iekf":
        return _iterate(params, state, P, gyro, z, prior, R, S_inv, config.iekf_iterations)
    K = _mm(prior.cross_cov, S_inv)  # (12, 3)
    if config.kind == "ukf":
        return _mv(K, y), P - _mm(_mm(K, S), _t(K))
    return _mv(K, y), _joseph(P, prior.cross_cov, K, prior.H, R)


class UpdateInfo(NamedTuple):
    """Per-frame outputs of `radar_update` (the `radar_*` fields of `FilterOutputs`)."""

    predicted: Array
    innovation: Array
    innovation_cov: Array
    measurement_cov: Array
    nis: Array
    applied: Array
    gated: Array
    invalid: Array
    rejected: Array
    log_likelihood: Array
    velocity: Array
    velocity_cov: Array
    robust_weight: Array
    source: SourceState


def _frame_noise(params: FilterParams, frame, source: SourceState):
    """(z, valid, R_nom, R_k) of a frame: sanitised, R_k = D R_nom D, D = diag(sqrt(lambda))."""
    z, network_cov, valid, _ = frame
    alpha = params.network_cov_weight
    cov_finite = jnp.all(jnp.isfinite(network_cov))
    cov_safe = jnp.where(cov_finite, network_cov, jnp.eye(3, dtype=network_cov.dtype))
    valid = valid & jnp.all(jnp.isfinite(z)) & (cov_finite | (alpha == 0))
    R_nom = _sym(measurement_covariance(params, cov_safe))
    d = jnp.sqrt(source.noise_scale)
    return z, valid, R_nom, R_nom * (d[:, None] * d[None, :])


def radar_update(
    params: FilterParams,
    state: NavState,
    P: Array,
    source: SourceState,
    frame,
    config: UpdateConfig,
):
    """One masked update (gate, robust rules, chosen update, reset); (state, P, source, info).

    S = M + R_k with M the prior's H P H^T (or P_zz), NIS = y^T S^-1 y; a frame is gated when
    NIS > `gate_threshold`. Per axis, the Huber weight w_i = max(1, e_i / c), e_i = y_i^2 / S_ii,
    and a distrusted axis (`robust.update_source`) gets sigma x 1e3: the update then uses
    R = D' R_k D', D' = diag(sqrt(w_i) * (1 or 1e3)). A frame whose every axis is distrusted
    is "rejected" (not applied). Before all of it, a valid frame's P is faded along each
    trusted axis (`robust.fade_covariance`; alpha = 1, P unchanged, in the plain filter).
    """
    z, valid, R_nom, R_k = _frame_noise(params, frame, source)
    gyro = frame[3]
    # One h(x^-) and H for the fading and the linearised prior (the state is the same).
    predicted, H = measurement_and_jacobian(params, state, gyro)
    # The fading memory (`robust.fading_factors`) acts on a frame that can be used; P's growth
    # by it is kept, as dead reckoning's is, whether or not the frame is then applied.
    P = jnp.where(valid, fade_covariance(P, H, fading_factors(params, source)), P)
    if config.kind == "ukf":
        prior = _unscented_prior(params, state, P, gyro, config)
    else:
        prior = _linearised_prior(predicted, H, P)
    z = jnp.where(valid, z, prior.predicted)
    y = z - prior.predicted
    S = _sym(prior.meas_cov + R_k)
    S_inv, _, pd = _spd3_inverse(S)
    valid = valid & pd & prior.ok
    y = jnp.where(valid, y, jnp.zeros_like(y))
    nis = jnp.sum(y * _mv(S_inv, y))
    gated = valid & (nis > params.gate_threshold)
    use = valid & ~gated
    s_diag = jnp.diagonal(S)
    e = y * y / s_diag
    hph = jnp.diagonal(prior.meas_cov)
    source_new = update_source(params, source, y, e, s_diag, jnp.diagonal(R_nom), hph, use)
    trusted = usable_axes(source_new)
    weight, factor = robust_factors(params, e, trusted, use)
    R = R_k * (factor[:, None] * factor[None, :])
    S = _sym(prior.meas_cov + R)
    S_inv, logdet, pd_r = _spd3_inverse(S)
    applied = use & jnp.any(trusted) & pd_r
    dx, P_post = _correct(params, state, P, gyro, z, prior, y, R, S, S_inv, config)
    state_new, P_new = _apply(state, P, dx, P_post, applied)
    nis_r = jnp.sum(y * _mv(S_inv, y))
    log_lik = -0.5 * (nis_r + logdet + 3.0 * math.log(2.0 * math.pi))
    velocity, H_post = measurement_and_jacobian(params, state_new, gyro)
    velocity_cov = _sym(_mm(_mm(H_post, P_new), _t(H_post)))
    source_new = with_residual(source_new, z - velocity, jnp.diagonal(velocity_cov), use)
    info = UpdateInfo(
        predicted=prior.predicted,
        innovation=y,
        innovation_cov=S,
        measurement_cov=R,
        nis=nis,
        applied=applied,
        gated=gated,
        invalid=~valid,
        rejected=use & ~applied,
        log_likelihood=jnp.where(applied, log_lik, jnp.zeros_like(log_lik)),
        velocity=velocity,
        velocity_cov=velocity_cov,
        robust_weight=weight,
        source=source_new,
    )
    return state_new, P_new, source_new, info


def _apply(state: NavState, P: Array, dx: Array, P_post: Array, applied: Array):
    """The error reset of an applied frame, (state, P) unchanged otherwise."""
    dx = jnp.where(applied, dx, jnp.zeros((ERROR_STATE_DIM,), dtype=P.dtype))
    P_post = reset_covariance(_sym(P_post), dx[:3])
    # In float32 P's smallest eigenvalue (~1e-8 of its largest) is below rounding and a long
    # run can end an update slightly indefinite; loading the diagonal by a few ulps keeps it
    # positive definite (a relative change of 16 eps: 2e-6 in float32, 4e-15 in float64).
    P_post = P_post + (16.0 * jnp.finfo(P.dtype).eps) * jnp.diag(jnp.diagonal(P_post))
    P_new = jnp.where(applied, P_post, P)
    state_new = jax.tree_util.tree_map(
        lambda new, old: jnp.where(applied, new, old), inject_error(state, dx), state
    )
    return state_new, P_new
