"""ADC frames to the network's complex input cube (docs/design.md §4, paper Fig. 1).

Pipeline, per frame (tx, rx, chirp, sample), all complex64:

1. int16 I/Q -> complex64 (raw ADC counts, no rescaling);
2. phase/frequency calibration on raw samples (docs/design.md §3):
   `x[tx, rx, :, n] *= (P[0, 0] / P[tx, rx]) exp(-j 2 pi (F[tx, rx] - F[0, 0])
   (slope / cal_slope) (cal_fs / fs) n / N)`;
3. range window and range FFT over the N samples (N points), keep the first `range_bins` bins;
4. coupling subtraction: `X[tx, rx, chirp, r] -= coupling[tx, rx, r]` (the board's static
   TX-to-RX leakage, identical in every chirp);
5. Doppler window and Doppler FFT over the L loops (fftshift optional);
6. channel axis tx-major, `c = tx * num_rx + rx` (192 virtual channels);
7. angle window and FFT over the channels ("angle"; fftshift optional);

giving the cube `S[range, doppler, angle]` = (256, 16, 192) at the paper's size.

Coupling files shorter than the range FFT (the real release stores the first 128 of 256 bins):
step 4 subtracts `coupling[tx, rx, r]` for r < num_range_bins and nothing beyond (the stored
coupling is zero-padded, so the subtraction stays one fused elementwise pass).

Board conventions (`Calib.conventions`, `RadarConventions`; docs/conventions.md). Under
conventions (s_az, s_el, s_d, iq_order) a scatterer gives
`a exp(j (2 pi S tau t + s_d 2 pi f0 tau + (2 pi / lambda)(s_az u_y y + s_el u_z z)))`. The cube
undoes what a cube can undo, so that it means what the default-convention cube means:

- iq_order "QI": step 1 reads the pair as (Q, I), `x = adc[..., 1] + j adc[..., 0]`; exact (the
  same float operations as the default on swapped inputs).
- s_d = -1: the slow-time phase runs backwards, so a receding target lands on a negative
  Doppler frequency. Step 5 then uses the reversed-direction DFT,
  `X[d] = sum_l w_l x_l exp(+j 2 pi d l / L)` (`L * ifft`), which mirrors the Doppler axis
  (`X[d] = X_fwd[-d mod L]`; with fftshift the (-1)^l modulation still centres it): a bin holds
  the same radial velocity as in the default cube. The TDM-MIMO phase across the TX slots of a
  loop is Doppler phase too (`4 pi v m Tc / lambda_D`, see `axes.tdm_doppler_phase`) and is
  conjugated on such a board; after step 5 it is re-phased per Doppler bin,
  `X[r, d, (m, q)] *= exp(+j 2 * 2 pi f_d m / M)` (f_d the bin's frequency in cycles per loop,
  M = num_tx), which turns `-2 pi f m / M` into `+2 pi f m / M` exactly for a target on a bin
  centre inside +-v_max, leaves `4 pi (f_d - f) m / M` (at most 2 pi (M - 1) / (2 L M) =
  0.36 rad for the cascade) off a bin centre and `4 pi k m / M` for a target aliased k times
  (which the cube, knowing only folded speeds, cannot tell).
- s_az, s_el = -1: not applied. The angle axis is an FFT over the tx-major channel index, a
  transform without geometry; a mirrored array phase `exp(-j (2 pi / lambda) u_y y)` on the
  cascade's non-symmetric virtual array is the array response of the mirrored direction, and no
  operation on the channel values maps it back to the unmirrored one (the data of a mirrored
  scene is a different signal; conjugation would flip every other phase too). Direction
  estimates apply these signs (`egovel_jax.radar.detection`); a network for such a board is
  trained on data simulated with its conventions (`egovel_jax.sim.SimConfig.conventions`).

At the default conventions none of this adds an operation: the compiled program is the same.
Min-max normalisation (training-split statistics) belongs to `egovel_jax.dataset`, not here.

Windows. The paper does not state its windows. The default is a periodic Blackman window on
range and Doppler, as in the Coloradar reference processing (Kramer et al.'s cascade pipeline),
because `coupling_calib.txt` was measured after *that* windowed range FFT: the coupling signature
is in windowed-FFT units and only cancels if the same range window is used. Blackman's -58 dB
sidelobes also keep strong near-range returns from burying weak ones. No window is applied over
channels by default: the tx-major channel index is not a uniform aperture (see
`egovel_jax.radar.axes.angle_axis`), so a taper over it would weight antennas arbitrarily.

Reductions for the CPU-sized input (`CubeConfig.range_bins`, `CubeConfig.angle_bins`):
- `range_bins = R < N` keeps the R nearest range bins of the full N-point FFT: bin width and
  values are unchanged, the maximum range becomes R * c fs / (2 S N) (e.g. 64 bins = 3.8 m).
- `angle_bins = A`: A > 192 zero-pads the channel FFT (a finer, interpolated grid); A < 192 must
  divide 192 and keeps every (192 / A)-th bin of the full channel spectrum. That is computed
  exactly as an A-point FFT of the channels folded modulo A (channels c, c + A, c + 2A, ...
  summed): each kept bin equals the full spectrum's bin, so bins keep their meaning
  (`angle_axis(A)`), the grid is coarser and the information in the dropped bins is lost.

Implementation notes (speed on CPU): the calibration, the range window and the int16 conversion
fuse into one elementwise pass, as do the coupling subtraction and the Doppler window; fftshift
of an even-length FFT is a (-1)^k modulation of its input, folded into the window, so no roll is
needed; there is one transpose (sample axis innermost -> channel axis innermost), between the
Doppler and the channel FFT; on CPU the batch is processed one frame per step of a compiled loop
so that each frame's working set stays in cache (measured faster than whole-batch passes). A
DFT-matrix (einsum) Doppler transform that fuses the transpose measured slower on CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..coloradar.types import Calib, PhaseFrequencyCalib, RadarConventions, Waveform
from . import beams

WINDOWS = ("rect", "hann", "hamming", "blackman")
ANGLE_MODES = ("channel_fft", "beams")

# Conventions are static under jit (they change the program, not its inputs): a pytree node
# without leaves whose aux data is the (hashable, frozen) dataclass itself.
jax.tree_util.register_static(RadarConventions)


def window(name: str, n: int) -> np.ndarray:
    """Periodic ("DFT-even") window of length n, float64.

    rect: 1; hann: 0.5 - 0.5 cos(2 pi k / n); hamming: 0.54 - 0.46 cos(2 pi k / n);
    blackman: 0.42 - 0.5 cos(2 pi k / n) + 0.08 cos(4 pi k / n) (the Coloradar pipeline's form).
    """
    k = np.arange(n, dtype=np.float64)
    a = 2.0 * np.pi * k / n
    if name == "rect":
        return np.ones(n)
    if name == "hann":
        return 0.5 - 0.5 * np.cos(a)
    if name == "hamming":
        return 0.54 - 0.46 * np.cos(a)
    if name == "blackman":
        return 0.42 - 0.5 * np.cos(a) + 0.08 * np.cos(2.0 * a)
    raise ValueError(f"window: expected one of {WINDOWS}, found {name!r}")


@dataclass(frozen=True)
class CubeConfig:
    """How the cube is formed (static under jit; hashable).

    Attributes:
        range_window, doppler_window, angle_window: one of `WINDOWS` (periodic forms).
        doppler_fftshift: put zero radial velocity at the centre Doppler bin L // 2.
        angle_fftshift: put zero channel frequency at the centre angle bin A // 2.
        range_bins: keep the first R range bins (None: all N = samples per chirp).
        angle_bins: size A of the channel FFT (None: the number of virtual channels, 192);
            larger zero-pads, smaller must divide the channel count (decimated spectrum).
            Channel-FFT mode only.
        range_decimation: k >= 1; k adjacent range bins (of the first range_bins) summed
            coherently into one group after aligning their phase (`beams.range_group_phase`);
            must divide range_bins.
        angle_mode: "channel_fft" (the paper's FFT over tx-major channels) or "beams"
            (`egovel_jax.radar.beams`: TDM-compensated azimuth and elevation beams).
        azimuth_beams, elevation_beams, azimuth_extent, elevation_extent: the beam grids
            (direction cosines u_y on [-extent, extent), u_z on [-extent, extent]).
        alias_hypotheses: wrap counts n (nonzero ints, distinct): for each, one more group,
            the azimuth row with the TDM phase of `v_d + n V_u` compensated
            (`beams.beam_weights`; beams mode). () by default.

    Output shape (B, range_bins / k * groups, doppler, angle): groups = 1 for the channel FFT
    and 1 + elevation_beams + len(alias_hypotheses) for beams (channel index = range group *
    groups + group), angle = angle_bins or azimuth_beams.
    """

    range_window: str = "blackman"
    doppler_window: str = "blackman"
    angle_window: str = "rect"
    doppler_fftshift: bool = True
    angle_fftshift: bool = True
    range_bins: int | None = None
    angle_bins: int | None = None
    range_decimation: int = 1
    angle_mode: str = "channel_fft"
    azimuth_beams: int = 64
    elevation_beams: int = 3
    azimuth_extent: float = 0.8
    elevation_extent: float = 1.0 / 3.0
    alias_hypotheses: tuple[int, ...] = ()

    def __post_init__(self):
        # JSON (a dataset's attrs, config.json) gives a list; the config must stay hashable
        hyp = self.alias_hypotheses
        if isinstance(hyp, list):
            hyp = tuple(hyp)
            object.__setattr__(self, "alias_hypotheses", hyp)
        if not isinstance(hyp, tuple) or not all(
            isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n != 0 for n in hyp
        ):
            raise ValueError(
                "CubeConfig.alias_hypotheses: expected a tuple of nonzero ints (wrap counts), "
                f"found {hyp!r}"
            )
        if len(set(hyp)) != len(hyp):
            raise ValueError(f"CubeConfig.alias_hypotheses: repeated wrap counts in {hyp!r}")
        if hyp and self.angle_mode != "beams":
            raise ValueError(
                "CubeConfig.alias_hypotheses: needs angle_mode 'beams', found "
                f"{self.angle_mode!r} with {hyp!r}"
            )
        for field_name in ("range_window", "doppler_window", "angle_window"):
            value = getattr(self, field_name)
            if value not in WINDOWS:
                raise ValueError(
                    f"CubeConfig.{field_name}: expected one of {WINDOWS}, found {value!r}"
                )
        for field_name in ("range_bins", "angle_bins"):
            value = getattr(self, field_name)
            if value is not None and (not isinstance(value, (int, np.integer)) or value <= 0):
                raise ValueError(
                    f"CubeConfig.{field_name}: expected a positive int or None, found {value!r}"
                )
        for field_name in ("range_decimation", "azimuth_beams", "elevation_beams"):
            value = getattr(self, field_name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"CubeConfig.{field_name}: expected an int >= 1, found {value!r}")
        if self.angle_mode not in ANGLE_MODES:
            raise ValueError(
                f"CubeConfig.angle_mode: expected one of {ANGLE_MODES}, found {self.angle_mode!r}"
            )
        if not (0 < self.azimuth_extent <= 1 and 0 <= self.elevation_extent <= 1):
            raise ValueError(
                "CubeConfig.azimuth_extent must be in (0, 1] and elevation_extent in [0, 1] "
                f"(direction cosines), found {self.azimuth_extent}, {self.elevation_extent}"
            )

    @property
    def beam_groups(self) -> int:
        """Channel groups per range group: 1 for the channel FFT, 1 + elevation_beams +
        len(alias_hypotheses) for beams (the azimuth row, each elevation beam, each alias
        hypothesis's row)."""
        if self.angle_mode != "beams":
            return 1
        return 1 + self.elevation_beams + len(self.alias_hypotheses)

    @classmethod
    def paper(cls) -> CubeConfig:
        """The paper's cube, (256, 16, 192)."""
        return cls()

    @classmethod
    def cpu(cls) -> CubeConfig:
        """The CPU-sized beam input, (128, 16, 64) on the cascade: the whole range in 32 groups
        of 8 bins (0.47 m, to 15 m) x 4 beam groups (the azimuth row and 3 elevation beams) as
        channels, 16 Doppler bins, 64 azimuth beams over |u_y| < 0.8 (+-53 deg), TDM phase
        compensated (`egovel_jax.radar.beams`)."""
        return cls(range_decimation=8, angle_mode="beams")

    @classmethod
    def cpu_channel_fft(cls) -> CubeConfig:
        """The earlier CPU cube, (128, 16, 48): the nearest 128 range bins and every 4th bin of
        the 192-point channel FFT (which sums TX slots t, t + 3, t + 6, t + 9: kept to compare
        against, not as a default)."""
        return cls(range_bins=128, angle_bins=48)


class CubePrep(NamedTuple):
    """Arrays precomputed from the calibration (a pytree; pass to the jitted functions).

    Attributes:
        calibration: (tx, rx, sample) complex64, the docs/design.md §3 phase/frequency correction.
        range_window: (sample,) float32.
        coupling: (tx, rx, range_bins) complex64, subtracted after the range FFT.
        doppler_window: (chirp,) float32.
        angle_window: (tx * rx,) float32, over tx-major channels.
        conventions: the board's `RadarConventions` (static under jit: no leaves).
        range_phase: (range_bins,) complex64 `beams.range_group_phase` (range_decimation > 1).
        beam_weights: (doppler, tx * rx, groups * azimuth_beams) complex64, TDM compensation
            and steering (`beams.beam_weights`; beams mode).
    """

    calibration: jax.Array
    range_window: jax.Array
    coupling: jax.Array
    doppler_window: jax.Array
    angle_window: jax.Array
    conventions: RadarConventions = RadarConventions()
    range_phase: jax.Array | None = None
    beam_weights: jax.Array | None = None


def phase_frequency_correction(pf: PhaseFrequencyCalib, waveform: Waveform) -> np.ndarray:
    """The per-sample calibration factor of docs/design.md §3, exactly.

    `corr[tx, rx, n] = (P[0, 0] / P[tx, rx])
        * exp(-j 2 pi (F[tx, rx] - F[0, 0]) (slope / cal_slope) (cal_fs / fs) n / N)`,
    with P = phase_calibration, F = frequency_calibration (in FFT bins at the calibration's
    slope and rate), slope/fs the waveform's and N its samples per chirp. Computed in float64.

    Returns:
        (num_tx, num_rx, N) complex128.

    Raises:
        ValueError: the calibration's tx/rx counts differ from the waveform's.
    """
    p = np.asarray(pf.phase_calibration, np.complex128)
    f = np.asarray(pf.frequency_calibration, np.float64)
    expected = (waveform.num_tx, waveform.num_rx)
    if p.shape != expected or f.shape != expected:
        raise ValueError(
            f"phase/frequency calibration: expected (tx, rx) = {expected}, found phase "
            f"{p.shape} and frequency {f.shape}"
        )
    n_samples = waveform.num_adc_samples_per_chirp
    ratio = (waveform.frequency_slope / pf.frequency_slope) * (
        pf.sampling_rate / waveform.adc_sample_frequency
    )
    n = np.arange(n_samples, dtype=np.float64)
    df = (f - f[0, 0]) * ratio
    return (p[0, 0] / p)[:, :, None] * np.exp(-2j * np.pi * df[:, :, None] * n / n_samples)


def _sizes(calib: Calib, config: CubeConfig) -> tuple[int, int, int, int, int, int]:
    wf = calib.waveform
    ntx, nrx, nl, ns = wf.num_tx, wf.num_rx, wf.num_chirps_per_frame, wf.num_adc_samples_per_chirp
    nr = ns if config.range_bins is None else int(config.range_bins)
    if nr > ns:
        raise ValueError(f"CubeConfig.range_bins: at most {ns} (the range FFT size), found {nr}")
    if nr % config.range_decimation:
        raise ValueError(
            f"CubeConfig.range_decimation: must divide the {nr} range bins, found "
            f"{config.range_decimation}"
        )
    nv = ntx * nrx
    na = nv if config.angle_bins is None else int(config.angle_bins)
    if na < nv and nv % na:
        raise ValueError(
            f"CubeConfig.angle_bins: below {nv} channels it must divide {nv}, found {na}"
        )
    return ntx, nrx, nl, ns, nr, na


def cube_shape(calib: Calib, config: CubeConfig = CubeConfig()) -> tuple[int, int, int]:
    """(channels, doppler, angle) of one frame's cube (`CubeConfig`'s output shape)."""
    _, _, nl, _, nr, na = _sizes(calib, config)
    angle = config.azimuth_beams if config.angle_mode == "beams" else na
    return nr // config.range_decimation * config.beam_groups, nl, angle


def prepare_cube(calib: Calib, config: CubeConfig = CubeConfig()) -> CubePrep:
    """Precompute the calibration factors, coupling and windows for `adc_to_cube`.

    Raises:
        ValueError: calibration parts disagree with the waveform's sizes, or the config does
            not fit the waveform (range_bins > samples, angle_bins not dividing 192).
    """
    ntx, nrx, nl, ns, nr, _ = _sizes(calib, config)
    coupling = np.asarray(calib.coupling.data)
    if coupling.ndim != 3 or coupling.shape[:2] != (ntx, nrx) or not 1 <= coupling.shape[2] <= ns:
        raise ValueError(
            f"coupling calibration: expected (tx, rx, range) = ({ntx}, {nrx}, 1 .. {ns}), "
            f"found {coupling.shape}"
        )
    # Defined on the first num_range_bins bins only (the real release: 128 of 256): zero
    # beyond, so the subtraction leaves those bins untouched.
    defined = min(coupling.shape[2], nr)
    padded = np.zeros((ntx, nrx, nr), np.complex128)
    padded[:, :, :defined] = coupling[:, :, :defined]
    return CubePrep(
        calibration=jnp.asarray(
            phase_frequency_correction(calib.phase_frequency, calib.waveform), jnp.complex64
        ),
        range_window=jnp.asarray(window(config.range_window, ns), jnp.float32),
        coupling=jnp.asarray(padded, jnp.complex64),
        doppler_window=jnp.asarray(window(config.doppler_window, nl), jnp.float32),
        angle_window=jnp.asarray(window(config.angle_window, ntx * nrx), jnp.float32),
        conventions=calib.conventions,
        range_phase=(
            jnp.asarray(beams.range_group_phase(ns, nr), jnp.complex64)
            if config.range_decimation > 1
            else None
        ),
        beam_weights=(
            jnp.asarray(
                beams.beam_weights(
                    calib,
                    config.azimuth_beams,
                    config.elevation_beams,
                    config.azimuth_extent,
                    config.elevation_extent,
                    config.doppler_fftshift,
                    config.alias_hypotheses,
                ),
                jnp.complex64,
            )
            if config.angle_mode == "beams"
            else None
        ),
    )


# ---------------------------------------------------------------------------------------------
# JAX path


def _check_adc(adc_shape, adc_dtype, prep: CubePrep) -> tuple[int, int, int, int]:
    ntx, nrx, ns = prep.calibration.shape
    nl = prep.doppler_window.shape[0]
    frame = (ntx, nrx, nl, ns)
    if np.dtype(adc_dtype) == np.int16:
        expected = ("B",) + frame + (2,)
        ok = len(adc_shape) == 6 and tuple(adc_shape[1:]) == frame + (2,)
    elif np.dtype(adc_dtype) == np.complex64:
        expected = ("B",) + frame
        ok = len(adc_shape) == 5 and tuple(adc_shape[1:]) == frame
    else:
        raise ValueError(
            f"adc: expected int16 (B, tx, rx, chirp, sample, 2) or complex64 (B, tx, rx, chirp, "
            f"sample), found dtype {np.dtype(adc_dtype)}"
        )
    if not ok:
        raise ValueError(
            f"adc: expected shape {expected} (batch, tx, rx, chirp, sample[, iq]) for dtype "
            f"{np.dtype(adc_dtype)}, found {tuple(adc_shape)}"
        )
    return frame


def _to_complex(adc: jax.Array, conventions: RadarConventions) -> jax.Array:
    """int16 pairs -> I + jQ (complex64) in the board's I/Q order; complex input is taken as
    already converted (I + jQ)."""
    if adc.dtype == jnp.int16:
        re, im = conventions.iq_index
        return jax.lax.complex(adc[..., re].astype(jnp.float32), adc[..., im].astype(jnp.float32))
    return adc


def doppler_bin_frequencies(num_loops: int, fftshift: bool) -> np.ndarray:
    """f_d (cycles per loop) of each Doppler bin in the cube's order: `fftfreq(L)`, shifted."""
    f = np.fft.fftfreq(num_loops)
    return np.fft.fftshift(f) if fftshift else f


def tdm_rephase(num_tx: int, num_rx: int, num_loops: int, fftshift: bool) -> np.ndarray:
    """(L, tx * rx) `exp(+j 4 pi f_d m / M)`: turns the conjugated TDM phase of a doppler_sign
    -1 board into the default one for targets on bin centres (module docstring)."""
    f = doppler_bin_frequencies(num_loops, fftshift)
    m = np.repeat(np.arange(num_tx), num_rx)
    return np.exp(4j * np.pi * np.outer(f, m) / num_tx)


def _range_profiles(adc: jax.Array, prep: CubePrep, config: CubeConfig) -> jax.Array:
    """Steps 1-4: (B, tx, rx, chirp, sample) -> (B, tx, rx, chirp, range_bins)."""
    _check_adc(adc.shape, adc.dtype, prep)
    nr = prep.coupling.shape[2]
    fast = prep.calibration * prep.range_window.astype(jnp.complex64)[None, None, :]
    x = _to_complex(adc, prep.conventions) * fast[None, :, :, None, :]
    spectrum = jnp.fft.fft(x, axis=-1)[..., :nr] - prep.coupling[None, :, :, None, :]
    if config.range_decimation == 1:
        return spectrum
    k = config.range_decimation
    aligned = spectrum * prep.range_phase[None, None, None, None, :]
    return aligned.reshape(*aligned.shape[:-1], nr // k, k).sum(axis=-1)


def _shift_modulation(n: int) -> np.ndarray:
    """(-1)^k, k < n: multiplying the input by it fftshifts an even-length FFT's output."""
    return (-1.0) ** np.arange(n)


def _range_doppler(
    adc: jax.Array, prep: CubePrep, config: CubeConfig, measured_tdm_phase: bool = False
) -> jax.Array:
    """Steps 1-6: -> (B, range_bins, doppler, tx * rx) channel-domain range-Doppler data.

    `measured_tdm_phase` skips the doppler_sign -1 TDM re-phasing (module docstring), leaving
    the TDM phase as the board measured it, `s_d 4 pi v m Tc / lambda_D`, for a detector that
    compensates it with its own velocity estimate (exact for any speed, aliased included).
    """
    profiles = _range_profiles(adc, prep, config)
    b, ntx, nrx, nl, nr = profiles.shape
    weights = prep.doppler_window
    roll_after = config.doppler_fftshift and nl % 2 == 1
    if config.doppler_fftshift and not roll_after:
        weights = weights * jnp.asarray(_shift_modulation(nl), jnp.float32)
    # The window multiply fuses with the coupling subtraction and the int16/calibration pass.
    x = profiles * weights.astype(jnp.complex64)[None, None, None, :, None]
    if prep.conventions.doppler_sign == -1:
        # Reversed-direction DFT = the forward spectrum mirrored (L * ifft; L a power of two
        # for the cascade, so the scaling is exact).
        spectrum = jnp.fft.ifft(x, axis=3) * nl
    else:
        spectrum = jnp.fft.fft(x, axis=3)
    if roll_after:
        spectrum = jnp.fft.fftshift(spectrum, axes=3)
    # The one transpose the layout needs: sample axis innermost -> channel axis innermost.
    rd = spectrum.reshape(b, ntx * nrx, nl, nr).transpose(0, 3, 2, 1)
    if prep.conventions.doppler_sign == -1 and not measured_tdm_phase:
        rephase = tdm_rephase(ntx, nrx, nl, config.doppler_fftshift)
        rd = rd * jnp.asarray(rephase, jnp.complex64)[None, None, :, :]
    return rd


def _angle_fft(rd: jax.Array, prep: CubePrep, config: CubeConfig) -> jax.Array:
    """Step 7: FFT over the (last) channel axis -> (B, range, doppler, angle_bins)."""
    nv = rd.shape[-1]
    na = nv if config.angle_bins is None else int(config.angle_bins)
    weights = prep.angle_window
    roll_after = config.angle_fftshift and na % 2 == 1
    if config.angle_fftshift and not roll_after:
        # fftshift of an even-length FFT = modulating the input by (-1)^c; for the folded
        # (na < nv, na even) case (-1)^c = (-1)^(c mod na), so it commutes with the fold.
        weights = weights * jnp.asarray(_shift_modulation(nv), jnp.float32)
    x = rd * weights.astype(jnp.complex64)[None, None, None, :]
    if na < nv:
        x = x.reshape(*x.shape[:-1], nv // na, na).sum(axis=-2)
        out = jnp.fft.fft(x, axis=-1)
    else:
        out = jnp.fft.fft(x, n=na, axis=-1)
    return jnp.fft.fftshift(out, axes=-1) if roll_after else out


def _beams(rd: jax.Array, prep: CubePrep, config: CubeConfig) -> jax.Array:
    """Beams mode: (B, R, D, V) -> (B, R * groups, D, A) (`egovel_jax.radar.beams`)."""
    b, nr, nd, _ = rd.shape
    groups, na = config.beam_groups, config.azimuth_beams
    out = jnp.einsum("brdv,dvk->brdk", rd, prep.beam_weights)
    out = out.reshape(b, nr, nd, groups, na).transpose(0, 1, 3, 2, 4)
    return out.reshape(b, nr * groups, nd, na)


def _angle_stage(rd: jax.Array, prep: CubePrep, config: CubeConfig) -> jax.Array:
    if config.angle_mode == "beams":
        return _beams(rd, prep, config)
    return _angle_fft(rd, prep, config)


def _per_step(fn, adc: jax.Array, frames_per_step: int | None) -> jax.Array:
    """Apply a batched stage `fn` to `adc` in chunks of `frames_per_step` frames (lax.map).

    On CPU, one frame per step keeps the working set (about 6 MB of complex64 per frame) in
    cache and measured faster than one pass over a large batch; accelerators prefer the whole
    batch at once. None picks 1 on CPU and the whole batch elsewhere.
    """
    b = adc.shape[0]
    k = (1 if jax.default_backend() == "cpu" else b) if frames_per_step is None else frames_per_step
    if k <= 0:
        raise ValueError(f"frames_per_step: expected a positive int or None, found {k}")
    if k >= b:
        return fn(adc)
    if k == 1:
        return jax.lax.map(lambda frame: fn(frame[None])[0], adc)
    return jax.lax.map(lambda frame: fn(frame[None])[0], adc, batch_size=k)


@partial(jax.jit, static_argnames=("config", "frames_per_step"))
def adc_to_cube(
    adc: jax.Array,
    prep: CubePrep,
    config: CubeConfig = CubeConfig(),
    frames_per_step: int | None = None,
) -> jax.Array:
    """Batched ADC frames -> cubes (B, range_bins, doppler, angle_bins) complex (docs/design.md §4).

    Args:
        adc: int16 (B, tx, rx, chirp, sample, 2) with I, Q last (the Coloradar file layout), or
            complex64 (B, tx, rx, chirp, sample).
        prep: from `prepare_cube(calib, config)`.
        config: static; must be the config `prep` was built with.
        frames_per_step: static; frames processed together inside the compiled loop (a speed
            knob only, the result does not depend on it); None: 1 on CPU, all elsewhere.

    Raises:
        ValueError: wrong dtype or shape (at trace time; the message gives expected vs found).
    """
    _check_adc(adc.shape, adc.dtype, prep)
    return _per_step(
        lambda x: _angle_stage(_range_doppler(x, prep, config), prep, config), adc, frames_per_step
    )


@partial(jax.jit, static_argnames=("config", "frames_per_step", "measured_tdm_phase"))
def adc_to_range_doppler(
    adc: jax.Array,
    prep: CubePrep,
    config: CubeConfig = CubeConfig(),
    frames_per_step: int | None = None,
    measured_tdm_phase: bool = False,
) -> jax.Array:
    """The cube before the channel FFT: (B, range_bins, doppler, tx * rx) complex64.

    Channel-domain range-Doppler snapshots (tx-major) for detection and direction of arrival;
    `config.angle_*` are ignored. `frames_per_step` as in `adc_to_cube`. With
    `measured_tdm_phase` (static) a doppler_sign -1 board's TDM phase is left as measured
    (not re-phased per Doppler bin; module docstring); no effect at doppler_sign +1.
    """
    _check_adc(adc.shape, adc.dtype, prep)
    return _per_step(
        lambda x: _range_doppler(x, prep, config, measured_tdm_phase), adc, frames_per_step
    )


@partial(jax.jit, static_argnames="config")
def adc_to_range_profiles(
    adc: jax.Array, prep: CubePrep, config: CubeConfig = CubeConfig()
) -> jax.Array:
    """Calibrated, windowed range FFT after coupling subtraction: (B, tx, rx, chirp, range_bins).

    With a zero coupling in `prep` this is the quantity a coupling signature is measured in
    (e.g. its mean over chirps and frames of a target-free recording).
    """
    return _range_profiles(adc, prep, config)


def make_cube_fn(
    calib: Calib, config: CubeConfig = CubeConfig(), frames_per_step: int | None = None
):
    """A jitted batched callable `cube_fn(adc) -> (B, range_bins, doppler, angle_bins)`.

    `prepare_cube` runs once here; the returned function passes its arrays to `adc_to_cube`
    (as arguments, not baked-in constants, so compilation stays quick). It carries `.prep` and
    `.config` for callers that need them.
    """
    prep = prepare_cube(calib, config)

    def cube_fn(adc):
        return adc_to_cube(adc, prep, config, frames_per_step)

    cube_fn.prep = prep
    cube_fn.config = config
    return cube_fn


# ---------------------------------------------------------------------------------------------
# NumPy reference


def adc_to_cube_numpy(adc: np.ndarray, prep: CubePrep, config: CubeConfig = CubeConfig()):
    """The same pipeline written plainly with numpy.fft (the reference for tests and benchmarks).

    Steps follow the module docstring one by one, FFT along each axis with `numpy.fft.fft`,
    fftshift with `numpy.fft.fftshift`, the reduced angle axis as a decimated full spectrum.

    Returns:
        (B, range_bins, doppler, angle_bins) complex64.
    """
    adc = np.asarray(adc)
    _check_adc(adc.shape, adc.dtype, prep)
    cal, rwin, coupling, dwin, awin = (
        np.asarray(a)
        for a in (
            prep.calibration,
            prep.range_window,
            prep.coupling,
            prep.doppler_window,
            prep.angle_window,
        )
    )
    conv = prep.conventions
    if adc.dtype == np.int16:
        re, im = conv.iq_index
        x = adc[..., re].astype(np.float32) + np.complex64(1j) * adc[..., im].astype(np.float32)
    else:
        x = adc
    nr = coupling.shape[2]
    x = x * (cal * rwin[None, None, :])[None, :, :, None, :]
    spec = np.fft.fft(x, axis=-1)[..., :nr]
    spec = spec - coupling[None, :, :, None, :]
    k = config.range_decimation
    if k > 1:
        spec = spec * np.asarray(prep.range_phase)
        spec = spec.reshape(*spec.shape[:-1], nr // k, k).sum(axis=-1)
        nr //= k
    spec = spec * dwin[None, None, None, :, None]
    spec = np.fft.fft(spec, axis=3)
    if conv.doppler_sign == -1:
        spec = spec[:, :, :, (-np.arange(spec.shape[3])) % spec.shape[3]]  # mirrored axis
    if config.doppler_fftshift:
        spec = np.fft.fftshift(spec, axes=3)
    b, ntx, nrx, nl, _ = spec.shape
    nv = ntx * nrx
    rd = spec.reshape(b, nv, nl, nr).transpose(0, 3, 2, 1)  # (B, range, doppler, channel)
    if conv.doppler_sign == -1:
        rd = rd * tdm_rephase(ntx, nrx, nl, config.doppler_fftshift)[None, None]
    if config.angle_mode == "beams":
        weights = np.asarray(prep.beam_weights)
        g, a = config.beam_groups, config.azimuth_beams
        out = np.stack([rd[:, :, d] @ weights[d] for d in range(nl)], axis=2)  # (B, R, D, G*A)
        out = out.reshape(b, nr, nl, g, a).transpose(0, 1, 3, 2, 4).reshape(b, nr * g, nl, a)
        return out.astype(np.complex64)
    rd = rd * awin[None, None, None, :]
    na = nv if config.angle_bins is None else int(config.angle_bins)
    cube = np.fft.fft(rd, n=max(na, nv), axis=-1)
    if na < nv:
        cube = cube[..., :: nv // na]  # the decimated full spectrum
    if config.angle_fftshift:
        cube = np.fft.fftshift(cube, axes=-1)
    return cube.astype(np.complex64)
