"""Beam-space input: range groups x (Doppler, azimuth beam) maps per elevation group.

The paper's cube (Fig. 1) takes an FFT over the 192 virtual channels in tx-major order. That
index is not an aperture (the cascade's RX of the four chips sit at azimuth 11-14, 50-53, 46-49,
0-3 and the TX rows differ in elevation), so a plane wave spreads over the whole channel axis,
and a CPU-sized input that keeps every 4th of those bins mixes the array away. The beam input
keeps what the velocity needs, at about the same number of cells:

- **range groups**: `range_decimation` adjacent range bins summed coherently, after removing the
  alternating sign the range window's centre puts between adjacent bins of one tone
  (`exp(+j pi k (N - 1) / N)`, `range_group_phase`): a tone's bins then add in phase, and the
  whole range is kept at a coarser bin width (256 / 8 -> 32 groups of 0.47 m up to 15 m);
- **TDM-MIMO phase compensated** per Doppler bin: TX slot m of a target at the bin's radial
  velocity v_d carries `4 pi v_d m Tc / lambda_D` (`axes.tdm_doppler_phase`), removed before the
  beams are formed. A target whose speed aliased k times keeps `2 pi k m / M` across TX slots,
  which smears and shifts its beams: the alias cue is exposed, not lost. Measured on one
  scatterer (`tests/test_radar_beams.py`): one wrap moves its azimuth peak by 2 beams (0.05 in
  u_y) and leaves 71 % of its energy in the 3 strongest, two wraps 42 %. A platform at 5 m/s
  wraps once (the cascade's interval is 3.99 m/s), which at that speed reads as about
  0.25 m/s of lateral velocity;
- **alias-hypothesis rows** (groups 1 + E .., `CubeConfig.alias_hypotheses`, none by default):
  the azimuth row again, compensated as if the radial velocity had wrapped n times
  (`v_d + n V_u`, V_u = lambda_D / (2 T_loop)). A scatterer that wrapped n times is sharp and
  on its true azimuth in the row of hypothesis n;
- **azimuth beams** (group 0): all 144 channels of the elevation-0 row (86 distinct positions,
  the uniform half-wavelength row; channels sharing a position are averaged), Hann taper over the
  positions, steered to `azimuth_beams` direction cosines u_y uniform on
  [-azimuth_extent, azimuth_extent). Unit gain for a plane wave on a beam centre;
- **elevation beams** (groups 1..E): the three elevated TX rows (elevation 1, 4, 6 half
  wavelengths) and the elevation-0 row of the TX nearest them in azimuth (the same 16-RX
  pattern), a 64-element 2-D beamformer steered to each (u_y of the azimuth beam, u_z of the
  elevation beam), u_z uniform on [-elevation_extent, elevation_extent] (E = 1: u_z = 0). Unit
  gain on a beam centre. Their azimuth pattern is the sparse 16-RX one (high sidelobes); group 0
  carries the clean azimuth, groups 1..E the elevation;
- **board conventions undone**: the steering phase uses the board's array-phase signs
  (`RadarConventions.array_phase_sign`, `array_phase_sign_elevation`), so a beam points at the
  same physical direction on every board (the channel-FFT cube cannot undo them).

Steering: a plane wave from unit direction u gives channel c the phase
`(2 pi / lambda)(s_az u_y y_c + s_el u_z z_c)` (docs/conventions.md); beam (g, k) sums
`w_c exp(-j (2 pi / lambda)(s_az u_y,k (y_c - y_g) + s_el u_z,g (z_c - z_g))) x_c`, w the
group's taper normalised to sum 1 and (y_g, z_g) its weighted centroid. lambda is the
waveform's start-frequency wavelength, the positions those of
`axes.virtual_array_positions`.
"""

from __future__ import annotations

import numpy as np

from ..coloradar.types import Calib
from .axes import tdm_doppler_phase, velocity_axis, virtual_array_positions


def range_group_phase(num_samples: int, num_bins: int) -> np.ndarray:
    """(num_bins,) `exp(+j pi k (N - 1) / N)`: aligns the phase of a tone's adjacent bins.

    A tone at bin p through a length-N window w[n] (symmetric about (N - 1) / 2 up to the
    periodic form's one sample) has spectrum `W(k - p) exp(-j pi (k - p)(N - 1) / N)` with W
    real near its main lobe; multiplied by this factor the bins around p share one phase.
    """
    k = np.arange(num_bins, dtype=np.float64)
    return np.exp(1j * np.pi * k * (num_samples - 1) / num_samples)


def azimuth_grid(num_beams: int, extent: float) -> np.ndarray:
    """Direction cosines u_y of the azimuth beams: uniform on [-extent, extent), ascending."""
    return -extent + 2.0 * extent * np.arange(num_beams) / num_beams


def elevation_grid(num_beams: int, extent: float) -> np.ndarray:
    """Direction cosines u_z of the elevation beams: uniform on [-extent, extent]; 0 for one."""
    if num_beams == 1:
        return np.zeros(1)
    return np.linspace(-extent, extent, num_beams)


def _taper(n: int) -> np.ndarray:
    """Hann taper without zero end points (every element contributes)."""
    return np.hanning(n + 2)[1:-1]


def _row0_weights(pos_halfwl: np.ndarray) -> np.ndarray:
    """(V,) taper of the elevation-0 row: Hann over its distinct azimuth positions, shared by
    the channels at one position; zero elsewhere; sums to 1."""
    w = np.zeros(pos_halfwl.shape[0])
    row = np.flatnonzero(pos_halfwl[:, 1] == 0)
    positions, inverse, counts = np.unique(pos_halfwl[row, 0], return_inverse=True,
                                           return_counts=True)  # fmt: skip
    taper = _taper(positions.size)
    w[row] = taper[inverse] / counts[inverse]
    return w / w.sum()


def _elevation_weights(calib: Calib) -> np.ndarray:
    """(V,) uniform weights on the elevated TX rows and the elevation-0 TX nearest them in
    azimuth (each the same 16-RX pattern); sums to 1."""
    ant = calib.antenna
    tx = np.asarray(ant.tx_positions)
    elevated = np.flatnonzero(tx[:, 1] != 0)
    if elevated.size == 0:
        raise ValueError("elevation beams: the antenna has no elevated TX row")
    flat = np.flatnonzero(tx[:, 1] == 0)
    centre = tx[elevated, 0].mean()
    partner = flat[np.argmin(np.abs(tx[flat, 0] - centre))]
    use = np.concatenate([elevated, [partner]])
    w = np.zeros((ant.num_tx, ant.num_rx))
    w[use] = 1.0
    w = w.reshape(-1)
    return w / w.sum()


def beam_weights(
    calib: Calib,
    azimuth_beams: int,
    elevation_beams: int,
    azimuth_extent: float,
    elevation_extent: float,
    doppler_fftshift: bool,
    alias_hypotheses: tuple[int, ...] = (),
) -> np.ndarray:
    """(doppler_bins, V, (1 + E + H) * A) complex128: TDM compensation and beamforming in one.

    `out[d, c, g * A + k] = exp(-j phi_tdm(v_d + n_g V_u, m_c)) w_g[c]
    exp(-j (2 pi / lambda)(s_az u_y,k (y_c - y_g) + s_el u_z,g (z_c - z_g)))`, group g = 0 the
    azimuth row (u_z = 0), g = 1..E the elevation beams (n_g = 0), and g = 1 + E + h the
    azimuth row again, compensated as if the radial velocity had wrapped n_g =
    `alias_hypotheses[h]` times (module docstring). V_u = lambda_D / (2 T_loop) is the
    unambiguous Doppler interval.
    """
    wf, ant, conv = calib.waveform, calib.antenna, calib.conventions
    pos = virtual_array_positions(ant)  # (V, 3) m
    k_wave = 2.0 * np.pi / wf.wavelength
    u_y = azimuth_grid(azimuth_beams, azimuth_extent)
    u_z = elevation_grid(elevation_beams, elevation_extent)
    w_row = _row0_weights(ant.virtual_positions())
    w_el = _elevation_weights(calib)

    def steering(w, u_z_beam):
        # Phases referred to the weighted centroid: a symmetric row's beam pattern is then
        # real, so a scatterer's phase does not drift with its offset from the beam centre.
        centre = w @ pos
        y = conv.array_phase_sign * np.outer(pos[:, 1] - centre[1], u_y)  # (V, A)
        z = conv.array_phase_sign_elevation * (pos[:, 2] - centre[2]) * u_z_beam
        return w[:, None] * np.exp(-1j * k_wave * (y + z[:, None]))

    row = steering(w_row, 0.0)
    groups = [row] + [steering(w_el, u) for u in u_z] + [row] * len(alias_hypotheses)
    wraps = [0] * (1 + u_z.size) + [int(n) for n in alias_hypotheses]
    v_d = velocity_axis(wf, wf.num_chirps_per_frame, doppler_fftshift)
    span = wf.doppler_wavelength_for(1) / (2.0 * wf.loop_period)  # unambiguous interval V_u

    # (D, V) TDM compensation per wrap count, tx-major channels
    tdm = {n: np.exp(-1j * np.repeat(tdm_doppler_phase(wf, v_d + n * span), ant.num_rx, axis=1))
           for n in set(wraps)}  # fmt: skip
    return np.concatenate(
        [tdm[n][:, :, None] * g[None] for g, n in zip(groups, wraps, strict=True)], axis=2
    )
