"""Fusion never hurts (docs/design.md §10, §12): a matrix of data the project did not tune for.

For every case, each fused method's MAE per axis must be <= 1.1 x the better of its
instantaneous input and `imu_only` (same start, same IMU), + 0.02 m/s. The cases cross
- IMU streams of the simulator (no radar frames are needed for these): the default tactical
  IMU, a consumer MEMS IMU (0.2 deg/s turn-on gyro bias, 10x the noise), and an IMU mounted on
  its side (the foreign configuration's mounting, with its own calib);
- velocity sources built from the exact radar velocity: honest noise, a biased source, an
  overconfident covariance, outlier bursts, a source that is off by metres per second (what a
  network trained on another simulator did on foreign data), and a 1 s dropout.
The filter is configured as `experiments.fuse` configures it: started from the data, the
datasheet IMU preset (never the simulator's numbers), the robust rules on.

The radar-level cases of the matrix (ADC level x0.1 and x10, the flipped array sign) are in
`test_radar_level_cases_keep_doppler_lsq_and_its_fusion`.
"""

from __future__ import annotations

import numpy as np
import pytest
from fusion_cases import DURATION, _assert_never_hurts, _imu_case, _source

from egovel_jax.fusion import FuseConfig, run_methods, summarise
from egovel_jax.sim import SimConfig
from egovel_jax.source_noise import SourceNoise, correlation_time

IMU_CASES = {
    "tactical": SimConfig(duration=DURATION),
    "consumer": SimConfig(duration=DURATION, imu_grade="consumer"),
    "rotated_mount": SimConfig(duration=DURATION, imu_mounting="rotated", seed=3),
}


SOURCES = (
    "honest",
    "biased",
    "overconfident",
    "outlier_bursts",
    "far_off",
    "fails_later",
    "dropout",
)


@pytest.fixture(scope="module", params=sorted(IMU_CASES))
def imu_case(request):
    return request.param, *_imu_case(IMU_CASES[request.param])


@pytest.mark.parametrize("kind", SOURCES)
def test_fusion_never_hurts(imu_case, kind):
    name, seq, truth = imu_case
    rng = np.random.default_rng(len(kind))
    mean, cov = _source(kind, truth, rng)
    # A source that is off from its first frame cannot start the filter: that case starts
    # from the truth (the setting in which the network was seen 10 m/s off on a walk).
    cfg = FuseConfig(init="groundtruth" if kind == "far_off" else "data")
    estimates = run_methods(seq, mean, cov, truth, cfg)
    summary = summarise(estimates, truth)
    _assert_never_hurts(
        summary,
        (("cvrdcnet_ekf_vm", "cvrdcnet"), ("cvrdcnet_ekf_vm_sigma", "cvrdcnet")),
        f"{name}/{kind}",
    )
    if kind == "honest":  # and where the source is good, fusion is as good as the source
        mae = np.asarray(summary["cvrdcnet_ekf_vm_sigma"]["mae"])
        assert np.all(mae <= 1.1 * np.asarray(summary["cvrdcnet"]["mae"])), mae


def test_the_start_comes_from_the_credible_source():
    """A folding classical source (Doppler LSQ aliasing) cannot start the filter; a good one
    with the smaller sigma does."""
    seq, truth = _imu_case(IMU_CASES["tactical"])
    rng = np.random.default_rng(0)
    n = truth.shape[0]
    net = (truth + rng.normal(0, 0.1, truth.shape), np.broadcast_to(0.1**2 * np.eye(3), (n, 3, 3)))
    good = (
        truth + rng.normal(0, 0.03, truth.shape),
        np.broadcast_to(0.03**2 * np.eye(3), (n, 3, 3)),
    )
    folded = good[0] + np.where(np.arange(n) % 2 == 0, 4.0, 0.0)[:, None] * np.array([1.0, 0, 0])
    for classical, expected in ((good, "doppler_lsq"), ((folded, good[1]), "cvrdcnet")):
        reports: dict = {}
        run_methods(seq, *net, truth, FuseConfig(), classical=classical, reports=reports)
        assert reports["init_source"] == expected


def test_the_fixed_r_can_earn_more_trust_than_the_network_covariance_modes():
    """`cvrdcnet_ekf_vm`'s one validation variance may be far too loose for a sequence: its noise
    scale may go down to 1/16 (`FIXED_R_NOISE_SCALE_MIN`), the per-frame modes' to 1/4, the
    plain EKF's nowhere; fuse.json reports the bounds."""
    from egovel_jax.fusion import FIXED_R_NOISE_SCALE_MIN

    seq, truth = _imu_case(IMU_CASES["tactical"])
    rng = np.random.default_rng(1)
    mean, cov = _source("honest", truth, rng)  # sigma 0.05, where validation said 1 m/s
    loose = SourceNoise(network_variance=(1.0, 1.0, 1.0))
    reports: dict = {}
    run_methods(seq, mean, cov, truth, FuseConfig(), noise=loose, reports=reports)
    vm, vm_sigma = reports["cvrdcnet_ekf_vm"], reports["cvrdcnet_ekf_vm_sigma"]
    assert vm["noise_scale_bounds"] == [FIXED_R_NOISE_SCALE_MIN, 100.0]
    assert vm_sigma["noise_scale_bounds"] == [0.25, 100.0]
    # the honest source is 20x better than its R: the scale uses the range below 1/4
    assert np.all(np.asarray(vm["noise_scale_final"]) < 0.2), vm["noise_scale_final"]
    plain: dict = {}
    run_methods(seq, mean, cov, truth, FuseConfig(robust=False), noise=loose, reports=plain)
    assert plain["cvrdcnet_ekf_vm"]["noise_scale_bounds"] == [1.0, 1.0]


def test_fuse_config_refuses_an_unknown_update():
    with pytest.raises(ValueError, match="FuseConfig.update: expected one of"):
        FuseConfig(update="kalman")


@pytest.mark.parametrize("update", [pytest.param("iekf", marks=pytest.mark.slow), "ukf"])
def test_every_update_fuses_an_honest_source(update, monkeypatch):
    """`FuseConfig.update` reaches the filter: the iterated and unscented updates fuse an
    honest source as well as it is (and never worse than the IMU alone), as the EKF does."""
    from egovel_jax import fusion
    from egovel_jax.fusion import summarise

    compiled = []
    real_jit = fusion.ekf.jit_filter
    monkeypatch.setattr(
        fusion.ekf, "jit_filter", lambda **kw: compiled.append(kw) or real_jit(**kw)
    )
    seq, truth = _imu_case(IMU_CASES["tactical"])
    mean, cov = _source("honest", truth, np.random.default_rng(len("honest")))
    estimates = run_methods(seq, mean, cov, truth, FuseConfig(update=update))
    assert compiled == [{"update": update}]
    summary = summarise(estimates, truth)
    _assert_never_hurts(summary, (("cvrdcnet_ekf_vm_sigma", "cvrdcnet"),), f"tactical/{update}")
    mae = np.asarray(summary["cvrdcnet_ekf_vm_sigma"]["mae"])
    assert np.all(mae <= 1.1 * np.asarray(summary["cvrdcnet"]["mae"])), mae


def _ar1(rng, n, rho):
    """(n,) stationary AR(1) series of unit variance."""
    x = np.zeros(n)
    x[0] = rng.normal()
    for t in range(1, n):
        x[t] = rho * x[t - 1] + rng.normal() * np.sqrt(1 - rho**2)
    return x


def test_a_source_with_correlated_errors_counts_once_per_correlation_time():
    """A network whose forward-speed error persists (AR(1), rho 0.97 per 0.2 s frame, sigma
    1 m/s: what ours does on the longboard): with the correlation time fitted on a validation
    draw, its R and Sigma are inflated by tau / dt and the fused x error is less than half that
    of a white-noise fit, within the bound; the white fit follows the source. `_vm` keeps less
    of the gain (measured 0.33 against 0.46 m/s; 0.21 with the noise scale bounded at 1/4):
    its noise scale may go down to 1/16, and covariance matching reads an error that moves
    slowly as a small one and takes part of the inflation back."""
    seq, truth = _imu_case(IMU_CASES["tactical"])
    n = truth.shape[0]
    dt = float(np.median(np.diff(seq.radar_timestamps)))
    rng = np.random.default_rng(1)

    def source():
        x = _ar1(rng, n, 0.97)
        err = np.stack([x, rng.normal(0, 0.1, n), rng.normal(0, 0.1, n)], axis=1)
        return truth + err, np.broadcast_to(np.diag([1.0, 0.01, 0.01]), (n, 3, 3)).copy()

    val_mean, _ = source()
    variance = tuple(np.mean((val_mean - truth) ** 2, axis=0))
    tau = correlation_time(val_mean - truth, np.zeros(n), dt)
    assert tau[0] / dt > 20 and tau[1] / dt < 2
    mean, cov = source()
    maes = {}
    for name, tau_used in (("white", (0.0, 0.0, 0.0)), ("fitted", tuple(tau))):
        noise = SourceNoise(network_variance=variance, network_correlation_time=tau_used)
        summary = summarise(run_methods(seq, mean, cov, truth, FuseConfig(), noise=noise), truth)
        maes[name] = summary
    pairs = (("cvrdcnet_ekf_vm", "cvrdcnet"), ("cvrdcnet_ekf_vm_sigma", "cvrdcnet"))
    _assert_never_hurts(maes["fitted"], pairs, "correlated")
    for (fused, _), gain in zip(pairs, (0.8, 0.5), strict=True):
        fitted_x, white_x = maes["fitted"][fused]["mae"][0], maes["white"][fused]["mae"][0]
        assert fitted_x < gain * white_x, (fused, fitted_x, white_x)


def test_doppler_lsq_with_correlated_errors_fuses_to_a_consistent_covariance():
    """Doppler LSQ errors that persist (AR(1), rho 0.95, honest marginal sigma 5 cm/s): fed
    as white, the fused covariance is overconfident (NEES 61 for 3 degrees of freedom); with
    the correlation time fitted on a validation draw it is 4.8, and the fused MAE still meets
    the bound. Either way fuse's report flags its innovations as correlated (lag-1
    autocorrelation 0.8-0.9), and not those of the white network source beside it."""
    seq, truth = _imu_case(IMU_CASES["tactical"])
    n = truth.shape[0]
    dt = float(np.median(np.diff(seq.radar_timestamps)))
    rng = np.random.default_rng(2)

    def source():
        err = 0.05 * np.stack([_ar1(rng, n, 0.95) for _ in range(3)], axis=1)
        return truth + err, np.broadcast_to(0.05**2 * np.eye(3), (n, 3, 3)).copy()

    val_mean, _ = source()
    tau = correlation_time(val_mean - truth, np.zeros(n), dt)
    net = (truth + rng.normal(0, 0.3, truth.shape), np.broadcast_to(0.09 * np.eye(3), (n, 3, 3)))
    lsq = source()
    nees, lag1 = {}, {}
    for name, tau_used in (("white", (0.0, 0.0, 0.0)), ("fitted", tuple(tau))):
        noise = SourceNoise(lsq_sigma_scale=(1.0, 1.0, 1.0), lsq_floor=0.0,
                            lsq_correlation_time=tau_used)  # fmt: skip
        cfg = FuseConfig(correlated_noise="both")
        reports = {}
        est = run_methods(seq, *net, truth, cfg, classical=lsq, noise=noise, reports=reports)
        summary = summarise(est, truth)
        nees[name] = summary["doppler_lsq_ekf"]["nees"]
        lag1[name] = reports["doppler_lsq_ekf"]["innovation_lag1"]
        white_source = reports["cvrdcnet_ekf_vm_sigma"]["innovation_lag1"]
        # The report says which source is not white: the inflation scales R, it does not whiten.
        assert np.all(np.asarray(lag1[name]["lag1"]) > 5 * lag1[name]["sigma"]), lag1[name]
        assert np.all(np.abs(white_source["lag1"]) < 3 * white_source["sigma"]), white_source
        if name == "fitted":
            _assert_never_hurts(summary, (("doppler_lsq_ekf", "doppler_lsq"),), "correlated lsq")
    assert nees["white"] > 20 and nees["fitted"] < 8, nees
    with pytest.raises(ValueError, match="FuseConfig.correlated_noise: expected one of"):
        FuseConfig(correlated_noise="lsq")


@pytest.fixture(scope="module")
def excursion_ride():
    """The foreign ride's miss, reproduced without a network (docs/fusion.md, "Where fusion
    still loses"): the foreign configuration's ride (consumer IMU on its side, 3-6 m/s) and a
    source like our network there, AR(1) errors (rho 0.9, sigma 0.25 / 0.1 / 0.1 m/s, claimed
    honestly) with three stretches of 1.2-2 s in which x is 0.8-1.2 m/s low. The noise model
    (fixed R, correlation time) comes from a draw without the stretches, as validation data
    would give it."""
    seq, truth = _imu_case(SimConfig.foreign(duration=30.0), "longboard_run2")
    n = truth.shape[0]
    rng = np.random.default_rng(2)
    sigma = np.array([0.25, 0.1, 0.1])

    def draw():
        return sigma * np.stack([_ar1(rng, n, 0.9) for _ in range(3)], axis=1)

    val_err = draw()
    noise = SourceNoise(
        network_variance=tuple(np.mean(val_err**2, axis=0)),
        network_correlation_time=tuple(correlation_time(val_err, np.zeros(n), 0.2)),
    )
    err = draw()
    for start, length, size in ((40, 8, -1.0), (56, 10, -1.2), (100, 6, -0.8)):
        err[start : start + length, 0] += size
    cov = np.broadcast_to(np.diag(sigma**2), (n, 3, 3)).copy()
    estimates = run_methods(seq, truth + err, cov, truth, FuseConfig(), noise=noise)
    return summarise(estimates, truth)


@pytest.mark.parametrize("fused", ["cvrdcnet_ekf_vm", "cvrdcnet_ekf_vm_sigma"])
def test_excursions_of_the_source_on_a_ride_do_not_leave_the_filter_behind(excursion_ride, fused):
    """Without the fading memory on P the filter follows the second excursion (the noise scale,
    grown on the first one, has come down) and then lags the source's return by 4-6 s:
    covariance matching puts the whole innovation excess on the source's R while the state,
    not the source, is off (`_vm` x 0.514, `_vm_sigma` 0.633 against a bound of 0.412). With
    it, the innovations' persistence inflates P along x and the state comes back."""
    _assert_never_hurts(excursion_ride, ((fused, "cvrdcnet"),), "excursion ride")
