"""Parsers and writers for Coloradar's `calib/` folder (docs/design.md §3).

Each `read_*` has a `write_*`.

Units in memory are SI. Real releases differ in small ways that are handled here and logged:
`key value` or `key: value` lines, time fields of `waveform_cfg.txt` in microseconds, the
frequency slope in MHz/us, a coupling file with fewer range bins than the range FFT (the real
release stores 128 of 256). `cascade/conventions.json` (the board's sign conventions, not part of
the release) is optional.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from . import layout
from .errors import ColoradarFormatError, MissingFileError
from .textio import atomic_write_text, log, read_key_values, read_text
from .types import (
    AntennaConfig,
    Calib,
    CouplingCalib,
    HeatmapConfig,
    PhaseFrequencyCalib,
    RadarConventions,
    Transform,
    Waveform,
)

_WAVEFORM_INT = ("num_rx", "num_tx", "num_adc_samples_per_chirp", "num_chirps_per_frame")
_WAVEFORM_TIME = ("idle_time", "adc_start_time", "ramp_end_time")
_WAVEFORM_FLOAT = ("adc_sample_frequency", "start_frequency", *_WAVEFORM_TIME, "frequency_slope")


def _number(path: Path, key: str, values: dict[str, list[str]], kind=float):
    if key not in values:
        raise ColoradarFormatError(path, f"missing key {key!r}")
    raw = values[key][0].split()
    try:
        if len(raw) != 1:
            raise ValueError
        v = float(raw[0])
        if not math.isfinite(v):
            # inf/nan would overflow int() or poison every axis derived from the waveform
            raise ValueError
        if kind is int:
            if v != int(v):
                raise ValueError
            return int(v)
        return v
    except ValueError:
        raise ColoradarFormatError(
            path, f"key {key!r}: expected one {kind.__name__}, found {values[key][0]!r}"
        ) from None


# ---------------------------------------------------------------------------------------------
# waveform_cfg.txt


# Plausible SI ranges of an FMCW radar's waveform: anything outside is a unit error, refused
# rather than turned into a silently wrong range or velocity axis.
_WAVEFORM_RANGES = {
    "adc_sample_frequency": (1e5, 1e9, "Hz"),
    "start_frequency": (1e9, 3e11, "Hz"),
    "frequency_slope": (1e11, 1e15, "Hz/s"),
}


def _convert(path: Path, fields: dict, key: str, scales: tuple[tuple[float, float, str], ...]):
    """Rescale `fields[key]` by the first `(below, factor, unit)` with value < below; logged."""
    for below, factor, unit in scales:
        if 0 < fields[key] < below:
            log.warning("%s: %s looks like %s; converted to SI", path, key, unit)
            fields[key] *= factor
            return


def read_waveform(path: Path) -> Waveform:
    """Parse `cascade/waveform_cfg.txt` (`key value` lines) into SI units.

    Files in the units of TI's mmWave tools are detected from the magnitudes, converted and
    logged: time fields in us (a chirp lasts tens of microseconds, so a value > 1 ms can only be
    us; all three must then be in us), the slope in MHz/us, the start frequency in GHz and the
    sampling rate in ksps or Msps. Values that fit no unit are refused.
    """
    kv = read_key_values(path, "waveform key/value lines")
    fields = {k: _number(path, k, kv, int) for k in _WAVEFORM_INT}
    fields.update({k: _number(path, k, kv) for k in _WAVEFORM_FLOAT})
    in_us = [k for k in _WAVEFORM_TIME if fields[k] > 1e-3]
    if in_us:
        in_s = [k for k in _WAVEFORM_TIME if 0 < fields[k] <= 1e-3]
        if in_s:
            raise ColoradarFormatError(
                path,
                f"time fields in mixed units: {', '.join(f'{k} {fields[k]!r}' for k in in_us)} "
                f"look like us, {', '.join(f'{k} {fields[k]!r}' for k in in_s)} like s "
                "(expected all in s or all in us)",
            )
        log.warning("%s: time fields look like microseconds; converted to seconds", path)
        for k in _WAVEFORM_TIME:
            fields[k] *= 1e-6
    _convert(path, fields, "frequency_slope", ((1e5, 1e12, "MHz/us"),))
    _convert(path, fields, "start_frequency", ((1e3, 1e9, "GHz"),))
    _convert(path, fields, "adc_sample_frequency", ((100.0, 1e6, "Msps"), (1e5, 1e3, "ksps")))
    for k in (*_WAVEFORM_INT, "adc_sample_frequency", "start_frequency", "frequency_slope"):
        if fields[k] <= 0:
            raise ColoradarFormatError(path, f"key {k!r}: expected > 0, found {fields[k]}")
    for k, (lo, hi, unit) in _WAVEFORM_RANGES.items():
        if not lo <= fields[k] <= hi:
            raise ColoradarFormatError(
                path, f"key {k!r}: {fields[k]!r} fits no unit (expected {lo:g}..{hi:g} {unit})"
            )
    if any(fields[k] < 0 for k in _WAVEFORM_TIME):
        raise ColoradarFormatError(path, f"time fields must be >= 0, found {fields}")
    wf = Waveform(**fields)
    if wf.ramp_end_time <= wf.adc_start_time:
        raise ColoradarFormatError(
            path,
            f"ramp_end_time ({wf.ramp_end_time}) must exceed adc_start_time ({wf.adc_start_time})",
        )
    sampling_end = wf.adc_start_time + wf.num_adc_samples_per_chirp / wf.adc_sample_frequency
    if sampling_end > wf.ramp_end_time * (1 + 1e-6):
        log.warning(
            "%s: sampling ends %.3g us after the ramp (adc_start_time + samples / fs = %.3g us > "
            "ramp_end_time = %.3g us); the last samples are taken off the ramp",
            path,
            (sampling_end - wf.ramp_end_time) * 1e6,
            sampling_end * 1e6,
            wf.ramp_end_time * 1e6,
        )
    return wf


def write_waveform(path: Path, wf: Waveform) -> None:
    lines = [f"{k} {getattr(wf, k)}" for k in _WAVEFORM_INT]
    lines += [f"{k} {getattr(wf, k)!r}" for k in _WAVEFORM_FLOAT]
    atomic_write_text(path, "\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------
# antenna_cfg.txt


def read_antenna(path: Path) -> AntennaConfig:
    """Parse `cascade/antenna_cfg.txt`: num_rx, num_tx, F_design (GHz), `rx|tx idx az el` lines."""
    kv = read_key_values(path, "antenna configuration")
    num_rx = _number(path, "num_rx", kv, int)
    num_tx = _number(path, "num_tx", kv, int)
    f_design = _number(path, "F_design", kv)
    if f_design > 1e6:  # written in Hz rather than the format's GHz
        log.warning(
            "%s: F_design %r looks like Hz (the format says GHz); read as Hz", path, f_design
        )
    else:
        f_design *= 1e9
    if not 1e9 <= f_design <= 3e11:
        raise ColoradarFormatError(
            path, f"F_design: {f_design / 1e9!r} GHz, expected a radar band (1..300 GHz)"
        )
    positions = {}
    for kind, n in (("rx", num_rx), ("tx", num_tx)):
        pos = np.full((n, 2), np.iinfo(np.int64).min, dtype=np.int64)
        for entry in kv.get(kind, []):
            parts = entry.split()
            try:
                idx, az, el = (int(p) for p in parts)
            except ValueError:
                raise ColoradarFormatError(
                    path, f"expected '{kind} <idx> <az> <el>' integers, found '{kind} {entry}'"
                ) from None
            if not 0 <= idx < n:
                raise ColoradarFormatError(path, f"{kind} index {idx} outside 0..{n - 1}")
            if pos[idx, 0] != np.iinfo(np.int64).min:
                raise ColoradarFormatError(
                    path, f"'{kind} {idx}' given twice (expected one line per element)"
                )
            pos[idx] = (az, el)
        missing = np.flatnonzero(pos[:, 0] == np.iinfo(np.int64).min)
        if missing.size:
            raise ColoradarFormatError(
                path, f"expected {n} '{kind}' lines, missing indices {missing.tolist()}"
            )
        positions[kind] = pos
    return AntennaConfig(num_rx, num_tx, f_design, positions["rx"], positions["tx"])


def write_antenna(path: Path, ant: AntennaConfig) -> None:
    lines = [
        "# antenna positions in half-wavelengths at F_design: <rx|tx> <idx> <az> <el>",
        f"num_rx {ant.num_rx}",
        f"num_tx {ant.num_tx}",
        f"F_design {ant.design_frequency / 1e9!r}",
    ]
    lines += [f"rx {i} {az} {el}" for i, (az, el) in enumerate(ant.rx_positions)]
    lines += [f"tx {i} {az} {el}" for i, (az, el) in enumerate(ant.tx_positions)]
    atomic_write_text(path, "\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------
# phase_frequency_calib.txt


def read_phase_frequency(path: Path) -> PhaseFrequencyCalib:
    """Parse the JSON `cascade/phase_frequency_calib.txt` (index `rx + tx * numRx`)."""
    text = read_text(path, "phase/frequency calibration JSON")
    try:
        doc = json.loads(text)["antennaCalib"]
        num_tx, num_rx = int(doc["numTx"]), int(doc["numRx"])
        freq = np.asarray(doc["frequencyCalibrationMatrix"], dtype=np.float64)
        phase = np.asarray(doc["phaseCalibrationMatrix"], dtype=np.float64)
        slope, fs = float(doc["frequencySlope"]), float(doc["samplingRate"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ColoradarFormatError(
            path,
            f"expected JSON {{'antennaCalib': {{numTx, numRx, frequencySlope, samplingRate, "
            f"frequencyCalibrationMatrix, phaseCalibrationMatrix}}}}: {type(e).__name__}: {e}",
        ) from None
    n = num_tx * num_rx
    if freq.shape != (n,):
        raise ColoradarFormatError(
            path,
            f"frequencyCalibrationMatrix: expected {n} values, found {freq.size} (a flat list, "
            f"index rx + tx * numRx; found shape {freq.shape})",
        )
    if phase.shape != (2 * n,):
        raise ColoradarFormatError(
            path,
            f"phaseCalibrationMatrix: expected {2 * n} values (re, im), found {phase.size} (a "
            f"flat list; found shape {phase.shape})",
        )
    if not (np.all(np.isfinite(freq)) and np.all(np.isfinite(phase))):
        raise ColoradarFormatError(path, "non-finite calibration values")
    p = (phase[0::2] + 1j * phase[1::2]).reshape(num_tx, num_rx)
    if np.any(p == 0):
        raise ColoradarFormatError(path, "phaseCalibrationMatrix has a zero entry (cannot divide)")
    if slope <= 0 or fs <= 0:
        raise ColoradarFormatError(path, "frequencySlope and samplingRate must be > 0")
    return PhaseFrequencyCalib(num_tx, num_rx, slope, fs, freq.reshape(num_tx, num_rx), p)


def write_phase_frequency(path: Path, pf: PhaseFrequencyCalib) -> None:
    phase = np.stack([pf.phase_calibration.real, pf.phase_calibration.imag], -1).ravel()
    doc = {
        "antennaCalib": {
            "numTx": pf.num_tx,
            "numRx": pf.num_rx,
            "frequencySlope": pf.frequency_slope,
            "samplingRate": pf.sampling_rate,
            "frequencyCalibrationMatrix": np.asarray(pf.frequency_calibration).ravel().tolist(),
            "phaseCalibrationMatrix": phase.tolist(),
        }
    }
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------
# coupling_calib.txt


def read_coupling(path: Path) -> CouplingCalib:
    """Parse `cascade/coupling_calib.txt`: `key:value` header then `data:` re,im,... [tx][rx][r]."""
    kv = read_key_values(path, "coupling calibration")
    num_tx = _number(path, "num_tx", kv, int)
    num_rx = _number(path, "num_rx", kv, int)
    num_range = _number(path, "num_range_bins", kv, int)
    num_doppler = _number(path, "num_doppler_bins", kv, int)
    if "data" not in kv:
        raise ColoradarFormatError(path, "missing key 'data'")
    try:
        flat = np.array(
            [float(v) for v in " ".join(kv["data"]).replace(",", " ").split()], dtype=np.float64
        )
    except ValueError:
        raise ColoradarFormatError(path, "data: expected comma-separated numbers") from None
    n = 2 * num_tx * num_rx * num_range
    if flat.size != n:
        raise ColoradarFormatError(
            path,
            f"data: expected {n} values (re, im for {num_tx} tx x {num_rx} rx x "
            f"{num_range} range bins), found {flat.size}",
        )
    if not np.all(np.isfinite(flat)):
        raise ColoradarFormatError(path, "data: non-finite values")
    data = (flat[0::2] + 1j * flat[1::2]).reshape(num_tx, num_rx, num_range)
    return CouplingCalib(num_tx, num_rx, num_range, num_doppler, data)


def write_coupling(path: Path, c: CouplingCalib) -> None:
    flat = np.stack([c.data.real, c.data.imag], -1).ravel()
    text = (
        f"num_tx:{c.num_tx}\nnum_rx:{c.num_rx}\nnum_range_bins:{c.num_range_bins}\n"
        f"num_doppler_bins:{c.num_doppler_bins}\ndata:" + ",".join(repr(float(v)) for v in flat)
    )
    atomic_write_text(path, text + "\n")


# ---------------------------------------------------------------------------------------------
# heatmap_cfg.txt


def read_heatmap(path: Path) -> HeatmapConfig:
    kv = read_key_values(path, "heatmap configuration")
    nr = _number(path, "num_range_bins", kv, int)
    ne = _number(path, "num_elevation_bins", kv, int)
    na = _number(path, "num_azimuth_bins", kv, int)
    width = _number(path, "range_bin_width", kv)
    bins = {}
    for key, n in (("azimuth_bins", na), ("elevation_bins", ne)):
        try:
            vals = np.array([float(v) for v in " ".join(kv.get(key, [])).split()])
        except ValueError:
            raise ColoradarFormatError(path, f"{key}: expected numbers") from None
        if vals.size != n:
            raise ColoradarFormatError(path, f"{key}: expected {n} values, found {vals.size}")
        bins[key] = vals
    return HeatmapConfig(nr, ne, na, width, bins["azimuth_bins"], bins["elevation_bins"])


def write_heatmap(path: Path, h: HeatmapConfig) -> None:
    text = (
        f"num_range_bins {h.num_range_bins}\nnum_elevation_bins {h.num_elevation_bins}\n"
        f"num_azimuth_bins {h.num_azimuth_bins}\nrange_bin_width {h.range_bin_width!r}\n"
        "azimuth_bins " + " ".join(repr(float(v)) for v in h.azimuth_bins) + "\n"
        "elevation_bins " + " ".join(repr(float(v)) for v in h.elevation_bins) + "\n"
    )
    atomic_write_text(path, text)


# ---------------------------------------------------------------------------------------------
# conventions.json (not part of the release; see RadarConventions)


def read_conventions(path: Path) -> RadarConventions:
    """Parse `cascade/conventions.json`: a JSON object with exactly the four `RadarConventions`
    fields, e.g. `{"array_phase_sign": -1, "array_phase_sign_elevation": 1, "doppler_sign": 1,
    "iq_order": "IQ"}`.

    Raises:
        MissingFileError: the file is absent.
        ColoradarFormatError: not JSON, wrong keys or values (named, with expected and found).
    """
    text = read_text(path, "radar conventions (JSON)")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ColoradarFormatError(path, f"expected JSON, found a parse error: {e}") from None
    try:
        return RadarConventions.from_dict(doc)
    except (TypeError, ValueError) as e:
        raise ColoradarFormatError(path, str(e)) from None


def write_conventions(path: Path, conventions: RadarConventions) -> None:
    """Write `conventions` as `read_conventions` reads it (atomically)."""
    atomic_write_text(path, json.dumps(conventions.to_dict(), indent=1) + "\n")


# ---------------------------------------------------------------------------------------------
# transforms/base_to_*.txt


def read_transform(path: Path) -> Transform:
    """Parse a `transforms/base_to_<sensor>.txt`: `tx ty tz` then `qx qy qz qw` (T_base_sensor)."""
    text = read_text(path, "transform: line 1 'tx ty tz', line 2 'qx qy qz qw'")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if len(lines) < 2:
        raise ColoradarFormatError(
            path, f"expected 2 lines ('tx ty tz', 'qx qy qz qw'), found {len(lines)}"
        )
    vals = []
    for i, (line, n) in enumerate(zip(lines[:2], (3, 4), strict=True), start=1):
        parts = line.replace(",", " ").split()
        try:
            v = np.array([float(p) for p in parts])
        except ValueError:
            raise ColoradarFormatError(path, f"expected {n} numbers, found {line!r}", i) from None
        if v.size != n or not np.all(np.isfinite(v)):
            raise ColoradarFormatError(path, f"expected {n} finite numbers, found {line!r}", i)
        vals.append(v)
    q = vals[1]
    qn = np.linalg.norm(q)
    if not 0.9 < qn < 1.1:
        raise ColoradarFormatError(path, f"quaternion norm {qn:.4f}, expected 1 (xyzw)", 2)
    # Renormalise only what was not written as unit, so a write/read round trip is bit-exact.
    return Transform(vals[0], q if abs(qn - 1.0) < 1e-12 else q / qn)


def write_transform(path: Path, T: Transform) -> None:
    text = format_vec(T.translation) + "\n" + format_vec(T.quaternion_xyzw) + "\n"
    atomic_write_text(path, text)


def format_vec(v) -> str:
    return " ".join(repr(float(x)) for x in np.asarray(v).ravel())


# ---------------------------------------------------------------------------------------------
# the whole folder


def read_calib(calib_dir: str | Path) -> Calib:
    """Read a Coloradar `calib/` folder.

    Requires the waveform, antenna, phase/frequency and coupling files and the base_to_cascade
    and base_to_imu transforms; other transforms, heatmap_cfg.txt and conventions.json are read
    when present (absent conventions.json: the default of docs/conventions.md; which one is
    used, and from where, is logged). The coupling may cover fewer range bins than the range FFT
    (1 .. num_adc_samples_per_chirp).

    Raises:
        MissingFileError: a required file is absent (its path is in the message).
        ColoradarFormatError: a file is malformed, or files disagree on num_tx/num_rx.
    """
    d = Path(calib_dir)
    if not d.is_dir():
        raise MissingFileError(d, "Coloradar calib/ folder")
    wf = read_waveform(d / layout.WAVEFORM_CFG)
    ant = read_antenna(d / layout.ANTENNA_CFG)
    pf = read_phase_frequency(d / layout.PHASE_FREQUENCY_CALIB)
    cp = read_coupling(d / layout.COUPLING_CALIB)
    for other, path in (
        (ant, layout.ANTENNA_CFG),
        (pf, layout.PHASE_FREQUENCY_CALIB),
        (cp, layout.COUPLING_CALIB),
    ):
        if (other.num_tx, other.num_rx) != (wf.num_tx, wf.num_rx):
            raise ColoradarFormatError(
                d / path,
                f"{other.num_tx} tx x {other.num_rx} rx, but {layout.WAVEFORM_CFG} "
                f"says {wf.num_tx} tx x {wf.num_rx} rx",
            )
    if not 1 <= cp.num_range_bins <= wf.num_adc_samples_per_chirp:
        raise ColoradarFormatError(
            d / layout.COUPLING_CALIB,
            f"num_range_bins {cp.num_range_bins}, expected 1 .. "
            f"{wf.num_adc_samples_per_chirp} (num_adc_samples_per_chirp, the range FFT size)",
        )
    if cp.num_range_bins < wf.num_adc_samples_per_chirp:
        log.info(
            "%s: coupling defined on range bins 0..%d of %d; subtracted there only",
            d / layout.COUPLING_CALIB,
            cp.num_range_bins - 1,
            wf.num_adc_samples_per_chirp,
        )
    transforms = {}
    for name in layout.TRANSFORM_NAMES:
        p = d / layout.TRANSFORMS_DIR / f"{name}.txt"
        if p.is_file() or name in layout.REQUIRED_TRANSFORMS:
            transforms[name] = read_transform(p)
    heat_path = d / layout.HEATMAP_CFG
    heatmap = read_heatmap(heat_path) if heat_path.is_file() else None
    conv_path = d / layout.CONVENTIONS
    if conv_path.is_file():
        conventions, origin = read_conventions(conv_path), "from this file"
    else:
        conventions = RadarConventions()
        origin = f"the default conventions (docs/conventions.md): no {layout.CONVENTIONS}"
    log.info("%s: radar conventions %s (%s)", d, conventions.to_dict(), origin)
    return Calib(wf, ant, pf, cp, transforms, heatmap, conventions)


def write_calib(calib_dir: str | Path, calib: Calib) -> Path:
    """Write `calib` in the Coloradar layout; `read_calib` of the result returns equal values.

    `conventions.json` is written only for non-default conventions (and an existing one is
    removed for default conventions, so the folder never disagrees with `calib`).
    """
    d = Path(calib_dir)
    write_waveform(d / layout.WAVEFORM_CFG, calib.waveform)
    write_antenna(d / layout.ANTENNA_CFG, calib.antenna)
    write_phase_frequency(d / layout.PHASE_FREQUENCY_CALIB, calib.phase_frequency)
    write_coupling(d / layout.COUPLING_CALIB, calib.coupling)
    if calib.heatmap is not None:
        write_heatmap(d / layout.HEATMAP_CFG, calib.heatmap)
    conv_path = d / layout.CONVENTIONS
    if not calib.conventions.is_default:
        write_conventions(conv_path, calib.conventions)
    elif conv_path.is_file():
        # A stale file from an earlier write would silently change how the data are read.
        conv_path.unlink()
    for name, T in calib.transforms.items():
        write_transform(d / layout.TRANSFORMS_DIR / f"{name}.txt", T)
    return d
