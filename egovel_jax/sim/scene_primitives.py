"""Scene primitives: point scatterers, their kinds, aspect law and builders (docs/design.md §9).

A scene is a cloud of point scatterers (see `scene`). Each point has a radar cross-section (RCS,
m^2), a fixed random phase (its sub-resolution structure), a kind and, for surfaces, a normal:
the RCS seen from direction u is scaled by the aspect law

    sigma(u) = sigma * (floor + (1 - floor) * max(0, -n . u)^p),

so walls and car panels are strong seen face-on and weak at grazing incidence, the ground (normal
up) returns little at the shallow angles of a forward-looking radar, and one-sided surfaces are
invisible from behind. Extended objects (walls, floors, ceilings, buildings, cars, furniture) are
many points on a jittered grid finer than the radar's resolution (5.9 cm range, about 1 degree
azimuth), so a range-Doppler cell holds several scatterers at different angles (the ground and a
wall at the same range, both sides of a corridor).

The builders place points in route coordinates (arc length s, lateral offset d, height z; see
`route`) and each draws from the generator it is given, in a fixed order, so a chunk built from
the same seed is always the same.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .route import Route, route_point, route_to_world

#: Point kinds (index = code stored per scatterer).
KINDS = (
    "ground",
    "wall",
    "ceiling",
    "pole",
    "vegetation",
    "vehicle",
    "furniture",
    "metal",
    "person",
    "bicycle",
)
KIND = {name: i for i, name in enumerate(KINDS)}

#: Aspect law per kind: (floor, exponent, one_sided). Rough surfaces scatter diffusely (low
#: exponent, high floor); smooth panels are specular (high exponent, low floor).
ASPECT = {
    "ground": (0.0, 1.0, True),
    "wall": (0.15, 1.5, True),
    "ceiling": (0.1, 1.5, True),
    "pole": (1.0, 0.0, False),
    "vegetation": (1.0, 0.0, False),
    "vehicle": (0.05, 3.0, True),
    "furniture": (0.5, 1.0, False),
    "metal": (1.0, 0.0, False),
    "person": (1.0, 0.0, False),
    "bicycle": (1.0, 0.0, False),
}
_ASPECT_FLOOR = np.array([ASPECT[k][0] for k in KINDS])
_ASPECT_EXP = np.array([ASPECT[k][1] for k in KINDS])
_ONE_SIDED = np.array([ASPECT[k][2] for k in KINDS])


class Scatterers(NamedTuple):
    """Static point scatterers (world frame).

    Attributes:
        position: (N, 3) m.
        rcs: (N,) m^2 at normal incidence.
        phase: (N,) rad, fixed.
        normal: (N, 3) unit outward surface normal, or zeros for isotropic points.
        kind: (N,) int8 code into `KINDS`.
    """

    position: np.ndarray
    rcs: np.ndarray
    phase: np.ndarray
    normal: np.ndarray
    kind: np.ndarray


def make_scatterers(
    rng, position: np.ndarray, rcs: np.ndarray, kind: str, normal: np.ndarray | None = None
) -> Scatterers:
    """Scatterers at `position` (n, 3) with RCS `rcs` (n,), all of one kind.

    Draws the n fixed phases from `rng` (after whatever the caller drew for the positions and
    the RCS); `normal` (n, 3) defaults to zeros (isotropic points).
    """
    n = position.shape[0]
    phase = rng.uniform(0, 2 * np.pi, n)
    if normal is None:
        normal = np.zeros((n, 3))
    return Scatterers(position, rcs, phase, normal, np.full(n, KIND[kind], np.int8))


def concat_scatterers(parts: list[Scatterers]) -> Scatterers:
    """The parts' points in order (an empty set of scatterers when there are none)."""
    parts = [p for p in parts if p.position.shape[0]]
    if not parts:
        return Scatterers(
            np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int8)
        )
    return Scatterers(*(np.concatenate(f) for f in zip(*parts, strict=True)))


def aspect_factor(kind: np.ndarray, normal: np.ndarray, u_world: np.ndarray) -> np.ndarray:
    """RCS scale floor + (1 - floor) max(0, -n.u)^p for view directions u (radar -> point).

    Isotropic points (zero normal) get 1; one-sided surfaces seen from behind get 0.
    """
    cos_inc = -np.einsum("ij,ij->i", normal, u_world)
    has_normal = np.einsum("ij,ij->i", normal, normal) > 0.5
    floor, p = _ASPECT_FLOOR[kind], _ASPECT_EXP[kind]
    c = np.clip(cos_inc, 0.0, 1.0)
    f = floor + (1.0 - floor) * c**p
    f = np.where(_ONE_SIDED[kind] & (cos_inc <= 0.0), 0.0, f)
    return np.where(has_normal, f, 1.0)


def lognormal(rng, median: float, std_db: float, n: int) -> np.ndarray:
    """n log-normal RCS values around `median` with a spread of `std_db` dB."""
    return median * 10.0 ** (rng.normal(0.0, std_db, n) / 10.0)


def jittered_grid(rng, a0: float, a1: float, b0: float, b1: float, spacing: float):
    """Jittered grid over [a0, a1) x [b0, b1): regular lattices would make grating lobes."""
    na = max(int(np.floor((a1 - a0) / spacing)), 0)
    nb = max(int(np.floor((b1 - b0) / spacing)), 1)
    if na == 0:
        return np.zeros(0), np.zeros(0)
    a = a0 + (np.arange(na)[:, None] + rng.uniform(0.1, 0.9, (na, nb))) * spacing
    b = b0 + (np.arange(nb)[None, :] + rng.uniform(0.1, 0.9, (na, nb))) * ((b1 - b0) / nb)
    return a.ravel(), b.ravel()


def wall(
    route: Route,
    rng,
    s0: float,
    s1: float,
    d: float,
    z0: float,
    z1: float,
    spacing: float,
    rcs: float,
    std_db: float,
    rough: float,
    kind: str = "wall",
) -> Scatterers:
    """A surface parallel to the route at lateral offset d, heights z0..z1, facing the route."""
    s, z = jittered_grid(rng, s0, s1, z0, z1, spacing)
    n = s.size
    rp = route_point(route, s)
    depth = d + np.sign(d) * rng.uniform(0.0, rough, n)
    pos = np.empty((n, 3))
    pos[:, :2] = rp.xy + depth[:, None] * rp.normal
    pos[:, 2] = z
    normal = np.zeros((n, 3))
    normal[:, :2] = -np.sign(d) * rp.normal
    return make_scatterers(rng, pos, lognormal(rng, rcs, std_db, n), kind, normal)


def surface(
    route: Route,
    rng,
    s0: float,
    s1: float,
    d0: float,
    d1: float,
    z: float,
    spacing: float,
    rcs: float,
    std_db: float,
    up: bool,
    rough: float = 0.0,
    kind: str = "ground",
) -> Scatterers:
    """A horizontal surface (floor facing up, or ceiling facing down) over [d0, d1] at height z."""
    s, d = jittered_grid(rng, s0, s1, d0, d1, spacing)
    n = s.size
    zz = z + rng.uniform(-rough, rough, n)
    pos = route_to_world(route, s, d, zz)
    normal = np.zeros((n, 3))
    normal[:, 2] = 1.0 if up else -1.0
    return make_scatterers(rng, pos, lognormal(rng, rcs, std_db, n), kind, normal)


def vertical_line(
    route: Route,
    rng,
    s: float,
    d: float,
    z0: float,
    z1: float,
    spacing: float,
    rcs: float,
    kind: str,
    std_db: float = 2.0,
) -> Scatterers:
    """Isotropic points up a pole, a trunk or a door frame."""
    n = max(int((z1 - z0) / spacing), 1)
    z = z0 + (np.arange(n) + rng.uniform(0.2, 0.8, n)) * (z1 - z0) / n
    pos = route_to_world(route, np.full(n, s), np.full(n, d), z)
    return make_scatterers(rng, pos, lognormal(rng, rcs, std_db, n), kind)


def cluster(
    route: Route,
    rng,
    s: float,
    d: float,
    z: float,
    radius: float,
    n: int,
    rcs: float,
    kind: str,
    std_db: float = 4.0,
    flat: float = 1.0,
) -> Scatterers:
    """Isotropic points in a ball (tree canopy, bench, bike rack, machinery)."""
    c = route_to_world(route, s, d, z)
    v = rng.normal(size=(n, 3))
    v *= (radius * rng.uniform(0, 1, n) ** (1 / 3) / np.linalg.norm(v, axis=1))[:, None]
    v[:, 2] *= flat
    return make_scatterers(rng, c + v, lognormal(rng, rcs, std_db, n), kind)


def yaw_matrix(h: float) -> np.ndarray:
    """The rotation by h (rad) about the world z axis: (3, 3)."""
    return np.array([[np.cos(h), -np.sin(h), 0], [np.sin(h), np.cos(h), 0], [0, 0, 1]])


def box_points(
    rng, size, spacing: float, face_rcs: float, corner_rcs: float, z_lift: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the four sides and top of a box in its own frame (x forward, centre at 0).

    Returns offsets (n, 3), normals (n, 3) and RCS (n,); the 8 corners (strong dihedral /
    trihedral returns) are isotropic.
    """
    lx, ly, lz = size
    offs, norms, rcs = [], [], []
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1)):
        dims = [lx, ly, lz]
        others = [i for i in range(3) if i != axis]
        a0, a1 = -dims[others[0]] / 2, dims[others[0]] / 2
        b0, b1 = -dims[others[1]] / 2, dims[others[1]] / 2
        a, b = jittered_grid(rng, a0, a1, b0, b1, spacing)
        p = np.zeros((a.size, 3))
        p[:, others[0]], p[:, others[1]] = a, b
        p[:, axis] = sign * dims[axis] / 2
        nrm = np.zeros_like(p)
        nrm[:, axis] = sign
        offs.append(p)
        norms.append(nrm)
        rcs.append(lognormal(rng, face_rcs, 4.0, a.size))
    corners = np.array(
        [
            [sx * lx / 2, sy * ly / 2, sz * lz / 2]
            for sx in (-1, 1)
            for sy in (-1, 1)
            for sz in (-1, 1)
        ]
    )
    offs.append(corners)
    norms.append(np.zeros_like(corners))
    rcs.append(lognormal(rng, corner_rcs, 3.0, 8))
    o = np.concatenate(offs)
    o[:, 2] += lz / 2 + z_lift
    return o, np.concatenate(norms), np.concatenate(rcs)


def placed_box(
    route: Route,
    rng,
    s: float,
    d: float,
    heading_offset: float,
    size,
    spacing,
    face_rcs,
    corner_rcs,
    kind: str,
    z_lift: float = 0.0,
) -> Scatterers:
    """A box standing on the floor at route coordinates (s, d), rotated from the route heading."""
    o, nrm, rcs = box_points(rng, size, spacing, face_rcs, corner_rcs, z_lift)
    rp = route_point(route, np.array([s]))
    h = np.arctan2(rp.tangent[0, 1], rp.tangent[0, 0]) + heading_offset
    R = yaw_matrix(h)
    c = route_to_world(route, s, d, 0.0)
    return make_scatterers(rng, c + o @ R.T, rcs, kind, nrm @ R.T)
