"""World realism of the simulator (docs/design.md §9, docs/simulator.md): movers met ahead of and
across the platform, ground-bounce multipath, the clutter floor, hard (open) stretches.

Paths only (no ADC synthesis), a few frames each. The references are geometry and energy:
mirror images and their path lengths by hand, the radar equation's ratios, the power of every
candidate echo, what stands above an open field's horizon.
"""

import numpy as np
import pytest

from egovel_jax.sim import SequenceSimulator, SimConfig
from egovel_jax.sim.generate import frame_stats
from egovel_jax.sim.paths import RadarModel, if_response, one_way_pattern
from egovel_jax.sim.places import OPEN_BLOCK, OPEN_EVERY, is_open_stretch
from egovel_jax.sim.scene import PLACE_CODES, PLACE_MODELS, _block_rng_fn


def _mid(sim, i):
    slots = sim.radar_times[i] + sim.geom.slot_offsets
    kin = sim.radar_kinematics(slots)
    return slots, kin, kin.position[slots.size // 2], kin.R_world_sensor[slots.size // 2]


@pytest.mark.parametrize("name", ["outdoors_run0", "edgar_army_run5"])
def test_walks_meet_moving_objects_ahead_and_across(name):
    """The 70-frame walking test runs had no mover in any frame; >= 20 % of the frames now."""
    sim = SequenceSimulator(name, SimConfig(duration=14.0))
    stats = [frame_stats(sim.frame_paths(i)) for i in range(sim.num_frames)]
    with_movers = np.array([s["num_moving_paths"] for s in stats]) > 0
    assert with_movers.mean() >= 0.2, with_movers.mean()
    mov = sim.scene.moving
    assert (~mov.follow).any()  # someone crosses the route ...
    ahead = 0
    for i in np.flatnonzero(with_movers)[::5]:
        fp = sim.frame_paths(i)
        u = fp.u_rx[fp.moving & ~fp.ghost]
        ahead += int(np.any(np.abs(np.degrees(np.arctan2(u[:, 1], u[:, 0]))) < 20.0))
    assert ahead >= 2  # ... and movers are seen straight ahead, not only at the edges
    off = SequenceSimulator(name, SimConfig(duration=3.0, moving_objects=False))
    assert off.scene.moving.s0.size == 0 and not off.frame_paths(5).moving.any()


def test_ground_bounce_has_the_image_geometry():
    """Outdoors the ground z = 0 is a mirror: ghost lengths are those of the scatterer's image
    p' = (x, y, -z) at every chirp start, and the double bounce is the image's echo, rho^2."""
    sim = SequenceSimulator("outdoors_run0", SimConfig(duration=3.0, moving_objects=False))
    i = 7
    fp = sim.frame_paths(i)
    slots, kin, p_mid, R = _mid(sim, i)
    g = fp.ghost
    assert g.sum() > 20
    img = fp.position[g] * [1.0, 1.0, -1.0]
    r = np.linalg.norm(fp.position[g][:, None] - kin.position[None], axis=2)  # (n, chirps)
    r_img = np.linalg.norm(img[:, None] - kin.position[None], axis=2)
    double = np.einsum("ij,ij->i", fp.u_tx[g], fp.u_rx[g]) > 1 - 1e-12
    assert double.any() and (~double).any()
    np.testing.assert_allclose(fp.path_length[g][double], 2 * r_img[double], atol=1e-9)
    np.testing.assert_allclose(fp.path_length[g][~double], (r + r_img)[~double], atol=1e-9)
    # The image's direction: below the horizon by as much as the scatterer is above it.
    u_img = (img - p_mid) / np.linalg.norm(img - p_mid, axis=1)[:, None] @ R
    np.testing.assert_allclose(fp.u_rx[g][double], u_img[double], atol=1e-12)
    # Amplitude against the scatterer's direct echo: rho^2 (r / r')^2 (g(u') / g(u))^2 H ratio.
    rho = PLACE_MODELS["outdoors"].multipath.floor_rho
    model = sim.config.radar
    direct = ~fp.ghost & ~fp.floor
    checked = 0
    for k in np.flatnonzero(g)[double]:
        src = np.flatnonzero(direct & np.all(fp.position == fp.position[k], axis=1))
        if src.size != 1:
            continue
        j = src[0]
        mid = fp.path_length.shape[1] // 2
        rd, ri = fp.path_length[j, mid] / 2, fp.path_length[k, mid] / 2
        ratio = (
            rho**2
            * (rd / ri) ** 2
            * (
                one_way_pattern(fp.u_rx[k : k + 1], model)
                / one_way_pattern(fp.u_rx[j : j + 1], model)
            )
            ** 2
            * if_response(sim.geom, model, np.array([2 * ri]))
            / if_response(sim.geom, model, np.array([2 * rd]))
        )
        np.testing.assert_allclose(
            np.abs(fp.amplitude[k]) / np.abs(fp.amplitude[j]), ratio, rtol=1e-3
        )
        checked += 1
    assert checked > 5


def test_clutter_floor_keeps_the_power_the_path_budget_leaves_out():
    name, i = "outdoors_run0", 4
    cfg = SimConfig(duration=2.0, moving_objects=False, multipath=False)
    everything = RadarModel(min_snr_db=-np.inf, max_paths=100_000, floor_paths=0)
    all_paths = SequenceSimulator(name, cfg._replace(radar=everything)).frame_paths(i)
    on = SequenceSimulator(name, cfg).frame_paths(i)
    off = SequenceSimulator(name, cfg._replace(clutter_floor=False)).frame_paths(i)
    power = lambda fp, m=slice(None): float(np.sum(np.abs(fp.amplitude[m]) ** 2))  # noqa: E731
    total = power(all_paths)
    assert all_paths.num_paths > 2 * on.num_paths  # the budget does leave echoes out
    assert on.num_paths <= cfg.radar.max_paths and 0 < on.floor.sum() <= cfg.radar.floor_paths
    np.testing.assert_allclose(power(on), total, rtol=1e-9)  # all of it, the floor included
    assert power(off) < total * (1 - 1e-4)
    # The floor's power sits where the left-out echoes' does (range, power-weighted).
    kept = {tuple(p) for p in on.position[~on.floor]}
    left = np.array([tuple(p) not in kept for p in all_paths.position])
    mid = on.path_length.shape[1] // 2

    def mean_range(fp, m):
        w = np.abs(fp.amplitude[m]) ** 2
        return float(np.sum(w * fp.path_length[m, mid]) / np.sum(w) / 2)

    assert mean_range(on, on.floor) == pytest.approx(mean_range(all_paths, left), rel=0.15)
    np.testing.assert_allclose(power(on, on.floor), power(all_paths, left), rtol=1e-9)


def test_long_outdoor_runs_cross_open_stretches_with_nothing_above_the_ground():
    place = "outdoors"
    block_rng = _block_rng_fn(0, PLACE_CODES[place])
    s = np.arange(0.0, 2400.0, 1.0)
    is_open = np.array([is_open_stretch(place, x, block_rng) for x in s])
    assert is_open.mean() == pytest.approx(1 / OPEN_EVERY[place], abs=0.02)
    # Any (OPEN_EVERY - 1) OPEN_BLOCK + 1 m of walk (a 60 s walk at 1.35 m/s) crosses one.
    span = int((OPEN_EVERY[place] - 1) * OPEN_BLOCK[place]) + 1
    assert np.all(np.convolve(is_open, np.ones(span), "valid") > 0)
    sim = SequenceSimulator("outdoors_run0", SimConfig(duration=100.0, moving_objects=False))
    arc = np.interp(sim.radar_times, sim._t_design, sim._s_design)
    frame_open = np.array([is_open_stretch(place, x, block_rng) for x in arc])
    assert 0.15 < frame_open.mean() < 0.6

    def above_horizon(i):  # static echoes more than 3 degrees above the radar's horizon
        fp = sim.frame_paths(i)
        _, _, p_mid, _ = _mid(sim, i)
        d = fp.position[~fp.ghost] - p_mid
        return int(np.sum(d[:, 2] > np.tan(np.radians(3.0)) * np.hypot(d[:, 0], d[:, 1])))

    # Deep inside an open block nothing stands up within range: only the ground returns.
    deep = [k for k in np.flatnonzero(frame_open) if frame_open[max(k - 60, 0) : k + 1].all()]
    assert deep
    assert above_horizon(deep[0]) == 0
    assert above_horizon(int(np.flatnonzero(~frame_open)[0])) > 30
