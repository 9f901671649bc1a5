"""The filter's state and its radar measurement model (Rai et al., arXiv 2506.14294, Sec. III-B).

Nominal state `NavState`: q_WI, v_W, p_W, b_g, b_a. Error state (12-dim) x = [dtheta, dv, db_g,
db_a] with the attitude error in the world frame, R_WI_true = Exp(dtheta) R_WI (`inject_error`
is the retraction x (+) dx). The radar measures its own velocity in the radar frame,
z = h(x) = R_IR^T (R_WI^T v_W + w_I x p_IR), w_I = gyro - b_g (`measurement_model`).

Every update of `egovel_jax.ekf.updates` linearises or samples this h; the equations of the whole
filter are in the module docstring of `egovel_jax.ekf.filter`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from egovel_jax import so3
from egovel_jax.ekf.linalg import mm as _mm
from egovel_jax.ekf.linalg import mv as _mv
from egovel_jax.ekf.linalg import sym as _sym
from egovel_jax.ekf.linalg import transpose as _t
from egovel_jax.ekf.params import FilterParams

__all__ = [
    "ERROR_STATE_DIM",
    "NavState",
    "measurement_model",
    "measurement_and_jacobian",
    "measurement_in_chart",
    "left_jacobian",
    "measurement_jacobian",
    "measurement_covariance",
    "inject_error",
    "reset_covariance",
]

ERROR_STATE_DIM = 12
_TH, _V, _BG, _BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


class NavState(NamedTuple):
    """Nominal navigation state (leading batch/time axes allowed).

    Attributes:
        q_WI: (4,) unit quaternion xyzw, IMU-to-world rotation.
        v_W: (3,) m/s, IMU velocity in the world frame.
        p_W: (3,) m, IMU position in the world frame (nominal only, never corrected).
        b_g: (3,) rad/s, gyro bias (measured = true + b_g + noise).
        b_a: (3,) m/s^2, accelerometer bias.
    """

    q_WI: Array
    v_W: Array
    p_W: Array
    b_g: Array
    b_a: Array


def measurement_model(params: FilterParams, state: NavState, gyro: Array) -> Array:
    """Radar-frame velocity predicted from the state: z = R_IR^T (R_WI^T v_W + w_I x p_IR).

    Args:
        params: FilterParams (uses R_imu_radar, p_imu_radar).
        state: NavState (uses q_WI, v_W, b_g).
        gyro: (3,) rad/s, raw gyro reading at the radar stamp (the bias is removed here).
    """
    w_I = gyro - state.b_g
    v_I = so3.rotate(so3.conjugate(state.q_WI), state.v_W)
    return _mv(_t(params.R_imu_radar), v_I + jnp.cross(w_I, params.p_imu_radar))


def inject_error(state: NavState, dx: Array) -> NavState:
    """x (+) dx: q <- Exp(dtheta) (x) q (world-frame error), v, b_g, b_a additive."""
    q = so3.normalize(so3.multiply(so3.exp_quat(dx[..., _TH]), state.q_WI))
    return NavState(
        q_WI=q,
        v_W=state.v_W + dx[..., _V],
        p_W=state.p_W,
        b_g=state.b_g + dx[..., _BG],
        b_a=state.b_a + dx[..., _BA],
    )


def measurement_jacobian(params: FilterParams, state: NavState, gyro: Array) -> Array:
    """H = d h(x (+) dx) / d dx at dx = 0, (3, 12), by forward-mode autodiff."""
    dx0 = jnp.zeros((ERROR_STATE_DIM,), dtype=state.v_W.dtype)
    return jax.jacfwd(lambda dx: measurement_model(params, inject_error(state, dx), gyro))(dx0)


def measurement_and_jacobian(params: FilterParams, state: NavState, gyro: Array):
    """h(x) and H = [R_IR^T R^T [v]x, R_IR^T R^T, R_IR^T [p_IR]x, 0] in closed form, (3,), (3, 12).

    The same values as `measurement_model` and `measurement_jacobian` (to rounding), from one
    rotation matrix: inside the scan every autodiff lane and every quaternion rotation is one
    more small kernel per update, which on XLA:CPU costs more than the arithmetic.
    """
    A = _t(_mm(so3.quat_to_matrix(state.q_WI), params.R_imu_radar))  # R_IR^T R_WI^T
    R_IR_t = _t(params.R_imu_radar)
    w_I = gyro - state.b_g
    z = _mv(A, state.v_W) + _mv(R_IR_t, jnp.cross(w_I, params.p_imu_radar))
    lever = _mm(R_IR_t, so3.skew(params.p_imu_radar))
    H = jnp.concatenate([_mm(A, so3.skew(state.v_W)), A, lever, jnp.zeros_like(A)], axis=-1)
    return z, H


def left_jacobian(phi: Array) -> Array:
    """J_l(phi) of SO(3), Exp(phi + d) = Exp(J_l(phi) d) Exp(phi) to first order in d:
    I + (1 - cos t) / t^2 [phi]x + (t - sin t) / t^3 [phi]x^2, t = |phi|.

    Below t^2 = 1e-4 the two ratios are their Taylor series to t^4 (truncation under 1e-12;
    the closed forms lose digits there and divide by 0 at 0, which `jax.grad` would see).
    """
    t_sq = jnp.sum(phi * phi)
    small = t_sq < 1e-4
    t = jnp.sqrt(jnp.where(small, jnp.ones_like(t_sq), t_sq))
    a = jnp.where(small, 0.5 - t_sq / 24.0 + t_sq * t_sq / 720.0, (1.0 - jnp.cos(t)) / (t * t))
    b = jnp.where(small, 1.0 / 6.0 - t_sq / 120.0 + t_sq * t_sq / 5040.0, (t - jnp.sin(t)) / t**3)
    K = so3.skew(phi)
    return jnp.eye(3, dtype=phi.dtype) + a * K + b * _mm(K, K)


def measurement_in_chart(params: FilterParams, state: NavState, gyro: Array, dx: Array):
    """h(x (+) dx) and its Jacobian in dx, (3,), (3, 12): the closed-form H at x (+) dx with its
    attitude block times J_l(dtheta) (d(Exp(dtheta) R) = [J_l d]x Exp(dtheta) R)."""
    z, H = measurement_and_jacobian(params, inject_error(state, dx), gyro)
    attitude = _mm(H[:, _TH], left_jacobian(dx[_TH]))
    return z, jnp.concatenate([attitude, H[:, 3:]], axis=-1)


def measurement_covariance(params: FilterParams, network_cov: Array) -> Array:
    """R_k = (1 - alpha) R_fixed + alpha s Sigma_k (alpha = network_cov_weight)."""
    alpha = params.network_cov_weight
    return (1.0 - alpha) * params.measurement_covariance + alpha * (
        params.network_cov_scale * network_cov
    )


def reset_covariance(P: Array, dtheta: Array) -> Array:
    """P <- G P G^T, G = blockdiag(I + [dtheta/2]x, I, I, I) (only the attitude rows/columns)."""
    D = 0.5 * so3.skew(dtheta)
    P = P.at[_TH, :].add(_mm(D, P[_TH, :]))
    P = P.at[:, _TH].add(_mm(P[:, _TH], _t(D)))
    return _sym(P)
