"""The chunked step schedule (`inputs.StepSchedule`) on recorded-sequence schedules.

A recorded sequence has IMU data seconds before the first and after the last radar frame,
radar dropouts, stamp jitter on both streams, duplicated radar stamps and radar stamps that fall
on IMU stamps. The chunked schedule must give the same filter as one interval per radar frame
(`steps_per_interval`, no chunks) and the float64 NumPy reference, while its slot count J x K
stays close to the number of steps (the point of the chunks).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_ekf_trajectory import filter_params, imu_readings, radar_readings, truth

from egovel_jax import ekf
from egovel_jax.ekf.reference import run_filter_reference

OPTS = ekf.CPU_COMPILER_OPTIONS
RUN = jax.jit(ekf.run_filter, compiler_options=OPTS)
VMAP_RUN = jax.jit(jax.vmap(ekf.run_filter, in_axes=(None, 0, 0)), compiler_options=OPTS)
UNCHUNKED = 10_000  # steps_per_interval larger than any radar interval here: J = N + 1
PARAMS = dict(network_cov_weight=0.5)


def realistic(duration: float, seed: int = 0, *, lead=2.0, trail=3.0, dropout=1.0) -> dict:
    """`make_filter_inputs` arguments (float64) for a recorded-looking schedule.

    200 Hz IMU with 20 us stamp jitter from t = 0; 5 Hz radar with 1 ms jitter from `lead` s
    after the first IMU stamp to `trail` s before the last, a `dropout` s gap centred between
    them, one duplicated radar stamp and one radar stamp exactly on an IMU stamp. Readings are the
    analytic trajectory's, with white noise.
    """
    rng = np.random.default_rng(seed)
    t_imu = np.arange(int(round(duration * 200.0)) + 1) / 200.0
    t_imu = t_imu + rng.uniform(-20e-6, 20e-6, t_imu.size)
    first, last = t_imu[0] + lead, t_imu[-1] - trail
    t_radar = first + np.arange(int((last - first) * 5.0) + 1) / 5.0
    t_radar = t_radar + rng.uniform(-1e-3, 1e-3, t_radar.size)
    mid = 0.5 * (first + last)
    gap = np.abs(t_radar - mid) < 0.5 * dropout
    t_radar = t_radar[(t_radar >= first) & (t_radar <= last) & ~gap]
    assert t_radar.size >= 4, "realistic: too short for its lead, trail and dropout"
    t_radar[1] = t_imu[np.searchsorted(t_imu, t_radar[1])]  # on an IMU stamp
    t_radar = np.sort(np.concatenate([t_radar, t_radar[2:3]]))  # a duplicated stamp
    ti, tr = truth(t_imu), truth(t_radar)
    gyro, accel = imu_readings(ti)
    gyro = gyro + rng.normal(size=gyro.shape) * 1e-3
    accel = accel + rng.normal(size=accel.shape) * 1e-2
    z = radar_readings(tr) + rng.normal(size=(t_radar.size, 3)) * 0.05
    cov = np.broadcast_to(0.05**2 * np.eye(3), (t_radar.size, 3, 3)).copy()
    return dict(
        imu_timestamps=t_imu,
        gyro=gyro,
        accel=accel,
        radar_timestamps=t_radar,
        radar_velocity=z,
        radar_covariance=cov,
        radar_valid=np.ones(t_radar.size, bool),
    )


def _init(raw, dtype=None):
    ti = truth(raw["imu_timestamps"][:1])
    return ekf.init_from_groundtruth(ti.q[0], ti.v_W[0], ti.p_W[0], dtype=dtype)


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _reference(params, raw, init):
    r = raw
    return run_filter_reference(
        params,
        r["imu_timestamps"],
        r["gyro"],
        r["accel"],
        r["radar_timestamps"],
        r["radar_velocity"],
        r["radar_covariance"],
        r["radar_valid"],
        init,
    )


def _compare(out, ref, n=None, m=None):
    """`run_filter` outputs (first m IMU stamps, n frames) against a float64 run or reference."""
    m = ref.imu_P_diag.shape[0] if m is None else m
    n = ref.radar_P.shape[0] if n is None else n
    np.testing.assert_allclose(out.imu_state.v_W[:m], ref.imu_state.v_W, atol=1e-10)
    np.testing.assert_allclose(out.imu_state.q_WI[:m], ref.imu_state.q_WI, atol=1e-10)
    np.testing.assert_allclose(out.imu_state.b_g[:m], ref.imu_state.b_g, atol=1e-12)
    np.testing.assert_allclose(out.imu_state.b_a[:m], ref.imu_state.b_a, atol=1e-10)
    np.testing.assert_allclose(out.imu_P_diag[:m], ref.imu_P_diag, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(out.radar_velocity[:n], ref.radar_velocity, atol=1e-10)
    np.testing.assert_allclose(out.radar_state.v_W[:n], ref.radar_state.v_W, atol=1e-10)
    np.testing.assert_allclose(out.radar_P[:n], ref.radar_P, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(out.radar_nis[:n], ref.radar_nis, rtol=1e-8, atol=1e-10)
    np.testing.assert_array_equal(out.radar_applied[:n], ref.radar_applied)
    np.testing.assert_array_equal(out.radar_invalid[:n], ref.radar_invalid)
    np.testing.assert_allclose(out.log_likelihood, ref.log_likelihood, rtol=1e-10)
    np.testing.assert_allclose(out.final.state.v_W, ref.final.state.v_W, atol=1e-10)
    np.testing.assert_allclose(out.final.P, ref.final.P, rtol=1e-9, atol=1e-15)


@pytest.fixture(scope="module")
def runs():
    """One realistic 12 s sequence in float64: chunked, unchunked and reference runs."""
    with jax.enable_x64(True):
        raw = realistic(12.0)
        params = filter_params(jnp.float64, **PARAMS)
        init = _init(raw, jnp.float64)
        chunked = ekf.make_filter_inputs(**raw, dtype=jnp.float64)
        unchunked = ekf.make_filter_inputs(**raw, steps_per_interval=UNCHUNKED, dtype=jnp.float64)
        out = _np(RUN(params, chunked, init))
        out_unchunked = _np(RUN(params, unchunked, init))
        ref = _reference(params, raw, init)
    return raw, chunked, out, out_unchunked, ref


def test_chunks_cut_the_long_radar_intervals_and_map_to_the_frames(runs):
    raw, x, _, _, _ = runs
    s = _np(x.schedule)
    t_imu, t_radar = raw["imu_timestamps"], raw["radar_timestamps"]
    m, n = t_imu.size, t_radar.size
    j, k = s.slot_dt.shape
    # Lead (2 s = 400 steps), trail (600) and dropout (~240) intervals are split into chunks
    # of the regular length (40-42 steps at 200 Hz / 5 Hz).
    assert 40 <= k <= 43 and j >= n + 1 + 9 + 14 + 5, (j, k, n)
    np.testing.assert_array_equal(s.interval_frame[s.frame_interval], np.arange(n))
    assert np.sum(s.interval_frame >= 0) == n and s.interval_frame[-1] == -1
    assert np.all(np.diff(s.frame_interval) >= 1)  # each frame closes its own interval
    # The radar intervals between frames sum to the stamp differences (float64 slot lengths).
    ends = np.cumsum(s.slot_dt.sum(axis=1))
    np.testing.assert_allclose(ends[s.frame_interval], t_radar - t_imu[0], atol=1e-12)
    np.testing.assert_allclose(ends[-1], t_imu[-1] - t_imu[0], atol=1e-12)
    # Each IMU stamp's slot ends exactly at that stamp.
    slot_end = np.concatenate([[0.0], np.cumsum(s.slot_dt.ravel())])
    np.testing.assert_allclose(slot_end[s.imu_slot], t_imu - t_imu[0], atol=1e-12)
    assert np.all(s.slot_dt >= 0) and s.imu_slot.max() < 1 + j * k
    assert np.all(s.slot_imu_index >= 0) and s.slot_imu_index.max() <= m - 2


def test_chunked_schedule_matches_unchunked_and_the_reference(runs):
    """Lead, trail, dropout, jitter, a duplicated stamp and a stamp on an IMU stamp."""
    _, _, out, out_unchunked, ref = runs
    assert ref.radar_applied.sum() >= ref.radar_applied.size - 2  # the updates run
    _compare(out, ref)
    _compare(out, out_unchunked)


def test_slot_count_stays_near_the_step_count():
    """J x K within 1.3x of M + N on a recorded-looking schedule (unchunked: many times it)."""
    for duration, seed in ((12.0, 0), (20.0, 1), (60.0, 2)):
        raw = realistic(duration, seed)
        m, n = raw["imu_timestamps"].size, raw["radar_timestamps"].size
        x = ekf.make_filter_inputs(**raw)
        slots = x.schedule.slot_dt.size
        assert slots <= 1.3 * (m + n), (duration, x.schedule.slot_dt.shape, m, n)
        unchunked = ekf.make_filter_inputs(**raw, steps_per_interval=UNCHUNKED)
        assert unchunked.schedule.slot_dt.shape[0] == n + 1
        assert slots < unchunked.schedule.slot_dt.shape[0] * 601 / 3  # padded to the 3 s tail


def test_chunk_length_is_checked_and_can_be_given(caplog):
    raw = realistic(8.0)
    with pytest.raises(ValueError, match=r"steps_per_interval, chunk_steps: expected at most one"):
        ekf.make_filter_inputs(**raw, steps_per_interval=100, chunk_steps=10)
    with pytest.raises(ValueError, match=r"chunk_steps: expected a positive integer, found 0"):
        ekf.make_filter_inputs(**raw, chunk_steps=0)
    with pytest.raises(ValueError, match=r"steps_per_interval: expected at least 6\d\d .*chunk_"):
        ekf.make_filter_inputs(**raw, steps_per_interval=50)
    x = ekf.make_filter_inputs(**raw, chunk_steps=7)
    s = _np(x.schedule)
    assert s.slot_dt.shape[1] == 7 and s.interval_frame.size == s.slot_dt.shape[0]
    # Padding an unchunked schedule to the 3 s tail is logged with its cost, at debug (the
    # filter's cost, not the data's; a user's run stays quiet).
    with caplog.at_level("DEBUG", logger="egovel_jax.ekf.inputs"):
        ekf.make_filter_inputs(**raw, steps_per_interval=UNCHUNKED)
        assert "slots for" in caplog.text and "steps_per_interval" in caplog.text
        assert all(r.levelname == "DEBUG" for r in caplog.records if "slots for" in r.message)
        caplog.clear()
        ekf.make_filter_inputs(**raw)
        assert "slots for" not in caplog.text
        assert "a radar dropout, across which the filter propagates on the IMU alone" in (
            caplog.text
        )


def test_no_radar_frames_and_all_frames_on_imu_stamps(x64):
    """Zero frames: one radar interval, chunked; frames on IMU stamps: chunks end there too."""
    raw = realistic(4.0, 3, lead=0.5, trail=0.7)
    params = filter_params(jnp.float64, **PARAMS)
    init = _init(raw, jnp.float64)
    none = dict(raw, radar_timestamps=np.zeros(0), radar_velocity=np.zeros((0, 3)))
    none.update(radar_covariance=np.zeros((0, 3, 3)), radar_valid=np.zeros(0, bool))
    x = ekf.make_filter_inputs(**none, chunk_steps=64, dtype=jnp.float64)
    assert x.schedule.slot_dt.shape == (13, 64) and x.schedule.frame_interval.shape == (0,)
    _compare(_np(RUN(params, x, init)), _reference(params, none, init))

    on = dict(raw)
    idx = np.searchsorted(raw["imu_timestamps"], raw["radar_timestamps"])
    on["radar_timestamps"] = raw["imu_timestamps"][idx]
    x = ekf.make_filter_inputs(**on, chunk_steps=16, dtype=jnp.float64)
    _compare(_np(RUN(params, x, init)), _reference(params, on, init))


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_vmap_over_stacked_sequences_matches_single_runs(x64):
    """Different M, N, J and K, stacked: each row equals its own single run."""
    params = filter_params(jnp.float64, **PARAMS)
    raws = [realistic(8.0, 4), realistic(9.0, 5, lead=0.5, dropout=2.0), realistic(7.5, 6)]
    singles = [
        ekf.make_filter_inputs(**raws[0], dtype=jnp.float64),
        ekf.make_filter_inputs(**raws[1], dtype=jnp.float64),
        ekf.make_filter_inputs(**raws[2], chunk_steps=30, dtype=jnp.float64),
    ]
    inits = [_init(r, jnp.float64) for r in raws]
    shapes = {x.schedule.slot_dt.shape for x in singles}
    assert len(shapes) == 3 and len({x.num_radar for x in singles}) == 3
    batch = ekf.stack_filter_inputs(singles)
    j_max = max(x.schedule.slot_dt.shape[0] for x in singles)
    assert batch.schedule.interval_frame.shape == (3, j_max)
    out = _np(VMAP_RUN(params, batch, jax.tree_util.tree_map(lambda *a: jnp.stack(a), *inits)))
    for i, (x, init) in enumerate(zip(singles, inits, strict=True)):
        single = _np(RUN(params, x, init))
        row = jax.tree_util.tree_map(lambda a, i=i: a[i], out)
        m, n = x.num_imu, x.num_radar
        _compare(row, single, n=n, m=m)
        # Padded IMU samples and radar frames carry the final state; padded frames are skipped.
        for pad in (row.imu_state.v_W[m:], row.radar_state.v_W[n:]):
            np.testing.assert_allclose(
                pad, np.broadcast_to(single.final.state.v_W, pad.shape), atol=1e-10
            )
        assert np.all(row.radar_invalid[n:]) and not np.any(row.radar_applied[n:])
    assert min(x.num_radar for x in singles) < batch.num_radar  # some frames are padded


def _log_likelihood(noise, params, inputs, init):
    p = params._replace(gyro_noise_density=noise[0], accel_noise_density=noise[1])
    return ekf.run_filter(p, inputs, init).log_likelihood


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_gradient_through_chunks_matches_unchunked_and_finite_differences(x64):
    raw = realistic(7.0, 7, lead=1.0, trail=1.5, dropout=1.0)
    params = filter_params(jnp.float64, gate_threshold=1e6, **PARAMS)  # no gate decision flips
    init = _init(raw, jnp.float64)
    noise = (params.gyro_noise_density, params.accel_noise_density)
    grad = jax.jit(jax.grad(_log_likelihood), compiler_options=OPTS)
    chunked = ekf.make_filter_inputs(**raw, chunk_steps=24, dtype=jnp.float64)
    unchunked = ekf.make_filter_inputs(**raw, steps_per_interval=UNCHUNKED, dtype=jnp.float64)
    assert chunked.schedule.slot_dt.shape[0] > chunked.num_radar + 1 + 20
    g = [np.asarray(a) for a in grad(noise, params, chunked, init)]
    g_ref = [np.asarray(a) for a in grad(noise, params, unchunked, init)]
    for a, b in zip(g, g_ref, strict=True):
        assert np.all(np.isfinite(a)) and np.any(a != 0)
        np.testing.assert_allclose(a, b, rtol=1e-7)
    # A central difference of the chunked forward along the gradient's first component.
    loss = jax.jit(_log_likelihood, compiler_options=OPTS)
    h = 1e-3 * float(noise[1][0])
    e = jnp.zeros(3).at[0].set(h)
    fd = (
        float(loss((noise[0], noise[1] + e), params, chunked, init))
        - float(loss((noise[0], noise[1] - e), params, chunked, init))
    ) / (2 * h)
    np.testing.assert_allclose(g[1][0], fd, rtol=1e-4)
