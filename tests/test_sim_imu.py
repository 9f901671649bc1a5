"""The simulated IMU against the simulated ground truth (docs/design.md §7 mechanisation, §9).

The reference is an independent 4th-order integration (RK4 on the quaternion, velocity and
position, measurements interpolated by cubic splines) of the docs/design.md §7 equations
q' = 1/2 q (x) (0, w), v' = R f - g_W, p' = v from the true initial state.
"""

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from egovel_jax.sim import GRAVITY, ImuNoise, SequenceSimulator, SimConfig, simulate_imu

G_W = np.array([0.0, 0.0, GRAVITY])


def _qmul(a, b):
    x1, y1, z1, w1 = np.moveaxis(a, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def _rotate(q, v):
    """R(q) v for unit quaternions (..., 4) xyzw and vectors (..., 3)."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def integrate_imu(t, accel, gyro, q0, v0, p0):
    """RK4 strapdown integration; returns quaternions (xyzw), velocities, positions at t.

    accel, gyro: (T, 3) or a batch (T, B, 3) integrated at once from the same initial state.
    """
    fa, fg = CubicSpline(t, accel), CubicSpline(t, gyro)
    batch = accel.shape[1:-1]

    def deriv(tt, q, v):
        qn = q / np.linalg.norm(q, axis=-1, keepdims=True)
        w = fg(tt)
        return 0.5 * _qmul(q, np.concatenate([w, np.zeros(w.shape[:-1] + (1,))], -1)), _rotate(
            qn, fa(tt)
        ) - G_W

    q = np.broadcast_to(q0, batch + (4,)).copy()
    v = np.broadcast_to(v0, batch + (3,)).copy()
    p = np.broadcast_to(p0, batch + (3,)).copy()
    out_q, out_v, out_p = [q], [v], [p]
    for k in range(t.size - 1):
        h, tt = t[k + 1] - t[k], t[k]
        k1q, k1v = deriv(tt, q, v)
        k2q, k2v = deriv(tt + h / 2, q + h / 2 * k1q, v + h / 2 * k1v)
        k3q, k3v = deriv(tt + h / 2, q + h / 2 * k2q, v + h / 2 * k2v)
        k4q, k4v = deriv(tt + h, q + h * k3q, v + h * k3v)
        p = p + h / 6 * (v + 2 * (v + h / 2 * k1v) + 2 * (v + h / 2 * k2v) + (v + h * k3v))
        q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        out_q.append(q), out_v.append(v), out_p.append(p)
    return np.array(out_q), np.array(out_v), np.array(out_p)


@pytest.fixture(scope="module")
def walk():
    return SequenceSimulator("outdoors_run0", SimConfig.noiseless(duration=6.0))


@pytest.mark.parametrize("name", ["outdoors_run0", "longboard_run5"])
def test_noise_free_imu_integrates_to_the_groundtruth(name):
    sim = SequenceSimulator(name, SimConfig.noiseless(duration=6.0))
    imu, truth = sim.imu()
    gt, _, _ = sim.groundtruth()
    k = truth.kinematics
    t = imu.timestamps - sim.t0
    q0 = Rotation.from_matrix(k.R_world_sensor[0]).as_quat()
    q, v, p = integrate_imu(t, imu.accel, imu.gyro, q0, k.velocity[0], k.position[0])
    # The written GT poses, moved to the IMU through T_base_imu, are what the IMU must reproduce.
    R_wb = Rotation.from_quat(gt.quaternions_xyzw)
    T_bi = sim.calib.T_base_imu
    p_gt = gt.positions + R_wb.apply(T_bi.translation)
    R_gt = R_wb * Rotation.from_matrix(T_bi.rotation)
    tg = gt.timestamps - sim.t0
    inside = (tg >= t[0]) & (tg <= t[-1])
    p_at = CubicSpline(t, p)(tg[inside])
    assert inside.sum() > 50
    np.testing.assert_allclose(p_at, p_gt[inside], atol=1e-5)  # metres, after 8 s
    q_at = Slerp(t, Rotation.from_quat(q))(tg[inside])
    # (slerp between 5 ms samples limits this comparison to ~alpha h^2 / 8)
    assert (q_at.inv() * R_gt[inside]).magnitude().max() < 2e-5
    ang = (Rotation.from_quat(q).inv() * Rotation.from_matrix(k.R_world_sensor)).magnitude()
    assert ang.max() < 1e-7
    np.testing.assert_allclose(v, k.velocity, atol=1e-6)
    # ... and the IMU frame really is upside down with respect to the base (z down).
    assert (T_bi.rotation @ [0, 0, 1])[2] < -0.99
    assert np.mean(imu.accel[:, 2]) < -9.0  # gravity read on -z of the flipped IMU


def test_noise_drift_is_consistent_with_the_configured_densities(walk):
    """Velocity error of noisy, bias-corrected integration vs the white-noise prediction.

    Per horizontal axis sigma_v(T)^2 = sigma_a^2 T + g^2 sigma_g^2 T^3 / 3 (velocity random walk
    plus the tilt random walk seen through gravity); vertically only sigma_a^2 T.
    """
    sim = walk
    noise = ImuNoise()
    t_abs = sim.imu_times
    clean_f, clean_w, truth = simulate_imu(
        sim.trajectory,
        t_abs,
        sim.R_base_imu,
        sim.p_base_imu,
        ImuNoise.off(),
        np.random.default_rng(0),
    )
    k = truth.kinematics
    q0 = Rotation.from_matrix(k.R_world_sensor[0]).as_quat()
    _, v_ref, _ = integrate_imu(t_abs, clean_f, clean_w, q0, k.velocity[0], k.position[0])
    T = t_abs[-1] - t_abs[0]
    runs = [
        simulate_imu(
            sim.trajectory,
            t_abs,
            sim.R_base_imu,
            sim.p_base_imu,
            noise,
            np.random.default_rng(100 + seed),
        )
        for seed in range(12)
    ]
    a = np.stack([r[0] for r in runs], 1)
    w = np.stack([r[1] for r in runs], 1)
    ba = np.stack([r[2].accel_bias for r in runs], 1)
    bg = np.stack([r[2].gyro_bias for r in runs], 1)
    _, v, _ = integrate_imu(t_abs, a - ba, w - bg, q0, k.velocity[0], k.position[0])
    err = v[-1] - v_ref[-1]  # (runs, 3)
    err_h, err_z = err[:, :2].ravel(), err[:, 2]
    _, vb, _ = integrate_imu(t_abs, a[:, :2], w[:, :2], q0, k.velocity[0], k.position[0])
    biased = np.linalg.norm(vb[-1] - v_ref[-1], axis=-1)
    pred_h = np.sqrt(
        noise.accel_noise_density**2 * T + GRAVITY**2 * noise.gyro_noise_density**2 * T**3 / 3
    )
    pred_z = noise.accel_noise_density * np.sqrt(T)
    rms_h = np.sqrt(np.mean(np.square(err_h)))
    rms_z = np.sqrt(np.mean(np.square(err_z)))
    assert 0.55 < rms_h / pred_h < 1.6
    assert 0.45 < rms_z / pred_z < 1.8
    # Leaving the turn-on biases in costs far more than the white noise: they are in the data.
    assert min(biased) > 3 * rms_h


def test_bias_and_vibration_terms(walk):
    sim = walk
    noise = ImuNoise(
        accel_bias_random_walk=4e-3,
        gyro_bias_random_walk=4e-4,
        vibration_accel_rms=1.0,
        vibration_gyro_rms=0.03,
    )
    t = sim.imu_times
    a, w, tr = simulate_imu(
        sim.trajectory, t, sim.R_base_imu, sim.p_base_imu, noise, np.random.default_rng(5)
    )
    resid_a = a - tr.specific_force - tr.accel_bias - tr.vibration_accel
    rate = 1 / np.median(np.diff(t))
    # What is left is white at the configured density.
    assert resid_a.std() == pytest.approx(noise.accel_noise_density * np.sqrt(rate), rel=0.05)
    resid_w = w - tr.angular_rate - tr.gyro_bias - tr.vibration_gyro
    assert resid_w.std() == pytest.approx(noise.gyro_noise_density * np.sqrt(rate), rel=0.05)
    # The bias walks: its increments have variance rw^2 dt.
    inc = np.diff(tr.accel_bias, axis=0)
    assert inc.std() == pytest.approx(4e-3 * np.sqrt(1 / rate), rel=0.05)
    # Vibration: band-limited (8-60 Hz) and of the configured size (scaled with speed / 4.5).
    v = tr.vibration_accel[:, 0] + tr.vibration_accel[:, 1] + tr.vibration_accel[:, 2]
    spec = np.abs(np.fft.rfft(v)) ** 2
    f = np.fft.rfftfreq(v.size, 1 / rate)
    assert spec[(f > 6) & (f < 65)].sum() / spec.sum() > 0.9
    assert 0.05 < np.linalg.norm(tr.vibration_accel, axis=1).std() < 1.0


def test_imu_rate_and_stamps():
    sim = SequenceSimulator("longboard_run2", SimConfig(duration=3.0))
    imu, truth = sim.imu()
    dt = np.diff(imu.timestamps)
    assert np.all(dt > 0)
    assert np.median(dt) == pytest.approx(0.005, rel=1e-3)
    assert 0 < dt.std() < 1e-4  # jittered, not perturbed beyond the rate
    assert imu.timestamps[0] < sim.t0 + sim.radar_times[0] - 0.5  # covers the radar span
    assert imu.timestamps[-1] > sim.t0 + sim.radar_times[-1] + 0.5
    # The longboard's IMU vibrates.
    assert np.linalg.norm(truth.vibration_accel, axis=1).mean() > 0.3
