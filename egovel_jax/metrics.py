"""Velocity-error and uncertainty metrics (paper Table II, docs/design.md §8), in plain NumPy.

All take estimates and ground truth as (N, 3) arrays in m/s (radar frame, at radar stamps);
rows where either is not finite are left out and counted.
"""

from __future__ import annotations

import math

import numpy as np

#: Two-sided Gaussian probability mass within +-k sigma, for the coverage columns.
EXPECTED_COVERAGE = {1: math.erf(1 / math.sqrt(2)), 2: math.erf(2 / math.sqrt(2))}


def _finite_rows(*arrays: np.ndarray) -> np.ndarray:
    ok = np.ones(arrays[0].shape[0], bool)
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
    return ok


def error_metrics(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """MSE (m/s)^2 and MAE (m/s) per axis over the rows with a finite estimate.

    Returns:
        {"mse": [x, y, z], "mae": [x, y, z], "rmse_3d", "frames", "missing"}; the paper's
        Table II reports MSE and MAE per axis.
    """
    estimate, truth = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if estimate.shape != truth.shape or estimate.ndim != 2 or estimate.shape[1] != 3:
        raise ValueError(
            f"estimate and truth: expected equal (N, 3) shapes, found "
            f"{estimate.shape} and {truth.shape}"
        )
    ok = _finite_rows(estimate, truth)
    e = estimate[ok] - truth[ok]
    if e.shape[0] == 0:
        nan3 = [math.nan] * 3
        return {
            "mse": nan3,
            "mae": nan3,
            "rmse_3d": math.nan,
            "frames": 0,
            "missing": int((~ok).sum()),
        }
    return {
        "mse": (e**2).mean(0).tolist(),
        "mae": np.abs(e).mean(0).tolist(),
        "rmse_3d": float(np.sqrt((e**2).sum(1).mean())),
        "frames": int(ok.sum()),
        "missing": int((~ok).sum()),
    }


def uncertainty_metrics(estimate: np.ndarray, covariance: np.ndarray, truth: np.ndarray) -> dict:
    """How well a covariance describes the errors.

    - `nll`: mean Gaussian negative log-likelihood of the truth, with full covariance,
      1/2 (e^T S^-1 e + log det S + 3 log 2 pi) (nats per frame);
    - `nees`: mean e^T S^-1 e (3 for a consistent estimator);
    - `coverage_1sigma`, `coverage_2sigma`: per axis, the fraction of frames with
      |e_i| <= k sqrt(S_ii) (68.3 % and 95.4 % when consistent);
    - `mean_sigma`: per axis, the mean of sqrt(S_ii) (m/s);
    - `covariance_not_pd`: frames left out because their covariance is not positive definite.
    """
    estimate = np.asarray(estimate, np.float64)
    covariance = np.asarray(covariance, np.float64)
    truth = np.asarray(truth, np.float64)
    if covariance.shape != (*estimate.shape, 3):
        raise ValueError(
            f"covariance: expected shape {(*estimate.shape, 3)}, found {covariance.shape}"
        )
    ok = _finite_rows(estimate, truth, covariance)
    # A covariance that is not positive definite (a filter that lost it in float32) has no
    # Gaussian to score: its frames are left out and counted, never a crash of the summary.
    sym = 0.5 * (covariance + np.swapaxes(covariance, -1, -2))
    pd = np.zeros(ok.shape, bool)
    pd[ok] = np.linalg.eigvalsh(sym[ok]).min(axis=-1) > 0
    not_pd = int((ok & ~pd).sum())
    ok &= pd
    e, S = estimate[ok] - truth[ok], sym[ok]
    if e.shape[0] == 0:
        nan3 = [math.nan] * 3
        return {
            "nll": math.nan,
            "nees": math.nan,
            "coverage_1sigma": nan3,
            "coverage_2sigma": nan3,
            "mean_sigma": nan3,
            "covariance_not_pd": not_pd,
        }
    L = np.linalg.cholesky(S)
    w = np.linalg.solve(L, e[..., None])[..., 0]
    maha = (w**2).sum(1)
    logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(1)
    sigma = np.sqrt(np.diagonal(S, axis1=1, axis2=2))
    return {
        "nll": float(0.5 * (maha + logdet + 3 * math.log(2 * math.pi)).mean()),
        "nees": float(maha.mean()),
        "coverage_1sigma": (np.abs(e) <= sigma).mean(0).tolist(),
        "coverage_2sigma": (np.abs(e) <= 2 * sigma).mean(0).tolist(),
        "mean_sigma": sigma.mean(0).tolist(),
        "covariance_not_pd": not_pd,
    }


LEVELS = np.linspace(0.05, 0.95, 19)


def calibration_curve(estimate, covariance, truth, levels=LEVELS):
    """Expected vs observed per-axis coverage of central Gaussian intervals (calibration plot).

    Returns:
        (levels (L,), observed (L, 3)): for each nominal probability p, the fraction of frames
        whose error lies within the central p-interval of N(0, S_ii).
    """
    from scipy.stats import norm

    estimate, truth = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    covariance = np.asarray(covariance, np.float64)
    ok = _finite_rows(estimate, truth, covariance)
    z = np.abs(estimate[ok] - truth[ok]) / np.sqrt(np.diagonal(covariance[ok], axis1=1, axis2=2))
    k = norm.ppf(0.5 + np.asarray(levels) / 2)
    observed = (z[None, :, :] <= k[:, None, None]).mean(1)
    return np.asarray(levels), observed


def innovation_whiteness(innovation, innovation_cov, applied) -> dict:
    """Lag-1 autocorrelation of a filter's normalised innovations, per measurement axis.

    A consistent Kalman filter's innovations are white (Mehra's test of optimality): with
    nu_k,i = y_k,i / sqrt(S_k,ii) over the applied frames in order,

        r1_i = sum_k nu_k,i nu_k+1,i / sum_k nu_k,i^2,

    is about 0 +- 1 / sqrt(n). A source whose errors are correlated in time but fed as white
    noise makes r1 positive (the filter follows a slow error and its innovations keep their
    sign); an overcorrecting one makes it negative. It needs no ground truth, so it is the
    check of the measurement model on real data.

    Args:
        innovation: (N, 3) y_k; innovation_cov: (N, 3, 3) S_k; applied: (N,) bool, the frames
            the update used (others are left out, and the lag is taken over what remains).

    Returns:
        {"lag1": [x, y, z], "frames": n, "sigma": 1 / sqrt(n)}; lag1 and sigma are None with
        fewer than 3 frames.
    """
    y = np.asarray(innovation, np.float64)
    S = np.asarray(innovation_cov, np.float64)
    use = np.asarray(applied, bool)
    if y.ndim != 2 or y.shape[1] != 3 or S.shape != y.shape + (3,) or use.shape != y.shape[:1]:
        raise ValueError(
            f"innovation (N, 3), innovation_cov (N, 3, 3), applied (N,): found {y.shape}, "
            f"{S.shape}, {use.shape}"
        )
    use = use & _finite_rows(y, S)
    n = int(use.sum())
    if n < 3:
        return {"lag1": None, "frames": n, "sigma": None}  # JSON null, as fuse.json writes it
    nu = y[use] / np.sqrt(np.diagonal(S[use], axis1=1, axis2=2))
    r1 = (nu[1:] * nu[:-1]).sum(0) / np.maximum((nu * nu).sum(0), np.finfo(np.float64).tiny)
    return {"lag1": r1.tolist(), "frames": n, "sigma": 1.0 / math.sqrt(n)}


#: The fusion bound (docs/design.md §10): a fused MAE per axis may be at most
#: BOUND_FACTOR x the better of its input's and the IMU alone's, + BOUND_MARGIN m/s.
BOUND_FACTOR = 1.1
BOUND_MARGIN = 0.02


def fusion_bound(methods: dict, fused_inputs: dict, reference: str = "imu_only") -> dict:
    """Whether each fused method is within the bound of the better of its two inputs.

    bound_i = 1.1 min(MAE_input_i, MAE_reference_i) + 0.02 m/s per axis i, with the reference
    the IMU alone from the same start: fusion must not end up worse than what it fuses. An
    input with no scored frame (NaN MAE) leaves the other one; a fused NaN is a miss.

    Args:
        methods: {name: {"mae": [x, y, z], ...}} (`fusion.summarise`).
        fused_inputs: {fused method: its instantaneous input}; pairs whose methods are absent
            are skipped.
        reference: the method every fused one must also beat.

    Returns:
        {"cases": n, "within": k, "methods": {fused: {"input", "mae", "bound", "within"}}}
        (per-axis lists; `within` of bools).

    Raises:
        ValueError: `methods` has no `reference`.
    """
    if reference not in methods:
        raise ValueError(f"methods: expected the reference {reference!r}, found {sorted(methods)}")
    ref = np.asarray(methods[reference]["mae"], np.float64)
    out, cases, within = {}, 0, 0
    for fused, source in fused_inputs.items():
        if fused not in methods or source not in methods:
            continue
        better = np.fmin(np.asarray(methods[source]["mae"], np.float64), ref)
        bound = BOUND_FACTOR * better + BOUND_MARGIN
        mae = np.asarray(methods[fused]["mae"], np.float64)
        ok = np.isfinite(mae) & (mae <= bound)  # a NaN bound (no input scored) fails too
        out[fused] = {
            "input": source,
            "mae": mae.tolist(),
            "bound": bound.tolist(),
            "within": ok.tolist(),
        }
        cases, within = cases + ok.size, within + int(ok.sum())
    return {"cases": cases, "within": within, "methods": out}
