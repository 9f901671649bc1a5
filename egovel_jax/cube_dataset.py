"""Training sets at the paper's scale: network inputs simulated straight into HDF5.

The paper trains on about 25,000 frames. As ADC files that is 78 GB (3.1 MB a frame); the
network reads only its input cube, so a cube-only set stores that instead: the CPU beam input
(`CubeConfig.cpu()`, 128 x 16 x 64) divided by its frame RMS (the model's own first step,
`nn.complex_ops.frame_normalise`, which is idempotent, so the stored cube is exactly what the
network sees) in float16 pairs, 0.5 MB a frame, 10.5 GB for 20,000 frames.

Each sequence is simulated with its own randomised simulator (`randomised_config`): ADC level,
receiver noise floor and SNR, antenna pattern, scene density, multipath, calibration (coupling
and channel errors), IMU grade and mounting, world and run seed. A network trained on one
simulator's look learns that look; spread over these, it has to learn the radar.

Layout of the file (format "egovel_jax cube dataset", version 1):

    cube            (N, channels, doppler, angle, 2) float16, frame-normalised, (re, im)
    frame_rms       (N,) float32, the RMS divided out (in the cube's raw units)
    velocity        (N, 3) float32, radar-frame velocity at the frame stamp (the simulator's
                    exact value: a cube-only set has no poses to derive it from)
    timestamp       (N,) float64;  sequence_id, frame_index (N,) int32
    splits/<split>  row indices;   norm/velocity_min, norm/velocity_max (training split)
    attrs           format, format_version, complete, cube_config (JSON), sequences (JSON)

Faults: every sequence is simulated into its own part file (`<out>.parts/<k>.h5`, written under
a temporary name and renamed when complete), so a killed build keeps every finished sequence and
a rerun simulates only the missing ones; the final file is assembled under a temporary name and
renamed, and only then are the parts removed. A stopped build (Ctrl-C, SIGTERM, a worker's
error) terminates its worker processes at once; the temporary files a killed worker leaves are
removed by the next build.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import signal
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np
from tqdm.auto import tqdm

from .dataset import SPLITS, Batch, DatasetError, NormStats, _prefetched
from .parallel import row_batches
from .radar import CubeConfig, cube_shape, ti_cascade_calib

log = logging.getLogger("egovel_jax.cube_dataset")

FORMAT = "egovel_jax cube dataset"
FORMAT_VERSION = 1
#: The Coloradar runs whose places the training and validation sequences are drawn from; each
#: plan entry uses one with its own world and run seed (never the test runs' seed 0 worlds).
#: Two of the five training places are rides: about 40 % of the frames, the longboard share of
#: the paper's training runs (5 of its 16, and the longest).
TRAIN_RUNS = (
    "outdoors_run1",
    "longboard_run0",
    "edgar_army_run0",
    "longboard_run1",
    "ec_hallways_run0",
)
VAL_RUNS = ("outdoors_run7", "longboard_run7", "edgar_army_run3", "ec_hallways_run2")


class SequencePlan(NamedTuple):
    """One simulated sequence of a cube dataset: its split, Coloradar run name, simulator
    configuration and calibration seed."""

    split: str
    name: str
    config: object  # sim.SimConfig (kept untyped so this module imports without the simulator)
    calib_seed: int


def randomised_config(rng: np.random.Generator, duration: float, seed: int):
    """A `SimConfig` drawn from wide ranges around the default simulator.

    ADC level log-uniform on [0.2, 5] (up to 47x clips; 5x does not), thermal noise 4-16
    counts, reference SNR 32-44 dB, azimuth/elevation pattern exponents 0.5-2 / 1.5-5, static
    scene density 0.4-1.6, multipath on in 80 % of sequences, IMU grade tactical or consumer,
    any of the four IMU mountings, and the platform's speed range scaled log-uniformly by
    0.8-1.3 (walks 0.56-2.2 m/s, rides 2.2-8.1 m/s). The speed scale keeps the test runs' speeds
    (rides up to 6.2 m/s) inside the training support, where the network does not regress
    towards the mean; beyond 6.1 m/s a ride's Doppler aliases twice (+-2.03 m/s unambiguous).
    """
    from .sim import SimConfig
    from .sim.calib import IMU_MOUNTINGS
    from .sim.paths import RadarModel

    radar = RadarModel(
        snr_ref_db=float(rng.uniform(32.0, 44.0)),
        noise_std=float(rng.uniform(4.0, 16.0)),
        pattern_az=float(rng.uniform(0.5, 2.0)),
        pattern_el=float(rng.uniform(1.5, 5.0)),
    )
    return SimConfig(
        duration=float(duration),
        seed=int(seed),
        radar=radar,
        adc_scale=float(np.exp(rng.uniform(np.log(0.2), np.log(5.0)))),
        scene_density=float(rng.uniform(0.4, 1.6)),
        multipath=bool(rng.uniform() < 0.8),
        imu_grade=str(rng.choice(["tactical", "consumer"])),
        imu_mounting=str(rng.choice(sorted(IMU_MOUNTINGS))),
        speed_scale=float(np.exp(rng.uniform(np.log(0.8), np.log(1.3)))),
    )


def training_plan(
    train_frames: int = 20_000,
    val_frames: int = 2_000,
    duration: float = 40.0,
    seed: int = 0,
) -> list[SequencePlan]:
    """Sequences of `duration` s over the training places (round robin), enough for the frame
    counts asked (5 frames a second), each with its own `randomised_config`."""
    from .sim import SequenceSimulator, SimConfig

    if train_frames < 1 or val_frames < 0 or not duration > 0:
        raise ValueError(
            f"train_frames >= 1, val_frames >= 0 and duration > 0 expected, found "
            f"{train_frames}, {val_frames}, {duration}"
        )
    per_sequence = SequenceSimulator.frame_count(SimConfig(duration=duration))
    rng = np.random.default_rng([seed, 2024])
    plan = []
    for split, runs, frames, base in (
        ("train", TRAIN_RUNS, train_frames, 1000),
        ("val", VAL_RUNS, val_frames, 9000),
    ):
        for k in range(-(-frames // per_sequence)):
            world = base + 100 * seed + k
            plan.append(
                SequencePlan(
                    split,
                    runs[k % len(runs)],
                    randomised_config(rng, duration, world),
                    int(rng.integers(1, 2**31)),
                )  # fmt: skip
            )
    return plan


# --- simulation into parts -------------------------------------------------------------------


def _simulate_part(job) -> tuple[int, int]:
    """Worker: simulate one planned sequence into its part file; returns (index, frames)."""
    index, entry, part, cube_config, batch = job
    if part.exists():
        with h5py.File(part, "r") as f:
            if f.attrs.get("complete", False):
                _check_part_cube(part, f, cube_config)
                return index, int(f["velocity"].shape[0])
    from .nn.complex_ops import frame_normalise
    from .radar import make_cube_fn
    from .sim import SequenceSimulator

    sim = SequenceSimulator(entry.name, entry.config, calib_seed=entry.calib_seed, threads=1)
    cube_fn = make_cube_fn(sim.calib, cube_config)
    truth = sim.radar_kinematics(sim.radar_times)
    n = sim.num_frames
    tmp = part.with_name(f".{part.name}.{os.getpid()}.tmp")
    with h5py.File(tmp, "w") as f:
        cubes = None
        rms = np.zeros(n, np.float32)
        for start in range(0, n, batch):
            idx = range(start, min(n, start + batch))
            raw = cube_fn(np.stack([sim.adc_frame(i) for i in idx]))
            normed = np.asarray(frame_normalise(raw))
            rms[idx.start : idx.stop] = np.sqrt(np.mean(np.abs(np.asarray(raw)) ** 2, (1, 2, 3)))
            pairs = np.stack([normed.real, normed.imag], axis=-1)
            pairs = np.clip(pairs, -65000.0, 65000.0).astype(np.float16)  # float16's range
            if cubes is None:
                cubes = f.create_dataset("cube", (n,) + pairs.shape[1:], np.float16,
                                         chunks=(1,) + pairs.shape[1:])  # fmt: skip
            cubes[idx.start : idx.stop] = pairs
        f["frame_rms"] = rms
        f["velocity"] = truth.velocity_sensor.astype(np.float32)
        f["timestamp"] = sim.t0 + sim.radar_times
        f.attrs["config"] = json.dumps(entry.config.flags())
        f.attrs["cube_config"] = json.dumps(dataclasses.asdict(cube_config))
        f.attrs["complete"] = True
    os.replace(tmp, part)
    return index, n


def _check_part_cube(part: Path, f: h5py.File, cube_config: CubeConfig) -> None:
    """A finished part is reused only for the input it holds (parts written before the
    attribute existed hold `CubeConfig.cpu()`'s)."""
    stored = f.attrs.get("cube_config")
    held = CubeConfig.cpu() if stored is None else CubeConfig(**json.loads(stored))
    if held != cube_config:
        raise DatasetError(
            f"{part}: a finished part of another input ({held}); this build makes "
            f"{cube_config}. Build into another --out, or delete {part.parent} to start over"
        )


def _interleaved(jobs: list) -> list:
    """Jobs ordered so that each split's sequences spread evenly through the run (validation
    not all last): a build stopped early holds both splits in proportion."""
    position = {}
    for split in SPLITS:
        mine = [j for j in jobs if j[1].split == split]
        position.update({j[0]: (i + 0.5) / len(mine) for i, j in enumerate(mine)})
    return sorted(jobs, key=lambda j: position[j[0]])


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, under another user
    return True


def _remove_stale_temporaries(parts: Path) -> list[Path]:
    """Delete the `.<part>.<pid>.tmp` files of workers that no longer run (a killed build's):
    a part is only ever written under its worker's PID and renamed when complete."""
    removed = []
    for tmp in parts.glob(".*.tmp"):
        pid = tmp.name.rsplit(".", 2)[-2]
        if not (pid.isdigit() and _process_alive(int(pid))):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def _run_jobs(jobs, workers: int, bar) -> None:
    """Run the jobs, in `workers` spawned processes when > 1.

    A stopped build stops its workers at once: Ctrl-C, a worker's error and SIGTERM (turned
    into SystemExit while the jobs run) terminate the pool, where leaving it would keep
    orphaned simulators running to the end of their sequences. Finished parts are kept.
    """
    if workers <= 1:
        for job in jobs:
            bar.update(_simulate_part(job)[1])
        return
    import multiprocessing as mp

    saved = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    os.environ.update({k: "1" for k in saved})  # each worker one BLAS thread (spawn inherits)
    on_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm) if on_main else None
    pool = mp.get_context("spawn").Pool(workers)
    try:
        for _, frames in pool.imap_unordered(_simulate_part, jobs):  # re-raises worker errors
            bar.update(frames)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
        if on_main:
            signal.signal(signal.SIGTERM, previous)
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)


def _exit_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)


def simulate_cube_dataset(
    out_path: str | os.PathLike,
    plan: Sequence[SequencePlan],
    *,
    cube_config: CubeConfig | None = None,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    batch: int = 8,
) -> Path:
    """Simulate `plan` into a cube-only training file (module docstring).

    Args:
        out_path: the .h5 file to write; its parts go to `<out_path>.parts/`.
        plan: the sequences (`training_plan`).
        cube_config: the network input to store (default `CubeConfig.cpu()`).
        workers: simulator processes (default: the CPU count, at most 2).
        overwrite: replace an existing file.
        progress: a tqdm bar over frames.
        batch: frames per cube-function call.

    Returns:
        The path written.
    """
    out_path = Path(out_path)
    cube_config = CubeConfig.cpu() if cube_config is None else cube_config
    if out_path.exists() and not overwrite:
        raise FileExistsError(f"{out_path}: already exists (pass overwrite=True to rebuild)")
    if not plan or not any(p.split == "train" for p in plan):
        raise ValueError("plan: needs at least one 'train' sequence")
    unknown = {p.split for p in plan} - set(SPLITS)
    if unknown:
        raise ValueError(f"plan: unknown split names {sorted(unknown)}, expected {SPLITS}")
    parts = out_path.with_name(out_path.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    for tmp in _remove_stale_temporaries(parts):
        log.info("%s: removed %s, left by a stopped build", parts, tmp.name)
    _check_free_space(out_path, plan, cube_config)
    jobs = [(k, p, parts / f"{k:05d}.h5", cube_config, batch) for k, p in enumerate(plan)]
    jobs = _interleaved(jobs)
    workers = min(workers or min(2, os.cpu_count() or 1), len(jobs))
    from .sim import SequenceSimulator

    total = sum(SequenceSimulator.frame_count(p.config) for p in plan)
    with tqdm(total=total, desc="simulating cubes", unit="frame", disable=not progress) as bar:
        _run_jobs(jobs, workers, bar)
    _assemble(out_path, plan, [parts / f"{k:05d}.h5" for k in range(len(plan))], cube_config,
              progress)  # fmt: skip
    shutil.rmtree(parts)
    return out_path


def assemble_finished(
    out_path: str | os.PathLike,
    plan: Sequence[SequencePlan],
    *,
    cube_config: CubeConfig | None = None,
    progress: bool = True,
) -> Path:
    """Assemble the sequences of `plan` whose parts are complete into `out_path` (a smaller
    training set from a build that was stopped, or is still running); the parts are kept, so
    the build can go on later."""
    out_path = Path(out_path)
    cube_config = CubeConfig.cpu() if cube_config is None else cube_config
    parts = out_path.with_name(out_path.name + ".parts")
    done = []
    for k, entry in enumerate(plan):
        part = parts / f"{k:05d}.h5"
        if part.exists():
            with h5py.File(part, "r") as f:
                if f.attrs.get("complete", False):
                    done.append((entry, part))
    if not any(entry.split == "train" for entry, _ in done):
        raise DatasetError(f"{parts}: no finished training sequence to assemble")
    _assemble(out_path, [e for e, _ in done], [p for _, p in done], cube_config, progress)
    return out_path


def _check_free_space(out_path: Path, plan, cube_config: CubeConfig) -> None:
    from .sim import SequenceSimulator

    frames = sum(SequenceSimulator.frame_count(p.config) for p in plan)
    # the simulated sensor is the TI cascade: 128 x 16 x 64 cells for the CPU input
    cells = math.prod(cube_shape(ti_cascade_calib(), cube_config))
    need = 2 * frames * cells * 4  # parts + the assembled file, float16 pairs
    free = shutil.disk_usage(out_path.parent if out_path.parent.exists() else Path.cwd()).free
    if need > free:
        raise DatasetError(
            f"{out_path}: {frames} frames need about {need / 1e9:.1f} GB (parts and the final "
            f"file), {free / 1e9:.1f} GB free"
        )


def _assemble(out_path: Path, plan, parts: list[Path], cube_config, progress: bool) -> None:
    counts = []
    for p in parts:
        with h5py.File(p, "r") as f:
            _check_part_cube(p, f, cube_config)
            counts.append(int(f["velocity"].shape[0]))
    offsets = np.concatenate([[0], np.cumsum(counts)])
    tmp = out_path.with_name(f".{out_path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as out:
            out.attrs.update(format=FORMAT, format_version=FORMAT_VERSION, complete=False)
            with h5py.File(parts[0], "r") as f:
                shape = f["cube"].shape[1:]
            cube = out.create_dataset("cube", (offsets[-1],) + shape, np.float16,
                                      chunks=(1,) + shape)  # fmt: skip
            arrays = {k: [] for k in ("frame_rms", "velocity", "timestamp")}
            bar = tqdm(total=int(offsets[-1]), desc="assembling", unit="frame",
                       disable=not progress)  # fmt: skip
            for k, p in enumerate(parts):
                with h5py.File(p, "r") as f:
                    for s in range(0, counts[k], 64):
                        e = min(counts[k], s + 64)
                        cube[offsets[k] + s : offsets[k] + e] = f["cube"][s:e]
                        bar.update(e - s)
                    for key in arrays:
                        arrays[key].append(f[key][()])
            bar.close()
            for key, values in arrays.items():
                out[key] = np.concatenate(values)
            out["sequence_id"] = np.repeat(np.arange(len(parts), dtype=np.int32), counts)
            out["frame_index"] = np.concatenate([np.arange(c, dtype=np.int32) for c in counts])
            for split in SPLITS:
                rows = [np.arange(offsets[k], offsets[k + 1]) for k, p in enumerate(plan)
                        if p.split == split]  # fmt: skip
                out[f"splits/{split}"] = np.concatenate(rows) if rows else np.zeros(0, np.int64)
            train_v = out["velocity"][()][out["splits/train"][()]]
            out["norm/velocity_min"] = train_v.min(axis=0)
            out["norm/velocity_max"] = np.maximum(train_v.max(axis=0), train_v.min(axis=0) + 1)
            out.attrs["cube_config"] = json.dumps(dataclasses.asdict(cube_config))
            out.attrs["sequences"] = json.dumps(
                [
                    {
                        "split": p.split,
                        "name": p.name,
                        "calib_seed": p.calib_seed,
                        "config": p.config.flags(),
                    }
                    for p in plan
                ]  # fmt: skip
            )
            out.attrs["complete"] = True
        os.replace(tmp, out_path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# --- reading ---------------------------------------------------------------------------------


def is_cube_dataset(path: str | os.PathLike) -> bool:
    """Whether `path` is an HDF5 file of this format (False for other files, never raises)."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == FORMAT
    except OSError:
        return False


class CubeDataset:
    """An opened cube dataset: a `BatchSource` for `egovel_jax.train`.

    Attributes:
        path; cube_config: the stored input; cube_shape: (channels, doppler, angle);
        norm: training-split velocity statistics (cube_scale is 1: the cubes are stored
        frame-normalised); velocity, sequence_id, frame_index, split_rows.
    """

    def __init__(self, path: str | os.PathLike, prefetch: int = 2):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"{self.path}: no such cube dataset (build it with `python -m "
                "experiments.simulate_cubes` or `make data`)"
            )
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as e:
            raise DatasetError(f"{self.path}: not a readable HDF5 file ({e})") from None
        f = self._file
        if f.attrs.get("format") != FORMAT or f.attrs.get("format_version") != FORMAT_VERSION \
                or not f.attrs.get("complete", False):  # fmt: skip
            f.close()
            raise DatasetError(
                f"{self.path}: not a complete {FORMAT!r} version {FORMAT_VERSION} file; rebuild it"
            )
        self.cube_config = CubeConfig(**json.loads(f.attrs["cube_config"]))
        self.cube_shape = tuple(int(s) for s in f["cube"].shape[1:4])
        self.velocity = f["velocity"][()]
        self.sequence_id = f["sequence_id"][()]
        self.frame_index = f["frame_index"][()]
        self.split_rows = {s: f[f"splits/{s}"][()] for s in SPLITS}
        self.norm = NormStats(
            np.ones(self.cube_shape[0], np.float32),
            f["norm/velocity_min"][()].astype(np.float32),
            f["norm/velocity_max"][()].astype(np.float32),
        )
        self._prefetch = prefetch

    def num_frames(self, split: str) -> int:
        if split not in self.split_rows:
            raise ValueError(f"split: expected one of {SPLITS}, found {split!r}")
        return int(self.split_rows[split].size)

    def cubes(self, rows: np.ndarray) -> np.ndarray:
        """Frame-normalised cubes (B, channels, doppler, angle) complex64 of file rows."""
        rows = np.asarray(rows, np.int64)
        stored = self._file["cube"]
        data = np.empty((rows.size,) + stored.shape[1:], np.float16)
        # One read per frame (one chunk each): h5py's fancy indexing with a list of rows builds
        # a point selection and measured 20x slower (1.2 s against 0.055 s for 32 frames).
        for j, r in enumerate(rows.tolist()):
            stored.read_direct(data, np.s_[r], np.s_[j])
        out = np.empty(data.shape[:-1], np.complex64)
        out.real, out.imag = data[..., 0], data[..., 1]
        return out

    def batches(
        self, split: str, batch_size: int, *, shuffle: bool = False, seed: int = 0, epoch: int = 0
    ) -> Iterator[Batch]:
        """Batches of a split, read one batch ahead in a thread; order fixed by (seed, epoch)."""
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, found {batch_size}")
        self.num_frames(split)
        rows = self.split_rows[split]
        if shuffle:
            rows = np.random.default_rng([seed, epoch]).permutation(rows)

        def make(b):
            v = self.norm.normalise_velocity(self.velocity[b]).astype(np.float32)
            return Batch(self.cubes(b), v, b.astype(np.int64))

        yield from _prefetched((make(b) for b in row_batches(rows, batch_size)), self._prefetch)

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
