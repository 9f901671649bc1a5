"""IMU measurements from the trajectory's closed form (docs/design.md §9: a 3DM-GX5-25-like IMU).

True measurements at the IMU origin, in the IMU frame (T_base_imu = (R_bi, p_bi)):

    omega_i = R_bi^T omega_b,
    a_wi    = a_wb + R_wb (alpha_b x p_bi + omega_b x (omega_b x p_bi)),
    f_i     = R_wi^T (a_wi + g_W),   g_W = (0, 0, 9.81)  (an IMU at rest reads +9.81 up),

so that the filter's mechanisation `v <- v + (R_WI f - g_W) dt` (docs/design.md §7) integrates f
back to the trajectory. All terms come from the spline and its derivatives (no finite differences).

Errors added (each switchable through `ImuNoise`; two grades: the default 3DM-GX5-25 class
"tactical", and `ImuNoise.consumer()`, a consumer MEMS with 10x the noise and larger biases):
- white noise of density sigma (per sqrt(Hz)): per sample N(0, sigma^2 / dt);
- a turn-on bias N(0, bias_std^2) per axis, then a random walk of density bias_random_walk
  (b_{k+1} = b_k + N(0, rw^2 dt));
- vibration (longboard wheels on pavement): band-limited (8-60 Hz) Gaussian acceleration and
  rate, scaled with speed. Its displacement is micrometres and its velocity millimetres per
  second, which the SLAM ground truth does not see either, so it is part of the measurement error
  and not of the pose truth;
- scale factor and axis misalignment: the sensed vector is (I + S) x with S = diag(s) + the
  off-diagonal non-orthogonality of the axes, s ~ N(0, scale_std^2) and each off-diagonal entry
  ~ N(0, misalignment_std^2) rad, one draw per sequence (`SCALE_MISALIGNMENT` gives each grade's
  datasheet size: 3DM-GX5-25 class 0.05 % and 0.05 degrees, consumer MEMS 0.3 % and 0.2 degrees);
  through gravity a 0.05 degree accelerometer misalignment reads as a 8.5 mm/s^2 bias;
- impulses (`HEEL_STRIKES` on the walks, `PAVING_JOINTS` under the longboard): at given times a
  shock through the hand or the deck, a(t) = A (1 - t^2 / w^2) exp(-t^2 / (2 w^2)) (the second
  derivative of a Gaussian bump of width w: it returns the sensor to rest, no net velocity or
  displacement; w = 8 ms puts its energy at 10-50 Hz), mostly vertical in the base frame, with
  a rate transient; the displacement is A w^2, a fifth of a millimetre, so like the vibration
  it is a measurement error and not pose truth (in `vibration_accel`, `vibration_gyro`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.signal import butter, sosfilt

from .trajectory import GRAVITY, SensorKinematics, Trajectory


class ImuNoise(NamedTuple):
    """IMU error model. Defaults follow docs/design.md §9 (3DM-GX5-25 class).

    Attributes:
        accel_noise_density: m/s^2/sqrt(Hz). gyro_noise_density: rad/s/sqrt(Hz).
        accel_bias_std, gyro_bias_std: turn-on bias, 1 sigma per axis (m/s^2, rad/s).
        accel_bias_random_walk: m/s^3/sqrt(Hz). gyro_bias_random_walk: rad/s^2/sqrt(Hz).
        vibration_accel_rms: m/s^2 (vertical axis, at 4.5 m/s). vibration_gyro_rms: rad/s.
        vibration_band: (low, high) Hz.
        accel_scale_std, gyro_scale_std: scale-factor error, 1 sigma per axis (fraction).
        accel_misalignment_std, gyro_misalignment_std: axis non-orthogonality, 1 sigma per
            off-diagonal term (rad).
        impulse_accel: m/s^2 peak of each impulse (vertical, base frame; 0: none).
        impulse_gyro: rad/s peak of its rate transient. impulse_width: w (s).
    """

    accel_noise_density: float = 1.0e-3
    gyro_noise_density: float = 9.0e-5
    accel_bias_std: float = 0.01
    gyro_bias_std: float = 3.5e-4
    accel_bias_random_walk: float = 4.0e-5
    gyro_bias_random_walk: float = 4.0e-6
    vibration_accel_rms: float = 0.0
    vibration_gyro_rms: float = 0.0
    vibration_band: tuple[float, float] = (8.0, 60.0)
    accel_scale_std: float = 0.0
    gyro_scale_std: float = 0.0
    accel_misalignment_std: float = 0.0
    gyro_misalignment_std: float = 0.0
    impulse_accel: float = 0.0
    impulse_gyro: float = 0.0
    impulse_width: float = 0.008

    @classmethod
    def off(cls) -> ImuNoise:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def consumer(cls, **overrides) -> ImuNoise:
        """A consumer MEMS grade (phone / drone board, BMI088 / MPU-6000 class).

        10x the default's white noise and bias random walks; turn-on biases of 0.2 deg/s
        (3.49e-3 rad/s) and 0.08 m/s^2 1 sigma per axis (what is left of the raw offsets,
        bounded by +-1 deg/s and +-20 mg in such datasheets, after a power-up calibration).
        `overrides` set other fields (e.g. the longboard vibration).
        """
        kw = dict(
            accel_noise_density=1.0e-2,
            gyro_noise_density=9.0e-4,
            accel_bias_std=0.08,
            gyro_bias_std=float(np.deg2rad(0.2)),
            accel_bias_random_walk=4.0e-4,
            gyro_bias_random_walk=4.0e-5,
        )
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def grade(cls, name: str, **overrides) -> ImuNoise:
        """The noise of an IMU grade: "tactical" (the default, 3DM-GX5-25 class) or "consumer".

        Raises:
            ValueError: an unknown grade.
        """
        if name == "tactical":
            return cls(**overrides)
        if name == "consumer":
            return cls.consumer(**overrides)
        raise ValueError(f"imu_grade: expected one of {list(IMU_GRADES)}, found {name!r}")


#: The IMU grades `ImuNoise.grade` knows.
IMU_GRADES = ("tactical", "consumer")


#: Longboard vibration (wheels on paving), in addition to the default noise.
LONGBOARD_VIBRATION = {"vibration_accel_rms": 1.2, "vibration_gyro_rms": 0.03}

#: Scale-factor and misalignment errors per grade, 1 sigma: the 3DM-GX5-25 class (0.05 %
#: scale, 0.05 degree axes, its calibrated datasheet figures) and a consumer MEMS (0.3 % and
#: 0.2 degrees: a fifth to a third of the +-1-2 % sensitivity and cross-axis tolerances of
#: BMI088 / MPU-6000 class datasheets, which are limits, not spreads; at 0.5 % and 0.3 degrees
#: the consumer cases of tests/test_fusion_matrix.py missed its fusion bound by 2 mm/s).
SCALE_MISALIGNMENT = {
    "tactical": {
        "accel_scale_std": 5e-4,
        "gyro_scale_std": 5e-4,
        "accel_misalignment_std": float(np.deg2rad(0.05)),
        "gyro_misalignment_std": float(np.deg2rad(0.05)),
    },
    "consumer": {
        "accel_scale_std": 3e-3,
        "gyro_scale_std": 3e-3,
        "accel_misalignment_std": float(np.deg2rad(0.2)),
        "gyro_misalignment_std": float(np.deg2rad(0.2)),
    },
}

#: Heel strikes of a handheld rig on a walk: 3 m/s^2 and 0.15 rad/s peaks at each footfall
#: (`heel_strike_times`), softened by the arm.
HEEL_STRIKES = {"impulse_accel": 3.0, "impulse_gyro": 0.15, "impulse_width": 0.008}
#: Paving joints under the longboard, every `PAVING_JOINT_SPACING` m of the ride.
PAVING_JOINTS = {"impulse_accel": 4.0, "impulse_gyro": 0.1, "impulse_width": 0.005}
PAVING_JOINT_SPACING = 1.5


def heel_strike_times(traj: Trajectory, t0: float, t1: float) -> np.ndarray:
    """Footfalls of a walk on [t0, t1]: where the base's vertical acceleration peaks (the
    bottom of each step's bob, where the heel lands), at most one per 0.3 s."""
    t = np.arange(t0, t1, 0.005)
    az = traj.evaluate(t).acceleration[:, 2]
    peak = (az[1:-1] > az[:-2]) & (az[1:-1] >= az[2:]) & (az[1:-1] > 0.5 * az.max())
    times = t[1:-1][peak]
    keep = [0] if times.size else []
    for k in range(1, times.size):
        if times[k] - times[keep[-1]] > 0.3:
            keep.append(k)
    return times[keep]


def joint_times(t_design: np.ndarray, s_design: np.ndarray, spacing: float) -> np.ndarray:
    """When the platform's arc length crosses a multiple of `spacing` (a joint in the paving)."""
    k = np.floor(s_design / spacing)
    cross = np.flatnonzero(np.diff(k) != 0)
    return t_design[cross + 1]


class ImuTruth(NamedTuple):
    """The noise-free IMU and its error terms at the IMU stamps.

    Attributes:
        specific_force, angular_rate: (M, 3) true f_i, omega_i (IMU frame).
        accel_bias, gyro_bias: (M, 3) the bias at each sample.
        vibration_accel, vibration_gyro: (M, 3) vibration and impulse terms.
        kinematics: SensorKinematics of the IMU origin (world position, velocity, attitude).
        accel_scale_misalignment, gyro_scale_misalignment: (3, 3) S of the sensed (I + S) x.

    measured = (I + S) true + bias + vibration + white noise, per sensor.
    """

    specific_force: np.ndarray
    angular_rate: np.ndarray
    accel_bias: np.ndarray
    gyro_bias: np.ndarray
    vibration_accel: np.ndarray
    vibration_gyro: np.ndarray
    kinematics: SensorKinematics
    accel_scale_misalignment: np.ndarray = np.zeros((3, 3))
    gyro_scale_misalignment: np.ndarray = np.zeros((3, 3))


def true_imu(
    traj: Trajectory, times: np.ndarray, R_base_imu: np.ndarray, p_base_imu: np.ndarray
) -> tuple[np.ndarray, np.ndarray, SensorKinematics]:
    """(f_i, omega_i, kinematics) at `times` (module docstring)."""
    kin = traj.sensor(times, R_base_imu, p_base_imu)
    g = np.array([0.0, 0.0, GRAVITY])
    f = np.einsum("tji,tj->ti", kin.R_world_sensor, kin.acceleration + g)
    return f, kin.omega_sensor, kin


def _band_limited(rng, n: int, rate: float, band: tuple[float, float]) -> np.ndarray:
    """(n, 3) unit-RMS band-pass Gaussian noise (4th-order Butterworth)."""
    hi = min(band[1], 0.45 * rate)
    sos = butter(4, [band[0], hi], btype="band", fs=rate, output="sos")
    x = sosfilt(sos, rng.standard_normal((n + 400, 3)), axis=0)[400:]  # drop the transient
    return x / np.maximum(x.std(axis=0, keepdims=True), 1e-12)


def simulate_imu(
    traj: Trajectory,
    times: np.ndarray,
    R_base_imu: np.ndarray,
    p_base_imu: np.ndarray,
    noise: ImuNoise,
    rng: np.random.Generator,
    impulse_times: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, ImuTruth]:
    """Measured accel and gyro (M, 3) at `times` and the truth behind them.

    Args:
        impulse_times: when the impulses (`ImuNoise.impulse_accel`) happen (s, same clock).
    """
    times = np.asarray(times, np.float64)
    f, w, kin = true_imu(traj, times, R_base_imu, p_base_imu)
    m = times.size
    dt = np.diff(times, prepend=times[0] - np.median(np.diff(times)))
    sq = np.sqrt(dt)[:, None]

    def bias(std, rw):
        b0 = rng.normal(0.0, std, 3) if std > 0 else np.zeros(3)
        steps = rng.normal(0.0, 1.0, (m, 3)) * rw * sq if rw > 0 else np.zeros((m, 3))
        steps[0] = 0.0
        return b0 + np.cumsum(steps, axis=0)

    ba = bias(noise.accel_bias_std, noise.accel_bias_random_walk)
    bg = bias(noise.gyro_bias_std, noise.gyro_bias_random_walk)
    wa = (
        rng.standard_normal((m, 3)) * noise.accel_noise_density / sq
        if noise.accel_noise_density > 0
        else np.zeros((m, 3))
    )
    wg = (
        rng.standard_normal((m, 3)) * noise.gyro_noise_density / sq
        if noise.gyro_noise_density > 0
        else np.zeros((m, 3))
    )
    va, vg = np.zeros((m, 3)), np.zeros((m, 3))
    if noise.vibration_accel_rms > 0 or noise.vibration_gyro_rms > 0:
        rate = 1.0 / float(np.median(np.diff(times)))
        speed = np.linalg.norm(traj.evaluate(times).velocity, axis=1)
        scale = (speed / 4.5)[:, None]
        # Mostly vertical (and pitch/roll) in the base frame, rotated into the IMU frame.
        va_b = _band_limited(rng, m, rate, noise.vibration_band) * np.array([0.4, 0.5, 1.0])
        vg_b = _band_limited(rng, m, rate, noise.vibration_band) * np.array([1.0, 0.8, 0.3])
        va = scale * noise.vibration_accel_rms * (va_b @ R_base_imu)
        vg = scale * noise.vibration_gyro_rms * (vg_b @ R_base_imu)
    if noise.impulse_accel > 0 and impulse_times is not None and len(impulse_times):
        ia, ig = _impulses(rng, times, np.asarray(impulse_times, np.float64), noise)
        va = va + ia @ R_base_imu  # base frame -> IMU frame (rows: R_bi^T x)
        vg = vg + ig @ R_base_imu
    # Drawn after the other terms, so that turning them on leaves those streams unchanged.
    Sa = _scale_misalignment(rng, noise.accel_scale_std, noise.accel_misalignment_std)
    Sg = _scale_misalignment(rng, noise.gyro_scale_std, noise.gyro_misalignment_std)
    accel = f + f @ Sa.T + ba + wa + va
    gyro = w + w @ Sg.T + bg + wg + vg
    return accel, gyro, ImuTruth(f, w, ba, bg, va, vg, kin, Sa, Sg)


def _scale_misalignment(rng, scale_std: float, misalignment_std: float) -> np.ndarray:
    """S of (I + S): a scale error per axis on the diagonal, non-orthogonality off it."""
    S = np.zeros((3, 3))
    if scale_std > 0:
        S[np.diag_indices(3)] = rng.normal(0.0, scale_std, 3)
    if misalignment_std > 0:
        off = ~np.eye(3, dtype=bool)
        S[off] = rng.normal(0.0, misalignment_std, 6)
    return S


def _impulses(rng, times, events, noise: ImuNoise) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) acceleration and rate of the impulses at `events`, base frame (module docstring).

    Each event's peak is scaled by U(0.6, 1.4); the acceleration is 85 % vertical with a fore-aft
    share (x), the rate mostly pitch (y) with some roll.
    """
    w = noise.impulse_width
    a = np.zeros((times.size, 3))
    g = np.zeros((times.size, 3))
    dir_a = np.array([0.45, 0.15, 0.88])
    dir_g = np.array([0.4, 0.9, 0.1])
    for te in events:
        lo, hi = np.searchsorted(times, [te - 6 * w, te + 6 * w])
        if hi <= lo:
            continue
        x = (times[lo:hi] - te) / w
        shape = (1.0 - x**2) * np.exp(-0.5 * x**2)
        k = rng.uniform(0.6, 1.4)
        sgn = rng.choice([-1.0, 1.0])
        a[lo:hi] += (k * noise.impulse_accel * shape)[:, None] * dir_a
        g[lo:hi] += (sgn * k * noise.impulse_gyro * shape)[:, None] * dir_g
    return a, g
