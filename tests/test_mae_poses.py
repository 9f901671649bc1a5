"""`mae_poses`: every method scored against the pose-derived target too (docs/design.md §5, §8).

Two independent references:
- a hand computation from the files a simulated sequence writes (poses, stamps, base_to_cascade),
  with its own smoothing splines and a finite-difference angular rate, none of `groundtruth`;
- what the pose target's own error should be on a walk, predicted from the spline's frequency
  response H(f) = 1 / (1 + (f / f_c)^4) (f_c = 1 Hz) applied to the exact motion, plus the SLAM
  errors the simulator adds (5 mm white and 1 cm slow drift per axis) through the same response.
"""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import make_smoothing_spline
from scipy.spatial.transform import Rotation

from egovel_jax.coloradar import open_sequence
from egovel_jax.fusion import MethodEstimate, pose_target, summarise
from egovel_jax.fusion_outputs import format_table
from egovel_jax.sim import SequenceSimulator, SimConfig, read_truth, simulate_sequence

CUTOFF_HZ = 1.0  # the ground-truth spline's cutoff (docs/design.md §5)


def _estimate(v: np.ndarray) -> MethodEstimate:
    n = v.shape[0]
    return MethodEstimate(v, None, np.zeros((n, 3)), np.tile([0.0, 0, 0, 1], (n, 1)), None)


def _hand_pose_target(seq_dir: Path, calib_dir: Path, stamps: np.ndarray) -> np.ndarray:
    """v_r = R_bc^T (R_wb^T v_wb + omega_b x p_bc) from the written text files, by hand."""
    t = np.loadtxt(seq_dir / "groundtruth" / "timestamps.txt", dtype=np.float64)
    poses = np.loadtxt(seq_dir / "groundtruth" / "groundtruth_poses.txt")
    rows = (calib_dir / "transforms" / "base_to_cascade.txt").read_text().split("\n")
    p_bc = np.array(rows[0].split(), float)  # translation, then the quaternion (x, y, z, w)
    R_bc = Rotation.from_quat(np.array(rows[1].split(), float)).as_matrix()
    x, xq = t - t[0], stamps - t[0]
    lam = 1.0 / (np.median(np.diff(t)) * (2 * np.pi * CUTOFF_HZ) ** 4)
    v_wb = make_smoothing_spline(x, poses[:, :3], lam=lam, axis=0)(xq, 1)
    q = poses[:, 3:].copy()
    for k in range(1, q.shape[0]):  # one hemisphere, pose to pose
        q[k] *= np.sign(q[k] @ q[k - 1])
    qs = make_smoothing_spline(x, q, lam=lam, axis=0)
    R = Rotation.from_quat(qs(xq))
    h = 1e-4  # omega_b from R(t - h)^T R(t + h), not from the quaternion derivative
    omega = (Rotation.from_quat(qs(xq - h)).inv() * Rotation.from_quat(qs(xq + h))).as_rotvec()
    omega /= 2 * h
    v_base = R.inv().apply(v_wb) + np.cross(omega, p_bc)
    return v_base @ R_bc


def test_mae_poses_equals_a_hand_computation_from_the_written_poses(tmp_path):
    res = simulate_sequence("outdoors0", tmp_path, SimConfig(duration=1.0), progress=False)
    seq = open_sequence(res.path)
    truth = read_truth(res.path)["radar_velocity"]
    poses = pose_target(seq)
    hand = _hand_pose_target(res.path, tmp_path / "calib", seq.radar_timestamps)
    np.testing.assert_allclose(poses, hand, atol=1e-6)
    rng = np.random.default_rng(0)
    est = {"a": _estimate(truth + rng.normal(0, 0.05, truth.shape)), "b": _estimate(hand)}
    est["a"].velocity[2] = np.nan  # a failed frame: left out of both scores
    summary = summarise(est, truth, poses)
    ok = np.all(np.isfinite(est["a"].velocity), axis=1)
    for name, e in est.items():
        m = summary[name]
        rows = ok if name == "a" else slice(None)
        np.testing.assert_allclose(
            m["mae_poses"], np.abs(e.velocity[rows] - hand[rows]).mean(0), atol=1e-6
        )
        np.testing.assert_allclose(m["mae"], np.abs(e.velocity[rows] - truth[rows]).mean(0))
    assert summary["a"]["frames_poses"] == 4
    np.testing.assert_allclose(summary["b"]["mae_poses"], 0.0, atol=1e-6)
    assert "MAEp x" in format_table(
        {"sequence": "s", "source": "sim", "target_source": "truth", "frames_scored": 5}
        | {"methods": summary}
    )


def _lowpass(v: np.ndarray, dt: float) -> np.ndarray:
    """H(f) = 1 / (1 + (f / f_c)^4) on (T, 3) samples, mirrored at the ends (no wrap-around)."""
    x = np.concatenate([v[::-1], v, v[::-1]])
    f = np.fft.rfftfreq(x.shape[0], dt)
    y = np.fft.irfft(np.fft.rfft(x, axis=0) / (1 + (f / CUTOFF_HZ) ** 4)[:, None], x.shape[0], 0)
    return y[v.shape[0] : 2 * v.shape[0]]


def _slam_velocity_noise(dt_pose: float) -> float:
    """Per-axis velocity sigma the SLAM errors leave after the spline (m/s).

    White 5 mm at 1 / dt_pose: sigma^2 dt int (2 pi f)^2 |H|^2 df over the pose band; the
    1 cm drift (sinusoids log-uniform in [0.0125, 0.1] Hz, below f_c, passed): 2 pi f_rms 1 cm;
    the 0.1 degree white attitude error turns a 1.3 m/s velocity by sigma_theta sqrt(dt int |H|^2).
    """
    f = np.linspace(-0.5 / dt_pose, 0.5 / dt_pose, 20001)
    H2 = 1.0 / (1 + (f / CUTOFF_HZ) ** 4) ** 2
    white = 0.005**2 * dt_pose * np.trapezoid((2 * np.pi * f) ** 2 * H2, f)
    f1, f2 = 0.25 / 20.0, 2.0 / 20.0
    drift = (2 * np.pi * 0.01) ** 2 * (f2**2 - f1**2) / (2 * np.log(f2 / f1))
    tilt = (np.deg2rad(0.1) * 1.3) ** 2 * dt_pose * np.trapezoid(H2, f)
    return float(np.sqrt(white + drift + tilt))


@pytest.mark.parametrize("name", ["outdoors_run0", "edgar_army_run5"])
def test_mae_and_mae_poses_differ_by_the_pose_targets_predicted_error(name):
    """A perfect and a noisy estimator scored both ways on a 30 s walk (no radar frames)."""
    sim = SequenceSimulator(name, SimConfig(duration=30.0, moving_objects=False))
    gt, _, _ = sim.groundtruth()
    stamps = sim.t0 + sim.radar_times
    seq = types.SimpleNamespace(
        path=Path("/nonexistent"), groundtruth=gt, calib=sim.calib, radar_timestamps=stamps
    )
    truth = sim.radar_kinematics(sim.radar_times).velocity_sensor
    poses = pose_target(seq)
    # Prediction: the exact world velocity of the radar through H, turned into the radar frame
    # by the attitude through H too (the spline smooths the quaternions: a yaw wobble it removes
    # turns the forward speed into a lateral error of its own).
    dt = 0.005
    dense = np.arange(sim.gt_times[0], sim.gt_times[-1], dt)
    at = np.searchsorted(dense, sim.radar_times)
    v_smooth = _lowpass(sim.radar_kinematics(dense).velocity, dt)[at]
    q = Rotation.from_matrix(sim.trajectory.evaluate(dense).R_world_base).as_quat()
    flip = np.cumprod(np.where(np.einsum("ij,ij->i", q[1:], q[:-1]) < 0, -1.0, 1.0))
    q *= np.r_[1.0, flip][:, None]  # one hemisphere, so the components are smooth
    R_smooth = Rotation.from_quat(_lowpass(q, dt)[at]).as_matrix() @ sim.R_base_cascade
    e_pred = np.einsum("nji,nj->ni", R_smooth, v_smooth) - truth
    sigma_n = _slam_velocity_noise(0.1)
    inner = (sim.radar_times > 1.5) & (sim.radar_times < sim.radar_times[-1] - 1.5)  # spline ends
    rng = np.random.default_rng(1)
    noise = rng.normal(0, sigma_n, (200, *e_pred[inner].shape))
    # Perfect estimator: mae 0, mae_poses the pose target's own error.
    rng = np.random.default_rng(2)
    est = {
        "perfect": _estimate(truth),
        "noisy": _estimate(truth + rng.normal(0, 0.05, truth.shape)),
    }
    keep = {k: _estimate(np.where(inner[:, None], e.velocity, np.nan)) for k, e in est.items()}
    s = summarise(keep, truth, poses)
    assert s["perfect"]["mae"] == [0.0, 0.0, 0.0]
    predicted = np.abs(e_pred[inner] + noise).mean((0, 1))
    np.testing.assert_allclose(s["perfect"]["mae_poses"], predicted, rtol=0.1, atol=0.003)
    # The walk's bob at ~2 Hz is what the 1 Hz spline removes: the z error is the largest.
    assert s["perfect"]["mae_poses"][2] > max(s["perfect"]["mae_poses"][:2])
    assert s["perfect"]["mae_poses"][2] > 0.03
    # A noisy estimator: both scores, the second blurred by the same target error.
    n_est = rng.normal(0, 0.05, noise.shape)
    pred_noisy = np.abs(e_pred[inner] + noise + n_est).mean((0, 1))
    np.testing.assert_allclose(s["noisy"]["mae"], 0.05 * np.sqrt(2 / np.pi), rtol=0.2)
    np.testing.assert_allclose(s["noisy"]["mae_poses"], pred_noisy, rtol=0.15, atol=0.003)
