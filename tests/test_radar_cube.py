"""ADC -> cube (docs/design.md §4), bin axes and virtual array (§3), reference calibration."""

from __future__ import annotations

import numpy as np
import pytest

from egovel_jax.coloradar.calib import read_phase_frequency, write_phase_frequency
from egovel_jax.coloradar.types import SPEED_OF_LIGHT, PhaseFrequencyCalib
from egovel_jax.radar import (
    CubeConfig,
    adc_to_cube,
    adc_to_cube_numpy,
    adc_to_range_doppler,
    adc_to_range_profiles,
    angle_axis,
    azimuth_row_indices,
    make_cube_fn,
    phase_frequency_correction,
    prepare_cube,
    range_axis,
    tdm_doppler_phase,
    ti_cascade_antenna,
    ti_cascade_calib,
    ti_cascade_waveform,
    velocity_axis,
    virtual_array_positions,
)

NTX, NRX, NL, NS = 12, 16, 16, 256
NV = NTX * NRX
FRAME_SHAPE = (NTX, NRX, NL, NS)


def periodic_blackman(n: int) -> np.ndarray:
    k = np.arange(n)
    return 0.42 - 0.5 * np.cos(2 * np.pi * k / n) + 0.08 * np.cos(4 * np.pi * k / n)


def to_int16_file(path, frame: np.ndarray) -> np.ndarray:
    """Write a complex (tx, rx, chirp, sample) frame as Coloradar int16 bytes and read it back.

    Little-endian int16, I then Q, C order (tx, rx, chirp, sample, iq), docs/design.md §3.
    """
    iq = np.stack([frame.real, frame.imag], axis=-1)
    scale = 30000.0 / np.abs(iq).max()  # use the int16 range well
    path.write_bytes(np.round(iq * scale).astype("<i2").tobytes())
    assert path.stat().st_size == NTX * NRX * NL * NS * 2 * 2
    return np.fromfile(path, dtype="<i2").reshape(FRAME_SHAPE + (2,))


def random_calib(rng, coupling_scale=1.0, **kw):
    return ti_cascade_calib(
        phase_calibration=rng.uniform(0.5, 2.0, (NTX, NRX))
        * np.exp(1j * rng.uniform(0, 2 * np.pi, (NTX, NRX))),
        frequency_calibration=rng.normal(0.0, 0.5, (NTX, NRX)),
        coupling=coupling_scale
        * (rng.normal(size=(NTX, NRX, NS)) + 1j * rng.normal(size=(NTX, NRX, NS))),
        **kw,
    )


def point_target_frame(r0, v, u, wf=None, ant=None, amplitude=1.0):
    """docs/design.md §3 signal of one scatterer, TDM timing: TX m of loop l at (l * 12 + m) Tc."""
    wf = ti_cascade_waveform() if wf is None else wf
    ant = ti_cascade_antenna() if ant is None else ant
    lam = SPEED_OF_LIGHT / wf.start_frequency
    pos = virtual_array_positions(ant).reshape(NTX, NRX, 3)
    array_phase = 2 * np.pi / lam * (pos @ np.asarray(u))  # (tx, rx)
    m = np.arange(NTX)[:, None, None, None]
    loop = np.arange(NL)[None, None, :, None]
    t_fast = np.arange(NS)[None, None, None, :] / wf.adc_sample_frequency
    tau = 2.0 * (r0 + v * (loop * NTX + m) * wf.chirp_period) / SPEED_OF_LIGHT
    phase = (
        2 * np.pi * wf.frequency_slope * tau * t_fast
        + 2 * np.pi * wf.start_frequency * tau
        + array_phase[:, :, None, None]
    )
    return amplitude * np.exp(1j * phase)


def unit(az_deg, el_deg):
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


# ---------------------------------------------------------------------------------------------
# reference calibration and axes


def test_reference_waveform_matches_design_numbers():
    wf = ti_cascade_waveform()
    assert wf.chirp_period == pytest.approx(40e-6)
    assert wf.loop_period == pytest.approx(480e-6)
    assert wf.range_resolution == pytest.approx(0.0593, abs=1e-4)
    assert wf.max_range == pytest.approx(15.2, abs=0.05)
    # Coloradar quotes 0.254 and 2.02 m/s with lambda = c / f0; the slow-time phase follows the
    # sampled sweep's centre frequency (Waveform.doppler_frequency), 77 / 78.5 of those.
    scale = 77e9 / wf.doppler_frequency
    assert wf.velocity_resolution == pytest.approx(0.254 * scale, abs=1e-3)
    assert wf.max_unambiguous_velocity == pytest.approx(2.02 * scale, abs=0.01)
    calib = ti_cascade_calib()
    assert calib.coupling.data.shape == (NTX, NRX, NS) and not np.any(calib.coupling.data)
    np.testing.assert_array_equal(calib.T_base_cascade.matrix(), np.eye(4))
    np.testing.assert_array_equal(
        phase_frequency_correction(calib.phase_frequency, wf), np.ones((NTX, NRX, NS))
    )
    with pytest.raises(ValueError, match=r"phase_calibration: expected shape \(12, 16\)"):
        ti_cascade_calib(phase_calibration=np.ones((16, 12)))


def test_virtual_array_positions_and_azimuth_rows():
    ant = ti_cascade_antenna()
    d = SPEED_OF_LIGHT / (2 * 76.8e9)
    pos = virtual_array_positions(ant)
    assert pos.shape == (NV, 3)
    np.testing.assert_array_equal(pos[:, 0], 0.0)
    # tx 3 (az 32, el 0) with rx 4 (az 50): channel 3 * 16 + 4, y = 82 d; tx 0 (az 11, el 6) rx 0.
    np.testing.assert_allclose(pos[3 * 16 + 4], [0, 82 * d, 0], atol=1e-15)
    np.testing.assert_allclose(pos[0], [0, 22 * d, 6 * d], atol=1e-15)
    row = azimuth_row_indices(ant)
    assert row.shape == (86,)
    np.testing.assert_allclose(pos[row, 1] / d, np.arange(86), atol=1e-9)  # uniform, 0 .. 85
    np.testing.assert_array_equal(pos[row, 2], 0.0)
    assert np.all(row // NRX >= 3)  # only the nine TX at elevation 0
    for el, tx in ((1, 2), (4, 1), (6, 0)):
        r = azimuth_row_indices(ant, elevation=el)
        assert r.shape == (16,) and np.all(r // NRX == tx)
    with pytest.raises(ValueError, match=r"elevation 2: no virtual element.*\[0, 1, 4, 6\]"):
        azimuth_row_indices(ant, elevation=2)


def test_axes_values():
    wf = ti_cascade_waveform()
    r = range_axis(wf)
    assert r.shape == (NS,) and r[0] == 0.0
    np.testing.assert_allclose(np.diff(r), wf.range_resolution)
    assert range_axis(wf, 64).shape == (64,)
    with pytest.raises(ValueError, match="num_bins"):
        range_axis(wf, 300)
    v = velocity_axis(wf)
    assert v.shape == (NL,) and v[NL // 2] == 0.0
    np.testing.assert_allclose(np.diff(v), wf.velocity_resolution)
    assert v[0] == pytest.approx(-wf.max_unambiguous_velocity)
    v_unshifted = velocity_axis(wf, fftshift=False)
    np.testing.assert_allclose(np.fft.fftshift(v_unshifted), v)
    a = angle_axis(NV)
    assert a[NV // 2] == 0.0 and a[0] == -0.5
    np.testing.assert_allclose(angle_axis(48), angle_axis(NV)[::4])  # decimated grid


# ---------------------------------------------------------------------------------------------
# the cube


@pytest.mark.parametrize(
    "config",
    [
        CubeConfig(),
        CubeConfig(doppler_fftshift=False, angle_fftshift=False),
        CubeConfig(range_bins=128, angle_bins=48),
    ],
    ids=["paper", "no-shift", "reduced"],
)
def test_tone_frame_in_int16_layout_peaks_at_expected_bins(tmp_path, config):
    """One complex tone per (tx, rx): known sample frequency, chirp phase step, channel phase."""
    k_range, k_doppler, k_angle = 37, -3, -52  # integer bins (k_angle divisible by 192 / 48)
    c = (np.arange(NTX)[:, None] * NRX + np.arange(NRX)[None, :])[:, :, None, None]
    loop = np.arange(NL)[None, None, :, None]
    n = np.arange(NS)[None, None, None, :]
    frame = np.exp(
        1j
        * (
            2 * np.pi * k_range * n / NS
            + 2 * np.pi * k_doppler * loop / NL
            + 2 * np.pi * k_angle * c / NV
            + 0.7
        )
    )
    raw = to_int16_file(tmp_path / "frame_1.bin", frame)
    assert raw.dtype == np.dtype("<i2")

    cube = np.asarray(make_cube_fn(ti_cascade_calib(), config)(raw[None]))[0]
    na = config.angle_bins or NV
    nr = config.range_bins or NS
    assert cube.shape == (nr, NL, na) and cube.dtype == np.complex64
    k_a = k_angle * na // NV
    expected = (
        k_range,
        (k_doppler + NL // 2 * config.doppler_fftshift) % NL,
        (k_a + na // 2 * config.angle_fftshift) % na,
    )
    peak = np.unravel_index(np.argmax(np.abs(cube)), cube.shape)
    assert tuple(int(i) for i in peak) == expected
    # Coherent gain: amplitude 30000 x sum(range window) x sum(Doppler window) x 192 channels.
    gain = 30000 * periodic_blackman(NS).sum() * periodic_blackman(NL).sum() * NV
    assert np.abs(cube[expected]) == pytest.approx(gain, rel=2e-3)
    # The axes read the same bins as physical frequencies.
    assert angle_axis(na, config.angle_fftshift)[expected[2]] == pytest.approx(k_angle / NV)


@pytest.mark.parametrize("r0, v", [(4.02, 1.1), (9.71, -1.62), (2.5, 0.3), (6.0, 3.0)])
def test_point_target_at_true_range_and_radial_velocity(r0, v):
    wf = ti_cascade_waveform()
    v_max = wf.max_unambiguous_velocity  # lambda / (4 T_loop); 3 m/s wraps to 3 - 2 v_max
    expected_v = (v + v_max) % (2 * v_max) - v_max
    u = unit(25.0, -5.0)
    frame = point_target_frame(r0, v, u).astype(np.complex64)[None]
    config = CubeConfig()
    prep = prepare_cube(ti_cascade_calib(), config)
    cube = np.asarray(adc_to_cube(frame, prep, config))[0]
    rd_power = (np.abs(cube) ** 2).sum(axis=-1)
    k_r, k_d = np.unravel_index(np.argmax(rd_power), rd_power.shape)
    # The nearest bin (the chosen values sit away from bin edges), hence within one bin.
    assert abs(range_axis(wf)[k_r] - r0) <= 0.5 * wf.range_resolution
    assert abs(velocity_axis(wf)[k_d] - expected_v) <= 0.5 * wf.velocity_resolution
    assert np.sign(velocity_axis(wf)[k_d]) == np.sign(expected_v)  # receding is positive

    # Channel snapshot at the peak: after TDM compensation it is the steering vector of u.
    rd = np.asarray(adc_to_range_doppler(frame, prep, config))[0]
    snapshot = rd[k_r, k_d].reshape(NTX, NRX)
    lam = wf.wavelength
    steering = np.exp(1j * 2 * np.pi / lam * (virtual_array_positions(ti_cascade_antenna()) @ u))

    def match(x):
        return np.abs(np.vdot(steering, x.ravel())) / (np.linalg.norm(x) * np.sqrt(NV))

    compensated = snapshot * np.exp(-1j * tdm_doppler_phase(wf, v))[:, None]
    assert match(compensated) > 0.999
    assert (
        np.abs(np.vdot(steering.conj(), compensated.ravel()))
        / (np.linalg.norm(compensated) * np.sqrt(NV))
        < 0.5
    )  # the opposite sign does not fit
    if abs(v) > 1:
        assert match(snapshot) < 0.9  # the TDM phase matters at these speeds


def test_phase_frequency_calibration_restores_clean_frame(tmp_path, rng):
    wf = ti_cascade_waveform()
    clean = point_target_frame(3.3, 0.7, unit(-10, 3)) + 0.5 * point_target_frame(
        7.9, -1.2, unit(30, 0)
    )
    # Per-channel errors, measured at another slope and ADC rate than the waveform's.
    p = rng.uniform(0.5, 2.0, (NTX, NRX)) * np.exp(1j * rng.uniform(0, 2 * np.pi, (NTX, NRX)))
    f = rng.normal(0.0, 1.5, (NTX, NRX))
    pf = PhaseFrequencyCalib(
        NTX,
        NRX,
        frequency_slope=1.25 * wf.frequency_slope,
        sampling_rate=0.8 * wf.adc_sample_frequency,
        frequency_calibration=f,
        phase_calibration=p,
    )
    path = tmp_path / "phase_frequency_calib.txt"
    write_phase_frequency(path, pf)
    pf_read = read_phase_frequency(path)
    # Inject the errors the calibration describes (the inverse of docs/design.md §3's correction).
    ratio = (1 / 1.25) * 0.8
    n = np.arange(NS)
    error = (p / p[0, 0])[:, :, None] * np.exp(
        2j * np.pi * ((f - f[0, 0]) * ratio)[:, :, None] * n / NS
    )
    corrupted = (clean * error[:, :, None, :]).astype(np.complex64)

    corr = phase_frequency_correction(pf_read, wf).astype(np.complex64)
    restored = corrupted * corr[:, :, None, :]
    scale = np.abs(clean).max()
    assert np.abs(restored - clean).max() <= 1e-6 * scale
    assert np.abs(corrupted - clean).max() > 0.5 * scale  # the errors were real

    config = CubeConfig()
    cube_corrected = np.asarray(
        adc_to_cube(
            corrupted[None],
            prepare_cube(
                ti_cascade_calib(
                    phase_calibration=pf_read.phase_calibration,
                    frequency_calibration=pf_read.frequency_calibration,
                    calibration_slope=pf_read.frequency_slope,
                    calibration_sampling_rate=pf_read.sampling_rate,
                ),
                config,
            ),
            config,
        )
    )
    identity = prepare_cube(ti_cascade_calib(), config)
    cube_clean = np.asarray(adc_to_cube(clean.astype(np.complex64)[None], identity, config))
    cube_raw = np.asarray(adc_to_cube(corrupted[None], identity, config))
    peak = np.abs(cube_clean).max()
    assert np.abs(cube_corrected - cube_clean).max() <= 2e-6 * peak
    assert np.abs(cube_raw - cube_clean).max() > 0.1 * peak


@pytest.mark.parametrize(
    "config, num_loops",
    [
        (CubeConfig(), NL),
        (CubeConfig(doppler_fftshift=False, angle_fftshift=False), NL),
        (CubeConfig(range_bins=64, angle_bins=48), NL),
        (
            CubeConfig(
                range_window="hann", doppler_window="hamming", angle_window="hann", angle_bins=199
            ),
            NL,
        ),
        (CubeConfig(angle_bins=3), 15),  # odd sizes: the roll path of fftshift
    ],
    ids=["paper", "no-shift", "reduced", "windows-zero-pad-odd", "odd-sizes"],
)
def test_jax_cube_equals_numpy_reference(rng, config, num_loops):
    calib = random_calib(rng, waveform=ti_cascade_waveform(num_chirps_per_frame=num_loops))
    prep = prepare_cube(calib, config)
    raw = rng.integers(-4000, 4000, size=(2, NTX, NRX, num_loops, NS, 2), dtype=np.int16)
    got = np.asarray(adc_to_cube(raw, prep, config))
    want = adc_to_cube_numpy(raw, prep, config)
    assert got.shape == want.shape and got.dtype == want.dtype == np.complex64
    assert np.abs(got - want).max() <= 2e-6 * np.abs(want).max()


def test_coupling_subtraction_removes_injected_signature(rng):
    target = point_target_frame(5.0, 1.0, unit(15, 0))
    # Static TX-to-RX leakage: a few near-range tones per channel, 10x the target, the same in
    # every chirp.
    n = np.arange(NS)
    amps = 10 * (rng.normal(size=(NTX, NRX, 4)) + 1j * rng.normal(size=(NTX, NRX, 4)))
    leak = sum(amps[:, :, i, None] * np.exp(2j * np.pi * (i + 0.3) * n / NS) for i in range(4))
    signature = np.fft.fft(periodic_blackman(NS) * leak, axis=-1)  # windowed range FFT units
    contaminated = (target + leak[:, :, None, :]).astype(np.complex64)[None]

    config = CubeConfig()
    no_coupling = prepare_cube(ti_cascade_calib(), config)
    with_coupling = prepare_cube(ti_cascade_calib(coupling=signature), config)
    clean_cube = np.asarray(adc_to_cube(target.astype(np.complex64)[None], no_coupling, config))
    raw_cube = np.asarray(adc_to_cube(contaminated, no_coupling, config))
    fixed_cube = np.asarray(adc_to_cube(contaminated, with_coupling, config))
    assert np.abs(fixed_cube - clean_cube).max() <= 1e-5 * np.abs(raw_cube).max()

    # The leakage sits at near range, zero Doppler; the target (5 m, 1 m/s) does not.
    def near_static_energy(cube):
        return (np.abs(cube[0, :8, NL // 2]) ** 2).sum()

    assert near_static_energy(raw_cube) > 1e3 * np.abs(clean_cube).max() ** 2
    assert near_static_energy(fixed_cube) < 1e-9 * near_static_energy(raw_cube)  # > 90 dB down
    # The signature is what the range profiles of a leakage-only recording average to.
    profiles = np.asarray(
        adc_to_range_profiles(
            np.broadcast_to(leak[:, :, None, :], FRAME_SHAPE).astype(np.complex64)[None],
            no_coupling,
            config,
        )
    )[0]
    np.testing.assert_allclose(
        profiles.mean(axis=2), signature, atol=1e-5 * np.abs(signature).max()
    )


def test_batched_equals_per_frame_and_input_kinds_agree(rng):
    config = CubeConfig(range_bins=96)
    calib = random_calib(rng)
    prep = prepare_cube(calib, config)
    raw = rng.integers(-3000, 3000, size=(3,) + FRAME_SHAPE + (2,), dtype=np.int16)
    batched = np.asarray(adc_to_cube(raw, prep, config))
    single = np.stack([np.asarray(adc_to_cube(raw[i : i + 1], prep, config))[0] for i in range(3)])
    scale = np.abs(single).max()
    assert np.abs(batched - single).max() <= 1e-6 * scale
    for steps in (2, 3):  # the compiled loop's chunking does not change the result
        chunked = np.asarray(adc_to_cube(raw, prep, config, frames_per_step=steps))
        assert np.abs(chunked - single).max() <= 1e-6 * scale
    as_complex = (raw[..., 0] + 1j * raw[..., 1]).astype(np.complex64)
    from_complex = np.asarray(adc_to_cube(as_complex, prep, config))
    assert np.abs(from_complex - batched).max() <= 1e-6 * scale


def test_bad_input_is_rejected_with_expected_and_found():
    calib = ti_cascade_calib()
    config = CubeConfig()
    prep = prepare_cube(calib, config)
    frame = np.zeros(FRAME_SHAPE + (2,), np.int16)
    with pytest.raises(ValueError, match=r"expected shape \('B', 12, 16, 16, 256, 2\).*found"):
        adc_to_cube(frame, prep, config)  # no batch axis
    with pytest.raises(ValueError, match=r"found \(1, 12, 16, 8, 256, 2\)"):
        adc_to_cube(np.zeros((1, 12, 16, 8, 256, 2), np.int16), prep, config)
    with pytest.raises(ValueError, match="found dtype float64"):
        adc_to_cube_numpy(np.zeros((1,) + FRAME_SHAPE), prep, config)
    with pytest.raises(ValueError, match="range_window: expected one of"):
        CubeConfig(range_window="kaiser")
    with pytest.raises(ValueError, match="range_bins: at most 256"):
        prepare_cube(calib, CubeConfig(range_bins=300))
    with pytest.raises(ValueError, match="angle_bins: below 192 channels it must divide 192"):
        prepare_cube(calib, CubeConfig(angle_bins=50))
    with pytest.raises(ValueError, match="angle_bins: expected a positive int"):
        CubeConfig(angle_bins=0)
