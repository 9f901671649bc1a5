"""IMU noise models for the filter, from datasheets (docs/design.md §12: not from our simulator).

The filter needs four continuous-time densities (white noise and bias random walk of the gyro
and the accelerometer) and, for its initial covariance, the 1-sigma turn-on bias. Each preset
states where every number comes from. Conversions used throughout:

- deg/s/sqrt(Hz) -> rad/s/sqrt(Hz): x pi/180 (0.005 deg/s/sqrt(Hz) = 8.7266e-5 rad/s/sqrt(Hz));
- ug/sqrt(Hz) -> m/s^2/sqrt(Hz): x 1e-6 g0, g0 = 9.80665 m/s^2 (25 ug = 2.4517e-4 m/s^2);
- deg/h -> rad/s: x pi/180/3600 (8 deg/h = 3.8785e-5 rad/s); mg -> m/s^2: x 1e-3 g0.

Two choices are the same for every preset and are stated here once:

1. **White noise: a field factor over the datasheet.** Datasheet densities are measured on a
   bench, still and at constant temperature. On a walking or riding rig the accelerometer and
   gyro also see vibration, temperature transients and the flicker (bias instability) noise the
   filter's white-plus-random-walk model lacks. Allan-variance studies of mounted IMUs
   (e.g. the Kalibr IMU noise-model notes, the field values LIO-SAM publishes for its
   3DM-GX5-25) report field densities several times the datasheet's. We take a factor of 3
   for a housed, factory-calibrated tactical unit and 6 for a bare consumer MEMS board
   (unisolated, more vibration-sensitive), and store the factor in the preset.
2. **Bias random walk from the bias instability.** Datasheets give a bias instability B (the
   floor of the Allan deviation), not a random walk. A rate random walk of density K has the
   Allan deviation K sqrt(tau / 3); we choose K so that it reaches B at tau_B = 100 s, the usual
   position of the Allan minimum for MEMS of these grades: K = B sqrt(3 / tau_B). This keeps
   the bias free to move as much as the instability says over the minutes of a sequence.

The turn-on bias 1-sigma is the datasheet's initial-bias figure (a +- bound there; taking it as
1 sigma is conservative) or, for consumer parts, a typical residual after the usual at-rest
calibration at power-up (their raw zero-rate offsets are bounds of +-1 deg/s and more).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "G0",
    "IMU_PRESETS",
    "ImuNoisePreset",
    "bias_random_walk_from_instability",
    "deg_per_hour",
    "deg_per_s",
    "imu_preset",
    "micro_g",
    "milli_g",
    "white_noise_from_data",
    "bias_scale_from_floor",
    "MIN_SAMPLES_FOR_FLOOR",
    "MAX_BIAS_SCALE",
]

#: Standard gravity (m/s^2), the g of datasheets' ug and mg.
G0 = 9.80665
#: Averaging time (s) at which the derived random walk equals the bias instability.
BIAS_INSTABILITY_TAU = 100.0


def deg_per_s(x: float) -> float:
    """deg/s (or deg/s/sqrt(Hz)) -> rad/s (rad/s/sqrt(Hz))."""
    return x * math.pi / 180.0


def deg_per_hour(x: float) -> float:
    """deg/h -> rad/s."""
    return x * math.pi / 180.0 / 3600.0


def micro_g(x: float) -> float:
    """ug (or ug/sqrt(Hz)) -> m/s^2 (m/s^2/sqrt(Hz))."""
    return x * 1e-6 * G0


def milli_g(x: float) -> float:
    """mg -> m/s^2."""
    return x * 1e-3 * G0


def bias_random_walk_from_instability(
    instability: float, tau: float = BIAS_INSTABILITY_TAU
) -> float:
    """Random-walk density K whose Allan deviation K sqrt(tau/3) equals `instability` at `tau`.

    Args:
        instability: bias instability (rad/s or m/s^2).
        tau: averaging time of the Allan minimum (s).

    Returns:
        K in rad/s^2/sqrt(Hz) (or m/s^3/sqrt(Hz)).
    """
    if not tau > 0:
        raise ValueError(f"tau: expected > 0 s, found {tau}")
    return instability * math.sqrt(3.0 / tau)


class ImuNoisePreset(NamedTuple):
    """An IMU's noise model for the filter (continuous densities) and its turn-on biases.

    Attributes:
        name: preset name (`imu_preset` key).
        gyro_noise_density: rad/s/sqrt(Hz), white rate noise.
        accel_noise_density: m/s^2/sqrt(Hz), white specific-force noise.
        gyro_bias_random_walk: rad/s^2/sqrt(Hz).
        accel_bias_random_walk: m/s^3/sqrt(Hz).
        gyro_bias_std: rad/s, turn-on bias 1 sigma per axis (initial covariance).
        accel_bias_std: m/s^2, turn-on bias 1 sigma per axis (initial covariance).
        field_factor: the factor applied to the datasheet white densities (module docstring).
        source: where each number comes from.
    """

    name: str
    gyro_noise_density: float
    accel_noise_density: float
    gyro_bias_random_walk: float
    accel_bias_random_walk: float
    gyro_bias_std: float
    accel_bias_std: float
    field_factor: float
    source: str

    def filter_kwargs(self) -> dict[str, float]:
        """The noise densities as keyword arguments of `egovel_jax.ekf.make_params`."""
        return {
            "gyro_noise_density": self.gyro_noise_density,
            "accel_noise_density": self.accel_noise_density,
            "gyro_bias_random_walk": self.gyro_bias_random_walk,
            "accel_bias_random_walk": self.accel_bias_random_walk,
        }

    def with_floor(self, gyro_density, accel_density) -> ImuNoisePreset:
        """The preset with each white density at least the given per-axis floor ((3,) arrays:
        the densities become per axis, as `egovel_jax.ekf.make_params` accepts them)."""
        return self._replace(
            gyro_noise_density=np.maximum(self.gyro_noise_density, np.asarray(gyro_density)),
            accel_noise_density=np.maximum(self.accel_noise_density, np.asarray(accel_density)),
        )

    def with_bias_scale(self, factor: float) -> ImuNoisePreset:
        """The preset with its turn-on bias stds and bias random walks multiplied by `factor`
        (`bias_scale_from_floor`)."""
        f = float(factor)
        return self._replace(
            gyro_bias_std=self.gyro_bias_std * f,
            accel_bias_std=self.accel_bias_std * f,
            gyro_bias_random_walk=self.gyro_bias_random_walk * f,
            accel_bias_random_walk=self.accel_bias_random_walk * f,
        )

    def init_kwargs(self) -> dict[str, float]:
        """The turn-on bias stds as keyword arguments of `egovel_jax.ekf.init_from_data`."""
        return {"gyro_bias_std": self.gyro_bias_std, "accel_bias_std": self.accel_bias_std}


def _gx5_25() -> ImuNoisePreset:
    # MicroStrain 3DM-GX5-25 datasheet (8400-0093): gyro noise density 0.005 deg/s/sqrt(Hz),
    # bias instability 8 deg/h, initial bias error +-0.04 deg/s; accelerometer noise density
    # 25 ug/sqrt(Hz), bias instability 0.04 mg, initial bias error +-0.002 g.
    k = 3.0
    return ImuNoisePreset(
        name="3dm-gx5-25",
        gyro_noise_density=k * deg_per_s(0.005),
        accel_noise_density=k * micro_g(25.0),
        gyro_bias_random_walk=bias_random_walk_from_instability(deg_per_hour(8.0)),
        accel_bias_random_walk=bias_random_walk_from_instability(milli_g(0.04)),
        gyro_bias_std=deg_per_s(0.04),
        accel_bias_std=milli_g(2.0),
        field_factor=k,
        source=(
            "MicroStrain 3DM-GX5-25 datasheet: gyro 0.005 deg/s/sqrt(Hz), bias instability "
            "8 deg/h, initial bias +-0.04 deg/s; accel 25 ug/sqrt(Hz), bias instability "
            "0.04 mg, initial bias +-2 mg. White densities x3 (field factor: vibration, "
            "temperature, flicker); bias random walks K = B sqrt(3/100 s) from the "
            "instabilities; turn-on 1 sigma = the initial-bias bounds."
        ),
    )


def _consumer_mems() -> ImuNoisePreset:
    # Bosch BMI088 datasheet (the consumer / drone MEMS class, like MPU-6000): gyro noise
    # density 0.014 deg/s/sqrt(Hz), accelerometer 175 ug/sqrt(Hz). Zero-rate offset +-1 deg/s
    # and zero-g offset +-20 mg are bounds; after the usual at-rest calibration at power-up
    # the residual turn-on bias is taken as 0.2 deg/s and 8 mg (0.08 m/s^2) 1 sigma. The
    # datasheet gives no bias instability: 40 deg/h and 0.4 mg are typical Allan minima of
    # this class (5x and 10x the tactical unit's).
    k = 6.0
    return ImuNoisePreset(
        name="consumer-mems",
        gyro_noise_density=k * deg_per_s(0.014),
        accel_noise_density=k * micro_g(175.0),
        gyro_bias_random_walk=bias_random_walk_from_instability(deg_per_hour(40.0)),
        accel_bias_random_walk=bias_random_walk_from_instability(milli_g(0.4)),
        gyro_bias_std=deg_per_s(0.2),
        accel_bias_std=milli_g(8.0),
        field_factor=k,
        source=(
            "Bosch BMI088 datasheet (consumer MEMS class): gyro 0.014 deg/s/sqrt(Hz), accel "
            "175 ug/sqrt(Hz), white densities x6 (field factor of an unisolated board); bias "
            "instabilities 40 deg/h and 0.4 mg (typical of the class; not in the datasheet), "
            "random walks K = B sqrt(3/100 s); turn-on 1 sigma 0.2 deg/s and 8 mg (residual "
            "after an at-rest power-up calibration; the raw offsets are bounded by +-1 deg/s "
            "and +-20 mg)."
        ),
    )


#: The presets by name.
IMU_PRESETS: dict[str, ImuNoisePreset] = {p.name: p for p in (_gx5_25(), _consumer_mems())}


def imu_preset(name: str) -> ImuNoisePreset:
    """The preset called `name` (case-insensitive).

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    key = str(name).strip().lower()
    if key not in IMU_PRESETS:
        raise ValueError(f"imu preset: expected one of {sorted(IMU_PRESETS)}, found {name!r}")
    return IMU_PRESETS[key]


#: Fewer IMU samples than this give no data floor (`white_noise_from_data` needs a stream).
MIN_SAMPLES_FOR_FLOOR = 50


def white_noise_from_data(timestamps, gyro, accel) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis white-noise densities that an IMU stream itself shows, from its second
    differences.

    For white noise of density s sampled at f_s, one sample has the standard deviation
    s sqrt(f_s), and the second difference x[k+1] - 2 x[k] + x[k-1] the standard deviation
    s sqrt(6 f_s). A platform's motion hardly enters a second difference over 5 ms (a 2 Hz
    sway of 1 rad/s adds 4e-3 rad/s to it), so its spread is the noise floor of the stream as
    mounted, vibration included:

        s_i = 1.4826 MAD(x_i[k+1] - 2 x_i[k] + x_i[k-1]) / sqrt(6 f_s),   f_s = 1 / median(dt)

    (MAD: the median absolute deviation, robust to heel strikes and dropped samples). A
    datasheet's density is a bench figure; on the simulated longboard deck the stream shows
    tens of times the tactical preset's accelerometer density. Fusion uses max(preset, s_i) per
    axis (`ImuNoisePreset.with_floor`): the filter is never more confident than the stream
    allows.

    Args:
        timestamps: (M,) s, increasing. gyro: (M, 3) rad/s. accel: (M, 3) m/s^2.

    Returns:
        (gyro density (3,) rad/s/sqrt(Hz), accel density (3,) m/s^2/sqrt(Hz)).

    Raises:
        ValueError: fewer than `MIN_SAMPLES_FOR_FLOOR` samples, shapes that disagree, or
            stamps that do not increase.
    """
    t = np.asarray(timestamps, np.float64)
    gyro, accel = np.asarray(gyro, np.float64), np.asarray(accel, np.float64)
    if t.ndim != 1 or t.size < MIN_SAMPLES_FOR_FLOOR:
        raise ValueError(
            f"timestamps: expected at least {MIN_SAMPLES_FOR_FLOOR} IMU samples, found "
            f"shape {t.shape}"
        )
    for name, x in (("gyro", gyro), ("accel", accel)):
        if x.shape != (t.size, 3):
            raise ValueError(f"{name}: expected shape ({t.size}, 3), found {x.shape}")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ValueError(f"timestamps: expected increasing stamps, found median step {dt} s")

    def density(x):
        d = x[2:] - 2.0 * x[1:-1] + x[:-2]
        mad = np.nanmedian(np.abs(d - np.nanmedian(d, axis=0)), axis=0)
        return 1.4826 * mad * np.sqrt(dt / 6.0)

    return density(gyro), density(accel)


#: The largest factor `bias_scale_from_floor` puts on a preset's biases (a consumer MEMS part's
#: turn-on bias and instability are 4-10x a tactical unit's).
MAX_BIAS_SCALE = 10.0


def bias_scale_from_floor(preset: ImuNoisePreset, gyro_floor) -> float:
    """How much worse than `preset` the IMU that wrote a stream is, from its gyro's white floor:
    clip(min_i(s_i) / preset.gyro_noise_density, 1, MAX_BIAS_SCALE).

    A unit of a lower grade than the preset is noisier in every axis, and its biases are worse
    by about as much: across the presets here the gyro density grows 5.6x from the tactical to
    the consumer class, the turn-on biases 4-5x and the instabilities 5-10x. A filter that
    keeps the preset's tight biases on such a unit trusts its dead reckoning too much and fuses
    a good source worse than the source alone. The quietest gyro axis is taken because
    vibration is not isotropic: the simulated longboard deck lifts the tactical unit's gyro
    floor 4-5x in x and y but 1.45x in z, while a consumer unit shows 3.5x in every axis. The
    accelerometer is not used: a deck's vibration lifts it 30-70x.

    Args:
        preset: the datasheet preset.
        gyro_floor: (3,) rad/s/sqrt(Hz), `white_noise_from_data`'s gyro densities.
    """
    ratio = float(np.min(np.asarray(gyro_floor, np.float64))) / float(preset.gyro_noise_density)
    return float(np.clip(ratio, 1.0, MAX_BIAS_SCALE))
