"""Places: how each Coloradar place's static scene is built, chunk by chunk (docs/design.md §9).

A place is a route (`route_fn`) and a chunk builder (`chunk_fn`) that fills a stretch of it with
scatterers from the primitives (`scene_primitives`); the table of places, with their moving
objects and multipath, is `scene.PLACE_MODELS`.

Places (docs/design.md §9 and the Coloradar sequences):
- outdoors: campus walkway; grass and paving, building facades, trees, lamp posts, benches, bike
  racks; pedestrians and cyclists.
- longboard: campus road ridden at 3-6 m/s; asphalt, kerbs, lamp posts and signs, trees, buildings,
  parked cars; moving cars, cyclists, pedestrians.
- edgar_army: mine tunnel (about 4 m wide, 3.5 m high) with rough rock close by on all sides, rock
  bolts, pipes, side drifts, parked machinery; multipath ghosts off the walls and floor; rarely a
  person.
- ec_hallways: building corridors with right-angle turns; walls, doors with metal frames, floor,
  ceiling lights, junctions; people.
- arpg_lab, edgar_classroom, aspen: rooms walked round in a loop; walls, floor, ceiling,
  furniture; a few people.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .movers import Encounters
from .route import Route, make_route, random_turns, route_to_world
from .scene_primitives import (
    Scatterers,
    box_points,
    cluster,
    concat_scatterers,
    jittered_grid,
    lognormal,
    make_scatterers,
    placed_box,
    surface,
    vertical_line,
    wall,
    yaw_matrix,
)


class Mirrors(NamedTuple):
    """A place's specular surfaces for multipath (`paths.mirror_planes`).

    Attributes:
        half_width: m, walls at +-half_width from the centreline (locally planar at the radar),
            or None for no walls (open air).
        wall_rho: amplitude reflectivity of the walls.
        floor_rho: amplitude reflectivity of the floor / ground (the plane z = 0); 0 for none.
    """

    half_width: float | None
    wall_rho: float
    floor_rho: float


class PlaceModel(NamedTuple):
    """How a place is built.

    `route_fn(rng) -> Route`; `chunk_fn(route, rng, s0, s1, block_rng) -> Scatterers` builds the
    static points of one chunk; `block_rng(s, block_length, side)` gives a generator shared by
    all chunks of a longer block (so a building facade spans several chunks consistently).
    `moving_kinds` are the ambient movers per 100 m (`movers.spawn_moving`), `encounters` those
    met ahead of and across the platform (`movers.spawn_encounters`).
    """

    name: str
    motion: str  # "walk" or "ride"
    route_fn: object
    chunk_fn: object
    moving_kinds: dict
    moving_speeds: dict
    moving_lateral: dict
    crossing_fraction: float
    multipath: Mirrors | None
    encounters: Encounters | None = None


def open_route(rng, length, straight, angle, radius, right_angles=False) -> Route:
    """An open route of `length` m with random turns (`route.random_turns`), random heading."""
    turns = random_turns(
        rng, length, straight=straight, angle=angle, radius=radius, right_angles=right_angles
    )
    return make_route(turns, length, heading0=float(rng.uniform(-np.pi, np.pi)))


# Geometry constants per place (m).
HALL_HALF_WIDTH, HALL_HEIGHT = 1.25, 2.7
MINE_HALF_WIDTH, MINE_HEIGHT = 2.0, 3.4
ROAD_HALF_WIDTH = 3.3


def _openings(rng, s0: float, s1: float, rate_per_m: float, width: tuple[float, float]):
    """Random gaps [a, b) in a wall over [s0, s1): doors, junctions, side drifts."""
    gaps = []
    n = rng.poisson(rate_per_m * (s1 - s0))
    for _ in range(n):
        a = rng.uniform(s0, s1)
        gaps.append((a, a + rng.uniform(*width)))
    return gaps


def _wall_with_gaps(route, rng, s0, s1, d, z0, z1, spacing, rcs, std_db, rough, gaps, kind="wall"):
    parts, a = [], s0
    for g0, g1 in sorted(gaps):
        if g0 > a:
            parts.append(
                wall(route, rng, a, min(g0, s1), d, z0, z1, spacing, rcs, std_db, rough, kind)
            )
        a = max(a, g1)
    if a < s1:
        parts.append(wall(route, rng, a, s1, d, z0, z1, spacing, rcs, std_db, rough, kind))
    return parts


def hallway_chunk(route, rng, s0, s1, block_rng) -> Scatterers:
    """ec_hallways: corridor floor, ceiling, walls with junctions, doors, lights."""
    w, h = HALL_HALF_WIDTH, HALL_HEIGHT
    parts = [
        surface(route, rng, s0, s1, -w, w, 0.0, 0.3, 0.003, 5.0, up=True),
        surface(route, rng, s0, s1, -w, w, h, 0.35, 0.004, 5.0, up=False, kind="ceiling"),
    ]
    for side in (1.0, -1.0):
        junctions = _openings(rng, s0, s1, 1 / 35.0, (1.8, 2.6))
        parts += _wall_with_gaps(
            route, rng, s0, s1, side * w, 0.0, h, 0.28, 0.006, 4.0, 0.02, junctions
        )
        for a, b in junctions:  # the far wall of the side corridor, seen through the opening
            depth = w + rng.uniform(4.0, 9.0)
            parts.append(wall(route, rng, a, b, side * depth, 0.0, h, 0.3, 0.01, 4.0, 0.02))
        s = s0 + rng.uniform(0.5, 4.0)
        while s < s1:  # doors: metal frames either side, a handle, a recessed leaf
            if not any(a - 1 < s < b + 1 for a, b in junctions):
                for x in (s, s + 0.9):
                    parts.append(
                        vertical_line(
                            route, rng, x, side * (w - 0.02), 0.0, 2.1, 0.15, 0.06, "metal"
                        )
                    )
                parts.append(
                    cluster(route, rng, s + 0.8, side * (w - 0.06), 1.0, 0.03, 2, 0.15, "metal")
                )
            s += rng.uniform(2.5, 7.0)
    s = s0 + rng.uniform(0.0, 3.0)
    while s < s1:  # ceiling light fixtures
        parts.append(
            cluster(
                route, rng, s, rng.uniform(-0.3, 0.3), h - 0.05, 0.3, 3, 0.15, "metal", flat=0.1
            )
        )
        s += 3.0
    if rng.random() < 0.35:  # a fire extinguisher, bin or water fountain
        parts.append(
            cluster(
                route,
                rng,
                rng.uniform(s0, s1),
                rng.choice([-1, 1]) * (w - 0.15),
                0.6,
                0.15,
                4,
                0.3,
                "metal",
            )
        )
    return concat_scatterers(parts)


def mine_chunk(route, rng, s0, s1, block_rng) -> Scatterers:
    """edgar_army: rough tunnel floor, roof and walls, side drifts, rock bolts, a pipe."""
    w, h = MINE_HALF_WIDTH, MINE_HEIGHT
    parts = [
        surface(route, rng, s0, s1, -w, w, 0.0, 0.3, 0.006, 6.0, up=True, rough=0.06),
        surface(
            route,
            rng,
            s0,
            s1,
            -w + 0.4,
            w - 0.4,
            h,
            0.38,
            0.015,
            6.0,
            up=False,
            rough=0.2,
            kind="ceiling",
        ),
    ]
    for side in (1.0, -1.0):
        drifts = _openings(rng, s0, s1, 1 / 45.0, (3.0, 4.5))
        parts += _wall_with_gaps(
            route, rng, s0, s1, side * w, 0.0, h - 0.3, 0.3, 0.008, 6.0, 0.25, drifts
        )
        for a, b in drifts:
            parts.append(
                wall(
                    route,
                    rng,
                    a,
                    b,
                    side * (w + rng.uniform(5.0, 10.0)),
                    0.0,
                    h,
                    0.35,
                    0.02,
                    6.0,
                    0.3,
                )
            )
    s = s0 + rng.uniform(0.0, 1.2)
    while s < s1:  # rock bolts with plates in the roof and upper walls
        for d, z in ((rng.uniform(-0.8, 0.8), h - 0.02), (1.9, 2.6), (-1.9, 2.6)):
            parts.append(cluster(route, rng, s, d, z, 0.05, 1, 0.08, "metal"))
        s += rng.uniform(1.0, 1.6)
    # A pipe / cable tray along one wall: a dense line of moderately strong points.
    n_pipe = int((s1 - s0) / 0.25)
    sp = s0 + (np.arange(n_pipe) + rng.uniform(0.2, 0.8, n_pipe)) * 0.25
    parts.append(
        make_scatterers(
            rng,
            route_to_world(route, sp, np.full(n_pipe, w - 0.25), np.full(n_pipe, 2.3)),
            lognormal(rng, 0.03, 3.0, n_pipe),
            "metal",
        )
    )
    if rng.random() < 0.08:  # parked machinery in a widening
        parts.append(
            placed_box(
                route,
                rng,
                rng.uniform(s0, s1),
                rng.choice([-1, 1]) * 1.4,
                0.0,
                (3.0, 1.4, 1.6),
                0.45,
                0.3,
                3.0,
                "vehicle",
            )
        )
    return concat_scatterers(parts)


#: Hard stretches: one in OPEN_EVERY OPEN_BLOCK-long blocks of the outdoor places is open
#: ground (a field, a square, a car park; the road between open verges): no facades, trees,
#: posts or parked cars, only the paving, asphalt, kerbs and grass, so that a frame there sees
#: ground clutter (all at low elevation, weak at grazing incidence) and little else. Periodic,
#: with a phase per world: a run longer than (OPEN_EVERY - 1) OPEN_BLOCK metres always crosses
#: one (outdoors: 80 m, a 60 s walk; longboard: 240 m, about 55 s of riding).
OPEN_EVERY = {"outdoors": 3, "longboard": 4}
OPEN_BLOCK = {"outdoors": 40.0, "longboard": 80.0}


def is_open_stretch(place: str, s: float, block_rng) -> bool:
    """Whether arc length s of an outdoor place lies in an open (few returns) block.

    Block k = floor(s / OPEN_BLOCK) is open when (k + phase) % OPEN_EVERY == 0, the phase drawn
    once per world (`block_rng(0, 1, 0)`): every chunk of a block and every run of the place
    agree.
    """
    if place not in OPEN_EVERY:
        return False
    every = OPEN_EVERY[place]
    phase = int(block_rng(0.0, 1.0, 0.0).integers(every))
    return (int(np.floor(s / OPEN_BLOCK[place])) + phase) % every == 0


def outdoors_chunk(route, rng, s0, s1, block_rng) -> Scatterers:
    """outdoors: paving and grass, facades, trees, lamp posts, benches and racks; in open
    stretches (`is_open_stretch`) the paving and grass alone."""
    open_field = is_open_stretch("outdoors", s0, block_rng)
    parts = [
        surface(route, rng, s0, s1, -1.5, 1.5, 0.0, 0.4, 0.002, 5.0, up=True),  # paving
        surface(
            route,
            rng,
            s0,
            s1,
            -12.0,
            -1.5,
            0.0,
            0.55,
            0.004,
            6.0,
            up=True,
            rough=0.05,
            kind="vegetation",
        ),  # grass
        surface(
            route,
            rng,
            s0,
            s1,
            1.5,
            12.0,
            0.0,
            0.55,
            0.004,
            6.0,
            up=True,
            rough=0.05,
            kind="vegetation",
        ),
    ]
    for side in () if open_field else (1.0, -1.0):
        # Building facades along roughly half the walk, 6-14 m off the path.
        brng = block_rng(s0, 40.0, side)
        if brng.random() < 0.55:
            d = side * brng.uniform(6.0, 14.0)
            parts.append(wall(route, rng, s0, s1, d, 0.0, 7.0, 0.4, 0.012, 5.0, 0.05))
            s = s0 + rng.uniform(0, 2.0)
            while s < s1:  # window frames: metal, stronger
                parts.append(
                    vertical_line(route, rng, s, d - side * 0.02, 0.9, 2.4, 0.3, 0.05, "metal")
                )
                s += rng.uniform(1.8, 3.0)
        s = s0 + rng.uniform(0, 8.0)
        while s < s1:  # trees: trunk + canopy
            d = side * rng.uniform(2.5, 9.0)
            parts.append(vertical_line(route, rng, s, d, 0.0, 2.5, 0.25, 0.15, "vegetation"))
            parts.append(cluster(route, rng, s, d, 4.0, 2.0, 18, 0.02, "vegetation", flat=0.7))
            s += rng.uniform(5.0, 14.0)
        if rng.random() < 0.4:  # lamp post
            parts.append(
                vertical_line(
                    route, rng, rng.uniform(s0, s1), side * 2.2, 0.0, 4.0, 0.3, 0.3, "pole"
                )
            )
        if rng.random() < 0.25:  # bench / bike rack / bin (metal clusters)
            parts.append(
                cluster(
                    route,
                    rng,
                    rng.uniform(s0, s1),
                    side * rng.uniform(1.8, 3.0),
                    0.5,
                    0.6,
                    8,
                    0.25,
                    "metal",
                    flat=0.4,
                )
            )
    return concat_scatterers(parts)


def longboard_chunk(route, rng, s0, s1, block_rng) -> Scatterers:
    """longboard: asphalt, kerbs and pavements, buildings, posts and signs, trees, parked cars;
    in open stretches (`is_open_stretch`) the road, kerbs, pavements and grass alone."""
    w = ROAD_HALF_WIDTH
    open_road = is_open_stretch("longboard", s0, block_rng)
    parts = [surface(route, rng, s0, s1, -w, w, 0.0, 0.42, 0.004, 5.0, up=True)]  # asphalt
    for side in (1.0, -1.0):
        # Kerb faces (15 cm high, facing the road) and the pavement behind.
        parts.append(wall(route, rng, s0, s1, side * w, 0.0, 0.15, 0.22, 0.05, 3.0, 0.0))
        parts.append(
            surface(route, rng, s0, s1, side * w, side * (w + 2.5), 0.15, 0.5, 0.002, 5.0, up=True)
        )
        parts.append(
            surface(
                route,
                rng,
                s0,
                s1,
                side * (w + 2.5),
                side * (w + 9.0),
                0.0,
                0.6,
                0.008,
                6.0,
                up=True,
                rough=0.05,
                kind="vegetation",
            )
        )
        if open_road:
            continue
        brng = block_rng(s0, 60.0, side)
        if brng.random() < 0.5:
            parts.append(
                wall(
                    route,
                    rng,
                    s0,
                    s1,
                    side * brng.uniform(10.0, 16.0),
                    0.0,
                    8.0,
                    0.45,
                    0.03,
                    5.0,
                    0.05,
                )
            )
        if rng.random() < 0.35:  # lamp post or sign post
            s = rng.uniform(s0, s1)
            parts.append(vertical_line(route, rng, s, side * (w + 0.8), 0.0, 4.5, 0.3, 0.4, "pole"))
            if rng.random() < 0.4:  # a sign plate: strong, flat, facing the traffic
                parts.append(
                    cluster(route, rng, s, side * (w + 0.8), 2.2, 0.3, 3, 1.5, "metal", flat=0.3)
                )
        s = s0 + rng.uniform(0, 10.0)
        while s < s1:  # trees along the pavement
            d = side * rng.uniform(w + 3.0, w + 7.0)
            parts.append(vertical_line(route, rng, s, d, 0.0, 2.5, 0.25, 0.15, "vegetation"))
            parts.append(cluster(route, rng, s, d, 4.5, 2.2, 16, 0.02, "vegetation", flat=0.7))
            s += rng.uniform(7.0, 16.0)
        if side > 0 and rng.random() < 0.12:  # parked cars along one kerb
            s = s0 + rng.uniform(0, 3.0)
            while s < s1:
                parts.append(
                    placed_box(
                        route,
                        rng,
                        s,
                        side * (w - 1.0),
                        0.0,
                        (4.4, 1.8, 1.35),
                        0.5,
                        0.12,
                        1.0,
                        "vehicle",
                        z_lift=0.0,
                    )
                )
                s += rng.uniform(5.5, 8.0)
    return concat_scatterers(parts)


def room_chunk_fn(size, height, furniture_rate):
    """A closed room around a loop route: walls, floor, ceiling, furniture inside and along."""
    sx, sy = size

    def build(route, rng, s0, s1, block_rng):
        # The route is a closed loop inside the room: the room is built whole, in one chunk.
        parts = []
        lo = np.array([-sx / 2 - 1.8, -sy / 2 - 1.8])
        hi = -lo
        hi_x, hi_y = hi
        # Walls: four planes, facing inwards.
        for axis, val, sign in ((0, lo[0], 1), (0, hi_x, -1), (1, lo[1], 1), (1, hi_y, -1)):
            other = 1 - axis
            length = hi[other] - lo[other]
            a, z = jittered_grid(rng, 0.0, length, 0.0, height, 0.3)
            pos = np.zeros((a.size, 3))
            pos[:, axis] = val - sign * rng.uniform(0, 0.03, a.size)
            pos[:, other] = lo[other] + a
            pos[:, 2] = z
            nrm = np.zeros_like(pos)
            nrm[:, axis] = sign
            parts.append(make_scatterers(rng, pos, lognormal(rng, 0.008, 4.0, a.size), "wall", nrm))
        for z, up, kind, rcs in ((0.0, True, "ground", 0.003), (height, False, "ceiling", 0.004)):
            a, b = jittered_grid(rng, lo[0], hi_x, lo[1], hi_y, 0.35)
            pos = np.column_stack([a, b, np.full(a.size, z)])
            nrm = np.zeros_like(pos)
            nrm[:, 2] = 1.0 if up else -1.0
            parts.append(make_scatterers(rng, pos, lognormal(rng, rcs, 5.0, a.size), kind, nrm))
        # Furniture: desks, chairs, shelves, cabinets; inside the loop and along the walls.
        n = rng.poisson(furniture_rate * sx * sy / 10.0)
        for _ in range(n):
            if rng.random() < 0.5:  # inside the loop
                c = rng.uniform([-sx / 2 + 2.0, -sy / 2 + 2.0], [sx / 2 - 2.0, sy / 2 - 2.0])
            else:  # against a wall
                c = rng.uniform(lo + 0.5, hi - 0.5)
                axis = int(rng.integers(2))
                c[axis] = lo[axis] + 0.45 if rng.random() < 0.5 else hi[axis] - 0.45
            size3 = rng.uniform([0.5, 0.5, 0.5], [1.8, 1.0, 1.9])
            o, nrm, rcs = box_points(rng, size3, 0.35, 0.02, 0.15)
            h = rng.uniform(0, np.pi)
            pos = np.r_[c, 0.0] + o @ yaw_matrix(h).T
            parts.append(make_scatterers(rng, pos, rcs, "furniture"))
        return concat_scatterers(parts)

    return build
