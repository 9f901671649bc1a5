"""The filter's parameters: one NamedTuple of arrays, every field differentiable.

`FilterParams` holds the IMU noise model, the IMU-radar extrinsics, gravity, the measurement
covariance of both modes (fixed R, the paper's `ekf_vm`; the network's Sigma, `ekf_vm_sigma`)
and the settings of the robust fusion rules (`egovel_jax.ekf.robust`); `make_params` builds it
from scalars or arrays and checks every field.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from egovel_jax import so3
from egovel_jax.ekf.linalg import default_float

__all__ = ["DEFAULT_GATE", "FilterParams", "make_params"]

#: chi2.ppf(0.999, 3): gate at the 99.9 % point of the NIS distribution with 3 dof.
DEFAULT_GATE = 16.2662361962381


class FilterParams(NamedTuple):
    """Model parameters; every field is an array, so `jax.grad` can differentiate them all.

    Attributes:
        gyro_noise_density: (3,) rad/s/sqrt(Hz), white gyro noise (per IMU axis).
        accel_noise_density: (3,) m/s^2/sqrt(Hz), white accelerometer noise.
        gyro_bias_random_walk: (3,) rad/s^2/sqrt(Hz), gyro bias random-walk density.
        accel_bias_random_walk: (3,) m/s^3/sqrt(Hz), accelerometer bias random-walk density.
        R_imu_radar: (3, 3) rotation R_IR mapping radar-frame vectors into the IMU frame.
        p_imu_radar: (3,) m, radar origin in the IMU frame (T_imu_radar = (R_IR, p_IR)).
        gravity_W: (3,) m/s^2, g_W = (0, 0, 9.81) in ENU (upward specific force at rest).
        gate_threshold: () NIS threshold of the chi-square gate (inf disables it).
        measurement_covariance: (3, 3) (m/s)^2, the fixed R of the `ekf_vm` mode.
        network_cov_scale: () s, multiplies the per-frame network covariance Sigma_k.
        network_cov_weight: () alpha in [0, 1], R_k = (1 - alpha) R_fixed + alpha s Sigma_k.
        robust_threshold: () c of the robust (Huber) update: an axis whose normalised
            squared innovation y_i^2 / S_ii exceeds c has its variance inflated by
            (y_i^2 / S_ii) / c, which bounds any one frame's pull on the state (inf: the plain
            Gaussian update).
        robust_coupling: () kappa in [0, 1]: every axis's Huber weight is raised to at least
            the frame's largest one to the power kappa, w_i' = max(w_i, (max_j w_j)^kappa)
            (`egovel_jax.ekf.robust.robust_factors`; 0: each axis on its own).
        noise_adapt_rate: () beta in [0, 1), rate of the online per-axis variance scale
            lambda_i (covariance matching; 0: lambda stays 1).
        noise_scale_min, noise_scale_max: () bounds of lambda_i.
        health_rate: () gamma in [0, 1), rate of the source-health average of the NIS
            (0: the source is always trusted).
        health_off, health_on: () an axis is distrusted when its average of y_i^2 / S_ii
            rises above `health_off` and trusted again when it falls below `health_on` (and
            the axis has left its failure offset, `egovel_jax.ekf.robust.update_source`).
        health_nis_cap: () one frame adds at most this to the average (one gross outlier
            does not switch an axis off; two in a row do).
        health_warmup: () frames a source is used before it can be distrusted (a filter
            started from the data is not yet a reference for its sources).
        fading_onset, fading_gain, fading_max: () the fading memory on P per measurement
            axis (`egovel_jax.ekf.robust.fading_factors`): H_i P H_i^T is scaled by
            alpha_i = min(1 + gain max(0, c_i - onset), max), c_i the average of the lag-1
            products of the axis's normalised innovations (fading_max = 1: off).
        step_threshold: () T of the step test (`egovel_jax.ekf.robust.update_source`): an
            axis whose change since the last used frame, less the change the IMU predicts,
            exceeds T times its variance, while its innovation is beyond the Huber point, is a
            step of the source (a failure or a burst): distrusted at once, even in the
            warm-up, without moving the noise scale (inf: off).
    """

    gyro_noise_density: Array
    accel_noise_density: Array
    gyro_bias_random_walk: Array
    accel_bias_random_walk: Array
    R_imu_radar: Array
    p_imu_radar: Array
    gravity_W: Array
    gate_threshold: Array
    measurement_covariance: Array
    network_cov_scale: Array
    network_cov_weight: Array
    robust_threshold: Array
    robust_coupling: Array
    noise_adapt_rate: Array
    noise_scale_min: Array
    noise_scale_max: Array
    health_rate: Array
    health_off: Array
    health_on: Array
    health_nis_cap: Array
    health_warmup: Array
    fading_onset: Array
    fading_gain: Array
    fading_max: Array
    step_threshold: Array


def _vec3(name, x, dtype):
    a = jnp.asarray(x, dtype=dtype)
    if a.shape == ():
        a = jnp.full((3,), a, dtype=dtype)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected a scalar or shape (3,), found {a.shape}")
    return a


def _scalar(name, x, dtype):
    a = jnp.asarray(x, dtype=dtype)
    if a.shape != ():
        raise ValueError(f"{name}: expected a scalar, found shape {a.shape}")
    return a


def _positive(name, x, dtype):
    if not float(x) > 0:
        raise ValueError(f"{name}: expected a value > 0, found {x}")
    return _scalar(name, x, dtype)


def _rate(name, x, dtype):
    if not 0.0 <= float(x) < 1.0:
        raise ValueError(f"{name}: expected a rate in [0, 1), found {x}")
    return _scalar(name, x, dtype)


def _rotation(R_imu_radar, q_imu_radar, dtype):
    """R_IR from at most one of a (3, 3) matrix and an xyzw quaternion (default identity)."""
    if R_imu_radar is not None and q_imu_radar is not None:
        raise ValueError("R_imu_radar, q_imu_radar: expected at most one of them, found both")
    if q_imu_radar is not None:
        q = jnp.asarray(q_imu_radar, dtype=dtype)
        if q.shape != (4,):
            raise ValueError(f"q_imu_radar: expected shape (4,) (x, y, z, w), found {q.shape}")
        R_imu_radar = so3.quat_to_matrix(so3.normalize(q))
    R_ir = jnp.eye(3, dtype=dtype) if R_imu_radar is None else jnp.asarray(R_imu_radar, dtype)
    if R_ir.shape != (3, 3):
        raise ValueError(f"R_imu_radar: expected shape (3, 3), found {R_ir.shape}")
    return R_ir


def _gravity(gravity, dtype):
    g = jnp.asarray(gravity, dtype=dtype)
    if g.shape == ():
        return jnp.array([0.0, 0.0, 1.0], dtype=dtype) * g
    return _vec3("gravity", g, dtype)


def _noise_scale_bounds(noise_scale_bounds):
    try:
        lam_lo, lam_hi = (float(b) for b in noise_scale_bounds)
    except (TypeError, ValueError):
        raise ValueError(
            f"noise_scale_bounds: expected (min, max), found {noise_scale_bounds!r}"
        ) from None
    if not 0 < lam_lo <= 1.0 <= lam_hi:
        raise ValueError(
            f"noise_scale_bounds: expected 0 < min <= 1 <= max, found {noise_scale_bounds!r}"
        )
    return lam_lo, lam_hi


def _covariance(measurement_covariance, dtype):
    r = jnp.asarray(measurement_covariance, dtype=dtype)
    if r.shape == ():
        r = r * jnp.eye(3, dtype=dtype)
    if r.shape != (3, 3):
        raise ValueError(f"measurement_covariance: expected a scalar or (3, 3), found {r.shape}")
    return r


def make_params(
    *,
    gyro_noise_density=9e-5,
    accel_noise_density=1e-3,
    gyro_bias_random_walk=1e-5,
    accel_bias_random_walk=1e-4,
    R_imu_radar=None,
    q_imu_radar=None,
    p_imu_radar=(0.0, 0.0, 0.0),
    gravity=9.81,
    gate_threshold=DEFAULT_GATE,
    measurement_covariance=0.1**2,
    network_cov_scale=1.0,
    network_cov_weight=0.0,
    robust_threshold=math.inf,
    robust_coupling=0.0,
    noise_adapt_rate=0.0,
    noise_scale_bounds=(1.0, 1.0),
    health_rate=0.0,
    health_off=math.inf,
    health_on=math.inf,
    health_nis_cap=math.inf,
    health_warmup=0.0,
    fading_onset=0.5,
    fading_gain=1.0,
    fading_max=1.0,
    step_threshold=math.inf,
    dtype=None,
) -> FilterParams:
    """Build `FilterParams`, broadcasting scalars (defaults: a 3DM-GX5-25 IMU, docs/design.md §9).

    Args:
        gyro_noise_density, accel_noise_density, gyro_bias_random_walk,
            accel_bias_random_walk: scalar or (3,) continuous densities (units in
            `FilterParams`).
        R_imu_radar: (3, 3) rotation R_IR (default identity), or instead
        q_imu_radar: (4,) the same rotation as an xyzw quaternion (as in Coloradar's calib).
        p_imu_radar: (3,) m, the radar origin in the IMU frame.
        gravity: scalar magnitude (g_W = (0, 0, gravity)) or a (3,) vector g_W.
        gate_threshold: NIS gate (default chi2 99.9 % with 3 dof); `math.inf` disables it.
        measurement_covariance: scalar variance (times I) or (3, 3) matrix, (m/s)^2.
        network_cov_scale, network_cov_weight: see `FilterParams`.
        robust_threshold, robust_coupling, noise_adapt_rate, health_rate, health_off, health_on,
            health_nis_cap: see `FilterParams`; the defaults give the paper's plain EKF.
            `ROBUST_DEFAULTS` holds the settings of the robust fusion.
        noise_scale_bounds: (min, max) of the noise scale lambda.
        fading_onset, fading_gain, fading_max: see `FilterParams` (the default max 1: no
            fading, the paper's filter).
        step_threshold: see `FilterParams` (the default inf: no step test).
        dtype: float dtype (default: JAX's default float).

    Raises:
        ValueError: a field of the wrong shape.
    """
    dtype = default_float() if dtype is None else jnp.dtype(dtype)
    R_ir = _rotation(R_imu_radar, q_imu_radar, dtype)
    g_W = _gravity(gravity, dtype)
    lam_lo, lam_hi = _noise_scale_bounds(noise_scale_bounds)
    if float(health_on) > float(health_off):
        raise ValueError(f"health_on: expected <= health_off ({health_off}), found {health_on}")
    r = _covariance(measurement_covariance, dtype)
    if not 0.0 <= float(robust_coupling) <= 1.0:
        raise ValueError(f"robust_coupling: expected a value in [0, 1], found {robust_coupling}")
    if not (float(fading_max) >= 1.0 and float(fading_gain) >= 0.0):
        raise ValueError(
            f"fading_max, fading_gain: expected max >= 1 and gain >= 0, found {fading_max}, "
            f"{fading_gain}"
        )

    vec3, scalar = partial(_vec3, dtype=dtype), partial(_scalar, dtype=dtype)
    positive, rate = partial(_positive, dtype=dtype), partial(_rate, dtype=dtype)
    return FilterParams(
        gyro_noise_density=vec3("gyro_noise_density", gyro_noise_density),
        accel_noise_density=vec3("accel_noise_density", accel_noise_density),
        gyro_bias_random_walk=vec3("gyro_bias_random_walk", gyro_bias_random_walk),
        accel_bias_random_walk=vec3("accel_bias_random_walk", accel_bias_random_walk),
        R_imu_radar=R_ir,
        p_imu_radar=vec3("p_imu_radar", p_imu_radar),
        gravity_W=g_W,
        gate_threshold=scalar("gate_threshold", gate_threshold),
        measurement_covariance=r,
        network_cov_scale=scalar("network_cov_scale", network_cov_scale),
        network_cov_weight=scalar("network_cov_weight", network_cov_weight),
        robust_threshold=positive("robust_threshold", robust_threshold),
        robust_coupling=scalar("robust_coupling", robust_coupling),
        noise_adapt_rate=rate("noise_adapt_rate", noise_adapt_rate),
        noise_scale_min=positive("noise_scale_bounds[0]", lam_lo),
        noise_scale_max=positive("noise_scale_bounds[1]", lam_hi),
        health_rate=rate("health_rate", health_rate),
        health_off=positive("health_off", health_off),
        health_on=positive("health_on", health_on),
        health_nis_cap=positive("health_nis_cap", health_nis_cap),
        health_warmup=scalar("health_warmup", health_warmup),
        fading_onset=scalar("fading_onset", fading_onset),
        fading_gain=scalar("fading_gain", fading_gain),
        fading_max=scalar("fading_max", fading_max),
        step_threshold=positive("step_threshold", step_threshold),
    )
