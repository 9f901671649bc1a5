"""Every Coloradar reader on damaged input (docs/design.md §3, §11): one table of faults.

Each case damages a valid sequence (tests/coloradar_fixtures.py) and expects either a clear
error of the package's types naming the file (and the line where there is one) and what was
expected, or a documented handling whose log line is checked together with the values read.
Cases already covered by tests/test_coloradar.py (missing calib files, transforms, calib
counts) are not repeated here.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from coloradar_fixtures import write_small_sequence

from egovel_jax import coloradar as cr
from egovel_jax import ekf
from egovel_jax.coloradar import layout

FRAMES = layout.ADC_DATA_DIR
CAL = Path("..") / "calib"


def _lines(p: Path) -> list[str]:
    return p.read_text().splitlines()


def _write(p: Path, lines: list[str]) -> None:
    p.write_text("\n".join(lines) + "\n")


def _edit(rel, fn: Callable[[list[str]], list[str]]):
    def damage(seq: Path):
        p = seq / rel
        _write(p, fn(_lines(p)))

    return damage


def _set_line(i: int, text: str):
    def fn(lines):
        lines[i] = text
        return lines

    return fn


def _stamps_scaled(rel, scale: float, fmt="{:.0f}"):
    def damage(seq: Path):
        p = seq / rel
        t = np.array([float(x) for x in _lines(p)])
        _write(p, [fmt.format(v * scale) for v in t])

    return damage


def _frame_bytes(i: int, fn: Callable[[bytes], bytes]):
    def damage(seq: Path):
        p = seq / FRAMES / f"frame_{i}.bin"
        p.write_bytes(fn(p.read_bytes()))

    return damage


def _rename_frame(src: str, dst: str):
    def damage(seq: Path):
        (seq / FRAMES / src).rename(seq / FRAMES / dst)

    return damage


def _copy_frame(src: str, dst: str):
    def damage(seq: Path):
        (seq / FRAMES / dst).write_bytes((seq / FRAMES / src).read_bytes())

    return damage


def _waveform(**fields):
    """Rewrite waveform_cfg.txt with some fields replaced (value None drops the key)."""

    def damage(seq: Path):
        p = seq / CAL / layout.WAVEFORM_CFG
        kv = dict(line.split(None, 1) for line in _lines(p))
        for k, v in fields.items():
            if v is None:
                kv.pop(k)
            else:
                kv[k] = v
        _write(p, [f"{k} {v}" for k, v in kv.items()])

    return damage


def _shift_imu(seconds: float):
    """Move the IMU stream by `seconds` (stamps only), e.g. onto another clock."""

    def damage(seq: Path):
        p = seq / layout.IMU_TIMESTAMPS
        _write(p, [f"{float(x) + seconds:.9f}" for x in _lines(p)])

    return damage


def _relative_stamps(rel):
    def damage(seq: Path):
        p = seq / rel
        t = np.array([float(x) for x in _lines(p)])
        _write(p, [f"{v - t[0]:.9f}" for v in t])

    return damage


def _drop_imu(t_from: float, t_to: float):
    """Remove the IMU rows with stamps in [t_from, t_to) (relative to the first IMU stamp)."""

    def damage(seq: Path):
        ts, data = seq / layout.IMU_TIMESTAMPS, seq / layout.IMU_DATA
        t = np.array([float(x) for x in _lines(ts)])
        keep = ~((t - t[0] >= t_from) & (t - t[0] < t_to))
        for p in (ts, data):
            _write(p, list(np.array(_lines(p))[keep]))

    return damage


def _scale_imu(columns: slice, factor: float):
    def damage(seq: Path):
        p = seq / layout.IMU_DATA
        rows = np.array([[float(v) for v in ln.split()] for ln in _lines(p)])
        rows[:, columns] *= factor
        _write(p, [" ".join(repr(float(v)) for v in r) for r in rows])

    return damage


def _json_edit(fn):
    def damage(seq: Path):
        p = seq / CAL / layout.PHASE_FREQUENCY_CALIB
        doc = json.loads(p.read_text())
        fn(doc["antennaCalib"])
        p.write_text(json.dumps(doc))

    return damage


def _text(rel, content: str | bytes):
    def damage(seq: Path):
        p = seq / rel
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)

    return damage


@dataclass(frozen=True)
class Fault:
    """One damage and what must happen.

    error: exception type expected (None: the damage is handled, not refused).
    match: regex(es) the error message (or, when handled, the log) must contain; "" for a
        handled variant that must log nothing.
    read: what is done after the damage: "open" the sequence, or "frame N" (read frame N).
    check: for handled faults, a check of the values read (seq, original seq) -> None; it runs
        with the log captured, so `match` may name what it logs.
    frames: radar frames of the sequence written before the damage.
    """

    damage: Callable[[Path], None]
    error: type[Exception] | None
    match: str | tuple[str, ...]
    read: str = "open"
    check: Callable[[cr.Sequence, cr.Sequence], None] | None = None
    frames: int = 5


def _same_stamps(attr):
    def check(seq, ref):
        got = getattr(seq, attr) if attr == "radar_timestamps" else getattr(seq, attr).timestamps
        want = getattr(ref, attr) if attr == "radar_timestamps" else getattr(ref, attr).timestamps
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)

    return check


def _same_waveform(seq, ref):
    for k in ref.calib.waveform.__dataclass_fields__:
        assert getattr(seq.calib.waveform, k) == pytest.approx(getattr(ref.calib.waveform, k))


def _same_antenna(seq, ref):
    assert seq.calib.antenna.design_frequency == pytest.approx(ref.calib.antenna.design_frequency)
    np.testing.assert_array_equal(seq.calib.antenna.rx_positions, ref.calib.antenna.rx_positions)


def _imu_gap_refused_by_the_filter_inputs(seq, ref):
    # The reader keeps a gap as is (it is data, not damage); the filter inputs refuse one longer
    # than `ekf.inputs.MAX_IMU_GAP` (tests/faults/test_filter_faults.py shows why), naming it.
    gaps = np.diff(seq.imu.timestamps)
    assert gaps.max() == pytest.approx(2.0, abs=0.01)
    with pytest.raises(ValueError, match=r"imu_timestamps: a gap of 2\.005 s after .*sample 160"):
        ekf.make_filter_inputs(
            seq.imu.timestamps,
            seq.imu.gyro,
            seq.imu.accel,
            seq.radar_timestamps,
            np.zeros((seq.num_frames, 3)),
        )


def _frames_outside_handled(seq, ref):
    x = ekf.make_filter_inputs(
        seq.imu.timestamps,
        seq.imu.gyro,
        seq.imu.accel,
        seq.radar_timestamps,
        np.zeros((seq.num_frames, 3)),
    )
    valid = np.asarray(x.radar_valid)
    inside = seq.radar_timestamps >= seq.imu.timestamps[0]
    np.testing.assert_array_equal(valid, inside)
    assert 0 < valid.sum() < valid.size


FAULTS = {
    # --- ADC frames -------------------------------------------------------------------------
    "adc_truncated_middle": Fault(
        _frame_bytes(2, lambda b: b[:-10]),
        cr.ColoradarFormatError,
        r"frame_2\.bin: ADC frame of 6134 bytes, expected 6144",
        read="frame 2",
    ),
    "adc_oversized_last": Fault(
        _frame_bytes(4, lambda b: b + b"\0\0"),
        cr.ColoradarFormatError,
        r"frame_4\.bin: ADC frame of 6146 bytes, expected 6144",
    ),
    "adc_oversized_middle": Fault(
        _frame_bytes(1, lambda b: b + b),
        cr.ColoradarFormatError,
        r"frame_1\.bin: ADC frame of 12288 bytes, expected 6144",
        read="frame 1",
    ),
    "adc_empty_first": Fault(
        _frame_bytes(0, lambda b: b""),
        cr.ColoradarFormatError,
        r"frame_0\.bin: ADC frame of 0 bytes, expected 6144",
    ),
    "adc_missing_middle": Fault(
        lambda seq: (seq / FRAMES / "frame_2.bin").unlink(),
        cr.ColoradarFormatError,
        r"data: frame_2\.bin is missing \(frames 0\.\.4 expected contiguous, found 4 files\)",
    ),
    "adc_number_given_twice": Fault(
        _copy_frame("frame_1.bin", "frame_01.bin"),
        cr.ColoradarFormatError,
        r"frame number 1 given by several files: frame_01\.bin, frame_1\.bin",
    ),
    "adc_numbered_from_2": Fault(
        lambda seq: [_rename_frame(f"frame_{i}.bin", f"frame_{i + 5}.bin")(seq) for i in (0, 1)],
        cr.ColoradarFormatError,
        r"data: frames must be numbered from 0 \(original release\) or 1 \(plus release\); "
        r"the first is frame_2\.bin",
    ),
    "adc_no_frames": Fault(
        lambda seq: [p.unlink() for p in (seq / FRAMES).glob("*.bin")],
        cr.ColoradarFormatError,
        r"data: no frame_<N>\.bin files",
    ),
    # --- text files: empty, columns, tokens, encoding ------------------------------------------
    "imu_data_empty": Fault(
        _text(layout.IMU_DATA, ""),
        cr.ColoradarFormatError,
        r"imu_data\.txt: empty file \(expected ax ay az wx wy wz\)",
    ),
    "radar_stamps_empty": Fault(
        _text(layout.ADC_TIMESTAMPS, "\n\n"),
        cr.ColoradarFormatError,
        r"adc_samples/timestamps\.txt: empty file \(expected one Unix timestamp",
    ),
    "radar_stamps_comments_only": Fault(
        _text(layout.ADC_TIMESTAMPS, "# no data\n"),
        cr.ColoradarFormatError,
        r"adc_samples/timestamps\.txt: no timestamps",
    ),
    "imu_five_columns": Fault(
        _edit(layout.IMU_DATA, _set_line(9, "0.1 0.2 9.8 0.0 0.0")),
        cr.ColoradarFormatError,
        r"imu_data\.txt, line 10: expected 6 numbers \(ax ay az wx wy wz\), found 5",
    ),
    "pose_eight_columns": Fault(
        _edit(layout.GT_POSES, _set_line(3, "1 2 3 0 0 0 1 7")),
        cr.ColoradarFormatError,
        r"groundtruth_poses\.txt, line 4: expected 7 numbers \(px py pz qx qy qz qw\), found 8",
    ),
    "stamps_two_columns": Fault(
        _edit(layout.GT_TIMESTAMPS, _set_line(0, "1614528286.0 12")),
        cr.ColoradarFormatError,
        r"groundtruth/timestamps\.txt, line 1: expected 1 numbers .*found 2",
    ),
    "imu_word_token": Fault(
        _edit(layout.IMU_DATA, _set_line(4, "0.1 0.2 nine 0 0 0")),
        cr.ColoradarFormatError,
        r"imu_data\.txt, line 5: expected numbers \(ax ay az wx wy wz\), found '0\.1 0\.2 nine",
    ),
    "imu_binary_garbage": Fault(
        _text(layout.IMU_DATA, bytes(range(128, 256)) * 4),
        cr.ColoradarFormatError,
        r"imu_data\.txt: not a text file \(expected ax ay az wx wy wz; byte 0 is not UTF-8\)",
    ),
    "imu_nan_row": Fault(
        _edit(layout.IMU_DATA, _set_line(6, "0.1 nan 9.8 0 0 0")),
        cr.ColoradarFormatError,
        r"imu_data\.txt, line 7: non-finite value \(ax ay az wx wy wz\)",
    ),
    "imu_inf_row": Fault(
        _edit(layout.IMU_DATA, _set_line(300, "0.1 0.2 9.8 -inf 0 0")),
        cr.ColoradarFormatError,
        r"imu_data\.txt, line 301: non-finite value",
    ),
    "imu_row_count": Fault(
        _edit(layout.IMU_DATA, lambda lines: lines[:-3]),
        cr.ColoradarFormatError,
        r"imu_data\.txt: 397 IMU rows, but 400 lines in imu/timestamps\.txt",
    ),
    "radar_stamp_count": Fault(
        _edit(layout.ADC_TIMESTAMPS, lambda lines: [*lines, "1614528287.5"]),
        cr.ColoradarFormatError,
        r"adc_samples/timestamps\.txt: 6 timestamps, but 5 ADC frames",
    ),
    "pose_not_unit": Fault(
        _edit(layout.GT_POSES, _set_line(2, "1 2 3 0 0 0 2")),
        cr.ColoradarFormatError,
        r"groundtruth_poses\.txt, line 3: quaternion norm 2\.0000, expected 1",
    ),
    # --- stamps: units, order ---------------------------------------------------------------
    "radar_stamps_ns": Fault(
        _stamps_scaled(layout.ADC_TIMESTAMPS, 1e9),
        None,
        r"adc_samples/timestamps\.txt: timestamps look like ns; converted to seconds",
        check=_same_stamps("radar_timestamps"),
    ),
    "imu_stamps_us": Fault(
        _stamps_scaled(layout.IMU_TIMESTAMPS, 1e6),
        None,
        r"imu/timestamps\.txt: timestamps look like us; converted to seconds",
        check=_same_stamps("imu"),
    ),
    "gt_stamps_ms": Fault(
        _stamps_scaled(layout.GT_TIMESTAMPS, 1e3, "{:.3f}"),
        None,
        r"groundtruth/timestamps\.txt: timestamps look like ms; converted to seconds",
        check=_same_stamps("groundtruth"),
    ),
    "imu_stamps_unit_switch": Fault(
        _edit(
            layout.IMU_TIMESTAMPS,
            lambda lines: lines[:200] + [f"{float(x) * 1e9:.0f}" for x in lines[200:]],
        ),
        cr.ColoradarFormatError,
        r"imu/timestamps\.txt, line 201: stamp 1\.6\d*e\+18 is no Unix time in s, the unit of "
        r"the first stamp",
    ),
    "imu_stamps_swapped": Fault(
        _edit(layout.IMU_TIMESTAMPS, lambda ln: ln[:10] + [ln[11], ln[10]] + ln[12:]),
        cr.ColoradarFormatError,
        r"imu/timestamps\.txt, line 12: timestamps must increase strictly: stamp 12 .* is "
        r"before stamp 11",
    ),
    "radar_stamp_duplicated": Fault(
        _edit(layout.ADC_TIMESTAMPS, lambda ln: ln[:3] + [ln[2]] + ln[4:]),
        cr.ColoradarFormatError,
        r"adc_samples/timestamps\.txt, line 4: timestamps must increase strictly: stamp 4 .* "
        r"repeats stamp 3",
    ),
    "imu_on_another_clock": Fault(
        _shift_imu(-3600.0),
        cr.ColoradarFormatError,
        r"adc_samples/timestamps\.txt: no radar stamp .* lies inside the IMU span .* different "
        r"clocks or in different units",
    ),
    "radar_stamps_relative": Fault(
        _relative_stamps(layout.ADC_TIMESTAMPS),
        cr.ColoradarFormatError,
        r"adc_samples/timestamps\.txt: no radar stamp \(\[0\.0, 0\.\d+\] s\) lies inside the "
        r"IMU span",
    ),
    "radar_frames_before_imu": Fault(
        _drop_imu(0.0, 0.9),
        None,
        r"outdoors_run0: 2 of 5 radar frames lie outside the IMU span",
        check=_frames_outside_handled,
    ),
    "imu_gap_2s": Fault(  # read as is; the filter inputs refuse it (the check)
        _drop_imu(0.8, 2.8),
        None,
        r"",
        check=_imu_gap_refused_by_the_filter_inputs,
        frames=20,
    ),
    "accel_in_g": Fault(
        _scale_imu(slice(0, 3), 1.0 / 1.54),
        None,
        r"imu_data\.txt: median \|accel\| is [01]\.\d{3}: the accelerometer looks like it is in "
        r"g",
    ),
    "gyro_in_deg_per_s": Fault(
        _scale_imu(slice(3, 6), 180.0 / np.pi),
        None,
        r"imu_data\.txt: \|gyro\| reaches \d+\.\d: the gyro looks like it is in deg/s",
    ),
    # --- calib: older formats and units -----------------------------------------------------
    "waveform_colon_spaced_format": Fault(
        _edit(CAL / layout.WAVEFORM_CFG, lambda ln: [x.replace(" ", " : ", 1) for x in ln]),
        None,
        r"",
        check=_same_waveform,
    ),
    "waveform_tab_separated": Fault(
        _edit(CAL / layout.WAVEFORM_CFG, lambda ln: [x.replace(" ", "\t", 1) for x in ln]),
        None,
        r"",
        check=_same_waveform,
    ),
    "waveform_times_in_us": Fault(
        _waveform(idle_time="5", adc_start_time="3", ramp_end_time="35"),
        None,
        r"waveform_cfg\.txt: time fields look like microseconds; converted to seconds",
        check=_same_waveform,
    ),
    "waveform_ti_units": Fault(
        _waveform(adc_sample_frequency="8000", start_frequency="77", frequency_slope="79"),
        None,
        (
            r"waveform_cfg\.txt: adc_sample_frequency looks like ksps; converted to SI",
            r"waveform_cfg\.txt: start_frequency looks like GHz; converted to SI",
            r"waveform_cfg\.txt: frequency_slope looks like MHz/us; converted to SI",
        ),
        check=_same_waveform,
    ),
    "waveform_fs_in_msps": Fault(
        _waveform(adc_sample_frequency="8"),
        None,
        r"waveform_cfg\.txt: adc_sample_frequency looks like Msps; converted to SI",
        check=_same_waveform,
    ),
    "waveform_mixed_time_units": Fault(
        _waveform(idle_time="5", ramp_end_time="3.5e-05"),
        cr.ColoradarFormatError,
        r"waveform_cfg\.txt: time fields in mixed units: idle_time 5\.0 look like us, "
        r"adc_start_time 3e-06, ramp_end_time 3\.5e-05 like s",
    ),
    "waveform_slope_in_hz_per_us": Fault(
        _waveform(frequency_slope="79e6"),
        cr.ColoradarFormatError,
        r"waveform_cfg\.txt: key 'frequency_slope': 79000000\.0 fits no unit \(expected "
        r"1e\+11\.\.1e\+15 Hz/s\)",
    ),
    "waveform_start_in_mhz": Fault(
        _waveform(start_frequency="77000"),
        cr.ColoradarFormatError,
        r"waveform_cfg\.txt: key 'start_frequency': 77000\.0 fits no unit",
    ),
    "waveform_missing_key": Fault(
        _waveform(num_chirps_per_frame=None),
        cr.ColoradarFormatError,
        r"waveform_cfg\.txt: missing key 'num_chirps_per_frame'",
    ),
    "waveform_empty": Fault(
        _text(CAL / layout.WAVEFORM_CFG, "# nothing\n"),
        cr.ColoradarFormatError,
        r"waveform_cfg\.txt: missing key 'num_rx'",
    ),
    "waveform_sampling_beyond_ramp": Fault(
        _waveform(ramp_end_time="5e-06"),
        None,
        r"waveform_cfg\.txt: sampling ends 2 us after the ramp",
    ),
    "antenna_colon_format": Fault(
        _edit(CAL / layout.ANTENNA_CFG, lambda ln: [x.replace(" ", ": ", 1) for x in ln]),
        None,
        r"",
        check=_same_antenna,
    ),
    "antenna_f_design_in_hz": Fault(
        _edit(
            CAL / layout.ANTENNA_CFG,
            lambda ln: [re.sub("^F_design .*", "F_design 76.8e9", x) for x in ln],
        ),  # noqa: E501
        None,
        r"antenna_cfg\.txt: F_design 76800000000\.0 looks like Hz",
        check=_same_antenna,
    ),
    "antenna_element_twice": Fault(
        _edit(CAL / layout.ANTENNA_CFG, lambda ln: [*ln, "rx 2 5 0"]),
        cr.ColoradarFormatError,
        r"antenna_cfg\.txt: 'rx 2' given twice",
    ),
    "coupling_short_data": Fault(
        _edit(CAL / layout.COUPLING_CALIB, lambda ln: [*ln[:-1], ln[-1].rsplit(",", 4)[0]]),
        cr.ColoradarFormatError,
        r"coupling_calib\.txt: data: expected 768 values \(re, im for 3 tx x 4 rx x 32 range "
        r"bins\), found 764",
    ),
    "phase_calib_not_json": Fault(
        _text(CAL / layout.PHASE_FREQUENCY_CALIB, "antennaCalib: numTx 3\n"),
        cr.ColoradarFormatError,
        r"phase_frequency_calib\.txt: expected JSON \{'antennaCalib'.*JSONDecodeError",
    ),
    "phase_calib_2d_matrix": Fault(
        _json_edit(
            lambda d: d.update(
                frequencyCalibrationMatrix=np.reshape(
                    d["frequencyCalibrationMatrix"], (3, 4)
                ).tolist()
            )
        ),
        cr.ColoradarFormatError,
        r"frequencyCalibrationMatrix: expected 12 values, found 12 \(a flat list, index rx \+ "
        r"tx \* numRx; found shape \(3, 4\)\)",
    ),
    "phase_calib_nan": Fault(
        _json_edit(lambda d: d["phaseCalibrationMatrix"].__setitem__(3, float("nan"))),
        cr.ColoradarFormatError,
        r"phase_frequency_calib\.txt: non-finite calibration values",
    ),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_reader_fault(name, tmp_path, caplog):
    fault = FAULTS[name]
    seq_dir = write_small_sequence(tmp_path, np.random.default_rng(0), num_frames=fault.frames)[0]
    ref = cr.open_sequence(seq_dir)
    fault.damage(seq_dir)
    caplog.clear()

    def read():
        seq = cr.open_sequence(seq_dir)
        if fault.read.startswith("frame"):
            seq.adc_frame(int(fault.read.split()[1]))
        return seq

    patterns = (fault.match,) if isinstance(fault.match, str) else fault.match
    if fault.error is not None:
        with pytest.raises(fault.error) as info:
            read()
        # The package's own types only (never a bare numpy, json or OS error), naming the file.
        assert type(info.value) in (cr.ColoradarFormatError, cr.MissingFileError)
        msg = str(info.value)
        assert msg.startswith(str(info.value.path)), msg
        for pattern in patterns:
            assert re.search(pattern, msg), msg
        return
    with caplog.at_level(logging.WARNING):
        seq = read()
        if fault.check is not None:
            fault.check(seq, ref)
    for pattern in patterns:
        if pattern:
            assert re.search(pattern, caplog.text), caplog.text
        else:  # a format variant, read without complaint
            assert not caplog.records, caplog.text
