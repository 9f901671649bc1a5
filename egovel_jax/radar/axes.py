"""Physical meaning of the cube's bins and the virtual array (docs/design.md §3 and §4).

Signal convention (docs/design.md §3): a scatterer at range r along unit direction u (sensor
frame: x boresight, y left, z up) gives on virtual element (tx m, rx q) in loop l at ADC sample n

    a * exp(+j (2 pi S tau n / fs + 2 pi f0 tau + (2 pi / lambda) (u_y y_mq + u_z z_mq))),

tau = 2 r / c, lambda = c / f0, r taken at the chirp's start time (l * num_tx + m) * Tc.
The cube's FFTs are forward transforms, X[k] = sum_n x[n] exp(-j 2 pi k n / N), so:

- range: the beat tone S tau sits at FFT bin k = 2 S r N / (c fs), i.e. r_k = k * c fs / (2 S N);
- Doppler: with r = r0 + v t, the phase 2 pi f0 tau advances by 4 pi v T_loop / lambda per loop,
  so a *receding* target (v > 0, range growing) lands on a *positive* Doppler frequency
  (bin k in 1 .. L/2 - 1 unshifted, above the centre bin L/2 with fftshift) and
  v_k = f_k * lambda / (2 T_loop), f_k the FFT frequency in cycles per loop. Radial speeds beyond
  +-lambda / (4 T_loop) alias;
- TDM-MIMO: TX m fires m * Tc after TX 0 in the same loop, so a target with radial velocity v
  adds a phase 4 pi v m Tc / lambda to every channel of TX m (`tdm_doppler_phase`); the cube does
  not remove it (the network sees the raw phases), a direction-of-arrival estimator must.
"""

from __future__ import annotations

import numpy as np

from ..coloradar.types import AntennaConfig, Waveform


def virtual_array_positions(antenna: AntennaConfig) -> np.ndarray:
    """Virtual-element positions in the sensor frame (m), tx-major: channel c = tx * num_rx + rx.

    `y = (az_tx + az_rx) * d`, `z = (el_tx + el_rx) * d`, `x = 0`, with d half a wavelength at
    the antenna's design frequency (docs/design.md §3). The array phase of channel c for a plane
    wave from unit direction u is then `(2 pi / lambda) * (positions[c] @ u)`.

    Returns:
        (num_tx * num_rx, 3) float64.
    """
    az_el = antenna.virtual_positions().astype(np.float64)  # (V, 2) half-wavelengths
    d = antenna.element_spacing
    out = np.zeros((az_el.shape[0], 3), np.float64)
    out[:, 1] = az_el[:, 0] * d
    out[:, 2] = az_el[:, 1] * d
    return out


def azimuth_row_indices(antenna: AntennaConfig, elevation: int = 0) -> np.ndarray:
    """One virtual channel per distinct azimuth position in the row at `elevation`.

    Channels are tx-major (c = tx * num_rx + rx). Where several (tx, rx) pairs share a position,
    the lowest channel index is kept (the earliest TX slot in the loop, so the least TDM phase to
    compensate). Sorted by increasing azimuth position (increasing y, i.e. towards the left).

    For the TI cascade layout at elevation 0 this is the 86-element uniform half-wavelength row
    (azimuth positions 0 .. 85) used for azimuth estimation; elevations 1, 4 and 6 are the rows
    of TX 2, 1 and 0 (16 elements each) that give elevation.

    Args:
        antenna: the antenna configuration.
        elevation: the row's elevation position in half-wavelengths.

    Returns:
        (n,) int64 channel indices.

    Raises:
        ValueError: no virtual element lies at that elevation.
    """
    pos = antenna.virtual_positions()
    idx = np.flatnonzero(pos[:, 1] == elevation)
    if idx.size == 0:
        found = sorted(set(pos[:, 1].tolist()))
        raise ValueError(f"elevation {elevation}: no virtual element there; rows exist at {found}")
    # np.unique returns the first occurrence of each value in `pos[idx, 0]`; idx is ascending,
    # so that is the lowest channel index, and the result is sorted by azimuth.
    _, first = np.unique(pos[idx, 0], return_index=True)
    return idx[first].astype(np.int64)


def range_axis(waveform: Waveform, num_bins: int | None = None) -> np.ndarray:
    """Range (m) of each range bin: `r_k = k * c fs / (2 S N)`, k = 0 .. num_bins - 1.

    The range FFT has N = num_adc_samples_per_chirp points; a cube reduced to its first
    `num_bins` range bins keeps the same bin width.
    """
    n = waveform.num_adc_samples_per_chirp if num_bins is None else int(num_bins)
    if not 0 < n <= waveform.num_adc_samples_per_chirp:
        raise ValueError(
            f"num_bins: expected 1 .. {waveform.num_adc_samples_per_chirp}, found {num_bins}"
        )
    return np.arange(n, dtype=np.float64) * waveform.range_resolution


def velocity_axis(
    waveform: Waveform,
    doppler_bins: int | None = None,
    fftshift: bool = True,
    doppler_sign: int = 1,
) -> np.ndarray:
    """Radial velocity (m/s) of each Doppler bin; receding (range growing) is positive.

    `v_k = f_k * lambda_D / (2 T_loop)` (lambda_D: `Waveform.doppler_wavelength_for` the board's
    `doppler_sign`; the axis of a doppler_sign -1 board read mirrored), with f_k =
    `numpy.fft.fftfreq(L)` in cycles per loop
    (fftshifted when `fftshift`), L = doppler_bins (default: the loops per frame). Under the
    signal convention of docs/design.md §3 and a forward FFT, positive f_k is a receding target;
    with fftshift the centre bin L // 2 is zero velocity. True speeds outside [-lambda / (4 T_loop),
    lambda / (4 T_loop)) appear wrapped into this axis.
    """
    n = waveform.num_chirps_per_frame if doppler_bins is None else int(doppler_bins)
    if n <= 0:
        raise ValueError(f"doppler_bins: expected > 0, found {doppler_bins}")
    f = np.fft.fftfreq(n)
    if fftshift:
        f = np.fft.fftshift(f)
    return f * waveform.doppler_wavelength_for(doppler_sign) / (2.0 * waveform.loop_period)


def angle_axis(num_bins: int, fftshift: bool = True) -> np.ndarray:
    """Spatial frequency (cycles per channel index) of each bin of the FFT over channels.

    The cube's "angle" axis is an FFT over the virtual channels in tx-major order
    (c = tx * 16 + rx, 192 for the cascade), as in the paper's Fig. 1. A sequence with a phase
    step of 2 pi f per channel index peaks at the bin whose value here is f. Because the tx-major
    channel order is not a uniform line of elements (the RX of the four chips sit at azimuth
    11-14, 50-53, 46-49, 0-3 and the TX also differ in elevation), a plane wave does not produce a
    linear phase in c, so a bin is not one direction: it is a fixed unitary mixing of the
    channels that the network learns to read. (Only for a uniform half-wavelength line would
    f = sin(theta) / 2.) Directions come from `virtual_array_positions`, e.g. the uniform
    86-element row of `azimuth_row_indices`.

    With a reduced FFT (N dividing the channel count, see `CubeConfig.angle_bins`) bin k' holds
    the full FFT's bin k' * 192 / N, so the same formula `numpy.fft.fftfreq(N)` applies.
    """
    if num_bins <= 0:
        raise ValueError(f"num_bins: expected > 0, found {num_bins}")
    f = np.fft.fftfreq(int(num_bins))
    return np.fft.fftshift(f) if fftshift else f


def tdm_doppler_phase(waveform: Waveform, radial_velocity, doppler_sign: int = 1) -> np.ndarray:
    """Phase (rad) a target of radial velocity v adds to TX slot m: `4 pi v m Tc / lambda_D`
    (lambda_D of `Waveform.doppler_wavelength_for(doppler_sign)`; the phase's own sign is the
    caller's, as the board measures it with s_d).

    TX m fires m * Tc after TX 0 within a loop (docs/design.md §3), and the range grows by v m Tc
    in that time. Multiply channel (m, rx) by `exp(-1j * phase[..., m])` to compensate before a
    direction-of-arrival estimate. v can be an array; the TX axis is appended last.

    The velocity read from a Doppler bin is only known modulo lambda / (2 T_loop); compensating
    with an aliased v leaves a residual phase 2 pi m k / num_tx (k the unknown wrap count), a
    linear phase over TX slots that a DoA search must resolve or test.

    Returns:
        (..., num_tx) float64.
    """
    v = np.asarray(radial_velocity, dtype=np.float64)
    m = np.arange(waveform.num_tx, dtype=np.float64)
    lam = waveform.doppler_wavelength_for(doppler_sign)
    return 4.0 * np.pi * v[..., None] * m * waveform.chirp_period / lam
