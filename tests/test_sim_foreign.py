"""The simulator's variations (docs/design.md §9, §12): IMU grade, mounting, ADC level, scene
density, and the foreign configuration that differs from the default in all of them."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egovel_jax.coloradar import open_sequence, read_calib
from egovel_jax.sim import GRAVITY, SequenceSimulator, SimConfig, read_truth, simulate_sequence
from egovel_jax.sim.calib import IMU_MOUNTINGS, ensure_calib, sim_transforms, simulated_calib
from egovel_jax.sim.imu import ImuNoise

#: What a foreign set must change (docs/design.md §12), besides the radar sign conventions.
VARIED = ("seed", "adc_scale", "imu_grade", "imu_mounting", "scene_density")


@pytest.fixture(scope="module")
def foreign_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("foreign")
    res = simulate_sequence("longboard2", root, SimConfig.foreign(duration=1.0), progress=False)
    return root, res


def test_foreign_config_differs_from_the_default_in_every_field():
    d, f = SimConfig(), SimConfig.foreign()
    varied = VARIED + (("conventions",) if "conventions" in SimConfig._fields else ())
    for key in varied:
        assert getattr(f, key) != getattr(d, key), key
    assert f.adc_scale in (10.0, 0.1)
    assert SimConfig.foreign(seed=3).seed == 3  # overrides pass through


def test_foreign_set_is_written_and_records_what_it_was_made_with(foreign_set):
    root, res = foreign_set
    truth = read_truth(res.path)
    cfg = truth["metadata"]["config"]
    f = SimConfig.foreign(duration=1.0)
    for key in VARIED:
        assert cfg[key] == getattr(f, key), key
    if "conventions" in SimConfig._fields:
        assert cfg["conventions"]["array_phase_sign"] == -1
    seq = open_sequence(res.path)
    raw = np.asarray(seq.adc_frame_raw(1), np.float64)
    assert 500 < raw.std() < 2000  # ~10x the default's ~100 counts
    assert truth["clipped_fraction"].shape == (res.frames,)
    assert np.all(truth["clipped_fraction"] < 1e-3)
    # The calib folder beside it is the rotated mounting's, and the truth agrees with it.
    calib = read_calib(root / "calib")
    want = sim_transforms("rotated")["base_to_imu"]
    np.testing.assert_allclose(calib.T_base_imu.quaternion_xyzw, want.quaternion_xyzw, atol=1e-9)
    np.testing.assert_allclose(truth["T_base_imu"], calib.T_base_imu.matrix(), atol=1e-9)
    # Consumer gyro bias from the truth file: the 0.2 deg/s scale, not the tactical 0.02.
    b0 = np.rad2deg(truth["gyro_bias"][0])
    assert 0.03 < np.abs(b0).max() < 1.0
    assert float(truth["gyro_bias_std"]) == pytest.approx(np.deg2rad(0.2))


def test_consumer_grade_biases_and_noise():
    """Turn-on gyro bias ~0.2 deg/s (1 sigma) and ~10x the tactical white noise."""
    b, noise = {}, {}
    for grade in ("tactical", "consumer"):
        bias, white = [], []
        for run in range(4):
            sim = SequenceSimulator(f"outdoors{run}", SimConfig(duration=1.0, imu_grade=grade))
            imu, t = sim.imu()
            bias.append(t.gyro_bias[0])
            white.append(imu.gyro - t.angular_rate - t.gyro_bias - t.vibration_gyro)
        b[grade] = np.rad2deg(np.sqrt(np.mean(np.square(bias))))  # rms over 12 axes
        noise[grade] = np.concatenate(white).std()
    assert 0.1 < b["consumer"] < 0.35, b
    assert b["tactical"] < 0.05, b
    assert noise["consumer"] / noise["tactical"] == pytest.approx(10.0, rel=0.1)
    # 9e-4 rad/s/sqrt(Hz) at 200 Hz: 9e-4 sqrt(200) = 0.0127 rad/s per sample
    assert noise["consumer"] == pytest.approx(9e-4 * np.sqrt(200.0), rel=0.1)


def test_unknown_grade_and_mounting_are_refused():
    with pytest.raises(ValueError, match="imu_grade: expected one of.*'navigation'"):
        SequenceSimulator("outdoors0", SimConfig(duration=1.0, imu_grade="navigation"))
    with pytest.raises(ValueError, match="imu_mounting: expected one of.*'sideways'"):
        SequenceSimulator("outdoors0", SimConfig(duration=1.0, imu_mounting="sideways"))
    with pytest.raises(ValueError, match="adc_scale"):
        SequenceSimulator("outdoors0", SimConfig(duration=1.0, adc_scale=0.0))
    with pytest.raises(ValueError, match="scene_density"):
        SequenceSimulator("outdoors0", SimConfig(duration=1.0, scene_density=-1.0))
    assert ImuNoise.grade("tactical") == ImuNoise()


@pytest.mark.parametrize(
    "mounting, axis, sign",
    [("default", 2, -1.0), ("upside_down", 2, -1.0), ("rotated", 0, 1.0), ("upright", 2, 1.0)],
)
def test_mounting_rotates_gravity_in_the_imu_frame(mounting, axis, sign):
    sim = SequenceSimulator("outdoors1", SimConfig(duration=1.0, imu_mounting=mounting))
    R = sim.R_base_imu
    misaligned = Rotation.from_euler("ZYX", [0.4, -0.25, 0.3], degrees=True).as_matrix()
    np.testing.assert_allclose(R, IMU_MOUNTINGS[mounting].as_matrix() @ misaligned, atol=1e-12)
    imu, truth = sim.imu()
    f = imu.accel.mean(axis=0)
    # At (near) rest the IMU reads R_base_imu^T (0, 0, g): +g along the IMU axis pointing up.
    assert sign * f[axis] > GRAVITY - 0.4, f
    up = R.T @ [0.0, 0.0, 1.0]  # the base's up in the IMU frame
    assert f @ up / np.linalg.norm(f) > np.cos(np.deg2rad(6.0))  # (walking tilts it a little)
    # The truth's attitude maps the true specific force back to gravity plus the motion.
    R_wi = truth.kinematics.R_world_sensor
    a_w = np.einsum("tij,tj->ti", R_wi, truth.specific_force) - [0.0, 0.0, GRAVITY]
    dt = float(sim.imu_times[-1] - sim.imu_times[0])
    v = truth.kinematics.velocity
    np.testing.assert_allclose(a_w[1:].mean(axis=0), (v[-1] - v[0]) / dt, atol=0.02)
    if mounting == "upside_down":  # z flipped, x still forward
        assert R[2, 2] < -0.999 and R[0, 0] > 0.999
    if mounting == "default":  # z flipped, the IMU's x to the base's left
        assert R[2, 2] < -0.999 and R[1, 0] > 0.999


def test_calib_folder_refuses_mixing_mountings_and_adc_levels(tmp_path):
    ensure_calib(tmp_path, simulated_calib()[0])
    with pytest.raises(FileExistsError, match="base_to_imu.txt differs.*imu_mounting"):
        simulate_sequence(
            "outdoors0",
            tmp_path,
            SimConfig(duration=1.0, imu_mounting="upside_down"),
            progress=False,
        )
    with pytest.raises(FileExistsError, match="differs.*adc_scale"):
        ensure_calib(tmp_path, simulated_calib(adc_scale=0.1)[0])
    assert not (tmp_path / "outdoors_run0").exists()
    # The level is in the calib: coupling and |P| scale with it, the correction (ratios) not.
    c1, r1 = simulated_calib()
    c10, r10 = simulated_calib(adc_scale=10.0)
    np.testing.assert_allclose(c10.coupling.data, 10.0 * c1.coupling.data, rtol=1e-6)
    assert r10.noise_std == pytest.approx(10.0 * r1.noise_std)
    np.testing.assert_allclose(r10.gain, r1.gain, rtol=1e-12)


def test_adc_scale_multiplies_the_int16_level():
    def raw(scale):
        sim = SequenceSimulator("edgar_army5", SimConfig(duration=1.0, adc_scale=scale))
        return sim.adc_frame(2).astype(np.float64)

    x1, x10, x01 = raw(1.0), raw(10.0), raw(0.1)
    assert x10.std() / x1.std() == pytest.approx(10.0, rel=0.01)
    assert x01.std() / x1.std() == pytest.approx(0.1, rel=0.02)
    assert np.abs(x10).max() < 32767  # x10 stays inside int16 at this level
    # Same noise streams: the x10 frame is the x1 frame times 10 up to rounding.
    assert np.abs(x10 - 10.0 * x1).max() <= 5.5 + 1e-9


def test_a_high_adc_level_clips_and_counts_it():
    sim = SequenceSimulator("edgar_army5", SimConfig(duration=0.5, adc_scale=60.0))
    stats: list = []
    frames = list(sim.frames(stats))
    frac = np.array([s["clipped_fraction"] for s in stats])
    assert np.all(frac > 0) and np.all(frac < 1e-2), frac
    top = max(int(np.abs(f.astype(np.int32)).max()) for f in frames)
    assert top in (32767, 32768)


def test_scene_density_scales_the_scatterers_and_the_paths():
    def sim(density):
        return SequenceSimulator("longboard2", SimConfig(duration=1.0, scene_density=density))

    s1, s05, s2 = sim(1.0), sim(0.5), sim(2.0)
    n1 = s1.scene.static.position.shape[0]
    assert s05.scene.static.position.shape[0] / n1 == pytest.approx(0.5, abs=0.03)
    assert s2.scene.static.position.shape[0] == 2 * n1
    # The half-density road keeps fewer paths than the cap the full scene fills.
    p1 = [s1.frame_paths(i).num_paths for i in range(s1.num_frames)]
    p05 = [s05.frame_paths(i).num_paths for i in range(s05.num_frames)]
    assert np.mean(p05) < 0.9 * np.mean(p1), (p05, p1)
