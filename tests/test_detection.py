"""CFAR point cloud with Doppler (egovel_jax.radar.detection; docs/design.md §3, §8; issue 6).

ADC frames are synthesised here from the signal formula of docs/design.md §3 (TDM: TX m of loop l
starts at (l * 12 + m) Tc; r at the chirp start), independently of the simulator.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from egovel_jax.baselines import DopplerLsqConfig, detector_config, doppler_lsq
from egovel_jax.coloradar.types import SPEED_OF_LIGHT
from egovel_jax.radar import adc_to_range_doppler, ti_cascade_calib, virtual_array_positions
from egovel_jax.radar.detection import (
    CfarConfig,
    DetectionConfig,
    cfar_detect,
    cfar_statistic,
    cfar_statistic_at,
    cfar_threshold_scale,
    detect_points,
    make_detector,
    prepare_detection,
    range_doppler_power,
)

CALIB = ti_cascade_calib()
WF = CALIB.waveform
NTX, NRX, NL, NS = WF.num_tx, WF.num_rx, WF.num_chirps_per_frame, WF.num_adc_samples_per_chirp
RANGE_BIN = WF.range_resolution  # 0.0593 m
DOPPLER_BIN = WF.velocity_resolution  # 0.254 m/s
# One "angle bin" of the 86-element half-wavelength row in u_y: lambda / (86 d).
AZIMUTH_BIN_UY = WF.wavelength / (86 * CALIB.antenna.element_spacing)


def unit(az_deg, el_deg):
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def synth_frame(targets, noise_std=1.0, rng=None):
    """The signal (docs/design.md §3) of point scatterers + complex white noise, (tx, rx, chirp,
    sample).

    targets: (range m, radial velocity m/s, unit direction, amplitude) each. On virtual element
    (m, q), loop l, sample n: `a exp(j (2 pi S tau n / fs + 2 pi f0 tau + (2 pi / lambda)
    (u_y y_mq + u_z z_mq)))` with `tau = 2 (r + v (l * 12 + m) Tc) / c`. The sum is separable
    into an array term (m, q), a slow-time term (m, l) and a fast-time term (m, l, n).
    """
    lam = SPEED_OF_LIGHT / WF.start_frequency
    pos = virtual_array_positions(CALIB.antenna).reshape(NTX, NRX, 3)
    m = np.arange(NTX)[:, None]
    loop = np.arange(NL)[None, :]
    t_fast = np.arange(NS) / WF.adc_sample_frequency
    array_terms, slow_terms, fast_terms = [], [], []
    for r0, v, u, a in targets:
        tau = 2.0 * (r0 + v * (loop * NTX + m) * WF.chirp_period) / SPEED_OF_LIGHT  # (m, l)
        array_terms.append(a * np.exp(1j * 2 * np.pi / lam * (pos @ np.asarray(u))))
        slow_terms.append(np.exp(1j * 2 * np.pi * WF.start_frequency * tau))
        fast_terms.append(np.exp(1j * 2 * np.pi * WF.frequency_slope * tau[..., None] * t_fast))
    x = np.einsum(
        "kmq,kml,kmln->mqln", np.stack(array_terms), np.stack(slow_terms), np.stack(fast_terms)
    )
    if noise_std:
        x = x + noise_std / np.sqrt(2) * (rng.normal(size=x.shape) + 1j * rng.normal(size=x.shape))
    return x.astype(np.complex64)


def folded(v, period):
    return (v + period / 2) % period - period / 2


def angle_deg(a, b):
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    return np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0)))


@pytest.fixture(scope="module")
def detector():
    return make_detector(CALIB, DetectionConfig())


def strongest(cloud):
    """Position (3,), radial velocity, wrap and SNR of the strongest (first) valid point."""
    assert bool(cloud.valid[0])
    p = np.array([float(cloud.x[0]), float(cloud.y[0]), float(cloud.z[0])])
    return p, float(cloud.radial_velocity[0]), int(cloud.doppler_wrap[0]), float(cloud.snr_db[0])


# ---------------------------------------------------------------------------------------------
# point target: range, angles, radial velocity


@pytest.mark.parametrize(
    "r0, v, az, el",
    [
        (5.3, 1.1, 20.0, 10.0),
        (9.71, -0.62, -41.0, -6.0),
        (2.47, 0.0, 3.0, 17.0),
        (12.9, 1.6, 55.0, -12.0),
    ],
)
def test_point_target_position_and_radial_velocity(detector, rng, r0, v, az, el):
    u = unit(az, el)
    cloud = detector(jnp.asarray(synth_frame([(r0, v, u, 0.3)], 1.0, rng)))
    p, vr, wrap, snr = strongest(cloud)
    r = np.linalg.norm(p)
    u_hat = p / r
    assert abs(r - r0) < 0.3 * RANGE_BIN  # within a range bin, and interpolated
    assert abs(u_hat[1] - u[1]) < 0.25 * AZIMUTH_BIN_UY  # within an azimuth bin
    az_hat = np.degrees(np.arctan2(u_hat[1], u_hat[0]))
    el_hat = np.degrees(np.arcsin(u_hat[2]))
    assert abs(az_hat - az) < 0.3 and abs(el_hat - el) < 1.0
    # Receding positive; the frame's range migration is inside the interpolation error.
    assert abs(vr - v) < 0.1 * DOPPLER_BIN
    assert wrap == 0
    # 0.3 amplitude in unit noise over 256 x 16 samples: -10.5 + 36.1 dB minus window losses.
    assert 15.0 < snr < 26.0


def test_int16_frame_and_batch_agree_with_complex_single_frame(detector, rng):
    targets = [(4.2, -0.8, unit(-12.0, 4.0), 0.3), (7.7, 0.9, unit(30.0, -9.0), 0.2)]
    frame = synth_frame(targets, 1.0, rng)
    single = detector(jnp.asarray(frame))
    iq = np.stack([frame.real, frame.imag], axis=-1) * (500.0)  # noise about 350 counts rms
    adc16 = np.round(iq).astype(np.int16)
    batch = detector(jnp.asarray(np.stack([adc16, adc16])))
    assert batch.x.shape == (2, 256) and single.x.shape == (256,)
    for field in ("x", "y", "z", "radial_velocity"):
        a, b = np.asarray(getattr(single, field)), np.asarray(getattr(batch, field))
        np.testing.assert_allclose(b[0, :2], a[:2], atol=2e-3)
        np.testing.assert_array_equal(b[0], b[1])
    # Two targets -> the two strongest points are them (order by power: the 0.3 one first).
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(single.positions[:2]), axis=-1), [4.2, 7.7], atol=0.02
    )


def test_per_channel_gain_phase_and_frequency_errors_are_calibrated_out(rng):
    """Channel errors as the board has them (docs/design.md §4, step 2): the raw samples carry
    P[tx, rx] and a frequency offset F[tx, rx] (FFT bins); the calibration file undoes them."""
    phase = rng.uniform(0.5, 2.0, (NTX, NRX)) * np.exp(1j * rng.uniform(0, 2 * np.pi, (NTX, NRX)))
    freq = rng.normal(0.0, 0.5, (NTX, NRX))
    calib = ti_cascade_calib(phase_calibration=phase, frequency_calibration=freq)
    u = unit(-27.0, 8.0)
    clean = synth_frame([(6.6, 0.7, u, 0.3)], 0.0)
    n = np.arange(NS)
    error = (phase / phase[0, 0])[:, :, None] * np.exp(
        2j * np.pi * (freq - freq[0, 0])[:, :, None] * n / NS
    )
    noise = (rng.normal(size=clean.shape) + 1j * rng.normal(size=clean.shape)) / np.sqrt(2)
    raw = (clean * error[:, :, None, :] + noise).astype(np.complex64)
    calibrated = make_detector(calib, DetectionConfig())
    p, vr, _, _ = strongest(calibrated(jnp.asarray(raw)))
    assert angle_deg(p, u) < 0.3 and abs(np.linalg.norm(p) - 6.6) < 0.3 * RANGE_BIN
    assert abs(vr - 0.7) < 0.1 * DOPPLER_BIN
    # Without the calibration the channel phases are scrambled: the direction is lost.
    p_raw = strongest(make_detector(CALIB, DetectionConfig())(jnp.asarray(raw)))[0]
    assert angle_deg(p_raw, u) > 3.0


def test_detector_rejects_bad_input():
    with pytest.raises(ValueError, match="CfarConfig.kind"):
        CfarConfig(kind="go")
    with pytest.raises(ValueError, match="false_alarm_rate"):
        CfarConfig(false_alarm_rate=0.0)
    with pytest.raises(ValueError, match="azimuth_window"):
        DetectionConfig(azimuth_window="kaiser")
    cfg = DetectionConfig(max_points=5000)
    prep = prepare_detection(CALIB, cfg)
    with pytest.raises(ValueError, match="max_points"):
        detect_points(jnp.zeros((NTX, NRX, NL, NS), jnp.complex64), prep, cfg)
    with pytest.raises(ValueError, match="adc: expected shape"):
        detect_points(jnp.zeros((NTX, NRX, NL, 128), jnp.complex64), prep, DetectionConfig())


# ---------------------------------------------------------------------------------------------
# TDM-MIMO compensation


def test_tdm_compensation_matters_for_a_fast_target(detector, rng):
    u = unit(25.0, 10.0)
    frame = jnp.asarray(synth_frame([(6.1, 1.9, u, 0.3)], 1.0, rng))
    with_comp = strongest(detector(frame))[0]
    without = strongest(make_detector(CALIB, DetectionConfig(tdm_compensation=False))(frame))[0]
    err_on, err_off = angle_deg(with_comp, u), angle_deg(without, u)
    # 4 pi v m Tc / lambda = 0.25 rad per TX slot at 1.9 m/s: 2.7 rad across the 12 slots.
    assert err_on < 0.3
    assert err_off > 2.0 and err_off > 10 * err_on


def test_aliased_target_wrap_found_on_redundant_elements(detector, rng):
    u = unit(-18.0, 6.0)
    v = 3.2  # beyond +-v_max: folds to about -0.79 m/s
    frame = jnp.asarray(synth_frame([(8.3, v, u, 0.3)], 1.0, rng))
    p, vr, wrap, _ = strongest(detector(frame))
    period = float(detector.prep.velocity_period)
    assert period == pytest.approx(2 * WF.max_unambiguous_velocity, rel=0.02)
    assert wrap == 1
    assert abs(vr - folded(v, period)) < 0.1 * DOPPLER_BIN  # reported folded, not "fixed"
    assert abs(vr + wrap * period - v) < 0.1 * DOPPLER_BIN
    assert angle_deg(p, u) < 0.3
    no_wrap = make_detector(CALIB, DetectionConfig(max_doppler_wrap=0))
    p0, vr0, wrap0, _ = strongest(no_wrap(frame))
    assert wrap0 == 0 and abs(vr0 - vr) < 1e-3
    assert angle_deg(p0, u) > 2.0  # residual 2 pi m / 12 per TX slot spoils the direction


# ---------------------------------------------------------------------------------------------
# CFAR


def _brute_force_statistic(power, cfar):
    off = cfar.training_offsets()
    nr, nd = power.shape
    out = np.empty_like(power)
    n = off.shape[0]
    k = max(1, min(n, int(round(cfar.os_rank * n))))
    for i in range(nr):
        for j in range(nd):
            t = power[(i + off[:, 0]) % nr, (j + off[:, 1]) % nd]
            out[i, j] = t.mean() if cfar.kind == "ca" else np.sort(t)[k - 1]
    return out


@pytest.mark.parametrize("kind", ["ca", "os"])
def test_cfar_statistic_and_test_match_brute_force(rng, kind):
    cfar = CfarConfig(kind=kind, guard_range=2, guard_doppler=1, train_range=3, train_doppler=2)
    power = rng.gamma(4.0, size=(40, 16)).astype(np.float32)
    power[7, 3] = 300.0  # a target: its training neighbours must not see themselves
    ref = _brute_force_statistic(power.astype(np.float64), cfar)
    statistic = jax.jit(cfar_statistic, static_argnums=1)(jnp.asarray(power), cfar)
    np.testing.assert_allclose(np.asarray(statistic), ref, rtol=1e-5)
    r = jnp.asarray([0, 7, 39, 20], jnp.int32)
    d = jnp.asarray([0, 3, 15, 8], jnp.int32)
    np.testing.assert_allclose(
        np.asarray(jax.jit(cfar_statistic_at, static_argnums=3)(jnp.asarray(power), r, d, cfar)),
        ref[np.asarray(r), np.asarray(d)],
        rtol=1e-5,
    )
    alpha = 1.7
    det = np.asarray(jax.jit(cfar_detect, static_argnums=2)(jnp.asarray(power), alpha, cfar))
    np.testing.assert_array_equal(det, power > alpha * ref)
    assert det[7, 3]


def test_cfar_threshold_matches_classical_closed_forms():
    rect = np.ones(64)
    pfa = 1e-3
    ca = CfarConfig(
        kind="ca",
        guard_range=1,
        guard_doppler=1,
        train_range=4,
        train_doppler=1,
        false_alarm_rate=pfa,
    )
    n = ca.training_offsets().shape[0]
    alpha, scale = cfar_threshold_scale(ca, 1.0, rect, rect)
    assert alpha == pytest.approx(n * (pfa ** (-1.0 / n) - 1.0), rel=1e-6)  # K = 1: exponential
    assert scale == 1.0
    os_cfg = CfarConfig(
        kind="os",
        guard_range=1,
        guard_doppler=1,
        train_range=4,
        train_doppler=1,
        false_alarm_rate=pfa,
        os_rank=0.75,
    )
    alpha, _ = cfar_threshold_scale(os_cfg, 1.0, rect, rect)
    k = int(round(0.75 * n))
    # Rohling: Pfa = prod_{i < k} (N - i) / (N - i + alpha) for exponential noise.
    rohling = np.prod([(n - i) / (n - i + alpha) for i in range(k)])
    assert rohling == pytest.approx(pfa, rel=0.02)
    # Many channels: X / Z ~ F(2K, 2 N K) for CA.
    alpha_k, _ = cfar_threshold_scale(ca, 192.0, rect, rect)
    assert alpha_k == pytest.approx(stats.f.isf(pfa, 384, 2 * n * 192), rel=1e-9)


def _os_alpha_by_bisection(cfar, k_eff, range_window, doppler_window):
    """The OS threshold as it was solved before Brent's method: 60 bisections in log alpha."""
    from egovel_jax.radar.cfar import _os_quantiles, _os_rank, effective_training_cells

    n = cfar.training_offsets().shape[0]
    n_eff = effective_training_cells(cfar, range_window, doppler_window)
    z = _os_quantiles(k_eff, max(1.0, _os_rank(cfar, n) * n_eff / n), n_eff)
    pfa, lo, hi = cfar.false_alarm_rate, 1e-3, 1.0
    while np.mean(stats.gamma.sf(hi * z, k_eff)) > pfa:
        hi *= 2.0
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if np.mean(stats.gamma.sf(mid * z, k_eff)) > pfa else (lo, mid)
    return hi


@pytest.mark.parametrize("pfa", [1e-2, 1e-3, 1e-6])
@pytest.mark.parametrize("k_eff", [1.0, 7.3, 192.0])
def test_os_threshold_from_brentq_equals_the_bisection(pfa, k_eff):
    cfar = CfarConfig(kind="os", false_alarm_rate=pfa)
    hann, blackman = np.hanning(66)[1:-1], np.blackman(18)[1:-1]
    alpha, _ = cfar_threshold_scale(cfar, k_eff, hann, blackman)
    expected = _os_alpha_by_bisection(cfar, k_eff, hann, blackman)
    assert alpha == pytest.approx(expected, rel=1e-10)


@pytest.mark.parametrize("kind", ["ca", "os"])
def test_cfar_false_alarm_rate_on_noise_is_the_design_rate(kind):
    pfa = 1e-2
    cfg = DetectionConfig(cfar=CfarConfig(kind=kind, false_alarm_rate=pfa))
    prep = prepare_detection(CALIB, cfg)
    noise_rng = np.random.default_rng(11)
    shape = (4, NTX, NRX, NL, NS)
    adc = (noise_rng.normal(size=shape) + 1j * noise_rng.normal(size=shape)).astype(np.complex64)
    power = range_doppler_power(adc_to_range_doppler(jnp.asarray(adc), prep.cube, cfg.cube))
    det = jax.jit(cfar_detect, static_argnums=2)(power, prep.threshold_scale, cfg.cfar)
    rate = float(jnp.mean(det))
    # 16384 cells: 164 expected; windowed cells are correlated, so false alarms cluster.
    assert 0.7 * pfa < rate < 1.35 * pfa, rate


# ---------------------------------------------------------------------------------------------
# end to end: static scene from a moving sensor -> doppler_lsq


def test_moving_sensor_static_scene_velocity_from_detections(detector):
    scene_rng = np.random.default_rng(5)
    v_sensor = np.array([1.0, 0.35, -0.1])
    targets = []
    for _ in range(40):
        u = unit(scene_rng.uniform(-50, 50), scene_rng.uniform(-30, 30))
        targets.append(
            (scene_rng.uniform(1.5, 14.0), float(-u @ v_sensor), u, scene_rng.uniform(0.1, 0.4))
        )
    for _ in range(4):  # moving objects
        u = unit(scene_rng.uniform(-50, 50), scene_rng.uniform(-10, 10))
        targets.append((scene_rng.uniform(2.0, 12.0), float(-u @ v_sensor) + 0.8, u, 0.3))
    cloud = detector(jnp.asarray(synth_frame(targets, 1.0, scene_rng)))
    assert int(cloud.valid.sum()) >= 20
    est = doppler_lsq(cloud, jax.random.key(0), DopplerLsqConfig())
    assert bool(est.valid)
    # Neighbouring targets leak into each other's cells (a few points carry 0.05-0.1 m/s
    # Doppler errors, still inside the 0.15 m/s inlier band), so this is looser than on
    # clean points.
    np.testing.assert_allclose(np.asarray(est.velocity), v_sensor, atol=0.05)
    sigma = np.sqrt(np.diag(np.asarray(est.covariance)))
    assert np.all(sigma < 0.05) and np.all(sigma > 0)


def test_fast_sensor_needs_the_detectors_wrap_and_detector_config_applies_it(detector):
    """At longboard speed most radial speeds fold: the folded fit fails, detector_config's
    unfolding (the TDM wrap test's k) recovers the velocity."""
    scene_rng = np.random.default_rng(6)
    v_sensor = np.array([4.6, 0.3, -0.1])  # v_max is about 2 m/s
    targets = []
    for _ in range(40):
        u = unit(scene_rng.uniform(-50, 50), scene_rng.uniform(-30, 30))
        targets.append(
            (scene_rng.uniform(1.5, 14.0), float(-u @ v_sensor), u, scene_rng.uniform(0.1, 0.4))
        )
    cloud = detector(jnp.asarray(synth_frame(targets, 1.0, scene_rng)))
    assert int(cloud.valid.sum()) >= 20 and np.any(np.asarray(cloud.doppler_wrap) != 0)
    folded_fit = doppler_lsq(cloud, jax.random.key(0), DopplerLsqConfig())
    assert not bool(folded_fit.valid) or np.abs(folded_fit.velocity - v_sensor).max() > 0.5
    period = float(detector.prep.velocity_period)
    est = doppler_lsq(cloud, jax.random.key(0), detector_config(period))
    assert bool(est.valid)
    np.testing.assert_allclose(np.asarray(est.velocity), v_sensor, atol=0.05)


def test_detector_config_defaults_and_bad_period():
    assert DopplerLsqConfig().min_snr_db == -np.inf  # CFAR decides (DopplerLsqConfig docstring)
    cfg = detector_config(3.99, refits=2)
    assert cfg.unwrap == "detection" and cfg.velocity_period == 3.99 and cfg.refits == 2
    with pytest.raises(ValueError, match="velocity_period"):
        detector_config(0.0)
