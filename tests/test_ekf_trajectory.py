"""A smooth analytic trajectory with exact IMU and radar readings, for the filter tests.

Attitude R_WI(t) = Rz(yaw) Ry(pitch) Rx(roll) with sinusoidal Euler angles, position a sum of
sinusoids. The IMU reads exactly gyro = body angular rate and accel = R^T (a_W + g_W); the radar
reads z = R_IR^T (R^T v_W + w x p_IR). The tests in this file check the generator itself
(finite differences of the closed forms), so the filter tests can trust it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

GRAVITY_W = np.array([0.0, 0.0, 9.81])
# A radar mounted ahead of and above the IMU, pitched down and yawed (exercises R_IR and p_IR).
R_IMU_RADAR = Rotation.from_euler("ZYX", [0.3, -0.2, 0.1]).as_matrix()
P_IMU_RADAR = np.array([0.25, -0.1, 0.15])


class Truth(NamedTuple):
    """Ground truth sampled at stamps t (all float64): R (n,3,3), q xyzw, v_W, p_W, a_W, w_I."""

    t: np.ndarray
    R: np.ndarray
    q: np.ndarray
    v_W: np.ndarray
    p_W: np.ndarray
    a_W: np.ndarray
    w_I: np.ndarray


# Euler angle amplitudes (rad), angular frequencies (rad/s) and phases.
_EUL_AMP = np.array([0.15, 0.1, 0.8])
_EUL_FREQ = np.array([0.9, 0.7, 0.35])
_EUL_PHASE = np.array([0.3, 1.1, 0.0])
# Position: p_i(t) = sum_k A_ik sin(f_ik t + phi_ik); a forward drift is added on x.
_POS_AMP = np.array([[3.0, 0.5], [2.0, 0.4], [0.3, 0.1]])
_POS_FREQ = np.array([[0.4, 1.3], [0.5, 1.7], [0.8, 2.1]])
_POS_PHASE = np.array([[0.0, 0.5], [1.0, 0.2], [0.4, 0.9]])
_DRIFT = 1.5  # m/s along x


def truth(t, scale: float = 1.0) -> Truth:
    """Sample the trajectory at stamps t; `scale` multiplies the angular and linear motion."""
    t = np.asarray(t, dtype=np.float64)
    ang = _EUL_AMP[None] * scale * np.sin(_EUL_FREQ[None] * t[:, None] + _EUL_PHASE[None])
    ang_d = (
        _EUL_AMP[None]
        * scale
        * _EUL_FREQ[None]
        * np.cos(_EUL_FREQ[None] * t[:, None] + _EUL_PHASE[None])
    )
    roll, pitch, yaw = ang[:, 0], ang[:, 1], ang[:, 2]
    droll, dpitch, dyaw = ang_d[:, 0], ang_d[:, 1], ang_d[:, 2]
    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    # ZYX Euler rates -> body angular rate.
    w_I = np.stack(
        [
            droll - dyaw * np.sin(pitch),
            dpitch * np.cos(roll) + dyaw * np.cos(pitch) * np.sin(roll),
            -dpitch * np.sin(roll) + dyaw * np.cos(pitch) * np.cos(roll),
        ],
        axis=1,
    )
    arg = _POS_FREQ[None] * t[:, None, None] + _POS_PHASE[None]
    amp = _POS_AMP[None] * scale
    p = np.sum(amp * np.sin(arg), axis=2)
    v = np.sum(amp * _POS_FREQ[None] * np.cos(arg), axis=2)
    a = -np.sum(amp * _POS_FREQ[None] ** 2 * np.sin(arg), axis=2)
    p[:, 0] += _DRIFT * scale * t
    v[:, 0] += _DRIFT * scale
    q = Rotation.from_matrix(R).as_quat()
    return Truth(t=t, R=R, q=q, v_W=v, p_W=p, a_W=a, w_I=w_I)


# The 3DM-GX5-25-like noise the filter tests simulate with and tune to (docs/design.md §9).
NOISE = dict(gyro_noise=9e-5, accel_noise=1e-3, gyro_walk=1e-5, accel_walk=1e-4)


def filter_params(dtype=None, **overrides):
    """`ekf.make_params` matched to `simulate(..., **NOISE)` and this file's extrinsics."""
    from egovel_jax import ekf

    base = dict(
        gyro_noise_density=NOISE["gyro_noise"],
        accel_noise_density=NOISE["accel_noise"],
        gyro_bias_random_walk=NOISE["gyro_walk"],
        accel_bias_random_walk=NOISE["accel_walk"],
        R_imu_radar=R_IMU_RADAR,
        p_imu_radar=P_IMU_RADAR,
        measurement_covariance=0.05**2,
    )
    base.update(overrides)
    return ekf.make_params(dtype=dtype, **base)


def imu_readings(tr: Truth) -> tuple[np.ndarray, np.ndarray]:
    """Exact gyro (rad/s) and accelerometer (m/s^2) readings in the IMU frame."""
    accel = np.einsum("nji,nj->ni", tr.R, tr.a_W + GRAVITY_W[None])
    return tr.w_I.copy(), accel


def radar_readings(tr: Truth, R_IR=R_IMU_RADAR, p_IR=P_IMU_RADAR) -> np.ndarray:
    """Exact radar-frame velocity z = R_IR^T (R^T v + w x p_IR)."""
    v_I = np.einsum("nji,nj->ni", tr.R, tr.v_W)
    return (v_I + np.cross(tr.w_I, p_IR[None])) @ R_IR


def stamps(duration: float, imu_rate: float = 200.0, radar_rate: float = 5.0, seed: int = 0):
    """IMU stamps on a regular grid, radar stamps offset from it with jitter (never on a sample)."""
    rng = np.random.default_rng(seed)
    t_imu = np.arange(int(round(duration * imu_rate)) + 1) / imu_rate
    t_radar = 0.0123 + np.arange(int(duration * radar_rate)) / radar_rate
    t_radar = t_radar + rng.uniform(-2e-3, 2e-3, size=t_radar.size)
    return t_imu, t_radar[t_radar < t_imu[-1]]


class Sequence(NamedTuple):
    """A simulated sequence: raw streams (float64) plus the truth at both sets of stamps."""

    t_imu: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    t_radar: np.ndarray
    z: np.ndarray
    radar_cov: np.ndarray
    truth_imu: Truth
    truth_radar: Truth
    b_g: np.ndarray  # (M, 3) true gyro bias at IMU stamps
    b_a: np.ndarray  # (M, 3)
    b_g_radar: np.ndarray  # (N, 3) true biases at radar stamps
    b_a_radar: np.ndarray


def simulate(
    duration: float,
    *,
    imu_rate: float = 200.0,
    radar_rate: float = 5.0,
    gyro_noise: float = 0.0,
    accel_noise: float = 0.0,
    gyro_walk: float = 0.0,
    accel_walk: float = 0.0,
    b_g0=(0.0, 0.0, 0.0),
    b_a0=(0.0, 0.0, 0.0),
    radar_std: float = 0.0,
    vary_radar_cov: bool = False,
    scale: float = 1.0,
    seed: int = 0,
) -> Sequence:
    """Readings from the analytic trajectory with noise drawn from the filter's own model.

    IMU white noise: standard deviation density / sqrt(dt) per sample; biases: random walks with
    the given densities starting at b_g0, b_a0. Radar noise: drawn from radar_cov, which is
    radar_std^2 I or, with vary_radar_cov, a random full covariance of that size per frame.
    """
    rng = np.random.default_rng(seed)
    t_imu, t_radar = stamps(duration, imu_rate, radar_rate, seed)
    dt = 1.0 / imu_rate
    ti, tr = truth(t_imu, scale), truth(t_radar, scale)
    gyro, accel = imu_readings(ti)
    m = t_imu.size

    def walk(b0, density):
        steps = rng.normal(size=(m, 3)) * density * np.sqrt(dt)
        steps[0] = 0.0
        return np.asarray(b0, dtype=np.float64)[None] + np.cumsum(steps, axis=0)

    b_g, b_a = walk(b_g0, gyro_walk), walk(b_a0, accel_walk)
    gyro = gyro + b_g + rng.normal(size=(m, 3)) * gyro_noise / np.sqrt(dt)
    accel = accel + b_a + rng.normal(size=(m, 3)) * accel_noise / np.sqrt(dt)
    n = t_radar.size
    if vary_radar_cov:
        L = np.tril(rng.normal(size=(n, 3, 3)) * 0.4) + np.eye(3)[None]
        cov = radar_std**2 * np.einsum("nij,nkj->nik", L, L)
    else:
        cov = np.broadcast_to(radar_std**2 * np.eye(3), (n, 3, 3)).copy()
    chol = np.linalg.cholesky(cov + 1e-300 * np.eye(3)[None]) if radar_std > 0 else 0.0 * cov
    z = radar_readings(tr) + np.einsum("nij,nj->ni", chol, rng.normal(size=(n, 3)))

    def at_radar(b):
        return np.stack([np.interp(t_radar, t_imu, b[:, i]) for i in range(3)], axis=1)

    return Sequence(
        t_imu, gyro, accel, t_radar, z, cov, ti, tr, b_g, b_a, at_radar(b_g), at_radar(b_a)
    )


# --- tests of the generator ---------------------------------------------------------------------


def test_body_rate_matches_attitude_derivative():
    t = np.linspace(0.0, 10.0, 101)
    h = 1e-5
    tr, tp, tm = truth(t), truth(t + h), truth(t - h)
    R_dot = (tp.R - tm.R) / (2 * h)
    omega_x = np.einsum("nji,njk->nik", tr.R, R_dot)  # R^T R_dot = [w]x
    w_fd = np.stack([omega_x[:, 2, 1], omega_x[:, 0, 2], omega_x[:, 1, 0]], axis=1)
    np.testing.assert_allclose(tr.w_I, w_fd, atol=1e-8)


def test_velocity_and_acceleration_match_position_derivatives():
    t = np.linspace(0.0, 10.0, 101)
    h = 1e-4
    tr, tp, tm = truth(t), truth(t + h), truth(t - h)
    np.testing.assert_allclose(tr.v_W, (tp.p_W - tm.p_W) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(tr.a_W, (tp.v_W - tm.v_W) / (2 * h), atol=1e-6)


def test_radar_reading_is_the_radar_origin_velocity():
    t = np.linspace(0.0, 10.0, 51)
    h = 1e-5
    tr, tp, tm = truth(t), truth(t + h), truth(t - h)
    # Radar origin in W: p + R p_IR; its velocity in the radar frame is R_IR^T R^T d/dt(...).
    pr_p = tp.p_W + tp.R @ P_IMU_RADAR
    pr_m = tm.p_W + tm.R @ P_IMU_RADAR
    v_radar_W = (pr_p - pr_m) / (2 * h)
    expected = np.einsum("ij,nkj,nk->ni", R_IMU_RADAR.T, tr.R, v_radar_W)
    np.testing.assert_allclose(radar_readings(tr), expected, atol=1e-7)


def test_accelerometer_at_rest_reads_gravity_up():
    tr = truth(np.zeros(1), scale=0.0)
    _, accel = imu_readings(tr)
    np.testing.assert_allclose(accel[0], [0.0, 0.0, 9.81], atol=1e-12)
