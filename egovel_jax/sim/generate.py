"""Simulated Coloradar sequences, written in the real layout (docs/design.md §3, §9).

`SequenceSimulator(name, config)` makes one sequence in memory: its ADC frames, IMU stream,
ground truth and exact truth. Everything is deterministic from
(place, run, seed): the place's world from (place, seed), the run's path, moving objects, sensor
noise and stamps from (place, run, seed).

Sensors and clocks (relative time tau = t - t0; t0 a Unix time per sequence):
- radar frames at 5 Hz from tau = 0, host stamps with 1 ms jitter; each frame is synthesized at
  its stamp (the stamp is the start of the first chirp, docs/design.md §3), or, with
  `SimConfig.stamp_offset`, U(5, 30) ms before it (`radar_times` are when frames are taken,
  `radar_stamps` what is written);
- IMU at 200 Hz over [-1 s, duration + 1 s], 20 us stamp jitter, sampled at its stamps;
- ground-truth base poses at 10 Hz over [-0.5 s, duration + 0.5 s], sampled at the stamps, with
  SLAM-sized errors (5 mm and 0.1 degree white, 1 cm and 0.1 degree slow drift).

Writing a sequence to disk, its `sim_truth.npz` and reuse: `egovel_jax.sim.write`.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..coloradar import Calib, GroundTruth, ImuData, canonical_name
from ..coloradar.layout import PAPER_SPLITS
from ._blas import single_threaded
from .calib import CALIB_SEED, element_patterns, extrinsic_error, simulated_calib
from .config import SimConfig
from .fmcw import METHODS, Receiver, Workspace, element_gains, radar_geometry, synthesize
from .imu import (
    HEEL_STRIKES,
    LONGBOARD_VIBRATION,
    PAVING_JOINT_SPACING,
    PAVING_JOINTS,
    SCALE_MISALIGNMENT,
    ImuNoise,
    ImuTruth,
    heel_strike_times,
    joint_times,
    simulate_imu,
)
from .paths import FramePaths, frame_paths
from .scene import PLACE_CODES, PLACE_MODELS, Scene, build_scene, place_route
from .trajectory import GRAVITY, RIDE, WALK, make_trajectory, smooth_process

log = logging.getLogger("egovel_jax.sim")

# 2: movers met ahead, ground bounce, clutter floor, sensor and IMU realism; 3: coupling drift,
# and a flipped Doppler sign read at its own carrier (`Waveform.doppler_frequency_for`). A
# sequence written by an older version is not reused (`simulate_sequence` compares metadata).
SIM_VERSION = "3"

#: The paper's training and test sequences (Table I/II), the default simulated set with the
#: validation runs below.
TRAIN_SEQUENCES = PAPER_SPLITS["train"]
TEST_SEQUENCES = PAPER_SPLITS["test"]
#: One held-out run per training place, for early stopping (the dataset's validation split).
VAL_SEQUENCES = PAPER_SPLITS["val"]

_T0_BASE = 1614470400.0  # 2021-02-28 00:00:00 UTC


def parse_sequence(name: str) -> tuple[str, str, int]:
    """`longboard2` -> ("longboard_run2", "longboard", 2)."""
    full = canonical_name(name)
    place, _, run = full.rpartition("_run")
    return full, place, int(run)


def _stamps(
    t_start: float,
    t_end: float,
    rate: float,
    drift_ppm: float,
    jitter: float,
    rng: np.random.Generator,
    t0: float,
) -> np.ndarray:
    """Relative stamps on a drifting clock with jitter, each exactly t_unix - t0 in float64."""
    n = int(np.floor((t_end - t_start) * rate - 1e-9)) + 1
    tau = t_start + np.arange(n) / rate * (1.0 + drift_ppm * 1e-6)
    if jitter > 0:
        tau = tau + rng.normal(0.0, jitter, n)
    # Snap to what a Unix-seconds float64 file holds, so truth is evaluated at the written time.
    return (t0 + tau) - t0


class SequenceSimulator:
    """One simulated sequence: its world, motion, sensors and stamps.

    Build it once; `adc_frame(i)`, `imu()`, `groundtruth()` and `truth()` are then deterministic
    and independent of call order (each draws from its own seeded stream).

    Args:
        name: sequence name (`longboard2`, `outdoors_run0`, ...).
        config: what to simulate.
        calib_seed: the set's calibration seed.
        threads: threads for the frame synthesis (default: up to 2, the cores of the target
            machine); BLAS runs single-threaded inside them. The result does not depend on it.
        synthesis: `fmcw.synthesize`'s method, "exact" (matrix product) or "nufft" (finufft);
            None: `fmcw.DEFAULT_METHOD`.

    Raises:
        UnknownSequenceError: not a Coloradar sequence name.
        ValueError: a non-positive duration.
    """

    def __init__(
        self,
        name: str,
        config: SimConfig | None = None,
        calib_seed: int = CALIB_SEED,
        threads: int | None = None,
        synthesis: str | None = None,
    ):
        config = SimConfig() if config is None else config
        if synthesis is not None and synthesis not in METHODS:
            raise ValueError(f"synthesis: expected one of {METHODS}, found {synthesis!r}")
        self.synthesis = synthesis
        if not config.duration > 0:
            raise ValueError(f"duration: expected > 0 s, found {config.duration}")
        self.name, self.place, self.run = parse_sequence(name)
        self.config = config
        self.calib_seed = calib_seed
        self.calib, receiver_model = simulated_calib(
            calib_seed,
            config.radar,
            imu_mounting=config.imu_mounting,
            adc_scale=config.adc_scale,
        )
        self.geom = radar_geometry(self.calib)
        self.receiver = Receiver(
            receiver_model,
            channel_errors=config.channel_errors,
            thermal_noise=config.thermal_noise,
            iq_order=config.conventions.iq_order,
        )
        self._workspace: Workspace | None = None
        self.threads = int(threads) if threads is not None else min(2, os.cpu_count() or 1)
        self.code = PLACE_CODES[self.place]
        self.t0 = _T0_BASE + 86400.0 * self.code + 3600.0 * (8 + self.run) + 0.25
        T_bc = self.calib.T_base_cascade
        T_bi = self.calib.T_base_imu
        # The simulated rig: the written cascade pose, unless it is wrong (extrinsic_error).
        self.R_base_cascade, self.p_base_cascade = T_bc.rotation, np.asarray(T_bc.translation)
        if config.extrinsic_error:
            R_d, dp = extrinsic_error(calib_seed)
            self.R_base_cascade = self.R_base_cascade @ R_d
            self.p_base_cascade = self.p_base_cascade + dp
        self.R_base_imu, self.p_base_imu = T_bi.rotation, np.asarray(T_bi.translation)
        self.patterns = element_patterns(calib_seed) if config.element_patterns else None
        # Coupling drift: per channel, the leakage's relative change per minute of recording
        # (the calib file holds it at the first frame).
        self.coupling_drift = (
            coupling_drift_rates(self._rng(12), *receiver_model.coupling.shape[:2])
            if config.coupling_drift and config.channel_errors
            else None
        )

        seed = config.seed
        d = config.duration
        model = PLACE_MODELS[self.place]
        profile = RIDE if model.motion == "ride" else WALK
        if not (np.isfinite(config.speed_scale) and config.speed_scale > 0):
            raise ValueError(
                f"speed_scale: expected a finite value > 0, found {config.speed_scale}"
            )
        lo, hi = profile.speed_range  # x 1.0 is exact: the default's speeds are unchanged
        profile = profile._replace(speed_range=(lo * config.speed_scale, hi * config.speed_scale))
        self.route = place_route(self.place, seed)
        rng_run = self._rng(1)
        t_start, t_end = -1.5, d + 1.5
        needed = profile.speed_range[1] * (t_end - t_start) + 5.0
        direction = 1 if self.run % 2 == 0 else -1
        frac = ((self.run + 1) * 0.6180339887498949) % 1.0
        if self.route.closed:
            s_start = frac * self.route.length
        else:
            margin = 30.0
            lo = margin + (needed if direction < 0 else 0.0)
            hi = self.route.length - margin - (needed if direction > 0 else 0.0)
            if hi <= lo:
                raise ValueError(
                    f"duration {d} s is too long for the {self.place} route "
                    f"({self.route.length:.0f} m at up to {profile.speed_range[1]} m/s)"
                )
            s_start = lo + frac * (hi - lo)
        self.trajectory, s_design = make_trajectory(
            self.route, profile, rng_run, t_start, t_end, s_start, direction
        )
        self._t_design = np.linspace(t_start, t_end, s_design.size)
        self._s_design = s_design

        rng_stamps = self._rng(2)
        jit = config.stamp_jitter
        # Written radar stamps; the frames are taken `radar_latency` earlier (stamp_offset).
        self.radar_stamps = _stamps(
            0.0, d, config.radar_rate, 20.0, 1e-3 if jit else 0.0, rng_stamps, self.t0
        )
        self.radar_latency = (
            float(self._rng(9).uniform(0.005, 0.030)) if config.stamp_offset else 0.0
        )
        self.radar_times = self.radar_stamps - self.radar_latency
        self.imu_times = _stamps(
            -1.0, d + 1.0, config.imu_rate, -15.0, 2e-5 if jit else 0.0, rng_stamps, self.t0
        )
        self.gt_times = _stamps(
            -0.5, d + 0.5, config.gt_rate, 5.0, 5e-4 if jit else 0.0, rng_stamps, self.t0
        )

        self.scene: Scene = build_scene(
            self.place,
            seed,
            self.route,
            float(s_design.min()),
            float(s_design.max()),
            self._rng(3),
            d,
            moving=config.moving_objects,
            density=config.scene_density,
            platform=(self._t_design, self._s_design),
        )
        extra = dict(LONGBOARD_VIBRATION) if self.place == "longboard" else {}
        if config.imu_scale_misalignment:
            extra |= SCALE_MISALIGNMENT.get(config.imu_grade, {})  # (unknown: grade raises)
        if config.imu_impulses:
            extra |= PAVING_JOINTS if model.motion == "ride" else HEEL_STRIKES
        graded = ImuNoise.grade(config.imu_grade, **extra)
        self.imu_noise = graded if config.imu_noise else ImuNoise.off()

    # -----------------------------------------------------------------------------------------

    def _rng(self, stream: int, *more: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, self.code, self.run, stream, *more])

    @property
    def num_frames(self) -> int:
        return self.radar_times.size

    @staticmethod
    def frame_count(config: SimConfig) -> int:
        """Frames a sequence of this config has (stamps 0, 1/rate, ... below the duration)."""
        return int(np.floor(config.duration * config.radar_rate - 1e-9)) + 1

    def radar_kinematics(self, times: np.ndarray):
        """SensorKinematics of the cascade at relative times."""
        return self.trajectory.sensor(times, self.R_base_cascade, self.p_base_cascade)

    def frame_paths(self, i: int) -> FramePaths:
        """The propagation paths of frame i."""
        if not 0 <= i < self.num_frames:
            raise IndexError(f"{self.name}: frame {i} outside 0..{self.num_frames - 1}")
        slots = self.radar_times[i] + self.geom.slot_offsets
        kin = self.radar_kinematics(slots)
        mid = slots.size // 2
        arc = float(np.interp(slots[mid], self._t_design, self._s_design))
        return frame_paths(
            self.scene,
            self.geom,
            self.config.radar,
            kin.position,
            kin.R_world_sensor[mid],
            slots,
            arc,
            multipath=self.config.multipath,
            clutter_floor=self.config.clutter_floor,
        )

    def element_gain(self, fp: FramePaths):
        """The frame's per-element gains (`fmcw.element_gains`), None when both are off."""
        return element_gains(
            self.geom,
            fp.path_length,
            fp.u_tx,
            fp.u_rx,
            self.patterns,
            self.config.near_field,
            self.config.conventions,
        )

    def adc_frame(self, i: int, paths: FramePaths | None = None) -> np.ndarray:
        """Frame i as written: int16 (tx, rx, chirp, sample, 2)."""
        fp = self.frame_paths(i) if paths is None else paths
        if self._workspace is None:
            self._workspace = Workspace(self.geom, self.config.radar.max_paths)
        with single_threaded():
            x = synthesize(
                self.geom,
                fp.path_length,
                fp.amplitude,
                fp.u_tx,
                fp.u_rx,
                self._workspace,
                threads=self.threads,
                conventions=self.config.conventions,
                element_gain=self.element_gain(fp),
                method=self.synthesis,
            )
            if self.config.adc_scale != 1.0:  # the gain ahead of the ADC (noise: the receiver)
                np.multiply(x, np.float32(self.config.adc_scale), out=x)
            # One noise stream per (frame, TX): frames and threads can run in any order.
            return self.receiver(
                x, lambda m: self._rng(7, i, m), threads=self.threads,
                coupling_gain=self.coupling_gain(i),
            )  # fmt: skip

    def coupling_gain(self, i: int) -> np.ndarray | None:
        """(tx, rx) complex leakage of frame i relative to the calib file's (coupling drift):
        `1 + (t_i - t_0) / 60 s * delta`, `delta` from `coupling_drift_rates`; None without it."""
        if self.coupling_drift is None:
            return None
        minutes = (self.radar_times[i] - self.radar_times[0]) / 60.0
        return 1.0 + minutes * self.coupling_drift

    def adc_frame_complex(self, i: int, paths: FramePaths | None = None) -> np.ndarray:
        """Frame i before the receiver: complex64 (tx, rx, chirp, sample), calibrated domain."""
        fp = self.frame_paths(i) if paths is None else paths
        return np.ascontiguousarray(
            synthesize(
                self.geom,
                fp.path_length,
                fp.amplitude,
                fp.u_tx,
                fp.u_rx,
                conventions=self.config.conventions,
                element_gain=self.element_gain(fp),
                method=self.synthesis,
            )
        )

    def frames(self, stats: list | None = None) -> Iterator[np.ndarray]:
        """All frames in order; per-frame path statistics are appended to `stats`."""
        for i in range(self.num_frames):
            fp = self.frame_paths(i)
            frame = self.adc_frame(i, fp)
            if stats is not None:
                stats.append(frame_stats(fp))
                stats[-1]["clipped_fraction"] = clipped_fraction(frame)
            yield frame

    def impulse_times(self) -> np.ndarray:
        """When the IMU's impulses happen: heel strikes on a walk, paving joints on a ride."""
        t0, t1 = float(self.imu_times[0]), float(self.imu_times[-1])
        if PLACE_MODELS[self.place].motion == "ride":
            t = joint_times(self._t_design, self._s_design, PAVING_JOINT_SPACING)
            return t[(t >= t0) & (t <= t1)]
        return heel_strike_times(self.trajectory, t0, t1)

    def imu(self) -> tuple[ImuData, ImuTruth]:
        accel, gyro, truth = simulate_imu(
            self.trajectory,
            self.imu_times,
            self.R_base_imu,
            self.p_base_imu,
            self.imu_noise,
            self._rng(4),
            self.impulse_times() if self.imu_noise.impulse_accel > 0 else None,
        )
        return ImuData(self.t0 + self.imu_times, accel, gyro), truth

    def groundtruth(self) -> tuple[GroundTruth, np.ndarray, np.ndarray]:
        """Written poses (with SLAM errors if on), and the true positions and quaternions."""
        kin = self.trajectory.evaluate(self.gt_times)
        q_true = Rotation.from_matrix(kin.R_world_base).as_quat()
        pos = kin.position.copy()
        rot = Rotation.from_matrix(kin.R_world_base)
        if self.config.gt_noise:
            rng = self._rng(5)
            t = self.gt_times
            drift_p = np.stack([smooth_process(rng, t, 20.0) for _ in range(3)], 1) * 0.01
            drift_r = np.stack([smooth_process(rng, t, 20.0) for _ in range(3)], 1)
            drift_r *= np.deg2rad(0.1)
            pos = pos + drift_p + rng.normal(0.0, 0.005, pos.shape)
            dtheta = drift_r + rng.normal(0.0, np.deg2rad(0.1), pos.shape)
            rot = rot * Rotation.from_rotvec(dtheta)
        q = rot.as_quat()
        q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)  # a continuous, w >= 0 sign convention
        q_true = q_true * np.where(q_true[:, 3:4] < 0, -1.0, 1.0)
        return GroundTruth(self.t0 + self.gt_times, pos, q), kin.position, q_true

    def truth(self, frame_stats: list[dict] | None = None) -> dict[str, np.ndarray]:
        """The arrays of `sim_truth.npz` (module docstring)."""
        rk = self.radar_kinematics(self.radar_times)
        _, it = self.imu()
        _, gt_p, gt_q = self.groundtruth()
        out = {
            "radar_timestamps": self.t0 + self.radar_stamps,
            "radar_true_timestamps": self.t0 + self.radar_times,
            "radar_stamp_offset": np.float64(self.radar_latency),
            "radar_velocity": rk.velocity_sensor,
            "radar_angular_velocity": rk.omega_sensor,
            "radar_position": rk.position,
            "radar_quaternion_xyzw": Rotation.from_matrix(rk.R_world_sensor).as_quat(),
            "imu_timestamps": self.t0 + self.imu_times,
            "imu_position": it.kinematics.position,
            "imu_velocity": it.kinematics.velocity,
            "imu_quaternion_xyzw": Rotation.from_matrix(it.kinematics.R_world_sensor).as_quat(),
            "accel_bias": it.accel_bias,
            "gyro_bias": it.gyro_bias,
            "true_specific_force": it.specific_force,
            "true_angular_rate": it.angular_rate,
            "vibration_accel": it.vibration_accel,
            "vibration_gyro": it.vibration_gyro,
            "gt_timestamps": self.t0 + self.gt_times,
            "gt_position_true": gt_p,
            "gt_quaternion_true_xyzw": gt_q,
            "T_base_cascade": self.calib.T_base_cascade.matrix(),
            "T_base_cascade_true": _matrix(self.R_base_cascade, self.p_base_cascade),
            "T_base_imu": self.calib.T_base_imu.matrix(),
            "accel_scale_misalignment": it.accel_scale_misalignment,
            "gyro_scale_misalignment": it.gyro_scale_misalignment,
            "gravity": np.float64(GRAVITY),
            # (tx, rx) per minute; zeros without the drift (coupling_gain is then 1).
            "coupling_drift_per_minute": (
                np.zeros(self.receiver.model.coupling.shape[:2], np.complex128)
                if self.coupling_drift is None
                else self.coupling_drift
            ),
        }
        for k, v in self.imu_noise._asdict().items():
            out[k] = np.asarray(v, np.float64)
        if frame_stats is not None:
            for key in FRAME_STATS:
                out[key] = np.array([s.get(key, np.nan) for s in frame_stats])
            # The names the per-frame truth is asked for by (the same counts as num_*).
            out["moving_paths"] = out["num_moving_paths"]
            out["total_paths"] = out["num_paths"]
        out["metadata"] = np.array(json.dumps(self.metadata()))
        return out

    def metadata(self) -> dict:
        return {
            "format": "egovel_jax.sim truth",
            "sim_version": SIM_VERSION,
            "sequence": self.name,
            "place": self.place,
            "run": self.run,
            "seed": self.config.seed,
            "duration": self.config.duration,
            "calib_seed": self.calib_seed,
            "config": self.config.flags(),
            "t0": self.t0,
        }


def _matrix(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def clipped_fraction(frame: np.ndarray) -> float:
    """Fraction of the int16 I and Q values at the rails (saturated by the ADC)."""
    hits = np.count_nonzero(frame == np.int16(32767)) + np.count_nonzero(frame == np.int16(-32768))
    return hits / frame.size


#: Per-frame statistics in `sim_truth.npz` (module docstring), in this order.
FRAME_STATS = (
    "num_paths",
    "num_moving_paths",
    "num_ghost_paths",
    "num_floor_paths",
    "moving_energy_fraction",
    "ghost_energy_fraction",
    "floor_energy_fraction",
    "clipped_fraction",
)


#: Coupling drift, rms per channel and minute: 2 % of the leakage (1.1 degrees in phase). The
#: board's TX-to-RX leakage moves with temperature; the release measured it once per board.
COUPLING_DRIFT_PER_MINUTE = 0.02


def coupling_drift_rates(
    rng: np.random.Generator, num_tx: int, num_rx: int, rms: float = COUPLING_DRIFT_PER_MINUTE
) -> np.ndarray:
    """(tx, rx) complex drift rates per minute, circular normal with E|delta|^2 = rms^2."""
    return (rms / np.sqrt(2.0)) * (
        rng.standard_normal((num_tx, num_rx)) + 1j * rng.standard_normal((num_tx, num_rx))
    )


def frame_stats(fp: FramePaths) -> dict:
    """The per-frame path statistics of `sim_truth.npz` for one frame's paths (all but
    `clipped_fraction`, which needs the ADC frame): counts, and shares of the received power
    sum |a_k|^2 on moving objects, multipath ghosts and the clutter floor."""
    e = np.abs(fp.amplitude) ** 2
    tot = max(float(e.sum()), 1e-30)
    return {
        "num_paths": fp.num_paths,
        "num_moving_paths": int(fp.moving.sum()),
        "num_ghost_paths": int(fp.ghost.sum()),
        "num_floor_paths": int(fp.floor.sum()),
        "moving_energy_fraction": float(e[fp.moving].sum()) / tot,
        "ghost_energy_fraction": float(e[fp.ghost].sum()) / tot,
        "floor_energy_fraction": float(e[fp.floor].sum()) / tot,
    }


class ImuOnlySequence(NamedTuple):
    """What the fusion needs of a sequence, without its radar frames (`imu_only_sequence`)."""

    name: str
    calib: Calib
    imu: ImuData
    radar_timestamps: np.ndarray
    path: Path
    groundtruth: GroundTruth


def imu_only_sequence(sequence: str, config: SimConfig) -> tuple[ImuOnlySequence, np.ndarray]:
    """A simulated sequence's calib, IMU, radar stamps and poses, and its radar-frame velocity
    truth (N, 3) at the radar stamps, without synthesising a radar frame.

    For fusion experiments with velocity sources made from that truth (`fusion.run_methods`
    takes it where it takes an opened sequence): seconds instead of minutes per sequence. The
    path does not exist, so nothing is read from disk.
    """
    sim = SequenceSimulator(sequence, config)
    imu, _ = sim.imu()
    gt, _, _ = sim.groundtruth()
    truth = sim.radar_kinematics(sim.radar_times)
    v_radar = truth.R_world_sensor.transpose(0, 2, 1) @ truth.velocity[..., None]
    seq = ImuOnlySequence(
        sequence, sim.calib, imu, sim.t0 + sim.radar_times, Path("/nonexistent"), gt
    )
    return seq, v_radar[..., 0]
