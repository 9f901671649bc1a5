"""`input_phase="relative"` (`nn.complex_ops.relative_phase`): each range group's beam groups
referenced to its azimuth row. Blind to a cell's common (range) phase, as "drop" is; not blind
to the phase differences between the row and the elevation beams, which carry a scatterer's
elevation inside a beam (checked against the array's geometry); refused where the channels
are not beam groups."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from test_radar_beams import (
    CPU,
    GROUPS,
    cube_of,
    direction,
    scatterer_frame,
    split_groups,
)

from egovel_jax.inference import CONFIGS
from egovel_jax.nn import CVRDCNet, ModelConfig
from egovel_jax.nn.complex_ops import relative_phase
from egovel_jax.radar import (
    CubeConfig,
    ti_cascade_antenna,
    ti_cascade_waveform,
    velocity_axis,
    virtual_array_positions,
)
from egovel_jax.radar.beams import azimuth_grid, elevation_grid

G = 4
TINY = ModelConfig(
    name="tiny", range_bins=2 * G, doppler_bins=8, angle_bins=8, block_channels=3,
    extractor_channels=4, head_channels=2, spatial_kernel=(3, 3), dropout_rate=0.0,
    input_phase="relative", beam_groups=G,
)  # fmt: skip


def crandn(rng, shape):
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)


def common_phase(rng, cube, groups):
    """One random phase per (frame, range group, Doppler, angle) cell, the same on its groups."""
    b, c, d, a = cube.shape
    phi = rng.uniform(0, 2 * np.pi, (b, c // groups, 1, d, a))
    rot = np.broadcast_to(np.exp(1j * phi), (b, c // groups, groups, d, a)).reshape(cube.shape)
    return (cube * rot).astype(np.complex64)


def test_relative_phase_closed_form(rng):
    cube = crandn(rng, (2, 3 * G, 4, 5))
    out = np.asarray(relative_phase(jnp.asarray(cube), G))
    x = cube.reshape(2, 3, G, 4, 5).astype(np.complex128)
    ref = x[:, :, :1]
    expected = (x * np.conj(ref) / np.abs(ref)).reshape(cube.shape)
    np.testing.assert_allclose(out, expected, rtol=2e-6, atol=2e-6)
    # The row becomes its magnitude; the elevation beams keep theirs.
    grouped = out.reshape(2, 3, G, 4, 5)
    np.testing.assert_allclose(grouped[:, :, 0].imag, 0.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(grouped), np.abs(x), rtol=1e-5)
    # A zero reference (padding) passes its groups unchanged, without NaN.
    cube[0, :G, 0, 0] = 0.0
    cube[0, 1:G, 0, 0] = 1.0 + 2.0j
    out = np.asarray(relative_phase(jnp.asarray(cube), G))
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[0, :G, 0, 0], cube[0, :G, 0, 0])
    with pytest.raises(ValueError, match="groups of 4"):
        relative_phase(jnp.asarray(cube[:, :-1]), G)


def test_model_is_blind_to_the_common_phase_and_reads_the_phase_differences(rng):
    cube = crandn(rng, (2, 2 * G, 8, 8))
    common = common_phase(rng, cube, G)
    # Rotate the elevation beams only: the row's phase stays, the differences change.
    differences = cube.copy().reshape(2, 2, G, 8, 8)
    differences[:, :, 1:] *= np.exp(1j * rng.uniform(0, 2 * np.pi, differences[:, :, 1:].shape))
    differences = differences.reshape(cube.shape).astype(np.complex64)
    change = {}
    for phase in ("relative", "drop", "keep"):
        model = CVRDCNet(dataclasses.replace(TINY, input_phase=phase), seed=0)
        a, b, c = (np.asarray(model(jnp.asarray(x), train=False)[0])
                   for x in (cube, common, differences))  # fmt: skip
        scale = np.max(np.abs(a))
        change[phase] = (np.max(np.abs(a - b)) / scale, np.max(np.abs(a - c)) / scale)
    assert change["relative"][0] < 1e-5  # blind to the range phase, as "drop" is
    assert change["relative"][1] > 1e-2  # but not to the elevation phase, as "drop" is
    assert change["drop"][1] < 1e-5
    assert change["keep"][0] > 1e-2


def test_elevation_phase_difference_follows_the_elevated_rows_phase_centre():
    """A scatterer moved in elevation inside an elevation beam: its magnitudes hardly change,
    but the phase difference to the row turns at (2 pi / lambda) z_c per unit u_z, z_c the
    height of the elevation beams' phase centre, the mean height of the elevated TX rows'
    virtual elements and of the 16 of the flat TX that partners them (the row is at z = 0)."""
    wf = ti_cascade_waveform()
    z = virtual_array_positions(ti_cascade_antenna())[:, 2]
    elevated = z[z > 1e-6]
    z_centre = elevated.sum() / (elevated.size + 16)
    k_az, d_true = 40, 11
    u_y = azimuth_grid(CPU.azimuth_beams, CPU.azimuth_extent)[k_az]
    v = velocity_axis(wf)[d_true]
    h = 0.01
    for beam, u_z in enumerate(elevation_grid(CPU.elevation_beams, CPU.elevation_extent)):
        phases, mags = [], []
        for du in (-h, h):
            cube = cube_of(scatterer_frame(7.3, v, direction(u_y, u_z + du)))
            rel = np.asarray(relative_phase(jnp.asarray(cube[None]), GROUPS))[0]
            rel = split_groups(rel)
            power = np.abs(split_groups(cube)[:, 0]) ** 2
            r_g, d, k = np.unravel_index(np.argmax(power), power.shape)
            assert (d, k) == (d_true, k_az)
            phases.append(np.angle(rel[r_g, 1 + beam, d, k]))
            mags.append(np.abs(rel[r_g, 1 + beam, d, k]))
        slope = np.angle(np.exp(1j * (phases[1] - phases[0]))) / (2 * h)
        expected = 2 * np.pi / wf.wavelength * z_centre
        assert abs(abs(slope) / expected - 1.0) < 0.05, (beam, slope, expected)
        # 2 h of u_z turns the phase by ~0.17 rad, and changes the magnitude by far less.
        assert abs(mags[1] / mags[0] - 1.0) < 0.05


def test_relative_phase_needs_the_beam_groups_of_the_cube():
    cpu = CONFIGS["cpu"]
    relative = dataclasses.replace(cpu.model, input_phase="relative")
    run = dataclasses.replace(cpu, model=relative)  # the CPU cube: 4 groups
    assert run.model.beam_groups == run.cube.beam_groups == 4
    with pytest.raises(ValueError, match="6 channels per range group"):
        dataclasses.replace(run, cube=dataclasses.replace(CPU, alias_hypotheses=(-1, -2)))
    with pytest.raises(ValueError, match="angle_mode 'channel_fft'"):
        dataclasses.replace(run, cube=CubeConfig.cpu_channel_fft())
    with pytest.raises(ValueError, match="augment_range_phase"):
        dataclasses.replace(run, train=dataclasses.replace(run.train, augment_range_phase=True))
    with pytest.raises(ValueError, match="beam_groups must be >= 1"):
        ModelConfig(name="bad", beam_groups=0)
