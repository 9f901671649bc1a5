"""The error-state EKF against closed forms, an independent Kalman filter and the NumPy reference.

All sequences come from the analytic trajectory of test_ekf_trajectory.py (exact IMU and radar
readings, noise drawn from the filter's own model where a test needs it).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_ekf_trajectory import (
    GRAVITY_W,
    NOISE,
    P_IMU_RADAR,
    R_IMU_RADAR,
    filter_params,
    radar_readings,
    simulate,
    stamps,
)

from egovel_jax import ekf, so3
from egovel_jax.ekf.reference import measurement_jacobian_closed_form, run_filter_reference

# Most tests use one input shape (12 s of 200 Hz IMU, 60 radar frames, 88 steps per interval)
# so that they share one compiled filter per dtype: compiling dominates the test time.
DURATION = 12.0
STEPS = 88
# The plain call (test_jit_matches_the_plain_call) runs with XLA's defaults.
OPTS = ekf.CPU_COMPILER_OPTIONS
RUN = jax.jit(ekf.run_filter, compiler_options=OPTS)
VMAP_RUN = jax.jit(jax.vmap(ekf.run_filter, in_axes=(None, 0, 0)), compiler_options=OPTS)


def _inputs(seq, dtype=None, **kw):
    kw.setdefault("steps_per_interval", STEPS)
    return ekf.make_filter_inputs(
        seq.t_imu, seq.gyro, seq.accel, seq.t_radar, seq.z, seq.radar_cov, dtype=dtype, **kw
    )


def _init(seq, dtype=None, **kw):
    ti = seq.truth_imu
    return ekf.init_from_groundtruth(ti.q[0], ti.v_W[0], ti.p_W[0], dtype=dtype, **kw)


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


# --- measurement Jacobian -------------------------------------------------------------------------


def test_autodiff_jacobian_matches_closed_form_and_finite_differences(rng, x64):
    params = filter_params()
    jac = jax.jit(ekf.measurement_jacobian, compiler_options=OPTS)
    model = jax.jit(
        lambda st, dx, g: ekf.measurement_model(params, ekf.inject_error(st, dx), g),
        compiler_options=OPTS,
    )
    for k in range(5):
        q = Rotation.random(random_state=k).as_quat()
        state = ekf.NavState(
            q_WI=jnp.asarray(q),
            v_W=jnp.asarray(rng.normal(size=3) * 3.0),
            p_W=jnp.zeros(3),
            b_g=jnp.asarray(rng.normal(size=3) * 0.01),
            b_a=jnp.asarray(rng.normal(size=3) * 0.1),
        )
        gyro = jnp.asarray(rng.normal(size=3))
        H = np.asarray(jac(params, state, gyro))
        H_closed = measurement_jacobian_closed_form(
            Rotation.from_quat(q).as_matrix(), np.asarray(state.v_W), R_IMU_RADAR, P_IMU_RADAR
        )
        np.testing.assert_allclose(H, H_closed, atol=1e-12)
        h = 1e-6
        H_fd = np.stack(
            [
                (np.asarray(model(state, h * e, gyro)) - np.asarray(model(state, -h * e, gyro)))
                / (2 * h)
                for e in np.eye(12)
            ],
            axis=1,
        )
        np.testing.assert_allclose(H, H_fd, atol=1e-8)


# --- a linear-Gaussian special case -------------------------------------------------------------


def _linear_kf(t_imu, accel, t_radar, z, R_WI, R_IR, x0, P0, q_a, q_ba, R_meas, g_W):
    """Textbook Kalman filter on x = [v_W, b_a] for a platform at fixed attitude R_WI.

    x' = F x + u with F = [[I, -R dt], [0, I]], u = (R a_m - g_W) dt, Q = diag(q_a dt I,
    q_ba dt I); z = [R_IR^T R^T, 0] x + noise. Steps end at every IMU and radar stamp and use the
    accelerometer interpolated at the step midpoint, as the filter under test does.
    """
    x, P = x0.copy(), P0.copy()
    H = np.hstack([R_IR.T @ R_WI.T, np.zeros((3, 3))])
    events = sorted(
        [(tt, 0, i) for i, tt in enumerate(t_imu)] + [(tt, 1, j) for j, tt in enumerate(t_radar)]
    )
    out_x, out_P, out_nis, out_ll = [], [], [], []
    t_prev = t_imu[0]
    for tt, kind, j in events:
        dt = tt - t_prev
        if dt > 0:
            mid = 0.5 * (tt + t_prev)
            a = np.array([np.interp(mid, t_imu, accel[:, c]) for c in range(3)])
            F = np.eye(6)
            F[0:3, 3:6] = -R_WI * dt
            u = np.concatenate([(R_WI @ a - g_W) * dt, np.zeros(3)])
            x = F @ x + u
            P = F @ P @ F.T + np.diag([q_a * dt] * 3 + [q_ba * dt] * 3)
            t_prev = tt
        if kind == 1:
            S = H @ P @ H.T + R_meas
            y = z[j] - H @ x
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ y
            IKH = np.eye(6) - K @ H
            P = IKH @ P @ IKH.T + K @ R_meas @ K.T
            nis = y @ np.linalg.solve(S, y)
            out_x.append(x.copy())
            out_P.append(P.copy())
            out_nis.append(nis)
            out_ll.append(-0.5 * (nis + np.log(np.linalg.det(S)) + 3 * np.log(2 * np.pi)))
    return np.array(out_x), np.array(out_P), np.array(out_nis), np.array(out_ll)


def test_linear_gaussian_case_matches_independent_kalman_filter(x64):
    """With the attitude known and fixed the EKF is exactly a linear Kalman filter.

    Gyro reads exactly 0, the gyro bias is known to be 0 (P0 and its random walk are 0) and the
    attitude is known (P0 = 0, no gyro noise): then dtheta and db_g stay exactly 0, the attitude
    never changes, and with p_IR = 0 the measurement z = R_IR^T R^T v is linear in [v, b_a].
    The nominal/error split then reproduces the linear filter on [v, b_a] exactly.
    """
    rng = np.random.default_rng(3)
    t_imu, t_radar = stamps(DURATION)
    R_WI = Rotation.from_euler("ZYX", [0.7, 0.2, -0.3]).as_matrix()
    a_W = np.stack([np.sin(t_imu), 0.5 * np.cos(0.7 * t_imu), 0.2 * np.sin(2 * t_imu)], axis=1)
    b_a = np.array([0.05, -0.03, 0.08])
    accel = (a_W + GRAVITY_W) @ R_WI + b_a + rng.normal(size=a_W.shape) * 0.01
    gyro = np.zeros_like(accel)
    v_true = np.cumsum(a_W, axis=0) / 200.0
    v_radar = np.stack([np.interp(t_radar, t_imu, v_true[:, c]) for c in range(3)], axis=1)
    R_meas = np.array([[0.01, 0.002, 0.0], [0.002, 0.02, -0.001], [0.0, -0.001, 0.015]])
    z = v_radar @ R_WI @ R_IMU_RADAR + rng.multivariate_normal(np.zeros(3), R_meas, t_radar.size)

    q_a, q_ba = 0.02**2, 0.01**2
    params = ekf.make_params(
        gyro_noise_density=0.0,
        accel_noise_density=np.sqrt(q_a),
        gyro_bias_random_walk=0.0,
        accel_bias_random_walk=np.sqrt(q_ba),
        R_imu_radar=R_IMU_RADAR,
        p_imu_radar=np.zeros(3),
        gate_threshold=np.inf,
        measurement_covariance=R_meas,
    )
    v0 = np.array([0.3, -0.2, 0.1])
    init = ekf.init_from_groundtruth(
        Rotation.from_matrix(R_WI).as_quat(),
        v0,
        tilt_std=0.0,
        yaw_std=0.0,
        velocity_std=0.5,
        gyro_bias_std=0.0,
        accel_bias_std=0.1,
    )
    inputs = ekf.make_filter_inputs(t_imu, gyro, accel, t_radar, z, steps_per_interval=STEPS)
    out = _np(RUN(params, inputs, init))

    P0 = np.diag([0.25] * 3 + [0.01] * 3)
    x, P, nis, ll = _linear_kf(
        t_imu,
        accel,
        t_radar,
        z,
        R_WI,
        R_IMU_RADAR,
        np.concatenate([v0, np.zeros(3)]),
        P0,
        q_a,
        q_ba,
        R_meas,
        GRAVITY_W,
    )
    assert np.all(out.radar_applied)
    np.testing.assert_allclose(out.radar_state.v_W, x[:, 0:3], atol=1e-9)
    np.testing.assert_allclose(out.radar_state.b_a, x[:, 3:6], atol=1e-9)
    idx = np.r_[3:6, 9:12]
    np.testing.assert_allclose(out.radar_P[:, idx][:, :, idx], P, atol=1e-9)
    np.testing.assert_allclose(out.radar_nis, nis, atol=1e-9)
    np.testing.assert_allclose(out.radar_log_likelihood, ll, atol=1e-9)
    # The attitude and gyro-bias parts stayed exactly fixed.
    np.testing.assert_array_equal(out.radar_P[:, 0:3, :], 0.0)
    np.testing.assert_allclose(
        out.imu_state.q_WI, np.broadcast_to(init.state.q_WI, (t_imu.size, 4)), atol=1e-15
    )


# --- the NumPy reference ------------------------------------------------------------------------


def _faulty_sequence():
    """A noisy 12 s sequence with every special case the schedule and the update handle."""
    seq = simulate(
        DURATION,
        radar_std=0.05,
        vary_radar_cov=True,
        b_g0=(0.003, -0.002, 0.001),
        b_a0=(0.05, -0.04, 0.02),
        seed=5,
        **NOISE,
    )
    t_radar = seq.t_radar.copy()
    z = seq.z.copy()
    cov = seq.radar_cov.copy()
    valid = np.ones(t_radar.size, dtype=bool)
    t_radar[0] = -0.05  # before the first IMU sample: invalid
    t_radar[-1] = seq.t_imu[-1] + 0.1  # after the last: invalid
    valid[5:10] = False  # a 1 s dropout
    z[15, 0] += 10.0  # a gross outlier: gated
    z[20] = np.nan  # a NaN measurement: invalid
    cov[25] = np.nan  # a NaN covariance with alpha > 0: invalid
    cov[27] = -10.0 * cov[27]  # a negative-definite covariance: S not PD, invalid
    t_radar[30] = seq.t_imu[np.searchsorted(seq.t_imu, t_radar[30])]  # on an IMU stamp
    t_radar[31] = t_radar[30]  # a duplicated frame
    z[31], cov[31] = z[30], cov[30]
    gyro = seq.gyro.copy()
    gyro[300] = np.nan  # a NaN IMU row: held
    imu_valid = np.ones(seq.t_imu.size, dtype=bool)
    imu_valid[700] = False
    raw = dict(
        imu_timestamps=seq.t_imu,
        gyro=gyro,
        accel=seq.accel,
        radar_timestamps=t_radar,
        radar_velocity=z,
        radar_covariance=cov,
        radar_valid=valid,
        imu_valid=imu_valid,
    )
    return seq, raw


FAULTY_PARAMS = dict(network_cov_weight=0.5, network_cov_scale=1.2)


def _compare(out, ref, rtol, atol_state, atol_cov):
    s, r = out.imu_state, ref.imu_state
    sign = np.sign(np.sum(s.q_WI * r.q_WI, axis=1, keepdims=True))
    np.testing.assert_allclose(s.q_WI * sign, r.q_WI, atol=atol_state)
    for name in ("v_W", "p_W", "b_g", "b_a"):
        np.testing.assert_allclose(
            getattr(s, name), getattr(r, name), atol=atol_state, err_msg=name
        )
    np.testing.assert_allclose(out.imu_P_diag, ref.imu_P_diag, rtol=rtol, atol=atol_cov)
    np.testing.assert_allclose(out.radar_P, ref.radar_P, rtol=rtol, atol=atol_cov)
    for name in ("radar_applied", "radar_gated", "radar_invalid"):
        np.testing.assert_array_equal(getattr(out, name), getattr(ref, name), err_msg=name)
    for name in ("radar_predicted", "radar_innovation", "radar_velocity"):
        np.testing.assert_allclose(
            getattr(out, name), getattr(ref, name), atol=atol_state, err_msg=name
        )
    np.testing.assert_allclose(
        out.radar_innovation_cov, ref.radar_innovation_cov, rtol=rtol, atol=atol_cov
    )
    np.testing.assert_allclose(
        out.radar_velocity_cov, ref.radar_velocity_cov, rtol=rtol, atol=atol_cov
    )
    applied = np.asarray(ref.radar_applied)
    np.testing.assert_allclose(
        np.asarray(out.radar_measurement_cov)[applied],
        ref.radar_measurement_cov[applied],
        rtol=rtol,
        atol=atol_cov,
    )
    np.testing.assert_allclose(out.radar_nis, ref.radar_nis, rtol=rtol, atol=100 * atol_state)
    np.testing.assert_allclose(out.log_likelihood, ref.log_likelihood, rtol=rtol)


@pytest.fixture(scope="module")
def faulty():
    seq, raw = _faulty_sequence()
    with jax.enable_x64(True):
        ref = run_filter_reference(filter_params(**FAULTY_PARAMS), init=_init(seq), **raw)
    return seq, raw, ref


@pytest.fixture(scope="module")
def faulty_float32(faulty):
    seq, raw, _ = faulty
    params = filter_params(**FAULTY_PARAMS, dtype=jnp.float32)
    inputs = ekf.make_filter_inputs(**raw, steps_per_interval=STEPS, dtype=jnp.float32)
    init = _init(seq, dtype=jnp.float32)
    return params, inputs, init, _np(RUN(params, inputs, init))


def test_reference_float64_matches_tightly(faulty, x64):
    seq, raw, ref = faulty
    # The scenario holds what it should: a gated outlier, invalid frames, the rest applied.
    assert ref.radar_gated[15] and ref.radar_gated.sum() == 1
    assert ref.radar_invalid[[0, 5, 6, 7, 8, 9, 20, 25, 27, 59]].all()
    assert ref.radar_applied.sum() > 45
    inputs = ekf.make_filter_inputs(**raw, steps_per_interval=STEPS)
    out = _np(RUN(filter_params(**FAULTY_PARAMS), inputs, _init(seq)))
    _compare(out, ref, rtol=1e-9, atol_state=1e-10, atol_cov=1e-14)


def test_reference_float32_matches_to_float32_tolerance(faulty, faulty_float32):
    ref = faulty[2]
    out = faulty_float32[3]
    assert out.imu_P_diag.dtype == np.float32
    _compare(out, ref, rtol=5e-3, atol_state=2e-4, atol_cov=1e-8)


def test_faults_leave_the_filter_finite_and_P_positive_definite(faulty, faulty_float32):
    """Dropout, a 10 m/s outlier, NaN/inf measurements, bad covariances, float32."""
    seq = faulty[0]
    out = faulty_float32[3]
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(leaf))
    assert out.radar_gated[15] and out.radar_gated.sum() == 1
    assert np.all(out.radar_invalid[[0, 5, 9, 20, 25, 27, 59]])
    assert np.all(out.radar_applied.astype(int) + out.radar_gated + out.radar_invalid == 1)
    np.testing.assert_array_equal(out.radar_innovation[[0, 5, 20, 25, 27]], 0.0)
    P = out.radar_P
    np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
    assert np.linalg.eigvalsh(P.astype(np.float64)).min() > 0
    assert np.all(out.imu_P_diag > 0)
    # The outlier did not move the estimate: the velocity error stays at the noise level.
    err = np.abs(out.radar_velocity - radar_readings(seq.truth_radar))
    assert err[12:19].max() < 0.2, err[12:19].max()


# --- batched runs: propagation alone, consistency, vmap -----------------------------------------

MC_RUNS = 16
RATES = (100.0, 200.0, 400.0)
P0_STD = dict(
    tilt_std=0.01, yaw_std=0.01, velocity_std=0.05, gyro_bias_std=0.005, accel_bias_std=0.05
)


@pytest.fixture(scope="module")
def batched_runs():
    """One vmapped filter run (one compilation) over 19 sequences of different lengths.

    Runs 0-15: 17-20 s with every noise drawn from the filter's model, including the initial
    error (drawn from P0). Runs 16-18: 10 s of noise-free IMU at 100, 200 and 400 Hz, started
    at the truth, with every radar frame invalid (propagation alone). The batch is padded.
    """
    with jax.enable_x64(True):
        params = filter_params(network_cov_weight=1.0)
        rng = np.random.default_rng(10)
        seqs, singles, inits = [], [], []
        for r in range(MC_RUNS):
            b_g0 = rng.normal(size=3) * P0_STD["gyro_bias_std"]
            b_a0 = rng.normal(size=3) * P0_STD["accel_bias_std"]
            seq = simulate(
                20.0 - (r % 4),
                radar_std=0.05,
                vary_radar_cov=True,
                b_g0=b_g0,
                b_a0=b_a0,
                seed=100 + r,
                **NOISE,
            )
            at_truth = ekf.init_from_groundtruth(
                seq.truth_imu.q[0], seq.truth_imu.v_W[0], b_g=b_g0, b_a=b_a0, **P0_STD
            )
            dx0 = rng.multivariate_normal(np.zeros(12), np.asarray(at_truth.P))
            seqs.append(seq)
            singles.append(_inputs(seq, steps_per_interval=None))
            inits.append(
                ekf.FilterInit(ekf.inject_error(at_truth.state, jnp.asarray(dx0)), at_truth.P)
            )
        for rate in RATES:
            seq = simulate(10.0, imu_rate=rate)
            seqs.append(seq)
            singles.append(
                _inputs(seq, radar_valid=np.zeros(seq.t_radar.size, bool), steps_per_interval=None)
            )
            inits.append(_init(seq))
        batch = ekf.stack_filter_inputs(singles)
        init = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *inits)
        out = _np(VMAP_RUN(params, batch, init))
        no_radar = batch._replace(radar_valid=jnp.zeros_like(batch.radar_valid))
        out_imu = _np(VMAP_RUN(params, no_radar, init))
    return params, seqs, singles, inits, out, out_imu


def test_propagation_reproduces_truth_with_second_order_convergence(batched_runs):
    """Noise-free IMU, no radar: the nominal state follows the truth, error ~ dt^2."""
    _, seqs, _, _, out, _ = batched_runs
    errors = []
    for i in range(MC_RUNS, MC_RUNS + len(RATES)):
        ti, m = seqs[i].truth_imu, seqs[i].t_imu.size
        R = Rotation.from_quat(out.imu_state.q_WI[i, :m]).as_matrix()
        att = Rotation.from_matrix(np.einsum("nji,njk->nik", ti.R, R)).as_rotvec()
        v_err = np.abs(out.imu_state.v_W[i, :m] - ti.v_W).max()
        errors.append((v_err, np.linalg.norm(att, axis=1).max()))
    (v1, a1), (v2, a2), (v4, a4) = errors
    # Midpoint rule: halving dt divides the error by 4.
    assert 3.5 < v1 / v2 < 4.5 and 3.5 < v2 / v4 < 4.5, errors
    assert 3.5 < a1 / a2 < 4.5 and 3.5 < a2 / a4 < 4.5, errors
    # At 200 Hz, after 10 s of motion (up to ~3 m/s and ~0.5 rad/s): small in absolute terms.
    assert v2 < 5e-5 and a2 < 1e-6, errors


def _global_error(state, truth_R, v_true, bg_true, ba_true):
    """[dtheta, dv, db_g, db_a] = truth - estimate, dtheta = Log(R_true R^T) (world frame)."""
    R = Rotation.from_quat(state.q_WI).as_matrix()
    dtheta = Rotation.from_matrix(np.einsum("...ij,...kj->...ik", truth_R, R)).as_rotvec()
    return np.concatenate(
        [dtheta, v_true - state.v_W, bg_true - state.b_g, ba_true - state.b_a], axis=-1
    )


def test_nees_and_nis_are_consistent_and_updates_beat_imu_only(batched_runs):
    """Bar-Shalom's Monte Carlo consistency tests on the 12-dim error at radar stamps."""
    from scipy.stats import chi2

    _, seqs, _, _, out, out_imu = batched_runs
    seqs = seqs[:MC_RUNS]
    n = min(s.t_radar.size for s in seqs)
    nees = np.zeros((MC_RUNS, n))
    for r, seq in enumerate(seqs):
        st = jax.tree_util.tree_map(lambda a, r=r: a[r, :n], out.radar_state)
        tr = seq.truth_radar
        e = _global_error(st, tr.R[:n], tr.v_W[:n], seq.b_g_radar[:n], seq.b_a_radar[:n])
        nees[r] = np.einsum("ni,nij,nj->n", e, np.linalg.inv(out.radar_P[r, :n]), e)
    assert out.radar_applied[:MC_RUNS, :n].mean() > 0.99
    # NEES averaged over the runs at each stamp: inside its 95 % band at >= 90 % of the stamps.
    lo, hi = chi2.ppf([0.025, 0.975], MC_RUNS * 12) / MC_RUNS
    inside = np.mean((nees.mean(0) > lo) & (nees.mean(0) < hi))
    assert inside >= 0.9, (inside, nees.mean())
    # NIS is white for a consistent filter: its overall mean lies in the 99 % band of the mean.
    nis = out.radar_nis[:MC_RUNS, :n].ravel()
    lo, hi = chi2.ppf([0.005, 0.995], 3 * nis.size) / nis.size
    assert lo < nis.mean() < hi, nis.mean()

    # The radar updates hold the velocity far below the IMU-only drift.
    def velocity_rms(o):
        err = [o.radar_state.v_W[r, :n] - seqs[r].truth_radar.v_W[:n] for r in range(MC_RUNS)]
        return np.sqrt(np.mean(np.square(err)))

    assert velocity_rms(out) < 0.05 * velocity_rms(out_imu), (
        velocity_rms(out),
        velocity_rms(out_imu),
    )


def test_vmap_over_padded_sequences_matches_the_reference(batched_runs, x64):
    """Sequences of different lengths, padded and batched, each equal the NumPy reference."""
    params, seqs, singles, inits, out, _ = batched_runs
    for r in (0, 3):  # the longest and the shortest noisy run
        seq, x, init = seqs[r], singles[r], inits[r]
        ref = run_filter_reference(
            params,
            seq.t_imu,
            seq.gyro,
            seq.accel,
            seq.t_radar,
            seq.z,
            seq.radar_cov,
            np.ones(seq.t_radar.size, bool),
            init,
        )
        m, n = x.num_imu, x.num_radar
        mine = jax.tree_util.tree_map(lambda a, r=r: a[r], out)
        np.testing.assert_allclose(mine.imu_state.v_W[:m], ref.imu_state.v_W, atol=1e-10)
        np.testing.assert_allclose(mine.imu_P_diag[:m], ref.imu_P_diag, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(mine.radar_velocity[:n], ref.radar_velocity, atol=1e-10)
        np.testing.assert_allclose(mine.radar_P[:n], ref.radar_P, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(mine.log_likelihood, ref.log_likelihood, rtol=1e-10)
        np.testing.assert_allclose(mine.final.P, ref.final.P, rtol=1e-9, atol=1e-15)
        # Padded IMU samples carry the final state; padded radar frames are skipped.
        pad_v = mine.imu_state.v_W[m:]
        np.testing.assert_allclose(
            pad_v, np.broadcast_to(ref.final.state.v_W, pad_v.shape), atol=1e-10
        )
        assert np.all(mine.radar_invalid[n:]) and not np.any(mine.radar_applied[n:])


def test_jit_matches_the_plain_call(faulty, x64):
    seq, raw, _ = faulty
    params = filter_params(**FAULTY_PARAMS)
    inputs = ekf.make_filter_inputs(**raw, steps_per_interval=STEPS)
    plain = _np(ekf.run_filter(params, inputs, _init(seq)))
    jitted = _np(RUN(params, inputs, _init(seq)))
    for a, b in zip(
        jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(jitted), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


# --- gradients -----------------------------------------------------------------------------------


def _loss(params, inputs, init, z_true):
    """Radar-frame velocity error plus a little innovation NLL, as a tuning loss would be."""
    out = ekf.run_filter(params, inputs, init)
    err = jnp.sum((out.radar_velocity - z_true) ** 2, axis=-1)
    return jnp.mean(err) - 1e-3 * out.log_likelihood


@pytest.mark.slow  # 25-30 s; the gradient against differences also in test_ekf_optimized and
# test_ekf_updates (each update): `make test-slow`
def test_grad_through_a_sequence_matches_finite_differences(x64):
    seq = simulate(
        DURATION, radar_std=0.05, vary_radar_cov=True, seed=4, b_a0=(0.03, 0.0, -0.02), **NOISE
    )
    z = seq.z.copy()
    z[10] = np.nan  # faulty frames must not poison the gradient
    valid = np.ones(z.shape[0], dtype=bool)
    valid[20:25] = False
    inputs = ekf.make_filter_inputs(
        seq.t_imu,
        seq.gyro,
        seq.accel,
        seq.t_radar,
        z,
        seq.radar_cov,
        valid,
        steps_per_interval=STEPS,
    )
    z_true = radar_readings(seq.truth_radar)
    params = filter_params(network_cov_weight=0.5, gate_threshold=1e6)  # no gate decision flips
    init = _init(seq)
    grad = jax.jit(jax.grad(_loss), compiler_options=OPTS)(params, inputs, init, z_true)
    leaves = jax.tree_util.tree_leaves(grad)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves)

    def loss_np(p):  # the same loss from the shared compiled filter
        out = RUN(p, inputs, init)
        err = np.sum((np.asarray(out.radar_velocity) - z_true) ** 2, axis=-1)
        return np.mean(err) - 1e-3 * float(out.log_likelihood)

    # Directional derivatives along random directions, each field scaled to its magnitude.
    rng = np.random.default_rng(0)
    for _ in range(3):
        direction = jax.tree_util.tree_map(
            lambda p: jnp.asarray(rng.normal(size=p.shape) * (np.abs(np.asarray(p)) + 1e-3)), params
        )
        # No step along the step-function gate or along fields that are infinite (off).
        direction = direction._replace(gate_threshold=jnp.zeros(()))
        direction = jax.tree_util.tree_map(
            lambda d, p: jnp.where(jnp.isfinite(p), d, 0.0), direction, params
        )
        analytic = sum(
            float(jnp.sum(g * d))
            for g, d in zip(leaves, jax.tree_util.tree_leaves(direction), strict=True)
        )
        h = 1e-5

        def shifted(sign, direction=direction, h=h):
            return jax.tree_util.tree_map(lambda p, u: p + sign * h * u, params, direction)

        numeric = (loss_np(shifted(1.0)) - loss_np(shifted(-1.0))) / (2 * h)
        np.testing.assert_allclose(analytic, numeric, rtol=2e-5, atol=1e-9)


# --- inputs and initialisation -------------------------------------------------------------------


def test_inputs_reject_bad_streams_with_clear_messages():
    t, tr = stamps(2.0)
    g = np.zeros((t.size, 3))
    z = np.zeros((tr.size, 3))
    with pytest.raises(ValueError, match=r"imu_timestamps: expected strictly increasing.*index 5"):
        bad = t.copy()
        bad[5] = bad[4]
        ekf.make_filter_inputs(bad, g, g, tr, z)
    with pytest.raises(ValueError, match=r"gyro: expected shape"):
        ekf.make_filter_inputs(t, g[:, :2], g, tr, z)
    with pytest.raises(ValueError, match=r"accel: expected \d+ rows"):
        ekf.make_filter_inputs(t, g, g[:-1], tr, z)
    with pytest.raises(ValueError, match=r"radar_timestamps: expected non-decreasing.*index 3"):
        bad = tr.copy()
        bad[3] = bad[2] - 0.01
        ekf.make_filter_inputs(t, g, g, bad, z)
    with pytest.raises(ValueError, match=r"radar_velocity: expected"):
        ekf.make_filter_inputs(t, g, g, tr, z[:-1])
    with pytest.raises(ValueError, match=r"radar_valid: expected shape"):
        ekf.make_filter_inputs(t, g, g, tr, z, radar_valid=np.ones(3, bool))
    with pytest.raises(ValueError, match=r"steps_per_interval: expected at least"):
        ekf.make_filter_inputs(t, g, g, tr, z, steps_per_interval=5)
    with pytest.raises(ValueError, match=r"first IMU sample"):
        bad = g.copy()
        bad[0, 0] = np.nan
        ekf.make_filter_inputs(t, bad, g, tr, z)
    with pytest.raises(ValueError, match=r"imu_timestamps: expected at least 2"):
        ekf.make_filter_inputs(t[:1], g[:1], g[:1], tr, z)
    with pytest.raises(ValueError, match=r"measurement_covariance"):
        ekf.make_params(measurement_covariance=np.ones(2))
    with pytest.raises(ValueError, match=r"at most one"):
        ekf.make_params(R_imu_radar=np.eye(3), q_imu_radar=[0.0, 0.0, 0.0, 1.0])
    q = Rotation.from_matrix(R_IMU_RADAR).as_quat()
    np.testing.assert_allclose(
        np.asarray(ekf.make_params(q_imu_radar=q).R_imu_radar), R_IMU_RADAR, atol=1e-6
    )
    # run_filter refuses mixed dtypes and batched inputs with a message naming the field.
    x = ekf.make_filter_inputs(t, g, g + [0.0, 0.0, 9.81], tr, z)
    init = ekf.init_from_groundtruth([0.0, 0.0, 0.0, 1.0], np.zeros(3))
    bad_init = init._replace(P=init.P.astype(jnp.float16))
    with pytest.raises(ValueError, match=r"params.*expected dtype float16"):
        ekf.run_filter(ekf.make_params(), x, bad_init)
    batched = ekf.stack_filter_inputs([x, x])
    with pytest.raises(ValueError, match=r"jax.vmap"):
        ekf.run_filter(ekf.make_params(), batched, init)


def test_schedule_covers_the_span_and_logs_what_it_changed(caplog):
    t, tr = stamps(3.0)
    tr = np.concatenate([[-1.0], tr, [t[4]], [10.0]])  # before, on an IMU stamp, after
    tr.sort()
    g = np.zeros((t.size, 3))
    g[10] = np.nan
    with caplog.at_level("WARNING", logger="egovel_jax.ekf.inputs"):
        x = ekf.make_filter_inputs(t, g, g, tr, np.zeros((tr.size, 3)), dtype=jnp.float32)
    assert "outside the IMU span" in caplog.text and "holding the previous" in caplog.text
    valid = np.asarray(x.radar_valid)
    assert not valid[0] and not valid[-1] and valid[1:-1].all()
    assert not bool(x.imu_valid[10]) and np.all(np.isfinite(np.asarray(x.gyro)))
    s = x.schedule
    dt = np.asarray(s.slot_dt, dtype=np.float64)
    np.testing.assert_allclose(dt.sum(), t[-1] - t[0], rtol=1e-6)
    # Each IMU stamp's slot ends exactly at that stamp (float64 end times from the slot lengths).
    ends = np.concatenate([[0.0], np.cumsum(dt.ravel())])
    np.testing.assert_allclose(ends[np.asarray(s.imu_slot)], t - t[0], atol=1e-5)
    # Each interval ends at its radar stamp.
    radar_ends = np.cumsum(dt.sum(axis=1))[:-1]
    np.testing.assert_allclose(radar_ends, np.clip(tr, t[0], t[-1]) - t[0], atol=1e-5)
    # No radar at all: one interval over the whole span; the data-only start has zero velocity.
    x0 = ekf.make_filter_inputs(t, g * 0.0, g * 0.0 + [0.0, 0.0, 9.81], [], np.zeros((0, 3)))
    assert x0.schedule.slot_dt.shape == (1, t.size - 1) and x0.num_radar == 0
    init = ekf.init_from_data(ekf.make_params(), x0)
    np.testing.assert_array_equal(np.asarray(init.state.v_W), 0.0)
    np.testing.assert_allclose(np.asarray(init.state.q_WI), [0.0, 0.0, 0.0, 1.0], atol=1e-7)


def test_init_from_data_levels_and_uses_the_first_radar_velocity(x64):
    t, tr = stamps(2.0)
    R_WI = Rotation.from_euler("ZYX", [1.0, 0.15, -0.1]).as_matrix()
    accel = np.broadcast_to(GRAVITY_W @ R_WI, (t.size, 3))  # static: reads R^T g
    gyro = np.broadcast_to([0.02, -0.01, 0.03], (t.size, 3))
    params = filter_params()
    v_W = np.array([1.0, -0.5, 0.2])
    state = ekf.NavState(
        jnp.asarray(Rotation.from_matrix(R_WI).as_quat()),
        jnp.asarray(v_W),
        jnp.zeros(3),
        jnp.zeros(3),
        jnp.zeros(3),
    )
    z0 = np.asarray(ekf.measurement_model(params, state, jnp.asarray(gyro[0])))
    z = np.broadcast_to(z0, (tr.size, 3)).copy()
    z[0] = np.nan  # the first valid frame is used
    inputs = ekf.make_filter_inputs(t, gyro, accel, tr, z)
    # The accelerometer reads gravity alone while the gyro turns (levelling from the
    # accelerometer is under test here; with the motion, tests/test_ekf_init.py).
    init = jax.jit(
        functools.partial(ekf.init_from_data, level_with_motion=False), compiler_options=OPTS
    )(params, inputs)
    R0 = np.asarray(so3.quat_to_matrix(init.state.q_WI))
    # Gravity direction in the IMU frame matches; yaw is 0 (the x axis has no east component
    # beyond the tilt: the heading of R0's x axis projected on the ground is east).
    np.testing.assert_allclose(R0.T @ [0, 0, 1], R_WI.T @ [0, 0, 1], atol=1e-12)
    assert abs(np.arctan2(R0[1, 0], R0[0, 0])) < 1e-12
    # The state reproduces the measurement it was built from.
    np.testing.assert_allclose(
        ekf.measurement_model(params, init.state, jnp.asarray(gyro[0])), z0, atol=1e-12
    )
    P0 = np.asarray(init.P)
    np.testing.assert_allclose(np.diag(P0)[[0, 2, 3, 6, 9]], [0.03**2, 1e-3**2, 0.25, 1e-4, 0.01])


@pytest.mark.slow
def test_one_hour_float32_stays_finite_and_positive_definite():
    seq = simulate(3600.0, radar_std=0.05, vary_radar_cov=True, seed=11, scale=0.5, **NOISE)
    params = filter_params(network_cov_weight=1.0, dtype=jnp.float32)
    out = RUN(params, _inputs(seq, dtype=jnp.float32), _init(seq, dtype=jnp.float32))
    P = np.asarray(out.radar_P, dtype=np.float64)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(out))
    assert np.linalg.eigvalsh(P).min() > 0
    err = np.abs(np.asarray(out.radar_velocity) - radar_readings(seq.truth_radar))
    assert err[-1000:].mean() < 0.05
