"""Per-frame propagation paths: visibility, radar equation, antenna pattern, multipath.

For one radar frame this turns the scene into the list of paths `fmcw.synthesize` sums:
path lengths at every chirp start (exact geometry: static points against the moving radar,
moving points at their own positions), directions in the radar frame, complex amplitudes.

Amplitude of a direct echo (radar equation, received *amplitude* ~ sqrt(power) ~ sqrt(sigma)/r^2):

    |a| = A0 sqrt(sigma_eff) / r^2 * g(u)^2 * H_IF(f_beat),

with g the one-way element amplitude pattern `cos(az)^p_az cos(el)^p_el` (broad in azimuth,
narrower in elevation, as the cascade's patch antennas), H_IF the IF anti-alias low-pass
`1 / sqrt(1 + (f / f_c)^(2 order))`, and A0 set so that a 1 m^2 target at 10 m on boresight has a
cube SNR of `snr_ref_db` (coherent gain of all L M Q N samples, rectangular windows, against the
thermal noise of `noise_std` per I/Q component). A bistatic path (multipath) has
`A0 sqrt(sigma) rho^bounces / (r_tx r_rx) g(u_tx) g(u_rx) H_IF`.

Multipath (`scene.PLACE_MODELS`' `Mirrors`): the mine's and the hallways' walls (at +-half-width
from the centreline, locally planar at the radar's arc position) and the floor or ground
(the plane z = 0; outdoors and on the road too) are mirrors of amplitude reflectivity rho. For
the strongest direct scatterers three ghost paths each are added per mirror, with the image
p' = p - 2 ((p - c) . n) n of the scatterer p in the plane (point c, normal n): radar ->
target -> mirror -> radar and its reverse (length r + r', r' = |p' - radar|, leaving along one
direction and returning along the other: a ghost whose angle and Doppler disagree with a static
world) and radar -> mirror -> target -> mirror -> radar (length 2 r': the target's image, behind
the wall or below the ground, `-rho` per bounce).

Clutter floor: the direct echoes the path budget leaves out (the weakest, below `min_snr_db` or
beyond `max_paths - floor_paths`) are many weak scatterers whose powers add. Rather than drop
them, `floor_paths` of them stand in for all: drawn with probability proportional to their power
|a_k|^2 (systematic sampling), each carrying E / F of the left-out power E (a path drawn c times
carries c E / F), so the floor's power per range, angle and Doppler is that of the left-out
paths in expectation (and its total exactly). Its share of a frame's power is small in the
default scenes (about 1 %, `floor_energy_fraction` per frame in `sim_truth.npz`); it keeps a
denser scene (`SimConfig.scene_density`) from losing power to the path budget.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .fmcw import RadarGeometry, beat_cycles_per_sample
from .route import route_point
from .scene import Scene, aspect_factor, moving_positions


class RadarModel(NamedTuple):
    """Radar-equation, pattern and culling constants.

    Attributes:
        snr_ref_db: cube SNR (dB) of a 1 m^2 point at 10 m on boresight.
        noise_std: thermal noise per I/Q component (ADC counts).
        pattern_az, pattern_el: exponents of the one-way amplitude pattern cos^p.
        if_cutoff: IF low-pass corner as a fraction of fs. if_order: its order.
        min_snr_db: paths weaker than this single-path cube SNR are dropped.
        max_paths: keep at most this many paths per frame (the strongest).
        ghost_sources: number of strongest direct scatterers that get multipath ghosts.
        floor_paths: of `max_paths`, the paths that stand in for the left-out weak echoes
            (the clutter floor, module docstring); used when the floor is on.
    """

    snr_ref_db: float = 38.0
    noise_std: float = 8.0
    pattern_az: float = 1.0
    pattern_el: float = 3.0
    if_cutoff: float = 0.9
    if_order: int = 6
    min_snr_db: float = -10.0
    max_paths: int = 896
    ghost_sources: int = 64
    floor_paths: int = 64


class FramePaths(NamedTuple):
    """The paths of one frame (K of them).

    Attributes:
        path_length: (K, L * M) m at each chirp start.
        amplitude: (K,) complex ADC counts.
        u_tx, u_rx: (K, 3) radar-frame directions.
        kind: (K,) int8 point kind (`scene.KINDS`) of the scatterer.
        moving: (K,) bool, the scatterer moves in the world.
        ghost: (K,) bool, a multipath path.
        position: (K, 3) world position of the scatterer (for a ghost: the target).
        snr_db: (K,) single-path cube SNR.
        floor: (K,) bool, a clutter-floor path (standing in for left-out weak echoes).
    """

    path_length: np.ndarray
    amplitude: np.ndarray
    u_tx: np.ndarray
    u_rx: np.ndarray
    kind: np.ndarray
    moving: np.ndarray
    ghost: np.ndarray
    position: np.ndarray
    snr_db: np.ndarray
    floor: np.ndarray

    @property
    def num_paths(self) -> int:
        return self.amplitude.shape[0]


def reference_amplitude(geom: RadarGeometry, model: RadarModel) -> float:
    """A0: |a| = A0 sqrt(sigma) / r^2 gives `snr_ref_db` for sigma = 1 m^2 at r = 10 m."""
    n_total = geom.num_loops * geom.num_tx * geom.num_rx * geom.num_samples
    noise_power = 2.0 * model.noise_std**2  # E|n|^2 of complex noise
    a_10m = np.sqrt(noise_power * 10 ** (model.snr_ref_db / 10) / n_total)
    return float(a_10m * 100.0)


def single_path_snr_db(geom: RadarGeometry, model: RadarModel, amplitude) -> np.ndarray:
    n_total = geom.num_loops * geom.num_tx * geom.num_rx * geom.num_samples
    p = np.abs(amplitude) ** 2 * n_total / (2.0 * model.noise_std**2)
    return 10 * np.log10(np.maximum(p, 1e-30))


def one_way_pattern(u: np.ndarray, model: RadarModel) -> np.ndarray:
    """g(u) = cos(az)^p_az cos(el)^p_el for u in front (u_x > 0), else 0."""
    horiz = np.hypot(u[:, 0], u[:, 1])
    cos_az = np.where(horiz > 0, u[:, 0] / np.maximum(horiz, 1e-12), 0.0)
    cos_el = horiz  # |u| = 1
    g = np.clip(cos_az, 0.0, 1.0) ** model.pattern_az * cos_el**model.pattern_el
    return np.where(u[:, 0] > 0.0, g, 0.0)


def if_response(geom: RadarGeometry, model: RadarModel, path_length: np.ndarray) -> np.ndarray:
    nu = beat_cycles_per_sample(geom, path_length, np.zeros_like(path_length))
    return 1.0 / np.sqrt(1.0 + (nu / model.if_cutoff) ** (2 * model.if_order))


def _static_ranges(points: np.ndarray, p_mid: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Exact |p - s(T)| for static p and radar positions s(T) = p_mid + delta(T): (n, T).

    |p - s|^2 = |d|^2 - 2 d . delta + |delta|^2 with d = p - p_mid (one small matrix product).
    """
    d = points - p_mid
    r2 = (
        np.einsum("ij,ij->i", d, d)[:, None]
        - 2.0 * (d @ delta.T)
        + np.einsum("ij,ij->i", delta, delta)[None, :]
    )
    return np.sqrt(np.maximum(r2, 0.0))


class _Points(NamedTuple):
    """Candidate scatterers of a frame (direct echoes) before path assembly."""

    r_mid: np.ndarray  # (n,) range at mid-frame
    u_world: np.ndarray  # (n, 3) radar -> point at mid-frame
    u_radar: np.ndarray  # (n, 3)
    sigma: np.ndarray  # (n,) effective RCS
    phase: np.ndarray
    kind: np.ndarray
    moving: np.ndarray
    position: np.ndarray  # (n, 3) at mid-frame
    track: np.ndarray  # (n,) row in the moving points' (P, T, 3) positions, -1 if static


def _take(p: _Points, idx: np.ndarray) -> _Points:
    return _Points(*(f[idx] for f in p))


def _ranges(
    p: _Points,
    tracks: np.ndarray,
    radar_positions: np.ndarray,
    p_mid: np.ndarray,
    delta: np.ndarray,
) -> np.ndarray:
    """(n, T) exact ranges at the chirp starts: static points in closed form, movers tracked."""
    out = np.empty((p.r_mid.size, radar_positions.shape[0]))
    st = p.track < 0
    if np.any(st):
        out[st] = _static_ranges(p.position[st], p_mid, delta)
    if np.any(~st):
        out[~st] = np.linalg.norm(tracks[p.track[~st]] - radar_positions[None], axis=2)
    return out


def _in_view(d: np.ndarray, R_world_radar: np.ndarray, r_max: float):
    """(r, u_world, u_radar, in view) of points at offsets d from the radar at mid-frame."""
    r = np.linalg.norm(d, axis=1)
    uw = d / np.maximum(r, 1e-9)[:, None]
    ur = uw @ R_world_radar
    return r, uw, ur, (r > 0.2) & (r < r_max) & (ur[:, 0] > 0.02)


def _static_points(scene: Scene, p_mid, R_world_radar, r_max) -> _Points | None:
    """The static scatterers in view at mid-frame (None: none near)."""
    st = scene.static
    idx = np.asarray(scene.tree.query_ball_point(p_mid, r_max + 0.05), dtype=np.int64)
    if not idx.size:
        return None
    pos = st.position[idx]
    r, uw, ur, ok = _in_view(pos - p_mid, R_world_radar, r_max)
    idx = idx[ok]
    sigma = st.rcs[idx] * aspect_factor(st.kind[idx], st.normal[idx], uw[ok])
    return _Points(
        r[ok],
        uw[ok],
        ur[ok],
        sigma,
        st.phase[idx],
        st.kind[idx],
        np.zeros(idx.size, bool),
        pos[ok],
        np.full(idx.size, -1),
    )


def _moving_points(scene: Scene, slot_times, p_mid, R_world_radar, r_max):
    """(points, tracks): the movers in view at mid-frame and their (P, T, 3) positions at the
    chirp starts (points None: no movers)."""
    mov = scene.moving
    mid = slot_times.size // 2
    if not mov.rcs.size:
        return None, np.zeros((0, slot_times.size, 3))
    # Cull at mid-frame first; track only the movers in view over the chirp starts.
    pm = moving_positions(scene.route, mov, slot_times[mid : mid + 1])[:, 0]
    r, uw, ur, ok = _in_view(pm - p_mid, R_world_radar, r_max)
    sel = np.flatnonzero(ok)
    tracks, normals = moving_positions(scene.route, mov, slot_times, mid, points=sel)
    sigma = mov.rcs[sel] * aspect_factor(mov.point_kind[sel], normals, uw[sel])
    points = _Points(
        r[sel],
        uw[sel],
        ur[sel],
        sigma,
        mov.phase[sel],
        mov.point_kind[sel],
        np.ones(sel.size, bool),
        pm[sel],
        np.arange(sel.size),
    )
    return points, tracks


def _direct_cut(P: _Points, amp: np.ndarray, geom, model: RadarModel, n_floor: int):
    """(keep, floor indices, floor amplitudes): the direct echoes that can survive the final
    cut and the clutter-floor sample standing in for the static ones left out."""
    # Only the strongest max_paths direct echoes can survive the final cut (ghosts are weaker
    # than their sources), so exact ranges are computed for those alone.
    snr = single_path_snr_db(geom, model, amp)
    budget = model.max_paths - n_floor
    keep = np.flatnonzero(snr >= model.min_snr_db)
    if keep.size > budget:
        keep = np.sort(keep[np.argsort(-amp[keep])[:budget]])
    floor_idx, floor_amp = _floor_sample(amp, keep, P.track < 0, n_floor)
    return keep, floor_idx, floor_amp


def _floor_paths(F: _Points, floor_amp, p_mid, delta, geom, model) -> FramePaths:
    return _paths(
        lengths=2.0 * _static_ranges(F.position, p_mid, delta),
        amp=floor_amp * np.exp(1j * F.phase),
        u_tx=F.u_radar,
        u_rx=F.u_radar,
        kind=F.kind,
        moving=F.moving,
        ghost=np.zeros(F.r_mid.size, bool),
        position=F.position,
        geom=geom,
        model=model,
        floor=True,
        min_snr_db=-np.inf,  # each stands in for many weaker ones: never dropped
    )


def _within_budget(fp: FramePaths, max_paths: int) -> FramePaths:
    """The strongest paths within `max_paths`: the ghosts compete with the direct echoes for the
    budget; the floor keeps its share."""
    if fp.num_paths <= max_paths:
        return fp
    rest = np.flatnonzero(~fp.floor)
    room = max_paths - int(fp.floor.sum())
    top = rest[np.argsort(-np.abs(fp.amplitude[rest]))[:room]]
    return FramePaths(*(f[np.sort(np.r_[top, np.flatnonzero(fp.floor)])] for f in fp))


def frame_paths(
    scene: Scene,
    geom: RadarGeometry,
    model: RadarModel,
    radar_positions: np.ndarray,
    R_world_radar: np.ndarray,
    slot_times: np.ndarray,
    radar_arc: float,
    multipath: bool = True,
    clutter_floor: bool = True,
) -> FramePaths:
    """All paths of one frame, the strongest `model.max_paths` of them.

    Args:
        scene: the run's scene.
        geom, model: radar constants.
        radar_positions: (L * M, 3) world position of the radar origin at each chirp start.
        R_world_radar: (3, 3) radar attitude at mid-frame (directions are taken there; the
            attitude changes by well under the 1 degree resolution within a 7.7 ms frame).
        slot_times: (L * M,) the chirp start times (s, the scene's time base).
        radar_arc: route arc length at the radar (for the local mirror planes).
        multipath: add multipath ghosts where the place has mirrors.
        clutter_floor: let `model.floor_paths` paths stand in for the left-out direct echoes
            (module docstring).
    """
    p_mid = radar_positions[slot_times.size // 2]
    delta = radar_positions - p_mid
    a0 = reference_amplitude(geom, model)
    r_max = geom.max_range * 0.995
    static = _static_points(scene, p_mid, R_world_radar, r_max)
    moving, tracks = _moving_points(scene, slot_times, p_mid, R_world_radar, r_max)
    pts = [x for x in (static, moving) if x is not None]
    if not pts:
        return _empty(geom)
    P = _Points(*(np.concatenate(f) for f in zip(*pts, strict=True)))

    g = one_way_pattern(P.u_radar, model)
    amp = a0 * np.sqrt(P.sigma) / P.r_mid**2 * g * g * if_response(geom, model, 2.0 * P.r_mid)
    n_floor = min(model.floor_paths, model.max_paths) if clutter_floor else 0
    keep, floor_idx, floor_amp = _direct_cut(P, amp, geom, model, n_floor)
    F = _take(P, floor_idx)
    P, amp, g = _take(P, keep), amp[keep], g[keep]
    ranges = _ranges(P, tracks, radar_positions, p_mid, delta)
    parts = [
        _paths(
            lengths=2.0 * ranges,
            amp=amp * np.exp(1j * P.phase),
            u_tx=P.u_radar,
            u_rx=P.u_radar,
            kind=P.kind,
            moving=P.moving,
            ghost=np.zeros(amp.size, bool),
            position=P.position,
            geom=geom,
            model=model,
        )
    ]
    if floor_idx.size:
        parts.append(_floor_paths(F, floor_amp, p_mid, delta, geom, model))
    if multipath and scene.multipath is not None and amp.size:
        mirror = (radar_positions, R_world_radar, p_mid, delta, radar_arc, a0)
        parts.append(_ghosts(scene, geom, model, P, ranges, tracks, amp, g, *mirror))
    fp = FramePaths(*(np.concatenate(f) for f in zip(*parts, strict=True)))
    return _within_budget(fp, model.max_paths)


def _floor_sample(
    amp: np.ndarray, keep: np.ndarray, eligible: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """The clutter floor (module docstring): which left-out echoes stand in for all, and their
    amplitudes.

    Systematic sampling of the eligible, left-out candidates with probability proportional to
    |a|^2: n equally spaced points (offset 1/2, so the draw is deterministic) on the cumulative
    power; a candidate hit c times gets the amplitude sqrt(c E / n) of c shares of the total
    left-out power E.

    Returns:
        (indices into the candidates, amplitudes |a'|), both (<= n,).
    """
    left = np.ones(amp.size, bool)
    left[keep] = False
    left &= eligible & (amp > 0)
    idx = np.flatnonzero(left)
    if n <= 0 or idx.size == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    e = amp[idx] ** 2
    total = float(e.sum())
    cum = np.cumsum(e) / total
    hits = np.minimum(np.searchsorted(cum, (np.arange(n) + 0.5) / n), idx.size - 1)
    chosen, count = np.unique(hits, return_counts=True)
    return idx[chosen], np.sqrt(count * total / n)


def _paths(
    *,
    lengths,
    amp,
    u_tx,
    u_rx,
    kind,
    moving,
    ghost,
    position,
    geom,
    model,
    floor: bool = False,
    min_snr_db: float | None = None,
):
    """Assemble FramePaths, dropping paths below min_snr_db (default `model.min_snr_db`) or
    beyond the range FFT."""
    snr = single_path_snr_db(geom, model, amp)
    mid = lengths.shape[1] // 2
    floor_db = model.min_snr_db if min_snr_db is None else min_snr_db
    keep = (snr >= floor_db) & (lengths[:, mid] < 2.0 * geom.max_range * 0.995)
    return FramePaths(
        lengths[keep],
        amp[keep].astype(np.complex128),
        u_tx[keep],
        u_rx[keep],
        kind[keep].astype(np.int8),
        moving[keep],
        ghost[keep],
        position[keep],
        snr[keep],
        np.full(int(keep.sum()), floor),
    )


def _empty(geom: RadarGeometry) -> FramePaths:
    T = geom.num_loops * geom.num_tx
    z3 = np.zeros((0, 3))
    return FramePaths(
        np.zeros((0, T)),
        np.zeros(0, complex),
        z3,
        z3,
        np.zeros(0, np.int8),
        np.zeros(0, bool),
        np.zeros(0, bool),
        z3,
        np.zeros(0),
        np.zeros(0, bool),
    )


def mirror_planes(scene: Scene, radar_arc: float) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(point on plane, unit normal, reflectivity) of the place's mirrors at the radar: the
    local walls (if any) and the floor or ground (z = 0, if its reflectivity is > 0)."""
    mirrors = scene.multipath
    planes = []
    if mirrors.half_width is not None and mirrors.wall_rho > 0:
        rp = route_point(scene.route, np.array([radar_arc]))
        c = np.r_[rp.xy[0], 0.0]
        n = np.r_[rp.normal[0], 0.0]
        w = mirrors.half_width
        planes += [(c + w * n, n, mirrors.wall_rho), (c - w * n, n, mirrors.wall_rho)]
    if mirrors.floor_rho > 0:
        planes.append((np.zeros(3), np.array([0.0, 0.0, 1.0]), mirrors.floor_rho))
    return planes


def _ghosts(
    scene,
    geom,
    model,
    P,
    ranges,
    tracks,
    amp,
    g,
    radar_positions,
    R_world_radar,
    p_mid,
    delta,
    radar_arc,
    a0,
) -> FramePaths:
    order = np.argsort(-amp)[: model.ghost_sources]
    order = order[amp[order] > 0]
    out = []
    for c0, n, rho in mirror_planes(scene, radar_arc):
        # A point on (or behind) this mirror has no image in front of it.
        dist = (P.position[order] - c0) @ n
        side = (p_mid - c0) @ n
        src = order[(np.sign(dist) == np.sign(side)) & (np.abs(dist) > 0.3)]
        if src.size == 0:
            continue
        img = P.position[src] - 2.0 * ((P.position[src] - c0) @ n)[:, None] * n[None, :]
        is_mov = P.track[src] >= 0
        r_img = np.empty((src.size, radar_positions.shape[0]))
        if np.any(~is_mov):
            r_img[~is_mov] = _static_ranges(img[~is_mov], p_mid, delta)
        if np.any(is_mov):
            pt = tracks[P.track[src[is_mov]]]
            it = pt - 2.0 * ((pt - c0) @ n)[..., None] * n
            r_img[is_mov] = np.linalg.norm(it - radar_positions[None], axis=2)
        d = img - p_mid
        ri = np.linalg.norm(d, axis=1)
        ur_i = (d / ri[:, None]) @ R_world_radar
        gi = one_way_pattern(ur_i, model)
        r_t = P.r_mid[src]
        base = a0 * np.sqrt(P.sigma[src]) * np.exp(1j * P.phase[src])
        # A reflection flips the sign of the field: -rho per bounce.
        single = -base * rho / (r_t * ri) * g[src] * gi * if_response(geom, model, r_t + ri)
        double = base * rho**2 / ri**2 * gi * gi * if_response(geom, model, 2 * ri)
        common = dict(
            kind=P.kind[src],
            moving=P.moving[src],
            ghost=np.ones(src.size, bool),
            position=P.position[src],
            geom=geom,
            model=model,
        )
        out.append(
            _paths(
                lengths=ranges[src] + r_img, amp=single, u_tx=P.u_radar[src], u_rx=ur_i, **common
            )
        )
        out.append(
            _paths(
                lengths=ranges[src] + r_img, amp=single, u_tx=ur_i, u_rx=P.u_radar[src], **common
            )
        )
        out.append(_paths(lengths=2.0 * r_img, amp=double, u_tx=ur_i, u_rx=ur_i, **common))
    if not out:
        return _empty(geom)
    return FramePaths(*(np.concatenate(f) for f in zip(*out, strict=True)))


__all__ = [
    "FramePaths",
    "RadarModel",
    "frame_paths",
    "mirror_planes",
    "one_way_pattern",
    "reference_amplitude",
    "single_path_snr_db",
]
