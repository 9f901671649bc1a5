"""The simulated set's calibration: channel errors, coupling, extrinsics (docs/design.md §3 and §9).

One calibration serves the whole simulated set (as one `calib/` folder serves real Coloradar),
deterministic from `CALIB_SEED`. The receiver errors the simulator applies to the signal are
exactly those written to the files, so the preprocessing's calibration inverts them:

- phase/gain: P[m, q] = |P0| 10^(g/20) exp(j phi), with a gain and phase per (TX chip, RX chip)
  pair (the four AWR2243 of the cascade each own 3 TX and 4 RX) plus a smaller per-channel part;
- frequency: F[m, q] in FFT bins *at the calibration's slope and sampling rate*, from a per-chip
  and per-channel path delay: F = S_cal dtau N / fs_cal + the bin of the calibration target. The
  calibration was measured with another chirp (`CALIBRATION_SLOPE`, `CALIBRATION_SAMPLING_RATE`),
  so docs/design.md §3's scaling `(slope / cal_slope)(cal_fs / fs)` is exercised;
- coupling: TX->RX leakage (a few tones at 5-35 cm: board traces and the radome) and a small DC
  offset per channel, constant over chirps. The file holds its range FFT *with the range window
  of the default cube* (`egovel_jax.radar.CubeConfig().range_window`): the preprocessing
  subtracts it after its windowed range FFT, so the two must use the same window.

Extrinsics: the cascade sits in front of and below the base origin, tilted 1.6 degrees down; the
IMU is mounted upside down and turned 90 degrees (R_base_imu = Rz(90) Rx(180), plus a fraction
of a degree of misalignment), so every transform of the pipeline is exercised. Other mountings
(`IMU_MOUNTINGS`) make a set whose IMU sits otherwise, with the same misalignment on top.

What the files do not tell (per calibration seed, like the files): the rig's true cascade pose
differs from the written one by `extrinsic_error` (0.5-1 degree, 1-2 cm; used when
`SimConfig.extrinsic_error` is on), and each antenna element has its own pattern
(`element_patterns`, zero on boresight where the phase calibration was measured; used when
`SimConfig.element_patterns` is on).

ADC level: `adc_scale` multiplies everything ahead of the ADC (signal, thermal noise, the
coupling); the calib files then hold the coupling and the |P| measured at that level, as a real
board's calibration would. The correction only uses ratios of P, so it is unchanged.

The calib folder is per set: a set made with another mounting or ADC level has another calib,
and `ensure_calib` refuses to mix them in one folder.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..coloradar import read_calib, write_calib
from ..coloradar.types import Calib, HeatmapConfig, Transform
from ..radar import CubeConfig, ti_cascade_calib, window
from .fmcw import ElementPatterns, ReceiverModel
from .paths import RadarModel

log = logging.getLogger("egovel_jax.sim")

CALIB_SEED = 20210228
CALIBRATION_SLOPE = 60.0e12  # Hz/s of the chirp the phase/frequency calibration was measured with
CALIBRATION_SAMPLING_RATE = 10.0e6  # Hz
_P_MAGNITUDE = 1.5e4  # |P| as a corner-reflector measurement would give (ADC counts)
_CAL_TARGET_BIN = 23.0  # range bin of the calibration corner reflector


def _transform(t, yaw_pitch_roll_deg) -> Transform:
    q = Rotation.from_euler("ZYX", yaw_pitch_roll_deg, degrees=True).as_quat()
    return Transform(np.asarray(t, np.float64), q)


#: R_base_imu of each IMU mounting (before the common fraction-of-a-degree misalignment):
#: "default": upside down and turned 90 degrees, Rz(90) Rx(180) (IMU z down, x to the left);
#: "upside_down": upside down only, Rx(180) (IMU x forward, y right, z down);
#: "rotated": on its side, Rz(30) Ry(-90) (IMU x up, its y and z 30 degrees off the base's
#: horizontal axes), so gravity reads along the IMU's x axis;
#: "upright": aligned with the base frame (z up).
IMU_MOUNTINGS: dict[str, Rotation] = {
    "default": Rotation.from_euler("Z", 90, degrees=True)
    * Rotation.from_euler("X", 180, degrees=True),
    "upside_down": Rotation.from_euler("X", 180, degrees=True),
    "rotated": Rotation.from_euler("Z", 30, degrees=True)
    * Rotation.from_euler("Y", -90, degrees=True),
    "upright": Rotation.identity(),
}


def imu_mounting_rotation(imu_mounting: str) -> Rotation:
    """R_base_imu of a mounting (`IMU_MOUNTINGS`), without the misalignment.

    Raises:
        ValueError: an unknown mounting.
    """
    if imu_mounting not in IMU_MOUNTINGS:
        raise ValueError(
            f"imu_mounting: expected one of {list(IMU_MOUNTINGS)}, found {imu_mounting!r}"
        )
    return IMU_MOUNTINGS[imu_mounting]


def sim_transforms(imu_mounting: str = "default") -> dict[str, Transform]:
    """T_base_sensor for the rig (maps sensor-frame points into the base frame).

    Args:
        imu_mounting: how the IMU is mounted (`IMU_MOUNTINGS`); the misalignment of 0.4, -0.25,
            0.3 degrees (ZYX) is applied on top of every mounting.
    """
    mount = imu_mounting_rotation(imu_mounting)
    imu_q = (mount * Rotation.from_euler("ZYX", [0.4, -0.25, 0.3], degrees=True)).as_quat()
    return {
        "base_to_cascade": _transform([0.105, -0.015, -0.07], [0.8, 1.6, -0.4]),
        "base_to_imu": Transform(np.array([-0.045, 0.03, -0.115]), imu_q),
        "base_to_lidar": _transform([0.0, 0.0, 0.09], [0.3, 0.0, 0.0]),
        "base_to_single_chip": _transform([0.1, 0.09, -0.05], [-0.5, 1.0, 0.2]),
        "base_to_vicon": _transform([-0.02, 0.0, 0.18], [0.0, 0.0, 0.0]),
    }


#: The rig as built differs from the calib files (`SimConfig.extrinsic_error`): the cascade is
#: turned by U(0.5, 1.0) degrees about a random axis and moved by U(1, 2) cm in a random
#: direction from its written base_to_cascade, as a hand-measured or CAD extrinsic would be.
EXTRINSIC_ERROR_DEG = (0.5, 1.0)
EXTRINSIC_ERROR_M = (0.01, 0.02)


def extrinsic_error(calib_seed: int = CALIB_SEED) -> tuple[np.ndarray, np.ndarray]:
    """(R_delta (3, 3), dp (3,)) of the rig: the simulated cascade pose in the base frame is
    R_bc_true = R_bc R_delta, p_bc_true = p_bc + dp, with (R_bc, p_bc) the written one.

    One per calibration (a rig, like its calib files), from `calib_seed`.
    """
    rng = np.random.default_rng([calib_seed, 23])
    axis = rng.normal(size=3)
    angle = np.deg2rad(rng.uniform(*EXTRINSIC_ERROR_DEG))
    R = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
    d = rng.normal(size=3)
    return R, d / np.linalg.norm(d) * rng.uniform(*EXTRINSIC_ERROR_M)


def element_patterns(calib_seed: int = CALIB_SEED) -> ElementPatterns:
    """The board's per-element pattern residuals (`fmcw.ElementPatterns`), from `calib_seed`:
    the phase calibration in the calib files was measured on boresight, where they vanish."""
    wf = ti_cascade_calib().waveform
    return ElementPatterns.draw(np.random.default_rng([calib_seed, 29]), wf.num_tx, wf.num_rx)


def _heatmap(range_resolution: float) -> HeatmapConfig:
    return HeatmapConfig(
        num_range_bins=128,
        num_elevation_bins=32,
        num_azimuth_bins=128,
        range_bin_width=2.0 * range_resolution,
        azimuth_bins=np.deg2rad(np.linspace(-70.0, 70.0, 128)),
        elevation_bins=np.deg2rad(np.linspace(-20.0, 20.0, 32)),
    )


def simulated_calib(
    calib_seed: int = CALIB_SEED,
    radar: RadarModel | None = None,
    range_window: str | None = None,
    *,
    imu_mounting: str = "default",
    adc_scale: float = 1.0,
) -> tuple[Calib, ReceiverModel]:
    """The calibration and the receiver model that produced it.

    Args:
        calib_seed: seed of the channel errors and coupling.
        radar: gives the thermal noise level of the receiver (default `RadarModel()`).
        range_window: window the coupling signature is measured with (default: the default
            cube's range window).
        imu_mounting: the IMU mounting written to `transforms/base_to_imu.txt`
            (`IMU_MOUNTINGS`).
        adc_scale: gain ahead of the ADC: scales the thermal noise, the coupling and |P| (the
            signal is scaled by the caller, `SequenceSimulator.adc_frame`).

    Raises:
        ValueError: an unknown mounting or a non-positive `adc_scale`.

    Returns:
        (calib, receiver): `calib` is what `write_calib` writes; `receiver` applies the same
        errors to synthesized samples.
    """
    radar = RadarModel() if radar is None else radar
    if not (np.isfinite(adc_scale) and adc_scale > 0):
        raise ValueError(f"adc_scale: expected a finite value > 0, found {adc_scale}")
    transforms = sim_transforms(imu_mounting)
    rng = np.random.default_rng([calib_seed, 17])
    base = ti_cascade_calib()
    wf = base.waveform
    M, Q, N = wf.num_tx, wf.num_rx, wf.num_adc_samples_per_chirp
    tx_chip, rx_chip = np.arange(M) // 3, np.arange(Q) // 4

    chip_gain_db = rng.normal(0.0, 1.0, (4, 4))
    chip_phase = rng.uniform(-np.pi, np.pi, (4, 4))
    chip_delay = rng.normal(0.0, 0.25, (4, 4))  # in calibration FFT bins
    gain_db = chip_gain_db[tx_chip[:, None], rx_chip[None, :]] + rng.normal(0.0, 0.4, (M, Q))
    phase = chip_phase[tx_chip[:, None], rx_chip[None, :]] + rng.normal(0.0, 0.25, (M, Q))
    P = adc_scale * _P_MAGNITUDE * 10 ** (gain_db / 20) * np.exp(1j * phase)
    F = (
        _CAL_TARGET_BIN
        + chip_delay[tx_chip[:, None], rx_chip[None, :]]
        + rng.normal(0.0, 0.03, (M, Q))
    )

    # Leakage in the calibrated domain: stronger between nearby TX and RX.
    ant = base.antenna
    sep = np.abs(ant.tx_positions[:, None, 0] - ant.rx_positions[None, :, 0]) + 1.0
    n = np.arange(N)
    coupling = np.zeros((M, Q, N), np.complex128)
    for r_lo, r_hi, amp in ((0.04, 0.12, 400.0), (0.12, 0.2, 120.0), (0.25, 0.35, 60.0)):
        r = rng.uniform(r_lo, r_hi, (M, Q))
        f = 2.0 * r * wf.frequency_slope / 299_792_458.0 / wf.adc_sample_frequency
        a = amp * (6.0 / (6.0 + sep)) * 10 ** (rng.normal(0, 2.0, (M, Q)) / 20)
        a = a * np.exp(1j * rng.uniform(0, 2 * np.pi, (M, Q)))
        coupling += a[:, :, None] * np.exp(2j * np.pi * f[:, :, None] * n[None, None, :])
    coupling += (rng.normal(0, 6.0, (M, Q)) + 1j * rng.normal(0, 6.0, (M, Q)))[:, :, None]
    coupling *= adc_scale

    win = window(range_window or CubeConfig().range_window, N)
    coupling_spectrum = np.fft.fft(coupling * win[None, None, :], axis=-1)

    calib = ti_cascade_calib(
        phase_calibration=P,
        frequency_calibration=F,
        calibration_slope=CALIBRATION_SLOPE,
        calibration_sampling_rate=CALIBRATION_SAMPLING_RATE,
        coupling=coupling_spectrum,
        transforms=transforms,
    )
    calib = dataclasses.replace(calib, heatmap=_heatmap(wf.range_resolution))
    ratio = (wf.frequency_slope / CALIBRATION_SLOPE) * (
        CALIBRATION_SAMPLING_RATE / wf.adc_sample_frequency
    )
    receiver = ReceiverModel(
        gain=P / P[0, 0],
        frequency_offset=(F - F[0, 0]) * ratio,
        coupling=coupling,
        noise_std=radar.noise_std * adc_scale,
    )
    return calib, receiver


def calib_matches(calib_dir: str | Path, calib: Calib, rtol: float = 1e-9) -> tuple[bool, str]:
    """Whether the calib folder on disk holds `calib` (True, "") or why not (False, reason)."""
    try:
        disk = read_calib(calib_dir)
    except (OSError, ValueError) as e:
        return False, f"cannot read it: {e}"
    if disk.waveform != calib.waveform:
        return False, "waveform_cfg.txt differs"
    checks = [
        ("antenna_cfg.txt", disk.antenna.tx_positions, calib.antenna.tx_positions),
        ("antenna_cfg.txt", disk.antenna.rx_positions, calib.antenna.rx_positions),
        (
            "phase_frequency_calib.txt",
            disk.phase_frequency.phase_calibration,
            calib.phase_frequency.phase_calibration,
        ),
        (
            "phase_frequency_calib.txt",
            disk.phase_frequency.frequency_calibration,
            calib.phase_frequency.frequency_calibration,
        ),
        ("coupling_calib.txt", disk.coupling.data, calib.coupling.data),
    ]
    for name, a, b in checks:
        if np.shape(a) != np.shape(b) or not np.allclose(a, b, rtol=rtol, atol=1e-9):
            return False, f"{name} differs"
    for key in ("base_to_cascade", "base_to_imu"):
        a, b = disk.transforms[key], calib.transforms[key]
        if not (
            np.allclose(a.translation, b.translation)
            and np.allclose(a.quaternion_xyzw, b.quaternion_xyzw)
        ):
            return False, f"transforms/{key}.txt differs"
    return True, ""


def ensure_calib(out_root: str | Path, calib: Calib, force: bool = False) -> Path:
    """Write `out_root/calib` if absent (or with `force`); otherwise check it holds `calib`.

    Raises:
        FileExistsError: an existing calib folder differs (names the file; pass force).
    """
    d = Path(out_root) / "calib"
    if d.exists():
        ok, why = calib_matches(d, calib)
        if ok:
            return d
        if not force:
            hint = ""
            if why == "transforms/base_to_imu.txt differs":
                hint = (
                    " A set has one calib folder, so one IMU mounting: simulate another "
                    "SimConfig.imu_mounting under another root."
                )
            elif why in ("phase_frequency_calib.txt differs", "coupling_calib.txt differs"):
                hint = (
                    " A set has one calib folder, so one ADC level and calib seed: simulate "
                    "another SimConfig.adc_scale under another root."
                )
            raise FileExistsError(
                f"{d}: an existing calibration does not match the simulator's ({why}); the "
                f"sequences beside it were made with another calibration.{hint} Regenerate "
                f"with --force."
            )
        log.warning(
            "%s: replacing a different calibration (%s); regenerate every sequence "
            "beside it (--default-set --force)",
            d,
            why,
        )
    write_calib(d, calib)
    return d
