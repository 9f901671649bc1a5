"""The optimised filter (two-level scan, structured Phi, rematerialised covariance step) against
the straightforward NumPy per-step reference on the same inputs (docs/design.md §7, §10), and
the discrete model both implement against derivations that share no code or formula with them.

`egovel_jax.ekf.reference.run_filter_reference` runs one Python iteration per IMU step with dense
12x12 matrices in float64; `run_filter` in float32 must agree with it to float32 tolerance, one
sequence and a vmapped batch of padded sequences alike, and its gradient (whose backward pass
recomputes each covariance step) must equal finite differences of the reference and the plain,
not rematerialised autodiff of the changed scan.

What the reference comparison proves, and what it does not: the reference types the same
discrete equations again (Phi = I + F dt, Qd = G Qc G^T dt, the closed-form H), so agreement
shows that the optimised scan computes those equations, not that they are the right ones. That
is checked here separately: Phi and Qd against the exact discretisation (Van Loan, a matrix
exponential by `scipy.linalg.expm`) of the continuous error-state model written from the
kinematics, and H against central differences of a measurement function written with
`scipy.spatial.transform.Rotation` (no `so3`, no `inject_error`). Accuracy against the truth of
a simulated trajectory is `tests/test_ekf_trajectory.py`'s.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation
from test_ekf_trajectory import NOISE, filter_params, radar_readings, simulate

from egovel_jax import ekf
from egovel_jax.ekf import filter as filter_module
from egovel_jax.ekf.reference import measurement_jacobian_closed_form, run_filter_reference

STEPS = 88  # one interval shape for every sequence here: one compilation per function


def _params(dtype=None, **overrides):
    return filter_params(dtype, **{"network_cov_weight": 0.5, **overrides})


def _sequence(duration, seed):
    seq = simulate(
        duration,
        radar_std=0.05,
        vary_radar_cov=True,
        b_g0=(0.002, -0.001, 0.003),
        b_a0=(0.04, -0.03, 0.02),
        seed=seed,
        **NOISE,
    )
    z = seq.z.copy()
    z[7, 1] += 5.0  # an outlier for the gate
    valid = np.ones(z.shape[0], dtype=bool)
    valid[3] = False
    return seq, z, valid


def _reference(params, seq, z, valid, init):
    with jax.enable_x64(True):
        return run_filter_reference(
            params, seq.t_imu, seq.gyro, seq.accel, seq.t_radar, z, seq.radar_cov, valid, init
        )


def _inputs(seq, z, valid, dtype):
    return ekf.make_filter_inputs(
        seq.t_imu,
        seq.gyro,
        seq.accel,
        seq.t_radar,
        z,
        seq.radar_cov,
        valid,
        steps_per_interval=STEPS,
        dtype=dtype,
    )


def _init(seq, dtype=None):
    ti = seq.truth_imu
    return ekf.init_from_groundtruth(ti.q[0], ti.v_W[0], ti.p_W[0], dtype=dtype)


def _assert_matches(out, ref, m, n):
    """float32 run (first m IMU stamps, n frames) against the float64 reference."""
    s, r = out.imu_state, ref.imu_state
    sign = np.sign(np.sum(s.q_WI[:m] * r.q_WI, axis=1, keepdims=True))
    np.testing.assert_allclose(s.q_WI[:m] * sign, r.q_WI, atol=2e-5)
    np.testing.assert_allclose(s.v_W[:m], r.v_W, atol=2e-4)
    np.testing.assert_allclose(s.p_W[:m], r.p_W, atol=2e-3)
    np.testing.assert_allclose(s.b_a[:m], r.b_a, atol=2e-4)
    np.testing.assert_allclose(out.imu_P_diag[:m], ref.imu_P_diag, rtol=5e-3, atol=1e-8)
    np.testing.assert_allclose(out.radar_P[:n], ref.radar_P, rtol=5e-3, atol=1e-8)
    np.testing.assert_allclose(out.radar_velocity[:n], ref.radar_velocity, atol=2e-4)
    np.testing.assert_allclose(out.radar_nis[:n], ref.radar_nis, rtol=5e-3, atol=2e-2)
    for name in ("radar_applied", "radar_gated", "radar_invalid"):
        np.testing.assert_array_equal(getattr(out, name)[:n], getattr(ref, name), err_msg=name)
    np.testing.assert_allclose(out.final.P, ref.final.P, rtol=5e-3, atol=1e-8)


@pytest.fixture(scope="module")
def sequences():
    """Three noisy sequences of different lengths with a dropout and a gated outlier."""
    return [_sequence(d, seed) for d, seed in ((6.0, 1), (4.5, 2), (5.2, 3))]


def test_float32_filter_matches_the_numpy_reference(sequences):
    seq, z, valid = sequences[0]
    params = _params(dtype=jnp.float32)
    init = _init(seq, jnp.float32)
    out = jax.tree_util.tree_map(
        np.asarray, ekf.jit_filter()(params, _inputs(seq, z, valid, jnp.float32), init)
    )
    ref = _reference(_params(), seq, z, valid, _init(seq))
    assert out.imu_P_diag.dtype == np.float32
    assert ref.radar_gated[7] and ref.radar_invalid[3] and ref.radar_applied.sum() >= 25
    _assert_matches(out, ref, seq.t_imu.size, seq.t_radar.size)
    # Both track the truth (so the comparison is not between two wrong answers).
    assert np.abs(out.radar_velocity - radar_readings(seq.truth_radar))[5:].max() < 0.2


def test_vmapped_float32_batch_matches_the_reference_per_sequence(sequences):
    params = _params(dtype=jnp.float32)
    batch = ekf.stack_filter_inputs([_inputs(s, z, v, jnp.float32) for s, z, v in sequences])
    inits = [_init(s, jnp.float32) for s, _, _ in sequences]
    init = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *inits)
    run = ekf.jit_filter(jax.vmap(ekf.run_filter, in_axes=(None, 0, 0)))
    out = jax.tree_util.tree_map(np.asarray, run(params, batch, init))
    for i, (seq, z, valid) in enumerate(sequences):
        ref = _reference(_params(), seq, z, valid, _init(seq))
        mine = jax.tree_util.tree_map(lambda a, i=i: a[i], out)
        _assert_matches(mine, ref, seq.t_imu.size, seq.t_radar.size)
        # Padding after the end of a shorter sequence is inert.
        assert not np.any(mine.radar_applied[seq.t_radar.size :])


def _loss_jax(params, inputs, init, truth):
    out = ekf.run_filter(params, inputs, init)
    err = jnp.sum((out.radar_velocity - truth) ** 2, axis=-1)
    return jnp.mean(err) - 1e-3 * out.log_likelihood


def _loss_reference(params, seq, z, valid, init, truth):
    ref = _reference(params, seq, z, valid, init)
    err = np.sum((ref.radar_velocity - truth) ** 2, axis=-1)
    return float(np.mean(err) - 1e-3 * ref.log_likelihood)


def _plain_propagate_covariance(P0, N6, Qd):
    """The covariance scan without the rematerialised step (plain reverse-mode autodiff)."""

    def step(P, transition):
        n6, q = transition
        P = filter_module._transform(P, n6) + q
        return P, jnp.diagonal(P)

    return jax.lax.scan(step, P0, (N6, Qd))


def test_gradient_matches_finite_differences_of_the_reference(sequences, x64):
    seq, z, valid = sequences[1]
    params = _params(gate_threshold=1e6)  # no gate decision flips under the perturbations
    inputs = _inputs(seq, z, valid, None)
    init = _init(seq)
    truth = radar_readings(seq.truth_radar)
    grad = ekf.jit_filter(jax.grad(_loss_jax))(params, inputs, init, jnp.asarray(truth))
    leaves = [np.asarray(g) for g in jax.tree_util.tree_leaves(grad)]
    assert all(np.all(np.isfinite(g)) for g in leaves)
    assert np.abs(np.asarray(grad.gyro_noise_density)).max() > 0  # the noise model matters

    # Directional derivatives against central differences of the float64 NumPy reference.
    rng = np.random.default_rng(0)
    for _ in range(2):
        direction = jax.tree_util.tree_map(
            lambda p: np.asarray(rng.normal(size=p.shape) * (np.abs(np.asarray(p)) + 1e-3)),
            params,
        )
        # No step along the step-function gate or along fields that are infinite (off).
        direction = direction._replace(gate_threshold=np.zeros(()))
        direction = jax.tree_util.tree_map(
            lambda d, p: np.where(np.isfinite(np.asarray(p)), d, 0.0), direction, params
        )
        analytic = sum(
            float(np.sum(g * d))
            for g, d in zip(leaves, jax.tree_util.tree_leaves(direction), strict=True)
        )
        # Central differences' truncation error is O(h^2): at 1e-5 it reached 2.3e-5 of the
        # derivative along one of these directions; float64 round-off is still far below at 2e-6.
        h = 2e-6

        def shifted(sign, direction=direction, h=h):
            return jax.tree_util.tree_map(
                lambda p, u: np.asarray(p) + sign * h * u, params, direction
            )

        numeric = (
            _loss_reference(shifted(1.0), seq, z, valid, init, truth)
            - _loss_reference(shifted(-1.0), seq, z, valid, init, truth)
        ) / (2 * h)
        np.testing.assert_allclose(analytic, numeric, rtol=2e-5, atol=1e-9)


def test_rematerialised_covariance_step_has_the_plain_gradient(rng):
    """The one changed function: its value and VJP equal plain autodiff of the same scan."""
    k = 41
    R = np.linalg.qr(rng.normal(size=(k, 3, 3)))[0]
    f_W = rng.normal(size=(k, 3)) * 3.0
    dt = np.full(k, 5e-3)
    dt[-3:] = 0.0  # padded steps
    params = _params(dtype=jnp.float32)
    A = rng.normal(size=(12, 12))
    P0 = jnp.asarray(A @ A.T * 1e-2 + np.eye(12) * 1e-3, jnp.float32)
    args = tuple(jnp.asarray(x, jnp.float32) for x in (R, f_W, dt))
    W = jnp.asarray(rng.normal(size=(12, 12)), jnp.float32)
    Wd = jnp.asarray(rng.normal(size=(k, 12)), jnp.float32)

    def loss(propagate, P0, R, f_W, dt, params):
        N6 = filter_module._transition_rows(R, f_W, dt)
        Qd = filter_module._process_noise(params, R, dt)
        P, diag = propagate(P0, N6, Qd)
        return jnp.sum(W * P) + jnp.sum(Wd * diag) * 1e-2

    def grads(propagate):
        fn = jax.jit(jax.value_and_grad(lambda *a: loss(propagate, *a), argnums=(0, 1, 2, 3, 4)))
        return jax.tree_util.tree_leaves(fn(P0, *args, params))

    new, plain = grads(filter_module._propagate_covariance), grads(_plain_propagate_covariance)
    assert len(new) == len(plain) and any(np.abs(np.asarray(g)).max() > 0 for g in new[1:])
    for a, b in zip(new, plain, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-12)


# --- the discrete model against independent derivations ---------------------------------------


def _continuous_error_model(R, f_W, s_g, s_a, s_bg, s_ba):
    """F and G Qc G^T of the continuous-time error state [dtheta, dv, db_g, db_a], written from
    the kinematics (world-frame attitude error, R_true = Exp(dtheta) R; true biases b + db):

        d/dt dtheta = -R db_g - R n_g          (the gyro error, rotated to W)
        d/dt dv     = dtheta x (R a) - R db_a - R n_a = -[R a]x dtheta - R db_a - R n_a
        d/dt db_g   = n_bg,   d/dt db_a = n_ba

    with white noises of densities s_g, s_a, s_bg, s_ba (per axis).
    """
    F = np.zeros((12, 12))
    F[0:3, 6:9] = -R
    F[3:6, 0:3] = np.array([np.cross(e, f_W) for e in np.eye(3)]).T  # column j: e_j x f_W
    F[3:6, 9:12] = -R
    G = scipy.linalg.block_diag(R, R, np.eye(3), np.eye(3))
    Qc = np.diag(np.concatenate([s_g, s_a, s_bg, s_ba]) ** 2)
    return F, G @ Qc @ G.T


def _van_loan(F, GQG, dt):
    """Exact Phi = expm(F dt) and Qd = int_0^dt expm(F s) GQG expm(F s)^T ds (Van Loan 1978)."""
    n = F.shape[0]
    M = np.block([[-F, GQG], [np.zeros((n, n)), F.T]]) * dt
    E = scipy.linalg.expm(M)
    Phi = E[n:, n:].T
    return Phi, Phi @ E[:n, n:]


def test_transition_and_process_noise_are_the_first_order_van_loan_discretisation(rng, x64):
    """The filter's Phi, Qd and one covariance step against the exact discretisation of the
    continuous model. Their errors, relative to the size of the step's change (Phi - I, and Qd in
    correlation units: D^-1 (Qd - Qd_exact) D^-1 with D^2 = diag(Qd_exact)), are O(dt): they
    shrink 10-fold when dt does. A wrong sign, block or rotation (R^T for R) leaves an O(1)
    relative error, which does not shrink."""
    s_g, s_a = np.array([9e-5, 2e-4, 5e-5]), np.array([1e-3, 3e-3, 2e-3])  # anisotropic
    s_bg, s_ba = np.array([1e-5, 3e-5, 2e-5]), np.array([1e-4, 2e-4, 5e-4])
    params = _params()._replace(
        gyro_noise_density=jnp.asarray(s_g),
        accel_noise_density=jnp.asarray(s_a),
        gyro_bias_random_walk=jnp.asarray(s_bg),
        accel_bias_random_walk=jnp.asarray(s_ba),
    )
    A = rng.normal(size=(12, 12))
    P0 = A @ A.T * 1e-3 + np.eye(12) * 1e-4
    for k in range(3):
        R = Rotation.random(random_state=k).as_matrix()
        f_W = rng.normal(size=3) * 4.0 + np.array([0.0, 0.0, 9.81])
        F, GQG = _continuous_error_model(R, f_W, s_g, s_a, s_bg, s_ba)
        errors = []
        for dt in (2e-2, 2e-3):
            Rb, fb, dtb = jnp.asarray(R[None]), jnp.asarray(f_W[None]), jnp.asarray([dt])
            N6 = filter_module._transition_rows(Rb, fb, dtb)
            Qd = np.asarray(filter_module._process_noise(params, Rb, dtb))[0]
            P1 = np.asarray(filter_module._transform(jnp.asarray(P0)[None], N6))[0] + Qd
            Phi = np.eye(12)
            Phi[:6] += np.asarray(N6)[0]
            Phi_x, Qd_x = _van_loan(F, GQG, dt)
            P1_x = Phi_x @ P0 @ Phi_x.T + Qd_x
            d = 1.0 / np.sqrt(np.diag(Qd_x))
            errors.append(
                [
                    np.abs(Phi - Phi_x).max() / np.abs(Phi_x - np.eye(12)).max(),
                    np.abs(d[:, None] * (Qd - Qd_x) * d[None, :]).max(),
                    np.abs(P1 - P1_x).max() / np.abs(P1_x - P0).max(),
                ]
            )
        coarse, fine = np.asarray(errors)
        assert np.all(fine < 5e-3), fine  # small at 500 Hz ...
        np.testing.assert_allclose(coarse / fine, 10.0, rtol=0.1)  # ... and first order in dt


def _measurement_scipy(q_WI, v_W, b_g, gyro, R_IR, p_IR, dx):
    """z = R_IR^T (R_true^T v_true + (gyro - b_g_true) x p_IR) at the state x (+) dx, with
    R_true = Exp(dtheta) R_WI (world-frame error), written with scipy's rotations."""
    R_true = Rotation.from_rotvec(dx[0:3]) * Rotation.from_quat(q_WI)
    w = gyro - (b_g + dx[6:9])
    return R_IR.T @ (R_true.inv().apply(v_W + dx[3:6]) + np.cross(w, p_IR))


def test_measurement_jacobian_matches_differences_of_an_independent_model(rng, x64):
    params = _params()
    R_IR, p_IR = np.asarray(params.R_imu_radar), np.asarray(params.p_imu_radar)
    for k in range(4):
        q = Rotation.random(random_state=10 + k).as_quat()  # scipy: scalar-last, as NavState
        v, b_g, gyro = rng.normal(size=3) * 3.0, rng.normal(size=3) * 0.01, rng.normal(size=3)
        state = ekf.NavState(
            q_WI=jnp.asarray(q),
            v_W=jnp.asarray(v),
            p_W=jnp.zeros(3),
            b_g=jnp.asarray(b_g),
            b_a=jnp.zeros(3),
        )
        h = 1e-6
        H_fd = np.stack(
            [
                (
                    _measurement_scipy(q, v, b_g, gyro, R_IR, p_IR, h * e)
                    - _measurement_scipy(q, v, b_g, gyro, R_IR, p_IR, -h * e)
                )
                / (2 * h)
                for e in np.eye(12)
            ],
            axis=1,
        )
        z = np.asarray(ekf.measurement_model(params, state, jnp.asarray(gyro)))
        np.testing.assert_allclose(z, _measurement_scipy(q, v, b_g, gyro, R_IR, p_IR, np.zeros(12)))
        H = np.asarray(ekf.measurement_jacobian(params, state, jnp.asarray(gyro)))
        np.testing.assert_allclose(H, H_fd, atol=1e-8)
        R_WI = Rotation.from_quat(q).as_matrix()
        H_ref = measurement_jacobian_closed_form(R_WI, v, R_IR, p_IR)  # what the reference uses
        np.testing.assert_allclose(H_ref, H_fd, atol=1e-8)
