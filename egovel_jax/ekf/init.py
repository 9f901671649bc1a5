"""Initial filter states with a documented prior covariance P0 (docs/design.md §7, issue 5).

P0 is diagonal in the error state `[dtheta (world frame), dv, db_g, db_a]`:
`diag(tilt^2, tilt^2, yaw^2, vel^2 x3, gyro_bias^2 x3, accel_bias^2 x3)`, where dtheta_x and
dtheta_y are tilt about the world's east and north axes and dtheta_z is yaw.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from egovel_jax import so3
from egovel_jax.ekf.filter import FilterInit, FilterParams, NavState, measurement_covariance
from egovel_jax.ekf.imu_presets import G0 as _G0
from egovel_jax.ekf.inputs import FilterInputs
from egovel_jax.ekf.robust import SourceState, initial_source_state

__all__ = ["initial_covariance", "init_from_groundtruth", "init_from_data", "source_from_data"]

#: m/s^2, the standard deviation of a walking or riding platform's acceleration: the prior that
#: shrinks the slope of the first frames' velocities (`_platform_acceleration`).
ACCEL_PRIOR_STD = 2.0
#: m/s, the least per-frame noise the levelling assumes (the fit of a few frames can be exact).
MIN_FRAME_STD = 0.02
#: The most frames of the velocity window the levelling fits (static shapes).
LEVEL_FRAMES = 32


def initial_covariance(
    tilt_std, yaw_std, velocity_std, gyro_bias_std, accel_bias_std, dtype=None
) -> Array:
    """The diagonal P0 (12, 12) from standard deviations (rad, rad, m/s, rad/s, m/s^2)."""
    dtype = jnp.asarray(0.0).dtype if dtype is None else jnp.dtype(dtype)
    std = jnp.array(
        [tilt_std, tilt_std, yaw_std]
        + [velocity_std] * 3
        + [gyro_bias_std] * 3
        + [accel_bias_std] * 3,
        dtype=dtype,
    )
    return jnp.diag(std * std)


def _vec(name: str, x, dtype, size: int) -> Array:
    a = jnp.asarray(x, dtype=dtype)
    if a.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), found {a.shape}")
    return a


def init_from_groundtruth(
    q_WI,
    v_W,
    p_W=None,
    b_g=None,
    b_a=None,
    *,
    tilt_std: float = 0.01,
    yaw_std: float = 0.01,
    velocity_std: float = 0.05,
    gyro_bias_std: float = 0.005,
    accel_bias_std: float = 0.05,
    dtype=None,
) -> FilterInit:
    """Initial state from ground truth at the first IMU stamp (the paper's setting).

    Args:
        q_WI: (4,) xyzw IMU-to-world quaternion (normalised here).
        v_W: (3,) m/s IMU velocity in the world frame.
        p_W: (3,) m, default 0. b_g, b_a: (3,) biases, default 0.
        tilt_std, yaw_std, velocity_std, gyro_bias_std, accel_bias_std: P0 standard deviations.
            Defaults: 0.01 rad (SLAM attitude), 0.05 m/s (velocity differentiated from 10 Hz
            poses), 0.005 rad/s and 0.05 m/s^2 (unknown turn-on biases of a MEMS IMU).
        dtype: float dtype (default: JAX's default float).
    """
    dtype = jnp.asarray(0.0).dtype if dtype is None else jnp.dtype(dtype)
    zeros = jnp.zeros((3,), dtype=dtype)
    state = NavState(
        q_WI=so3.normalize(_vec("q_WI", q_WI, dtype, 4)),
        v_W=_vec("v_W", v_W, dtype, 3),
        p_W=zeros if p_W is None else _vec("p_W", p_W, dtype, 3),
        b_g=zeros if b_g is None else _vec("b_g", b_g, dtype, 3),
        b_a=zeros if b_a is None else _vec("b_a", b_a, dtype, 3),
    )
    P0 = initial_covariance(tilt_std, yaw_std, velocity_std, gyro_bias_std, accel_bias_std, dtype)
    return FilterInit(state=state, P=P0)


def _roll_pitch_quat(f_I: Array) -> Array:
    """q_WI with yaw 0 whose z axis matches the measured specific force (ZYX roll/pitch).

    At rest the accelerometer reads f_I = R_WI^T g_W with g_W along +z, so
    roll = atan2(f_y, f_z), pitch = atan2(-f_x, sqrt(f_y^2 + f_z^2)), q = Ry(pitch) (x) Rx(roll).
    """
    fx, fy, fz = f_I[0], f_I[1], f_I[2]
    roll = jnp.arctan2(fy, fz)
    pitch = jnp.arctan2(-fx, jnp.sqrt(fy * fy + fz * fz))
    zero = jnp.zeros_like(roll)
    q_roll = so3.exp_quat(jnp.stack([roll, zero, zero]))
    q_pitch = so3.exp_quat(jnp.stack([zero, pitch, zero]))
    return so3.multiply(q_pitch, q_roll)


def init_from_data(
    params: FilterParams,
    inputs: FilterInputs,
    *,
    static_duration: float = 0.5,
    velocity_window: float = 1.0,
    rotate_with_gyro: bool = False,
    level_with_motion: bool = True,
    tilt_std: float = 0.03,
    yaw_std: float = 1e-3,
    velocity_std: float = 0.5,
    gyro_bias_std: float = 0.01,
    accel_bias_std: float = 0.1,
) -> FilterInit:
    """Initial state from the data alone (no ground truth). Pure JAX (jit-able; static shapes).

    - Attitude: roll and pitch from the mean accelerometer reading over the first
      `static_duration` seconds (g_W must point along +z), yaw 0. Yaw is unobservable from
      radar-frame velocity, so this choice fixes the world frame's heading; `yaw_std` is
      therefore small by default. The accelerometer reads f_I = a_I + R_WI^T g_W, so a platform
      that is already moving tilts the levelled gravity by atan(|a_h| / g): a longboard in a
      curve at 5 m/s and 0.4 rad/s, 11 deg. With `level_with_motion` (default) the platform's
      acceleration in the IMU frame, a_I = dv_I/dt + w_I x v_I (the body-frame derivative plus
      the transport term), is estimated from the radar frames of the velocity window, and the
      accelerometer's mean over the same span less it is levelled (`_platform_acceleration`);
      the tilt variance of P0 grows by that estimate's variance over g^2 and by (delta / 2)^2,
      delta the angle the correction turns the gravity by: the frames' scatter cannot show a
      source whose speed is off by a scale (a network on data unlike its training data), and
      such a scale error leaves a part of delta in the tilt. With fewer than 3 valid frames
      the first `static_duration` seconds are levelled as they are.
    - Velocity: the component-wise median of the valid radar measurements in the first
      `velocity_window` seconds after the first valid frame (one outlying frame among the
      ~5 of a second at 5 Hz does not move it; `velocity_window=0` uses the first valid frame
      alone), each taken to the world frame with that frame's gyro (interpolated at its stamp)
      for the lever arm: v_W = R_WI (R_IR z - w_I x p_IR) (from
      z = R_IR^T (R_WI^T v_W + w_I x p_IR)); 0 if no frame is valid. With `rotate_with_gyro`,
      R_WI of each frame is the initial attitude propagated by the integrated gyro
      (R_WI(t_j) = R_WI(0) Exp(integral of w_I from 0 to t_j), first order), which takes the
      turning between the first IMU stamp and each frame out. The median is the velocity
      over the window (speed changes in it are not undone), measured up to a window after the
      first IMU stamp, hence the loose default `velocity_std` of 0.5 m/s.
    - Biases 0, with `gyro_bias_std` 0.01 rad/s and `accel_bias_std` 0.1 m/s^2 (generic MEMS).
      For a known IMU, pass its datasheet turn-on biases:
      `init_from_data(params, inputs, **imu_preset("3dm-gx5-25").init_kwargs())`
      (`egovel_jax.ekf.imu_presets`; its `filter_kwargs()` are the matching `make_params`
      noise densities).
    - Position 0.
    """
    dtype = inputs.gyro.dtype
    use = inputs.imu_valid & (inputs.imu_timestamps <= static_duration)
    use = use.at[0].set(True)
    weight = use.astype(dtype)
    f_mean = jnp.sum(inputs.accel * weight[:, None], axis=0) / jnp.sum(weight)
    tilt_var = jnp.asarray(tilt_std, dtype) ** 2
    n = inputs.radar_velocity.shape[0]
    if n > 0:  # static shape: no frames, no velocity and no levelling on the motion
        v_I, ok, gyro_r = _imu_frame_velocities(params, inputs)
    if level_with_motion and n > 0:
        # The specific force over the frames' span, less the platform's acceleration there.
        a_I, t_a, t_b, a_var, enough = _platform_acceleration(
            inputs, v_I, ok, gyro_r, velocity_window
        )
        t_imu = inputs.imu_timestamps
        span = inputs.imu_valid & (t_imu >= t_a) & (t_imu <= t_b)
        w_span = span.astype(dtype)
        f_span = jnp.sum(inputs.accel * w_span[:, None], axis=0) / jnp.maximum(jnp.sum(w_span), 1.0)
        enough = enough & (jnp.sum(w_span) > 0)
        f_level = f_span - a_I
        # The correction is only as good as the source's scale, which the frames' scatter does
        # not show (a network on data unlike its training data is smooth but slow): half the
        # angle it turns the gravity by counts as its own 1-sigma uncertainty.
        turn = _angle_between(f_span, f_level)
        f_mean = jnp.where(enough, f_level, f_mean)
        tilt_var = tilt_var + jnp.where(enough, a_var / _G0**2 + (0.5 * turn) ** 2, 0.0)
    q_WI = _roll_pitch_quat(f_mean)

    v_W = jnp.zeros((3,), dtype=dtype)
    if n > 0:
        j = jnp.argmax(ok)  # the first valid frame (0 when there is none: masked below)
        t = inputs.radar_timestamps
        in_window = ok & (t <= t[j] + velocity_window)
        w = inputs.schedule.radar_imu_weight[:, None]
        i = inputs.schedule.radar_imu_index
        q = jnp.broadcast_to(q_WI, (n, 4))
        if rotate_with_gyro:
            dt = jnp.diff(inputs.imu_timestamps)[:, None]
            step = jnp.where(inputs.imu_valid[:-1, None], inputs.gyro[:-1] * dt, 0.0 * dt)
            theta = jnp.concatenate([jnp.zeros((1, 3), dtype), jnp.cumsum(step, axis=0)])
            theta_j = (1.0 - w) * theta[i] + w * theta[i + 1]
            q = so3.multiply(q, so3.exp_quat(theta_j))
        v_all = so3.rotate(q, v_I)
        v_med = jnp.nanmedian(jnp.where(in_window[:, None], v_all, jnp.nan), axis=0)
        v_W = jnp.where(jnp.any(ok), v_med, v_W)
    zeros = jnp.zeros((3,), dtype=dtype)
    state = NavState(q_WI=q_WI, v_W=v_W, p_W=zeros, b_g=zeros, b_a=zeros)
    P0 = initial_covariance(
        jnp.sqrt(tilt_var), yaw_std, velocity_std, gyro_bias_std, accel_bias_std, dtype
    )
    return FilterInit(state=state, P=P0)


def _angle_between(a: Array, b: Array) -> Array:
    """rad between two vectors, atan2(|a x b|, a . b), with a finite gradient where they are
    parallel (the norm's derivative at 0 is guarded)."""
    c = jnp.cross(a, b)
    s2 = jnp.sum(c * c)
    sin = jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0)
    return jnp.arctan2(sin, jnp.sum(a * b))


def _imu_frame_velocities(params: FilterParams, inputs: FilterInputs):
    """Each radar frame's velocity of the IMU in the IMU frame, v_I = R_IR z - w_I x p_IR
    (w_I the gyro interpolated at the frame), the frames that are valid and finite, and w_I."""
    z = inputs.radar_velocity
    ok = inputs.radar_valid & jnp.all(jnp.isfinite(z), axis=-1)
    w = inputs.schedule.radar_imu_weight[:, None]
    i = inputs.schedule.radar_imu_index
    gyro = (1.0 - w) * inputs.gyro[i] + w * inputs.gyro[i + 1]  # (N, 3) at the frames
    z = jnp.where(ok[:, None], z, jnp.zeros_like(z))
    lever = jnp.cross(gyro, jnp.broadcast_to(params.p_imu_radar, gyro.shape))
    return jnp.einsum("ij,nj->ni", params.R_imu_radar, z) - lever, ok, gyro


def _platform_acceleration(inputs: FilterInputs, v_I, ok, gyro, window: float):
    """The platform's mean acceleration in the IMU frame over the first frames, the span it is
    the mean over, and its variance: `(a_I (3,), t_a, t_b, var (m^2/s^4, the mean over the
    axes), enough)`.

    `v_I`, `ok`, `gyro` are `_imu_frame_velocities`'. The frames are the valid ones in the
    first `window` seconds after the first valid one (at most `LEVEL_FRAMES`), [t_a, t_b] their
    span. Over it, the mean of a_I = dv_I/dt + w_I x v_I
    is the mean slope of the frames' IMU-frame velocities plus the mean transport term. The
    slope is Siegel's repeated median of the slopes between pairs of frames (aliased frames do
    not move it while they are fewer than half), the transport term the median over the frames
    of w_k x v_k. Their noise
    comes from the frames' own scatter about the line, sigma = max(1.4826 MAD, MIN_FRAME_STD)
    per axis (a claimed covariance may be overconfident): var(s) = sigma^2 / S_tt and
    var(w x v) = |w|^2 sigma^2 / n. The slope is shrunk towards 0 by the prior
    N(0, ACCEL_PRIOR_STD^2), since a noisy source's slope says little:
    s' = s k, var(s') = var(s) k, k = p^2 / (p^2 + var(s)). `enough`: at least 3 frames.
    """
    dtype = inputs.gyro.dtype
    t = inputs.radar_timestamps
    j = jnp.argmax(ok)
    use = ok & (t <= t[j] + window)
    # The first LEVEL_FRAMES frames from j (static shapes; padding rows are unused).
    k = LEVEL_FRAMES
    pad = lambda x: jnp.concatenate([x, jnp.zeros((k,) + x.shape[1:], x.dtype)])  # noqa: E731
    take = lambda x: jax.lax.dynamic_slice_in_dim(pad(x), j, k)  # noqa: E731
    v, tt, g, m = take(v_I), take(t), take(gyro), take(use)
    n = jnp.sum(m.astype(dtype))
    # Siegel's repeated median: per frame the median of its slopes to the others, then the
    # median of those (it holds while fewer than half the frames are off).
    pair = m[:, None] & m[None, :] & (tt[None, :] != tt[:, None])
    dt_pair = jnp.where(pair, tt[None, :] - tt[:, None], 1.0)
    slopes = jnp.where(pair[..., None], (v[None, :, :] - v[:, None, :]) / dt_pair[..., None],
                       jnp.nan)  # fmt: skip
    per_frame = jnp.nanmedian(slopes, axis=1)  # (k, 3)
    slope = jnp.nanmedian(jnp.where(m[:, None], per_frame, jnp.nan), axis=0)
    slope = jnp.where(jnp.isfinite(slope), slope, 0.0)
    t_mean = jnp.sum(jnp.where(m, tt, 0.0)) / jnp.maximum(n, 1.0)
    v_line = jnp.nanmedian(
        jnp.where(m[:, None], v - slope[None, :] * (tt - t_mean)[:, None], jnp.nan), axis=0
    )
    resid = v - v_line[None, :] - slope[None, :] * (tt - t_mean)[:, None]
    mad = jnp.nanmedian(jnp.where(m[:, None], jnp.abs(resid), jnp.nan), axis=0)
    sigma2 = jnp.maximum(jnp.where(jnp.isfinite(mad), 1.4826 * mad, 0.0), MIN_FRAME_STD) ** 2
    s_tt = jnp.sum(jnp.where(m, (tt - t_mean) ** 2, 0.0))
    var_slope = sigma2 / jnp.where(s_tt > 0, s_tt, 1.0)
    transport = jnp.nanmedian(jnp.where(m[:, None], jnp.cross(g, v), jnp.nan), axis=0)
    transport = jnp.where(jnp.isfinite(transport), transport, 0.0)
    w2 = jnp.nanmedian(jnp.where(m, jnp.sum(g * g, axis=-1), jnp.nan))
    prior = ACCEL_PRIOR_STD**2
    shrink = prior / (prior + var_slope)
    a_I = slope * shrink + transport
    a_var = jnp.mean(var_slope * shrink + jnp.where(jnp.isfinite(w2), w2, 0.0) * sigma2 / n)
    t_a = jnp.min(jnp.where(m, tt, jnp.inf))
    t_b = jnp.max(jnp.where(m, tt, -jnp.inf))
    enough = (n >= 3.0) & (s_tt > 0)
    return a_I.astype(dtype), t_a, t_b, a_var.astype(dtype), enough


def source_from_data(
    params: FilterParams, inputs: FilterInputs, *, window: float = 1.0
) -> SourceState:
    """A source state whose noise scale starts from the spread of the first measurements.

    The robust rules (`egovel_jax.ekf.robust`) learn each axis's variance scale lambda_i from
    the innovations, but the first updates happen before they have: an overconfident source
    then collapses P on its first frame and the state keeps that error for long after. So
    lambda_i starts at (1.4826 MAD_i)^2 / (2 median(R_ii)) over the valid frames of the first
    `window` seconds (MAD: the median absolute deviation of the differences of consecutive
    frames, whose variance is 2 sigma^2 for white noise), at least 1 and at most the scale's
    upper bound. The motion over a frame period adds to the differences, so the start errs
    on the cautious side and the scale comes down as frames are seen. Pure JAX.

    Args:
        params: FilterParams of the run (its measurement mode: R_fixed or the network's Sigma).
        inputs: FilterInputs of the run.
        window: seconds after the first valid frame.
    """
    dtype = inputs.gyro.dtype
    source = initial_source_state(dtype)
    if inputs.radar_velocity.shape[0] == 0:
        return source
    z = inputs.radar_velocity
    cov = inputs.radar_covariance
    ok = inputs.radar_valid & jnp.all(jnp.isfinite(z), axis=-1)
    ok = ok & jnp.all(jnp.isfinite(cov), axis=(-1, -2))
    t = inputs.radar_timestamps
    j = jnp.argmax(ok)
    use = ok & (t <= t[j] + window)
    cov_safe = jnp.where(ok[:, None, None], cov, jnp.eye(3, dtype=dtype))
    r_diag = jnp.diagonal(
        jax.vmap(lambda c: measurement_covariance(params, c))(cov_safe), 0, -2, -1
    )
    # Differences of consecutive valid frames: the platform's motion over one frame period
    # adds far less to them than to the spread of the frames around their median.
    zm = jnp.where(use[:, None], z, jnp.nan)
    dz = jnp.diff(zm, axis=0)
    mad = jnp.nanmedian(jnp.abs(dz - jnp.nanmedian(dz, axis=0)[None, :]), axis=0)
    r_med = jnp.nanmedian(jnp.where(use[:, None], r_diag, jnp.nan), axis=0)
    lam = jnp.clip((1.4826 * mad) ** 2 / (2.0 * r_med), 1.0, params.noise_scale_max)
    lam = jnp.where((jnp.sum(use) >= 4) & jnp.all(jnp.isfinite(lam)), lam, source.noise_scale)
    return source._replace(noise_scale=lam.astype(dtype))
