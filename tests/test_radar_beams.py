"""The beam input (`CubeConfig.cpu()`, `egovel_jax.radar.beams`): single scatterers land on
their true range group, Doppler bin, azimuth beam and elevation beam, with concentrated energy;
the board's array signs are undone; the JAX cube equals the NumPy reference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from egovel_jax.coloradar.types import SPEED_OF_LIGHT, RadarConventions
from egovel_jax.radar import (
    CubeConfig,
    adc_to_cube,
    adc_to_cube_numpy,
    prepare_cube,
    range_axis,
    tdm_doppler_phase,
    ti_cascade_antenna,
    ti_cascade_calib,
    ti_cascade_waveform,
    velocity_axis,
    virtual_array_positions,
)
from egovel_jax.radar.beams import azimuth_grid, beam_weights, elevation_grid

NTX, NRX, NL, NS = 12, 16, 16, 256
CPU = CubeConfig.cpu()
GROUPS = CPU.beam_groups


DEFAULT_CONVENTIONS = RadarConventions()


def scatterer_frame(r0, v, u, conventions=DEFAULT_CONVENTIONS):
    """One scatterer in the documented signal model (docs/conventions.md), independent of the
    cube code: TX m of loop l fires at (l * 12 + m) Tc; array phase with the board's signs."""
    wf, ant = ti_cascade_waveform(), ti_cascade_antenna()
    lam = SPEED_OF_LIGHT / wf.start_frequency
    pos = virtual_array_positions(ant).reshape(NTX, NRX, 3)
    u = np.asarray(u, np.float64)
    signed = np.array([0.0, conventions.array_phase_sign * u[1],
                       conventions.array_phase_sign_elevation * u[2]])  # fmt: skip
    array_phase = 2 * np.pi / lam * (pos @ signed)
    m = np.arange(NTX)[:, None, None, None]
    loop = np.arange(NL)[None, None, :, None]
    t_fast = np.arange(NS)[None, None, None, :] / wf.adc_sample_frequency
    tau = 2.0 * (r0 + v * (loop * NTX + m) * wf.chirp_period) / SPEED_OF_LIGHT
    phase = (
        2 * np.pi * wf.frequency_slope * tau * t_fast
        + 2 * np.pi * wf.start_frequency * tau
        + array_phase[:, :, None, None]
    )
    return np.exp(1j * phase).astype(np.complex64)


def direction(u_y, u_z):
    return np.array([np.sqrt(1 - u_y**2 - u_z**2), u_y, u_z])


def cube_of(frame, config=CPU, calib=None):
    calib = ti_cascade_calib() if calib is None else calib
    prep = prepare_cube(calib, config)
    return np.asarray(adc_to_cube(frame[None], prep, config))[0]


def split_groups(cube):
    """(R * G, D, A) -> (R, G, D, A)."""
    return cube.reshape(-1, GROUPS, *cube.shape[1:])


@pytest.mark.parametrize("k_az, e_el", [(40, 2), (12, 0), (32, 1)])
def test_scatterer_peaks_at_its_range_doppler_azimuth_and_elevation(k_az, e_el):
    wf = ti_cascade_waveform()
    u_y = azimuth_grid(CPU.azimuth_beams, CPU.azimuth_extent)[k_az]
    u_z = elevation_grid(CPU.elevation_beams, CPU.elevation_extent)[e_el]
    d_true = 11
    v = velocity_axis(wf)[d_true]  # a bin-centre radial velocity
    r0 = 7.3
    cube = split_groups(cube_of(scatterer_frame(r0, v, direction(u_y, u_z))))
    power = np.abs(cube) ** 2
    r_g, d, k = np.unravel_index(np.argmax(power[:, 0]), power[:, 0].shape)
    assert (r_g, d, k) == (int(np.argmin(np.abs(range_axis(wf) - r0))) // 8, d_true, k_az)
    # The elevation beams at that cell: the strongest is the scatterer's elevation.
    assert int(np.argmax(power[r_g, 1:, d, k])) == e_el
    # Energy concentration over azimuth in the row (group 0): the 3 strongest beams of the
    # scatterer's range-Doppler cell hold most of it (Hann over the 86-element row).
    row = np.sort(power[r_g, 0, d])[::-1]
    assert row[:3].sum() / row.sum() > 0.85


def test_beams_concentrate_energy_where_the_folded_channel_fft_does_not():
    """Why the CPU input changed: for one plane wave, the 48-bin channel FFT (every 4th bin of
    an FFT over tx-major channels) spreads the energy; the azimuth beams do not."""
    wf = ti_cascade_waveform()
    fractions = {}
    for name, config in (("beams", CPU), ("channel_fft", CubeConfig.cpu_channel_fft())):
        tops = []
        for u_y in (-0.41, 0.07, 0.33):
            frame = scatterer_frame(3.1, velocity_axis(wf)[9], direction(u_y, 0.0))
            cube = cube_of(frame, config)
            if name == "beams":
                cube = split_groups(cube)[:, 0]
            power = np.abs(cube) ** 2
            r, d, _ = np.unravel_index(np.argmax(power), power.shape)
            line = np.sort(power[r, d])[::-1]
            tops.append(line[:3].sum() / line.sum())
        fractions[name] = min(tops)
    assert fractions["beams"] > 0.85
    assert fractions["channel_fft"] < 0.7


def test_unit_gain_on_beam_centres_with_tdm_phase_compensated():
    """`beam_weights` against the plane-wave snapshot it should match: a unit snapshot at a beam
    centre, carrying the TDM phase of the bin's velocity, gives exactly 1 in that beam."""
    calib = ti_cascade_calib()
    wf = calib.waveform
    w = beam_weights(calib, CPU.azimuth_beams, CPU.elevation_beams, CPU.azimuth_extent,
                     CPU.elevation_extent, True)  # fmt: skip
    pos = virtual_array_positions(calib.antenna)
    u_ys = azimuth_grid(CPU.azimuth_beams, CPU.azimuth_extent)
    u_zs = elevation_grid(CPU.elevation_beams, CPU.elevation_extent)
    for d, k, g in ((3, 5, 0), (11, 40, 1), (8, 63, 3)):
        u = direction(u_ys[k], 0.0 if g == 0 else u_zs[g - 1])
        tdm = np.repeat(tdm_doppler_phase(wf, velocity_axis(wf)[d]), NRX)
        snapshot = np.exp(1j * (2 * np.pi / wf.wavelength * (pos @ u) + tdm))
        # Unit gain; the phase is the plane wave's at the group's centroid.
        assert abs(abs(snapshot @ w[d, :, g * CPU.azimuth_beams + k]) - 1.0) < 1e-9


@pytest.mark.parametrize("signs", [(-1, 1), (1, -1), (-1, -1)])
def test_a_board_with_mirrored_array_phase_points_its_beams_the_right_way(signs):
    """The steering uses the board's signs, so the beams of a mirrored board point where the
    default board's do. In the azimuth row (group 0, symmetric) every beam of the scatterer's
    Doppler bin has the same magnitude (|sum w e^{+j a}| = |sum w e^{-j a}| for a real,
    symmetric taper); the sparse 2-D elevation array is not symmetric, so there only the peak
    is compared. Outside the scatterer's Doppler bin the residual TDM phase (per TX, not
    mirrored) breaks the symmetry, so only its bin is compared."""
    conventions = RadarConventions(array_phase_sign=signs[0], array_phase_sign_elevation=signs[1])
    u_y = azimuth_grid(CPU.azimuth_beams, CPU.azimuth_extent)[44]
    u_z = elevation_grid(CPU.elevation_beams, CPU.elevation_extent)[2]
    u = direction(u_y, u_z)
    wf = ti_cascade_waveform()
    d = 5
    v = velocity_axis(wf)[d]
    board = dataclasses.replace(ti_cascade_calib(), conventions=conventions)
    default = split_groups(cube_of(scatterer_frame(4.4, v, u)))[:, :, d]
    mirrored = split_groups(cube_of(scatterer_frame(4.4, v, u, conventions), calib=board))[:, :, d]
    peak = np.abs(default).max()
    np.testing.assert_allclose(np.abs(mirrored[:, 0]), np.abs(default[:, 0]), atol=1e-3 * peak)
    r = int(np.argmax(np.abs(default[:, 0]).max(axis=-1)))
    assert int(np.argmax(np.abs(mirrored[r, 0]))) == 44
    cell = np.abs(mirrored[r, 1:, 44])
    assert int(np.argmax(cell)) == 2
    # Read as a default board, the same data points elsewhere.
    wrong = split_groups(cube_of(scatterer_frame(4.4, v, u, conventions)))[:, :, d]
    if signs[0] == -1:
        assert int(np.argmax(np.abs(wrong[r, 0]))) == CPU.azimuth_beams - 44
    else:
        assert int(np.argmax(np.abs(wrong[r, 1:, 44]))) == 0


def test_range_groups_add_a_tone_in_phase():
    """A tone in the middle of a group keeps its energy: the coherent group sum is at least the
    strongest single bin of the full-resolution spectrum (the window's alternating sign removed;
    without it, adjacent bins cancel)."""
    wf = ti_cascade_waveform()
    r0 = range_axis(wf)[84] + 0.3 * wf.range_resolution  # bins 80..87 form group 10
    frame = scatterer_frame(r0, 0.0, direction(0.0, 0.0))
    fine = cube_of(frame, dataclasses.replace(CPU, range_decimation=1))
    grouped = cube_of(frame)
    fine_peak = np.abs(split_groups(fine)[:, 0]).max()
    g = split_groups(grouped)[:, 0]
    assert int(np.argmax(np.abs(g).max(axis=(1, 2)))) == 10
    assert np.abs(g).max() > 1.5 * fine_peak


def test_jax_beam_cube_equals_numpy_reference_on_int16(rng):
    calib = ti_cascade_calib(
        phase_calibration=np.exp(1j * rng.uniform(0, 2 * np.pi, (NTX, NRX))),
        frequency_calibration=rng.normal(0.0, 0.3, (NTX, NRX)),
        coupling=rng.normal(size=(NTX, NRX, NS)) + 1j * rng.normal(size=(NTX, NRX, NS)),
    )
    adc = rng.integers(-800, 800, (2, NTX, NRX, NL, NS, 2)).astype(np.int16)
    prep = prepare_cube(calib, CPU)
    got = np.asarray(adc_to_cube(adc, prep, CPU))
    want = adc_to_cube_numpy(adc, prep, CPU)
    assert got.shape == (2, 32 * GROUPS, NL, CPU.azimuth_beams)
    np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max())


def test_bad_beam_config_is_refused():
    with pytest.raises(ValueError, match="angle_mode"):
        CubeConfig(angle_mode="fft")
    with pytest.raises(ValueError, match="range_decimation"):
        prepare_cube(ti_cascade_calib(), CubeConfig(range_decimation=3, angle_mode="beams"))
    with pytest.raises(ValueError, match="azimuth_extent"):
        CubeConfig(angle_mode="beams", azimuth_extent=1.5)


ALIAS = dataclasses.replace(CPU, alias_hypotheses=(-1, -2, 1))


@pytest.mark.parametrize("wraps", [0, -1, -2, 1])
def test_an_aliased_scatterer_is_sharp_on_its_azimuth_in_its_hypothesis_row(wraps):
    """A scatterer whose radial velocity wrapped n times: the plain azimuth row (compensated
    with the aliased bin velocity) moves its peak off its beam (2 beams for one wrap) and
    spreads it (the residual 2 pi n m / 12 over TX slots); the row of hypothesis n has it on
    its true beam with the energy of an unwrapped one. The extra rows follow the elevation
    beams, so groups 0..3 are the default input's."""
    wf = ti_cascade_waveform()
    vax = velocity_axis(wf)
    span = (vax[1] - vax[0]) * vax.size  # the unambiguous interval, 3.99 m/s
    k_true = 20
    u_y = azimuth_grid(ALIAS.azimuth_beams, ALIAS.azimuth_extent)[k_true]
    frame = scatterer_frame(7.3, vax[8] + 0.3 * (vax[1] - vax[0]) + wraps * span,
                            direction(u_y, 0.0))  # fmt: skip
    cube = cube_of(frame, ALIAS).reshape(-1, ALIAS.beam_groups, NL, ALIAS.azimuth_beams)
    np.testing.assert_allclose(cube[:, :GROUPS], split_groups(cube_of(frame)), rtol=1e-4,
                               atol=1e-4 * np.abs(cube).max())  # fmt: skip
    power = np.abs(cube) ** 2
    r, d, _ = np.unravel_index(np.argmax(power[:, 0]), power[:, 0].shape)
    row_of = {0: 0, **{n: GROUPS + h for h, n in enumerate(ALIAS.alias_hypotheses)}}

    def peak_and_top3(group):
        line = power[r, group, d]
        return int(np.argmax(line)), np.sort(line)[::-1][:3].sum() / line.sum()

    beam, top3 = peak_and_top3(row_of[wraps])
    assert beam == k_true and top3 > 0.95
    if wraps:
        plain_beam, plain_top3 = peak_and_top3(0)
        assert plain_beam != k_true and plain_top3 < 0.8
        if abs(wraps) == 1:
            assert plain_beam == k_true - 2 * wraps


def test_alias_hypotheses_are_checked_and_survive_json():
    assert ALIAS.beam_groups == 1 + CPU.elevation_beams + 3
    assert CubeConfig(angle_mode="beams", alias_hypotheses=[-1, -2]).alias_hypotheses == (-1, -2)
    hash(CubeConfig(angle_mode="beams", alias_hypotheses=[-1]))  # static under jit
    for bad in ((0,), (-1, -1), (1.5,), "12"):
        with pytest.raises(ValueError, match="alias_hypotheses"):
            CubeConfig(angle_mode="beams", alias_hypotheses=bad)
    with pytest.raises(ValueError, match="alias_hypotheses: needs angle_mode 'beams'"):
        CubeConfig(alias_hypotheses=(-1,))
