"""init_from_data's velocity: the median over a window, per-frame lever arm and rotation."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egovel_jax import ekf
from egovel_jax.ekf import init as init_mod
from egovel_jax.ekf.imu_presets import imu_preset

OPTS = ekf.CPU_COMPILER_OPTIONS
G = np.array([0.0, 0.0, 9.81])
R_IR = Rotation.from_euler("ZYX", [0.3, -0.2, 0.1]).as_matrix()
P_IR = np.array([0.12, -0.05, 0.08])
V_W = np.array([1.2, -0.4, 0.1])


def _data(yaw_rate: float = 0.0, wobble: bool = False):
    """A level IMU turning about the vertical at `yaw_rate` with a constant world velocity;
    radar frames at 5 Hz from 0.1 s measure z = R_IR^T (R_WI^T v_W + w x p_IR)."""
    t = np.arange(0.0, 2.5, 0.005)
    tr = 0.1 + 0.2 * np.arange(11)
    gyro = np.zeros((t.size, 3))
    gyro[:, 2] = yaw_rate
    if wobble:  # per-frame rates that make the lever arm differ between frames
        gyro[:, 0] = 0.4 * np.sin(7.0 * t)
        gyro[:, 1] = 0.3 * np.cos(5.0 * t)
    accel = np.broadcast_to(G, (t.size, 3)).copy()
    w_r = np.stack([np.interp(tr, t, gyro[:, k]) for k in range(3)], axis=1)
    R_WI = Rotation.from_euler("Z", yaw_rate * tr[:, None]).as_matrix()  # (N, 3, 3)
    v_I = np.einsum("nji,j->ni", R_WI, V_W) + np.cross(w_r, P_IR)
    z = v_I @ R_IR  # R_IR^T v_I per row
    return t, gyro, accel, tr, z


def _init(inputs, **kw):
    # These checks of the velocity window have an accelerometer that reads gravity alone while
    # the gyro turns; levelling with the motion (tested below) would rightly not believe it.
    kw.setdefault("level_with_motion", False)
    params = ekf.make_params(R_imu_radar=R_IR, p_imu_radar=P_IR)
    fn = jax.jit(functools.partial(ekf.init_from_data, **kw), compiler_options=OPTS)
    return np.asarray(fn(params, inputs).state.v_W)


def test_an_outlying_first_frame_does_not_move_the_median(x64):
    t, gyro, accel, tr, z = _data()
    z[0] += [2.5, -1.5, 0.8]  # a valid but wrong first frame (an aliased Doppler solution)
    inputs = ekf.make_filter_inputs(t, gyro, accel, tr, z)
    np.testing.assert_allclose(_init(inputs), V_W, atol=1e-9)
    # The first frame alone (the former behaviour) takes the outlier.
    assert np.abs(_init(inputs, velocity_window=0.0) - V_W).max() > 0.5
    # Invalid and non-finite frames are left out of the window's median.
    z[1:3] = np.nan
    z[3] += 5.0
    valid = np.ones(tr.size, bool)
    valid[4] = False
    inputs = ekf.make_filter_inputs(t, gyro, accel, tr, z, radar_valid=valid)
    np.testing.assert_allclose(_init(inputs, velocity_window=1.6), V_W, atol=1e-9)


def test_each_frame_uses_its_own_gyro_for_the_lever_arm(x64):
    t, gyro, accel, tr, z = _data(wobble=True)
    inputs = ekf.make_filter_inputs(t, gyro, accel, tr, z)
    # Frames differ (the lever arm turns with the gyro), yet each maps back to the same v_W.
    assert np.ptp(z, axis=0).max() > 0.02
    np.testing.assert_allclose(_init(inputs), V_W, atol=1e-6)


def test_rotate_with_gyro_takes_the_turning_out(x64):
    t, gyro, accel, tr, z = _data(yaw_rate=0.4)
    inputs = ekf.make_filter_inputs(t, gyro, accel, tr, z)
    np.testing.assert_allclose(_init(inputs, rotate_with_gyro=True), V_W, atol=1e-5)
    # Without it the frames are rotated with the initial attitude: the median is turned by
    # ~0.4 rad/s x 0.5 s.
    assert np.abs(_init(inputs) - V_W).max() > 0.1


def test_no_valid_frame_gives_zero_velocity_and_preset_biases_reach_p0(x64):
    t, gyro, accel, tr, z = _data()
    inputs = ekf.make_filter_inputs(t, gyro, accel, tr, z, radar_valid=np.zeros(tr.size, bool))
    np.testing.assert_array_equal(_init(inputs), 0.0)
    preset = imu_preset("consumer-mems")
    params = ekf.make_params(**preset.filter_kwargs())
    init = ekf.init_from_data(params, inputs, **preset.init_kwargs())
    P = np.diag(np.asarray(init.P))
    np.testing.assert_allclose(P[6:9], preset.gyro_bias_std**2, rtol=1e-12)
    np.testing.assert_allclose(P[9:12], preset.accel_bias_std**2, rtol=1e-12)


def test_float32_under_jit():
    for data, kw in ((_data(wobble=True), {}), (_data(yaw_rate=0.4), {"rotate_with_gyro": True})):
        inputs = ekf.make_filter_inputs(*data, dtype=jnp.float32)
        v = _init(inputs, **kw)
        assert v.dtype == np.float32
        np.testing.assert_allclose(v, V_W, atol=1e-4)


@pytest.mark.parametrize("window", [0.0, 0.5, 3.0])
def test_window_sizes_all_recover_a_consistent_velocity(x64, window):
    t, gyro, accel, tr, z = _data()
    inputs = ekf.make_filter_inputs(t, gyro, accel, tr, z)
    np.testing.assert_allclose(_init(inputs, velocity_window=window), V_W, atol=1e-9)


# --- levelling on a moving platform (`level_with_motion`) -----------------------------------

R_TILT = Rotation.from_euler("ZYX", [0.7, 0.12, -0.09]).as_matrix()  # R_WI at the start


def _up_error(init, R_WI) -> float:
    """rad between the levelled and the true gravity direction in the IMU frame."""
    R0 = np.asarray(Rotation.from_quat(np.asarray(init.state.q_WI)).as_matrix())
    a, b = R0.T @ [0.0, 0.0, 1.0], R_WI.T @ [0.0, 0.0, 1.0]
    return float(np.arccos(np.clip(a @ b, -1.0, 1.0)))


def _init_state(inputs, **kw):
    params = ekf.make_params(R_imu_radar=R_IR, p_imu_radar=P_IR)
    return jax.jit(functools.partial(ekf.init_from_data, **kw), compiler_options=OPTS)(
        params, inputs
    )


def _accelerating(noise_std: float = 0.0, seed: int = 0):
    """A tilted IMU that does not turn, on a platform accelerating at a_W (1.8 m/s^2
    horizontally): the accelerometer reads R^T (a_W + g), the frames z = R_IR^T R^T v_W(t)."""
    a_W = np.array([1.5, -1.0, 0.0])
    t = np.arange(0.0, 2.5, 0.005)
    tr = 0.1 + 0.2 * np.arange(11)
    accel = np.broadcast_to(R_TILT.T @ (a_W + G), (t.size, 3)).copy()
    v_W = V_W + tr[:, None] * a_W
    z = (v_W @ R_TILT) @ R_IR  # rows: R_IR^T R^T v_W
    z += noise_std * np.random.default_rng(seed).standard_normal(z.shape)
    return ekf.make_filter_inputs(t, np.zeros((t.size, 3)), accel, tr, z)


def _curving():
    """A longboard in a curve: 5 m/s forward in the IMU frame, turning at 0.4 rad/s about the
    vertical, so a_I = w_I x v_I = 2 m/s^2 sideways while the speed is constant."""
    w_I = R_TILT.T @ [0.0, 0.0, 0.4]
    v_I = R_TILT.T @ [5.0, 0.0, 0.0]
    t = np.arange(0.0, 2.5, 0.005)
    tr = 0.1 + 0.2 * np.arange(11)
    gyro = np.broadcast_to(w_I, (t.size, 3)).copy()
    accel = np.broadcast_to(np.cross(w_I, v_I) + R_TILT.T @ G, (t.size, 3)).copy()
    z = np.broadcast_to((v_I + np.cross(w_I, P_IR)) @ R_IR, (tr.size, 3)).copy()
    return ekf.make_filter_inputs(t, gyro, accel, tr, z)


@pytest.mark.parametrize("make", [_accelerating, _curving], ids=["accelerating", "curving"])
def test_levelling_takes_the_platforms_acceleration_out(x64, make):
    inputs = make()
    # Without the motion the accelerometer's gravity is tilted by atan(|a_h| / g) ~ 0.18 rad.
    assert _up_error(_init_state(inputs, level_with_motion=False), R_TILT) > 0.15
    init = _init_state(inputs)
    assert _up_error(init, R_TILT) < 1e-4
    # Exact frames: the tilt prior is the given one and half the angle the correction turned
    # the gravity by (the fit's noise floor adds ~1e-4 rad).
    plain = _init_state(inputs, level_with_motion=False)
    turn = _up_error(plain, R_TILT)  # the levelled attitude is the true one
    expected = np.sqrt(0.03**2 + (turn / 2) ** 2)
    assert np.sqrt(np.asarray(init.P)[0, 0]) == pytest.approx(expected, abs=2e-4)


def test_a_noisy_source_widens_the_tilt_prior_by_its_fit(x64):
    sigma = 0.3
    inputs = _accelerating(noise_std=sigma, seed=4)
    init = _init_state(inputs)
    # Reference in NumPy: the repeated-median line of the IMU-frame velocities of the frames
    # in the first second (no turning, no lever arm: v_I = R_IR z), the MAD of its residuals,
    # the slope shrunk by the prior, the variance over g^2 added to the tilt's.
    tr = np.asarray(inputs.radar_timestamps)
    use = tr <= tr[0] + 1.0
    v_I = np.asarray(inputs.radar_velocity)[use] @ R_IR.T
    tt = tr[use]
    n = use.sum()
    per_frame = [
        np.median([(v_I[j] - v_I[i]) / (tt[j] - tt[i]) for j in range(n) if j != i], axis=0)
        for i in range(n)
    ]
    slope = np.median(per_frame, axis=0)
    line = np.median(v_I - slope * (tt - tt.mean())[:, None], axis=0)
    mad = np.median(np.abs(v_I - line - slope * (tt - tt.mean())[:, None]), axis=0)
    s2 = np.maximum(1.4826 * mad, init_mod.MIN_FRAME_STD) ** 2
    var_s = s2 / np.sum((tt - tt.mean()) ** 2)
    k = init_mod.ACCEL_PRIOR_STD**2 / (init_mod.ACCEL_PRIOR_STD**2 + var_s)
    # The levelling uses the accelerometer over the frames' span less the shrunk slope.
    ti = np.asarray(inputs.imu_timestamps)
    f = np.asarray(inputs.accel)[(ti >= tt[0]) & (ti <= tt[-1])].mean(axis=0)
    up = f - slope * k
    turn = np.arccos(f @ up / np.linalg.norm(f) / np.linalg.norm(up))
    expected = 0.03**2 + np.mean(var_s * k) / 9.80665**2 + (turn / 2) ** 2
    np.testing.assert_allclose(np.asarray(init.P)[0, 0], expected, rtol=1e-6)
    assert np.mean(var_s * k) / 9.80665**2 > 0.01**2  # the noise counts
    R0 = Rotation.from_quat(np.asarray(init.state.q_WI)).as_matrix()
    np.testing.assert_allclose(R0.T @ [0, 0, 1], up / np.linalg.norm(up), atol=1e-9)


def test_aliased_frames_fewer_than_half_do_not_tilt_the_levelling(x64):
    inputs = _accelerating()
    z = np.asarray(inputs.radar_velocity).copy()
    z[[0, 3]] += [[2.5, -1.5, 0.8], [-3.0, 1.0, 2.0]]  # 2 of the 6 frames of the window
    init = _init_state(inputs._replace(radar_velocity=jnp.asarray(z)))
    assert _up_error(init, R_TILT) < 1e-3


def test_fewer_than_three_frames_level_on_the_accelerometer_alone(x64):
    inputs = _accelerating()
    valid = np.zeros(inputs.radar_velocity.shape[0], bool)
    valid[[0, 1]] = True
    inputs = inputs._replace(radar_valid=jnp.asarray(valid))
    a, b = _init_state(inputs), _init_state(inputs, level_with_motion=False)
    np.testing.assert_allclose(np.asarray(a.state.q_WI), np.asarray(b.state.q_WI), atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.P), np.asarray(b.P), atol=1e-15)


def test_the_start_has_finite_gradients_where_the_correction_vanishes(x64):
    """A platform at rest: the correction vanishes and the two gravity vectors are parallel to
    rounding; the start (its masked medians and the angle between them) stays differentiable."""
    t = np.arange(0.0, 2.5, 0.005)
    tr = 0.1 + 0.2 * np.arange(11)
    accel = np.broadcast_to(R_TILT.T @ G, (t.size, 3)).copy()
    inputs = ekf.make_filter_inputs(t, np.zeros((t.size, 3)), accel, tr, np.zeros((tr.size, 3)))
    params = ekf.make_params(R_imu_radar=R_IR, p_imu_radar=P_IR)

    def tilt_var(accel):
        return ekf.init_from_data(params, inputs._replace(accel=accel)).P[0, 0]

    assert _up_error(ekf.init_from_data(params, inputs), R_TILT) < 1e-9
    g = jax.grad(tilt_var)(inputs.accel)
    assert np.all(np.isfinite(np.asarray(g)))
