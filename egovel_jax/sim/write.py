"""Simulated sequences on disk, in the real Coloradar layout (docs/design.md §3, §9).

`simulate_sequence("longboard_run2")` writes `data/sim/longboard_run2/` through
`egovel_jax.coloradar.write_sequence` (atomically: an interrupted run leaves nothing that reads as
complete) and `data/sim/calib/` once for the whole set, from a `generate.SequenceSimulator`. An
existing folder made with the same parameters is reused (`with_new_defaults`: a config field
added since it was written reads as its default).

`sim_truth.npz` (not part of the Coloradar layout; its presence marks a folder as simulated):
- `radar_timestamps` (N,): the written stamps; `radar_true_timestamps` (N,): when the frames
  were taken (equal unless `stamp_offset`), `radar_stamp_offset` the difference;
- `radar_velocity` (N, 3): the cascade origin's velocity in the cascade frame when each frame
  was taken (the network's target, exact; the simulated cascade, `T_base_cascade_true`);
  `radar_angular_velocity` (N, 3) (cascade frame), `radar_position` (N, 3),
  `radar_quaternion_xyzw` (N, 4) (world <- cascade), at the same times;
- `imu_timestamps` (M,), `imu_position` (M, 3), `imu_velocity` (M, 3) (IMU origin, world frame),
  `imu_quaternion_xyzw` (M, 4) (q_world_imu), `accel_bias`, `gyro_bias` (M, 3),
  `true_specific_force`, `true_angular_rate` (M, 3), `vibration_accel`, `vibration_gyro` (M, 3);
- `gt_timestamps` (K,), `gt_position_true` (K, 3), `gt_quaternion_true_xyzw` (K, 4) (the poses
  before the SLAM errors were added);
- `T_base_cascade`, `T_base_imu` (4, 4): as written to calib/transforms;
  `T_base_cascade_true`: the simulated one (differs with `extrinsic_error`); `gravity`; the IMU
  noise parameters (`accel_noise_density`, ...); `accel_scale_misalignment`,
  `gyro_scale_misalignment` (3, 3): the S of the sensed (I + S) x;
  `coupling_drift_per_minute` (tx, rx) complex: frame i's leakage is the calib file's times
  `1 + (t_i - t_0) / 60 s * delta` (zeros without `coupling_drift`);
- per frame (`FRAME_STATS`): `num_paths` (also as `total_paths`), `num_moving_paths` (also as
  `moving_paths`: paths on moving objects, their multipath ghosts included), `num_ghost_paths`,
  `num_floor_paths` (the clutter floor, `paths`), and the shares of the received power on them,
  `moving_energy_fraction`, `ghost_energy_fraction`, `floor_energy_fraction`;
- per frame: `clipped_fraction`, the fraction of int16 values saturated by the ADC;
- `metadata`: a JSON string (place, run, seed, duration, flags, simulator and calib versions);
  its `config` holds every `SimConfig` field, among them what docs/design.md §12 varies between sets
  (`imu_grade`, `adc_scale`, `imu_mounting`, `scene_density`).
"""

from __future__ import annotations

import io
import json
import logging
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..coloradar import sim_data_root, write_sequence
from ..coloradar.layout import SIM_TRUTH_FILE
from .calib import CALIB_SEED, ensure_calib
from .config import SimConfig
from .generate import SequenceSimulator, parse_sequence

log = logging.getLogger("egovel_jax.sim")


class _TruthFile(Mapping):
    """`extra_files` for write_sequence: `sim_truth.npz`, built once all frames are generated.

    Frame statistics are only known after the last frame, and the truth file must land in the
    same atomic folder; reading it earlier is an error rather than a file with missing entries.
    """

    def __init__(self, sim: SequenceSimulator, stats: list):
        self.sim, self.stats = sim, stats

    def _blob(self) -> bytes:
        if len(self.stats) != self.sim.num_frames:
            raise RuntimeError(
                f"sim_truth.npz requested after {len(self.stats)} of {self.sim.num_frames} frames"
            )
        buf = io.BytesIO()
        np.savez(buf, **self.sim.truth(self.stats))
        return buf.getvalue()

    def __getitem__(self, key):
        if key != SIM_TRUTH_FILE:
            raise KeyError(key)
        return self._blob()

    def __iter__(self):
        return iter((SIM_TRUTH_FILE,))

    def __len__(self):
        return 1


def read_truth(seq_dir: str | os.PathLike) -> dict:
    """Load `sim_truth.npz` of a simulated sequence (metadata decoded from JSON)."""
    path = Path(seq_dir) / SIM_TRUTH_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no simulator truth (not a simulated sequence?)")
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["metadata"] = json.loads(str(out["metadata"]))
    return out


class SimResult(NamedTuple):
    path: Path
    frames: int
    bytes: int
    seconds: float
    reused: bool


def _folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def simulate_sequence(
    name: str,
    out_root: str | os.PathLike | None = None,
    config: SimConfig | None = None,
    *,
    force: bool = False,
    progress: bool = True,
    calib_seed: int = CALIB_SEED,
    progress_callback=None,
    threads: int | None = None,
) -> SimResult:
    """Write one simulated sequence (and the set's calib/ if absent) under `out_root`.

    Args:
        name: sequence name.
        out_root: default `data/sim` (`$EGOVEL_SIM_DATA`).
        config: what to simulate (default `SimConfig()`).
        force: regenerate even if a matching sequence exists.
        progress: show a tqdm bar over frames.
        progress_callback: called with 1 after each frame (used by the set generator).
        threads: synthesis threads (see `SequenceSimulator`).

    Returns:
        SimResult(path, frames, bytes, seconds, reused).

    Raises:
        FileExistsError: an existing folder made with other parameters (and no `force`), or a
            folder that is not a simulated sequence.
    """
    out_root = Path(out_root) if out_root is not None else sim_data_root()
    config = SimConfig() if config is None else config
    if not config.channel_errors:
        raise ValueError(
            "config.channel_errors=False: frames without the receiver errors would not match "
            "the calib/ written beside them (which always holds them); simulate such frames "
            "in memory with SequenceSimulator instead"
        )
    full, _, _ = parse_sequence(name)
    seq_dir = out_root / full
    start = time.perf_counter()
    sim_meta = None
    if seq_dir.exists() and not force:
        try:
            sim_meta = read_truth(seq_dir)["metadata"]
        except FileNotFoundError:
            raise FileExistsError(
                f"{seq_dir}: exists but has no {SIM_TRUTH_FILE}: not a simulated sequence; "
                f"move it away or pass --force"
            ) from None
    sim = SequenceSimulator(full, config, calib_seed, threads=threads)
    ensure_calib(out_root, sim.calib, force=force)
    if sim_meta is not None:
        want = json.loads(json.dumps(sim.metadata()))
        sim_meta = with_new_defaults(sim_meta)
        if sim_meta == want:
            log.info("%s: reusing the existing simulated sequence", seq_dir)
            return SimResult(seq_dir, sim.num_frames, _folder_bytes(seq_dir), 0.0, True)
        diff = sorted(k for k in want if sim_meta.get(k) != want[k])
        raise FileExistsError(
            f"{seq_dir}: exists but was simulated with other parameters ({', '.join(diff)}); "
            f"pass --force to regenerate it"
        )
    imu, _ = sim.imu()
    gt, _, _ = sim.groundtruth()
    stats: list = []
    frames = sim.frames(stats)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, total=sim.num_frames, desc=full, unit="frame")
    if progress_callback is not None:
        frames = _with_callback(frames, progress_callback)
    write_sequence(
        seq_dir,
        radar_timestamps=sim.t0 + sim.radar_stamps,
        adc_frames=frames,
        imu=imu,
        groundtruth=gt,
        extra_files=_TruthFile(sim, stats),
        overwrite=force,
    )
    return SimResult(
        seq_dir, sim.num_frames, _folder_bytes(seq_dir), time.perf_counter() - start, False
    )


def with_new_defaults(metadata: dict) -> dict:
    """`metadata` of a written sequence with the config keys added since filled in with the
    fields' defaults, at every level (`radar`, `conventions`).

    A `SimConfig` field added later defaults to what the simulator did before it existed, so a
    sequence written before then is what that default makes, and is still reused.
    """
    config = metadata.get("config")
    if not isinstance(config, dict):
        return metadata

    def fill(stored: dict, defaults: dict) -> dict:
        out = dict(stored)
        for key, value in defaults.items():
            if key not in out:
                out[key] = value
            elif isinstance(value, dict) and isinstance(out[key], dict):
                out[key] = fill(out[key], value)
        return out

    defaults = json.loads(json.dumps(SimConfig().flags()))
    return {**metadata, "config": fill(config, defaults)}


def _with_callback(it, cb):
    for x in it:
        yield x
        cb(1)
