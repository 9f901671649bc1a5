"""Filter inputs: the IMU and radar streams and the static step schedule that merges them.

`run_filter` is a two-level `lax.scan`: an outer scan over intervals, each closed by a radar
update (or by none), and, inside it, the IMU propagation steps of that interval
(docs/design.md §7). A radar frame is applied at its own stamp: the IMU step that straddles a
radar stamp is split into two sub-steps. Every (sub-)step uses the IMU reading linearly
interpolated at its midpoint (the midpoint rule, second-order accurate; the IMU signal is taken
as piecewise linear between samples). The split is computed here, once, in float64 NumPy:

- absolute Unix stamps (~1.6e9 s) cannot be differenced in float32 (a float32 ulp at 1.6e9 is
  128 s, and even relative stamps lose 0.25 ms after an hour), so every step length `dt` is
  formed in float64 and only then cast to the filter's dtype;
- the number of steps per interval must be a static shape under `jax.jit`; it is the second
  dimension K of `schedule.slot_dt`.

Why chunks: the N radar stamps cut the IMU span into N + 1 radar intervals of very different
lengths on recorded data: the IMU runs seconds before the first and after the last radar frame,
and the radar drops out. Padding every interval to the longest one (a 3 s tail of 200 Hz IMU:
600 steps against 40 between 5 Hz frames) multiplies the filter's cost by that ratio, because
every slot runs, padded or not. Instead each radar interval is cut into consecutive chunks of at
most K steps, and the chunks are the intervals of the outer scan (J >= N + 1 of them): the last
chunk of a radar interval closes with its radar frame, the others with no frame, an exact
identity (the update of an invalid frame). The slot count J x K then stays close to the
number of steps, M + N. K is chosen from the data (the longest regular radar interval, see
`make_filter_inputs`) or given. `StepSchedule.interval_frame` and `frame_interval` map between
intervals and radar frames.

Build inputs with `make_filter_inputs` (one sequence) and `stack_filter_inputs` (several sequences
padded to common shapes, for `jax.vmap`). Padding never changes the result: a padded propagation
step has `dt = 0` (an exact identity), a padded interval closes with no frame, and a padded
radar frame is invalid (skipped).
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from egovel_jax.ekf.linalg import default_float

__all__ = [
    "MAX_IMU_GAP",
    "INTERVAL_COST_STEPS",
    "StepSchedule",
    "FilterInputs",
    "make_filter_inputs",
    "stack_filter_inputs",
]

logger = logging.getLogger(__name__)

#: Longest IMU gap (s) `make_filter_inputs` bridges by default. Across a gap the filter
#: propagates with the IMU reading interpolated between the samples around it and its normal
#: process noise, which knows nothing of the motion in the gap: on a walking-speed trajectory
#: 0.5 s gaps cost nothing measurable, but after a 1 s gap the state is off by more than the
#: radar gate admits, every later frame is gated, and the filter never recovers.
MAX_IMU_GAP = 0.5


class StepSchedule(NamedTuple):
    """Where each propagation step starts and how long it lasts (built by `make_filter_inputs`).

    The N radar stamps cut the IMU span into N + 1 radar intervals: radar interval j < N ends
    at radar stamp j (the update follows), radar interval N runs from the last radar frame to
    the last IMU stamp. Each radar interval is cut into consecutive chunks of at most K steps;
    the chunks are the J >= N + 1 intervals of the schedule (the outer scan of `run_filter`).
    The last chunk of radar interval j < N closes with frame j, every other one with no frame
    (an identity). Each interval holds K steps ("slots"); unused slots have `dt = 0`.

    Attributes:
        slot_imu_index: (J, K) int32, i such that the slot lies in [t_i, t_{i+1}].
        slot_imu_weight: (J, K) float, the IMU reading of the slot is
            `(1 - w) x_i + w x_{i+1}`: linear interpolation at the slot's midpoint.
        slot_dt: (J, K) float, slot length in seconds (0 for padding).
        imu_slot: (M,) int32, for IMU stamp m the flat index `1 + j*K + k` of the slot (j, k)
            that ends at that stamp; 0 means the initial state (IMU stamp 0). The state at an
            IMU stamp that coincides with a radar stamp is the state *before* that update.
        radar_imu_index: (N,) int32, i such that the radar stamp lies in [t_i, t_{i+1}].
        radar_imu_weight: (N,) float, linear-interpolation weight of sample i+1 for the gyro
            reading at the radar stamp.
        interval_frame: (J,) int32, the radar frame whose update closes interval j, or -1 for
            none (a chunk inside a radar interval, the interval after the last frame, padding).
        frame_interval: (N,) int32, the interval that radar frame n closes (padded frames of
            `stack_filter_inputs`: the last interval, which closes with none).
    """

    slot_imu_index: Array
    slot_imu_weight: Array
    slot_dt: Array
    imu_slot: Array
    radar_imu_index: Array
    radar_imu_weight: Array
    interval_frame: Array
    frame_interval: Array


class FilterInputs(NamedTuple):
    """IMU and radar data for `run_filter` (one sequence, or a batch with a leading axis).

    Frames: the IMU frame I (accelerometer and gyro axes), the radar frame R (x boresight, y
    left, z up) and the world frame W (ENU). Stamps are seconds relative to the first IMU stamp
    (the caller keeps the absolute origin).

    Attributes:
        imu_timestamps: (M,) s, strictly increasing (padding repeats the last stamp).
        gyro: (M, 3) rad/s, body angular rate measured in I. Rows that were not finite (or
            marked invalid) hold the previous valid sample.
        accel: (M, 3) m/s^2, specific force measured in I (reads +9.81 up at rest).
        imu_valid: (M,) bool, False for held (originally invalid) and padded samples.
        radar_timestamps: (N,) s, non-decreasing, clamped into the IMU span (the frames that were
            outside it are invalid).
        radar_velocity: (N, 3) m/s, measured velocity of the radar in R (e.g. the network's mean).
        radar_covariance: (N, 3, 3) (m/s)^2, its covariance (the network's Sigma); identity when
            none was given (it is then unused by the fixed-covariance mode).
        radar_valid: (N,) bool, False for dropped, padded or out-of-span frames.
        schedule: the static step schedule (`StepSchedule`).
    """

    imu_timestamps: Array
    gyro: Array
    accel: Array
    imu_valid: Array
    radar_timestamps: Array
    radar_velocity: Array
    radar_covariance: Array
    radar_valid: Array
    schedule: StepSchedule

    @property
    def num_imu(self) -> int:
        return self.imu_timestamps.shape[-1]

    @property
    def num_radar(self) -> int:
        return self.radar_timestamps.shape[-1]


def _as_float_array(
    name: str, value, shape_tail: tuple[int, ...], length: int | None
) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array, found {type(value).__name__}") from err
    expected_ndim = 1 + len(shape_tail)
    if arr.ndim != expected_ndim or arr.shape[1:] != shape_tail:
        want = ("n",) + shape_tail if length is None else (length,) + shape_tail
        raise ValueError(f"{name}: expected shape {want}, found {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name}: expected {length} rows (one per stamp), found {arr.shape[0]}")
    return arr


#: Modelled cost of one interval's radar update and scan iteration, in propagation steps: the
#: default chunk length K minimises J(K) (K + INTERVAL_COST_STEPS) (`_chunk_length`). From
#: `run_filter` timings (float32, 2 cores, 60 s at 200 Hz with 301 intervals padded to K = 41,
#: 82 and 164 steps): a slot costs 0.6-0.8 us, an interval 10-20 us on top of its slots.
INTERVAL_COST_STEPS = 16.0


def _chunk_length(used: np.ndarray) -> int:
    """The K (among the interval lengths that occur) minimising the modelled cost J(K) (K + c).

    J(K) = sum_j ceil(used_j / K) is the number of chunks; a chunk costs its K slots (padded or
    not) plus the interval overhead c = `INTERVAL_COST_STEPS`. On a regular schedule this is
    the longest regular interval: a longer K pads every interval, a shorter one splits the
    regular intervals into a full chunk and an almost empty one.
    """
    lengths, counts = np.unique(used, return_counts=True)
    chunks = (-(-lengths[None, :] // lengths[:, None]) * counts[None, :]).sum(axis=1)
    cost = chunks * (lengths + INTERVAL_COST_STEPS)
    return int(lengths[int(np.argmin(cost))])


class _Schedule(NamedTuple):
    slot_imu_index: np.ndarray
    slot_imu_weight: np.ndarray
    slot_dt: np.ndarray
    imu_slot: np.ndarray
    radar_imu_index: np.ndarray
    radar_imu_weight: np.ndarray
    interval_frame: np.ndarray
    frame_interval: np.ndarray
    radar_interval_steps: np.ndarray  # (N+1,) slots of each radar interval
    steps: int  # the real (sub-)steps, S = sum of the radar intervals' slot counts


def _chunk_steps(used: np.ndarray, steps_per_interval: int | None, chunk_steps: int | None) -> int:
    """K: `steps_per_interval` (checked against the longest radar interval), `chunk_steps`, or
    the modelled-cost choice of `_chunk_length`."""
    longest = int(used.max())
    if steps_per_interval is not None and chunk_steps is not None:
        raise ValueError(
            "steps_per_interval, chunk_steps: expected at most one of them, found both "
            f"({steps_per_interval}, {chunk_steps})"
        )
    if steps_per_interval is not None:
        k = _positive_int("steps_per_interval", steps_per_interval)
        if k < longest:
            raise ValueError(
                f"steps_per_interval: expected at least {longest} (the most IMU steps between "
                f"two radar frames, plus one), found {k}; pass chunk_steps={k} instead to "
                "split the longer intervals into chunks of that length"
            )
        return k
    if chunk_steps is not None:
        return _positive_int("chunk_steps", chunk_steps)
    return _chunk_length(used)


class _Slots(NamedTuple):
    """The S slots of the radar intervals in time order (before the cut into chunks)."""

    interval_of: np.ndarray  # (S,) the radar interval of each slot
    pos: np.ndarray  # (S,) the slot's position within its radar interval
    last: np.ndarray  # (S,) bool, the slot closes its radar interval
    idx_end: np.ndarray  # (S,) the IMU stamp an inner slot ends at
    seg: np.ndarray  # (S,) i such that the slot lies in [t_i, t_i+1]
    weight: np.ndarray  # (S,) interpolation weight of sample i+1 at the slot's midpoint
    dt: np.ndarray  # (S,) slot length in seconds


def _time_ordered_slots(t_imu, start, end, lo, used) -> _Slots:
    """Slot p of radar interval j starts at b_j (p = 0) or at IMU stamp lo_j + p - 1, and ends
    at IMU stamp lo_j + p, except the last, which ends at b_j+1."""
    m = t_imu.size
    interval_of = np.repeat(np.arange(used.size), used)
    first = np.cumsum(used) - used
    pos = np.arange(int(used.sum())) - first[interval_of]
    last = pos == used[interval_of] - 1
    lo_s = lo[interval_of]
    idx_start = np.clip(lo_s - 1 + pos, 0, m - 1)
    idx_end = np.clip(lo_s + pos, 0, m - 1)
    t_start = np.where(pos == 0, start[interval_of], t_imu[idx_start])
    t_end = np.where(last, end[interval_of], t_imu[idx_end])
    # The reading of a slot: linear interpolation at its midpoint within [t_i, t_i+1].
    seg = np.clip(idx_start, 0, m - 2)
    mid = 0.5 * (t_start + t_end)
    weight = np.clip((mid - t_imu[seg]) / (t_imu[seg + 1] - t_imu[seg]), 0.0, 1.0)
    return _Slots(interval_of, pos, last, idx_end, seg, weight, t_end - t_start)


def _imu_slot(t_imu, end, slots: _Slots, flat) -> np.ndarray:
    """Which slot ends at each IMU stamp (flat index + 1; 0 is the initial state).

    Inner stamps end a non-last slot; a stamp equal to a radar interval's bound ends that
    interval's last slot. Where several slots end at the same stamp (a radar frame on an IMU
    stamp, or duplicated radar stamps) the earliest wins, so the recorded state precedes the
    update(s) at that stamp. A chunk boundary inside a radar interval closes with no update, so
    the state there is the same either way.
    """
    m = t_imu.size
    bound_hit = np.searchsorted(t_imu, end, side="left")
    hit = (bound_hit < m) & (t_imu[np.minimum(bound_hit, m - 1)] == end)
    ends_at = np.where(slots.last, bound_hit[slots.interval_of], slots.idx_end)
    ends = ~slots.last | hit[slots.interval_of]
    stamp, first_slot = np.unique(ends_at[ends], return_index=True)  # slots are time-ordered
    imu_slot = np.full(m, -1, dtype=np.int64)
    imu_slot[stamp] = 1 + flat[ends][first_slot]  # flat slot index, 0 = the initial state
    imu_slot[0] = 0
    if np.any(imu_slot < 0):  # every stamp is inner or a bound, so this is a bug guard
        raise RuntimeError("internal error: IMU stamps without a slot in the step schedule")
    return imu_slot.astype(np.int32)


def _build_schedule(
    t_imu: np.ndarray,
    t_radar: np.ndarray,
    steps_per_interval: int | None,
    chunk_steps: int | None,
) -> _Schedule:
    """The slot layout of `StepSchedule` from float64 stamps (radar stamps already in span).

    First the radar intervals (N + 1, cut by the radar stamps) are laid out as one time-ordered
    list of S slots, then each radar interval is cut into consecutive chunks of at most K slots
    (the intervals of the schedule); only the last chunk of radar interval j < N closes with
    frame j.
    """
    m = t_imu.size
    n = t_radar.size
    bounds = np.concatenate([t_imu[:1], t_radar, t_imu[-1:]])  # (N+2,) interval j: [b_j, b_j+1]
    start, end = bounds[:-1], bounds[1:]
    # IMU stamps strictly inside each radar interval: indices lo .. hi-1.
    lo = np.searchsorted(t_imu, start, side="right")
    hi = np.searchsorted(t_imu, end, side="left")
    used = np.maximum(hi - lo, 0) + 1  # slots: one per inner stamp plus the closing one
    k = _chunk_steps(used, steps_per_interval, chunk_steps)
    slots = _time_ordered_slots(t_imu, start, end, lo, used)

    # Chunks: radar interval j becomes ceil(used_j / K) consecutive intervals of the schedule.
    n_chunks = -(-used // k)
    chunk0 = np.cumsum(n_chunks) - n_chunks  # the first chunk of each radar interval
    num_intervals = int(n_chunks.sum())
    pos = slots.pos
    flat = (chunk0[slots.interval_of] + pos // k) * k + pos % k  # index into the (J, K) grid
    grid_idx = np.zeros(num_intervals * k, dtype=np.int32)
    grid_w = np.zeros(num_intervals * k)
    grid_dt = np.zeros(num_intervals * k)
    grid_idx[flat] = slots.seg
    grid_w[flat] = slots.weight
    grid_dt[flat] = slots.dt
    closing = chunk0 + n_chunks - 1  # the chunk that closes each radar interval
    interval_frame = np.full(num_intervals, -1, dtype=np.int32)
    interval_frame[closing[:n]] = np.arange(n)

    # Gyro at the radar stamp: linear interpolation between the samples around it.
    i = np.clip(np.searchsorted(t_imu, t_radar, side="right") - 1, 0, m - 2)
    w = np.clip((t_radar - t_imu[i]) / (t_imu[i + 1] - t_imu[i]), 0.0, 1.0)
    return _Schedule(
        slot_imu_index=grid_idx.reshape(num_intervals, k),
        slot_imu_weight=grid_w.reshape(num_intervals, k),
        slot_dt=grid_dt.reshape(num_intervals, k),
        imu_slot=_imu_slot(t_imu, end, slots, flat),
        radar_imu_index=i.astype(np.int32),
        radar_imu_weight=w,
        interval_frame=interval_frame,
        frame_interval=closing[:n].astype(np.int32),
        radar_interval_steps=used,
        steps=int(used.sum()),
    )


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: expected a positive integer, found {value!r}")
    return int(value)


def _check_imu_stamps(imu_timestamps) -> tuple[np.ndarray, np.ndarray]:
    """(t_imu, steps): float64 stamps, at least two, finite and strictly increasing."""
    t_imu = _as_float_array("imu_timestamps", imu_timestamps, (), None)
    m = t_imu.size
    if m < 2:
        raise ValueError(f"imu_timestamps: expected at least 2 samples, found {m}")
    if not np.all(np.isfinite(t_imu)):
        bad = int(np.nonzero(~np.isfinite(t_imu))[0][0])
        raise ValueError(f"imu_timestamps: expected finite stamps, found {t_imu[bad]} at {bad}")
    steps = np.diff(t_imu)
    if np.any(steps <= 0):
        bad = int(np.nonzero(steps <= 0)[0][0])
        raise ValueError(
            "imu_timestamps: expected strictly increasing stamps, found "
            f"{t_imu[bad]!r} then {t_imu[bad + 1]!r} at index {bad + 1}"
        )
    return t_imu, steps


def _check_imu_readings(gyro, accel, imu_valid, m: int):
    """(gyro, accel, valid): checked shapes, invalid or non-finite rows held (logged)."""
    gyro = _as_float_array("gyro", gyro, (3,), m).copy()
    accel = _as_float_array("accel", accel, (3,), m).copy()
    valid_imu = _mask("imu_valid", imu_valid, m)
    valid_imu &= np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    if not valid_imu[0]:
        raise ValueError("gyro/accel: expected a finite, valid first IMU sample (row 0)")
    if not np.all(valid_imu):
        # Zero-order hold: each invalid row takes the last valid row's values.
        last_valid = np.maximum.accumulate(np.where(valid_imu, np.arange(m), 0))
        gyro = gyro[last_valid]
        accel = accel[last_valid]
        logger.warning(
            "IMU: %d of %d samples invalid or not finite; holding the previous valid sample",
            int(np.sum(~valid_imu)),
            m,
        )
    return gyro, accel, valid_imu


def _check_imu_gaps(t_imu: np.ndarray, steps: np.ndarray, max_imu_gap: float) -> None:
    """Refuse a gap longer than `max_imu_gap`; log the gaps longer than 10x the median step."""
    median_dt = float(np.median(steps))
    gaps = steps > 10.0 * median_dt
    longest = int(np.argmax(steps))
    if steps[longest] > max_imu_gap:
        raise ValueError(
            f"imu_timestamps: a gap of {steps[longest]:.3f} s after t = {t_imu[longest]:.6f} s "
            f"(sample {longest}), expected at most max_imu_gap = {max_imu_gap} s: the filter "
            "cannot know the motion in it and would diverge; split the sequence at the gap "
            "(one filter run per part) or pass max_imu_gap=numpy.inf to bridge it anyway"
        )
    if np.any(gaps):
        logger.warning(
            "IMU: %d gaps longer than 10x the median step (%.4f s), longest %.3f s after "
            "t = %.6f s (sample %d); propagating across them with the IMU reading interpolated "
            "between the samples around each gap",
            int(np.sum(gaps)),
            median_dt,
            float(steps[longest]),
            t_imu[longest],
            longest,
        )


def _check_imu(imu_timestamps, gyro, accel, imu_valid, max_imu_gap: float):
    """The IMU checks of `make_filter_inputs`: (t_imu, gyro, accel, valid), held and checked."""
    t_imu, steps = _check_imu_stamps(imu_timestamps)
    gyro, accel, valid_imu = _check_imu_readings(gyro, accel, imu_valid, t_imu.size)
    _check_imu_gaps(t_imu, steps, max_imu_gap)
    return t_imu, gyro, accel, valid_imu


def _mask(name: str, value, length: int) -> np.ndarray:
    """A fresh (length,) bool mask: `value` checked, or all True where it is None."""
    if value is None:
        return np.ones(length, dtype=bool)
    mask = np.asarray(value, dtype=bool)
    if mask.shape != (length,):
        raise ValueError(f"{name}: expected shape ({length},), found {mask.shape}")
    return mask.copy()


def _check_radar_stamps(radar_timestamps) -> np.ndarray:
    """Float64 radar stamps, finite and non-decreasing."""
    t_radar = _as_float_array("radar_timestamps", radar_timestamps, (), None)
    if not np.all(np.isfinite(t_radar)):
        bad = int(np.nonzero(~np.isfinite(t_radar))[0][0])
        raise ValueError(f"radar_timestamps: expected finite stamps, found {t_radar[bad]} at {bad}")
    if t_radar.size > 1 and np.any(np.diff(t_radar) < 0):
        bad = int(np.nonzero(np.diff(t_radar) < 0)[0][0])
        raise ValueError(
            "radar_timestamps: expected non-decreasing stamps, found "
            f"{t_radar[bad]!r} then {t_radar[bad + 1]!r} at index {bad + 1}"
        )
    return t_radar


def _check_radar(radar_timestamps, radar_velocity, radar_covariance, radar_valid, t_imu):
    """The radar checks of `make_filter_inputs`: (stamps clamped into the IMU span, velocity,
    covariance, valid); frames outside the span are invalid, unusable ones logged."""
    t_radar = _check_radar_stamps(radar_timestamps)
    n = t_radar.size
    vel = _as_float_array("radar_velocity", radar_velocity, (3,), n)
    if radar_covariance is None:
        cov = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    else:
        cov = _as_float_array("radar_covariance", radar_covariance, (3, 3), n)
    valid_radar = _mask("radar_valid", radar_valid, n)
    outside = (t_radar < t_imu[0]) | (t_radar > t_imu[-1])
    if np.any(outside):
        logger.warning(
            "radar: %d of %d frames lie outside the IMU span [%.6f, %.6f]; marked invalid",
            int(np.sum(outside)),
            n,
            t_imu[0],
            t_imu[-1],
        )
    valid_radar &= ~outside
    t_radar_in = np.clip(t_radar, t_imu[0], t_imu[-1])
    _log_unusable_measurements(vel, cov, valid_radar, radar_covariance is not None)
    return t_radar_in, vel, cov, valid_radar


def _log_schedule(sched: _Schedule, t_radar: np.ndarray, padded_to_longest: bool) -> None:
    """Log a radar dropout (a warning) and a schedule with more than twice as many slots as
    steps (debug)."""
    between = sched.radar_interval_steps[1 : t_radar.size]  # interval j ends at frame j
    if between.size > 2 and between.max() > 4 * max(float(np.median(between)), 1.0):
        j = int(np.argmax(between))
        logger.warning(
            "radar: the longest interval between frames (ending at frame %d) holds %d IMU "
            "steps (%.3f s), %.0fx the median: a radar dropout, across which the filter "
            "propagates on the IMU alone",
            j + 1,
            int(between[j]),
            t_radar[j + 1] - t_radar[j],
            between[j] / max(float(np.median(between)), 1.0),
        )
    slots = sched.slot_dt.size
    if slots > 2 * sched.steps:  # the filter's cost, not the data: for developers, at debug
        logger.debug(
            "step schedule: %d intervals x %d slots = %d slots for %d steps (%.1fx); the filter "
            "runs every slot, padded or not%s",
            sched.slot_dt.shape[0],
            sched.slot_dt.shape[1],
            slots,
            sched.steps,
            slots / sched.steps,
            " (steps_per_interval pads every radar interval to the longest; leave it out to "
            "split the long ones into chunks)"
            if padded_to_longest
            else "",
        )


def _step_schedule(sched: _Schedule, f) -> StepSchedule:
    def i32(x):
        return jnp.asarray(x, dtype=jnp.int32)

    return StepSchedule(
        slot_imu_index=i32(sched.slot_imu_index),
        slot_imu_weight=f(sched.slot_imu_weight),
        slot_dt=f(sched.slot_dt),
        imu_slot=i32(sched.imu_slot),
        radar_imu_index=i32(sched.radar_imu_index),
        radar_imu_weight=f(sched.radar_imu_weight),
        interval_frame=i32(sched.interval_frame),
        frame_interval=i32(sched.frame_interval),
    )


def make_filter_inputs(
    imu_timestamps,
    gyro,
    accel,
    radar_timestamps,
    radar_velocity,
    radar_covariance=None,
    radar_valid=None,
    *,
    imu_valid=None,
    steps_per_interval: int | None = None,
    chunk_steps: int | None = None,
    max_imu_gap: float = MAX_IMU_GAP,
    dtype=None,
) -> FilterInputs:
    """Validate the streams and build `FilterInputs` with its step schedule.

    Args:
        imu_timestamps: (M,) s (absolute or relative), strictly increasing, M >= 2.
        gyro: (M, 3) rad/s in the IMU frame.
        accel: (M, 3) m/s^2 (specific force) in the IMU frame.
        radar_timestamps: (N,) s on the same clock, non-decreasing (N may be 0).
        radar_velocity: (N, 3) m/s, measured radar velocity in the radar frame; NaN rows are
            allowed and skipped by the filter.
        radar_covariance: (N, 3, 3) (m/s)^2 or None (identity).
        radar_valid: (N,) bool or None (all True).
        imu_valid: (M,) bool or None. Samples that are invalid or not finite hold the previous
            valid sample (zero-order hold; logged). The first sample must be valid.
        steps_per_interval: K, without chunks: every radar interval is one interval of exactly
            this many steps (J = N + 1; sequences with the same N then share one shape). Raises
            if a radar interval needs more. At most one of it and `chunk_steps`.
        chunk_steps: K, with chunks: radar intervals longer than K steps are split into
            chunks of at most K (see `StepSchedule`). Default (neither given): chunks, with the
            K that minimises the modelled cost (`INTERVAL_COST_STEPS`), on a regular schedule
            the longest regular radar interval.
        max_imu_gap: longest gap between IMU stamps (s) to bridge (see `MAX_IMU_GAP`); a
            longer one raises. Split the sequence at such a gap (one filter run per part,
            re-initialised), or pass `numpy.inf` to bridge it at the risk of divergence.
        dtype: float dtype of the arrays (default: JAX's default float, float32 unless x64).

    Returns:
        FilterInputs. Radar frames outside [first, last] IMU stamp are marked invalid (logged).

    Logged, not refused (docs/design.md §11): invalid or non-finite IMU rows (held), IMU gaps longer
    than 10x the median step up to `max_imu_gap` (propagated across), radar
    frames outside the IMU span (invalid), non-finite radar velocities (skipped by the filter),
    covariances that are not symmetric positive definite, a radar dropout (an interval between
    two frames more than 4x the median one: the filter propagates on the IMU alone across it;
    with chunks it costs no more than its steps), and, at debug level, a schedule with more than
    twice as many slots (J x K) as steps (the filter's cost grows with the slots; with chunks
    this takes many duplicated radar stamps, without them one long radar interval).

    Raises:
        ValueError: wrong shapes, non-monotonic stamps, too few IMU samples, a first IMU
            sample that is not finite, an IMU gap longer than `max_imu_gap`, both
            `steps_per_interval` and `chunk_steps`, or either not a positive integer
            (`steps_per_interval` also when a radar interval needs more steps).
    """
    dtype = default_float() if dtype is None else jnp.dtype(dtype)
    t_imu, gyro, accel, valid_imu = _check_imu(imu_timestamps, gyro, accel, imu_valid, max_imu_gap)
    t_radar, vel, cov, valid_radar = _check_radar(
        radar_timestamps, radar_velocity, radar_covariance, radar_valid, t_imu
    )
    sched = _build_schedule(t_imu, t_radar, steps_per_interval, chunk_steps)
    _log_schedule(sched, t_radar, steps_per_interval is not None)
    t0 = t_imu[0]

    def f(x):
        return jnp.asarray(x, dtype=dtype)

    return FilterInputs(
        imu_timestamps=f(t_imu - t0),
        gyro=f(gyro),
        accel=f(accel),
        imu_valid=jnp.asarray(valid_imu),
        radar_timestamps=f(t_radar - t0),
        radar_velocity=f(vel),
        radar_covariance=f(cov),
        radar_valid=jnp.asarray(valid_radar),
        schedule=_step_schedule(sched, f),
    )


def _log_unusable_measurements(
    vel: np.ndarray, cov: np.ndarray, valid: np.ndarray, cov_given: bool
) -> None:
    """Log radar frames the filter will skip or should not trust (it masks them itself)."""
    n = valid.size
    bad_vel = valid & ~np.all(np.isfinite(vel), axis=1)
    if np.any(bad_vel):
        logger.warning(
            "radar: %d of %d frames have a non-finite velocity (first: frame %d); skipped",
            int(bad_vel.sum()),
            n,
            int(np.flatnonzero(bad_vel)[0]),
        )
    if not cov_given or n == 0:
        return
    finite = np.all(np.isfinite(cov), axis=(1, 2))
    sym = np.where(finite[:, None, None], 0.5 * (cov + np.swapaxes(cov, 1, 2)), np.eye(3))
    asym = finite & ~np.all(np.isclose(cov, np.swapaxes(cov, 1, 2), rtol=1e-6, atol=0.0), (1, 2))
    pd = np.linalg.eigvalsh(sym)[:, 0] > 0
    bad_cov = valid & (~finite | asym | ~pd)
    if np.any(bad_cov):
        logger.warning(
            "radar: %d of %d frames have a covariance that is not finite, symmetric and positive "
            "definite (first: frame %d); where the filter uses it, a non-finite one invalidates "
            "the frame, otherwise its symmetric part is used and the frame is skipped only if "
            "the innovation covariance S is not positive definite",
            int(bad_cov.sum()),
            n,
            int(np.flatnonzero(bad_cov)[0]),
        )


def _pad_rows(x: np.ndarray, length: int, fill) -> np.ndarray:
    pad = length - x.shape[0]
    if pad == 0:
        return x
    block = np.broadcast_to(np.asarray(fill, dtype=x.dtype), (pad,) + x.shape[1:])
    return np.concatenate([x, block], axis=0)


def stack_filter_inputs(inputs: list[FilterInputs]) -> FilterInputs:
    """Pad several sequences to common shapes and stack them on a new leading axis (for vmap).

    The common shapes are the largest M, N, J and K of the sequences. Padded IMU samples repeat
    the last sample and are marked `imu_valid = False`; their state is the sequence's final
    state. Padded radar frames are invalid and map to the last interval (which closes with no
    frame), so they too report the final state; padded intervals have `dt = 0` slots and no
    frame, so they are exact identities.
    """
    if not inputs:
        raise ValueError("inputs: expected at least one FilterInputs, found an empty list")
    for i, x in enumerate(inputs):
        if x.imu_timestamps.ndim != 1:
            raise ValueError(
                f"inputs[{i}]: expected one unbatched sequence, found imu_timestamps of shape "
                f"{x.imu_timestamps.shape}"
            )
    m_max = max(x.num_imu for x in inputs)
    n_max = max(x.num_radar for x in inputs)
    j_max = max(x.schedule.slot_dt.shape[0] for x in inputs)
    k_max = max(x.schedule.slot_dt.shape[1] for x in inputs)
    out = []
    for x in inputs:
        x = [np.asarray(a) for a in x[:8]] + [[np.asarray(a) for a in x.schedule]]
        t_imu, gyro, accel, imu_valid, t_radar, vel, cov, radar_valid, sched = x
        slot_idx, slot_w, slot_dt, imu_slot, r_idx, r_w, interval_frame, frame_interval = sched
        j_n, k = slot_dt.shape
        # Re-index flat slots for the new K, then pad slots and intervals with dt = 0.
        j, kk = np.divmod(np.maximum(imu_slot.astype(np.int64) - 1, 0), k)
        imu_slot = np.where(imu_slot > 0, 1 + j * k_max + kk, 0)
        final_flat = j_max * k_max  # the last slot: the final state (padding is identity)
        imu_slot = _pad_rows(imu_slot, m_max, final_flat).astype(np.int32)
        pad = ((0, j_max - j_n), (0, k_max - k))
        slot_idx, slot_w, slot_dt = (np.pad(a, pad) for a in (slot_idx, slot_w, slot_dt))
        out.append(
            FilterInputs(
                imu_timestamps=_pad_rows(t_imu, m_max, t_imu[-1]),
                gyro=_pad_rows(gyro, m_max, gyro[-1]),
                accel=_pad_rows(accel, m_max, accel[-1]),
                imu_valid=_pad_rows(imu_valid, m_max, False),
                radar_timestamps=_pad_rows(t_radar, n_max, t_imu[-1]),
                radar_velocity=_pad_rows(vel, n_max, 0.0),
                radar_covariance=_pad_rows(cov, n_max, np.eye(3, dtype=cov.dtype)),
                radar_valid=_pad_rows(radar_valid, n_max, False),
                schedule=StepSchedule(
                    slot_imu_index=slot_idx.astype(np.int32),
                    slot_imu_weight=slot_w,
                    slot_dt=slot_dt,
                    imu_slot=imu_slot,
                    radar_imu_index=_pad_rows(r_idx, n_max, 0).astype(np.int32),
                    radar_imu_weight=_pad_rows(r_w, n_max, 0.0),
                    interval_frame=_pad_rows(interval_frame, j_max, -1).astype(np.int32),
                    frame_interval=_pad_rows(frame_interval, n_max, j_max - 1).astype(np.int32),
                ),
            )
        )
    return jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *out)
