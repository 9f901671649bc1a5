"""Simulated trajectories and routes: analytic derivatives, motion character (docs/design.md §9).

Finite differences of the evaluated poses are the independent reference for the closed-form
velocity, acceleration, angular rate and angular acceleration.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egovel_jax.sim import SequenceSimulator, SimConfig
from egovel_jax.sim.route import loop_route, make_route, route_point
from egovel_jax.sim.trajectory import Trajectory, euler_zyx_matrix, rigid_sensor


@pytest.fixture(scope="module")
def sims():
    return {
        n: SequenceSimulator(n, SimConfig.noiseless(duration=8.0))
        for n in ("longboard_run2", "outdoors_run0", "ec_hallways_run0", "arpg_lab_run1")
    }


@pytest.mark.parametrize(
    "name", ["longboard_run2", "outdoors_run0", "ec_hallways_run0", "arpg_lab_run1"]
)
def test_derivatives_match_finite_differences(sims, name):
    tr = sims[name].trajectory
    t = np.linspace(-1.0, 9.0, 500)
    h = 1e-4
    k, kp, km = tr.evaluate(t), tr.evaluate(t + h), tr.evaluate(t - h)
    np.testing.assert_allclose(k.velocity, (kp.position - km.position) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(k.acceleration, (kp.velocity - km.velocity) / (2 * h), atol=1e-5)
    dR = np.einsum("tji,tjk->tik", km.R_world_base, kp.R_world_base)  # R(t-h)^T R(t+h)
    np.testing.assert_allclose(
        k.omega_base, Rotation.from_matrix(dR).as_rotvec() / (2 * h), atol=1e-6
    )
    np.testing.assert_allclose(k.alpha_base, (kp.omega_base - km.omega_base) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(
        np.einsum("tji,tjk->tik", k.R_world_base, k.R_world_base),
        np.broadcast_to(np.eye(3), (t.size, 3, 3)),
        atol=1e-12,
    )


def test_sensor_lever_arm_kinematics(sims):
    """A rig point's velocity/acceleration equal the derivatives of its position."""
    tr = sims["outdoors_run0"].trajectory
    R_bs = euler_zyx_matrix(0.3, -0.2, 2.5)
    p_bs = np.array([0.3, -0.2, 0.5])
    t = np.linspace(0.0, 8.0, 300)
    h = 1e-4
    s, sp, sm = (rigid_sensor(tr.evaluate(x), R_bs, p_bs) for x in (t, t + h, t - h))
    np.testing.assert_allclose(s.velocity, (sp.position - sm.position) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(s.acceleration, (sp.velocity - sm.velocity) / (2 * h), atol=1e-5)
    dR = np.einsum("tji,tjk->tik", sm.R_world_sensor, sp.R_world_sensor)
    np.testing.assert_allclose(
        s.omega_sensor, Rotation.from_matrix(dR).as_rotvec() / (2 * h), atol=1e-6
    )
    np.testing.assert_allclose(
        s.velocity_sensor, np.einsum("tji,tj->ti", s.R_world_sensor, s.velocity), atol=1e-12
    )


def test_longboard_is_fast_and_smooth(sims):
    tr = sims["longboard_run2"].trajectory
    k = tr.evaluate(np.linspace(0.0, 8.0, 801))
    speed = np.linalg.norm(k.velocity, axis=1)
    assert speed.min() > 2.8 and speed.max() < 6.3 and np.ptp(speed) > 0.3
    assert np.abs(k.acceleration).max() < 6.0  # carving, not jerking
    assert np.abs(k.omega_base).max() < 1.0


@pytest.mark.parametrize("name", ["longboard_run2", "outdoors_run0"])
def test_speed_scale_scales_the_speed_and_nothing_else(sims, name):
    """The same world and run at 1.3x the speed range: the sigmoid speed profile maps
    [lo, hi] to [1.3 lo, 1.3 hi], so the design speed scales by 1.3 (the same
    random process), up to the gait's oscillations, which average out."""
    fast = SequenceSimulator(name, SimConfig.noiseless(duration=8.0, speed_scale=1.3))
    slow = sims[name]
    t = np.linspace(0.0, 8.0, 81)
    v_fast = np.linalg.norm(fast.trajectory.evaluate(t).velocity[:, :2], axis=1)
    v_slow = np.linalg.norm(slow.trajectory.evaluate(t).velocity[:, :2], axis=1)
    assert 1.27 < v_fast.mean() / v_slow.mean() < 1.33
    assert slow.config.flags()["speed_scale"] == 1.0
    assert fast.config.flags()["speed_scale"] == 1.3
    with pytest.raises(ValueError, match="speed_scale"):
        SequenceSimulator(name, SimConfig.noiseless(duration=1.0, speed_scale=0.0))


def test_walking_has_a_gait(sims):
    """Vertical bob at the step frequency (about 2 Hz) on the handheld rig."""
    tr = sims["outdoors_run0"].trajectory
    t = np.arange(0.0, 8.0, 0.01)
    k = tr.evaluate(t)
    speed = np.linalg.norm(k.velocity[:, :2], axis=1)
    assert 0.6 < speed.mean() < 1.8
    vz = k.velocity[:, 2] - k.velocity[:, 2].mean()
    spec = np.abs(np.fft.rfft(vz * np.hanning(t.size)))
    f = np.fft.rfftfreq(t.size, 0.01)
    assert 1.4 < f[np.argmax(spec)] < 2.8
    assert 0.05 < vz.std() < 0.4  # m/s: hands bob by 1-2 cm at ~2 Hz


def test_trajectory_rejects_times_outside_its_span(sims):
    tr = sims["outdoors_run0"].trajectory
    with pytest.raises(ValueError, match="outside its span"):
        tr.evaluate([tr.t_max + 1.0])
    with pytest.raises(ValueError, match=r"samples \(n, 6\)"):
        Trajectory(np.arange(10.0), np.zeros((10, 5)))


def test_routes_are_smooth_and_loops_close():
    loop = loop_route(8.0, 5.0, 1.5)
    a = route_point(loop, np.array([0.0, loop.length]))
    np.testing.assert_allclose(a.xy[0], a.xy[1], atol=1e-9)
    np.testing.assert_allclose(a.tangent[0], a.tangent[1], atol=1e-9)
    s = np.linspace(0, loop.length, 2000)
    rp = route_point(loop, s)
    np.testing.assert_allclose(np.linalg.norm(rp.tangent, axis=1), 1.0, atol=1e-12)
    ds = np.linalg.norm(np.diff(rp.xy, axis=0), axis=1)
    np.testing.assert_allclose(ds, np.diff(s), rtol=1e-3)  # parameterised by arc length
    with pytest.raises(ValueError, match="ends are"):
        make_route(np.array([[1.0, 2.0, np.pi / 2]]), 10.0, closed=True)
    open_route = make_route(np.zeros((0, 3)), 50.0)
    with pytest.raises(ValueError, match="outside the route"):
        route_point(open_route, np.array([60.0]))
