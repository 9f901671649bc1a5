"""Doppler LSQ with each point's wrap checked against a velocity prior
(`baselines.guided_doppler_lsq`).

Aliased clouds are simulated directly (static scatterers, `v_r = -u . v` folded into
+-v_max) with the detector's wrap counts corrupted where the test says so.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from test_doppler_lsq import PERIOD, cloud_of, directions

from egovel_jax.baselines import DopplerLsqConfig, doppler_lsq, guided_doppler_lsq

CONFIG = DopplerLsqConfig(unwrap="detection", velocity_period=PERIOD)
V = np.array([4.5, 0.4, -0.2])  # a longboard's speed: most radial speeds wrap once


def _aliased(rng, n=80, miswrapped=0.0, elevation_error=0.0):
    """(cloud, miswrapped mask): the detector's wrap wrong by +-1 on a fraction of the points,
    whose elevation is also off by `elevation_error` (a low-SNR point's phase is poor for
    both)."""
    u = directions(rng, n)
    true_vr = -u @ V
    wraps = np.round(true_vr / PERIOD).astype(np.int32)
    folded = true_vr - wraps * PERIOD
    reported = wraps.copy()
    bad = rng.random(n) < miswrapped
    reported[bad] += rng.choice([-1, 1], bad.sum())
    seen = u.copy()
    seen[bad, 2] += elevation_error
    seen /= np.linalg.norm(seen, axis=1, keepdims=True)
    return cloud_of(seen * 6.0, folded, doppler_wrap=reported), bad


@pytest.mark.parametrize("select", ["consensus", "inliers", "prior"])
def test_a_prior_gives_the_wraps_the_detector_missed(rng, select):
    cloud, bad = _aliased(rng, miswrapped=0.45)
    key = jax.random.key(0)
    prior = V + np.array([0.6, -0.4, 0.3])  # a network's error, well under v_max
    est = guided_doppler_lsq(cloud, key, prior, CONFIG, select=select)
    np.testing.assert_allclose(np.asarray(est.velocity), V, atol=1e-3)
    inliers = np.asarray(est.inlier_mask)[:80]
    if select == "consensus":  # the points the two wrap tests disagree on are not fitted
        np.testing.assert_array_equal(inliers, ~bad)
    else:
        assert inliers.all()
    detected = doppler_lsq(cloud, key, CONFIG)
    assert not bool(detected.valid) or int(detected.num_inliers) < 60


def test_consensus_drops_the_points_whose_wrap_test_misfired(rng):
    """Low-SNR points: a wrong wrap and an elevation 0.03 off. Unfolded by the prior they fit
    within the inlier threshold and bias the velocity; the consensus leaves them out."""
    cloud, bad = _aliased(rng, n=120, miswrapped=0.3, elevation_error=0.03)
    key = jax.random.key(3)
    prior = V + np.array([0.3, 0.2, -0.1])
    consensus = guided_doppler_lsq(cloud, key, prior, CONFIG)
    np.testing.assert_allclose(np.asarray(consensus.velocity), V, atol=1e-3)
    assert not np.asarray(consensus.inlier_mask)[:120][bad].any()
    unfolded = guided_doppler_lsq(cloud, key, prior, CONFIG, select="prior")
    assert np.asarray(unfolded.inlier_mask)[:120][bad].any()
    assert np.max(np.abs(np.asarray(unfolded.velocity) - V)) > 3e-3


def test_consensus_leaves_out_a_mover_that_outnumbers_the_static_world(rng):
    """60 points of a vehicle coming at 5 m/s against 40 static ones, every wrap right: the
    detector's fit follows the vehicle (RANSAC keeps the larger set); the vehicle's speeds
    are more than v_max from what the prior predicts for a static point, so their wraps
    disagree with the prior's and the consensus fits the static world."""
    u_static, u_mover = directions(rng, 40), directions(rng, 60, az_max=20.0, el_max=5.0)
    w = np.array([-5.0, 0.0, 0.0])
    true_vr = np.concatenate([-u_static @ V, u_mover @ (w - V)])
    wraps = np.round(true_vr / PERIOD).astype(np.int32)
    u = np.concatenate([u_static, u_mover])
    cloud = cloud_of(u * 6.0, true_vr - wraps * PERIOD, doppler_wrap=wraps)
    key = jax.random.key(5)
    detected = doppler_lsq(cloud, key, CONFIG)
    assert np.max(np.abs(np.asarray(detected.velocity) - V)) > 1.0
    est = guided_doppler_lsq(cloud, key, V + np.array([0.4, 0.2, -0.2]), CONFIG)
    np.testing.assert_allclose(np.asarray(est.velocity), V, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(est.inlier_mask)[:100], np.arange(100) < 40)


@pytest.mark.parametrize("select", ["consensus", "inliers"])
def test_a_prior_off_by_more_than_vmax_cannot_beat_a_right_detector(rng, select):
    cloud, _ = _aliased(rng, miswrapped=0.0)
    key = jax.random.key(1)
    far = V + np.array([3.0, 0.0, 0.0])  # what a network trained elsewhere has done
    est = guided_doppler_lsq(cloud, key, far, CONFIG, select=select)
    np.testing.assert_allclose(np.asarray(est.velocity), V, atol=1e-3)
    wrong = guided_doppler_lsq(cloud, key, far, CONFIG, select="prior")
    assert not bool(wrong.valid) or np.max(np.abs(np.asarray(wrong.velocity) - V)) > 0.1


def test_a_prior_that_agrees_nowhere_gives_the_detectors_fit(rng):
    cloud, _ = _aliased(rng, miswrapped=0.0)
    key = jax.random.key(4)
    off = V + np.array([PERIOD, 0.0, 0.0])  # one velocity period off along x
    est = guided_doppler_lsq(cloud, key, off, CONFIG)
    detected = doppler_lsq(cloud, key, CONFIG)
    np.testing.assert_allclose(np.asarray(est.velocity), np.asarray(detected.velocity), atol=1e-6)
    # the detector's fit itself (all 80 points), not a consensus of the few that agree
    np.testing.assert_array_equal(np.asarray(est.inlier_mask), np.asarray(detected.inlier_mask))


def test_batches_and_missing_priors(rng):
    clouds = [_aliased(rng, miswrapped=m)[0] for m in (0.0, 0.45, 0.45)]
    batch = jax.tree_util.tree_map(lambda *a: np.stack(a), *clouds)
    prior = np.array([V + 0.3, V - 0.3, [np.nan] * 3])
    key = jax.random.key(2)
    for select in ("consensus", "inliers"):
        est = guided_doppler_lsq(batch, key, prior, CONFIG, select=select)
        # frame 2 has no prior: it is the detector's unfolding exactly, as doppler_lsq gives it
        detected = doppler_lsq(batch, key, CONFIG)
        np.testing.assert_array_equal(np.asarray(est.velocity)[2], np.asarray(detected.velocity)[2])
        np.testing.assert_allclose(np.asarray(est.velocity)[:2], np.stack([V, V]), atol=1e-3)
        assert np.asarray(est.inlier_mask).shape == np.asarray(detected.inlier_mask).shape


def test_bad_arguments_are_named(rng):
    cloud, _ = _aliased(rng)
    with pytest.raises(ValueError, match="select"):
        guided_doppler_lsq(cloud, jax.random.key(0), V, CONFIG, select="best")
    with pytest.raises(ValueError, match="velocity_period"):
        guided_doppler_lsq(cloud, jax.random.key(0), V, DopplerLsqConfig())
    with pytest.raises(ValueError, match="velocity_prior"):
        guided_doppler_lsq(cloud, jax.random.key(0), np.zeros(4), CONFIG)
