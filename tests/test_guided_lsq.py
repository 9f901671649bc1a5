"""Doppler LSQ unfolded by a velocity prior (`baselines.guided_doppler_lsq`).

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


def _aliased(rng, n=80, miswrapped=0.0):
    """(cloud, truth wraps): the detector's wrap wrong by +-1 on a fraction of the points."""
    u = directions(rng, n)
    true_vr = -u @ V
    wraps = np.round(true_vr / PERIOD).astype(np.int32)
    folded = true_vr - wraps * PERIOD
    reported = wraps.copy()
    bad = rng.random(n) < miswrapped
    reported[bad] += rng.choice([-1, 1], bad.sum())
    return cloud_of(u * 6.0, folded, doppler_wrap=reported), wraps


def test_a_prior_gives_the_wraps_the_detector_missed(rng):
    cloud, _ = _aliased(rng, miswrapped=0.45)
    key = jax.random.key(0)
    detected = doppler_lsq(cloud, key, CONFIG)
    prior = V + np.array([0.6, -0.4, 0.3])  # a network's error, well under v_max
    for select in ("prior", "inliers"):
        est = guided_doppler_lsq(cloud, key, prior, CONFIG, select=select)
        np.testing.assert_allclose(np.asarray(est.velocity), V, atol=1e-3)
        assert int(est.num_inliers) == 80
    # the detector's unfolding lost the miswrapped points (or the fit)
    assert not bool(detected.valid) or int(detected.num_inliers) < 60


def test_a_prior_off_by_more_than_vmax_cannot_beat_a_right_detector(rng):
    cloud, _ = _aliased(rng, miswrapped=0.0)
    key = jax.random.key(1)
    far = V + np.array([3.0, 0.0, 0.0])  # what a network trained elsewhere has done
    est = guided_doppler_lsq(cloud, key, far, CONFIG, select="inliers")
    np.testing.assert_allclose(np.asarray(est.velocity), V, atol=1e-3)
    wrong = guided_doppler_lsq(cloud, key, far, CONFIG, select="prior")
    assert not bool(wrong.valid) or np.max(np.abs(np.asarray(wrong.velocity) - V)) > 0.1


def test_batches_and_missing_priors(rng):
    clouds = [_aliased(rng, miswrapped=m)[0] for m in (0.0, 0.45, 0.45)]
    batch = jax.tree_util.tree_map(lambda *a: np.stack(a), *clouds)
    prior = np.array([V + 0.3, V - 0.3, [np.nan] * 3])
    key = jax.random.key(2)
    est = guided_doppler_lsq(batch, key, prior, CONFIG)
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
