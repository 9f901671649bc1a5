"""Moving objects: pedestrians, cyclists and cars, drawn per run (docs/design.md §9).

Unlike the static scene (the same world on every run of a place), moving objects are drawn per
run from the run's generator. They follow the route (or cross it) with their own speed and limb /
wheel motion, and violate the static-world assumption the velocity estimator relies on. Each
object is a small set of points in its own frame with a periodic motion per point; see
`MovingObjects` and `moving_positions`.

Two populations:
- ambient (`spawn_moving`): a density per 100 m of route, anywhere along the arc the run visits;
  on a short run most are behind the platform or out of range, as people far off are;
- encounters (`spawn_encounters`): placed relative to the platform, so that every place has
  people (and, on the road, cyclists and cars) *ahead of and across* the radar's view. Encounter
  k is in front of the platform at t_k = (k + U(0.15, 0.85)) gap, a jittered grid (a renewal
  process, not Poisson: a short run is not left without any by chance), with D ~ U(d_lo, d_hi)
  metres between them along the route at t_k:
  - oncoming: walks or drives towards the platform along the route, s(t) = s_p(t_k) + dir D
    - dir v (t - t_k), passing it at a lateral offset;
  - leading: goes the same way, s(t) = s_p(t_k) + dir D + dir v (t - t_k), at v = U(0.4, 0.7)
    (overtaken) or U(1.4, 2) (pulling away, a jogger) times the platform's speed v_p;
  - crossing: crosses the route at arc s_p(t_k) + dir D, on the route at t_k, perpendicular to
    it at speed v.
  With an object in view for D / (v_p + v) (oncoming) to tens of seconds (leading), the gap per
  place (`Encounters`) sets the fraction of frames with a mover in view (about 30-60 % on the
  walks).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .route import Route, route_point
from .scene_primitives import KIND, box_points, lognormal


class MovingObjects(NamedTuple):
    """Moving objects and their points, vectorised.

    Object i moves along the route (`follow[i]`: s(t) = s0 + speed t at lateral offset `lateral`)
    or on a straight line (p(t) = start + velocity t). Its points sit at `offset` in the object's
    frame (x along its motion, y left, z up) plus a periodic motion
    `swing_sin sin(2 pi f t + phi) + swing_cos cos(2 pi f t + phi)` (legs, arms, wheels, pedals).

    Attributes (per object, n objects): follow (bool), s0, speed, lateral, start (n, 3),
    velocity (n, 3), kind (int8).
    Attributes (per point, P points): obj (int), offset (P, 3), normal (P, 3) in the object
    frame (zeros: isotropic), rcs, phase, swing_sin (P, 3), swing_cos (P, 3), swing_freq,
    swing_phase, point_kind (int8).
    """

    follow: np.ndarray
    s0: np.ndarray
    speed: np.ndarray
    lateral: np.ndarray
    start: np.ndarray
    velocity: np.ndarray
    kind: np.ndarray
    obj: np.ndarray
    offset: np.ndarray
    normal: np.ndarray
    rcs: np.ndarray
    phase: np.ndarray
    swing_sin: np.ndarray
    swing_cos: np.ndarray
    swing_freq: np.ndarray
    swing_phase: np.ndarray
    point_kind: np.ndarray


def empty_moving() -> MovingObjects:
    """No moving objects (and no points)."""
    z1, z3 = np.zeros(0), np.zeros((0, 3))
    return MovingObjects(
        np.zeros(0, bool),
        z1,
        z1,
        z1,
        z3,
        z3,
        np.zeros(0, np.int8),
        np.zeros(0, np.int64),
        z3,
        z3,
        z1,
        z1,
        z3,
        z3,
        z1,
        z1,
        np.zeros(0, np.int8),
    )


def _pedestrian_points(rng, speed: float):
    """A walking person: torso, head, swinging arms and legs (about 0.5-1 m^2 in all)."""
    f = 0.9 * np.sqrt(max(speed, 0.3) / 1.3)  # stride frequency (Hz)
    rows = [  # offset, rcs, swing_sin (fore-aft amplitude), phase
        ((0.0, 0.0, 1.05), 0.15, 0.0, 0.0),
        ((0.0, 0.0, 1.35), 0.15, 0.0, 0.0),
        ((0.03, 0.17, 1.3), 0.06, 0.0, 0.0),
        ((0.03, -0.17, 1.3), 0.06, 0.0, 0.0),
        ((0.0, 0.0, 1.65), 0.04, 0.0, 0.0),
        ((0.0, 0.1, 0.5), 0.05, 0.16, 0.0),
        ((0.0, -0.1, 0.5), 0.05, 0.16, np.pi),
        ((0.0, 0.1, 0.1), 0.03, 0.3, 0.0),
        ((0.0, -0.1, 0.1), 0.03, 0.3, np.pi),
        ((0.0, 0.25, 0.85), 0.02, 0.22, np.pi),
        ((0.0, -0.25, 0.85), 0.02, 0.22, 0.0),
    ]
    off = np.array([r[0] for r in rows])
    rcs = np.array([r[1] for r in rows]) * 10 ** (rng.normal(0, 2.0, len(rows)) / 10)
    ss = np.zeros_like(off)
    ss[:, 0] = [r[2] for r in rows]
    ph = np.array([r[3] for r in rows]) + rng.uniform(0, 2 * np.pi)
    return off, rcs, ss, np.zeros_like(off), np.full(len(rows), f), ph, "person", None


def _cyclist_points(rng, speed: float):
    """A bicycle (metal frame, rotating wheel rims, pedals) and its rider."""
    r_wheel = 0.34
    f_wheel = speed / (2 * np.pi * r_wheel)
    off, rcs, ss, sc, fr, ph = [], [], [], [], [], []
    for x, z, s in (
        (0.0, 0.55, 0.4),
        (0.3, 0.75, 0.3),
        (-0.25, 0.8, 0.2),
        (0.5, 0.95, 0.3),
        (-0.5, 0.34, 0.3),
        (0.5, 0.34, 0.3),
    ):
        off.append((x, 0, z)), rcs.append(s), ss.append((0, 0, 0)), sc.append((0, 0, 0))
        fr.append(0.0), ph.append(0.0)
    for xc in (-0.5, 0.5):  # rim points: circular motion about the hub
        for k in range(3):
            off.append((xc, 0, r_wheel)), rcs.append(0.08)
            ss.append((r_wheel, 0, 0)), sc.append((0, 0, r_wheel))
            fr.append(f_wheel), ph.append(2 * np.pi * k / 3)
    for y, p in ((0.12, 0.0), (-0.12, np.pi)):  # feet on the pedals
        off.append((0.0, y, 0.3)), rcs.append(0.04)
        ss.append((0.17, 0, 0)), sc.append((0, 0, 0.17))
        fr.append(f_wheel / 2.5), ph.append(p)
    for z in (1.1, 1.35, 1.6):
        off.append((-0.1, 0, z)), rcs.append(0.12), ss.append((0, 0, 0)), sc.append((0, 0, 0))
        fr.append(0.0), ph.append(0.0)
    rcs = np.array(rcs) * 10 ** (rng.normal(0, 2.0, len(rcs)) / 10)
    return (
        np.array(off),
        rcs,
        np.array(ss, float),
        np.array(sc, float),
        np.array(fr),
        np.array(ph) + rng.uniform(0, 2 * np.pi),
        "bicycle",
        None,
    )


def _car_points(rng, speed: float):
    """A car: box panels, strong corners, four wheels with rotating rims (10-15 dBsm in all)."""
    o, nrm, rcs = box_points(rng, (4.4, 1.8, 1.0), 0.5, 0.12, 1.0, z_lift=0.25)
    cabin, _, cabin_rcs = box_points(rng, (2.2, 1.6, 0.45), 0.5, 0.06, 0.4, z_lift=0.0)
    cabin[:, 2] += 1.25
    cabin_nrm = np.zeros_like(cabin)  # glass and pillars: no dominant facet
    off = np.concatenate([o, cabin])
    nrm = np.concatenate([nrm, cabin_nrm])
    rcs = np.concatenate([rcs, cabin_rcs])
    n = off.shape[0]
    ss, sc = np.zeros((n, 3)), np.zeros((n, 3))
    fr, ph = np.zeros(n), np.zeros(n)
    r = 0.32
    wheels = [(x, y, r) for x in (-1.35, 1.35) for y in (-0.92, 0.92)]
    w_off = np.array(wheels, float)
    w_ss = np.tile([r * 0.8, 0, 0], (4, 1))
    w_sc = np.tile([0, 0, r * 0.8], (4, 1))
    off = np.concatenate([off, w_off])
    nrm = np.concatenate([nrm, np.zeros((4, 3))])
    rcs = np.concatenate([rcs, lognormal(rng, 0.5, 3.0, 4)])
    ss, sc = np.concatenate([ss, w_ss]), np.concatenate([sc, w_sc])
    fr = np.concatenate([fr, np.full(4, speed / (2 * np.pi * r))])
    ph = np.concatenate([ph, rng.uniform(0, 2 * np.pi, 4)])
    return off, rcs, ss, sc, fr, ph, "vehicle", nrm


_OBJECT_MODELS = {"person": _pedestrian_points, "bicycle": _cyclist_points, "car": _car_points}


def spawn_moving(
    rng,
    route: Route,
    s_lo: float,
    s_hi: float,
    kinds: dict[str, float],
    speeds: dict[str, tuple[float, float]],
    lateral: dict[str, tuple[float, float]],
    duration: float,
    crossing_fraction: float = 0.0,
) -> MovingObjects:
    """Moving objects along the arc interval [s_lo, s_hi] the run visits.

    Args:
        kinds: model name ("person", "bicycle", "car") -> expected number per 100 m.
        speeds: model -> (low, high) m/s.
        lateral: model -> (low, high, mirrored): lateral offset (m) from the centreline, on a
            random side if mirrored (kept clear of the platform's own path), else as given (a
            lane).
        duration: the run's length (s); objects are spread so that they are met during it.
        crossing_fraction: share of pedestrians crossing the route instead of following it.
    """
    objs = []
    span = s_hi - s_lo
    for model, per100 in kinds.items():
        n = rng.poisson(per100 * span / 100.0)
        for _ in range(n):
            v = float(rng.uniform(*speeds[model]))
            direction = 1.0 if rng.random() < 0.5 else -1.0
            s0 = float(rng.uniform(s_lo, s_hi))
            lo, hi, mirrored = lateral[model]
            d = float(rng.uniform(lo, hi))
            if mirrored and rng.random() < 0.5:
                d = -d
            crossing = model == "person" and rng.random() < crossing_fraction
            objs.append((model, v, direction, s0, d, crossing))
    if not objs:
        return empty_moving()
    fields = {k: [] for k in MovingObjects._fields}
    for i, (model, v, direction, s0, d, crossing) in enumerate(objs):
        points = _OBJECT_MODELS[model](rng, v)
        if route.closed:
            s0 = s0 % route.length
        elif not crossing:
            # Keep the object on the route for the whole run (it may walk off either end).
            s0 = float(np.clip(s0, v * duration + 1, route.length - v * duration - 1))
        if crossing:
            rp = route_point(route, np.array([s0]))
            start = np.r_[rp.xy[0] + d * rp.normal[0], 0.0]
            vel = np.r_[-np.sign(d) * v * rp.normal[0], 0.0]
            # Start so that the crossing happens at a random moment of the run.
            start = start - vel * rng.uniform(0, duration)
            fields["follow"].append(False)
        else:
            start, vel = np.zeros(3), np.zeros(3)
            fields["follow"].append(True)
        _append_object(fields, rng, i, (s0, direction * v, d, start, vel), points)
    return _moving_from_fields(fields)


class Encounters(NamedTuple):
    """How often and how a place's moving objects meet the platform (`spawn_encounters`).

    Attributes:
        gap: s, mean spacing of the encounter times.
        kinds: model name ("person", "bicycle", "car") -> weight.
        types: "oncoming", "leading", "crossing" -> weight.
        ahead: (d_lo, d_hi) m, distance ahead of the platform at the encounter time.
    """

    gap: float
    kinds: dict
    types: dict
    ahead: tuple[float, float] = (5.0, 13.0)


#: Object models that can lead the platform (walk or ride ahead of it); cars only meet or cross.
_CAN_LEAD = ("person", "bicycle")


def spawn_encounters(
    rng,
    route: Route,
    t_platform: np.ndarray,
    s_platform: np.ndarray,
    encounters: Encounters,
    speeds: dict[str, tuple[float, float]],
    lateral: dict[str, tuple[float, float, bool]],
    duration: float,
) -> MovingObjects:
    """Moving objects met ahead of and across the platform (module docstring).

    Args:
        t_platform, s_platform: the platform's arc length on the route over time (its design
            motion, increasing times), which fixes where "ahead" is at each encounter.
        encounters: the place's rates and mix.
        speeds, lateral: per model, as `spawn_moving`.
        duration: the run's length (s): encounters are spread over [-gap, duration + gap].
    """
    gap = float(encounters.gap)
    kinds = list(encounters.kinds)
    kw = np.array([encounters.kinds[k] for k in kinds], float)
    types = list(encounters.types)
    tw = np.array([encounters.types[k] for k in types], float)
    objs = []
    for k in range(-1, int(np.ceil(duration / gap)) + 1):
        t_k = (k + rng.uniform(0.15, 0.85)) * gap
        model = kinds[rng.choice(len(kinds), p=kw / kw.sum())]
        kind = types[rng.choice(len(types), p=tw / tw.sum())]
        if kind == "leading" and model not in _CAN_LEAD:
            kind = "oncoming"
        v = float(rng.uniform(*speeds[model]))
        slower = rng.random() < 0.6
        factor = float(rng.uniform(0.4, 0.7) if slower else rng.uniform(1.4, 2.0))
        D = float(rng.uniform(*encounters.ahead))
        lo, hi, mirrored = lateral[model]
        d = float(rng.uniform(lo, hi))
        if mirrored and rng.random() < 0.5:
            d = -d
        # The platform's arc and speed at t_k, continued at its end speed outside its span.
        tc = float(np.clip(t_k, t_platform[0] + 0.5, t_platform[-1] - 0.5))
        ds = float(np.interp(tc + 0.5, t_platform, s_platform)) - float(
            np.interp(tc - 0.5, t_platform, s_platform)
        )
        s_k = float(np.interp(tc, t_platform, s_platform)) + ds * (t_k - tc)
        direction = 1.0 if ds >= 0 else -1.0
        if kind == "leading":
            # Clearly slower (overtaken) or faster (pulling away) than the platform, so that a
            # leader stays in view for tens of seconds, not the whole run.
            v = max(factor * abs(ds), 0.3)
        s_c = s_k + direction * D
        if not route.closed and not 0.0 <= s_c <= route.length:
            continue
        objs.append((model, kind, v, direction, s_c, t_k, d))
    if not objs:
        return empty_moving()
    rows = []
    for model, kind, v, direction, s_c, t_k, d in objs:
        if kind == "crossing":
            rp = route_point(route, np.array([s_c % route.length if route.closed else s_c]))
            side = 1.0 if rng.random() < 0.5 else -1.0  # from the left or from the right
            vel = np.r_[-side * v * rp.normal[0], 0.0]
            start = np.r_[rp.xy[0], 0.0] - vel * t_k  # on the route at t_k
            rows.append((model, v, False, 0.0, 0.0, 0.0, start, vel))
        else:
            speed = direction * v * (1.0 if kind == "leading" else -1.0)
            rows.append((model, v, True, s_c - speed * t_k, speed, d, np.zeros(3), np.zeros(3)))
    return _assemble(rng, route, rows)


def _assemble(rng, route: Route, rows) -> MovingObjects:
    """MovingObjects from (model, |v|, follow, s0, signed speed, lateral, start, velocity) rows,
    each object's points drawn from `rng` in row order."""
    fields = {k: [] for k in MovingObjects._fields}
    for i, (model, v, follow, s0, speed, d, start, vel) in enumerate(rows):
        points = _OBJECT_MODELS[model](rng, v)
        if follow and route.closed:
            s0 = s0 % route.length
        fields["follow"].append(follow)
        _append_object(fields, rng, i, (s0, speed, d, start, vel), points)
    return _moving_from_fields(fields)


def _append_object(fields: dict, rng, i: int, motion: tuple, points: tuple) -> None:
    """Append object i: its motion (s0, signed speed, lateral, start, velocity) and its points
    (an `_OBJECT_MODELS` result), with a random carrier phase per point drawn from `rng`."""
    off, rcs, ss, sc, fr, ph, kind, nrm = points
    for name, value in zip(("s0", "speed", "lateral", "start", "velocity"), motion, strict=True):
        fields[name].append(value)
    fields["kind"].append(KIND[kind])
    fields["obj"].append(np.full(off.shape[0], i))
    fields["offset"].append(off)
    fields["normal"].append(np.zeros_like(off) if nrm is None else nrm)
    fields["rcs"].append(rcs)
    fields["phase"].append(rng.uniform(0, 2 * np.pi, off.shape[0]))
    fields["swing_sin"].append(ss)
    fields["swing_cos"].append(sc)
    fields["swing_freq"].append(fr)
    fields["swing_phase"].append(ph)
    fields["point_kind"].append(np.full(off.shape[0], KIND[kind], np.int8))


def _moving_from_fields(fields: dict) -> MovingObjects:
    """Per-object fields as arrays, per-point fields concatenated."""
    per_obj = ("follow", "s0", "speed", "lateral", "start", "velocity", "kind")
    out = {k: np.array(v) if k in per_obj else np.concatenate(v) for k, v in fields.items()}
    out["kind"] = out["kind"].astype(np.int8)
    out["follow"] = out["follow"].astype(bool)
    return MovingObjects(**out)


def concat_moving(a: MovingObjects, b: MovingObjects) -> MovingObjects:
    """The objects of a, then those of b (b's point-to-object indices shifted)."""
    if a.s0.size == 0:
        return b
    if b.s0.size == 0:
        return a
    parts = b._replace(obj=b.obj + a.s0.size)
    return MovingObjects(*(np.concatenate([x, y]) for x, y in zip(a, parts, strict=True)))


def moving_positions(
    route: Route,
    mov: MovingObjects,
    t: np.ndarray,
    normal_index: int | None = None,
    points: np.ndarray | None = None,
):
    """World positions of the moving points at times t: (P, T, 3).

    Args:
        points: indices of the points to evaluate (default all P).
        normal_index: also return the points' world normals at t[normal_index]: (P, 3).
    """
    t = np.atleast_1d(np.asarray(t, np.float64))
    n_obj = mov.s0.size
    pts = np.arange(mov.obj.size) if points is None else np.asarray(points, np.int64)
    if n_obj == 0 or pts.size == 0:
        empty = np.zeros((0, t.size, 3))
        return empty if normal_index is None else (empty, np.zeros((0, 3)))
    mov = mov._replace(
        **{
            k: getattr(mov, k)[pts]
            for k in (
                "obj",
                "offset",
                "normal",
                "swing_sin",
                "swing_cos",
                "swing_freq",
                "swing_phase",
            )
        }
    )
    centre = np.zeros((n_obj, t.size, 3))
    heading = np.zeros((n_obj, t.size, 2))
    f = mov.follow
    if np.any(f):
        s = mov.s0[f, None] + mov.speed[f, None] * t[None, :]
        if not route.closed:
            s = np.clip(s, 0.0, route.length)
        rp = route_point(route, s)
        sign = np.sign(mov.speed[f])[:, None, None]
        centre[f, :, :2] = rp.xy + mov.lateral[f, None, None] * rp.normal
        heading[f] = sign * rp.tangent
    if np.any(~f):
        centre[~f] = mov.start[~f, None, :] + mov.velocity[~f, None, :] * t[None, :, None]
        v = mov.velocity[~f, :2]
        heading[~f] = (v / np.linalg.norm(v, axis=1, keepdims=True))[:, None, :]
    arg = 2 * np.pi * mov.swing_freq[:, None] * t[None, :] + mov.swing_phase[:, None]
    local = (
        mov.offset[:, None, :]
        + mov.swing_sin[:, None, :] * np.sin(arg)[..., None]
        + mov.swing_cos[:, None, :] * np.cos(arg)[..., None]
    )  # (P, T, 3)
    hx, hy = heading[mov.obj, :, 0], heading[mov.obj, :, 1]
    out = centre[mov.obj].copy()
    out[..., 0] += hx * local[..., 0] - hy * local[..., 1]
    out[..., 1] += hy * local[..., 0] + hx * local[..., 1]
    out[..., 2] += local[..., 2]
    if normal_index is None:
        return out
    hx, hy = hx[:, normal_index], hy[:, normal_index]
    n = mov.normal
    normals = np.stack([hx * n[:, 0] - hy * n[:, 1], hy * n[:, 0] + hx * n[:, 1], n[:, 2]], -1)
    return out, normals
