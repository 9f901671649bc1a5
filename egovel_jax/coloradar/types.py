"""Typed views of the Coloradar calibration and sequence data (docs/design.md §3).

All arrays are NumPy; units are SI (Hz, s, m, rad) whatever the file used. Frozen dataclasses so
that a `Calib` can be hashed into a jit cache key only through the arrays derived from it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

SPEED_OF_LIGHT = 299_792_458.0


@dataclass(frozen=True)
class Waveform:
    """`cascade/waveform_cfg.txt`: the FMCW chirp and frame parameters (SI units)."""

    num_rx: int
    num_tx: int
    num_adc_samples_per_chirp: int
    num_chirps_per_frame: int  # loops per frame: in each loop every TX fires once (TDM-MIMO)
    adc_sample_frequency: float  # Hz
    start_frequency: float  # Hz
    idle_time: float  # s
    adc_start_time: float  # s
    ramp_end_time: float  # s
    frequency_slope: float  # Hz/s

    @property
    def chirp_period(self) -> float:
        """Tc: time from one TX slot to the next (idle + ramp)."""
        return self.idle_time + self.ramp_end_time

    @property
    def loop_period(self) -> float:
        """Time between two chirps of the same TX: num_tx * Tc."""
        return self.num_tx * self.chirp_period

    @property
    def wavelength(self) -> float:
        """c / f0 at the start frequency (the array geometry's reference)."""
        return SPEED_OF_LIGHT / self.start_frequency

    @property
    def doppler_frequency(self) -> float:
        """The carrier whose phase the slow-time (Doppler) sequence of a range bin follows (Hz).

        A range-FFT peak's phase advances with the frequency at the centre of the *sampled*
        part of the sweep, not with f0: the fast-time term 2 pi S tau t (docs/design.md §3),
        averaged by a window centred on sample N / 2, adds S tau N / (2 fs) cycles, so
        `f_D = f0 + S N / (2 fs)` (78.26 GHz for the cascade waveform, where f0 = 77 GHz would
        make every velocity 1.6 % too large). The signal model counts fast time from the first ADC
        sample; on the board sampling starts `adc_start_time` into the ramp, which would add
        S * adc_start_time (0.3 %); that term is left out to match the signal convention.
        """
        return self.doppler_frequency_for(1)

    def doppler_frequency_for(self, doppler_sign: int = 1) -> float:
        """The slow-time carrier of a board with Doppler sign s_d (`RadarConventions`), Hz:
        `f0 + s_d S N / (2 fs)`.

        s_d signs the `2 pi f0 tau` term of the signal (docs/design.md §3) and not the beat
        tone, whose centre-sample part `2 pi S tau N / (2 fs)` also advances from chirp to chirp.
        A range peak's phase then advances with `2 pi tau (s_d f0 + S N / (2 fs))
        = s_d 2 pi tau (f0 + s_d S N / (2 fs))`: its sign is s_d and its carrier 75.74 GHz for
        the cascade at s_d = -1 (with 78.26 GHz every velocity of such a board reads 3.3 % low).
        """
        if doppler_sign not in (1, -1):
            raise ValueError(f"doppler_sign: expected +1 or -1, found {doppler_sign!r}")
        return self.start_frequency + doppler_sign * self.frequency_slope * (
            0.5 * self.num_adc_samples_per_chirp / self.adc_sample_frequency
        )

    @property
    def doppler_wavelength(self) -> float:
        return SPEED_OF_LIGHT / self.doppler_frequency

    def doppler_wavelength_for(self, doppler_sign: int = 1) -> float:
        """c / `doppler_frequency_for(doppler_sign)` (m)."""
        return SPEED_OF_LIGHT / self.doppler_frequency_for(doppler_sign)

    @property
    def range_resolution(self) -> float:
        """c * fs / (2 * S * N): the range spanned by one range-FFT bin (m)."""
        return (
            SPEED_OF_LIGHT
            * self.adc_sample_frequency
            / (2.0 * self.frequency_slope * self.num_adc_samples_per_chirp)
        )

    @property
    def max_range(self) -> float:
        return self.range_resolution * self.num_adc_samples_per_chirp

    @property
    def velocity_resolution(self) -> float:
        """lambda_D / (2 * L * T_loop): one Doppler bin in radial velocity (m/s)."""
        return self.velocity_resolution_for(1)

    def velocity_resolution_for(self, doppler_sign: int = 1) -> float:
        """`velocity_resolution` at the slow-time carrier of `doppler_sign`'s board (m/s)."""
        lam = self.doppler_wavelength_for(doppler_sign)
        return lam / (2.0 * self.num_chirps_per_frame * self.loop_period)

    @property
    def max_unambiguous_velocity(self) -> float:
        """lambda_D / (4 * T_loop): radial speeds beyond +- this alias (m/s).

        1.99 m/s for the cascade waveform; the Coloradar paper's 2.02 m/s uses c / f0.
        """
        return self.max_unambiguous_velocity_for(1)

    def max_unambiguous_velocity_for(self, doppler_sign: int = 1) -> float:
        """`max_unambiguous_velocity` at the slow-time carrier of `doppler_sign`'s board (m/s)."""
        return self.doppler_wavelength_for(doppler_sign) / (4.0 * self.loop_period)


@dataclass(frozen=True)
class AntennaConfig:
    """`cascade/antenna_cfg.txt`: element positions in half-wavelengths at `design_frequency`.

    `rx_positions[q] = (az, el)`, `tx_positions[m] = (az, el)`, integers, file order.
    """

    num_rx: int
    num_tx: int
    design_frequency: float  # Hz (the file stores GHz)
    rx_positions: np.ndarray  # (num_rx, 2) int
    tx_positions: np.ndarray  # (num_tx, 2) int

    @property
    def element_spacing(self) -> float:
        """d: half a wavelength at the design frequency (m)."""
        return 0.5 * SPEED_OF_LIGHT / self.design_frequency

    def virtual_positions(self) -> np.ndarray:
        """(num_tx * num_rx, 2) virtual-element (az, el) in half-wavelengths, tx-major order."""
        pos = self.tx_positions[:, None, :] + self.rx_positions[None, :, :]
        return pos.reshape(-1, 2)


@dataclass(frozen=True)
class Transform:
    """A rigid transform T_parent_child: maps child-frame points into the parent frame.

    `p_parent = R(quaternion_xyzw) @ p_child + translation`.
    """

    translation: np.ndarray  # (3,)
    quaternion_xyzw: np.ndarray  # (4,), unit, scalar-last

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation matrix of the (normalised) quaternion."""
        x, y, z, w = np.asarray(self.quaternion_xyzw, dtype=np.float64) / np.linalg.norm(
            self.quaternion_xyzw
        )
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.translation
        return T


@dataclass(frozen=True)
class PhaseFrequencyCalib:
    """`cascade/phase_frequency_calib.txt`: per-virtual-channel phase and frequency errors.

    Correction on raw samples (docs/design.md §4, step 2), with P = phase_calibration,
    F = frequency_calibration:
    `x[tx, rx, :, n] *= (P[0, 0] / P[tx, rx])
        * exp(-j 2 pi (F[tx, rx] - F[0, 0]) (slope / cal_slope) (cal_fs / fs) n / N)`.
    """

    num_tx: int
    num_rx: int
    frequency_slope: float  # Hz/s, slope at which the calibration was measured
    sampling_rate: float  # Hz, ADC rate at which the calibration was measured
    frequency_calibration: np.ndarray  # (num_tx, num_rx) float64, in FFT bins
    phase_calibration: np.ndarray  # (num_tx, num_rx) complex128


@dataclass(frozen=True)
class CouplingCalib:
    """`cascade/coupling_calib.txt`: antenna coupling after the range FFT, (tx, rx, range).

    `num_range_bins` may be below the range FFT size: the real release stores the first 128 of
    256 bins (the positive-frequency half); the coupling is subtracted on those bins only.
    """

    num_tx: int
    num_rx: int
    num_range_bins: int
    num_doppler_bins: int
    data: np.ndarray  # (num_tx, num_rx, num_range_bins) complex128


@dataclass(frozen=True)
class HeatmapConfig:
    """`cascade/heatmap_cfg.txt`: the bins of the stored (unused by the net) heatmaps."""

    num_range_bins: int
    num_elevation_bins: int
    num_azimuth_bins: int
    range_bin_width: float
    azimuth_bins: np.ndarray  # (num_azimuth_bins,) rad
    elevation_bins: np.ndarray  # (num_elevation_bins,) rad


RADAR_CONVENTION_SIGNS = ("array_phase_sign", "array_phase_sign_elevation", "doppler_sign")
IQ_ORDERS = ("IQ", "QI")


@dataclass(frozen=True)
class RadarConventions:
    """Sign conventions of a board's ADC data (docs/design.md §3; docs/conventions.md).

    With s_az = `array_phase_sign`, s_el = `array_phase_sign_elevation`, s_d = `doppler_sign`, a
    scatterer at range r along unit direction u gives on virtual element (tx m, rx q), loop l,
    ADC sample n (t = n / fs) the complex sample

        a exp(+j (2 pi S tau t + s_d 2 pi f0 tau + (2 pi / lambda)(s_az u_y y_mq + s_el u_z z_mq)))

    (tau = 2 r / c with r at the chirp start (l M + m) Tc, so s_d also signs the TDM-MIMO phase
    across the TX slots of a loop), stored as int16 pairs (I, Q) = (Re, Im) when
    `iq_order == "IQ"` and (Q, I) when `"QI"`. The default (+1, +1, +1, "IQ") is the simulator's
    convention (docs/design.md §3). Reading QI data as IQ gives `Q + j I = j conj(I + j Q)`:
    every phase, the beat tone's included, changes sign, so the range peaks land in the upper
    (negative frequency) half of the range FFT.

    Raises:
        ValueError: a sign other than +1/-1 or an I/Q order other than "IQ"/"QI" (the message
            names the field, what was expected and what was found).
    """

    array_phase_sign: int = 1
    array_phase_sign_elevation: int = 1
    doppler_sign: int = 1
    iq_order: str = "IQ"

    def __post_init__(self):
        for name in RADAR_CONVENTION_SIGNS:
            value = getattr(self, name)
            # bool is an int subclass: True would pass `value in (1, -1)` silently.
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, np.integer))
                or value not in (1, -1)
            ):
                raise ValueError(f"RadarConventions.{name}: expected +1 or -1, found {value!r}")
            object.__setattr__(self, name, int(value))
        if not isinstance(self.iq_order, str) or self.iq_order not in IQ_ORDERS:
            raise ValueError(
                f"RadarConventions.iq_order: expected one of {IQ_ORDERS}, found {self.iq_order!r}"
            )

    @property
    def is_default(self) -> bool:
        return self == RadarConventions()

    @property
    def iq_index(self) -> tuple[int, int]:
        """(index of I, index of Q) in a stored int16 pair: (0, 1) for "IQ", (1, 0) for "QI"."""
        return (1, 0) if self.iq_order == "QI" else (0, 1)

    def to_dict(self) -> dict:
        """The four fields as a JSON-ready dict (`from_dict` inverts it)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RadarConventions:
        """Strict inverse of `to_dict`: exactly the four keys.

        Raises:
            ValueError: not a dict, missing or unknown keys, or invalid values.
        """
        if not isinstance(d, dict):
            raise ValueError(f"RadarConventions: expected a JSON object, found {type(d).__name__}")
        expected = {f.name for f in fields(cls)}
        if set(d) != expected:
            missing, extra = sorted(expected - set(d)), sorted(set(d) - expected)
            raise ValueError(
                f"RadarConventions: expected keys {sorted(expected)}, found {sorted(d)} "
                f"(missing {missing}, unknown {extra})"
            )
        return cls(**d)


@dataclass(frozen=True)
class Calib:
    """Everything under `calib/` that this project uses."""

    waveform: Waveform
    antenna: AntennaConfig
    phase_frequency: PhaseFrequencyCalib
    coupling: CouplingCalib
    transforms: dict[str, Transform] = field(default_factory=dict)  # "base_to_cascade", ...
    heatmap: HeatmapConfig | None = None
    conventions: RadarConventions = RadarConventions()  # calib/cascade/conventions.json

    @property
    def T_base_cascade(self) -> Transform:
        return self.transforms["base_to_cascade"]

    @property
    def T_base_imu(self) -> Transform:
        return self.transforms["base_to_imu"]


@dataclass(frozen=True)
class ImuData:
    """`imu/`: specific force and angular rate in the IMU frame."""

    timestamps: np.ndarray  # (M,) float64 Unix s
    accel: np.ndarray  # (M, 3) m/s^2
    gyro: np.ndarray  # (M, 3) rad/s


@dataclass(frozen=True)
class GroundTruth:
    """`groundtruth/`: pose of the base frame in the world frame, T_world_base."""

    timestamps: np.ndarray  # (K,) float64 Unix s
    positions: np.ndarray  # (K, 3) m
    quaternions_xyzw: np.ndarray  # (K, 4) scalar-last
