"""The three radar updates of `egovel_jax.ekf.updates` (EKF, iterated EKF, unscented).

References, all independent of the code under test: filterpy's `UnscentedKalmanFilter` for the
unscented update, the MAP estimate by scipy's Levenberg-Marquardt (with a scipy measurement
model) for the iterated one, the NumPy loop of `ekf.reference` (its own closed-form chart
Jacobian and sigma-point loops) for whole sequences, central finite differences for the
gradients, unbatched calls for vmap. Most tests work on one update (`radar_update`), which
compiles in a fraction of the time of the whole filter.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from test_ekf_trajectory import P_IMU_RADAR, R_IMU_RADAR, filter_params, radar_readings, simulate

from egovel_jax import ekf
from egovel_jax.ekf.model import measurement_in_chart
from egovel_jax.ekf.reference import run_filter_reference
from egovel_jax.ekf.updates import UKF_ALPHA, UpdateConfig, radar_update, unscented_weights

# Compiling is nearly all of these tests' time and the inputs are tiny: XLA's backend at -O0
# compiles in about half the time (the results agree to rounding, as the assertions need).
OPTS = {**ekf.CPU_COMPILER_OPTIONS, "xla_backend_optimization_level": 0}
CONFIGS = {
    "ekf": UpdateConfig("ekf"),
    "iekf": UpdateConfig("iekf", iekf_iterations=3),
    "ukf": UpdateConfig("ukf"),
}


def h_np(q, v, b_g, gyro, dx):
    """z = R_IR^T (R^T v + (gyro - b_g) x p_IR) at x (+) dx, with scipy's rotations."""
    q, v, b_g, gyro, dx = (np.array(x, dtype=np.float64) for x in (q, v, b_g, gyro, dx))
    R = Rotation.from_rotvec(dx[0:3]).as_matrix() @ Rotation.from_quat(q).as_matrix()
    w = gyro - b_g - dx[6:9]
    return R_IMU_RADAR.T @ (R.T @ (v + dx[3:6]) + np.cross(w, P_IMU_RADAR))


def _case(seed, attitude_sigma=0.2, velocity_sigma=0.3, meas_sigma=0.05, offset=None):
    """A random prior (state, P), a gyro reading and a measurement from a state drawn from it."""
    rng = np.random.default_rng(seed)
    q = Rotation.random(random_state=seed).as_quat()
    v = rng.normal(size=3) * 2.0
    b_g = rng.normal(size=3) * 1e-3
    gyro = rng.normal(size=3) * 0.5
    sig = np.concatenate([np.full(3, attitude_sigma), np.full(3, velocity_sigma), np.full(6, 1e-2)])
    A = rng.normal(size=(12, 12)) * 0.3 + np.eye(12)
    C = A @ A.T
    d = 1.0 / np.sqrt(np.diag(C))
    P = (C * d[:, None] * d[None, :]) * sig[:, None] * sig[None, :]
    dx_true = np.linalg.cholesky(P) @ rng.normal(size=12) if offset is None else offset
    z = h_np(q, v, b_g, gyro, dx_true) + rng.normal(size=3) * meas_sigma
    state = ekf.NavState(
        q_WI=jnp.asarray(q), v_W=jnp.asarray(v), p_W=jnp.zeros(3), b_g=jnp.asarray(b_g),
        b_a=jnp.zeros(3),
    )  # fmt: skip
    frame = (jnp.asarray(z), jnp.eye(3), jnp.asarray(True), jnp.asarray(gyro))
    return state, jnp.asarray(P), frame, dx_true


def _update(params, state, P, frame, config):
    source = ekf.initial_source_state(jnp.float64)
    return radar_update(params, state, P, source, frame, config)


_UPDATE = jax.jit(_update, static_argnames="config", compiler_options=OPTS)


def _reset_np(P, dtheta):
    G = np.eye(12)
    G[0:3, 0:3] += 0.5 * np.array(
        [[0, -dtheta[2], dtheta[1]], [dtheta[2], 0, -dtheta[0]], [-dtheta[1], dtheta[0], 0]]
    )
    return G @ P @ G.T


@pytest.mark.parametrize("alpha, beta, kappa", [(UKF_ALPHA, 2.0, 0.0), (1.0, 0.0, 1.0)])
def test_unscented_update_matches_filterpy(x64, alpha, beta, kappa):
    """One UKF update on the same error-state model as filterpy's UnscentedKalmanFilter.

    filterpy holds the 12-dim error state (mean 0, covariance P) and is given the same
    measurement function h(x (+) dx) (scipy rotations here); its predict with an identity
    model and Q = 0 only forms the sigma points. This checks the sigma points, weights,
    moments, gain and covariance update, and the injection and reset around them (done
    here in NumPy); it does not check that the unscented update suits the filter (that is
    the sequence test below) nor the robust rules (shared with the EKF and tested there).
    """
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    params = filter_params(gate_threshold=np.inf)
    config = UpdateConfig("ukf", ukf_alpha=alpha, ukf_beta=beta, ukf_kappa=kappa)
    points = MerweScaledSigmaPoints(12, alpha=alpha, beta=beta, kappa=kappa)
    wm, wc, _ = unscented_weights(alpha, beta, kappa)
    np.testing.assert_allclose(wm, points.Wm, rtol=1e-14)
    np.testing.assert_allclose(wc, points.Wc, rtol=1e-14)
    for seed in range(3):
        state, P, frame, _ = _case(seed, attitude_sigma=0.3)
        q, v, b_g = (np.asarray(x) for x in (state.q_WI, state.v_W, state.b_g))
        gyro = np.asarray(frame[3])
        kf = UnscentedKalmanFilter(
            dim_x=12, dim_z=3, dt=1.0, points=points, fx=lambda x, dt: x,
            hx=lambda dx, q=q, v=v, b_g=b_g, gyro=gyro: h_np(q, v, b_g, gyro, dx),
        )  # fmt: skip
        kf.x, kf.P, kf.Q = np.zeros(12), np.asarray(P).copy(), np.zeros((12, 12))
        kf.predict()
        kf.update(np.asarray(frame[0]), R=np.asarray(params.measurement_covariance))

        new, P_new, _, info = _UPDATE(params, state, P, frame, config)
        assert bool(info.applied)
        np.testing.assert_allclose(info.innovation, kf.y, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(info.innovation_cov, kf.S, rtol=1e-9, atol=1e-14)
        R_new = Rotation.from_rotvec(kf.x[0:3]) * Rotation.from_quat(q)
        assert (Rotation.from_quat(np.asarray(new.q_WI)) * R_new.inv()).magnitude() < 1e-9
        np.testing.assert_allclose(new.v_W, v + kf.x[3:6], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(new.b_g, b_g + kf.x[6:9], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(P_new, _reset_np(kf.P, kf.x[0:3]), rtol=1e-8, atol=1e-15)


def _map_estimate(state, P, frame, R):
    """argmin_dx |dx|^2_P^-1 + |z - h(x (+) dx)|^2_R^-1 (the IEKF's fixed point), by scipy's
    Levenberg-Marquardt on the whitened residuals; and that cost (halved)."""
    q, v, b_g, gyro, z = (np.asarray(x) for x in (*state[:2], state.b_g, frame[3], frame[0]))
    Lp, Lr = np.linalg.cholesky(np.asarray(P)), np.linalg.cholesky(R)

    def residuals(dx):
        r = z - h_np(q, v, b_g, gyro, dx)
        return np.concatenate([np.linalg.solve(Lp, dx), np.linalg.solve(Lr, r)])

    res = least_squares(residuals, np.zeros(12), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return res.x, lambda dx: 0.5 * float(np.sum(residuals(dx) ** 2))


def _error_state(state, new):
    """new (-) state as a 12-vector (rotation vector of R_new R^T, then the additive parts)."""
    dq = Rotation.from_quat(np.asarray(new.q_WI)) * Rotation.from_quat(np.asarray(state.q_WI)).inv()
    add = [np.asarray(b) - np.asarray(a) for a, b in zip(state[1:], new[1:], strict=True)]
    return np.concatenate([dq.as_rotvec(), add[0], add[2], add[3]])


def test_iterated_update_converges_where_the_ekf_linearisation_fails(x64):
    """A 45 deg attitude error seen by an accurate radar: h is far from linear over the prior.

    The error is about an axis normal to the velocity (observable from the radar-frame
    velocity) and the velocity prior is tight, so the measurement pins the attitude down. The
    iterated update is Gauss-Newton on the MAP cost in the chart of the prior: with enough
    iterations it must reach the minimum found by scipy's Levenberg-Marquardt (on an
    independent h), every iteration must get closer to it, and 3 iterations must already beat
    the single EKF update on the cost and on the error to the true state (the EKF update
    leaves about 35 deg of it).
    """
    q = Rotation.from_euler("ZYX", [0.4, 0.1, -0.05]).as_quat()
    v, gyro = np.array([2.5, 0.8, 0.1]), np.array([0.05, -0.02, 0.3])
    axis = np.cross(v, [0.0, 0.0, 1.0]) + 0.2 * np.cross(v, np.cross(v, [0.0, 0.0, 1.0]))
    dx_true = np.concatenate([np.deg2rad(45.0) * axis / np.linalg.norm(axis), np.zeros(9)])
    sigma = np.concatenate([np.full(3, 0.8), np.full(3, 0.02), np.full(3, 1e-3), np.full(3, 1e-2)])
    P = jnp.asarray(np.diag(sigma**2))
    state = ekf.NavState(
        q_WI=jnp.asarray(q), v_W=jnp.asarray(v), p_W=jnp.zeros(3), b_g=jnp.zeros(3),
        b_a=jnp.zeros(3),
    )  # fmt: skip
    z = h_np(q, v, np.zeros(3), gyro, dx_true)
    frame = (jnp.asarray(z), jnp.eye(3), jnp.asarray(True), jnp.asarray(gyro))
    params = filter_params(gate_threshold=np.inf, measurement_covariance=0.01**2)
    dx_map, cost = _map_estimate(state, P, frame, np.asarray(params.measurement_covariance))
    dist, costs, errors = [], [], []
    for it in (1, 3, 8):
        new = _UPDATE(params, state, P, frame, UpdateConfig("iekf", iekf_iterations=it))[0]
        dx = _error_state(state, new)
        dist.append(np.linalg.norm(dx - dx_map))
        costs.append(cost(dx))
        errors.append(np.linalg.norm(dx - dx_true))
    assert np.all(np.diff(dist) < 0), dist
    assert dist[-1] < 1e-6 * np.linalg.norm(dx_map), dist
    assert costs[1] < 1e-3 * costs[0], costs
    assert errors[0] > 0.5 and errors[1] < 1e-2 * errors[0], errors


def test_chart_jacobian_in_closed_form_is_the_autodiff_one(x64, rng):
    """The iterated update's H_i = d h(x (+) dx) / d dx (closed form through J_l) against
    forward-mode autodiff of h(x (+) dx), from dx = 0 (the Taylor branch) to 70 deg; and its
    h against scipy's rotations."""
    params = filter_params()
    state, _, frame, _ = _case(5)
    gyro = frame[3]
    chart = jax.jit(lambda d: measurement_in_chart(params, state, gyro, d), compiler_options=OPTS)
    autodiff = jax.jit(
        jax.jacfwd(lambda d: ekf.measurement_model(params, ekf.inject_error(state, d), gyro)),
        compiler_options=OPTS,
    )
    for scale in (0.0, 1e-4, 1e-2, 0.3, 1.2):
        dx = jnp.asarray(rng.normal(size=12) * scale)
        z, H = chart(dx)
        np.testing.assert_allclose(H, autodiff(dx), atol=1e-12)
        np.testing.assert_allclose(z, h_np(state.q_WI, state.v_W, state.b_g, gyro, dx), atol=1e-12)


def test_one_iteration_is_the_ekf_update_bit_for_bit(x64):
    params = filter_params(**ekf.ROBUST_DEFAULTS)
    state, P, frame, _ = _case(3)
    a = _UPDATE(params, state, P, frame, UpdateConfig("ekf"))
    b = _UPDATE(params, state, P, frame, UpdateConfig("iekf", iekf_iterations=1))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def _loss(theta, state, P, frame, base, config):
    """A scalar of every output of one update; theta: log sigma of R, a shift of v and of z."""
    params = base._replace(measurement_covariance=jnp.exp(2.0 * theta[0]) * jnp.eye(3))
    state = state._replace(v_W=state.v_W + theta[1:4])
    frame = (frame[0] + theta[4:7], *frame[1:])
    new, P_new, _, info = _update(params, state, P, frame, config)
    out = (new.v_W, new.q_WI, info.velocity, info.velocity_cov, info.innovation_cov, P_new)
    return sum(jnp.sum(jnp.sin(3.0 * x)) for x in out) + info.log_likelihood, info.robust_weight


def _gradient_cases():
    """Three priors and frames, each with an outlying axis (its Huber weight above 1), so that
    the robust factors are on the gradient's path; and theta at the nominal values."""
    cases = [_case(seed, attitude_sigma=0.05, velocity_sigma=0.02)[:3] for seed in (11, 12, 13)]
    cases = [(st, P, (fr[0] + jnp.array([0.0, 2.0, 0.0]), *fr[1:])) for st, P, fr in cases]
    return cases, jnp.concatenate([jnp.log(jnp.array([0.05])), jnp.zeros(6)])


@functools.cache
def _value_and_grad(kind, batched=False):
    loss = functools.partial(_loss, base=filter_params(**ekf.ROBUST_DEFAULTS), config=CONFIGS[kind])
    fn = jax.value_and_grad(loss, has_aux=True)
    fn = jax.vmap(fn, in_axes=(None, 0, 0, 0)) if batched else fn
    return jax.jit(fn, compiler_options=OPTS)


@pytest.mark.parametrize("kind", list(CONFIGS))
def test_update_gradient_matches_central_differences(x64, kind):
    """jax.grad of one update against central differences (float64, h = 1e-6)."""
    cases, theta = _gradient_cases()
    vg = _value_and_grad(kind)
    (_, weight), grad = vg(theta, *cases[0])
    assert float(weight[1]) > 2.0  # y_1^2 / S_11 >> c: the Huber weight is active

    def f(t):
        return float(vg(t, *cases[0])[0][0])

    h = 1e-6
    numeric = [(f(theta.at[i].add(h)) - f(theta.at[i].add(-h))) / (2 * h) for i in range(7)]
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-7)


def test_unscented_gradient_under_vmap_equals_the_unbatched_calls(x64):
    """jit(vmap(grad)) of the unscented update (batched Cholesky and its derivative) over
    three cases, against the unbatched calls; the filter-level test below covers vmap of the
    forward pass for all three updates."""
    cases, theta = _gradient_cases()
    batched = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *cases)
    out_b = _value_and_grad("ukf", batched=True)(theta, *batched)
    for i, case in enumerate(cases):
        out = _value_and_grad("ukf")(theta, *case)
        leaves = zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(out_b), strict=True)
        for x, y in leaves:
            np.testing.assert_allclose(np.asarray(y)[i], np.asarray(x), rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def short_sequences():
    """Two 2 s sequences (10 radar frames each) with the filter started 0.3 rad off in tilt and
    one outlying frame each (1 m/s off in one axis: its Huber weight is well above 1)."""
    seqs = [simulate(2.0, radar_std=0.05, seed=s, b_g0=(0.002, 0.0, -0.001)) for s in (1, 2)]
    for s in seqs:
        s.z[6, 1] += 1.0
    tilt = Rotation.from_rotvec([0.25, -0.15, 0.0])
    starts = [
        ((tilt * Rotation.from_quat(s.truth_imu.q[0])).as_quat(), s.truth_imu.v_W[0]) for s in seqs
    ]
    return seqs, starts


@pytest.mark.parametrize("kind", ["iekf", "ukf"])
def test_each_update_in_the_vmapped_filter_matches_the_numpy_reference(x64, short_sequences, kind):
    """The whole filter with the new updates, jit(vmap) over two sequences (robust rules on),
    row by row against the NumPy reference run on each sequence alone; and the velocity error
    after the tilt error is taken out is near the radar noise. (The same for the EKF is
    test_ekf.py's test_vmap_over_padded_sequences_matches_the_reference.)"""
    seqs, starts = short_sequences
    params = filter_params(**ekf.ROBUST_DEFAULTS)
    inputs = [
        ekf.make_filter_inputs(s.t_imu, s.gyro, s.accel, s.t_radar, s.z, s.radar_cov) for s in seqs
    ]
    inits = [ekf.init_from_groundtruth(q, v, tilt_std=0.4) for q, v in starts]
    vmapped = jax.vmap(functools.partial(ekf.run_filter, update=kind), (None, 0, 0))
    vrun = jax.jit(vmapped, compiler_options=OPTS)
    out_b = vrun(
        params,
        ekf.stack_filter_inputs(inputs),
        jax.tree_util.tree_map(lambda *x: jnp.stack(x), *inits),
    )
    for i, (seq, init) in enumerate(zip(seqs, inits, strict=True)):
        valid = np.ones(seq.t_radar.size, bool)
        ref = run_filter_reference(
            params, seq.t_imu, seq.gyro, seq.accel, seq.t_radar, seq.z, seq.radar_cov, valid,
            init, update=kind,
        )  # fmt: skip
        n = seq.t_radar.size
        np.testing.assert_allclose(out_b.radar_velocity[i, :n], ref.radar_velocity, atol=1e-10)
        np.testing.assert_allclose(out_b.radar_P[i, :n], ref.radar_P, rtol=1e-8, atol=1e-14)
        np.testing.assert_array_equal(out_b.radar_applied[i, :n], ref.radar_applied)
        assert ref.radar_robust_weight[6, 1] > 2.0
        np.testing.assert_allclose(out_b.radar_robust_weight[i, :n], ref.radar_robust_weight)
        err = ref.radar_velocity[-5:] - radar_readings(seq.truth_radar)[-5:]
        assert np.sqrt(np.mean(err**2)) < 0.06


def test_update_options_are_checked():
    with pytest.raises(ValueError, match="update: expected one of"):
        ekf.run_filter(None, None, None, update="pf")
    with pytest.raises(ValueError, match="iekf_iterations"):
        ekf.run_filter(None, None, None, update="iekf", iekf_iterations=0)
    with pytest.raises(ValueError, match="ukf_kappa"):
        ekf.run_filter(None, None, None, update="ukf", ukf_kappa=-12.0)
