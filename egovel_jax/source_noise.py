"""Measurement-noise models of the two velocity sources, fitted on validation data.

The filter can only be as consistent as the covariances it is fed. Neither source's own number
is right as it comes:

- CV-RDCNet's Sigma is learned by the NLL on the training split and is off on held-out data by a
  scale; the paper's fixed-R filter (`ekf_vm`) needs a variance, which the paper sets by hand.
  Here: `network_variance` = the per-axis mean squared residual on the validation split (the
  fixed R of `cvrdcnet_ekf_vm`), `network_cov_scale` s with median(r^T (s Sigma)^-1 r) =
  chi2.median(3) (the scale of `cvrdcnet_ekf_vm_sigma`).
- Doppler LSQ's covariance sigma^2 (H^T H)^-1 is residual based and ignores everything that is
  not white noise in the radial speeds (multipath, calibration, a moving object among the
  inliers), so it is overconfident. Calibrated per axis as `Sigma_i' = k_i^2 Sigma_ii + f^2`
  (off-diagonals scaled by k_i k_j): the floor f and k_i with 68.3 % of the validation
  residuals within 1 sigma (found with `scipy.optimize.brentq`), frames off by more than
  `LSQ_GROSS` (failures such as Doppler folding, which the robust filter handles) left out.

- A network's error is not white: a wrong forward speed persists for seconds (on the simulated
  longboard validation run its lag-1 autocorrelation in x is 0.95). The filter takes every
  measurement's error as independent, so such a source counts many times over, the state locks
  onto its bias and, through the turns, carries it into the other axes. For a stationary error
  with autocorrelation rho_k the mean of n consecutive errors has variance
  sigma^2 tau / n, tau = 1 + 2 sum_k rho_k (the integrated correlation time, in frames), so
  tau sigma^2 is the white-noise variance with the same information. `network_correlation_time`
  (s, per axis) is tau measured on runs of consecutive validation frames (`correlation_time`);
  fusion multiplies the network's R and Sigma by max(1, tau / frame interval) per axis
  (`SourceNoise.network_inflation`). Doppler LSQ's errors persist too (the same static scene
  seen for seconds): `lsq_correlation_time`, on its good frames, inflates its calibrated
  covariance in `doppler_lsq_ekf` the same way (`SourceNoise.lsq_inflation`).

These are fitted on our validation data and so are only right on data like it; the filter's
online noise scale and source-health rules (`egovel_jax.ekf.ROBUST_DEFAULTS`) handle the rest.
`calibrate_from_dataset` writes `source_noise.json` into a run directory, which fusion reads.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
from scipy.optimize import brentq
from scipy.stats import chi2

log = logging.getLogger("egovel_jax.source_noise")

FILE_NAME = "source_noise.json"
#: One-sigma coverage of a Gaussian: the target of the Doppler-LSQ calibration.
ONE_SIGMA = 0.6826894921370859
#: Doppler LSQ's variance floor (m/s): the radial-speed quantisation of a Doppler bin (0.25 m/s)
#: averaged over tens of detections is still a few cm/s.
LSQ_FLOOR = 0.02
#: m/s: Doppler-LSQ residuals beyond it are failures, left out of the covariance fit.
LSQ_GROSS = 1.0
#: Frames: the longest lag summed into a correlation time (also at most half the longest run).
MAX_CORRELATION_LAG = 25


@dataclasses.dataclass(frozen=True)
class SourceNoise:
    """Noise models of the network and of Doppler LSQ (see the module docstring).

    Attributes:
        network_variance: (3,) (m/s)^2, the fixed R diagonal of `cvrdcnet_ekf_vm`.
        network_cov_scale: s, multiplies the network's Sigma in `cvrdcnet_ekf_vm_sigma`.
        lsq_sigma_scale: (3,) k_i, per-axis factor on Doppler LSQ's standard deviations.
        lsq_floor: m/s, f, added in quadrature to Doppler LSQ's standard deviations.
        network_correlation_time: (3,) s, the integrated correlation time of the network's
            errors per axis (0: white, no inflation).
        lsq_correlation_time: (3,) s, the same for Doppler LSQ's errors on its good frames.
        origin: where the numbers come from ("default" when not fitted).
        report: coverage and frame counts of the fit.
    """

    network_variance: tuple[float, float, float] = (0.1**2, 0.1**2, 0.1**2)
    network_cov_scale: float = 1.0
    lsq_sigma_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    lsq_floor: float = LSQ_FLOOR
    network_correlation_time: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lsq_correlation_time: tuple[float, float, float] = (0.0, 0.0, 0.0)
    origin: str = "default"
    report: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name in ("network_correlation_time", "lsq_correlation_time"):
            tau = np.asarray(getattr(self, name), np.float64)
            if tau.shape != (3,) or not np.all(np.isfinite(tau) & (tau >= 0)):
                raise ValueError(
                    f"SourceNoise.{name}: expected 3 finite values >= 0 (s), found "
                    f"{getattr(self, name)!r}"
                )

    def network_inflation(self, frame_interval: float) -> np.ndarray:
        """(3,) per-axis factor max(1, tau / frame_interval) on the network's variances at a
        radar frame interval (s): the white-noise equivalent of its correlated errors."""
        return _inflation(self.network_correlation_time, frame_interval)

    def lsq_inflation(self, frame_interval: float) -> np.ndarray:
        """(3,) the same factor for Doppler LSQ's (calibrated) covariance."""
        return _inflation(self.lsq_correlation_time, frame_interval)

    def calibrate_lsq(self, cov: np.ndarray) -> np.ndarray:
        """(N, 3, 3) Doppler-LSQ covariances -> K Sigma K + f^2 I (NaN rows stay NaN)."""
        k = np.asarray(self.lsq_sigma_scale, np.float64)
        return cov * (k[:, None] * k[None, :]) + self.lsq_floor**2 * np.eye(3)

    def save(self, run_dir: str | Path) -> Path:
        path = Path(run_dir) / FILE_NAME
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(dataclasses.asdict(self), indent=1) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, run_dir: str | Path) -> SourceNoise:
        """The run's fitted models, or the defaults (logged) when the run has none."""
        path = Path(run_dir) / FILE_NAME
        if not path.is_file():
            log.warning(
                "%s: not found; using uncalibrated source noise (network R = 0.1^2, Sigma and "
                "Doppler-LSQ covariance as they come); fit it with "
                "`python -m experiments.calibrate_sources`",
                path,
            )
            return cls()
        try:
            d = json.loads(path.read_text())
            return cls(
                network_variance=tuple(float(x) for x in d["network_variance"]),
                network_cov_scale=float(d["network_cov_scale"]),
                lsq_sigma_scale=tuple(float(x) for x in d["lsq_sigma_scale"]),
                lsq_floor=float(d["lsq_floor"]),
                # files written before the correlation fit: white errors, no inflation
                network_correlation_time=tuple(
                    float(x) for x in d.get("network_correlation_time", (0.0, 0.0, 0.0))
                ),
                lsq_correlation_time=tuple(
                    float(x) for x in d.get("lsq_correlation_time", (0.0, 0.0, 0.0))
                ),
                origin=str(d["origin"]),
                report=dict(d.get("report", {})),
            )
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a source-noise file ({type(e).__name__}: {e})") from e


def _inflation(tau, frame_interval: float) -> np.ndarray:
    if not (np.isfinite(frame_interval) and frame_interval > 0):
        raise ValueError(f"frame_interval: expected a positive number of s, found {frame_interval}")
    return np.maximum(1.0, np.asarray(tau, np.float64) / frame_interval)


def _finite_rows(*arrays) -> np.ndarray:
    ok = np.ones(arrays[0].shape[0], bool)
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
    return ok


def fit_network(mean: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, float]:
    """(per-axis mean squared residual, Sigma scale s) on frames with finite values.

    s solves median(r^T (s Sigma)^-1 r) = chi2(3).median, i.e. s = median(r^T Sigma^-1 r) /
    2.366: the median, because a few frames far off would otherwise set the scale for all.
    """
    ok = _finite_rows(mean, cov, truth)
    if ok.sum() < 10:
        raise ValueError(f"network: expected at least 10 frames with a target, found {ok.sum()}")
    r = mean[ok] - truth[ok]
    nis = np.einsum("ni,ni->n", r, np.linalg.solve(cov[ok], r[..., None])[..., 0])
    return np.mean(r * r, axis=0), float(np.median(nis) / chi2.median(3))


def correlation_time(
    residuals: np.ndarray,
    runs: np.ndarray,
    frame_interval: float,
    max_lag: int = MAX_CORRELATION_LAG,
) -> np.ndarray:
    """Per-axis integrated correlation time (s) of errors over runs of consecutive frames.

    rho_k = <e_t e_t+k> / <e_t^2>, pooled over the runs (pairs within one run only; errors
    not de-meaned: a bias that persists through a run is exactly the correlation that
    matters), tau = 1 + 2 sum_k rho_k over k = 1.. up to the first rho_k <= 0 (Geyer's initial
    positive sequence) and at most `max_lag` and half the longest run (a shorter run gives the
    pairs it has); times frame_interval.

    Args:
        residuals: (N, 3) estimate minus truth, frames of one run consecutive and in order;
            rows with a NaN are dropped with their pairs.
        runs: (N,) run label of each row.
        frame_interval: s between consecutive frames.
    """
    e = np.asarray(residuals, np.float64)
    runs = np.asarray(runs)
    if e.ndim != 2 or e.shape[1] != 3 or runs.shape != (e.shape[0],):
        raise ValueError(f"residuals (N, 3) and runs (N,): found {e.shape} and {runs.shape}")
    if not (np.isfinite(frame_interval) and frame_interval > 0):
        raise ValueError(f"frame_interval: expected a positive number of s, found {frame_interval}")
    groups = [e[runs == r] for r in np.unique(runs)]
    longest = max((len(g) for g in groups), default=0)
    lags = min(int(max_lag), longest // 2)
    if lags < 1:
        raise ValueError(f"runs: expected a run of at least 2 frames, the longest has {longest}")

    def mean_product(k):
        prods = [g[: len(g) - k] * g[k:] for g in groups if len(g) > k]
        prods = np.concatenate([p[np.all(np.isfinite(p), axis=1)] for p in prods])
        return prods.mean(axis=0) if len(prods) else np.zeros(3)  # no pair: no correlation

    var = mean_product(0)
    tau = np.ones(3)
    alive = var > 0
    for k in range(1, lags + 1):
        rho = np.where(alive, mean_product(k) / np.where(var > 0, var, 1.0), 0.0)
        alive &= rho > 0
        tau += np.where(alive, 2.0 * rho, 0.0)
        if not alive.any():
            break
    return tau * float(frame_interval)


def lsq_coverage(k: float, r: np.ndarray, var: np.ndarray, floor: float) -> float:
    """Fraction of |r| <= sqrt(k^2 var + floor^2)."""
    return float(np.mean(np.abs(r) <= np.sqrt(k * k * var + floor * floor)))


def fit_lsq(
    mean: np.ndarray, cov: np.ndarray, truth: np.ndarray, floor: float = LSQ_FLOOR
) -> np.ndarray:
    """Per-axis k_i with 1-sigma coverage 0.683 of `K Sigma K + f^2 I` on the frames that
    succeeded and are within `LSQ_GROSS` of the target on every axis."""
    ok = _finite_rows(mean, cov, truth)
    # Gross failures (Doppler folding: a velocity period is ~4 m/s) are not noise: they are the
    # robust filter's to catch, and fitted here they would inflate every good frame's sigma.
    ok[ok] &= np.all(np.abs(mean[ok] - truth[ok]) < LSQ_GROSS, axis=1)
    if ok.sum() < 10:
        raise ValueError(
            f"doppler_lsq: expected at least 10 valid frames within {LSQ_GROSS} m/s of the "
            f"target, found {ok.sum()}"
        )
    r = mean[ok] - truth[ok]
    k = np.ones(3)
    for i in range(3):
        var = cov[ok, i, i]

        def excess(log_k, i=i, var=var):
            return lsq_coverage(np.exp(log_k), r[:, i], var, floor) - ONE_SIGMA

        lo, hi = np.log(0.1), np.log(1e3)
        if excess(lo) >= 0:  # the floor alone already covers enough
            k[i] = 0.1
        elif excess(hi) < 0:
            k[i] = 1e3
        else:
            k[i] = float(np.exp(brentq(excess, lo, hi, xtol=1e-4)))
    return k


def _coverage(mean, cov, truth) -> list[float]:
    ok = _finite_rows(mean, cov, truth)
    r = np.abs(mean[ok] - truth[ok])
    sig = np.sqrt(np.diagonal(cov[ok], axis1=1, axis2=2))
    return [float(x) for x in np.mean(r <= sig, axis=0)]


def fit_source_noise(
    network, lsq=None, *, origin: str, floor: float = LSQ_FLOOR, runs=None, frame_interval=None
) -> SourceNoise:
    """Fit both models from (mean, cov, truth) triples of the validation frames.

    Args:
        network: (mean (N, 3), cov (N, 3, 3), truth (N, 3)) of the network.
        lsq: the same for Doppler LSQ (NaN rows: failed frames), or None to keep its defaults.
        origin: recorded in the result (e.g. the dataset file and split).
        runs, frame_interval: (N,) run labels of consecutive frames and the s between them,
            to fit the correlation times (both sources' frames in the same order); None:
            errors taken as white.
    """
    variance, scale = fit_network(*network)
    tau = np.zeros(3)
    if runs is not None:
        tau = correlation_time(network[0] - network[2], runs, frame_interval)
    report = {
        "network_frames": int(_finite_rows(*network).sum()),
        "network_correlation_frames": [float(x) for x in tau / (frame_interval or 1.0)],
        "network_coverage_1sigma_before": _coverage(*network),
        "network_coverage_1sigma_after": _coverage(network[0], network[1] * scale, network[2]),
    }
    k, lsq_tau = np.ones(3), np.zeros(3)
    if lsq is not None:
        try:
            k = fit_lsq(*lsq, floor=floor)
        except ValueError as e:  # too few good frames: keep the uncalibrated covariance, say so
            log.warning("%s: Doppler-LSQ covariance not fitted (%s); kept as it comes", origin, e)
            report["lsq_not_fitted"] = str(e)
            k = np.ones(3)
        cal = SourceNoise(lsq_sigma_scale=tuple(k), lsq_floor=floor)
        finite = _finite_rows(*lsq)
        good = finite & np.all(np.abs(lsq[0] - lsq[2]) < LSQ_GROSS, axis=1)
        fitted = tuple(a[good] for a in lsq)
        if runs is not None and good.sum() >= 10:  # failed, gross frames break their pairs
            err = np.where(good[:, None], lsq[0] - lsq[2], np.nan)
            lsq_tau = correlation_time(err, runs, frame_interval)
            report["lsq_correlation_frames"] = [float(x) for x in lsq_tau / frame_interval]
        report |= {
            "lsq_frames": int(finite.sum()),
            "lsq_frames_failed": int((~finite).sum()),
            "lsq_frames_gross": int((finite & ~good).sum()),
            # on the frames the fit uses (not failed, not gross)
            "lsq_coverage_1sigma_before": _coverage(*fitted),
            "lsq_coverage_1sigma_after": _coverage(
                fitted[0], cal.calibrate_lsq(fitted[1]), fitted[2]
            ),
        }
    return SourceNoise(
        network_variance=tuple(float(v) for v in variance),
        network_cov_scale=scale,
        lsq_sigma_scale=tuple(float(x) for x in k),
        lsq_floor=floor,
        network_correlation_time=tuple(float(x) for x in tau),
        lsq_correlation_time=tuple(float(x) for x in lsq_tau),
        origin=origin,
        report=report,
    )


def _consecutive_blocks(rows, sequence_id, frame_index, max_frames: int):
    """(rows, run labels): per sequence, its centred block of at most max_frames / sequences
    rows; a gap in frame_index starts a new run."""
    seqs = np.unique(sequence_id[rows])
    per = max(2, int(max_frames) // max(len(seqs), 1))
    picked, labels, next_label = [], [], 0
    for s in seqs:
        r = rows[sequence_id[rows] == s]
        r = r[np.argsort(frame_index[r])]
        start = max(0, (r.size - per) // 2)
        r = r[start : start + per]
        run = next_label + np.cumsum(np.r_[0, np.diff(frame_index[r]) != 1])
        picked.append(r)
        labels.append(run)
        next_label = int(run[-1]) + 1
    rows, labels = np.concatenate(picked), np.concatenate(labels)
    order = np.argsort(rows, kind="stable")  # HDF5 reads want increasing rows
    if np.any(np.diff(frame_index[rows[order]])[np.diff(labels[order]) == 0] != 1):
        raise ValueError("dataset: a sequence's frames are not stored in frame order")
    return rows[order], labels[order]


def _frame_interval(timestamps: np.ndarray, runs: np.ndarray) -> float:
    """Median s between consecutive frames within the runs."""
    gaps = np.concatenate([np.diff(timestamps[runs == r]) for r in np.unique(runs)])
    if gaps.size == 0 or not np.isfinite(np.median(gaps)) or np.median(gaps) <= 0:
        raise ValueError("source noise: no two consecutive frames to measure the frame interval")
    return float(np.median(gaps))


def calibrate_from_dataset(
    dataset_path: str | Path,
    run_dir: str | Path,
    *,
    split: str = "val",
    max_frames: int = 240,
    classical: bool = True,
    progress: bool = True,
) -> SourceNoise:
    """Fit `SourceNoise` on a dataset split with the run's best model; write it into run_dir.

    Each sequence of the split gives one centred block of consecutive frames (at most
    `max_frames` in all), so that the network's error correlation can be measured; the targets
    are the dataset's. Doppler LSQ runs on the same raw ADC frames.
    """
    import jax
    from tqdm.auto import tqdm

    from .baselines import detector_config, doppler_lsq
    from .dataset import open_dataset
    from .inference import load_trained_model, predict
    from .parallel import row_batches
    from .radar import make_detector

    model = load_trained_model(run_dir)
    with open_dataset(dataset_path, cube_config=model.cube) as ds:
        rows = ds.split_rows[split]
        if rows.size == 0:
            raise ValueError(f"{dataset_path}: split {split!r} is empty; nothing to fit on")
        rows, runs = _consecutive_blocks(rows, ds.sequence_id, ds.frame_index, max_frames)
        truth = ds.velocity[rows].astype(np.float64)
        frame_interval = _frame_interval(ds.timestamp[rows], runs)
        net_m, net_c, lsq_m, lsq_c = [], [], [], []
        detector = make_detector(ds.calib) if classical else None
        lsq_config = detector_config(float(detector.prep.velocity_period)) if classical else None
        key = jax.random.key(0)
        batch = 8
        bar = tqdm(total=rows.size, desc="source noise", unit="frame", disable=not progress)
        for r in row_batches(rows, batch):
            # Normalised with the run's statistics, as fusion does (the run may have been
            # trained on another dataset than the one its noise is fitted on).
            inv_scale = (1.0 / model.norm.cube_scale).astype(np.float32)[:, None, None]
            m, c = predict(model, ds.raw_cubes(r) * inv_scale, batch_size=batch)
            net_m.append(m)
            net_c.append(c)
            if detector is not None:
                key, sub = jax.random.split(key)
                est = doppler_lsq(detector(ds.read_adc(r)), sub, lsq_config)
                lsq_m.append(np.asarray(est.velocity, np.float64))
                lsq_c.append(np.asarray(est.covariance, np.float64))
            bar.update(r.size)
        bar.close()
    network = (np.concatenate(net_m).astype(np.float64), np.concatenate(net_c), truth)
    lsq = (np.concatenate(lsq_m), np.concatenate(lsq_c), truth) if classical else None
    noise = fit_source_noise(
        network,
        lsq,
        origin=f"{Path(dataset_path).name}:{split}",
        runs=runs,
        frame_interval=frame_interval,
    )
    path = noise.save(run_dir)
    log.info("wrote %s: %s", path, noise.report)
    return noise
