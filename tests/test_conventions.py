"""Radar sign conventions (issue 12): RadarConventions, conventions.json, the 128-bin coupling of
the real release, the readers applying the conventions, and their detection from data."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from egovel_jax.baselines import doppler_lsq
from egovel_jax.coloradar import (
    ColoradarFormatError,
    CouplingCalib,
    RadarConventions,
    open_sequence,
    read_calib,
    read_conventions,
    write_calib,
    write_conventions,
)
from egovel_jax.coloradar.layout import CONVENTIONS, COUPLING_CALIB, HEATMAP_CFG, WAVEFORM_CFG
from egovel_jax.radar import (
    CubeConfig,
    adc_to_range_profiles,
    make_cube_fn,
    make_detector,
    phase_frequency_correction,
    prepare_cube,
    ti_cascade_calib,
    window,
)
from egovel_jax.radar.conventions import check_conventions, range_half_energy_ratio
from egovel_jax.radar.detection import range_doppler_power
from egovel_jax.sim import SimConfig, read_truth, simulate_sequence
from egovel_jax.sim.generate import SequenceSimulator

FLIPS = {
    "iq": RadarConventions(iq_order="QI"),
    "doppler": RadarConventions(doppler_sign=-1),
    "azimuth": RadarConventions(array_phase_sign=-1),
    "elevation": RadarConventions(array_phase_sign_elevation=-1),
}
SCENE = "edgar_classroom_run0"  # walking with sideways and vertical sway (v_y, v_z ~ 0.15 m/s)


# ---------------------------------------------------------------------------------------------
# RadarConventions and conventions.json


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"array_phase_sign": 0}, "array_phase_sign"),
        ({"array_phase_sign_elevation": 2}, "array_phase_sign_elevation"),
        ({"doppler_sign": True}, "doppler_sign"),
        ({"doppler_sign": 1.0}, "doppler_sign"),
        ({"iq_order": "iq"}, "iq_order"),
    ],
)
def test_conventions_validation_names_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"RadarConventions\.{field}: expected .* found"):
        RadarConventions(**kwargs)


def test_conventions_dict_and_file_round_trip(tmp_path):
    c = RadarConventions(-1, 1, -1, "QI")
    assert RadarConventions.from_dict(c.to_dict()) == c
    assert RadarConventions().is_default and not c.is_default
    path = tmp_path / "conventions.json"
    write_conventions(path, c)
    assert json.loads(path.read_text()) == c.to_dict()
    assert read_conventions(path) == c


@pytest.mark.parametrize(
    "doc, needle",
    [
        ({"array_phase_sign": -1}, "missing"),
        ({**RadarConventions().to_dict(), "extra": 1}, "unknown"),
        ({**RadarConventions().to_dict(), "doppler_sign": "-1"}, "doppler_sign"),
        ({**RadarConventions().to_dict(), "iq_order": "IQQ"}, "iq_order"),
        ([1, 1, 1, "IQ"], "JSON object"),
    ],
)
def test_conventions_file_is_strict(tmp_path, doc, needle):
    path = tmp_path / "conventions.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ColoradarFormatError, match=needle) as err:
        read_conventions(path)
    assert str(path) in str(err.value)
    path.write_text("{not json")
    with pytest.raises(ColoradarFormatError, match="expected JSON"):
        read_conventions(path)


def test_calib_reads_conventions_when_present(tmp_path, caplog):
    calib = ti_cascade_calib()
    write_calib(tmp_path, calib)
    assert not (tmp_path / CONVENTIONS).exists()  # default conventions: no file
    with caplog.at_level("INFO", logger="egovel_jax.coloradar"):
        assert read_calib(tmp_path).conventions == RadarConventions()
    assert "the default conventions (docs/conventions.md)" in caplog.text
    c = RadarConventions(array_phase_sign=-1)
    write_calib(tmp_path, dataclasses.replace(calib, conventions=c))
    assert read_conventions(tmp_path / CONVENTIONS) == c
    caplog.clear()
    with caplog.at_level("INFO", logger="egovel_jax.coloradar"):
        assert read_calib(tmp_path).conventions == c
    assert "from this file" in caplog.text
    write_calib(tmp_path, calib)  # back to the default: the file goes
    assert read_calib(tmp_path).conventions == RadarConventions()


# ---------------------------------------------------------------------------------------------
# The real release's calib: 128-bin coupling, microsecond waveform, no heatmap_cfg.txt


def _real_like_calib_dir(tmp_path, num_range_bins=128):
    rng = np.random.default_rng(3)
    calib = ti_cascade_calib()
    data = (rng.normal(size=(12, 16, num_range_bins)) + 1j * rng.normal(size=(12, 16, 1))) * 300
    calib = dataclasses.replace(
        calib, coupling=CouplingCalib(12, 16, num_range_bins, 16, data), heatmap=None
    )
    write_calib(tmp_path, calib)
    wf = calib.waveform
    (tmp_path / WAVEFORM_CFG).write_text(  # TI units, as in the release
        f"num_rx {wf.num_rx}\nnum_tx {wf.num_tx}\n"
        f"num_adc_samples_per_chirp {wf.num_adc_samples_per_chirp}\n"
        f"num_chirps_per_frame {wf.num_chirps_per_frame}\nadc_sample_frequency 8000000\n"
        "start_frequency 77000000000\nidle_time 5\nadc_start_time 3\nramp_end_time 35\n"
        "frequency_slope 79000000000000\n"
    )
    return calib


def test_real_shaped_coupling_is_accepted(tmp_path):
    _real_like_calib_dir(tmp_path)
    assert not (tmp_path / HEATMAP_CFG).exists()
    text = (tmp_path / COUPLING_CALIB).read_text()
    assert "num_range_bins:128" in text
    calib = read_calib(tmp_path)
    assert calib.heatmap is None
    assert calib.coupling.data.shape == (12, 16, 128)
    assert calib.waveform.idle_time == pytest.approx(5e-6)


def test_coupling_longer_than_the_samples_is_refused(tmp_path):
    _real_like_calib_dir(tmp_path, num_range_bins=257)
    with pytest.raises(ColoradarFormatError, match=r"num_range_bins 257, expected 1 \.\. 256") as e:
        read_calib(tmp_path)
    assert str(tmp_path / COUPLING_CALIB) in str(e.value)


def _numpy_cube_128(adc, calib, config):
    """The cube written out independently: the coupling subtracted on bins < 128 only."""
    wf = calib.waveform
    x = adc[..., 0].astype(np.float64) + 1j * adc[..., 1].astype(np.float64)
    corr = phase_frequency_correction(calib.phase_frequency, wf)
    x = x * (corr * window(config.range_window, wf.num_adc_samples_per_chirp))[None, :, :, None]
    spec = np.fft.fft(x, axis=-1)
    spec[..., :128] -= calib.coupling.data[:, :, None, :128]
    spec = spec * window(config.doppler_window, wf.num_chirps_per_frame)[:, None]
    spec = np.fft.fftshift(np.fft.fft(spec, axis=-2), axes=-2)
    rd = spec.reshape(192, 16, 256).transpose(2, 1, 0)
    return spec, np.fft.fftshift(np.fft.fft(rd, axis=-1), axes=-1)


def test_cube_subtracts_128_bin_coupling_only_where_defined(tmp_path):
    _real_like_calib_dir(tmp_path)
    calib = read_calib(tmp_path)
    rng = np.random.default_rng(0)
    adc = rng.integers(-300, 300, size=(1, 12, 16, 16, 256, 2)).astype(np.int16)
    config = CubeConfig()
    prep = prepare_cube(calib, config)
    profiles = np.asarray(adc_to_range_profiles(adc, prep, config))[0]
    x = adc[0, ..., 0] + 1j * adc[0, ..., 1].astype(np.float64)
    corr = phase_frequency_correction(calib.phase_frequency, calib.waveform)
    raw = np.fft.fft(x * (corr * window("blackman", 256))[:, :, None, :], axis=-1)
    scale = np.abs(raw).max()
    # Above bin 128 nothing is subtracted, below the coupling is.
    np.testing.assert_allclose(profiles[..., 128:], raw[..., 128:], atol=2e-5 * scale)
    np.testing.assert_allclose(
        profiles[..., :128], raw[..., :128] - calib.coupling.data[:, :, None, :], atol=2e-5 * scale
    )
    _, ref = _numpy_cube_128(adc[0], calib, config)
    cube = np.asarray(make_cube_fn(calib, config)(adc))[0]
    np.testing.assert_allclose(cube, ref, atol=2e-5 * np.abs(ref).max())
    # The CPU cube (128 range bins) and the detector run on it too.
    make_cube_fn(calib, CubeConfig.cpu())(adc)
    cloud = make_detector(calib)(adc[0])
    assert cloud.x.shape == (256,)


# ---------------------------------------------------------------------------------------------
# Each flipped convention, simulated and read back


@pytest.fixture(scope="module")
def frames():
    """Frame 0 (v = (1.64, -0.24, -0.25) m/s) of a noiseless scene, default and each flip."""
    out = {}
    for key, conv in {"default": RadarConventions(), **FLIPS}.items():
        sim = SequenceSimulator(SCENE, SimConfig.noiseless(duration=1.0, conventions=conv))
        out[key] = sim.adc_frame(0)[None]
    return sim.calib, out


def _with(calib, conv):
    return dataclasses.replace(calib, conventions=conv)


def _lsq(calib, adc):
    return np.asarray(doppler_lsq(make_detector(calib)(adc), jax.random.key(0)).velocity)[0]


def test_iq_order_cube_is_exact(frames):
    calib, adc = frames
    cfg = CubeConfig.cpu()
    ref = np.asarray(make_cube_fn(calib, cfg)(adc["default"]))
    got = np.asarray(make_cube_fn(_with(calib, FLIPS["iq"]), cfg)(adc["iq"]))
    np.testing.assert_array_equal(got, ref)
    wrong = np.asarray(make_cube_fn(calib, cfg)(adc["iq"]))
    assert np.linalg.norm(wrong - ref) > np.linalg.norm(ref)
    # The range spectrum tells the order: swapped tones land in the negative half.
    assert range_half_energy_ratio(adc["default"]) > 10
    assert range_half_energy_ratio(adc["iq"]) < 0.1


def test_doppler_sign_mirrors_the_doppler_axis(frames):
    calib, adc = frames
    cfg = CubeConfig.cpu()
    ref = np.abs(np.asarray(make_cube_fn(calib, cfg)(adc["default"])))
    got = np.abs(np.asarray(make_cube_fn(_with(calib, FLIPS["doppler"]), cfg)(adc["doppler"])))
    wrong = np.abs(np.asarray(make_cube_fn(calib, cfg)(adc["doppler"])))
    err, err_wrong = (np.linalg.norm(c - ref) / np.linalg.norm(ref) for c in (got, wrong))
    assert err < 0.6 and err_wrong > 1.2  # measured 0.52 and 1.40 (module doc: not exact)
    # The Doppler power map (no channel phases): equal up to multi-scatterer cells.
    det = make_detector(calib)
    p_ref = np.asarray(range_doppler_power(_rd(det, adc["default"])))
    p_got = np.asarray(
        range_doppler_power(_rd(make_detector(_with(calib, FLIPS["doppler"])), adc["doppler"]))
    )
    p_wrong = np.asarray(range_doppler_power(_rd(det, adc["doppler"])))
    rel = np.linalg.norm(p_got - p_ref) / np.linalg.norm(p_ref)
    rel_wrong = np.linalg.norm(p_wrong - p_ref) / np.linalg.norm(p_ref)
    assert rel < 0.3 and rel_wrong > 3 * rel  # measured 0.22 and > 0.66
    v_ref = _lsq(calib, adc["default"])
    v_got = _lsq(_with(calib, FLIPS["doppler"]), adc["doppler"])
    v_wrong = _lsq(calib, adc["doppler"])
    assert abs(v_got[0] - v_ref[0]) < 0.02 and abs(v_wrong[0] + v_ref[0]) < 0.1  # v_x 1.6 m/s
    np.testing.assert_allclose(v_got, v_ref, atol=0.1)  # one frame, multi-scatterer cells
    # Cell by cell, the radial velocities agree in scale: the flipped board's slow-time carrier
    # is f0 - S N / (2 fs) (`Waveform.doppler_frequency_for`); read with the default board's
    # f0 + S N / (2 fs) they come out 3.3 % low (measured ratio 0.999 with, 0.967 without).
    a = make_detector(calib)(adc["default"][0])
    b = make_detector(_with(calib, FLIPS["doppler"]))(adc["doppler"][0])

    def cells(pc):
        keys = zip(*(np.asarray(x) for x in (pc.range_bin, pc.doppler_bin, pc.valid)), strict=True)
        v = np.asarray(pc.radial_velocity)
        return {(int(r), int(d)): v[i] for i, (r, d, ok) in enumerate(keys) if ok}

    ca, cb = cells(a), cells(b)
    common = sorted(set(ca) & set(cb))
    va, vb = np.array([ca[k] for k in common]), np.array([cb[k] for k in common])
    fast = np.abs(va) > 0.3
    assert fast.sum() >= 10
    assert np.median(vb[fast] / va[fast]) == pytest.approx(1.0, abs=0.01)


def _rd(detector, adc):
    from egovel_jax.radar import adc_to_range_doppler

    p = detector.prep.cube
    return adc_to_range_doppler(adc, p, detector.config.cube, measured_tdm_phase=True)[0]


@pytest.mark.parametrize("key, axis", [("azimuth", 1), ("elevation", 2)])
def test_array_signs_in_the_detector(frames, key, axis):
    calib, adc = frames
    conv = FLIPS[key]
    v_ref = _lsq(calib, adc["default"])
    v_got = _lsq(_with(calib, conv), adc[key])
    v_wrong = _lsq(calib, adc[key])
    assert abs(v_ref[axis]) > 0.05  # the scene moves along this axis
    assert abs(v_got[axis] - v_ref[axis]) < 0.1 < abs(v_wrong[axis] - v_ref[axis])
    assert abs(v_wrong[axis] + v_got[axis]) < 1e-3  # the mirror image, exactly
    np.testing.assert_allclose(v_got[0], v_ref[0], atol=0.05)
    # The channel-FFT cube has no geometry to mirror (cube module docstring): it ignores
    # array signs.
    cfg = CubeConfig.cpu_channel_fft()
    np.testing.assert_array_equal(
        np.asarray(make_cube_fn(_with(calib, conv), cfg)(adc[key])),
        np.asarray(make_cube_fn(calib, cfg)(adc[key])),
    )
    # The beam input steers with the board's signs: read with them, the mirrored board's beam
    # magnitudes are much closer to the default board's than read without them.
    beams = CubeConfig.cpu()
    groups = [0] if key == "azimuth" else [1, 2, 3]  # the row's beams, or the elevation beams

    def magnitudes(c, a):
        cube = np.asarray(make_cube_fn(c, beams)(a))[0]
        return np.abs(cube.reshape(-1, beams.beam_groups, *cube.shape[1:])[:, groups])

    ref = magnitudes(calib, adc["default"])
    got = magnitudes(_with(calib, conv), adc[key])
    wrong = magnitudes(calib, adc[key])
    if key == "azimuth":
        err, err_wrong = (np.linalg.norm(c - ref) / np.linalg.norm(ref) for c in (got, wrong))
        assert err < 0.25 < 1.0 < err_wrong  # measured 0.16 and 1.40
    else:
        # The sparse 2-D elevation array is not symmetric, so magnitudes are not preserved;
        # its direction is: the elevation beam of the strongest cells.
        strongest = np.argsort(ref.max(axis=1).ravel())[-100:]
        pick = [np.argmax(c, axis=1).ravel()[strongest] for c in (ref, got, wrong)]
        agree, agree_wrong = np.mean(pick[1] == pick[0]), np.mean(pick[2] == pick[0])
        assert agree > 0.7 and agree_wrong < agree - 0.2  # measured 0.76 and 0.43


def test_written_iq_swap_reads_back_with_conventions_json(tmp_path):
    conv = FLIPS["iq"]
    res = simulate_sequence(
        SCENE, tmp_path, SimConfig(duration=0.3, conventions=conv), progress=False
    )
    assert not (tmp_path / "calib" / CONVENTIONS).exists()  # foreign data comes without one
    assert read_truth(res.path)["metadata"]["config"]["conventions"] == conv.to_dict()
    seq = open_sequence(res.path)
    swapped = seq.adc_frame(0)
    write_conventions(tmp_path / "calib" / CONVENTIONS, conv)
    seq = open_sequence(res.path)
    assert seq.calib.conventions == conv
    sim = SequenceSimulator(SCENE, SimConfig(duration=0.3))
    default = sim.adc_frame(0)
    np.testing.assert_array_equal(seq.adc_frame_raw(0)[..., ::-1], default)
    expected = default[..., 0] + 1j * default[..., 1].astype(np.complex64)
    np.testing.assert_array_equal(seq.adc_frame(0), expected)
    assert not np.array_equal(swapped, expected)


# ---------------------------------------------------------------------------------------------
# Detection from data


@pytest.fixture(scope="module")
def flipped_az_sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("conv")
    conv = FLIPS["azimuth"]
    res = simulate_sequence(SCENE, root, SimConfig(duration=2.0, conventions=conv), progress=False)
    return open_sequence(res.path)


def _target(seq):
    from egovel_jax.dataset import target_velocity

    v, ok, _ = target_velocity(seq)
    return v, ok


def test_check_conventions_recovers_a_flipped_azimuth_sign(flipped_az_sequence):
    seq = flipped_az_sequence
    check = check_conventions(seq, *_target(seq), num_frames=6)
    assert check.best == FLIPS["azimuth"] and not check.ambiguous
    assert check.iq_decided and check.iq_energy_ratio > 10
    assert len(check.hypotheses) == 8  # I/Q decided first, then the 8 signs
    best, second = check.hypotheses[:2]
    assert best.valid_frames >= 5 and best.total < 0.5 * second.total


def test_check_conventions_cli_writes_and_recovers_the_default(tmp_path, capsys):
    from experiments.check_conventions import main

    simulate_sequence(SCENE, tmp_path, SimConfig(duration=2.0), progress=False)
    assert main(["--seq", SCENE, "--root", str(tmp_path), "--frames", "6"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    doc = json.loads(out[0])
    assert {k: doc[k] for k in RadarConventions().to_dict()} == RadarConventions().to_dict()
    assert doc["frames"] == 6 and doc["ambiguous"] is False and len(doc["hypotheses"]) == 8
    assert read_conventions(tmp_path / "calib" / CONVENTIONS) == RadarConventions()
    assert main(["--seq", SCENE, "--root", str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_an_ambiguous_check_keeps_the_stored_conventions(flipped_az_sequence, monkeypatch):
    """Sequences share their calib: an ambiguous check (a forward-only ride) does not replace
    conventions a clear check stored; a clear one does."""
    from egovel_jax.coloradar.layout import find_calib_dir
    from egovel_jax.radar import conventions as module

    seq = flipped_az_sequence
    path = find_calib_dir(seq.path) / CONVENTIONS
    found = check_conventions(seq, *_target(seq), num_frames=6)
    other = dataclasses.replace(found, best=RadarConventions(), ambiguous=True)
    try:
        write_conventions(path, FLIPS["azimuth"])
        monkeypatch.setattr(module, "check_conventions", lambda *a, **k: other)
        _, written = module.check_sequence_conventions(seq.path)
        assert written is None and read_conventions(path) == FLIPS["azimuth"]
        clear = dataclasses.replace(other, ambiguous=False)
        monkeypatch.setattr(module, "check_conventions", lambda *a, **k: clear)
        _, written = module.check_sequence_conventions(seq.path)
        assert written == path and read_conventions(path) == RadarConventions()
    finally:
        path.unlink(missing_ok=True)
