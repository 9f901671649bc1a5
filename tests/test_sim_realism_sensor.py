"""Sensor and IMU realism (docs/simulator.md): what the calib files do not tell the estimators.

References: the spherical-wave path |p + e| - |p| to each element by numpy norms; the rig's
pose and velocity by hand from the trajectory at the time a frame is taken, with the simulated
(not the written) extrinsic; the IMU's measurement equation term by term; the platform's own
steps and travelled distance for the impulses.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egovel_jax.sim import SequenceSimulator, SimConfig
from egovel_jax.sim.calib import EXTRINSIC_ERROR_DEG, EXTRINSIC_ERROR_M, element_patterns
from egovel_jax.sim.fmcw import element_gains, synthesize
from egovel_jax.sim.imu import HEEL_STRIKES, PAVING_JOINT_SPACING

SIM = SequenceSimulator("outdoors_run0", SimConfig.noiseless(duration=0.4))
GEOM = SIM.geom
T = GEOM.num_loops * GEOM.num_tx


def _path(r: float, az_deg: float, el_deg: float):
    az, el = np.radians(az_deg), np.radians(el_deg)
    u = np.array([[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]])
    return np.full((1, T), 2.0 * r), np.array([1.0 + 0j]), u


def test_near_field_is_the_spherical_wave_at_every_element():
    r = 1.3
    length, amp, u = _path(r, 30.0, 6.0)
    gains = element_gains(GEOM, length, u, u, near_field=True)
    plane = synthesize(GEOM, length, amp, u, u)
    near = synthesize(GEOM, length, amp, u, u, element_gain=gains)
    # The array phase convention (+2 pi u . e / lambda) is the path to an element at -e:
    # its exact length is |r u + e| (docs/design.md §3), the plane wave's r + u . e.
    p = r * u[0]

    def extra(yz):
        e = np.column_stack([np.zeros(len(yz)), yz])
        return np.linalg.norm(p + e, axis=1) - r - e @ u[0]

    want = np.exp(
        2j * np.pi * (extra(GEOM.tx_yz)[:, None] + extra(GEOM.rx_yz)[None, :]) / GEOM.wavelength
    )
    ratio = near[:, :, 3, 100] / plane[:, :, 3, 100]
    np.testing.assert_allclose(ratio, want, atol=2e-5)
    # Across the RX row (10 cm) at 2 m on boresight: |e|^2 / (2 r) = 0.64 wavelengths.
    length, amp, u = _path(2.0, 0.0, 0.0)
    _, g_rx = element_gains(GEOM, length, u, u, near_field=True)
    along = np.argsort(GEOM.rx_yz[:, 0])  # unwrap along the row, element to element
    spread = np.ptp(np.unwrap(np.angle(g_rx[along, 0]))) / (2 * np.pi)
    assert spread == pytest.approx(np.max(GEOM.rx_yz[:, 0]) ** 2 / 4.0 / GEOM.wavelength, rel=0.01)
    # Far away the wave is plane again.
    length, amp, u = _path(1e4, 30.0, 6.0)
    g_tx, g_rx = element_gains(GEOM, length, u, u, near_field=True)
    assert np.abs(np.angle(g_tx)).max() < 1e-3 and np.abs(np.angle(g_rx)).max() < 1e-3


def test_element_patterns_vanish_on_boresight_and_grow_off_it():
    pat = element_patterns()

    def virtual(az):
        length, _, u = _path(8.0, az, 0.0)
        g_tx, g_rx = element_gains(GEOM, length, u, u, patterns=pat)
        v = (g_tx[:, None, 0] * g_rx[None, :, 0]).ravel()
        return np.degrees(np.std(np.angle(v))), np.std(20 * np.log10(np.abs(v)))

    np.testing.assert_array_equal(virtual(0.0), (0.0, 0.0))  # where the calibration was measured
    ph45, db45 = virtual(45.0)
    assert 1.5 < ph45 < 5.0 and 0.2 < db45 < 1.0, (ph45, db45)
    assert virtual(15.0)[0] < 0.5 * virtual(60.0)[0]
    # The simulator applies them unless told not to: a frame differs, and not on boresight only.
    on = SequenceSimulator(
        "outdoors_run0", SimConfig.noiseless(duration=0.4, element_patterns=True)
    )
    fp = on.frame_paths(1)
    assert not np.allclose(on.adc_frame_complex(1, fp), SIM.adc_frame_complex(1, fp), atol=1e-3)


def test_extrinsic_error_and_stamp_offset_are_what_the_files_do_not_say():
    cfg = SimConfig.noiseless(duration=2.0, extrinsic_error=True, stamp_offset=True)
    sim = SequenceSimulator("longboard_run2", cfg)
    assert SimConfig.foreign().extrinsic_error and SimConfig.foreign().stamp_offset
    # The files are the default set's: the error is in the rig, not in what is written.
    written = sim.calib.T_base_cascade
    np.testing.assert_array_equal(written.matrix(), SIM.calib.T_base_cascade.matrix())
    truth = sim.truth()
    T_true = truth["T_base_cascade_true"]
    angle = np.degrees(Rotation.from_matrix(written.rotation.T @ T_true[:3, :3]).magnitude())
    assert EXTRINSIC_ERROR_DEG[0] <= angle <= EXTRINSIC_ERROR_DEG[1]
    shift = np.linalg.norm(T_true[:3, 3] - written.translation)
    assert EXTRINSIC_ERROR_M[0] <= shift <= EXTRINSIC_ERROR_M[1] + 1e-12
    late = truth["radar_timestamps"] - truth["radar_true_timestamps"]
    np.testing.assert_allclose(late, truth["radar_stamp_offset"], atol=1e-6)
    assert 0.005 <= float(truth["radar_stamp_offset"]) <= 0.030
    # A frame is taken by the true rig at the true time: a static echo's length and the truth's
    # velocity, by hand from the base trajectory.
    i = 6
    t_true = float(sim.radar_times[i])  # (truth["radar_true_timestamps"] - t0, to 1e-6 s)
    slots = t_true + sim.geom.slot_offsets
    base = sim.trajectory.evaluate(slots)
    p_radar = base.position + np.einsum("tij,j->ti", base.R_world_base, T_true[:3, 3])
    fp = sim.frame_paths(i)
    st = ~fp.moving & ~fp.ghost
    d = np.linalg.norm(fp.position[st][:, None] - p_radar[None], axis=2)
    np.testing.assert_allclose(fp.path_length[st], 2 * d, atol=1e-9)
    k = sim.trajectory.evaluate(np.array([t_true]))
    v_base = k.R_world_base[0].T @ k.velocity[0] + np.cross(k.omega_base[0], T_true[:3, 3])
    np.testing.assert_allclose(truth["radar_velocity"][i], T_true[:3, :3].T @ v_base, atol=1e-9)
    # ... which the written extrinsic, at the written stamp, gets wrong by cm/s on the road.
    kw = sim.trajectory.evaluate(np.array([truth["radar_timestamps"][i] - sim.t0]))
    v_w = written.rotation.T @ (
        kw.R_world_base[0].T @ kw.velocity[0] + np.cross(kw.omega_base[0], written.translation)
    )
    assert 0.02 < np.linalg.norm(v_w - truth["radar_velocity"][i]) < 0.3


def test_imu_scale_misalignment_and_the_measurement_equation():
    for grade, scale in (("tactical", 5e-4), ("consumer", 3e-3)):
        sim = SequenceSimulator("outdoors_run1", SimConfig(duration=3.0, imu_grade=grade))
        imu, t = sim.imu()
        for S in (t.accel_scale_misalignment, t.gyro_scale_misalignment):
            assert 0 < np.abs(np.diag(S)).max() < 5 * scale  # per-sequence draws of that size
            assert np.abs(S[~np.eye(3, dtype=bool)]).max() > 0
        # measured = (I + S) true + bias + vibration and impulses + white noise
        white = imu.accel - (t.specific_force @ (np.eye(3) + t.accel_scale_misalignment).T)
        white -= t.accel_bias + t.vibration_accel
        rate = 1 / np.median(np.diff(imu.timestamps))
        density = sim.imu_noise.accel_noise_density
        sigma = density * np.sqrt(rate)
        assert white.std() == pytest.approx(sigma, rel=0.06)
        assert np.abs(white.mean(0)).max() < 4 * sigma / np.sqrt(white.shape[0])  # no S g left
    off = SequenceSimulator("outdoors_run1", SimConfig(duration=1.0, imu_scale_misalignment=False))
    np.testing.assert_array_equal(off.imu()[1].accel_scale_misalignment, 0.0)


def test_heel_strikes_and_paving_joints():
    walk = SequenceSimulator("outdoors_run0", SimConfig(duration=8.0))
    imu, t = walk.imu()
    strikes = walk.impulse_times()
    steps = np.diff(strikes)
    # One per step of the gait (its ~2 Hz bob, tests/test_sim_trajectory.py).
    assert 1.4 < 1 / np.median(steps) < 2.8 and steps.min() > 0.3
    vib = np.linalg.norm(t.vibration_accel, axis=1)
    peak = HEEL_STRIKES["impulse_accel"]
    assert 0.6 * peak * 0.9 < vib.max() < 1.4 * peak * 1.2
    # The shock returns the hand to rest: no velocity is left over from it.
    dv = np.sum(t.vibration_accel[:-1] * np.diff(imu.timestamps)[:, None], axis=0)
    assert np.abs(dv).max() < 2e-3
    ride = SequenceSimulator("longboard_run2", SimConfig(duration=4.0))
    joints = ride.impulse_times()
    s = np.interp([ride.imu_times[0], ride.imu_times[-1]], ride._t_design, ride._s_design)
    assert joints.size == pytest.approx(abs(s[1] - s[0]) / PAVING_JOINT_SPACING, abs=1.5)
    quiet = SequenceSimulator("outdoors_run0", SimConfig(duration=8.0, imu_impulses=False))
    assert np.abs(quiet.imu()[1].vibration_accel).max() == 0.0


def test_coupling_drift_grows_from_the_calib_value_at_its_documented_rate():
    """The leakage of frame i is the calib file's times `1 + t_i / 60 s * delta` per channel
    (`coupling_gain`), exactly as the receiver adds it (checked on int16 output against the
    receiver's formula with numpy), with delta 2 % rms per minute (192 channels)."""
    from egovel_jax.sim.fmcw import Receiver
    from egovel_jax.sim.generate import COUPLING_DRIFT_PER_MINUTE

    sim = SequenceSimulator(
        "outdoors_run0", SimConfig.noiseless(duration=30.0, coupling_drift=True)
    )
    assert (
        SequenceSimulator("outdoors_run0", SimConfig.noiseless(duration=0.4)).coupling_gain(1)
        is None
    )
    np.testing.assert_array_equal(sim.coupling_gain(0), 1.0)
    i = sim.num_frames - 1
    minutes = (sim.radar_times[i] - sim.radar_times[0]) / 60.0
    g = sim.coupling_gain(i)
    rms = np.sqrt(np.mean(np.abs(g - 1.0) ** 2))
    assert rms == pytest.approx(COUPLING_DRIFT_PER_MINUTE * minutes, rel=0.15)  # 192 draws
    # Halfway, half the drift: linear in time.
    h = i // 2
    frac = (sim.radar_times[h] - sim.radar_times[0]) / (sim.radar_times[i] - sim.radar_times[0])
    np.testing.assert_allclose(sim.coupling_gain(h) - 1.0, frac * (g - 1.0), rtol=1e-9)
    # The receiver adds g * coupling (then the channel errors): an all-zero signal shows it.
    model = sim.receiver.model
    receiver = Receiver(model, thermal_noise=False)
    x = np.zeros((GEOM.num_tx, GEOM.num_rx, GEOM.num_loops, GEOM.num_samples), np.complex64)
    got = receiver(x, None, coupling_gain=g).astype(np.float64)
    want = g[:, :, None, None] * (model.coupling * model.error_factor())[:, :, None, :]
    want = np.clip(np.rint(np.stack([want.real, want.imag], -1)), -32768, 32767)
    assert np.max(np.abs(got - want)) <= 1.0  # float32 rounding at the .5 boundaries
    assert np.mean(got != want) < 1e-3
    undrifted = receiver(x, None).astype(np.float64)
    assert np.abs(got - undrifted).max() > 1.0  # the drift is visible in the counts
    # The truth file records the rates (what the calib file does not say).
    np.testing.assert_array_equal(sim.truth()["coupling_drift_per_minute"], sim.coupling_drift)
