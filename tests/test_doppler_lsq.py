"""REVE-style Doppler RANSAC + LSQ ego-velocity (`baselines.doppler_lsq`; docs/design.md §8).

Points are simulated directly: static scatterers obey `v_r = -u . v` (receding positive),
moving ones add their own radial speed.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egovel_jax.baselines import (
    STATUS_DEGENERATE,
    STATUS_OK,
    STATUS_TOO_FEW_INLIERS,
    STATUS_TOO_FEW_POINTS,
    DopplerLsqConfig,
    doppler_lsq,
    ransac_hypotheses,
)
from egovel_jax.radar.detection import point_cloud

PERIOD = 3.99  # 2 v_max of the cascade board (m/s)
N_POINTS = 256  # every cloud is padded to the detector's size: one compilation serves all tests


def cloud_of(pos, vr, valid=None, **fields):
    """A `PointCloud` padded to N_POINTS points (padding invalid), fields (..., N_POINTS)."""
    pos = np.asarray(pos, np.float64)
    n = pos.shape[-2]

    def padded(a, fill, axis=-1):
        a = np.asarray(a)
        shape = list(a.shape)
        shape[axis] = N_POINTS - n
        return np.concatenate([a, np.full(shape, fill, a.dtype)], axis=axis)

    valid = np.ones(pos.shape[:-1], bool) if valid is None else np.asarray(valid, bool)
    extra = {name: padded(value, 0) for name, value in fields.items()}
    return point_cloud(
        padded(pos, 1.0, axis=-2), padded(vr, 0.0), valid=padded(valid, False), **extra
    )


def mask_of(est, n):
    """The inlier mask over the n real points (the padding must never be an inlier)."""
    mask = np.asarray(est.inlier_mask)
    assert not np.any(mask[..., n:])
    return mask[..., :n]


def directions(rng, n, az_max=55.0, el_max=25.0):
    az = np.radians(rng.uniform(-az_max, az_max, n))
    el = np.radians(rng.uniform(-el_max, el_max, n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def scene(rng, v, n=120, outlier_fraction=0.3, noise=0.0, min_offset=0.4):
    """Static points from sensor velocity v, plus moving points whose own radial speed (from
    a random object velocity) is at least `min_offset` m/s."""
    u = directions(rng, n)
    r = rng.uniform(1.0, 14.0, n)
    vr = -u @ v + rng.normal(0.0, noise, n)
    moving = np.zeros(n, bool)
    moving[rng.permutation(n)[: int(round(outlier_fraction * n))]] = True
    for i in np.flatnonzero(moving):
        while True:
            v_obj = rng.normal(size=3) * 1.5
            if abs(u[i] @ v_obj) >= min_offset:
                break
        vr[i] += u[i] @ v_obj
    return u * r[:, None], vr, moving


@pytest.mark.parametrize(
    "v, seed", [((1.2, -0.4, 0.1), 0), ((-0.3, 0.8, -0.25), 1), ((1.9, 0.05, 0.0), 2)]
)
def test_recovers_velocity_and_flags_moving_outliers(v, seed):
    rng = np.random.default_rng(seed)
    v = np.asarray(v)
    pos, vr, moving = scene(rng, v, noise=0.01)
    est = doppler_lsq(cloud_of(pos, vr), jax.random.key(seed))
    assert bool(est.valid) and int(est.status) == STATUS_OK and not bool(est.zero_velocity)
    np.testing.assert_allclose(np.asarray(est.velocity), v, atol=0.02)
    np.testing.assert_array_equal(mask_of(est, pos.shape[0]), ~moving)
    assert int(est.num_inliers) == int((~moving).sum()) and int(est.num_points) == pos.shape[0]
    # Independent reference: numpy least squares on the true static points, and the
    # residual covariance sigma^2 (H^T H)^-1 with sigma^2 = e^T e / (n - 3).
    H = pos[~moving] / np.linalg.norm(pos[~moving], axis=1, keepdims=True)
    v_ref = np.linalg.lstsq(H, -vr[~moving], rcond=None)[0]
    np.testing.assert_allclose(np.asarray(est.velocity), v_ref, atol=2e-4)
    e = H @ v_ref + vr[~moving]
    cov_ref = (e @ e) / (H.shape[0] - 3) * np.linalg.inv(H.T @ H)
    np.testing.assert_allclose(np.asarray(est.covariance), cov_ref, rtol=0.02, atol=1e-9)
    assert float(est.condition_number) == pytest.approx(np.linalg.cond(H.T @ H), rel=1e-3)


def test_fewer_than_three_valid_points_is_a_failure_not_a_number(rng):
    pos, vr, _ = scene(rng, np.array([1.0, 0.0, 0.0]), n=20, outlier_fraction=0.0)
    for n_valid in (0, 1, 2):
        valid = np.zeros(20, bool)
        valid[:n_valid] = True
        est = doppler_lsq(cloud_of(pos, vr, valid=valid), jax.random.key(0))
        assert not bool(est.valid) and int(est.status) == STATUS_TOO_FEW_POINTS
        assert np.all(np.isnan(np.asarray(est.velocity)))
        assert np.all(np.isnan(np.asarray(est.covariance)))
        assert not np.any(mask_of(est, 20)) and int(est.num_inliers) == 0
    # The filters count: 20 points, but only two above the SNR floor and in range.
    snr = np.full(20, 0.0)
    snr[:2] = 20.0
    snr_cut = DopplerLsqConfig(min_snr_db=5.0)
    est = doppler_lsq(cloud_of(pos, vr, snr_db=snr), jax.random.key(0), snr_cut)
    assert int(est.num_points) == 2 and int(est.status) == STATUS_TOO_FEW_POINTS
    near = pos / np.linalg.norm(pos, axis=1, keepdims=True) * 0.1  # inside min_range 0.25 m
    est = doppler_lsq(cloud_of(near, vr), jax.random.key(0))
    assert int(est.num_points) == 0 and not bool(est.valid)


def test_condition_number_rejects_degenerate_geometry(rng):
    v = np.array([1.0, 0.3, 0.2])
    # All directions in the horizontal plane: the vertical velocity is unobservable.
    u = directions(rng, 60, el_max=0.0)
    est = doppler_lsq(cloud_of(u * 5.0, -u @ v), jax.random.key(0))
    assert not bool(est.valid) and int(est.status) == STATUS_DEGENERATE
    assert np.all(np.isnan(np.asarray(est.velocity)))
    # Nearly collinear: every direction within half a degree of boresight.
    u = directions(rng, 60, az_max=0.5, el_max=0.5)
    est = doppler_lsq(cloud_of(u * 5.0, -u @ v), jax.random.key(0))
    assert not bool(est.valid) and int(est.status) == STATUS_DEGENERATE
    # The same points spread over the field of view are fine.
    u = directions(rng, 60)
    est = doppler_lsq(cloud_of(u * 5.0, -u @ v), jax.random.key(0))
    assert bool(est.valid)
    assert float(est.condition_number) < 1000.0


def test_too_few_inliers_is_a_failure(rng):
    v = np.array([1.0, 0.3, 0.2])
    # Four consistent points (min_inliers is 5) and six far off the model and each other.
    u = directions(rng, 10)
    vr = -u @ v
    vr[4:] += np.array([-1.9, -1.1, -0.4, 0.4, 1.1, 1.9])
    est = doppler_lsq(cloud_of(u * 5.0, vr), jax.random.key(0))
    assert not bool(est.valid) and int(est.status) == STATUS_TOO_FEW_INLIERS
    assert np.all(np.isnan(np.asarray(est.velocity)))
    assert not np.any(mask_of(est, 10))


def test_covariance_from_residuals_is_consistent_with_the_noise():
    rng = np.random.default_rng(3)
    frames, n, sigma = 300, 60, 0.03
    v = np.array([0.9, -0.3, 0.15])
    pos = np.empty((frames, n, 3))
    vr = np.empty((frames, n))
    for f in range(frames):
        pos[f], vr[f], _ = scene(rng, v, n=n, outlier_fraction=0.0, noise=sigma)
    est = doppler_lsq(cloud_of(pos, vr), jax.random.key(7))  # batched: vmap over frames
    assert est.velocity.shape == (frames, 3) and bool(jnp.all(est.valid))
    errors = np.asarray(est.velocity, np.float64) - v
    cov = np.asarray(est.covariance, np.float64)
    values = np.einsum("fi,fi->f", errors, np.linalg.solve(cov, errors[..., None])[..., 0])
    # NEES of a consistent 3-D estimate: chi-square with 3 dof, mean 3, sd of the mean 0.14.
    assert 2.6 < values.mean() < 3.4, values.mean()
    emp = errors.T @ errors / frames
    mean_cov = np.asarray(est.covariance).mean(axis=0)
    np.testing.assert_allclose(np.diag(emp), np.diag(mean_cov), rtol=0.25)
    # vmap over frames = frame by frame with the split keys; same key, same answer.
    keys = jax.random.split(jax.random.key(7), frames)
    for i in (0, 123, frames - 1):
        one = doppler_lsq(cloud_of(pos[i], vr[i]), keys[i])
        np.testing.assert_allclose(np.asarray(est.velocity[i]), np.asarray(one.velocity), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(est.inlier_mask[i]), np.asarray(one.inlier_mask))
    again = doppler_lsq(cloud_of(pos, vr), jax.random.key(7))
    np.testing.assert_array_equal(np.asarray(again.velocity), np.asarray(est.velocity))


def test_zero_velocity_detection():
    rng = np.random.default_rng(4)
    pos, vr, moving = scene(rng, np.zeros(3), n=50, outlier_fraction=0.2, noise=0.005)
    est = doppler_lsq(cloud_of(pos, vr), jax.random.key(0))
    assert bool(est.valid) and bool(est.zero_velocity)
    np.testing.assert_array_equal(np.asarray(est.velocity), 0.0)
    np.testing.assert_allclose(np.asarray(est.covariance), np.eye(3) * 0.01**2, rtol=1e-6)
    np.testing.assert_array_equal(mask_of(est, 50), np.abs(vr) < 0.05)
    assert not np.any(mask_of(est, 50)[moving])
    # Slow but moving (4 cm/s radial speeds and more): not declared at rest.
    pos, vr, _ = scene(rng, np.array([0.2, 0.0, 0.0]), n=50, outlier_fraction=0.0)
    est = doppler_lsq(cloud_of(pos, vr), jax.random.key(0))
    assert bool(est.valid) and not bool(est.zero_velocity)
    np.testing.assert_allclose(np.asarray(est.velocity), [0.2, 0.0, 0.0], atol=1e-4)


def test_field_of_view_and_snr_filters_drop_points(rng):
    v = np.array([1.0, 0.2, 0.0])
    pos, vr, _ = scene(rng, v, n=60, outlier_fraction=0.0)
    # Gross junk behind the field of view (azimuth 80-100 deg) and at low SNR.
    junk_u = directions(rng, 30, az_max=10.0)
    junk_u = junk_u[:, [1, 0, 2]] * np.array([1.0, 1.0, 1.0])  # rotate to azimuth ~90 deg
    junk = np.concatenate([junk_u * 5.0, pos[:10]])
    junk_vr = rng.uniform(-2, 2, 40)
    snr = np.concatenate([np.full(60, 20.0), np.full(30, 20.0), np.full(10, 1.0)])
    cloud = cloud_of(np.concatenate([pos, junk]), np.concatenate([vr, junk_vr]), snr_db=snr)
    est = doppler_lsq(cloud, jax.random.key(0), DopplerLsqConfig(min_snr_db=5.0))
    assert int(est.num_points) == 60
    assert not np.any(mask_of(est, 100)[60:])
    np.testing.assert_allclose(np.asarray(est.velocity), v, atol=1e-4)


def test_ransac_hypothesis_count():
    # REVE defaults: p = 0.9999, e = 0.4 -> log(1e-4) / log(1 - 0.6^3) = 37.3 -> 38.
    assert ransac_hypotheses(0.9999, 0.4) == math.ceil(math.log(1e-4) / math.log(1 - 0.216))
    assert ransac_hypotheses(0.9999, 0.4) == 38
    assert ransac_hypotheses(0.99, 0.0) == 1
    assert DopplerLsqConfig().num_hypotheses == 38
    assert DopplerLsqConfig(outlier_probability=0.7, max_hypotheses=100).num_hypotheses == 100
    with pytest.raises(ValueError, match="success_probability"):
        ransac_hypotheses(1.0, 0.4)


def test_aliasing_is_not_silently_fixed_and_unwrapping_is_opt_in(rng):
    v = np.array([3.5, 0.4, 0.0])  # longboard speed: radial speeds beyond +-2 m/s fold
    u = directions(rng, 80)
    pos = u * 6.0
    true_vr = -u @ v
    wraps = np.round(true_vr / PERIOD).astype(np.int32)
    folded_vr = true_vr - wraps * PERIOD
    assert np.all(np.abs(folded_vr) <= PERIOD / 2) and np.any(wraps != 0)
    cloud = cloud_of(pos, folded_vr, doppler_wrap=wraps)
    est = doppler_lsq(cloud, jax.random.key(0))
    wrong = not bool(est.valid) or np.linalg.norm(np.asarray(est.velocity) - v) > 0.5
    assert wrong  # the classical method sees folded speeds and fails, as RIO does
    est = doppler_lsq(
        cloud, jax.random.key(0), DopplerLsqConfig(unwrap="detection", velocity_period=PERIOD)
    )
    np.testing.assert_allclose(np.asarray(est.velocity), v, atol=1e-3)
    prior_cfg = DopplerLsqConfig(unwrap="prior", velocity_period=PERIOD)
    est = doppler_lsq(
        cloud_of(pos, folded_vr),
        jax.random.key(0),
        prior_cfg,
        velocity_prior=v + np.array([0.5, -0.3, 0.2]),
    )
    np.testing.assert_allclose(np.asarray(est.velocity), v, atol=1e-3)


def test_bad_input_is_reported():
    with pytest.raises(ValueError, match="unwrap"):
        DopplerLsqConfig(unwrap="magic")
    with pytest.raises(ValueError, match="velocity_period"):
        DopplerLsqConfig(unwrap="detection")
    with pytest.raises(ValueError, match="min_inliers"):
        DopplerLsqConfig(min_inliers=3)
    cloud = cloud_of(np.ones((5, 3)), np.zeros(5))
    with pytest.raises(ValueError, match="velocity_prior"):
        doppler_lsq(cloud, jax.random.key(0), velocity_prior=np.zeros(3))
    prior_cfg = DopplerLsqConfig(unwrap="prior", velocity_period=PERIOD)
    with pytest.raises(ValueError, match="velocity_prior"):
        doppler_lsq(cloud, jax.random.key(0), prior_cfg)
    with pytest.raises(ValueError, match=r"velocity_prior: expected shape \(3,\)"):
        doppler_lsq(cloud, jax.random.key(0), prior_cfg, velocity_prior=np.zeros(4))
    with pytest.raises(ValueError, match="radial_velocity"):
        point_cloud(np.ones((5, 3)), np.zeros(4))
    with pytest.raises(ValueError, match=r"cloud.snr_db"):
        doppler_lsq(cloud._replace(snr_db=jnp.zeros(4)), jax.random.key(0))
    with pytest.raises(ValueError, match=r"positions: expected shape"):
        point_cloud(np.ones((5, 2)), np.zeros(5))
