"""The Coloradar reader/writer: round trips, both numberings, names, and every bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from coloradar_fixtures import small_calib, write_small_sequence

from egovel_jax import coloradar as cr
from egovel_jax.coloradar import layout


def _assert_calib_equal(a: cr.Calib, b: cr.Calib):
    assert a.waveform == b.waveform
    np.testing.assert_array_equal(a.antenna.rx_positions, b.antenna.rx_positions)
    np.testing.assert_array_equal(a.antenna.tx_positions, b.antenna.tx_positions)
    assert a.antenna.design_frequency == pytest.approx(b.antenna.design_frequency, rel=1e-15)
    np.testing.assert_array_equal(
        a.phase_frequency.phase_calibration, b.phase_frequency.phase_calibration
    )
    np.testing.assert_array_equal(
        a.phase_frequency.frequency_calibration, b.phase_frequency.frequency_calibration
    )
    np.testing.assert_array_equal(a.coupling.data, b.coupling.data)
    assert a.transforms.keys() == b.transforms.keys()
    for k in a.transforms:
        np.testing.assert_array_equal(a.transforms[k].translation, b.transforms[k].translation)
        np.testing.assert_allclose(
            a.transforms[k].quaternion_xyzw, b.transforms[k].quaternion_xyzw, rtol=0, atol=1e-15
        )
    np.testing.assert_array_equal(a.heatmap.azimuth_bins, b.heatmap.azimuth_bins)


def test_calib_round_trip(tmp_path, rng):
    calib = small_calib(rng)
    cr.write_calib(tmp_path / "calib", calib)
    _assert_calib_equal(cr.read_calib(tmp_path / "calib"), calib)


def test_each_parser_round_trips(tmp_path, rng):
    calib = small_calib(rng)
    pairs = [
        (cr.write_waveform, cr.read_waveform, calib.waveform),
        (cr.write_antenna, cr.read_antenna, calib.antenna),
        (cr.write_phase_frequency, cr.read_phase_frequency, calib.phase_frequency),
        (cr.write_coupling, cr.read_coupling, calib.coupling),
        (cr.write_heatmap, cr.read_heatmap, calib.heatmap),
        (cr.write_transform, cr.read_transform, calib.T_base_cascade),
    ]
    for i, (write, read, value) in enumerate(pairs):
        p = tmp_path / f"f{i}.txt"
        write(p, value)
        back = read(p)
        for field in value.__dataclass_fields__:
            np.testing.assert_array_equal(
                np.asarray(getattr(back, field)), np.asarray(getattr(value, field)), err_msg=field
            )


def test_transform_matrix_matches_scipy(rng):
    from scipy.spatial.transform import Rotation

    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    T = cr.Transform(np.array([1.0, 2.0, 3.0]), q)
    np.testing.assert_allclose(T.rotation, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    p = rng.normal(size=3)
    np.testing.assert_allclose(
        (T.matrix() @ np.append(p, 1))[:3],
        Rotation.from_quat(q).apply(p) + T.translation,
        atol=1e-12,
    )


def test_waveform_derived_quantities_match_the_board():
    # docs/design.md §3: the waveform reproduces the Coloradar paper's cascade numbers.
    wf = cr.Waveform(16, 12, 256, 16, 8e6, 77e9, 5e-6, 3e-6, 35e-6, 79e12)
    assert wf.chirp_period == pytest.approx(40e-6)
    assert wf.range_resolution == pytest.approx(0.0593, abs=2e-4)
    assert wf.max_range == pytest.approx(15.2, abs=0.05)
    # The paper's 2.02 m/s and 0.254 m/s use lambda = c / f0; the phase of a range bin follows
    # the sampled sweep's centre frequency (78.26 GHz), which scales both by 77 / 78.5.
    assert wf.doppler_frequency == pytest.approx(77e9 + 79e12 * 128 / 8e6)
    assert wf.max_unambiguous_velocity == pytest.approx(
        2.02 * 77e9 / wf.doppler_frequency, abs=0.01
    )
    assert wf.velocity_resolution == pytest.approx(0.254 * 77e9 / wf.doppler_frequency, abs=0.002)


def test_waveform_in_microseconds_and_colon_format(tmp_path, caplog):
    p = tmp_path / "waveform_cfg.txt"
    p.write_text(
        "num_rx: 16\nnum_tx: 12\nnum_adc_samples_per_chirp: 256\nnum_chirps_per_frame: 16\n"
        "adc_sample_frequency: 8e6\nstart_frequency: 77e9\nidle_time: 5\nadc_start_time: 3\n"
        "ramp_end_time: 35\nfrequency_slope: 79\n"
    )
    with caplog.at_level("WARNING"):
        wf = cr.read_waveform(p)
    assert wf.idle_time == pytest.approx(5e-6) and wf.ramp_end_time == pytest.approx(35e-6)
    assert wf.frequency_slope == pytest.approx(79e12)
    assert "microseconds" in caplog.text and "MHz/us" in caplog.text


@pytest.mark.parametrize("first_index", [0, 1])
@pytest.mark.parametrize("prefix", ["", "2_28_2021_"])
def test_sequence_round_trip(tmp_path, rng, first_index, prefix):
    seq_dir, calib, frames, imu, gt, radar_t = write_small_sequence(
        tmp_path, rng, name=f"{prefix}outdoors_run0", first_frame_index=first_index
    )
    seq = cr.open_sequence(seq_dir)
    assert seq.name == "outdoors_run0" and seq.source == "coloradar"
    assert seq.num_frames == len(frames)
    np.testing.assert_allclose(seq.radar_timestamps, radar_t, rtol=0, atol=1e-6)
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(seq.adc_frame_raw(i), f)
        c = seq.adc_frame(i)
        assert c.dtype == np.complex64 and c.shape == f.shape[:-1]
        np.testing.assert_array_equal(c.real, f[..., 0])
        np.testing.assert_array_equal(c.imag, f[..., 1])
    assert isinstance(seq.adc_frame_raw(0), np.memmap)
    assert seq_dir.stat().st_mode & 0o777 == 0o755  # readable by others, as a dataset should be
    assert (seq_dir / layout.IMU_DATA).stat().st_mode & 0o044 == 0o044
    np.testing.assert_allclose(seq.imu.accel, imu.accel, rtol=1e-15)
    np.testing.assert_allclose(seq.imu.gyro, imu.gyro, rtol=1e-15)
    np.testing.assert_allclose(seq.groundtruth.positions, gt.positions, rtol=1e-15)
    np.testing.assert_allclose(seq.groundtruth.quaternions_xyzw, gt.quaternions_xyzw, atol=1e-15)
    _assert_calib_equal(seq.calib, calib)


def test_resolution_by_name_through_env(tmp_path, rng, monkeypatch):
    write_small_sequence(tmp_path / "real", rng, name="2_28_2021_outdoors_run0")
    write_small_sequence(tmp_path / "sim", rng, name="longboard_run2")
    (tmp_path / "sim" / "longboard_run2" / layout.SIM_TRUTH_FILE).write_bytes(b"")
    monkeypatch.setenv("EGOVEL_DATA", str(tmp_path / "real"))
    monkeypatch.setenv("EGOVEL_SIM_DATA", str(tmp_path / "sim"))
    assert cr.open_sequence("outdoor0").source == "coloradar"
    seq = cr.open_sequence("longboard2")
    assert seq.source == "sim" and seq.name == "longboard_run2"
    with pytest.raises(FileNotFoundError, match="experiments.simulate --seq edgar_army_run5"):
        cr.open_sequence("edgar_army5")


def test_unknown_name_lists_known_ones():
    with pytest.raises(cr.UnknownSequenceError, match="longboard_run2.*outdoors_run0"):
        cr.canonical_name("outdoor99")
    with pytest.raises(cr.UnknownSequenceError, match="unknown Coloradar sequence 'kitchen3'"):
        cr.open_sequence("kitchen3")


def test_interrupted_write_leaves_nothing_complete(tmp_path, rng):
    calib = small_calib(rng)
    cr.write_calib(tmp_path / "calib", calib)
    wf = calib.waveform
    shape = (wf.num_tx, wf.num_rx, wf.num_chirps_per_frame, wf.num_adc_samples_per_chirp, 2)

    def frames():
        yield np.zeros(shape, np.int16)
        raise KeyboardInterrupt  # a kill mid-sequence

    _, _, _, imu, gt, _ = write_small_sequence(tmp_path / "other", rng)
    with pytest.raises(KeyboardInterrupt):
        cr.write_sequence(
            tmp_path / "outdoors_run0",
            radar_timestamps=np.array([1.0, 2.0]),
            adc_frames=frames(),
            imu=imu,
            groundtruth=gt,
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calib", "other"]


# ------------------------------------------------------------------------------ bad input


@pytest.fixture
def seq_dir(tmp_path, rng):
    return write_small_sequence(tmp_path, rng)[0]


def test_adc_file_of_wrong_size(seq_dir):
    f = seq_dir / layout.ADC_DATA_DIR / "frame_2.bin"
    f.write_bytes(f.read_bytes()[:-10])
    seq = cr.open_sequence(seq_dir)  # the first and last frames are checked at open time
    with pytest.raises(cr.ColoradarFormatError, match=r"frame_2\.bin.*bytes, expected"):
        seq.adc_frame(2)
    last = seq_dir / layout.ADC_DATA_DIR / "frame_4.bin"
    last.write_bytes(last.read_bytes() + b"\0\0")
    with pytest.raises(cr.ColoradarFormatError, match=r"frame_4\.bin.*bytes, expected"):
        cr.open_sequence(seq_dir)


def test_missing_frame_in_the_middle(seq_dir):
    (seq_dir / layout.ADC_DATA_DIR / "frame_2.bin").unlink()
    with pytest.raises(cr.ColoradarFormatError, match=r"frame_2\.bin is missing"):
        cr.open_sequence(seq_dir)


@pytest.mark.parametrize(
    "rel",
    [
        layout.WAVEFORM_CFG,
        layout.ANTENNA_CFG,
        layout.PHASE_FREQUENCY_CALIB,
        layout.COUPLING_CALIB,
        layout.TRANSFORMS_DIR / "base_to_cascade.txt",
    ],
)
def test_missing_calib_file(seq_dir, rel):
    (seq_dir.parent / "calib" / rel).unlink()
    with pytest.raises(cr.MissingFileError, match=str(rel).replace(".", r"\.")):
        cr.open_sequence(seq_dir)


def test_missing_calib_folder(seq_dir):
    shutil.rmtree(seq_dir.parent / "calib")
    with pytest.raises(FileNotFoundError, match="no calib/ folder"):
        cr.open_sequence(seq_dir)


def test_timestamp_count_differs_from_frames(seq_dir):
    p = seq_dir / layout.ADC_TIMESTAMPS
    p.write_text("\n".join(p.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(cr.ColoradarFormatError, match="4 timestamps, but 5 ADC frames"):
        cr.open_sequence(seq_dir)


def test_non_monotonic_timestamps(seq_dir):
    p = seq_dir / layout.IMU_TIMESTAMPS
    lines = p.read_text().splitlines()
    lines[10], lines[11] = lines[11], lines[10]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(cr.ColoradarFormatError, match=r"imu/timestamps\.txt, line 12.*increase"):
        cr.open_sequence(seq_dir)


def test_nan_in_imu_data(seq_dir):
    p = seq_dir / layout.IMU_DATA
    lines = p.read_text().splitlines()
    lines[6] = "0.1 nan 9.8 0 0 0"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(cr.ColoradarFormatError, match=r"imu_data\.txt, line 7: non-finite"):
        cr.open_sequence(seq_dir)


def test_wrong_column_count(seq_dir):
    p = seq_dir / layout.GT_POSES
    lines = p.read_text().splitlines()
    lines[2] = "1 2 3 0 0 0"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(cr.ColoradarFormatError, match=r"line 3: expected 7 numbers.*found 6"):
        cr.open_sequence(seq_dir)


@pytest.mark.parametrize(
    "content,match",
    [
        ("1 2 3\n", "expected 2 lines"),
        ("1 2\n0 0 0 1\n", "line 1: expected 3 finite numbers"),
        ("1 2 3\n0 0 zero 1\n", "line 2: expected 4 numbers"),
        ("1 2 3\n0 0 0 3\n", "quaternion norm"),
    ],
)
def test_malformed_transform(seq_dir, content, match):
    (seq_dir.parent / "calib" / layout.TRANSFORMS_DIR / "base_to_imu.txt").write_text(content)
    with pytest.raises(cr.ColoradarFormatError, match=r"base_to_imu\.txt.*" + match):
        cr.open_sequence(seq_dir)


def test_calib_files_disagree(seq_dir):
    p = seq_dir.parent / "calib" / layout.PHASE_FREQUENCY_CALIB
    doc = json.loads(p.read_text())
    doc["antennaCalib"]["frequencyCalibrationMatrix"] = [0.0] * 5
    p.write_text(json.dumps(doc))
    with pytest.raises(cr.ColoradarFormatError, match="expected 12 values, found 5"):
        cr.open_sequence(seq_dir)


def test_stamps_in_nanoseconds_are_converted(seq_dir, caplog):
    p = seq_dir / layout.GT_TIMESTAMPS
    t = np.loadtxt(p)
    p.write_text("".join(f"{int(round(v * 1e9))}\n" for v in t))
    with caplog.at_level("WARNING"):
        seq = cr.open_sequence(seq_dir)
    np.testing.assert_allclose(seq.groundtruth.timestamps, t, rtol=0, atol=1e-6)
    assert "look like ns" in caplog.text


def test_empty_file(seq_dir):
    (seq_dir / layout.IMU_DATA).write_text("")
    with pytest.raises(cr.ColoradarFormatError, match=r"imu_data\.txt: empty file"):
        cr.open_sequence(seq_dir)
