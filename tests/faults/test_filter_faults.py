"""The EKF under faults (docs/design.md §7, §11), through the public `egovel_jax.ekf` API, float32.

A 5-minute noisy sequence of the analytic trajectory (tests/test_ekf_trajectory.py: 200 Hz
IMU with 3DM-GX5-like noise and drifting biases, 5 Hz radar with a full random covariance per
frame) is run clean and with one fault at a time; the variants keep the clean run's shapes, so
one compiled filter serves them. Checked: finiteness, an exactly symmetric P that is positive
definite at every radar stamp (also over one hour, slow), gross outliers gated, a 10 s radar
dropout degrading gracefully and recovering within 2 s, IMU gaps bridged up to
`ekf.inputs.MAX_IMU_GAP` and refused beyond (a 2 s gap made the filter diverge for good),
NaN/inf IMU rows held, and the input checks' log lines (radar frames outside the IMU span,
non-finite velocities, bad covariances, long radar gaps). Rejections of malformed streams
(non-monotonic or duplicated stamps, shapes, a non-finite first sample) are in
tests/test_ekf.py::test_inputs_reject_bad_streams_with_clear_messages.

Positive definiteness in float32: P's condition number exceeds 1 / eps(float32) (its smallest
eigenvalue, a yaw/velocity combination, is ~1e-8 of its largest), so rounding alone can push
that eigenvalue below zero. `_assert_healthy` therefore checks definiteness to float32
resolution on every fault variant; the strict property over several seeds is
`test_float32_covariance_is_strictly_positive_definite_for_every_seed`, expected to fail until
the filter guards against it (see its reason).
"""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_ekf_trajectory import (
    NOISE,
    filter_params,
    radar_readings,
    simulate,
)

from egovel_jax import ekf

BIASES = dict(b_g0=(0.003, -0.002, 0.001), b_a0=(0.05, -0.04, 0.02))
RADAR_RATE = 5.0
RUN = ekf.jit_filter()
F32 = jnp.float32


def _sequence(duration: float, seed: int = 7):
    return simulate(duration, radar_std=0.05, vary_radar_cov=True, seed=seed, **BIASES, **NOISE)


def _params():
    return filter_params(F32, network_cov_weight=1.0)


def _run(seq, *, t_imu=None, gyro=None, accel=None, t_radar=None, z=None, valid=None, steps=None):
    inputs = ekf.make_filter_inputs(
        seq.t_imu if t_imu is None else t_imu,
        seq.gyro if gyro is None else gyro,
        seq.accel if accel is None else accel,
        seq.t_radar if t_radar is None else t_radar,
        seq.z if z is None else z,
        seq.radar_cov,
        valid,
        steps_per_interval=steps,
        dtype=F32,
    )
    ti = seq.truth_imu
    init = ekf.init_from_groundtruth(ti.q[0], ti.v_W[0], ti.p_W[0], dtype=F32)
    return jax.tree_util.tree_map(np.asarray, RUN(_params(), inputs, init))


EPS32 = float(np.finfo(np.float32).eps)


def _eigenvalues(out) -> np.ndarray:
    """(N, 12) eigenvalues of P at every radar stamp, ascending (float64 of the float32 P)."""
    return np.linalg.eigvalsh(out.radar_P.astype(np.float64))


def _assert_healthy(out):
    """Finite everywhere; P exactly symmetric at every radar stamp and positive definite to
    float32 resolution there (smallest eigenvalue > -8 eps32 x largest; a diverging or
    indefinite P fails this by orders of magnitude); positive variances at every IMU stamp."""
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(leaf))
    P = out.radar_P
    np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
    w = _eigenvalues(out)
    worst = int(np.argmin(w[:, 0] / w[:, -1]))
    assert np.all(w[:, 0] > -8.0 * EPS32 * w[:, -1]), (worst, w[worst, 0], w[worst, -1])
    assert np.all(out.imu_P_diag > 0)


def _errors(out, seq) -> np.ndarray:
    """(N,) |filter radar-frame velocity - truth| (m/s)."""
    return np.linalg.norm(out.radar_velocity - radar_readings(seq.truth_radar), axis=1)


@pytest.fixture(scope="module")
def five_minutes():
    seq = _sequence(300.0)
    clean = _run(seq)
    steps = None  # every variant below keeps (M, N, K), so the compiled filter is shared
    return seq, clean, steps


@pytest.mark.parametrize(
    "duration", [300.0, pytest.param(3600.0, marks=pytest.mark.slow, id="3600.0-slow")]
)
def test_long_float32_run_stays_finite_and_positive_definite(duration, five_minutes):
    """200 Hz IMU and 5 Hz radar in float32 (the 1 h case also runs, with the strict
    eigenvalue check, as tests/test_ekf.py::test_one_hour_float32_stays_finite_and_positive_
    definite)."""
    if duration == 300.0:
        seq, out, _ = five_minutes
    else:
        seq = _sequence(duration, seed=11)
        out = _run(seq)
    assert out.radar_velocity.shape[0] == int(duration * RADAR_RATE)
    _assert_healthy(out)
    err = _errors(out, seq)
    # Well inside the radar noise (0.05 m/s per axis) after the start-up transient, at the end too.
    assert err[25:].mean() < 0.05 and err[-100:].mean() < 0.05, (err[25:].mean(), err[-100:])


def test_float32_covariance_is_strictly_positive_definite_for_every_seed():
    smallest = {}
    for seed in range(7, 13):
        out = _run(_sequence(300.0, seed=seed))
        smallest[seed] = float(_eigenvalues(out)[:, 0].min())
    assert all(v > 0 for v in smallest.values()), smallest


def test_gross_outliers_are_gated(five_minutes):
    seq, clean, steps = five_minutes
    rng = np.random.default_rng(3)
    n = seq.t_radar.size
    idx = rng.choice(np.arange(10, n), size=n // 10, replace=False)
    z = seq.z.copy()
    z[idx] = radar_readings(seq.truth_radar)[idx] + rng.choice([-5.0, 5.0], size=(idx.size, 3))
    out = _run(seq, z=z, steps=steps)
    _assert_healthy(out)
    assert out.radar_gated[idx].all()
    others = np.setdiff1d(np.arange(n), idx)
    assert out.radar_gated[others].sum() <= clean.radar_gated.sum() + 3
    mae_clean = np.abs(clean.radar_velocity - radar_readings(seq.truth_radar)).mean()
    mae = np.abs(out.radar_velocity - radar_readings(seq.truth_radar)).mean()
    assert mae < 1.2 * mae_clean, (mae, mae_clean)


def test_ten_second_radar_dropout_degrades_gracefully_and_recovers(five_minutes):
    seq, clean, steps = five_minutes
    k0, k1 = 500, 550  # frames 500..549: 10 s without radar
    valid = np.ones(seq.t_radar.size, bool)
    valid[k0:k1] = False
    out = _run(seq, valid=valid, steps=steps)
    _assert_healthy(out)
    assert out.radar_invalid[k0:k1].all() and out.radar_applied[k1:].sum() > 0.99 * (
        seq.t_radar.size - k1
    )
    err, err_clean = _errors(out, seq), _errors(clean, seq)
    sigma = np.sqrt(np.trace(out.radar_velocity_cov, axis1=1, axis2=2))
    # Graceful: the uncertainty grows steadily through the dropout, the error stays within it
    # (3 sigma) and at the IMU-only level (well under 0.5 m/s after 10 s).
    assert np.all(np.diff(sigma[k0 - 1 : k1]) > 0)
    assert np.all(err[k0:k1] < 3.0 * sigma[k0:k1]) and err[k0:k1].max() < 0.5
    assert sigma[k1 - 1] > 3.0 * sigma[k0 - 1]
    # Recovery within 2 s of the radar's return: from then on, error and sigma are back at the
    # level of the run without the dropout.
    back = k1 + int(2.0 * RADAR_RATE)
    window = slice(back, back + 50)
    assert err[window].mean() < 1.25 * err_clean[window].mean() + 0.005
    clean_sigma = np.sqrt(np.trace(clean.radar_velocity_cov, axis1=1, axis2=2))
    assert np.all(sigma[window] < 1.5 * clean_sigma[window])


def test_nan_and_inf_imu_rows_are_held(five_minutes, caplog):
    seq, clean, steps = five_minutes
    rng = np.random.default_rng(4)
    m = seq.t_imu.size
    rows = rng.choice(np.arange(1, m), size=m // 100, replace=False)  # 1 % of the rows
    gyro, accel = seq.gyro.copy(), seq.accel.copy()
    gyro[rows[::2], rng.integers(0, 3)] = np.nan
    accel[rows[1::2], rng.integers(0, 3)] = np.inf
    with caplog.at_level(logging.WARNING, logger="egovel_jax.ekf.inputs"):
        out = _run(seq, gyro=gyro, accel=accel, steps=steps)
    assert f"IMU: {rows.size} of {m} samples invalid or not finite; holding" in caplog.text
    _assert_healthy(out)
    mae_clean = _errors(clean, seq).mean()
    assert _errors(out, seq).mean() < 1.2 * mae_clean


def test_short_imu_gap_is_bridged_and_a_two_second_gap_refused(five_minutes, caplog):
    seq, clean, _ = five_minutes
    # 0.4 s without IMU (two radar frames inside): bridged, logged, no loss of accuracy.
    gap = (seq.t_imu > 100.0) & (seq.t_imu < 100.4)
    with caplog.at_level(logging.WARNING, logger="egovel_jax.ekf.inputs"):
        out = _run(seq, t_imu=seq.t_imu[~gap], gyro=seq.gyro[~gap], accel=seq.accel[~gap])
    assert "IMU: 1 gaps longer than 10x the median step (0.0050 s), longest 0.400 s after " in (
        caplog.text
    )
    _assert_healthy(out)
    in_gap = (seq.t_radar > 100.0) & (seq.t_radar < 100.4)
    assert in_gap.sum() == 2 and out.radar_applied[in_gap].all()
    err, err_clean = _errors(out, seq), _errors(clean, seq)
    near = (seq.t_radar > 100.0) & (seq.t_radar < 110.0)
    assert err[near].max() < 2.0 * err_clean[near].max()
    assert err[seq.t_radar > 102.4].mean() < 1.1 * err_clean[seq.t_radar > 102.4].mean()
    # 2 s without IMU: propagating across it left the state ~1 m/s off, every later frame was
    # gated and the error kept growing (3 m/s 5 s later); so it is refused, saying where and
    # what to do.
    gap = (seq.t_imu > 100.0) & (seq.t_imu < 102.0)
    with pytest.raises(
        ValueError,
        match=r"imu_timestamps: a gap of 2\.000 s after t = 100\.000000 s \(sample 20000\), "
        r"expected at most max_imu_gap = 0\.5 s: .*split the sequence at the gap",
    ):
        _run(seq, t_imu=seq.t_imu[~gap], gyro=seq.gyro[~gap], accel=seq.accel[~gap])


def test_input_checks_log_what_the_filter_will_skip(caplog):
    seq = _sequence(20.0, seed=2)
    z, cov = seq.z.copy(), seq.radar_cov.copy()
    z[[3, 7]] = np.nan
    cov[5] = -cov[5]  # negative definite
    cov[6, 0, 1] += 1.0  # not symmetric
    t_radar = seq.t_radar.copy()
    # A 5 s hole in the radar stream (every interval is padded to it), which also pushes the
    # last frames past the end of the IMU log (the filter skips invalid frames: test_ekf.py).
    t_radar[40:] += 5.0
    after = t_radar > seq.t_imu[-1]
    with caplog.at_level(logging.WARNING, logger="egovel_jax.ekf.inputs"):
        x = ekf.make_filter_inputs(seq.t_imu, seq.gyro, seq.accel, t_radar, z, cov, dtype=F32)
    assert f"radar: {after.sum()} of 100 frames lie outside the IMU span" in caplog.text
    assert 10 < after.sum() < 50
    np.testing.assert_array_equal(np.asarray(x.radar_valid), ~after)
    assert "radar: 2 of 100 frames have a non-finite velocity (first: frame 3); skipped" in (
        caplog.text
    )
    assert "radar: 2 of 100 frames have a covariance that is not finite, symmetric and " in (
        caplog.text
    )
    assert "(first: frame 5)" in caplog.text
    assert "the longest interval between frames (ending at frame 40) holds" in caplog.text
