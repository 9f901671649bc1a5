"""IMU noise presets from datasheets (docs/design.md §12): conversions, names, grades."""

import math

import numpy as np
import pytest

from egovel_jax.ekf import make_params
from egovel_jax.ekf.imu_presets import (
    IMU_PRESETS,
    bias_random_walk_from_instability,
    deg_per_hour,
    deg_per_s,
    imu_preset,
    micro_g,
    milli_g,
)


def test_unit_conversions_by_hand():
    # 0.005 deg/s/sqrt(Hz) * pi / 180 = 8.72665e-5 rad/s/sqrt(Hz)
    assert deg_per_s(0.005) == pytest.approx(8.72665e-5, rel=1e-5)
    assert deg_per_s(180.0) == pytest.approx(math.pi, rel=1e-12)
    # 25 ug * 9.80665e-6 = 2.4517e-4 m/s^2
    assert micro_g(25.0) == pytest.approx(2.45166e-4, rel=1e-5)
    assert milli_g(2.0) == pytest.approx(0.0196133, rel=1e-5)
    # 8 deg/h = 8 / 3600 deg/s = 2.2222e-3 deg/s = 3.8785e-5 rad/s
    assert deg_per_hour(8.0) == pytest.approx(3.87850e-5, rel=1e-5)
    # K = B sqrt(3 / 100) = 0.173205 B; its Allan deviation K sqrt(tau/3) is B at tau = 100 s.
    k = bias_random_walk_from_instability(1.0)
    assert k == pytest.approx(0.1732051, rel=1e-6)
    assert k * math.sqrt(100.0 / 3.0) == pytest.approx(1.0, rel=1e-12)
    with pytest.raises(ValueError, match="tau"):
        bias_random_walk_from_instability(1.0, tau=0.0)


def test_gx5_25_numbers_follow_its_datasheet():
    p = imu_preset("3dm-gx5-25")
    # 3 x 0.005 deg/s/sqrt(Hz) = 0.015 deg/s/sqrt(Hz) = 2.61799e-4 rad/s/sqrt(Hz)
    assert p.gyro_noise_density == pytest.approx(2.61799e-4, rel=1e-5)
    # 3 x 25 ug = 75 ug = 7.35499e-4 m/s^2/sqrt(Hz)
    assert p.accel_noise_density == pytest.approx(7.35499e-4, rel=1e-5)
    # 3.8785e-5 rad/s * 0.173205 = 6.7178e-6 rad/s^2/sqrt(Hz)
    assert p.gyro_bias_random_walk == pytest.approx(6.7178e-6, rel=1e-4)
    # 0.04 mg = 3.92266e-4 m/s^2; * 0.173205 = 6.7943e-5 m/s^3/sqrt(Hz)
    assert p.accel_bias_random_walk == pytest.approx(6.7943e-5, rel=1e-4)
    assert p.gyro_bias_std == pytest.approx(6.98132e-4, rel=1e-5)  # 0.04 deg/s
    assert p.accel_bias_std == pytest.approx(0.0196133, rel=1e-5)  # 2 mg
    assert "3DM-GX5-25" in p.source and "datasheet" in p.source


def test_consumer_grade_is_much_noisier():
    t, c = imu_preset("3dm-gx5-25"), imu_preset("consumer-mems")
    assert c.gyro_noise_density >= 5 * t.gyro_noise_density
    assert c.accel_noise_density >= 5 * t.accel_noise_density
    assert c.gyro_bias_random_walk > t.gyro_bias_random_walk
    assert c.accel_bias_random_walk > t.accel_bias_random_walk
    assert c.gyro_bias_std >= 5 * t.gyro_bias_std
    # ~0.2 deg/s gyro and 0.05-0.1 m/s^2 accel turn-on bias
    assert np.rad2deg(c.gyro_bias_std) == pytest.approx(0.2, rel=1e-9)
    assert 0.05 <= c.accel_bias_std <= 0.1


def test_presets_are_not_the_simulators_values():
    from egovel_jax.sim import ImuNoise

    sim = ImuNoise()
    for p in IMU_PRESETS.values():
        for key in ("gyro_noise_density", "accel_noise_density", "gyro_bias_random_walk"):
            assert getattr(p, key) != pytest.approx(getattr(sim, key), rel=0.05), (p.name, key)


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"expected one of \['3dm-gx5-25', 'consumer-mems'\]"):
        imu_preset("adis16448")
    assert imu_preset(" 3DM-GX5-25 ") is IMU_PRESETS["3dm-gx5-25"]


def test_filter_kwargs_build_params():
    p = imu_preset("consumer-mems")
    kw = p.filter_kwargs()
    assert set(kw) == {
        "gyro_noise_density",
        "accel_noise_density",
        "gyro_bias_random_walk",
        "accel_bias_random_walk",
    }
    params = make_params(**kw)
    np.testing.assert_allclose(
        np.asarray(params.gyro_noise_density), p.gyro_noise_density, rtol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(params.accel_bias_random_walk), p.accel_bias_random_walk, rtol=1e-6
    )
    assert p.init_kwargs() == {"gyro_bias_std": p.gyro_bias_std, "accel_bias_std": p.accel_bias_std}
