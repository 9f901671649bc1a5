"""Smooth, analytically differentiable platform trajectories (docs/design.md §9).

A trajectory is the pose of the *base* frame (x forward, y left, z up) in the world frame (ENU,
z up) over time. It is stored as one quintic B-spline of six channels,

    (p_x, p_y, p_z, yaw psi, pitch theta, roll phi)(t),   R_world_base = Rz(psi) Ry(theta) Rx(phi),

so position, velocity and acceleration are the spline and its first two derivatives (exact, C^4),
and the body angular rate and its derivative follow in closed form from the Euler angles and their
first two derivatives:

    omega_b = [phi' - psi' s_theta,
               theta' c_phi + psi' s_phi c_theta,
               -theta' s_phi + psi' c_phi c_theta].

Everything downstream (IMU specific force and rate, radar range and Doppler, ground-truth poses) is
evaluated from this one closed form, so the sensors agree with each other to rounding error.

The design motion that the spline is fitted through comes from the place's motion profile:
handheld walking (a speed around 1.2 m/s, vertical bob at the step frequency, lateral sway at half
of it, small roll/pitch/yaw wobble and slow looking around) or a longboard ride (3-6 m/s, smooth
weaving in the lane, leaning into turns). See `WALK` and `RIDE`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from .route import Route, route_point

GRAVITY = 9.81  # m/s^2, the magnitude the filter also uses (docs/design.md §7: g_W = (0, 0, 9.81))

#: Rate of the design samples the trajectory spline interpolates (Hz).
_DESIGN_RATE = 100.0


class Kinematics(NamedTuple):
    """Base-frame motion at times t (leading axis T).

    Attributes:
        position: (T, 3) p_world_base (m).
        velocity: (T, 3) world-frame velocity of the base origin (m/s).
        acceleration: (T, 3) world-frame acceleration of the base origin (m/s^2).
        R_world_base: (T, 3, 3).
        omega_base: (T, 3) angular velocity of the base w.r.t. the world, in the base frame.
        alpha_base: (T, 3) d/dt of omega_base (rad/s^2).
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    R_world_base: np.ndarray
    omega_base: np.ndarray
    alpha_base: np.ndarray


class SensorKinematics(NamedTuple):
    """Motion of a sensor rigidly mounted on the base (T_base_sensor), at times t.

    Attributes:
        position: (T, 3) p_world_sensor.
        velocity: (T, 3) world-frame velocity of the sensor origin.
        acceleration: (T, 3) world-frame acceleration of the sensor origin.
        R_world_sensor: (T, 3, 3).
        omega_sensor: (T, 3) angular velocity in the sensor frame.
        velocity_sensor: (T, 3) the sensor origin's velocity expressed in the sensor frame.
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    R_world_sensor: np.ndarray
    omega_sensor: np.ndarray
    velocity_sensor: np.ndarray


def euler_zyx_matrix(yaw, pitch, roll) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), (..., 3, 3)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    R = np.empty(np.shape(yaw) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def euler_zyx_rates(angles, rates, accels) -> tuple[np.ndarray, np.ndarray]:
    """Body angular velocity and its derivative from ZYX Euler angles and their derivatives.

    Args:
        angles, rates, accels: (..., 3) as (yaw, pitch, roll) and their first/second derivatives.

    Returns:
        omega_b, alpha_b: (..., 3) in the body frame (the closed forms in the module docstring
        and their time derivative by the product rule).
    """
    th, ph = angles[..., 1], angles[..., 2]
    dps, dth, dph = rates[..., 0], rates[..., 1], rates[..., 2]
    aps, ath, aph = accels[..., 0], accels[..., 1], accels[..., 2]
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    omega = np.stack([dph - dps * st, dth * cp + dps * sp * ct, -dth * sp + dps * cp * ct], axis=-1)
    alpha = np.stack(
        [
            aph - aps * st - dps * dth * ct,
            ath * cp - dth * dph * sp + aps * sp * ct + dps * dph * cp * ct - dps * dth * sp * st,
            -ath * sp - dth * dph * cp + aps * cp * ct - dps * dph * sp * ct - dps * dth * cp * st,
        ],
        axis=-1,
    )
    return omega, alpha


class Trajectory:
    """The base pose as a quintic spline of (position, ZYX Euler angles) over time (s).

    Times are seconds relative to the sequence's time origin (`t0` Unix seconds is kept by the
    caller). `evaluate` is vectorised over any number of times.
    """

    def __init__(self, times: np.ndarray, samples: np.ndarray):
        times = np.asarray(times, dtype=np.float64)
        samples = np.asarray(samples, dtype=np.float64)
        if times.ndim != 1 or samples.shape != (times.size, 6):
            raise ValueError(
                f"Trajectory: expected times (n,) and samples (n, 6), found {times.shape} and "
                f"{samples.shape}"
            )
        self.spline: BSpline = make_interp_spline(times, samples, k=5)
        self._d1 = self.spline.derivative(1)
        self._d2 = self.spline.derivative(2)
        self.t_min = float(times[0])
        self.t_max = float(times[-1])

    def _check(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if t.size and (t.min() < self.t_min - 1e-9 or t.max() > self.t_max + 1e-9):
            raise ValueError(
                f"trajectory evaluated at {t.min():.3f} .. {t.max():.3f} s, outside its span "
                f"{self.t_min:.3f} .. {self.t_max:.3f} s"
            )
        return t

    def evaluate(self, t) -> Kinematics:
        """Base kinematics at times `t` (s, 1-D)."""
        t = self._check(t)
        x0, x1, x2 = self.spline(t), self._d1(t), self._d2(t)
        R = euler_zyx_matrix(x0[:, 3], x0[:, 4], x0[:, 5])
        omega, alpha = euler_zyx_rates(x0[:, 3:], x1[:, 3:], x2[:, 3:])
        return Kinematics(x0[:, :3], x1[:, :3], x2[:, :3], R, omega, alpha)

    def position(self, t) -> np.ndarray:
        """p_world_base only (cheaper than `evaluate`)."""
        return self.spline(self._check(t))[:, :3]

    def sensor(self, t, R_base_sensor: np.ndarray, p_base_sensor: np.ndarray) -> SensorKinematics:
        """Kinematics of a sensor at T_base_sensor = (R_base_sensor, p_base_sensor).

        p_ws = p_wb + R_wb p_bs;  v_ws = v_wb + R_wb (omega_b x p_bs);
        a_ws = a_wb + R_wb (alpha_b x p_bs + omega_b x (omega_b x p_bs));
        R_ws = R_wb R_bs;  omega_s = R_bs^T omega_b;  v_s = R_ws^T v_ws.
        """
        return rigid_sensor(self.evaluate(t), R_base_sensor, p_base_sensor)


def rigid_sensor(
    kin: Kinematics, R_base_sensor: np.ndarray, p_base_sensor: np.ndarray
) -> SensorKinematics:
    """Sensor kinematics from base kinematics (equations in `Trajectory.sensor`)."""
    R_bs = np.asarray(R_base_sensor, dtype=np.float64)
    p_bs = np.asarray(p_base_sensor, dtype=np.float64)
    w, al = kin.omega_base, kin.alpha_base
    lever_v = np.cross(w, p_bs[None, :])
    lever_a = np.cross(al, p_bs[None, :]) + np.cross(w, lever_v)
    Rwb = kin.R_world_base
    pos = kin.position + Rwb @ p_bs
    vel = kin.velocity + np.einsum("tij,tj->ti", Rwb, lever_v)
    acc = kin.acceleration + np.einsum("tij,tj->ti", Rwb, lever_a)
    R_ws = Rwb @ R_bs
    omega_s = w @ R_bs  # R_bs^T w, row-wise
    v_s = np.einsum("tji,tj->ti", R_ws, vel)
    return SensorKinematics(pos, vel, acc, R_ws, omega_s, v_s)


# ---------------------------------------------------------------------------------------------
# Design motion


class MotionProfile(NamedTuple):
    """How a platform moves along a route (all amplitudes are 1-sigma or peak, as named).

    Attributes:
        speed_range: (low, high) m/s; speed = low + (high - low) * sigmoid(random process).
        speed_timescale: s, the time scale of speed changes.
        lateral_std: m, slow lateral offset from the centreline (weaving, walking off-centre).
        lateral_mean: m, mean lateral offset (to the left of the direction of travel).
        lateral_timescale: s.
        height: m, height of the base origin above the floor.
        height_std: m, slow height changes.
        look_yaw_std: rad, slow heading deviation (looking around, sideslip).
        look_pitch_std: rad, slow pitch deviation.
        step_frequency: Hz at 1.2 m/s (0: no gait); scales as speed^0.5.
        bob_amplitude: m, vertical oscillation at the step frequency.
        sway_amplitude: m, lateral oscillation at half the step frequency.
        surge_amplitude: m, fore-aft oscillation at the step frequency.
        gait_roll, gait_pitch, gait_yaw: rad, attitude oscillations (half, full, half step).
        lean_gain: fraction of the balance lean angle atan(v yaw_rate / g) the base takes on.
        lateral_in_route_frame: lateral_mean is to the left of the *route* (a fixed lane,
            clear of the parked cars on the other side) rather than of the direction of travel.
    """

    speed_range: tuple[float, float]
    speed_timescale: float
    lateral_std: float
    lateral_mean: float
    lateral_timescale: float
    height: float
    height_std: float
    look_yaw_std: float
    look_pitch_std: float
    step_frequency: float
    bob_amplitude: float
    sway_amplitude: float
    surge_amplitude: float
    gait_roll: float
    gait_pitch: float
    gait_yaw: float
    lean_gain: float
    lateral_in_route_frame: bool = False


#: Handheld sensor rig carried by a walking person.
WALK = MotionProfile(
    speed_range=(0.7, 1.7),
    speed_timescale=6.0,
    lateral_std=0.15,
    lateral_mean=0.0,
    lateral_timescale=5.0,
    height=1.25,
    height_std=0.03,
    look_yaw_std=np.deg2rad(5.0),
    look_pitch_std=np.deg2rad(2.0),
    step_frequency=1.9,
    bob_amplitude=0.018,
    sway_amplitude=0.015,
    surge_amplitude=0.008,
    gait_roll=np.deg2rad(1.2),
    gait_pitch=np.deg2rad(1.0),
    gait_yaw=np.deg2rad(1.5),
    lean_gain=0.0,
)

#: Rig held by a longboard rider: fast, smooth, weaving, leaning into turns.
RIDE = MotionProfile(
    speed_range=(2.8, 6.2),
    speed_timescale=5.0,
    lateral_std=0.35,
    lateral_mean=-0.9,
    lateral_timescale=5.0,
    height=1.35,
    height_std=0.02,
    look_yaw_std=np.deg2rad(2.0),
    look_pitch_std=np.deg2rad(1.0),
    step_frequency=0.0,
    bob_amplitude=0.0,
    sway_amplitude=0.0,
    surge_amplitude=0.0,
    gait_roll=0.0,
    gait_pitch=0.0,
    gait_yaw=0.0,
    lean_gain=0.7,
    lateral_in_route_frame=True,
)


def smooth_process(
    rng: np.random.Generator, t: np.ndarray, timescale: float, num_terms: int = 8
) -> np.ndarray:
    """A smooth zero-mean, unit-variance random function of t: a sum of random sinusoids.

    Frequencies are drawn log-uniformly in [0.25, 2] / timescale, phases uniformly; the sum is
    scaled to unit variance in expectation.
    """
    f = np.exp(rng.uniform(np.log(0.25 / timescale), np.log(2.0 / timescale), num_terms))
    ph = rng.uniform(0, 2 * np.pi, num_terms)
    return np.sqrt(2.0 / num_terms) * np.sin(2 * np.pi * np.outer(t, f) + ph).sum(axis=1)


def _cumtrapz(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])


def design_motion(
    route: Route,
    profile: MotionProfile,
    rng: np.random.Generator,
    t_start: float,
    t_end: float,
    s_start: float,
    direction: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample the design motion on a 100 Hz grid.

    Args:
        route: the place's centreline.
        profile: WALK or RIDE (or another MotionProfile).
        rng: the run's generator (consumed deterministically).
        t_start, t_end: time span (s, relative) to cover.
        s_start: arc length at t_start.
        direction: +1 along increasing s, -1 against.

    Returns:
        times (n,), samples (n, 6) = (x, y, z, yaw, pitch, roll), arc lengths (n,).

    Raises:
        ValueError: the run would leave an open route.
    """
    if direction not in (1, -1):
        raise ValueError(f"direction: expected +1 or -1, found {direction}")
    t = np.arange(t_start, t_end + 0.5 / _DESIGN_RATE, 1.0 / _DESIGN_RATE)
    lo, hi = profile.speed_range
    speed = lo + (hi - lo) / (1.0 + np.exp(-1.3 * smooth_process(rng, t, profile.speed_timescale)))
    s = s_start + direction * _cumtrapz(speed, t)
    if not route.closed and (s.min() < 0 or s.max() > route.length):
        raise ValueError(
            f"the run spans arc length {s.min():.0f} .. {s.max():.0f} m but the route is "
            f"{route.length:.0f} m long: shorten the duration"
        )
    rp = route_point(route, s)
    tangent = direction * rp.tangent
    left = direction * rp.normal

    lateral = profile.lateral_mean * (direction if profile.lateral_in_route_frame else 1) + (
        profile.lateral_std * smooth_process(rng, t, profile.lateral_timescale)
    )
    height = profile.height + profile.height_std * smooth_process(rng, t, 8.0)
    fwd = np.zeros_like(t)
    if profile.step_frequency > 0:
        f_step = profile.step_frequency * np.sqrt(speed / 1.2)
        gait = 2 * np.pi * _cumtrapz(f_step, t) + rng.uniform(0, 2 * np.pi)
        # The gait grows with speed (a slow walker bobs less).
        g = np.clip(speed / 1.2, 0.3, 1.5)
        height = height + g * profile.bob_amplitude * np.cos(gait)
        lateral = lateral + g * profile.sway_amplitude * np.sin(0.5 * gait)
        fwd = g * profile.surge_amplitude * np.sin(gait + 0.6)
    else:
        gait, g = np.zeros_like(t), np.zeros_like(t)

    xy = rp.xy + lateral[:, None] * left + fwd[:, None] * tangent
    # Face the direction of travel (the lateral drift tilts the velocity a little).
    dxy = np.gradient(xy, t, axis=0)
    yaw = np.unwrap(np.arctan2(dxy[:, 1], dxy[:, 0]))
    yaw = yaw + profile.look_yaw_std * smooth_process(rng, t, 4.0)
    pitch = profile.look_pitch_std * smooth_process(rng, t, 5.0)
    roll = np.zeros_like(t)
    if profile.step_frequency > 0:
        yaw = yaw + g * profile.gait_yaw * np.sin(0.5 * gait + 0.3)
        pitch = pitch + g * profile.gait_pitch * np.sin(gait + 1.1)
        roll = roll + g * profile.gait_roll * np.sin(0.5 * gait + 1.9)
    if profile.lean_gain:
        yaw_rate = np.gradient(np.unwrap(np.arctan2(dxy[:, 1], dxy[:, 0])), t)
        # Leaning into a left turn (yaw rate > 0) lowers the left side: negative roll.
        roll = roll - profile.lean_gain * np.arctan(speed * yaw_rate / GRAVITY)
    samples = np.column_stack([xy, height, yaw, pitch, roll])
    return t, samples, s


def make_trajectory(
    route: Route,
    profile: MotionProfile,
    rng: np.random.Generator,
    t_start: float,
    t_end: float,
    s_start: float,
    direction: int,
) -> tuple[Trajectory, np.ndarray]:
    """The spline trajectory through `design_motion`; also returns the design arc lengths."""
    t, samples, s = design_motion(route, profile, rng, t_start, t_end, s_start, direction)
    return Trajectory(t, samples), s
