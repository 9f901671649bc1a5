"""Classical detection: ADC frames -> CFAR point cloud with Doppler (docs/design.md §8, issue 6).

The front end of the `doppler_lsq` baseline (REVE-style). Per frame:

1. Calibrated channel-domain range-Doppler data `X[range, doppler, channel]` from
   `egovel_jax.radar.adc_to_range_doppler` (phase/frequency calibration, range window + FFT,
   coupling subtraction, Doppler window + FFT; docs/design.md §4 steps 1-6), 192 tx-major channels.
2. Non-coherent range-Doppler map `P[r, d] = sum_c |X[r, d, c]|^2`.
3. 2-D CFAR (cell averaging or ordered statistic) on P: cell under test (CUT) against the
   training cells of a rectangular ring (guard cells excluded), both axes circular (both are FFT
   axes; a target beyond the last range bin really does wrap around; with a truncated range
   axis, `CubeConfig.range_bins`, its two ends meet too). A CUT is detected when
   `P > alpha * Z`, Z the CA mean or the OS k-th smallest training value; alpha comes from the
   false-alarm rate (see `cfar_threshold_scale`). Optionally only local maxima (3 x 3) are kept
   ("peak grouping": a target's window mainlobe spans several cells).
4. The `max_points` strongest detections, fixed size so frames batch and jit (padding masked).
5. Peak interpolation: a parabola through log P at the peak and its two neighbours, per axis:
   `delta = (l - r) / (2 (l - 2 c + r))` (bins, clipped to +-1/2).
6. TDM-MIMO Doppler compensation (see `tdm_doppler_phase`): TX slot m fires m Tc after TX 0 in
   each loop, so a target of radial speed v adds `4 pi v m Tc / lambda` to every channel of TX
   m. It is removed with the interpolated Doppler velocity. The Doppler bin only gives v modulo
   `2 v_max = lambda / (2 T_loop)`; a wrap count k leaves a residual `2 pi m k / num_tx`. Wrap
   hypotheses |k| <= `max_doppler_wrap` are tested on the *redundant* virtual elements: the
   elevation-0 row has 144 channels on 86 positions, and two channels at the same position see
   the same array phase, so after correct compensation `x_a conj(x_b)` is real and positive for
   every such pair, whatever the scene holds in that cell; for wrap k the pair (TX m_a, m_b)
   carries `exp(j 2 pi (m_a - m_b) k / num_tx)`. The k maximising
   `Re sum_pairs x_a conj(x_b) exp(-j 2 pi (m_a - m_b) k / num_tx)` is applied. Pairs with
   `m_a - m_b = 1` exist in the TI layout, so k is identified modulo num_tx. The wrap is
   reported (`PointCloud.doppler_wrap`) but the radial velocity stays the folded one: the
   classical method sees folded speeds; unfolding is the caller's explicit choice.
7. Azimuth from the uniform 86-element row of unique azimuth positions at elevation 0
   (`azimuth_row_indices`): windowed, zero-padded FFT, parabolic interpolation of the log power
   peak. With phase `(2 pi / lambda) u_y p d` on element p, the peak spatial frequency f
   (cycles per element) gives `u_y = f lambda / d`.
8. Elevation: a 1-D beamformer in u_z over *all* virtual channels with the measured u_y
   removed, `B(u_z) = |sum_c x_c exp(-j (2 pi / lambda)(u_y y_c + u_z z_c))|^2` on a grid of
   u_z in [-1, 1], parabolic interpolation. For one scatterer in white noise this is the
   maximum-likelihood u_z given u_y; it uses the 144 elevation-0 channels as the phase
   reference for the 16-element rows at elevations 1, 4 and 6 (TX 2, 1, 0) and combines all
   three baselines. {0, 1, 4, 6} is a perfect Golomb ruler (every separation 1 .. 6 occurs
   once), so the pattern has no grating lobe, while the baseline of 1 alone would be
   unambiguous but six times less precise. (A phase difference between matched azimuth
   positions of one offset row is the special case that uses one baseline.)
9. `u_x = sqrt(1 - u_y^2 - u_z^2)` (the array cannot tell front from back; the front is
   assumed), position `r u`; a direction with `u_y^2 + u_z^2 > 1` is invalid.

Board conventions (`Calib.conventions`; docs/conventions.md): with s_az, s_el, s_d the array
phase is `(2 pi / lambda)(s_az u_y y_c + s_el u_z z_c)` and the slow-time (Doppler and TDM) phase
carries s_d. The I/Q order and the Doppler axis are handled in step 1 (the range-Doppler data
come with the Doppler axis mirrored for s_d = -1, so a bin keeps its velocity, and with the TDM
phase as measured, `s_d 4 pi v m Tc / lambda`). The detector then uses the signed model:
TDM compensation `x_c <- x_c exp(-j s_d 4 pi (v + k 2 v_max) m_c Tc / lambda)`, wrap steering
`exp(-j 2 pi s_d (m_a - m_b) k / num_tx)`, azimuth `u_y = s_az f lambda / d`, elevation steering
`exp(-j (2 pi / lambda)(s_az u_y y_c + s_el u_z z_c))`. For one scatterer per range-Doppler
cell the point cloud is then the one of the same scene recorded with the default conventions
(up to rounding); cells holding several scatterers mix them differently.

Doppler wavelength: the slow-time phase of a range-FFT peak advances with the frequency at the
centre of the sampled sweep (`Waveform.doppler_frequency`, 78.26 GHz for the cascade), not with
f0, so radial velocity, its fold period and the TDM phase use `Waveform.doppler_wavelength`; on
a doppler_sign -1 board the beat tone's share enters with the other sign,
`Waveform.doppler_frequency_for(-1)` = 75.74 GHz.

Output convention: positions in metres in the sensor frame (x boresight, y left, z up); radial
velocity in m/s, receding positive: `v_r = u . v_target_relative`, so for a static world seen
from a sensor moving at v, `v_r = -u . v`. SNR: the range-Doppler cell's signal-to-noise ratio
per channel, `P / N_hat - 1` with N_hat the CFAR estimate of the noise mean, in dB (floored at
-30 dB).

Everything after `prepare_detection` is JAX and jit-compiled (`detect_points`); the CFAR
threshold and the index tables are computed once in NumPy/SciPy.

Modules: `radar.cfar` (steps 2-3: `CfarConfig`, threshold, CFAR test and statistics) and
`radar.doa` (steps 6-9: `compensate_tdm`, `estimate_directions`); their public names are
importable from here too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..coloradar.types import Calib
from .axes import azimuth_row_indices, velocity_axis, virtual_array_positions
from .cfar import (  # re-exported: detection's public names predate the split
    CFAR_KINDS,
    CfarConfig,
    _local_maximum,
    cfar_detect,
    cfar_statistic,
    cfar_statistic_at,
    cfar_threshold_scale,
    effective_channels,
    effective_training_cells,
    range_doppler_power,
)
from .cube import WINDOWS, CubeConfig, CubePrep, adc_to_range_doppler, prepare_cube, window
from .doa import _parabolic_offset, _wrap, compensate_tdm, estimate_directions

__all__ = [
    "CFAR_KINDS",
    "CfarConfig",
    "DetectionConfig",
    "DetectionPrep",
    "PointCloud",
    "cfar_detect",
    "cfar_statistic",
    "cfar_statistic_at",
    "cfar_threshold_scale",
    "compensate_tdm",
    "detect_points",
    "effective_channels",
    "effective_training_cells",
    "estimate_directions",
    "make_detector",
    "point_cloud",
    "points_from_range_doppler",
    "prepare_detection",
    "range_doppler_power",
]

# SNR floor (dB) for cells at or below the noise estimate, so the field is never -inf or NaN.
_SNR_FLOOR_DB = -30.0


@dataclass(frozen=True)
class DetectionConfig:
    """Detection and direction-of-arrival settings (static under jit; hashable).

    Attributes:
        cube: how the range-Doppler data are formed (`angle_*` fields unused). Default: the
            cube's Blackman range window (the coupling calibration is measured after it) and a
            Hann Doppler window: with only 16 loops, Blackman's 6-bin mainlobe would cover
            more than a third of the Doppler axis and merge distinct radial speeds.
        cfar: the CFAR settings.
        max_points: fixed number of output points per frame (the strongest detections).
        peak_grouping: keep only detections that are local maxima of P over their 3 x 3
            neighbourhood (one point per target instead of its whole mainlobe).
        min_range_bin: range bins below this are not reported (bin 0 is zero beat frequency:
            DC offsets and coupling residue, no physical target).
        azimuth_fft_size: zero-padded FFT length over the 86-element row.
        azimuth_window: taper over the azimuth row (one of `WINDOWS`). Hann by default: a cell
            often holds several scatterers at different angles (ground and a wall), and
            Hann's -31 dB sidelobes keep a weaker one from pulling the strongest peak, at the
            cost of a mainlobe twice as wide as the untapered row's.
        elevation_grid_size: number of u_z grid points in [-1, 1] for the elevation beamformer.
        tdm_compensation: remove the TDM-MIMO Doppler phase before direction finding.
        max_doppler_wrap: wrap hypotheses |k| <= this are tested (0: trust the folded speed).
    """

    cube: CubeConfig = field(default_factory=lambda: CubeConfig(doppler_window="hann"))
    cfar: CfarConfig = field(default_factory=CfarConfig)
    max_points: int = 256
    peak_grouping: bool = True
    min_range_bin: int = 1
    azimuth_fft_size: int = 512
    azimuth_window: str = "hann"
    elevation_grid_size: int = 181
    tdm_compensation: bool = True
    max_doppler_wrap: int = 2

    def __post_init__(self):
        for name in ("max_points", "azimuth_fft_size", "elevation_grid_size"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(
                    f"DetectionConfig.{name}: expected a positive int, found {value!r}"
                )
        for name in ("min_range_bin", "max_doppler_wrap"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"DetectionConfig.{name}: expected an int >= 0, found {value!r}")
        if self.azimuth_window not in WINDOWS:
            raise ValueError(
                f"DetectionConfig.azimuth_window: expected one of {WINDOWS}, "
                f"found {self.azimuth_window!r}"
            )
        if self.elevation_grid_size < 3:
            raise ValueError(
                f"DetectionConfig.elevation_grid_size: expected >= 3, "
                f"found {self.elevation_grid_size}"
            )


class PointCloud(NamedTuple):
    """Detections of one frame (fields (P,)) or a batch (fields (B, P)), P fixed.

    Attributes:
        x, y, z: position (m) in the sensor frame (x boresight, y left, z up).
        radial_velocity: m/s, receding positive (`v_r = u . v_target_relative`; for a static
            world and sensor velocity v, `v_r = -u . v`), folded into [-v_max, v_max).
        snr_db: per-channel signal-to-noise ratio of the range-Doppler cell (dB).
        valid: bool; False for padding and rejected directions.
        doppler_wrap: int32 wrap count k chosen by the TDM consistency test; the unfolded
            speed would be `radial_velocity + k * 2 v_max`. 0 when not tested.
        range_bin, doppler_bin: int32 cell of the detection (Doppler index as in the cube).
    """

    x: jax.Array
    y: jax.Array
    z: jax.Array
    radial_velocity: jax.Array
    snr_db: jax.Array
    valid: jax.Array
    doppler_wrap: jax.Array
    range_bin: jax.Array
    doppler_bin: jax.Array

    @property
    def positions(self) -> jax.Array:
        """(..., P, 3) positions (m)."""
        return jnp.stack([self.x, self.y, self.z], axis=-1)


def point_cloud(positions, radial_velocity, valid=None, snr_db=None, doppler_wrap=None):
    """A `PointCloud` from arrays (e.g. simulated points), float32/int32/bool.

    Args:
        positions: (..., P, 3) m, sensor frame.
        radial_velocity: (..., P) m/s, receding positive.
        valid: (..., P) bool, default all True.
        snr_db: (..., P) dB, default 30 dB.
        doppler_wrap: (..., P) int, default 0.
    """
    pos = jnp.asarray(positions, jnp.float32)
    if pos.ndim < 2 or pos.shape[-1] != 3:
        raise ValueError(f"positions: expected shape (..., P, 3), found {pos.shape}")
    shape = pos.shape[:-1]
    vr = jnp.asarray(radial_velocity, jnp.float32)
    if vr.shape != shape:
        raise ValueError(f"radial_velocity: expected shape {shape}, found {vr.shape}")

    def _or(value, default, dtype, name):
        arr = jnp.full(shape, default, dtype) if value is None else jnp.asarray(value, dtype)
        if arr.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, found {arr.shape}")
        return arr

    return PointCloud(
        x=pos[..., 0],
        y=pos[..., 1],
        z=pos[..., 2],
        radial_velocity=vr,
        snr_db=_or(snr_db, 30.0, jnp.float32, "snr_db"),
        valid=_or(valid, True, jnp.bool_, "valid"),
        doppler_wrap=_or(doppler_wrap, 0, jnp.int32, "doppler_wrap"),
        range_bin=jnp.full(shape, -1, jnp.int32),
        doppler_bin=jnp.full(shape, -1, jnp.int32),
    )


class DetectionPrep(NamedTuple):
    """Arrays derived once from the calibration and config (a pytree; pass to `detect_points`).

    Attributes:
        cube: the `CubePrep` of `config.cube`.
        threshold_scale: () alpha of the CFAR test `P > alpha Z`.
        noise_scale: () factor from the CFAR statistic Z to the noise mean (1 for CA).
        doppler_velocity: (D,) radial velocity of each Doppler bin (m/s), in the cube's order,
            at the Doppler wavelength lambda_c (module docstring).
        velocity_resolution, velocity_period: () one Doppler bin and 2 v_max (m/s).
        tdm_phase_rate: () `s_d 4 pi Tc / lambda_c`: TDM phase per (m/s) per TX slot (rad s/m).
        channel_slot: (V,) TX slot m of each tx-major channel, float32.
        azimuth_channels: (86,) int32 channels of the uniform elevation-0 row, by azimuth.
        azimuth_taper: (86,) float32.
        uy_per_cycle: () `s_az lambda / d`: u_y per cycle-per-element of spatial frequency.
        phase_y: (V,) `s_az (2 pi / lambda) y_c` (rad).
        elevation_rows: (V, E) float32 one-hot: channel c lies in the e-th distinct elevation.
        elevation_grid: (G,) u_z grid; elevation_steering: (E, G)
            `exp(-j s_el (2 pi / lambda) z_e u_z)` of each elevation row.
        pair_a, pair_b: (Np,) int32 channels sharing a virtual position (TDM wrap test).
        wrap_hypotheses: (K,) int32 wrap counts, 0 first; wrap_steering: (Np, K)
            `exp(-j 2 pi s_d (m_a - m_b) k / num_tx)`.
        range_resolution: () m per range bin.
    """

    cube: CubePrep
    threshold_scale: jax.Array
    noise_scale: jax.Array
    doppler_velocity: jax.Array
    velocity_resolution: jax.Array
    velocity_period: jax.Array
    tdm_phase_rate: jax.Array
    channel_slot: jax.Array
    azimuth_channels: jax.Array
    azimuth_taper: jax.Array
    uy_per_cycle: jax.Array
    phase_y: jax.Array
    elevation_rows: jax.Array
    elevation_grid: jax.Array
    elevation_steering: jax.Array
    pair_a: jax.Array
    pair_b: jax.Array
    wrap_hypotheses: jax.Array
    wrap_steering: jax.Array
    range_resolution: jax.Array


# ---------------------------------------------------------------------------------------------
# Preparation


def _overlap_pairs(antenna) -> tuple[np.ndarray, np.ndarray]:
    """Channel pairs (a, b), a < b, at the same virtual (az, el) position: a star per position
    from its lowest channel."""
    pos = antenna.virtual_positions()
    a_list, b_list = [], []
    _, group = np.unique(pos, axis=0, return_inverse=True)
    for g in np.unique(group):
        idx = np.flatnonzero(group.ravel() == g)
        for other in idx[1:]:
            a_list.append(idx[0])
            b_list.append(other)
    return np.asarray(a_list, np.int64), np.asarray(b_list, np.int64)


def prepare_detection(calib: Calib, config: DetectionConfig = DetectionConfig()) -> DetectionPrep:
    """Precompute the cube arrays, CFAR threshold, DoA tables and wrap test for `detect_points`.

    Raises:
        ValueError: the config does not fit the calibration (see `prepare_cube`), the
            antenna has no elevation-0 row, or wrap hypotheses are asked for an antenna
            without redundant virtual elements.
    """
    wf, ant = calib.waveform, calib.antenna
    cube = prepare_cube(calib, config.cube)
    ntx, nrx = wf.num_tx, wf.num_rx
    num_doppler = wf.num_chirps_per_frame

    # Noise power per channel after calibration: |P[0,0] / P[tx,rx]|^2 (the frequency term has
    # unit modulus), so the non-coherent sum has K_eff effective channels.
    gain = np.abs(np.asarray(cube.calibration)[:, :, 0]) ** 2
    alpha, noise_scale = cfar_threshold_scale(
        config.cfar,
        effective_channels(gain),
        window(config.cube.range_window, wf.num_adc_samples_per_chirp),
        window(config.cube.doppler_window, num_doppler),
    )

    conv = calib.conventions
    s_az, s_el, s_d = conv.array_phase_sign, conv.array_phase_sign_elevation, conv.doppler_sign
    lam = wf.wavelength  # array phase: docs/design.md §3 steers with c / f0
    # slow-time phase at the board's carrier (module docstring): f0 - S N / (2 fs) at s_d = -1
    lam_doppler = wf.doppler_wavelength_for(s_d)
    d = ant.element_spacing
    positions = virtual_array_positions(ant)
    az_idx = azimuth_row_indices(ant, 0)
    slot = np.repeat(np.arange(ntx), nrx).astype(np.float64)
    pair_a, pair_b = _overlap_pairs(ant)
    k = np.zeros(1, np.int64)
    if config.tdm_compensation and config.max_doppler_wrap > 0:
        if pair_a.size == 0 or not np.any(slot[pair_a] != slot[pair_b]):
            raise ValueError(
                f"DetectionConfig.max_doppler_wrap={config.max_doppler_wrap}: the antenna has "
                "no two channels of different TX at one virtual position, so Doppler wraps "
                "cannot be tested; use max_doppler_wrap=0"
            )
        ks = np.arange(1, config.max_doppler_wrap + 1)
        k = np.concatenate([[0], np.stack([ks, -ks], axis=1).ravel()])
    dm = slot[pair_a] - slot[pair_b]
    wrap_steering = np.exp(-2j * np.pi * s_d * np.outer(dm, k) / ntx)
    grid = np.linspace(-1.0, 1.0, config.elevation_grid_size)
    # The beamformer's steering depends on a channel's z only: sum each elevation row first.
    row_z, row_of_channel = np.unique(positions[:, 2], return_inverse=True)
    rows_one_hot = np.eye(row_z.size)[row_of_channel.ravel()]

    f32 = partial(jnp.asarray, dtype=jnp.float32)
    return DetectionPrep(
        cube=cube,
        threshold_scale=f32(alpha),
        noise_scale=f32(noise_scale),
        doppler_velocity=f32(velocity_axis(wf, num_doppler, config.cube.doppler_fftshift, s_d)),
        velocity_resolution=f32(wf.velocity_resolution_for(s_d)),
        velocity_period=f32(2.0 * wf.max_unambiguous_velocity_for(s_d)),
        tdm_phase_rate=f32(s_d * 4.0 * np.pi * wf.chirp_period / lam_doppler),
        channel_slot=f32(slot),
        azimuth_channels=jnp.asarray(az_idx, jnp.int32),
        azimuth_taper=f32(window(config.azimuth_window, az_idx.size)),
        uy_per_cycle=f32(s_az * lam / d),
        phase_y=f32(s_az * 2.0 * np.pi / lam * positions[:, 1]),
        elevation_rows=f32(rows_one_hot),
        elevation_grid=f32(grid),
        elevation_steering=jnp.asarray(
            np.exp(-1j * np.outer(s_el * 2.0 * np.pi / lam * row_z, grid)), jnp.complex64
        ),
        pair_a=jnp.asarray(pair_a, jnp.int32),
        pair_b=jnp.asarray(pair_b, jnp.int32),
        wrap_hypotheses=jnp.asarray(k, jnp.int32),
        wrap_steering=jnp.asarray(wrap_steering, jnp.complex64),
        range_resolution=f32(wf.range_resolution),
    )


# ---------------------------------------------------------------------------------------------
# JAX path


def points_from_range_doppler(
    rd: jax.Array, prep: DetectionPrep, config: DetectionConfig = DetectionConfig()
) -> PointCloud:
    """One frame's channel-domain range-Doppler data (R, D, V) -> `PointCloud` of P points.

    Steps 2-9 of the module docstring. Traceable (call it under jit/vmap).
    """
    num_range, num_doppler, _ = rd.shape
    num_cells = num_range * num_doppler
    if config.max_points > num_cells:
        raise ValueError(
            f"DetectionConfig.max_points: at most {num_cells} (range x Doppler cells), "
            f"found {config.max_points}"
        )
    power = range_doppler_power(rd)
    detected = cfar_detect(power, prep.threshold_scale, config.cfar)
    if config.peak_grouping:
        detected = detected & _local_maximum(power)
    near = jnp.arange(num_range) < config.min_range_bin
    detected = detected & ~near[:, None]

    score = jnp.where(detected, power, -jnp.inf).reshape(-1)
    top, flat = jax.lax.top_k(score, config.max_points)
    valid = jnp.isfinite(top)
    r = flat // num_doppler
    d = flat % num_doppler

    log_power = jnp.log(power + 1e-30)
    centre = log_power[r, d]
    delta_r = _parabolic_offset(
        log_power[(r - 1) % num_range, d], centre, log_power[(r + 1) % num_range, d]
    )
    if num_range < prep.cube.range_window.shape[0]:
        # A truncated range axis is not circular: no interpolation at its two ends.
        delta_r = jnp.where((r == 0) | (r == num_range - 1), 0.0, delta_r)
    delta_d = _parabolic_offset(
        log_power[r, (d - 1) % num_doppler], centre, log_power[r, (d + 1) % num_doppler]
    )
    ranges = (r.astype(jnp.float32) + delta_r) * prep.range_resolution
    velocity = _wrap(
        prep.doppler_velocity[d] + delta_d * prep.velocity_resolution, prep.velocity_period
    )

    snapshots = rd[r, d, :]
    if config.tdm_compensation:
        snapshots, wrap = compensate_tdm(snapshots, velocity, prep)
    else:
        wrap = jnp.zeros(config.max_points, jnp.int32)
    u_x, u_y, u_z, ok = estimate_directions(snapshots, prep, config.azimuth_fft_size)
    valid = valid & ok

    noise = cfar_statistic_at(power, r, d, config.cfar) * prep.noise_scale
    ratio = jnp.where(valid, power[r, d] / jnp.maximum(noise, 1e-30), 1.0)
    snr_db = 10.0 * jnp.log10(jnp.maximum(ratio - 1.0, 10.0 ** (_SNR_FLOOR_DB / 10.0)))

    def masked(value, fill):
        return jnp.where(valid, value, fill)

    return PointCloud(
        x=masked(ranges * u_x, 0.0),
        y=masked(ranges * u_y, 0.0),
        z=masked(ranges * u_z, 0.0),
        radial_velocity=masked(velocity, 0.0),
        snr_db=masked(snr_db, _SNR_FLOOR_DB),
        valid=valid,
        doppler_wrap=masked(wrap, 0).astype(jnp.int32),
        range_bin=masked(r, -1).astype(jnp.int32),
        doppler_bin=masked(d, -1).astype(jnp.int32),
    )


def _is_single_frame(adc) -> bool:
    if np.dtype(adc.dtype) == np.int16:
        return adc.ndim == 5
    return adc.ndim == 4


@partial(jax.jit, static_argnames="config")
def detect_points(
    adc: jax.Array, prep: DetectionPrep, config: DetectionConfig = DetectionConfig()
) -> PointCloud:
    """ADC frame(s) -> CFAR point cloud with radial velocity and SNR (module docstring).

    Args:
        adc: one frame int16 (tx, rx, chirp, sample, 2) or complex64 (tx, rx, chirp, sample),
            or a batch with a leading axis B.
        prep: from `prepare_detection(calib, config)`.
        config: static; the config `prep` was built with.

    Returns:
        `PointCloud` with fields (P,) for one frame or (B, P) for a batch, P = max_points.

    Raises:
        ValueError: wrong dtype or shape (at trace time; expected vs found).
    """
    single = _is_single_frame(adc)
    frames = adc[None] if single else adc
    rd = adc_to_range_doppler(frames, prep.cube, config.cube, measured_tdm_phase=True)
    cloud = jax.vmap(lambda x: points_from_range_doppler(x, prep, config))(rd)
    return jax.tree_util.tree_map(lambda a: a[0], cloud) if single else cloud


def make_detector(calib: Calib, config: DetectionConfig = DetectionConfig()):
    """A jitted callable `detector(adc) -> PointCloud` (single frame or batch).

    `prepare_detection` runs once here; the callable carries `.prep` and `.config`.
    """
    prep = prepare_detection(calib, config)

    def detector(adc):
        return detect_points(adc, prep, config)

    detector.prep = prep
    detector.config = config
    return detector
