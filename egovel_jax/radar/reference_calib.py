"""The TI MMWCAS-RF-EVM cascade board as docs/design.md §3 describes it, built without any file.

`ti_cascade_calib()` returns a complete `Calib` (waveform, antenna positions, identity
phase/frequency calibration, zero coupling, identity transforms) that tests and the simulator
start from; every part can be overridden.

Waveform (docs/design.md §3): start 77 GHz, slope 79 MHz/us, 8 Msps, 256 samples, idle 5 us,
ADC start 3 us, ramp end 35 us, 16 loops of 12 TX. That gives Tc = 40 us, a loop of 480 us, a
range bin of c fs / (2 S N) = 0.0593 m, a Doppler bin of lambda / (2 L T_loop) = 0.254 m/s and an
unambiguous radial speed of +-lambda / (4 T_loop) = +-2.03 m/s.

Antenna positions: the TI cascade reference layout in half-wavelengths at F_design = 76.8 GHz.
"""

from __future__ import annotations

import numpy as np

from ..coloradar.types import (
    AntennaConfig,
    Calib,
    CouplingCalib,
    PhaseFrequencyCalib,
    Transform,
    Waveform,
)

#: TX (az, el) in half-wavelengths, file order (TX m fires m-th in each loop).
TI_CASCADE_TX_AZ = (11, 10, 9, 32, 28, 24, 20, 16, 12, 8, 4, 0)
TI_CASCADE_TX_EL = (6, 4, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0)
#: RX (az, el) in half-wavelengths, file order.
TI_CASCADE_RX_AZ = (11, 12, 13, 14, 50, 51, 52, 53, 46, 47, 48, 49, 0, 1, 2, 3)
TI_CASCADE_RX_EL = (0,) * 16
#: Frequency at which the element spacing is half a wavelength (Hz).
TI_CASCADE_DESIGN_FREQUENCY = 76.8e9


def ti_cascade_waveform(
    *,
    start_frequency: float = 77e9,
    frequency_slope: float = 79e12,
    adc_sample_frequency: float = 8e6,
    num_adc_samples_per_chirp: int = 256,
    num_chirps_per_frame: int = 16,
    idle_time: float = 5e-6,
    adc_start_time: float = 3e-6,
    ramp_end_time: float = 35e-6,
) -> Waveform:
    """The cascade waveform of docs/design.md §3 (SI units); keyword arguments override fields."""
    return Waveform(
        num_rx=16,
        num_tx=12,
        num_adc_samples_per_chirp=num_adc_samples_per_chirp,
        num_chirps_per_frame=num_chirps_per_frame,
        adc_sample_frequency=adc_sample_frequency,
        start_frequency=start_frequency,
        idle_time=idle_time,
        adc_start_time=adc_start_time,
        ramp_end_time=ramp_end_time,
        frequency_slope=frequency_slope,
    )


def ti_cascade_antenna() -> AntennaConfig:
    """The TI cascade reference antenna layout (12 TX, 16 RX, half-wavelengths at 76.8 GHz)."""
    return AntennaConfig(
        num_rx=16,
        num_tx=12,
        design_frequency=TI_CASCADE_DESIGN_FREQUENCY,
        rx_positions=np.stack([TI_CASCADE_RX_AZ, TI_CASCADE_RX_EL], axis=1).astype(np.int64),
        tx_positions=np.stack([TI_CASCADE_TX_AZ, TI_CASCADE_TX_EL], axis=1).astype(np.int64),
    )


def identity_transform() -> Transform:
    """T = identity (zero translation, quaternion xyzw = (0, 0, 0, 1))."""
    return Transform(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))


def ti_cascade_calib(
    *,
    waveform: Waveform | None = None,
    antenna: AntennaConfig | None = None,
    phase_calibration: np.ndarray | None = None,
    frequency_calibration: np.ndarray | None = None,
    calibration_slope: float | None = None,
    calibration_sampling_rate: float | None = None,
    coupling: np.ndarray | None = None,
    transforms: dict[str, Transform] | None = None,
) -> Calib:
    """A complete `Calib` for the cascade board of docs/design.md §3.

    Args:
        waveform: defaults to `ti_cascade_waveform()`.
        antenna: defaults to `ti_cascade_antenna()`.
        phase_calibration: (num_tx, num_rx) complex, the measured per-channel response P (the
            correction multiplies by P[0, 0] / P[tx, rx]); default all ones (no correction).
        frequency_calibration: (num_tx, num_rx) float, per-channel frequency offsets F in FFT bins
            (the correction removes F[tx, rx] - F[0, 0]); default zeros.
        calibration_slope, calibration_sampling_rate: the slope (Hz/s) and ADC rate (Hz) at
            which P and F were measured; default the waveform's own.
        coupling: (num_tx, num_rx, num_range_bins) complex coupling signature, in the units of the
            windowed range FFT (see `egovel_jax.radar.cube`); default zeros.
        transforms: default `base_to_cascade` and `base_to_imu` both identity.

    Raises:
        ValueError: an override has the wrong shape (the message names it, expected vs found).
    """
    wf = ti_cascade_waveform() if waveform is None else waveform
    ant = ti_cascade_antenna() if antenna is None else antenna
    ntx, nrx, ns = wf.num_tx, wf.num_rx, wf.num_adc_samples_per_chirp
    if (ant.num_tx, ant.num_rx) != (ntx, nrx):
        raise ValueError(
            f"antenna: {ant.num_tx} tx x {ant.num_rx} rx, but the waveform has {ntx} tx x {nrx} rx"
        )

    def _checked(name: str, value, shape, dtype, default):
        if value is None:
            return default
        arr = np.asarray(value, dtype=dtype)
        if arr.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, found {arr.shape}")
        return arr

    phase = _checked(
        "phase_calibration",
        phase_calibration,
        (ntx, nrx),
        np.complex128,
        np.ones((ntx, nrx), np.complex128),
    )
    if np.any(phase == 0):
        raise ValueError("phase_calibration: entries must be non-zero (the correction divides)")
    freq = _checked(
        "frequency_calibration",
        frequency_calibration,
        (ntx, nrx),
        np.float64,
        np.zeros((ntx, nrx), np.float64),
    )
    coup = _checked(
        "coupling", coupling, (ntx, nrx, ns), np.complex128, np.zeros((ntx, nrx, ns), np.complex128)
    )
    pf = PhaseFrequencyCalib(
        num_tx=ntx,
        num_rx=nrx,
        frequency_slope=wf.frequency_slope if calibration_slope is None else calibration_slope,
        sampling_rate=(
            wf.adc_sample_frequency
            if calibration_sampling_rate is None
            else calibration_sampling_rate
        ),
        frequency_calibration=freq,
        phase_calibration=phase,
    )
    cp = CouplingCalib(
        num_tx=ntx,
        num_rx=nrx,
        num_range_bins=ns,
        num_doppler_bins=wf.num_chirps_per_frame,
        data=coup,
    )
    tfs = (
        {"base_to_cascade": identity_transform(), "base_to_imu": identity_transform()}
        if transforms is None
        else dict(transforms)
    )
    return Calib(waveform=wf, antenna=ant, phase_frequency=pf, coupling=cp, transforms=tfs)
