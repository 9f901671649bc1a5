"""Scenes per place: static clutter, extended objects, moving objects, multipath.

A scene is a cloud of point scatterers around a place's route (see `route`), with a radar
cross-section, a fixed phase, a kind and, for surfaces, a normal and an aspect law per point.
The modules behind it:
- `scene_primitives`: the scatterers, their kinds and aspect law (`aspect_factor`), and the
  builders (walls, surfaces, poles, clusters, boxes);
- `movers`: moving objects (pedestrians, cyclists, cars) and their positions over time;
- `places`: the chunk builders of each place (outdoors, longboard, mine, hallways, rooms).
This module holds the table of places (`PLACE_MODELS`) and assembles a run's `Scene`; it
re-exports the public names of the three.

Static points are generated in 10 m chunks of arc length, each from its own seed
(place, seed, chunk), so every run of a place sees the same world. Moving objects (pedestrians,
cyclists, cars) are drawn per run; they follow the route (or cross it) with their own speed and
limb / wheel motion, and violate the static-world assumption the velocity estimator relies on:
ambient ones along the route and, given the platform's motion, encounters ahead of and across
it (`movers.spawn_encounters`; `PlaceModel.encounters` per place).

Multipath per place (`PlaceModel.multipath`, `places.Mirrors`): the mine's walls and floor
(rock, rho 0.45), the hallways' walls and floor (painted walls and a polished floor, rho 0.3),
and the ground outdoors (paving and grass, rho 0.3; the longboard's asphalt 0.4): at the
grazing angles of a forward-looking radar 1.1 m above the ground the specular reflection of
asphalt or paving is strong (a Fresnel coefficient of 0.6-0.9) but its roughness (a few mm at
a 3.9 mm wavelength) scatters part of it away, exp(-2 (2 pi sigma_h sin(psi) / lambda)^2) of
the power: 0.3-0.5 left for sigma_h = 5 mm at psi = 5 degrees. The rooms have none (the loop
route's walls are not locally planar around the radar).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .movers import (
    Encounters,
    MovingObjects,
    concat_moving,
    empty_moving,
    moving_positions,
    spawn_encounters,
    spawn_moving,
)
from .places import (
    HALL_HALF_WIDTH,
    MINE_HALF_WIDTH,
    Mirrors,
    PlaceModel,
    hallway_chunk,
    longboard_chunk,
    mine_chunk,
    open_route,
    outdoors_chunk,
    room_chunk_fn,
)
from .route import Route, loop_route
from .scene_primitives import (
    ASPECT,
    KIND,
    KINDS,
    Scatterers,
    aspect_factor,
    box_points,
    cluster,
    concat_scatterers,
    placed_box,
    surface,
    vertical_line,
    wall,
)

__all__ = [
    "ASPECT",
    "CHUNK_LENGTH",
    "Encounters",
    "KIND",
    "KINDS",
    "Mirrors",
    "MovingObjects",
    "PLACE_CODES",
    "PLACE_MODELS",
    "PlaceModel",
    "Scatterers",
    "Scene",
    "aspect_factor",
    "box_points",
    "build_scene",
    "cluster",
    "moving_positions",
    "place_route",
    "placed_box",
    "scale_density",
    "spawn_moving",
    "surface",
    "vertical_line",
    "wall",
]

CHUNK_LENGTH = 10.0  # m of arc length per static-scene chunk

#: Encounter mixes: walks meet people (and on campus cyclists) ahead of and across the path.
_WALK_MIX = {"oncoming": 0.5, "leading": 0.2, "crossing": 0.3}

PLACE_MODELS: dict[str, PlaceModel] = {
    "outdoors": PlaceModel(
        "outdoors",
        "walk",
        lambda rng: open_route(rng, 2500.0, (15.0, 60.0), (0.3, 1.6), (5.0, 15.0)),
        outdoors_chunk,
        {"person": 5.0, "bicycle": 1.5},
        {"person": (0.8, 1.6), "bicycle": (3.0, 6.0)},
        {"person": (0.8, 2.5, True), "bicycle": (1.0, 1.4, True)},
        0.2,
        Mirrors(None, 0.0, 0.3),
        Encounters(12.0, {"person": 0.75, "bicycle": 0.25}, _WALK_MIX),
    ),
    "longboard": PlaceModel(
        "longboard",
        "ride",
        lambda rng: open_route(rng, 5000.0, (40.0, 120.0), (0.3, 1.6), (15.0, 30.0)),
        longboard_chunk,
        {"car": 1.0, "person": 3.0, "bicycle": 1.0},
        {"car": (5.0, 11.0), "person": (0.8, 1.6), "bicycle": (3.0, 6.5)},
        {"car": (1.3, 2.2, False), "person": (3.8, 5.0, True), "bicycle": (-2.7, -2.3, False)},
        0.1,
        Mirrors(None, 0.0, 0.4),
        Encounters(
            6.0,
            {"car": 0.4, "bicycle": 0.3, "person": 0.3},
            {"oncoming": 0.5, "leading": 0.25, "crossing": 0.25},
            (8.0, 14.0),
        ),
    ),
    "edgar_army": PlaceModel(
        "edgar_army",
        "walk",
        lambda rng: open_route(rng, 2000.0, (20.0, 70.0), (0.2, 0.9), (15.0, 40.0)),
        mine_chunk,
        {"person": 1.2},
        {"person": (0.8, 1.4)},
        {"person": (0.7, 1.4, True)},
        0.0,
        Mirrors(MINE_HALF_WIDTH, 0.45, 0.45),
        # Miners walking the drift, and crossing it at the side drifts.
        Encounters(20.0, {"person": 1.0}, {"oncoming": 0.55, "leading": 0.2, "crossing": 0.25}),
    ),
    "ec_hallways": PlaceModel(
        "ec_hallways",
        "walk",
        lambda rng: open_route(rng, 2000.0, (15.0, 45.0), (0, 0), (1.6, 2.2), right_angles=True),
        hallway_chunk,
        {"person": 5.0},
        {"person": (0.8, 1.5)},
        {"person": (0.55, 0.9, True)},
        0.0,
        Mirrors(HALL_HALF_WIDTH, 0.3, 0.3),
        Encounters(12.0, {"person": 1.0}, {"oncoming": 0.55, "leading": 0.2, "crossing": 0.25}),
    ),
    **{
        name: PlaceModel(
            name,
            "walk",
            route_fn,
            room_chunk_fn(size, height, furniture),
            {"person": rate},
            {"person": (0.6, 1.3 if name != "aspen" else 1.4)},
            {"person": (0.7, 1.2, True)},
            0.0,
            None,
            Encounters(9.0, {"person": 1.0}, _WALK_MIX, (3.0, 8.0)),
        )
        for name, route_fn, size, height, furniture, rate in (
            ("arpg_lab", lambda rng: loop_route(8.0, 5.0, 1.5), (8.0, 5.0), 3.0, 2.5, 6.0),
            (
                "edgar_classroom",
                lambda rng: loop_route(10.0, 7.0, 1.5),
                (10.0, 7.0),
                3.2,
                2.5,
                4.0,
            ),
            ("aspen", lambda rng: loop_route(14.0, 9.0, 2.0), (14.0, 9.0), 4.0, 2.0, 4.0),
        )
    },
}

PLACE_CODES = {name: i + 1 for i, name in enumerate(PLACE_MODELS)}


def _block_rng_fn(seed: int, code: int):
    def block_rng(s: float, block_length: float, side: float) -> np.random.Generator:
        k = int(np.floor(s / block_length))
        return np.random.default_rng([seed, code, 5000 + k, int(side > 0), int(block_length)])

    return block_rng


class Scene(NamedTuple):
    """Everything a run sees: the route, static points (with a k-d tree), moving objects."""

    place: str
    route: Route
    static: Scatterers
    tree: cKDTree
    moving: MovingObjects
    multipath: Mirrors | None


def place_route(place: str, seed: int) -> Route:
    """The place's route: the same for every run (seeded by place and seed only)."""
    model = _model(place)
    return model.route_fn(np.random.default_rng([seed, PLACE_CODES[place], 999]))


def _model(place: str) -> PlaceModel:
    if place not in PLACE_MODELS:
        raise ValueError(f"place: expected one of {sorted(PLACE_MODELS)}, found {place!r}")
    return PLACE_MODELS[place]


def scale_density(static: Scatterers, density: float, rng: np.random.Generator) -> Scatterers:
    """The scatterers with their number scaled by `density` (each keeps its own RCS).

    Each point is kept floor(density) times, plus once more with probability frac(density);
    copies after the first move by N(0, 5 cm) per axis and get a fresh phase, so a denser scene
    has more distinct scatterers (more of them per range-Doppler cell), a sparser one fewer.
    The clutter power per area scales with the density too.

    Raises:
        ValueError: a negative or non-finite density.
    """
    if not (np.isfinite(density) and density >= 0):
        raise ValueError(f"scene_density: expected a finite value >= 0, found {density}")
    n = static.position.shape[0]
    whole = int(np.floor(density))
    copies = whole + (rng.random(n) < density - whole)
    idx = np.repeat(np.arange(n), copies)
    first = np.ones(idx.size, bool)
    first[1:] = idx[1:] != idx[:-1]
    pos = static.position[idx] + (~first)[:, None] * rng.normal(0.0, 0.05, (idx.size, 3))
    phase = np.where(first, static.phase[idx], rng.uniform(0, 2 * np.pi, idx.size))
    return Scatterers(pos, static.rcs[idx], phase, static.normal[idx], static.kind[idx])


def build_scene(
    place: str,
    seed: int,
    route: Route,
    s_lo: float,
    s_hi: float,
    run_rng: np.random.Generator,
    duration: float,
    moving: bool = True,
    density: float = 1.0,
    platform: tuple[np.ndarray, np.ndarray] | None = None,
) -> Scene:
    """Static points of the chunks covering [s_lo, s_hi] (+20 m) and the run's moving objects.

    Args:
        density: scales the number of static scatterers (`scale_density`); 1 keeps the
            place's scene as built. Moving objects are not scaled.
        platform: (times, arc lengths) of the platform's motion along the route: adds the
            place's encounters (`movers.spawn_encounters`), drawn from `run_rng` after the
            ambient movers. None: ambient movers only.
    """
    model = _model(place)
    code = PLACE_CODES[place]
    if route.closed:
        chunks = [0]
        lo, hi = 0.0, route.length
    else:
        lo = max(s_lo - 20.0, 0.0)
        hi = min(s_hi + 20.0, route.length)
        chunks = range(int(lo // CHUNK_LENGTH), int(hi // CHUNK_LENGTH) + 1)
    parts = []
    for c in chunks:
        rng = np.random.default_rng([seed, code, 1000 + c])
        a = c * CHUNK_LENGTH
        b = min(a + CHUNK_LENGTH, route.length)
        if route.closed:
            a, b = 0.0, route.length
        if b > a:
            parts.append(model.chunk_fn(route, rng, a, b, _block_rng_fn(seed, code)))
    static = concat_scatterers(parts)
    if density != 1.0:
        static = scale_density(static, density, np.random.default_rng([seed, code, 4242]))
    if moving and model.moving_kinds:
        mov = spawn_moving(
            run_rng,
            route,
            lo,
            hi,
            model.moving_kinds,
            model.moving_speeds,
            model.moving_lateral,
            duration,
            model.crossing_fraction,
        )
    else:
        mov = empty_moving()
    if moving and platform is not None and model.encounters is not None:
        met = spawn_encounters(
            run_rng,
            route,
            np.asarray(platform[0], np.float64),
            np.asarray(platform[1], np.float64),
            model.encounters,
            model.moving_speeds,
            model.moving_lateral,
            duration,
        )
        mov = concat_moving(mov, met)
    return Scene(place, route, static, cKDTree(static.position), mov, model.multipath)
