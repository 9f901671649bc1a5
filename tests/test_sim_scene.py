"""Scenes and per-frame paths: geometry, clutter density, strengths, movers, ghosts.

docs/design.md §9.
"""

import numpy as np
import pytest

from egovel_jax.sim import KINDS, SequenceSimulator, SimConfig
from egovel_jax.sim.paths import one_way_pattern
from egovel_jax.sim.scene import KIND, aspect_factor

PLACES = [
    "outdoors_run0",
    "longboard_run2",
    "edgar_army_run5",
    "ec_hallways_run0",
    "arpg_lab_run0",
    "edgar_classroom_run1",
    "aspen_run3",
]


@pytest.fixture(scope="module")
def sims():
    return {n: SequenceSimulator(n, SimConfig(duration=10.0)) for n in PLACES}


def _radial_rate(sim, fp):
    g = sim.geom
    return (
        (fp.path_length[:, -1] - fp.path_length[:, 0])
        / (g.slot_offsets[-1] - g.slot_offsets[0])
        / 2
    )


def test_static_paths_follow_the_radar_motion(sims):
    """For a static echo, dr/dt = -u . v_radar and L = 2 |p - radar| at every chirp start."""
    sim = sims["longboard_run2"]
    i = 20
    fp = sim.frame_paths(i)
    slots = sim.radar_times[i] + sim.geom.slot_offsets
    kin = sim.radar_kinematics(slots)
    static = ~fp.moving & ~fp.ghost
    assert static.sum() > 300
    rr = _radial_rate(sim, fp)[static]
    v = kin.velocity_sensor[slots.size // 2]
    # Directions are taken at mid-frame; the rate is the frame's mean.
    np.testing.assert_allclose(rr, -(fp.u_rx[static] @ v), atol=0.02)
    d = np.linalg.norm(fp.position[static][:, None, :] - kin.position[None, :, :], axis=2)
    np.testing.assert_allclose(fp.path_length[static], 2 * d, atol=1e-9)
    np.testing.assert_array_equal(fp.u_tx[static], fp.u_rx[static])


@pytest.mark.parametrize("name", PLACES)
def test_clutter_is_dense_and_realistically_strong(sims, name):
    sim = sims[name]
    wf = sim.calib.waveform
    snr, multi, occupied, counts = [], 0, 0, []
    for i in range(0, sim.num_frames, 12):
        fp = sim.frame_paths(i)
        counts.append(fp.num_paths)
        snr.append(fp.snr_db)
        mid = fp.path_length.shape[1] // 2
        rb = np.round(fp.path_length[:, mid] / 2 / wf.range_resolution).astype(int)
        db = np.round(_radial_rate(sim, fp) / wf.velocity_resolution).astype(int) % 16
        cells: dict = {}
        for k in np.flatnonzero(fp.snr_db > 3):
            cells.setdefault((rb[k], db[k]), []).append(k)
        occupied += len(cells)
        for idx in cells.values():  # several scatterers at clearly different angles
            if len(idx) > 1 and np.min(fp.u_rx[idx] @ fp.u_rx[idx].T) < np.cos(np.radians(5)):
                multi += 1
    snr = np.concatenate(snr)
    assert min(counts) > 400 and max(counts) <= sim.config.radar.max_paths
    assert multi / occupied > (0.1 if name.startswith("longboard") else 0.3)
    # Most returns 10-20 dB over the noise floor, a few strong ones, nothing absurd.
    assert 3.0 < np.median(snr) < 28.0
    assert np.percentile(snr, 99) > 30.0
    assert snr.max() < 95.0


def test_kinds_and_extended_objects(sims):
    st = sims["ec_hallways_run0"].scene.static
    kinds = {KINDS[k] for k in np.unique(st.kind)}
    assert {"ground", "wall", "ceiling", "metal"} <= kinds
    st = sims["longboard_run2"].scene.static
    assert {"ground", "wall", "pole", "vegetation"} <= {KINDS[k] for k in np.unique(st.kind)}
    # Walls are many points on a sub-resolution grid, not a few isolated reflectors.
    walls = st.position[st.kind == KIND["wall"]]
    nn = np.sort(np.linalg.norm(walls[:200, None] - walls[None, :], axis=2), axis=1)[:, 1]
    assert np.median(nn) < 0.35


def test_moving_objects_violate_the_static_world(sims):
    found = 0
    for name in ("outdoors_run0", "longboard_run2", "ec_hallways_run0"):
        sim = sims[name]
        for i in range(0, sim.num_frames, 4):
            fp = sim.frame_paths(i)
            if not fp.moving.any():
                continue
            slots = sim.radar_times[i] + sim.geom.slot_offsets
            v = sim.radar_kinematics(slots).velocity_sensor[slots.size // 2]
            static_rate = -(fp.u_rx[fp.moving] @ v)
            if np.max(np.abs(_radial_rate(sim, fp)[fp.moving] - static_rate)) > 0.3:
                found += 1
    assert found >= 3


def test_mine_has_multipath_ghosts(sims):
    sim = sims["edgar_army_run5"]
    fp = sim.frame_paths(10)
    assert fp.ghost.sum() > 50
    g = fp.ghost
    bistatic = g & (np.einsum("ij,ij->i", fp.u_tx, fp.u_rx) < 0.999)
    assert bistatic.sum() > 20  # leaves along one direction, returns along another
    mid = fp.path_length.shape[1] // 2
    slots = sim.radar_times[10] + sim.geom.slot_offsets
    radar = sim.radar_kinematics(slots).position[mid]
    direct = 2 * np.linalg.norm(fp.position[g] - radar, axis=1)
    assert np.all(fp.path_length[g, mid] > direct - 1e-6)  # a detour, never a shortcut
    assert np.abs(fp.amplitude[g]).max() < np.abs(fp.amplitude[~g]).max()
    # Where a place has no mirror there is no ghost: the rooms (outdoors the ground is one now,
    # tests/test_sim_realism.py).
    assert sims["arpg_lab_run0"].frame_paths(10).ghost.sum() == 0
    off = SequenceSimulator("edgar_army_run5", SimConfig(duration=3.0, multipath=False))
    assert off.frame_paths(5).ghost.sum() == 0


def test_aspect_and_antenna_pattern():
    n = np.array([[1.0, 0.0, 0.0]] * 3)
    u = np.array([[-1.0, 0.0, 0.0], [-np.sqrt(0.5), np.sqrt(0.5), 0.0], [1.0, 0.0, 0.0]])
    wall = np.full(3, KIND["wall"], np.int8)
    f = aspect_factor(wall, n, u)
    assert f[0] == pytest.approx(1.0) and 0.15 < f[1] < 1.0 and f[2] == 0.0  # behind: unseen
    pole = np.full(3, KIND["pole"], np.int8)
    np.testing.assert_allclose(aspect_factor(pole, np.zeros((3, 3)), u), 1.0)
    from egovel_jax.sim.paths import RadarModel

    m = RadarModel()
    az = np.radians([0.0, 45.0, 80.0, 100.0])
    dirs = np.stack([np.cos(az), np.sin(az), np.zeros(4)], 1)
    g = one_way_pattern(dirs, m)
    assert g[0] == pytest.approx(1.0) and g[1] == pytest.approx(np.cos(np.radians(45)))
    assert g[3] == 0.0  # behind the array
    el = np.radians(20.0)
    g_el = one_way_pattern(np.array([[np.cos(el), 0.0, np.sin(el)]]), m)
    assert g_el[0] == pytest.approx(np.cos(el) ** 3)  # narrower in elevation
