"""HDF5 frame datasets for CV-RDCNet (docs/design.md §6): build, splits, normalisation, batches.

Storage choice: the raw ADC frames, int16, one frame per chunk, shuffle + lzf. The raw frame is
half the bytes of the paper-size complex64 cube (3.1 MB vs 6.3 MB), lossless, and independent of
the preprocessing config, so a new window or a reduced CPU input needs no rebuild; the cube is
computed by the jit-compiled cube function when batches are made (and cached in memory when the
input is small enough).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import os
import queue
import re
import shutil
import tempfile
import threading
from collections.abc import Iterator, Mapping
from collections.abc import Sequence as SequenceABC
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np
from tqdm.auto import tqdm

from . import coloradar, groundtruth
from .coloradar import layout
from .radar import CubeConfig, make_cube_fn

log = logging.getLogger("egovel_jax.dataset")


class NormStats(NamedTuple):
    """Normalisation statistics, computed on the training split only and stored in the HDF5 file.

    The cube is scaled per range bin, `cube_n = cube / cube_scale[r]` (a symmetric min-max
    normalisation of real and imaginary parts to [-1, 1]; no offset, so the complex structure
    and the phase are kept). The target is min-max normalised per axis,
    `v_n = (v - velocity_min) / (velocity_max - velocity_min)`, so a covariance maps back as
    `Sigma = diag(span) Sigma_n diag(span)` with `span = velocity_max - velocity_min`.
    """

    cube_scale: np.ndarray  # (range_bins,) float32, > 0
    velocity_min: np.ndarray  # (3,) float32, m/s
    velocity_max: np.ndarray  # (3,) float32, m/s

    @property
    def velocity_span(self) -> np.ndarray:
        return self.velocity_max - self.velocity_min

    def normalise_velocity(self, v):
        return (v - self.velocity_min) / self.velocity_span

    def denormalise_velocity(self, v_n):
        return v_n * self.velocity_span + self.velocity_min

    def denormalise_covariance(self, cov_n):
        """Sigma = D Sigma_n D, D = diag(span); works on (..., 3, 3)."""
        span = self.velocity_span
        return cov_n * span[:, None] * span[None, :]


class Batch(NamedTuple):
    """One training batch, already normalised."""

    cube: np.ndarray  # (B, range_bins, doppler_bins, angle_bins) complex64
    velocity: np.ndarray  # (B, 3) float32, normalised radar-frame velocity
    frame_id: np.ndarray  # (B,) int64 row in the HDF5 file


# =============================================================================================
# Writing


FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")

PAPER_SPLITS = layout.PAPER_SPLITS


class DatasetError(ValueError):
    """A dataset file that is incomplete, of another format, or inconsistent; names the file."""


def _config_key(cfg: CubeConfig) -> tuple[str, str]:
    text = json.dumps(dataclasses.asdict(cfg), sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:12], text


def _calib_blob(calib_dir: Path) -> bytes:
    """The calib/ folder as an npz of its files' bytes: the file carries its own calibration."""
    files = {
        str(p.relative_to(calib_dir)): np.frombuffer(p.read_bytes(), np.uint8)
        for p in sorted(calib_dir.rglob("*.txt"))
    }
    buf = io.BytesIO()
    np.savez(buf, **files)
    return buf.getvalue()


def _calib_from_blob(blob: bytes, where: Path) -> coloradar.Calib:
    with tempfile.TemporaryDirectory() as d, np.load(io.BytesIO(blob)) as z:
        for rel in z.files:
            p = Path(d) / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(z[rel].tobytes())
        try:
            return coloradar.read_calib(d)
        except (ValueError, FileNotFoundError) as e:
            raise DatasetError(f"{where}: embedded calib/ is unreadable: {e}") from e


class _StatsAccumulator:
    """Running per-range-bin max |re|, |im| of the cube and per-axis velocity extremes."""

    def __init__(self):
        self.cube_max = None
        self.vmin = np.full(3, np.inf)
        self.vmax = np.full(3, -np.inf)

    def add(self, cube: np.ndarray, velocity: np.ndarray):
        m = np.maximum(np.abs(cube.real), np.abs(cube.imag)).max(axis=(0, 2, 3))
        self.cube_max = m if self.cube_max is None else np.maximum(self.cube_max, m)
        self.vmin = np.minimum(self.vmin, velocity.min(0))
        self.vmax = np.maximum(self.vmax, velocity.max(0))

    def result(self, where) -> NormStats:
        if self.cube_max is None:
            raise DatasetError(f"{where}: no training frames to compute normalisation statistics")
        scale = np.where(self.cube_max > 0, self.cube_max, 1.0).astype(np.float32)
        span = np.maximum(self.vmax - self.vmin, 1e-3)  # a constant axis must not divide by 0
        return NormStats(scale, self.vmin.astype(np.float32), (self.vmin + span).astype(np.float32))


def _write_stats(group: h5py.Group, stats: NormStats, cfg_text: str):
    group.create_dataset("cube_scale", data=stats.cube_scale)
    group.create_dataset("velocity_min", data=stats.velocity_min)
    group.create_dataset("velocity_max", data=stats.velocity_max)
    group.attrs["cube_config"] = cfg_text


def build_dataset(
    out_path: str | os.PathLike,
    splits: Mapping[str, SequenceABC[str | os.PathLike]],
    *,
    cube_configs: SequenceABC[CubeConfig] = (CubeConfig.paper(), CubeConfig.cpu()),
    compression: str | None = "lzf",
    target: str = "auto",
    batch_frames: int = 8,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Build the training HDF5 file from Coloradar-layout sequences.

    Per frame: the raw ADC frame, the ground-truth radar-frame velocity at the frame stamp
    (docs/design.md §5: from the poses and base_to_cascade for real data; the simulator's exact
    velocity
    for simulated data unless `target="poses"`), the stamp and the sequence id. Normalisation
    statistics are computed on the training split only, for each of `cube_configs`. The file is
    written under a temporary name (`.<name>.<pid>.<random>.tmp`, flagged incomplete until the
    last write) and renamed when complete, so an interrupted build leaves nothing that
    `open_dataset` accepts; an exception removes the temporary file, and the next build removes
    one that a killed build left. Before writing, every ADC file used is checked for its size
    and the disk for room (`DatasetError` if the raw frames cannot fit).

    Args:
        out_path: the .h5 file to write.
        splits: split name ("train", "val", "test") -> sequence names or paths.
        cube_configs: the preprocessings whose statistics are stored (others are computed
            when the file is opened with them); the first is the file's default.
        compression: h5py filter for the ADC frames ("lzf", "gzip" or None).
        target: where the velocity target comes from, "auto" | "poses" | "truth" (see
            `target_velocity`); the choice per sequence is stored as `target_source`.
        batch_frames: frames per cube-function call while computing statistics.
        overwrite: replace an existing file.

    Returns:
        The path written.
    """
    out_path = Path(out_path)
    if out_path.exists() and not overwrite:
        raise FileExistsError(f"{out_path}: already exists (pass overwrite=True to rebuild)")
    unknown = set(splits) - set(SPLITS)
    if unknown:
        raise ValueError(f"splits: unknown split names {sorted(unknown)}, expected {SPLITS}")
    if not splits.get("train"):
        raise ValueError("splits: the 'train' split is empty; statistics need training frames")

    entries = [
        (split, coloradar.open_sequence(s)) for split in SPLITS for s in splits.get(split, ())
    ]
    names = [seq.name for _, seq in entries]
    if len(set(names)) != len(names):
        raise ValueError(f"splits: a sequence is listed twice: {names}")
    calib_dirs = {layout.find_calib_dir(seq.path).resolve() for _, seq in entries}
    blobs = {_calib_blob(d) for d in calib_dirs}
    if len(blobs) != 1:
        raise ValueError(
            f"sequences use {len(blobs)} different calib/ folders ({sorted(map(str, calib_dirs))});"
            " one dataset holds one calibration"
        )
    calib = entries[0][1].calib
    frame_shape = coloradar.adc_frame_shape(calib)
    if not cube_configs:
        raise ValueError("cube_configs: expected at least one CubeConfig")

    if target not in TARGETS:
        raise ValueError(f"target: expected one of {TARGETS}, found {target!r}")
    rows = []  # (split, seq_id, frame index, stamp, velocity) after dropping frames without GT
    target_sources = []
    for seq_id, (split, seq) in enumerate(entries):
        v, ok, used = target_velocity(seq, target)
        target_sources.append(used)
        for i in np.flatnonzero(ok):
            rows.append((split, seq_id, int(i), float(seq.radar_timestamps[i]), v[i]))
    n = len(rows)

    for seq_id, (_, seq) in enumerate(entries):
        _check_frame_files(seq, [r[2] for r in rows if r[1] == seq_id])
    cube_fns = [make_cube_fn(calib, c) for c in cube_configs]
    out_path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(out_path)
    _check_free_space(out_path, n * int(np.prod(frame_shape)) * 2, compression)
    # The writer's pid in the name lets a later build tell a killed build's leftover from one
    # that is still running.
    fd, tmp_name = tempfile.mkstemp(
        dir=out_path.parent, prefix=f".{out_path.name}.{os.getpid()}.", suffix=".tmp"
    )
    os.close(fd)
    tmp = Path(tmp_name)
    stats = [_StatsAccumulator() for _ in cube_configs]
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["complete"] = False
            adc = f.create_dataset(
                "adc",
                shape=(n, *frame_shape),
                dtype=np.int16,
                chunks=(1, *frame_shape),
                compression=compression,
                shuffle=compression is not None,
            )
            f.create_dataset(
                "velocity", data=np.array([r[4] for r in rows], np.float32).reshape(n, 3)
            )
            f.create_dataset("timestamp", data=np.array([r[3] for r in rows], np.float64))
            f.create_dataset("sequence_id", data=np.array([r[1] for r in rows], np.int32))
            f.create_dataset("frame_index", data=np.array([r[2] for r in rows], np.int32))
            f.create_dataset("sequence_name", data=np.array(names, dtype=h5py.string_dtype()))
            f.create_dataset(
                "sequence_source",
                data=np.array([s.source for _, s in entries], dtype=h5py.string_dtype()),
            )
            f.create_dataset(
                "target_source", data=np.array(target_sources, dtype=h5py.string_dtype())
            )
            f.create_dataset("calib", data=np.frombuffer(blobs.pop(), np.uint8))
            for split in SPLITS:
                f.create_dataset(
                    f"splits/{split}",
                    data=np.array([j for j, r in enumerate(rows) if r[0] == split], np.int64),
                )
            pending: list[int] = []

            def flush():
                frames = np.stack([adc[j] for j in pending])
                v = f["velocity"][pending[0] : pending[-1] + 1]
                for acc, fn in zip(stats, cube_fns, strict=True):
                    acc.add(np.asarray(fn(frames)), v)
                pending.clear()

            bar = tqdm(total=n, desc=f"dataset {out_path.name}", unit="frame", disable=not progress)
            for j, (split, seq_id, i, _, _) in enumerate(rows):
                adc[j] = entries[seq_id][1].adc_frame_raw(i)
                if split == "train":
                    if pending and pending[-1] != j - 1:
                        flush()
                    pending.append(j)
                    if len(pending) == batch_frames:
                        flush()
                bar.update()
            if pending:
                flush()
            bar.close()
            for acc, cfg in zip(stats, cube_configs, strict=True):
                key, cfg_text = _config_key(cfg)
                _write_stats(f.create_group(f"norm/{key}"), acc.result(out_path), cfg_text)
            f.attrs["default_norm"] = _config_key(cube_configs[0])[0]
            f.attrs["complete"] = True
        _fsync(tmp)  # the rename must not reach the disk before the data it names
        os.replace(tmp, out_path)
        _fsync(out_path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out_path


def _check_frame_files(seq: coloradar.Sequence, indices: SequenceABC[int]) -> None:
    """The ADC files `indices` of `seq` have the frame size, checked before anything is
    written (the reader checks the first and last at open time, the others when read)."""
    expected = int(np.prod(seq.frame_shape)) * 2
    for i in indices:
        path = seq.frame_files[i]
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise coloradar.MissingFileError(path, f"ADC frame {i} of {seq.name}") from None
        if size != expected:
            raise coloradar.ColoradarFormatError(
                path,
                f"ADC frame of {size} bytes, expected {expected} (int16 I/Q, tx x rx x chirp x "
                f"sample = {seq.frame_shape[:4]}); the dataset is not built",
            )


def _remove_stale_partials(out_path: Path) -> None:
    """Delete temporary files that killed builds of `out_path` left (their writer is gone)."""
    pattern = re.compile(rf"^\.{re.escape(out_path.name)}\.(\d+)\.[^.]+\.tmp$")
    for p in out_path.parent.glob(f".{out_path.name}.*.tmp"):
        m = pattern.match(p.name)
        if m is None or _process_alive(int(m.group(1))):
            continue
        log.warning("%s: removing %s, left by an interrupted build", out_path, p.name)
        p.unlink(missing_ok=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _check_free_space(out_path: Path, raw_bytes: int, compression: str | None) -> None:
    """Refuse a build that cannot fit: the raw frames uncompressed, or half of that with a
    compressing filter (raw ADC noise compresses little); warn when it may not fit."""
    free = shutil.disk_usage(out_path.parent).free
    need = raw_bytes if compression is None else raw_bytes // 2
    if free < need:
        raise DatasetError(
            f"{out_path}: {free / 1e9:.2f} GB free on its disk, the dataset needs about "
            f"{need / 1e9:.2f} GB ({raw_bytes / 1e9:.2f} GB of raw frames, compression "
            f"{compression}); free some space or choose another --out"
        )
    if free < raw_bytes:
        log.warning(
            "%s: %.2f GB free, the raw frames take %.2f GB before %s compression; the build may "
            "run out of space (it then leaves nothing behind)",
            out_path,
            free / 1e9,
            raw_bytes / 1e9,
            compression,
        )


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


TARGETS = ("auto", "poses", "truth")


def target_velocity(
    seq: coloradar.Sequence, target: str = "auto"
) -> tuple[np.ndarray, np.ndarray, str]:
    """Target radar-frame velocity at the frame stamps, which frames have it, and its source.

    "poses": from the ground-truth poses (docs/design.md §5), the only choice for real data; frames
    outside the poses' span or inside a pose gap are dropped (and logged), not guessed.
    "truth": the simulator's exact velocity (`sim_truth.npz`), which the 10 Hz poses cannot give
    for a 2 Hz walking bob. "auto": "truth" where the folder has it, else "poses".
    """
    truth_file = seq.path / layout.SIM_TRUTH_FILE
    if target == "truth" or (target == "auto" and truth_file.is_file()):
        if not truth_file.is_file():
            raise FileNotFoundError(f"{truth_file}: target='truth' needs the simulator's truth")
        with np.load(truth_file) as z:
            t, v = z["radar_timestamps"], z["radar_velocity"]
        if t.shape != seq.radar_timestamps.shape or np.max(np.abs(t - seq.radar_timestamps)) > 1e-5:
            raise DatasetError(f"{truth_file}: radar stamps differ from the sequence's")
        return v, np.all(np.isfinite(v), axis=1), "truth"
    kin = groundtruth.sensor_kinematics(
        seq.groundtruth, seq.calib.T_base_cascade, seq.radar_timestamps, outside="nan"
    )
    ok = kin.valid & np.all(np.isfinite(kin.v_sensor), axis=1)
    if not ok.all():
        log.warning(
            "%s: %d of %d frames are not covered by the ground truth and are not used",
            seq.path,
            int((~ok).sum()),
            ok.size,
        )
    return kin.v_sensor, ok, "poses"


# =============================================================================================
# Reading


class FrameDataset:
    """An opened dataset file: a `BatchSource` for `egovel_jax.train`.

    Attributes:
        path: the file; calib: its embedded calibration; cube_config: the preprocessing;
        norm: training-split statistics for `cube_config`; cube_shape: (range, doppler, angle).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        cube_config: CubeConfig | None = None,
        cache_bytes: int = 4 << 30,
        prefetch: int = 2,
    ):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"{self.path}: no such dataset file (build it with "
                "`python -m experiments.build_dataset` or `make data`)"
            )
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as e:
            raise DatasetError(f"{self.path}: not a readable HDF5 file ({e})") from None
        f = self._file
        if f.attrs.get("format_version") != FORMAT_VERSION or not f.attrs.get("complete", False):
            f.close()
            raise DatasetError(
                f"{self.path}: incomplete or not an egovel-jax dataset (format_version "
                f"{f.attrs.get('format_version') if f.id.valid else '?'}, expected "
                f"{FORMAT_VERSION}, complete flag missing); rebuild it"
            )
        self.calib = _calib_from_blob(f["calib"][()].tobytes(), self.path)
        self.velocity = f["velocity"][()]
        self.timestamp = f["timestamp"][()]
        self.sequence_id = f["sequence_id"][()]
        self.frame_index = f["frame_index"][()]
        self.sequence_names = _strings(f["sequence_name"])
        self.sequence_sources = _strings(f["sequence_source"])
        self.target_sources = _strings(f["target_source"])
        self.split_rows = {s: f[f"splits/{s}"][()] for s in SPLITS}
        if cube_config is None:
            stored = json.loads(f[f"norm/{f.attrs['default_norm']}"].attrs["cube_config"])
            cube_config = CubeConfig(**stored)
        self.cube_config = cube_config
        self._cube_fn = make_cube_fn(self.calib, cube_config)
        self._cache: dict[int, np.ndarray] = {}
        self._prefetch = prefetch
        probe = np.asarray(self._cube_fn(f["adc"][:1]))
        self.cube_shape: tuple[int, int, int] = tuple(int(s) for s in probe.shape[1:])
        self._cache_limit = cache_bytes // (probe.nbytes or 1)
        self.norm = self._stats()

    # -- statistics -----------------------------------------------------------------------
    def _stats(self) -> NormStats:
        key, _ = _config_key(self.cube_config)
        if f"norm/{key}" in self._file:
            g = self._file[f"norm/{key}"]
            stats = NormStats(g["cube_scale"][()], g["velocity_min"][()], g["velocity_max"][()])
        else:
            log.info(
                "%s: no statistics stored for this cube config; computing them on the "
                "training split",
                self.path,
            )
            acc = _StatsAccumulator()
            for b in self._raw_batches(self.split_rows["train"], 8):
                acc.add(self._raw_cubes(b), self.velocity[b])
            stats = acc.result(self.path)
        if stats.cube_scale.shape != (self.cube_shape[0],):
            raise DatasetError(
                f"{self.path}: cube_scale has shape {stats.cube_scale.shape}, "
                f"expected ({self.cube_shape[0]},) range bins"
            )
        return stats

    # -- BatchSource protocol -------------------------------------------------------------
    def num_frames(self, split: str) -> int:
        return int(self._rows(split).size)

    def _rows(self, split: str) -> np.ndarray:
        if split not in self.split_rows:
            raise ValueError(f"split: expected one of {SPLITS}, found {split!r}")
        return self.split_rows[split]

    @staticmethod
    def _raw_batches(rows: np.ndarray, batch_size: int) -> Iterator[np.ndarray]:
        for s in range(0, rows.size, batch_size):
            yield rows[s : s + batch_size]

    def read_adc(self, rows: np.ndarray) -> np.ndarray:
        """Raw ADC frames (B, tx, rx, chirp, sample, iq) int16 of file rows `rows`."""
        return self._read_adc(np.asarray(rows))

    def _read_adc(self, rows: np.ndarray) -> np.ndarray:
        order = np.argsort(rows)  # h5py reads increasing indices; restore the batch order after
        data = self._file["adc"][np.sort(rows)]
        out = np.empty_like(data)
        out[order] = data
        return out

    def _raw_cubes(self, rows: np.ndarray) -> np.ndarray:
        """Unnormalised cubes for file rows `rows`, from the in-memory cache where possible."""
        rows = np.asarray(rows, dtype=np.int64)
        missing = [r for r in rows.tolist() if r not in self._cache]
        fresh = {}
        if missing:
            cubes = np.asarray(self._cube_fn(self._read_adc(np.array(missing))))
            fresh = dict(zip(missing, cubes, strict=True))
            if len(self._cache) + len(missing) <= self._cache_limit:
                self._cache.update(fresh)
        return np.stack([self._cache[r] if r in self._cache else fresh[r] for r in rows.tolist()])

    def raw_cubes(self, rows: np.ndarray) -> np.ndarray:
        """Unnormalised cubes (B, range, doppler, angle) complex64 for file rows `rows` (to
        normalise with another run's statistics, e.g. a model trained on another dataset)."""
        return self._raw_cubes(rows)

    def cubes(self, rows: np.ndarray) -> np.ndarray:
        """Normalised cubes (B, range, doppler, angle) complex64 for file rows `rows`."""
        scale = (1.0 / self.norm.cube_scale).astype(np.float32)
        return self._raw_cubes(rows) * scale[:, None, None]

    def batches(
        self, split: str, batch_size: int, *, shuffle: bool = False, seed: int = 0, epoch: int = 0
    ) -> Iterator[Batch]:
        """Batches of a split; the last one may be short. Deterministic from (seed, epoch).

        Reading and the cube function run one batch ahead in a background thread.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, found {batch_size}")
        rows = self._rows(split)
        if shuffle:
            rows = np.random.default_rng([seed, epoch]).permutation(rows)

        def make(b):
            v = self.norm.normalise_velocity(self.velocity[b]).astype(np.float32)
            return Batch(self.cubes(b), v, b.astype(np.int64))

        yield from _prefetched(
            (make(b) for b in self._raw_batches(rows, batch_size)), self._prefetch
        )

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _strings(d: h5py.Dataset) -> list[str]:
    return [x.decode() if isinstance(x, bytes) else str(x) for x in d[()]]


def _prefetched(gen: Iterator[Batch], depth: int) -> Iterator[Batch]:
    """Run `gen` in a thread, `depth` items ahead; exceptions surface in the consumer."""
    if depth <= 0:
        yield from gen
        return
    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def worker():
        try:
            for item in gen:
                if stop.is_set():
                    return
                q.put(item)
            q.put(done)
        except BaseException as e:  # re-raised in the consumer thread
            q.put(e)

    t = threading.Thread(target=worker, daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while t.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                t.join(0.05)


def open_dataset(
    path: str | os.PathLike, cube_config: CubeConfig | None = None, **kwargs
) -> FrameDataset:
    """Open a dataset built by `build_dataset` (see `FrameDataset`)."""
    return FrameDataset(path, cube_config, **kwargs)
