"""The layout of a simulated place: a smooth planar centreline (docs/design.md §9).

Every simulated place is built around a *route*: a corridor or tunnel centreline, a road, a
campus path, or a closed loop through a room. Scenes put their walls, kerbs, trees and furniture
at route coordinates (arc length s, lateral offset d to the left, height z), trajectories travel
along it. The same route (and so the same world) serves all runs of a place; runs start at
different arc lengths.

The centreline is the integral of a heading whose curvature is a sum of raised-cosine turns,

    heading(s) = heading0 + int_0^s kappa(s') ds',
    kappa(s) = sum_i (Delta_i / l_i) (1 - cos(2 pi (s - s_i) / l_i))  on [s_i, s_i + l_i],

so a turn of Delta_i radians over l_i metres has continuous curvature (no jerk spikes for the
platform that follows it). The integral is taken on a fine grid and a quintic spline is fitted
through it, so positions, tangents and their derivatives are smooth everywhere.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

#: Grid step of the centreline integration (m).
_ROUTE_STEP = 0.05


class Route(NamedTuple):
    """A smooth planar centreline, parameterised by arc length.

    Attributes:
        length: total arc length (m); for a closed route, its perimeter.
        closed: whether s wraps around (rooms).
        spline: quintic B-spline s -> (x, y) in the world frame (m).
        turns: (n, 3) rows (start s, length, angle) of the turns, for scene placement.
    """

    length: float
    closed: bool
    spline: BSpline
    turns: np.ndarray


class RoutePoint(NamedTuple):
    """Centreline samples: position, unit tangent and unit left normal (all (n, 2))."""

    xy: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray


def _wrap(route: Route, s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    if route.closed:
        return np.mod(s, route.length)
    if np.any(s < -1e-9) or np.any(s > route.length + 1e-9):
        raise ValueError(
            f"arc length outside the route: expected 0 .. {route.length:.1f} m, found "
            f"{float(np.min(s)):.1f} .. {float(np.max(s)):.1f} m"
        )
    return np.clip(s, 0.0, route.length)


def route_point(route: Route, s) -> RoutePoint:
    """Position, tangent and left normal of the centreline at arc lengths `s` (any shape)."""
    s = np.asarray(s, dtype=np.float64)
    flat = _wrap(route, s.ravel())
    xy = route.spline(flat)
    d = route.spline(flat, nu=1)
    tangent = d / np.linalg.norm(d, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    shape = s.shape + (2,)
    return RoutePoint(xy.reshape(shape), tangent.reshape(shape), normal.reshape(shape))


def route_to_world(route: Route, s, d, z) -> np.ndarray:
    """World points at route coordinates: `C(s) + d N(s) + z e_z`; broadcast inputs -> (..., 3)."""
    s, d, z = np.broadcast_arrays(
        np.asarray(s, np.float64), np.asarray(d, np.float64), np.asarray(z, np.float64)
    )
    rp = route_point(route, s)
    out = np.empty(s.shape + (3,))
    out[..., :2] = rp.xy + d[..., None] * rp.normal
    out[..., 2] = z
    return out


def _heading_from_turns(s: np.ndarray, turns: np.ndarray, heading0: float) -> np.ndarray:
    """heading(s) = heading0 + sum of the integrated raised-cosine curvature bumps (closed form)."""
    h = np.full_like(s, heading0)
    for s0, length, angle in turns:
        x = np.clip((s - s0) / length, 0.0, 1.0)
        # int_0^x (1 - cos 2 pi x') dx' = x - sin(2 pi x) / (2 pi), scaled to the turn angle.
        h += angle * (x - np.sin(2 * np.pi * x) / (2 * np.pi))
    return h


def make_route(
    turns: np.ndarray,
    length: float,
    *,
    closed: bool = False,
    heading0: float = 0.0,
    origin=(0.0, 0.0),
) -> Route:
    """Integrate the heading of `turns` (rows: start s, length, angle) into a centreline.

    Args:
        turns: (n, 3) turn table; turns may not overlap.
        length: arc length (m).
        closed: the route is a loop (the turns must add up to +-2 pi and the ends meet).
        heading0: initial heading (rad, from the world x axis).
        origin: world position of s = 0.

    Raises:
        ValueError: a closed route whose ends do not meet within 1 cm.
    """
    turns = np.asarray(turns, dtype=np.float64).reshape(-1, 3)
    n = int(np.ceil(length / _ROUTE_STEP)) + 1
    s = np.linspace(0.0, length, n)
    h = _heading_from_turns(s, turns, heading0)
    dx, dy = np.cos(h), np.sin(h)
    ds = np.diff(s)
    # Simpson-like accuracy from the trapezoid on a 5 cm grid is ample (error ~ kappa^2 h^3).
    x = origin[0] + np.concatenate([[0.0], np.cumsum(0.5 * (dx[1:] + dx[:-1]) * ds)])
    y = origin[1] + np.concatenate([[0.0], np.cumsum(0.5 * (dy[1:] + dy[:-1]) * ds)])
    xy = np.stack([x, y], axis=1)
    if closed:
        gap = np.linalg.norm(xy[-1] - xy[0])
        if gap > 0.01:
            raise ValueError(f"closed route: the ends are {gap:.3f} m apart (expected < 0.01 m)")
        xy[-1] = xy[0]
        # A periodic quintic spline keeps the derivatives continuous across s = 0.
        spline = make_interp_spline(s, xy, k=5, bc_type="periodic")
    else:
        spline = make_interp_spline(s, xy, k=5)
    return Route(float(length), closed, spline, turns)


def random_turns(
    rng: np.random.Generator,
    length: float,
    *,
    straight: tuple[float, float],
    angle: tuple[float, float],
    radius: tuple[float, float],
    right_angles: bool = False,
) -> np.ndarray:
    """A turn table: straights of U(straight) metres, then turns of U(angle) rad, random side.

    A turn of angle A and nominal radius R spans l = 2 A R (the raised cosine peaks at curvature
    2 A / l = 1 / R). With `right_angles` every turn is +-pi/2 (building corridors).
    """
    rows = []
    s = float(rng.uniform(*straight))
    while True:
        a = np.pi / 2 if right_angles else float(rng.uniform(*angle))
        a *= 1.0 if rng.random() < 0.5 else -1.0
        r = float(rng.uniform(*radius))
        turn_length = 2.0 * abs(a) * r
        if s + turn_length > length:
            break
        rows.append((s, turn_length, a))
        s += turn_length + float(rng.uniform(*straight))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def loop_route(size_x: float, size_y: float, corner_radius: float, origin=(0.0, 0.0)) -> Route:
    """A closed rounded-rectangle loop (rooms), anticlockwise, starting mid-way along one side.

    The straight parts are `size - 2 * corner_radius` long; each corner is a raised-cosine turn
    of pi/2 spanning pi * corner_radius.
    """
    lx, ly = size_x - 2 * corner_radius, size_y - 2 * corner_radius
    if lx <= 0 or ly <= 0:
        raise ValueError(
            f"loop_route: size ({size_x}, {size_y}) must exceed twice the corner radius "
            f"{corner_radius}"
        )
    turn = np.pi * corner_radius
    rows, s = [], lx / 2
    for straight in (ly, lx, ly, lx):
        rows.append((s, turn, np.pi / 2))
        s += turn + straight
    length = 2 * lx + 2 * ly + 4 * turn
    # The loop closes exactly: opposite straights are equal and the four corners are the same
    # shape rotated by 0, 90, 180, 270 degrees, so their displacements cancel.
    start = (origin[0], origin[1] - size_y / 2)
    return make_route(np.asarray(rows), length, closed=True, heading0=0.0, origin=start)
