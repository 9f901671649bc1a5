"""Ground-truth kinematics from 10 Hz base poses (docs/design.md §5) against analytic motion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egovel_jax.coloradar.types import GroundTruth, Transform
from egovel_jax.groundtruth import (
    BaseTrajectory,
    GroundTruthSpanError,
    fit_base_trajectory,
    radar_velocity,
    sensor_kinematics,
)

T_UNIX = 1.6e9  # real stamps are Unix seconds: the fit must not lose precision on them
DURATION = 60.0


def base_pose(t):
    """Analytic T_world_base(t): ~3 m/s along a curving, bumpy path; yaw turns ~3 times."""
    p = np.stack(
        [
            3.0 * t + 2.0 * np.sin(0.4 * t),
            8.0 * np.sin(0.15 * t) + 0.5 * np.sin(0.9 * t),
            0.3 * np.sin(0.5 * t),
        ],
        -1,
    )
    yaw = 0.3 * t + 0.5 * np.sin(0.2 * t)
    pitch = 0.1 * np.sin(0.7 * t)
    roll = 0.15 * np.sin(0.5 * t + 1.0)
    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1)).as_matrix()
    return p, R


def base_motion(t):
    """Closed-form v_wb and omega_b (body frame) of `base_pose`."""
    v = np.stack(
        [
            3.0 + 0.8 * np.cos(0.4 * t),
            1.2 * np.cos(0.15 * t) + 0.45 * np.cos(0.9 * t),
            0.15 * np.cos(0.5 * t),
        ],
        -1,
    )
    dyaw = 0.3 + 0.1 * np.cos(0.2 * t)
    pitch, dpitch = 0.1 * np.sin(0.7 * t), 0.07 * np.cos(0.7 * t)
    roll, droll = 0.15 * np.sin(0.5 * t + 1.0), 0.075 * np.cos(0.5 * t + 1.0)
    omega = np.stack(
        [
            droll - dyaw * np.sin(pitch),
            dpitch * np.cos(roll) + dyaw * np.cos(pitch) * np.sin(roll),
            -dpitch * np.sin(roll) + dyaw * np.cos(pitch) * np.cos(roll),
        ],
        -1,
    )
    return v, omega


# Cascade: rotated and offset from the base (a real lever arm); IMU: mounted upside down.
T_BASE_RADAR = Transform(
    np.array([0.12, -0.05, 0.20]), Rotation.from_euler("xyz", [5, -10, 80], degrees=True).as_quat()
)
T_BASE_IMU = Transform(
    np.array([-0.10, 0.03, -0.05]), Rotation.from_euler("xyz", [180, 0, 15], degrees=True).as_quat()
)


def sensor_truth(t, T: Transform):
    """Independent reference: differentiate the sensor's analytic world pose numerically."""
    h = 1e-5
    R_bs, p_bs = T.rotation, T.translation

    def world(tt):
        p, R = base_pose(tt)
        return p + R @ p_bs, R @ R_bs

    p_ws, R_ws = world(t)
    (p_plus, R_plus), (p_minus, R_minus) = world(t + h), world(t - h)
    v_world = (p_plus - p_minus) / (2 * h)
    omega = Rotation.from_matrix(np.swapaxes(R_minus, 1, 2) @ R_plus).as_rotvec() / (2 * h)
    v_sensor = np.einsum("nji,nj->ni", R_ws, v_world)
    return p_ws, R_ws, v_world, v_sensor, omega


def make_groundtruth(rng, position_noise=0.0, rotation_noise_deg=0.0, flip_signs=True):
    t = np.arange(0.0, DURATION, 0.1) + rng.uniform(-0.005, 0.005, int(DURATION * 10))
    p, R = base_pose(t)
    rot = Rotation.from_matrix(R)
    if rotation_noise_deg:
        rot = rot * Rotation.from_rotvec(rng.normal(0, np.deg2rad(rotation_noise_deg), (t.size, 3)))
    q = rot.as_quat()
    if flip_signs:  # q and -q are the same rotation; SLAM output may switch between them
        q = q * np.where(rng.random(t.size) < 0.5, -1.0, 1.0)[:, None]
    return GroundTruth(t + T_UNIX, p + rng.normal(0, position_noise, p.shape), q)


RADAR_STAMPS = np.arange(1.0, DURATION - 1.0, 0.2) + 0.037  # 5 Hz, not on the pose grid


def rms(err):
    """3-D RMS error: sqrt(mean |e|^2)."""
    return float(np.sqrt((err**2).sum(axis=1).mean()))


def test_analytic_reference_is_consistent():
    """The closed-form omega_b and the lever-arm formula agree with numeric differentiation."""
    t = RADAR_STAMPS
    v_wb, omega_b = base_motion(t)
    _, R_wb = base_pose(t)
    _, _, _, v_r, omega_r = sensor_truth(t, T_BASE_RADAR)
    R_br, p_br = T_BASE_RADAR.rotation, T_BASE_RADAR.translation
    lever = np.einsum("nji,nj->ni", R_wb, v_wb) + np.cross(omega_b, p_br)
    np.testing.assert_allclose(lever @ R_br, v_r, atol=1e-6)
    np.testing.assert_allclose(omega_b @ R_br, omega_r, atol=1e-6)


def test_radar_velocity_from_10hz_poses_within_1cm_per_s(rng):
    gt = make_groundtruth(rng)
    _, _, _, v_true, _ = sensor_truth(RADAR_STAMPS, T_BASE_RADAR)
    v = radar_velocity(gt, T_BASE_RADAR, RADAR_STAMPS + T_UNIX)  # default smoothing
    assert v.shape == (RADAR_STAMPS.size, 3)
    assert rms(v - v_true) < 0.01
    # Exact interpolation of noise-free poses is better still.
    v_interp = radar_velocity(gt, T_BASE_RADAR, RADAR_STAMPS + T_UNIX, cutoff_hz=None)
    assert rms(v_interp - v_true) < 1e-3
    # Without the lever-arm term the error would be visible: omega x p_br matters.
    assert (
        rms(
            v_true
            - radar_velocity(
                gt, Transform(np.zeros(3), T_BASE_RADAR.quaternion_xyzw), RADAR_STAMPS + T_UNIX
            )
        )
        > 0.03
    )


def test_imu_kinematics_world_and_body(rng):
    gt = make_groundtruth(rng)
    traj = fit_base_trajectory(gt)
    t_imu = np.arange(0.5, DURATION - 0.5, 0.005)  # 200 Hz
    k = sensor_kinematics(traj, T_BASE_IMU, t_imu + T_UNIX)
    p_ws, R_ws, v_world, v_sensor, omega = sensor_truth(t_imu, T_BASE_IMU)
    assert k.R_world_sensor.shape == (t_imu.size, 3, 3) and k.valid.all()
    np.testing.assert_allclose(k.p_world_sensor, p_ws, atol=2e-3)
    angle = Rotation.from_matrix(np.swapaxes(R_ws, 1, 2) @ k.R_world_sensor).magnitude()
    assert angle.max() < 1e-3
    assert rms(k.v_world_sensor - v_world) < 0.01
    assert rms(k.v_sensor - v_sensor) < 0.01
    assert rms(k.omega_sensor - omega) < 0.005
    # Consistency of the frames: v_sensor = R_world_sensor^T v_world_sensor.
    np.testing.assert_allclose(
        np.einsum("nji,nj->ni", k.R_world_sensor, k.v_world_sensor), k.v_sensor, atol=1e-12
    )


def test_quaternion_sign_flips_do_not_change_the_result():
    a = make_groundtruth(np.random.default_rng(3), flip_signs=False)
    b = make_groundtruth(np.random.default_rng(3), flip_signs=True)
    assert np.any(np.sign(a.quaternions_xyzw[:, 3]) != np.sign(b.quaternions_xyzw[:, 3]))
    ka = sensor_kinematics(a, T_BASE_RADAR, RADAR_STAMPS + T_UNIX)
    kb = sensor_kinematics(b, T_BASE_RADAR, RADAR_STAMPS + T_UNIX)
    np.testing.assert_allclose(ka.v_sensor, kb.v_sensor, atol=1e-12)
    np.testing.assert_allclose(ka.omega_sensor, kb.omega_sensor, atol=1e-12)


def test_slam_sized_pose_noise(rng):
    """1 cm / 0.1 deg pose noise at 10 Hz: the smoothing choice decides the velocity error.

    Measured (this trajectory, seed 0): default 1 Hz cutoff ~2.5 cm/s 3-D RMS (~1.5 cm/s per
    axis, the value the module docstring predicts); exact interpolation ~30 cm/s.
    """
    gt = make_groundtruth(rng, position_noise=0.01, rotation_noise_deg=0.1)
    _, _, _, v_true, _ = sensor_truth(RADAR_STAMPS, T_BASE_RADAR)
    errors = {}
    for cutoff in (None, 2.0, 1.0, 0.5):
        v = radar_velocity(gt, T_BASE_RADAR, RADAR_STAMPS + T_UNIX, cutoff_hz=cutoff)
        errors[cutoff] = rms(v - v_true)
    print("radar velocity 3-D RMS (m/s) by cutoff_hz:", {k: round(e, 4) for k, e in errors.items()})
    assert errors[1.0] < 0.04
    assert errors[None] > 5 * errors[1.0]  # interpolating noisy poses is wrong
    assert errors[None] > errors[2.0] > errors[1.0] > errors[0.5]  # smooth motion: lower is better


def test_cutoff_is_the_half_gain_frequency():
    """The documented filter: a sinusoid at the cutoff keeps half its velocity amplitude."""
    t = np.arange(0.0, 100.0, 0.1)
    f = 0.7
    p = np.zeros((t.size, 3))
    p[:, 0] = np.sin(2 * np.pi * f * t)
    gt = GroundTruth(t + T_UNIX, p, np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1)))
    ts = np.arange(20.0, 80.0, 0.01)
    ident = Transform(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    for cutoff, gain in ((f, 0.5), (2 * f, 1 / (1 + 0.5**4))):
        v = radar_velocity(gt, ident, ts + T_UNIX, cutoff_hz=cutoff)[:, 0]
        amplitude = np.sqrt(2 * np.mean(v**2)) / (2 * np.pi * f)
        assert amplitude == pytest.approx(gain, rel=0.01)


def test_stamps_outside_the_groundtruth(rng):
    gt = make_groundtruth(rng)
    t0 = gt.timestamps[0]
    stamps = np.array([t0 - 0.5, t0 + 10.0, gt.timestamps[-1] + 0.1])
    with pytest.raises(GroundTruthSpanError, match=r"2 of 3 query stamps lie outside.*index 0"):
        radar_velocity(gt, T_BASE_RADAR, stamps)
    k = sensor_kinematics(gt, T_BASE_RADAR, stamps, outside="nan")
    np.testing.assert_array_equal(k.valid, [False, True, False])
    assert np.all(np.isnan(k.v_sensor[[0, 2]])) and np.all(np.isfinite(k.v_sensor[1]))
    assert np.all(np.isnan(k.R_world_sensor[0]))
    # A 3 s hole in the poses (a SLAM dropout) is not bridged.
    keep = (gt.timestamps < t0 + 20.0) | (gt.timestamps > t0 + 23.0)
    holey = GroundTruth(gt.timestamps[keep], gt.positions[keep], gt.quaternions_xyzw[keep])
    k = sensor_kinematics(holey, T_BASE_RADAR, t0 + np.array([19.0, 21.5, 24.0]), outside="nan")
    np.testing.assert_array_equal(k.valid, [True, False, True])
    assert isinstance(fit_base_trajectory(holey), BaseTrajectory)


def test_bad_groundtruth_is_rejected(rng):
    gt = make_groundtruth(rng)
    t, p, q = gt.timestamps.copy(), gt.positions, gt.quaternions_xyzw
    t[10] = t[9]
    with pytest.raises(ValueError, match=r"strictly increasing, found t\[9\]"):
        fit_base_trajectory(GroundTruth(t, p, q))
    with pytest.raises(ValueError, match=r"positions \(K, 3\).*found"):
        fit_base_trajectory(GroundTruth(gt.timestamps, p[:, :2], q))
    q2 = q.copy()
    q2[5] *= 2.0
    with pytest.raises(ValueError, match="unit quaternions, found norm 2.0000 at pose 5"):
        fit_base_trajectory(GroundTruth(gt.timestamps, p, q2))
    p2 = p.copy()
    p2[7, 1] = np.nan
    with pytest.raises(ValueError, match="positions: non-finite values at pose 7"):
        fit_base_trajectory(GroundTruth(gt.timestamps, p2, q))
    with pytest.raises(ValueError, match="at least 5 poses"):
        fit_base_trajectory(GroundTruth(gt.timestamps[:4], p[:4], q[:4]))
    with pytest.raises(ValueError, match=r"timestamps: expected shape \(N,\)"):
        radar_velocity(gt, T_BASE_RADAR, np.zeros((2, 2)))
