"""Noise models of the velocity sources, fitted on validation data (egovel_jax.source_noise)."""

import json
import logging

import numpy as np
import pytest
from scipy.stats import chi2

from egovel_jax.source_noise import (
    LSQ_FLOOR,
    ONE_SIGMA,
    SourceNoise,
    correlation_time,
    fit_lsq,
    fit_network,
    fit_source_noise,
)


def _frames(rng, n, sigma_true, sigma_claimed):
    truth = rng.normal(0, 1.0, (n, 3))
    mean = truth + rng.normal(0, 1.0, (n, 3)) * np.asarray(sigma_true)
    cov = np.broadcast_to(np.diag(np.square(sigma_claimed)), (n, 3, 3)).copy()
    return mean, cov, truth


def test_lsq_scale_makes_one_sigma_cover_68_percent(rng):
    # claims 0.03 m/s, is 0.10 / 0.06 / 0.15: k_i = sqrt(s_true^2 - f^2) / 0.03
    mean, cov, truth = _frames(rng, 4000, [0.10, 0.06, 0.15], [0.03, 0.03, 0.03])
    k = fit_lsq(mean, cov, truth)
    expected = np.sqrt(np.square([0.10, 0.06, 0.15]) - LSQ_FLOOR**2) / 0.03
    np.testing.assert_allclose(k, expected, rtol=0.05)
    cal = SourceNoise(lsq_sigma_scale=tuple(k)).calibrate_lsq(cov)
    sig = np.sqrt(np.diagonal(cal, axis1=1, axis2=2))
    np.testing.assert_allclose(np.mean(np.abs(mean - truth) <= sig, axis=0), ONE_SIGMA, atol=0.01)


def test_lsq_fit_ignores_gross_failures_and_failed_frames(rng):
    mean, cov, truth = _frames(rng, 2000, [0.08] * 3, [0.04] * 3)
    k_clean = fit_lsq(mean, cov, truth)
    folded = mean.copy()
    folded[::4, 0] += 4.0  # a quarter of the frames folded by a velocity period
    folded[1::7] = np.nan  # and some failed
    np.testing.assert_allclose(fit_lsq(folded, cov, truth), k_clean, rtol=0.1)


def test_network_variance_and_sigma_scale(rng):
    mean, cov, truth = _frames(rng, 4000, [0.3, 0.1, 0.2], [0.15, 0.05, 0.1])  # sigma 2x too small
    variance, scale = fit_network(mean, cov, truth)
    np.testing.assert_allclose(variance, np.square([0.3, 0.1, 0.2]), rtol=0.06)
    np.testing.assert_allclose(scale, 4.0, rtol=0.08)
    r = mean - truth
    nis = np.einsum("ni,nij,nj->n", r, np.linalg.inv(cov * scale), r)
    assert abs(np.median(nis) - chi2.median(3)) < 0.1


def test_save_load_round_trip_and_defaults(tmp_path, rng, caplog):
    net = _frames(rng, 200, [0.3] * 3, [0.2] * 3)
    lsq = _frames(rng, 200, [0.05] * 3, [0.02] * 3)
    noise = fit_source_noise(net, lsq, origin="test:val")
    noise.save(tmp_path)
    assert SourceNoise.load(tmp_path) == noise
    assert 0.6 < min(noise.report["lsq_coverage_1sigma_after"]) < 0.76
    with caplog.at_level(logging.WARNING):
        default = SourceNoise.load(tmp_path / "elsewhere")
    assert default.origin == "default" and "uncalibrated" in caplog.text
    (tmp_path / "source_noise.json").write_text(json.dumps({"network_variance": [1, 2]}))
    with pytest.raises(ValueError, match="source_noise.json: not a source-noise file"):
        SourceNoise.load(tmp_path)


def test_too_few_frames_is_an_error(rng):
    mean, cov, truth = _frames(rng, 5, [0.1] * 3, [0.1] * 3)
    with pytest.raises(ValueError, match="at least 10"):
        fit_lsq(mean, cov, truth)
    with pytest.raises(ValueError, match="at least 10"):
        fit_network(mean, cov, truth)


def test_too_few_good_lsq_frames_keep_the_uncalibrated_covariance(rng, caplog):
    net = _frames(rng, 50, [0.3] * 3, [0.2] * 3)
    mean, cov, truth = _frames(rng, 50, [0.05] * 3, [0.02] * 3)
    mean[5:] = np.nan  # Doppler LSQ failed on all but 5 frames
    with caplog.at_level(logging.WARNING):
        noise = fit_source_noise(net, (mean, cov, truth), origin="short:val")
    assert (
        noise.lsq_sigma_scale == (1.0, 1.0, 1.0) and "at least 10" in noise.report["lsq_not_fitted"]
    )
    assert "not fitted" in caplog.text


# --- correlated network errors ------------------------------------------------------------------


def _ar1(rng, runs, length, rho, sigma):
    """(runs * length, 3) stationary AR(1) errors, rho per axis, and the run labels."""
    rho, sigma = np.asarray(rho, float), np.asarray(sigma, float)
    e = np.zeros((runs, length, 3))
    e[:, 0] = rng.normal(0, 1, (runs, 3)) * sigma
    for t in range(1, length):
        e[:, t] = rho * e[:, t - 1] + rng.normal(0, 1, (runs, 3)) * sigma * np.sqrt(1 - rho**2)
    return e.reshape(-1, 3), np.repeat(np.arange(runs), length)


def test_correlation_time_of_ar1_errors_matches_the_closed_form(rng):
    """tau = 1 + 2 sum_{k<=K} rho^k (here K = 25 frames), times the frame interval."""
    rho = np.array([0.8, 0.5, 0.0])
    e, runs = _ar1(rng, 20, 1000, rho, [1.0, 0.2, 0.1])
    tau = correlation_time(e, runs, frame_interval=0.2)
    k = np.arange(1, 26)
    expected = 1 + 2 * (rho[:, None] ** k).sum(axis=1)  # 8.98, 3.0, 1.0 frames
    np.testing.assert_allclose(tau / 0.2, expected, rtol=0.1)
    # pairs never cross runs: two runs of opposite constant bias are correlated within each
    bias = np.repeat([[1.0, 0, 0], [-1.0, 0, 0]], 40, axis=0) + rng.normal(0, 0.1, (80, 3))
    tau = correlation_time(bias, np.repeat([0, 1], 40), frame_interval=1.0)
    assert tau[0] > 30 and tau[1] < 2 and tau[2] < 2


def test_correlation_time_rejects_bad_input():
    with pytest.raises(ValueError, match="frame_interval"):
        correlation_time(np.zeros((10, 3)), np.zeros(10), 0.0)
    with pytest.raises(ValueError, match=r"residuals \(N, 3\) and runs"):
        correlation_time(np.zeros((10, 3)), np.zeros(9), 0.2)
    with pytest.raises(ValueError, match="at least 2 frames"):
        correlation_time(np.zeros((3, 3)), np.arange(3), 0.2)


def test_a_dropped_frame_splits_a_run_without_breaking_the_fit(rng):
    """A gap leaves a 1-frame run beside long ones: it gives no pairs, the rest still count."""
    e, runs = _ar1(rng, 10, 200, [0.8, 0.0, 0.0], [1.0, 1.0, 1.0])
    runs = runs.copy()
    runs[0] = -1  # its own run of one frame
    tau = correlation_time(e, runs, frame_interval=1.0)
    assert 7.0 < tau[0] < 11.0 and tau[1] < 1.3, tau


def test_inflation_is_tau_over_the_frame_interval_and_old_files_read_as_white(tmp_path, rng):
    noise = SourceNoise(network_correlation_time=(2.0, 0.5, 0.0))
    np.testing.assert_allclose(noise.network_inflation(0.2), [10.0, 2.5, 1.0])
    np.testing.assert_allclose(noise.network_inflation(0.1), [20.0, 5.0, 1.0])  # 10 Hz data
    with pytest.raises(ValueError, match="frame_interval"):
        noise.network_inflation(float("nan"))
    e, runs = _ar1(rng, 4, 60, [0.9, 0.0, 0.0], [0.5, 0.1, 0.1])
    truth = rng.normal(0, 1, e.shape)
    net = (truth + e, np.broadcast_to(np.eye(3) * 0.04, (e.shape[0], 3, 3)).copy(), truth)
    lsq_e, _ = _ar1(rng, 4, 60, [0.0, 0.9, 0.0], [0.02, 0.05, 0.02])
    lsq_mean = truth + lsq_e
    lsq_mean[[7, 100]] = np.nan  # failed frames
    lsq_mean[50] += 4.0  # a fold: gross, left out of both fits
    lsq = (lsq_mean, np.broadcast_to(np.eye(3) * 0.02**2, (240, 3, 3)).copy(), truth)
    fitted = fit_source_noise(net, lsq, origin="test", runs=runs, frame_interval=0.2)
    assert fitted.network_correlation_time[0] > 5 * 0.2 and fitted.report["network_frames"] == 240
    tau_lsq = np.asarray(fitted.lsq_correlation_time) / 0.2  # frames
    assert tau_lsq[1] > 5 and tau_lsq[0] < 2 and tau_lsq[2] < 2, tau_lsq
    np.testing.assert_allclose(fitted.lsq_inflation(0.2), np.maximum(1.0, tau_lsq))
    fitted.save(tmp_path)
    assert SourceNoise.load(tmp_path) == fitted
    old = json.loads((tmp_path / "source_noise.json").read_text())
    del old["network_correlation_time"], old["lsq_correlation_time"]  # before the fit existed
    (tmp_path / "source_noise.json").write_text(json.dumps(old))
    np.testing.assert_allclose(SourceNoise.load(tmp_path).network_inflation(0.2), 1.0)
    np.testing.assert_allclose(SourceNoise.load(tmp_path).lsq_inflation(0.2), 1.0)
    old["lsq_correlation_time"] = [0.1, -1.0, 0.0]  # a hand-edited file
    (tmp_path / "source_noise.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="source_noise.json: not a source-noise file.*lsq_corr"):
        SourceNoise.load(tmp_path)
