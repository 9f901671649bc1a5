"""The robust fusion of `run_filter`: Huber update, online noise scale, source health.

The optimised filter is checked against the NumPy per-step reference (which implements the same
rules independently, in float64) and against what the rules are for: an overconfident source has
its covariance scaled up towards the truth, a source that is far off is distrusted and the
filter then does no worse than dead reckoning, a source that recovers is trusted again, and the
gradient stays finite.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_ekf_trajectory import NOISE, filter_params, radar_readings, simulate

from egovel_jax import ekf
from egovel_jax.ekf.reference import run_filter_reference
from egovel_jax.ekf.robust import DISTRUST_SIGMA, fade_covariance, fading_factors, robust_factors
from egovel_jax.fusion import _filter_report

STEPS = 88
DURATION = 20.0


def _robust(dtype=None, **overrides):
    return filter_params(dtype, **{**ekf.ROBUST_DEFAULTS, "network_cov_weight": 1.0, **overrides})


def _inputs(seq, z, cov, dtype=None):
    return ekf.make_filter_inputs(
        seq.t_imu, seq.gyro, seq.accel, seq.t_radar, z, cov, steps_per_interval=STEPS, dtype=dtype
    )


def _init(seq, dtype=None):
    ti = seq.truth_imu
    return ekf.init_from_groundtruth(ti.q[0], ti.v_W[0], ti.p_W[0], dtype=dtype)


RUN = ekf.jit_filter()


@pytest.fixture(scope="module")
def seq():
    return simulate(
        DURATION, radar_std=0.05, b_g0=(0.002, -0.001, 0.003), b_a0=(0.04, -0.03, 0.02), **NOISE
    )


def _errors(out, seq):
    return np.abs(np.asarray(out.radar_velocity, np.float64) - radar_readings(seq.truth_radar))


def test_robust_filter_matches_the_reference(seq, x64):
    """Overconfident covariance, an outlier and a burst: every decision and state agree (the
    outlier and the burst's first frame are steps, `robust.step_test`)."""
    z = seq.z.copy()
    z[15, 0] += 4.0  # one gross outlier
    z[40:46] += np.array([3.0, -2.0, 1.0])  # a burst: the source is switched off, then back on
    cov = seq.radar_cov * (0.2**2)  # claims sigma 0.01 where the noise is 0.05
    params = _robust(jnp.float64)
    init = _init(seq, jnp.float64)
    out = RUN(params, _inputs(seq, z, cov, jnp.float64), init)
    ref = run_filter_reference(
        params, seq.t_imu, seq.gyro, seq.accel, seq.t_radar, z, cov, np.ones(len(z), bool), init
    )
    for name in ("radar_applied", "radar_rejected", "radar_gated", "radar_invalid"):
        np.testing.assert_array_equal(np.asarray(getattr(out, name)), getattr(ref, name), name)
    np.testing.assert_array_equal(np.asarray(out.radar_source.healthy), ref.radar_source.healthy)
    np.testing.assert_allclose(out.radar_source.noise_scale, ref.radar_source.noise_scale, 1e-7)
    np.testing.assert_allclose(out.radar_source.nis_average, ref.radar_source.nis_average, 1e-7)
    np.testing.assert_allclose(out.radar_robust_weight, ref.radar_robust_weight, rtol=1e-7)
    applied = ref.radar_applied  # R as used: noise scale, Huber weight, distrusted axes
    np.testing.assert_allclose(
        np.asarray(out.radar_measurement_cov)[applied], ref.radar_measurement_cov[applied], 1e-7
    )
    np.testing.assert_allclose(out.radar_nis, ref.radar_nis, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(out.radar_state.v_W, ref.radar_state.v_W, atol=1e-8)
    np.testing.assert_allclose(out.log_likelihood, ref.log_likelihood, rtol=1e-9)
    # The scenario exercises every rule: the outlier is down-weighted, the burst switches the
    # source off and it comes back, and the noise scale grows above 1.
    assert ref.radar_robust_weight[15, 0] > 10
    assert ref.radar_source.stepped[15, 0] and ref.radar_source.stepped[40].all()  # step test
    np.testing.assert_array_equal(np.asarray(out.radar_source.stepped), ref.radar_source.stepped)
    assert ref.radar_rejected[40:50].sum() >= 3 and ref.radar_applied[90:].all()
    assert ref.radar_source.healthy[90:].all()  # back (overconfident: slowly)
    assert ref.radar_source.noise_scale[30].min() > 4
    # ... and the fading memory acts (the lag-1 average passes its onset) where it should.
    np.testing.assert_allclose(out.radar_source.lag_average, ref.radar_source.lag_average, 1e-7)
    assert ref.radar_source.lag_average.max() > 2 * ekf.ROBUST_DEFAULTS["fading_onset"]


def test_overconfident_source_is_scaled_towards_its_true_noise(seq):
    cov = seq.radar_cov * (0.2**2)  # sigma 0.01 claimed, 0.05 true: lambda should reach ~25
    out = RUN(_robust(), _inputs(seq, seq.z, cov), _init(seq))
    lam = np.asarray(out.radar_source.noise_scale)
    assert np.all((10 < np.median(lam[30:], axis=0)) & (np.median(lam[30:], axis=0) < 60))
    nis = np.asarray(out.radar_nis)[30:]
    assert 1.5 < nis.mean() < 6  # consistent after adaptation (3 expected)
    assert np.asarray(out.radar_applied)[30:].mean() > 0.95


def test_far_off_source_is_distrusted_and_dead_reckoning_is_kept(seq):
    """A source 3 m/s off in x with sigma 0.05: grossly off, so no frame of it is used and the
    fused estimate is the IMU alone's (started from the truth: no warm-up, as fusion does).
    The health rules alone (no step test): a failure that sets in gradually, or is there from
    the first frame, is seen this way."""
    z = seq.z + np.array([3.0, 0.0, 0.0])
    z[:3] = seq.z[:3]  # the first frames are right, then the source fails
    params, init = _robust(health_warmup=0.0, step_threshold=math.inf), _init(seq)
    inputs = _inputs(seq, z, seq.radar_cov)
    out = RUN(params, inputs, init)
    imu_only = RUN(params, inputs._replace(radar_valid=jnp.zeros_like(inputs.radar_valid)), init)
    fused_mae, imu_mae = _errors(out, seq).mean(0), _errors(imu_only, seq).mean(0)
    assert np.all(fused_mae <= 1.1 * imu_mae + 0.02), (fused_mae, imu_mae)
    source = out.radar_source
    assert not np.asarray(source.healthy)[5:, 0].any() and np.asarray(source.gross)[5:, 0].all()
    assert np.asarray(out.radar_rejected)[5:].all()


def test_plain_filter_follows_the_far_off_source(seq):
    """The same data through the paper's filter: why the robust rules exist (this can fail)."""
    z = seq.z + np.array([3.0, 0.0, 0.0])
    z[:3] = seq.z[:3]
    params, init = filter_params(gate_threshold=np.inf), _init(seq)
    inputs = _inputs(seq, z, seq.radar_cov)
    out = RUN(params, inputs, init)
    imu_only = RUN(params, inputs._replace(radar_valid=jnp.zeros_like(inputs.radar_valid)), init)
    assert _errors(out, seq).mean(0)[0] > 3 * _errors(imu_only, seq).mean(0)[0]


def test_source_is_trusted_again_after_it_recovers(seq):
    z = seq.z.copy()
    z[20:35] += np.array([0.0, 2.5, 0.0])  # 3 s of a failed source
    out = RUN(_robust(), _inputs(seq, z, seq.radar_cov), _init(seq))
    healthy = np.asarray(out.radar_source.healthy)[:, 1]  # the failed axis
    assert not healthy[24:35].any()
    back = 35 + int(np.argmax(healthy[35:]))
    assert healthy[35:].any() and back <= 35 + 15  # trusted again within 3 s
    assert healthy[back:].all()
    err = _errors(out, seq)[back + 5 :]
    assert err.mean() < 0.05


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_gradient_of_the_robust_filter_is_finite(seq):
    z = seq.z.copy()
    z[15, 0] += 4.0
    z[40:46] += 2.0
    inputs, init = _inputs(seq, z, seq.radar_cov), _init(seq)

    def loss(p):
        return -ekf.run_filter(p, inputs, init).log_likelihood

    grad = ekf.jit_filter(jax.grad(loss))(_robust())
    for path, g in jax.tree_util.tree_flatten_with_path(grad)[0]:
        assert np.all(np.isfinite(np.asarray(g))), jax.tree_util.keystr(path)
    assert abs(float(grad.network_cov_scale)) > 0 and abs(float(grad.gyro_noise_density[0])) > 0


def test_fade_covariance_is_a_rank_one_inflation_per_axis(rng, x64):
    """`fade_covariance` against its definition: h_i^T P h_i scales by alpha_i, a direction
    uncorrelated with axis i keeps its variance, and alpha = 1 leaves P bit for bit."""
    A = rng.standard_normal((12, 12))
    P = A @ A.T + 0.1 * np.eye(12)
    H = rng.standard_normal((3, 12))
    same = np.asarray(fade_covariance(jnp.asarray(P), jnp.asarray(H), jnp.ones(3)))
    assert np.array_equal(same, P)
    alpha = np.array([3.0, 1.0, 1.0])
    faded = np.asarray(fade_covariance(jnp.asarray(P), jnp.asarray(H), jnp.asarray(alpha)))
    h = H[0]
    np.testing.assert_allclose(h @ faded @ h, 3.0 * (h @ P @ h), rtol=1e-12)
    w = rng.standard_normal(12)
    w -= (w @ P @ h) / (h @ P @ h) * h  # w^T P h = 0
    np.testing.assert_allclose(w @ faded @ w, w @ P @ w, rtol=1e-12)
    np.testing.assert_allclose(faded, faded.T, atol=1e-12)
    assert np.linalg.eigvalsh(faded - P).min() > -1e-9  # only ever inflates


def test_white_innovations_leave_the_fading_off(seq):
    """An honest source (sigma 0.05 claimed as such): the lag-1 average of its normalised
    innovations stays near 0, and P is faded on few frames; an offset that persists (the
    state off by 0.5 m/s, the source right) turns it on once its innovations are within the
    Huber point (the first, 3.4 sigma, is not counted)."""
    params = _robust()
    out = RUN(params, _inputs(seq, seq.z, seq.radar_cov), _init(seq))
    lag = np.asarray(out.radar_source.lag_average)
    assert np.all(np.abs(np.mean(lag[20:], axis=0)) < 0.2), np.mean(lag[20:], axis=0)
    alpha = np.asarray(jax.vmap(lambda src: fading_factors(params, src))(out.radar_source))
    assert np.mean(alpha[20:] > 1.0) < 0.1
    ti = seq.truth_imu
    off = ekf.init_from_groundtruth(ti.q[0], ti.v_W[0] + np.array([0.5, 0.0, 0.0]), ti.p_W[0])
    out = RUN(params, _inputs(seq, seq.z, seq.radar_cov), off)
    onset = ekf.ROBUST_DEFAULTS["fading_onset"]
    assert np.asarray(out.radar_source.lag_average)[1:6, 0].max() > 1.5 * onset


def test_a_burst_of_the_source_does_not_fade_p(seq):
    """Six frames 1 m/s off in x (20 sigma) persist as a state offset would, but beyond the
    Huber point: they are the source's, so the lag-1 average stays below the fading onset and
    the filter does not follow them (with every product counted it followed them by 0.2 m/s
    and more: P was faded by up to 10x a frame)."""
    z = seq.z.copy()
    z[40:46, 0] += 1.0
    params, init = _robust(), _init(seq)
    out = RUN(params, _inputs(seq, z, seq.radar_cov), init)
    lag = np.asarray(out.radar_source.lag_average)[38:48, 0]
    assert lag.max() < ekf.ROBUST_DEFAULTS["fading_onset"], lag
    err = _errors(out, seq)[40:46, 0]
    clean = _errors(RUN(params, _inputs(seq, seq.z, seq.radar_cov), init), seq)[40:46, 0]
    assert err.max() < clean.max() + 0.05, (err, clean)


def test_make_params_refuses_bad_robust_settings():
    with pytest.raises(ValueError, match="noise_adapt_rate"):
        ekf.make_params(noise_adapt_rate=1.0)
    with pytest.raises(ValueError, match="noise_scale_bounds"):
        ekf.make_params(noise_scale_bounds=(2.0, 10.0))
    with pytest.raises(ValueError, match="health_on"):
        ekf.make_params(health_off=5.0, health_on=8.0)
    with pytest.raises(ValueError, match="robust_threshold"):
        ekf.make_params(robust_threshold=0.0)
    with pytest.raises(ValueError, match="fading_max"):
        ekf.make_params(fading_max=0.5)
    with pytest.raises(ValueError, match="robust_coupling"):
        ekf.make_params(robust_coupling=1.5)


@pytest.mark.parametrize("kappa", [0.0, 0.5, 1.0])
def test_coupled_huber_weights_against_their_closed_form(kappa):
    """w_i = max(1, e_i / c), w_i' = max(w_i, (max_j w_j)^kappa), written out in NumPy."""
    params = _robust(robust_coupling=kappa)
    c = ekf.ROBUST_DEFAULTS["robust_threshold"]
    trusted = jnp.array([True, True, False])
    for e in ([6400.0, 9.0, 2.1], [0.3, 1.0, 2.0], [7.0, 700.0, 70.0]):
        w = np.maximum(1.0, np.asarray(e) / c)
        expected = np.maximum(w, w.max() ** kappa)
        weight, factor = robust_factors(params, jnp.asarray(e), trusted, jnp.asarray(True))
        np.testing.assert_allclose(weight, expected, rtol=1e-6)
        np.testing.assert_allclose(factor, np.sqrt(expected) * [1, 1, DISTRUST_SIGMA], rtol=1e-6)
    # A frame that is not used keeps weight 1 whatever its innovations.
    weight, _ = robust_factors(params, jnp.array([1e4, 1e4, 1e4]), trusted, jnp.asarray(False))
    np.testing.assert_array_equal(weight, np.ones(3))


def test_a_frame_grossly_off_in_x_barely_moves_z(seq):
    """One frame 80 sigma off in x and 3 sigma in z (a failing source's first frame, before
    its health average can distrust it): with the coupling the filter ends that frame near
    where it would without the frame, uncoupled it takes the z error in as a 3-sigma frame.
    The other frames are those of a good source."""
    z = seq.z.copy()
    k = 30
    z[k] += np.array([4.0, 0.0, 0.15])
    inputs, init = _inputs(seq, z, seq.radar_cov), _init(seq)
    without = inputs._replace(radar_valid=inputs.radar_valid.at[k].set(False))
    reference = RUN(_robust(), without, init)
    moved = {}
    for kappa in (0.0, 0.5):  # the coupling alone: the step test would reject the frame
        out = RUN(_robust(robust_coupling=kappa, step_threshold=math.inf), inputs, init)
        moved[kappa] = float(out.radar_velocity[k, 2] - reference.radar_velocity[k, 2])
    assert moved[0.0] > 0.01, moved  # uncoupled, the z error is applied as a 3-sigma frame
    assert abs(moved[0.5]) < 0.2 * moved[0.0], moved


def test_noise_scale_starts_from_the_spread_of_the_first_second(seq):
    """`source_from_data`: lambda_0 = (1.4826 MAD(dz))^2 / (2 R) over the first second, >= 1
    (dz: differences of consecutive frames; 4 of them here, so only roughly the true 25)."""
    params = _robust()
    honest = ekf.source_from_data(params, _inputs(seq, seq.z, seq.radar_cov))
    over = ekf.source_from_data(params, _inputs(seq, seq.z, seq.radar_cov * 0.2**2))
    lam_h, lam_o = np.asarray(honest.noise_scale), np.asarray(over.noise_scale)
    assert np.all(lam_h >= 1.0) and np.all(lam_h < 4.0), lam_h
    assert np.median(lam_o) > 8.0 and np.all(lam_o <= 100.0), lam_o
    # the same numbers by hand, in NumPy
    t = seq.t_radar - seq.t_imu[0]
    dz = np.diff(seq.z[t <= t[0] + 1.0], axis=0)
    mad = np.median(np.abs(dz - np.median(dz, axis=0)), axis=0)
    r = np.median(seq.radar_cov[t <= t[0] + 1.0] * 0.2**2, axis=0).diagonal()
    np.testing.assert_allclose(lam_o, np.clip((1.4826 * mad) ** 2 / (2 * r), 1, 100), rtol=1e-4)


def test_no_fading_while_the_source_is_unused(seq):
    """x and y grossly off from frame 30 (so no axis is used), z 2 sigma off with one sign (z
    trusted, its lag-1 average high): P must grow as dead reckoning's, not by the fading
    factor every frame (it grew x5 a frame and lost positive definiteness in float32)."""
    z = seq.z.copy()
    z[30:] += np.array([6.0, -4.0, 0.1])
    # the health rules' gross episode (a step would leave z in use, test below)
    params, init = _robust(health_warmup=0.0, step_threshold=math.inf), _init(seq)
    inputs = _inputs(seq, z, seq.radar_cov)
    out = RUN(params, inputs, init)
    assert np.asarray(out.radar_rejected)[32:].all()
    assert np.asarray(out.radar_source.healthy)[32:, 2].all()  # z trusted, but not used
    assert np.asarray(out.radar_source.lag_average)[32:40, 2].max() > 1.0  # alpha > 1.5
    dead = RUN(params, inputs._replace(radar_valid=inputs.radar_valid.at[32:].set(False)), init)
    P, P_dead = np.asarray(out.radar_P[-1]), np.asarray(dead.radar_P[-1])
    np.testing.assert_allclose(np.diag(P), np.diag(P_dead), rtol=1e-3)
    assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0


def test_fading_factors_are_one_on_unusable_axes():
    source = ekf.robust.initial_source_state()._replace(lag_average=jnp.array([3.0, 3.0, 3.0]))
    params = _robust()
    np.testing.assert_allclose(fading_factors(params, source), [3.5, 3.5, 3.5], rtol=1e-6)
    gross = source._replace(healthy=jnp.array([False, True, True]), gross=jnp.array([1, 0, 0]) > 0)
    np.testing.assert_array_equal(fading_factors(params, gross), np.ones(3))
    distrusted = source._replace(healthy=jnp.array([False, True, True]))
    np.testing.assert_allclose(fading_factors(params, distrusted), [1.0, 3.5, 3.5], rtol=1e-6)


def _source(**fields):
    base = ekf.robust.initial_source_state(jnp.float64)._replace(frames=jnp.asarray(5.0))
    return base._replace(**{k: jnp.asarray(v, jnp.float64) for k, v in fields.items()})


def test_step_test_against_its_definition(x64):
    """d = y - r, D = 2 lambda R + max(0, HPH - HPH_last): a step is d^2 > T D moving away
    from the state (e > c, |y| >= |r|), a step back is d^2 > c D towards it (|y| < |r|)."""
    params = _robust(jnp.float64)
    T, c = ekf.ROBUST_DEFAULTS["step_threshold"], ekf.ROBUST_DEFAULTS["robust_threshold"]
    r_diag, hph = np.array([0.01, 0.01, 0.01]), np.array([0.02, 0.02, 0.02])
    source = _source(
        residual=[0.0, 0.0, 2.0], residual_variance=[0.01, 0.03, 0.01], noise_scale=[1.0, 2.0, 1.0]
    )
    D = 2.0 * np.array([1.0, 2.0, 1.0]) * r_diag + np.maximum(hph - [0.01, 0.03, 0.01], 0.0)
    for y in ([1.0, 1.0, 0.0], [0.5, 0.6, 1.5], [0.1, 0.0, 3.0], [0.3, 0.25, 1.7]):
        y = np.asarray(y)
        d = y - np.array([0.0, 0.0, 2.0])
        e = y * y / (hph + r_diag)
        step, back = ekf.robust.step_test(
            params, source, jnp.asarray(y), jnp.asarray(e), jnp.asarray(r_diag), jnp.asarray(hph)
        )
        towards = y * y < [0.0, 0.0, 4.0]
        np.testing.assert_array_equal(step, (d * d > T * D) & (e > c) & ~towards)
        np.testing.assert_array_equal(back, (d * d > c * D) & towards)
    # before the first used frame there is no residual to compare with
    first = source._replace(frames=jnp.asarray(0.0))
    step, back = ekf.robust.step_test(
        params, first, jnp.ones(3) * 9.0, jnp.ones(3) * 1e4, jnp.asarray(r_diag), jnp.asarray(hph)
    )
    assert not np.asarray(step).any() and not np.asarray(back).any()


def test_a_burst_in_the_warm_up_is_stepped_over(seq):
    """Eight frames 3 / -2 / 1 m/s off from the fourth frame on, while the health rules are
    still in their warm-up (they only down-weight then): the step test distrusts the source
    at the burst's first frame, holds the noise scale, and trusts it again at the step back,
    so the filter does not follow the burst. Without it the noise scale absorbs the burst
    (x20 a frame) and the filter follows it by metres per second."""
    z = seq.z.copy()
    z[3:11] += np.array([3.0, -2.0, 1.0])
    inputs, init = _inputs(seq, z, seq.radar_cov), _init(seq)
    out = RUN(_robust(), inputs, init)
    source = out.radar_source
    assert np.asarray(source.stepped)[3].any() and np.asarray(out.radar_rejected)[3:11].all()
    assert np.asarray(out.radar_applied)[11:].mean() > 0.95
    np.testing.assert_allclose(source.noise_scale[10], source.noise_scale[2], rtol=1e-6)
    assert _errors(out, seq)[3:].max() < 0.2
    plain = RUN(_robust(step_threshold=math.inf), inputs, init)
    assert _errors(plain, seq)[3:].max() > 1.0  # what the step test prevents (checked)


def test_a_step_in_one_axis_leaves_the_others_in_use(seq):
    """The source steps 3 m/s off in x alone and stays there: x is distrusted from the step's
    frame on, and since the step is the source's (y and z did not move), y and z stay in use
    (a failure seen by the health rules alone is grossly off and stops all three, above)."""
    z = seq.z + np.array([3.0, 0.0, 0.0])
    z[:3] = seq.z[:3]
    params, init = _robust(health_warmup=0.0), _init(seq)
    inputs = _inputs(seq, z, seq.radar_cov)
    out = RUN(params, inputs, init)
    source = out.radar_source
    assert not np.asarray(source.healthy)[3:, 0].any() and np.asarray(source.stepped)[3:, 0].all()
    assert not np.asarray(source.gross)[3:].any() and np.asarray(out.radar_applied)[3:].all()
    imu_only = RUN(params, inputs._replace(radar_valid=jnp.zeros_like(inputs.radar_valid)), init)
    fused, imu = _errors(out, seq).mean(0), _errors(imu_only, seq).mean(0)
    assert np.all(fused <= 1.1 * imu + 0.02), (fused, imu)
    assert np.all(fused[1:] < 0.05), fused  # y and z as good as an honest source makes them
    assert _filter_report(out, params)["source_steps"] == [1, 0, 0]  # as fuse.json reports it
