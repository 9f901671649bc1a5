"""Metrics against independent computations (scipy, closed forms, Monte Carlo)."""

import numpy as np
import pytest
from scipy.signal import lfilter
from scipy.stats import multivariate_normal

from egovel_jax import metrics


def test_error_metrics_by_hand():
    est = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, np.nan], [3.0, 1.0, -1.0]])
    gt = np.zeros((3, 3))
    m = metrics.error_metrics(est, gt)
    assert m["frames"] == 2 and m["missing"] == 1
    np.testing.assert_allclose(m["mse"], [5.0, 0.5, 0.5])
    np.testing.assert_allclose(m["mae"], [2.0, 0.5, 0.5])
    with pytest.raises(ValueError, match="equal"):
        metrics.error_metrics(est[:, :2], gt[:, :2].T)


def test_uncertainty_metrics_match_scipy_and_are_consistent(rng):
    n = 4000
    A = rng.normal(size=(n, 3, 3)) * 0.1
    S = A @ A.transpose(0, 2, 1) + 0.01 * np.eye(3)
    truth = rng.normal(size=(n, 3))
    est = truth + np.einsum("nij,nj->ni", np.linalg.cholesky(S), rng.normal(size=(n, 3)))
    m = metrics.uncertainty_metrics(est, S, truth)
    ref = -np.mean([multivariate_normal(est[i], S[i]).logpdf(truth[i]) for i in range(200)])
    m200 = metrics.uncertainty_metrics(est[:200], S[:200], truth[:200])
    assert m200["nll"] == pytest.approx(ref, rel=1e-10)
    assert m["nees"] == pytest.approx(3.0, abs=0.15)
    np.testing.assert_allclose(m["coverage_1sigma"], metrics.EXPECTED_COVERAGE[1], atol=0.025)
    np.testing.assert_allclose(m["coverage_2sigma"], metrics.EXPECTED_COVERAGE[2], atol=0.015)
    levels, observed = metrics.calibration_curve(est, S, truth)
    np.testing.assert_allclose(observed, np.repeat(levels[:, None], 3, 1), atol=0.03)
    # an overconfident covariance shows: coverage falls, NEES rises
    over = metrics.uncertainty_metrics(est, S / 4, truth)
    assert over["nees"] == pytest.approx(12.0, rel=0.06)
    assert all(c < 0.45 for c in over["coverage_1sigma"])


def _ar1(rng, n, rho):
    """(n,) unit-variance AR(1) series, x_t = rho x_t-1 + sqrt(1 - rho^2) e_t, by lfilter
    (a 1000-sample burn-in stands for the stationary start)."""
    e = rng.normal(size=n + 1000) * np.sqrt(1 - rho**2)
    return lfilter([1.0], [1.0, -rho], e)[1000:]


def test_innovation_whiteness_recovers_the_ar1_coefficient(rng):
    """Normalised innovations that are AR(1) with rho = 0.8, white, and rho = -0.5 give
    lag-1 autocorrelations of 0.8, 0 and -0.5 (the AR(1) closed form, within 4 / sqrt(n)),
    whatever each frame's S; frames that were not applied, or are not finite, are left out."""
    n = 4000
    nu = np.stack([_ar1(rng, n, 0.8), rng.normal(size=n), _ar1(rng, n, -0.5)], axis=1)
    sd = np.exp(rng.normal(size=(n, 3)))  # S_ii varies from frame to frame
    A = rng.normal(size=(n, 3, 3)) * 0.3
    S = A @ A.transpose(0, 2, 1)
    S[:, np.arange(3), np.arange(3)] = sd**2
    y = nu * sd
    applied = np.ones(n, bool)
    # interleave frames that were not applied and one NaN row: they must not count
    junk = rng.normal(size=(500, 3)) * 100.0
    y_all = np.concatenate([y[:2000], junk, y[2000:]])
    S_all = np.concatenate([S[:2000], np.broadcast_to(np.eye(3), (500, 3, 3)), S[2000:]])
    applied_all = np.concatenate([applied[:2000], np.zeros(500, bool), applied[2000:]])
    y_all[0] = np.nan
    w = metrics.innovation_whiteness(y_all, S_all, applied_all)
    assert w["frames"] == n - 1
    np.testing.assert_allclose(w["lag1"], [0.8, 0.0, -0.5], atol=4 / np.sqrt(n))
    assert w["sigma"] == pytest.approx(1 / np.sqrt(n - 1))
    few = metrics.innovation_whiteness(y[:2], S[:2], applied[:2])
    assert few == {"lag1": None, "frames": 2, "sigma": None}
    with pytest.raises(ValueError, match="innovation_cov"):
        metrics.innovation_whiteness(y, S[:, :2], applied)


def test_fusion_bound_by_hand():
    """bound = 1.1 min(input, imu) + 0.02 per axis; a NaN input leaves the IMU, a NaN fused MAE
    misses, and a pair whose methods did not run is skipped."""
    methods = {
        "imu_only": {"mae": [1.0, 0.05, 2.0]},
        "net": {"mae": [0.3, 0.2, np.nan]},
        "fused": {"mae": [0.35, 0.08, 2.2]},
        "bad": {"mae": [np.nan, 0.0, 0.0]},
    }
    pairs = {"fused": "net", "bad": "net", "absent": "net"}
    out = metrics.fusion_bound(methods, pairs)
    fused = out["methods"]["fused"]
    np.testing.assert_allclose(fused["bound"], [0.35, 0.075, 2.22])
    assert fused["within"] == [True, False, True] and fused["input"] == "net"
    assert out["methods"]["bad"]["within"] == [False, True, True]
    assert "absent" not in out["methods"]
    assert (out["cases"], out["within"]) == (6, 4)
    with pytest.raises(ValueError, match="imu_only"):
        metrics.fusion_bound({"net": methods["net"]}, pairs)


def test_uncertainty_metrics_leave_out_covariances_that_are_not_positive_definite(rng):
    """A filter that lost P's positive definiteness must not crash the summary: those frames
    are left out, counted, and the rest scored as without them."""
    n = 50
    truth = rng.normal(size=(n, 3))
    est = truth + rng.normal(scale=0.1, size=(n, 3))
    S = np.broadcast_to(0.01 * np.eye(3), (n, 3, 3)).copy()
    bad = S.copy()
    bad[7] = np.diag([0.01, -0.02, 0.01])  # indefinite
    bad[9, 0, 0] = np.nan  # not finite: missing, as before
    m = metrics.uncertainty_metrics(est, bad, truth)
    keep = np.setdiff1d(np.arange(n), [7, 9])
    ref = metrics.uncertainty_metrics(est[keep], S[keep], truth[keep])
    assert m["covariance_not_pd"] == 1 and ref["covariance_not_pd"] == 0
    for key in ("nll", "nees", "coverage_1sigma", "mean_sigma"):
        np.testing.assert_allclose(m[key], ref[key], rtol=1e-12)
