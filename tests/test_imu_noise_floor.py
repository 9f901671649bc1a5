"""The filter's IMU white noise from the stream itself (`ekf.imu_presets.white_noise_from_data`,
`FuseConfig.imu_noise`): a datasheet density is a bench figure, and a mounted IMU (a longboard
deck, another unit) can be tens of times noisier."""

from __future__ import annotations

import numpy as np
import pytest
from fusion_cases import _assert_never_hurts, _imu_case, _source

from egovel_jax.ekf.imu_presets import (
    MAX_BIAS_SCALE,
    MIN_SAMPLES_FOR_FLOOR,
    bias_scale_from_floor,
    imu_preset,
    white_noise_from_data,
)
from egovel_jax.fusion import FuseConfig, filter_problem, imu_noise_model, run_methods, summarise
from egovel_jax.sim import SimConfig

FS = 200.0


def _stream(rng, n, gyro_density, accel_density, motion=True):
    t = np.arange(n) / FS
    gyro = rng.normal(size=(n, 3)) * np.asarray(gyro_density) * np.sqrt(FS)
    accel = rng.normal(size=(n, 3)) * np.asarray(accel_density) * np.sqrt(FS)
    if motion:  # walking: 2 Hz sway of 3 m/s^2 and 1 rad/s, heel strikes of 20 m/s^2
        accel += 3.0 * np.sin(2 * np.pi * 2.0 * t)[:, None]
        accel[::100] += 20.0
        gyro += np.sin(2 * np.pi * 2.0 * t)[:, None]
    return t, gyro, accel


def test_white_densities_are_recovered_under_motion():
    """Known per-axis densities come back within 4 % (20,000 samples: MAD's own spread is
    ~0.8 %); with a walking platform's sway and heel strikes within 10 %, and only upwards
    (the sway's own second difference, 0.012 m/s^2, is a third of the quietest axis's noise)."""
    rng = np.random.default_rng(0)
    g, a = np.array([2e-3, 5e-4, 1e-3]), np.array([3e-2, 1e-3, 7e-3])
    dg, da = white_noise_from_data(*_stream(rng, 20_000, g, a, motion=False))
    np.testing.assert_allclose(dg, g, rtol=0.04)
    np.testing.assert_allclose(da, a, rtol=0.04)
    dg, da = white_noise_from_data(*_stream(rng, 20_000, g, a, motion=True))
    for est, true in ((dg, g), (da, a)):
        assert np.all(est > 0.96 * true) and np.all(est < 1.1 * true), (est, true)


def test_the_density_scales_as_one_over_sqrt_rate():
    """The same per-sample noise at twice the rate is a density 1/sqrt(2) as large."""
    rng = np.random.default_rng(1)
    t, gyro, accel = _stream(rng, 20_000, [1e-3] * 3, [1e-2] * 3, motion=False)
    d1 = white_noise_from_data(t, gyro, accel)
    d2 = white_noise_from_data(t / 2.0, gyro, accel)
    np.testing.assert_allclose(d2[0], d1[0] / np.sqrt(2.0), rtol=1e-12)
    np.testing.assert_allclose(d2[1], d1[1] / np.sqrt(2.0), rtol=1e-12)


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.arange(10) / FS, np.zeros((10, 3)), np.zeros((10, 3))), "timestamps: expected at"),
        ((np.arange(100) / FS, np.zeros((100, 2)), np.zeros((100, 3))), "gyro: expected shape"),
        ((np.arange(100) / FS, np.zeros((100, 3)), np.zeros((99, 3))), "accel: expected shape"),
        ((np.zeros(100), np.zeros((100, 3)), np.zeros((100, 3))), "increasing stamps"),
    ],
)
def test_bad_streams_are_refused_by_name(args, match):
    with pytest.raises(ValueError, match=match):
        white_noise_from_data(*args)
    assert MIN_SAMPLES_FOR_FLOOR > 10


def test_the_floor_only_raises_the_preset():
    preset = imu_preset("3dm-gx5-25")
    low, high = 0.1 * preset.gyro_noise_density, 10.0 * preset.gyro_noise_density
    floored = preset.with_floor([low, high, low], [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(
        floored.gyro_noise_density, [preset.gyro_noise_density, high, preset.gyro_noise_density]
    )
    np.testing.assert_array_equal(
        floored.accel_noise_density, [preset.accel_noise_density] * 2 + [1.0]
    )
    assert floored.gyro_bias_random_walk == preset.gyro_bias_random_walk
    with pytest.raises(ValueError, match="FuseConfig.imu_noise: expected one of"):
        FuseConfig(imu_noise="simulator")


@pytest.fixture(scope="module")
def longboard():
    """The simulated longboard's IMU: wheel vibration on the deck (1.2 m/s^2, 0.03 rad/s rms,
    8-60 Hz), measured at 40-90x the tactical preset's accelerometer density."""
    return _imu_case(SimConfig(duration=24.0), "longboard_run2")


def test_fusion_uses_the_streams_floor(longboard):
    seq, _ = longboard
    preset = imu_noise_model(seq, FuseConfig(imu_noise="preset"))
    data = imu_noise_model(seq, FuseConfig(imu_noise="data"))
    measured = white_noise_from_data(seq.imu.timestamps, seq.imu.gyro, seq.imu.accel)
    assert preset == imu_preset("3dm-gx5-25")
    np.testing.assert_array_equal(data.accel_noise_density, measured[1])  # all above the preset
    assert np.all(measured[1] > 10 * preset.accel_noise_density)


def test_on_a_vibrating_deck_the_floor_keeps_fusion_consistent_and_never_worse(longboard):
    """With the datasheet density the filter is overconfident on the deck: an honest source's
    fused velocity has NEES 4.5 (3 is consistent). With the stream's floor: NEES 2.8, and an
    overconfident source (sigma 0.15 claimed as 0.02; 0.12 m/s off in x) fused within the
    bound (measured 0.052). Before the start levelled on the motion (`ekf.init_from_data`),
    the preset alone fused that source 0.18 m/s off, worse than the source; now 0.049."""
    seq, truth = longboard
    rng = np.random.default_rng(len("honest"))
    honest = _source("honest", truth, rng)
    over = _source("overconfident", truth, np.random.default_rng(len("overconfident")))
    nees, summaries = {}, {}
    for mode in ("preset", "data"):
        cfg = FuseConfig(imu_noise=mode)
        est = run_methods(seq, *honest, truth, cfg)
        nees[mode] = float(np.nanmean(est["cvrdcnet_ekf_vm_sigma"].nees))
        summaries[mode] = summarise(run_methods(seq, *over, truth, cfg), truth)
    assert 2.0 < nees["data"] < 4.0 < nees["preset"], nees
    pairs = (("cvrdcnet_ekf_vm_sigma", "cvrdcnet"),)
    _assert_never_hurts(summaries["data"], pairs, "longboard/overconfident/data")


def test_a_unit_noisier_than_its_preset_gets_the_biases_of_its_grade():
    """A stream 3.5x noisier than the tactical preset in every gyro axis (a consumer unit) has
    the preset's biases scaled by 3.5 (to MAD's spread); vibration on two axes alone (a deck,
    the quietest axis at the preset) scales nothing; the scale stops at MAX_BIAS_SCALE."""
    preset = imu_preset("3dm-gx5-25")
    rng = np.random.default_rng(5)
    noisy = 3.5 * preset.gyro_noise_density * np.ones(3)
    g, _ = white_noise_from_data(*_stream(rng, 20_000, noisy, [1e-2] * 3, motion=False))
    assert bias_scale_from_floor(preset, g) == pytest.approx(3.5, rel=0.04)
    deck = preset.gyro_noise_density * np.array([5.0, 4.0, 0.8])
    g, _ = white_noise_from_data(*_stream(rng, 20_000, deck, [1e-2] * 3, motion=False))
    assert bias_scale_from_floor(preset, g) == 1.0
    assert bias_scale_from_floor(preset, [1.0, 1.0, 1.0]) == MAX_BIAS_SCALE
    scaled = preset.with_bias_scale(3.5)
    for f in ("gyro_bias_std", "accel_bias_std", "gyro_bias_random_walk", "accel_bias_random_walk"):
        assert getattr(scaled, f) == pytest.approx(3.5 * getattr(preset, f), rel=1e-12)
    assert scaled.gyro_noise_density == preset.gyro_noise_density


def test_fusion_starts_with_the_scaled_biases(longboard):
    """The deck's quietest gyro axis (z) is above the preset: fuse's model and its start's P0
    carry the same scale, and `imu_noise="preset"` leaves the datasheet's."""
    seq, _ = longboard
    measured = white_noise_from_data(seq.imu.timestamps, seq.imu.gyro, seq.imu.accel)
    preset = imu_preset("3dm-gx5-25")
    scale = bias_scale_from_floor(preset, measured[0])
    assert scale > 1.0
    data = imu_noise_model(seq, FuseConfig(imu_noise="data"))
    assert data.gyro_bias_std == pytest.approx(scale * preset.gyro_bias_std, rel=1e-12)
    assert data.accel_bias_random_walk == pytest.approx(
        scale * preset.accel_bias_random_walk, rel=1e-12
    )
    assert imu_noise_model(seq, FuseConfig(imu_noise="preset")).gyro_bias_std == (
        preset.gyro_bias_std
    )
    n = seq.radar_timestamps.size
    problem = filter_problem(seq, np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)), FuseConfig())
    P0 = np.diag(np.asarray(problem.init.P))
    np.testing.assert_allclose(P0[6:9], data.gyro_bias_std**2, rtol=1e-5)
    np.testing.assert_allclose(P0[9:12], data.accel_bias_std**2, rtol=1e-5)
