"""Frame datasets for CV-RDCNet (docs/design.md §6): data sources, splits, normalisation, batches.

What training reads is a `BatchSource`: normalised batches of one split plus the statistics
used. This module holds the protocol and its implementations: `ArraySource` (numpy arrays in
memory; `synthetic_source` makes a small learnable one for tests and smoke runs) and
`FrameDataset` (the HDF5 file; `egovel_jax.cube_dataset.CubeDataset` is the cube-only one).
Writing the file is `build_dataset`, in `egovel_jax.dataset_build` and re-exported here.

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
import tempfile
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import NamedTuple, Protocol, runtime_checkable

import h5py
import numpy as np

from . import coloradar, groundtruth
from .coloradar import layout
from .parallel import row_batches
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
# Data sources: what training reads (`FrameDataset` below is the file-backed one)


@runtime_checkable
class BatchSource(Protocol):
    """What training reads: normalised batches of one split, plus the statistics used.

    `batches` yields every frame of the split once, in an order fixed by (seed, epoch) when
    shuffling; the last batch may be short.
    """

    norm: NormStats
    cube_shape: tuple[int, int, int]  # (range_bins, doppler_bins, angle_bins)

    def num_frames(self, split: str) -> int: ...

    def batches(
        self, split: str, batch_size: int, *, shuffle: bool, seed: int, epoch: int
    ) -> Iterator[Batch]: ...


def norm_stats_from_arrays(cubes: np.ndarray, velocities: np.ndarray) -> NormStats:
    """Training-split statistics as `dataset.NormStats` describes them.

    `cube_scale[r] = max over frames, Doppler, angle of max(|re|, |im|)` (1 where a range bin is
    all zero), `velocity_min/max` per axis (max = min + 1 where an axis is constant).
    """
    peak = np.maximum(np.abs(cubes.real), np.abs(cubes.imag)).max(axis=(0, 2, 3))
    cube_scale = np.where(peak > 0, peak, 1.0).astype(np.float32)
    vmin = velocities.min(axis=0).astype(np.float32)
    vmax = velocities.max(axis=0).astype(np.float32)
    vmax = np.where(vmax > vmin, vmax, vmin + 1.0).astype(np.float32)
    return NormStats(cube_scale=cube_scale, velocity_min=vmin, velocity_max=vmax)


class ArraySource:
    """In-memory `BatchSource` over numpy arrays.

    Args:
        cubes: (N, range_bins, doppler_bins, angle_bins) complex, un-normalised.
        velocities: (N, 3) radar-frame velocity, m/s.
        splits: split name -> array of frame indices (e.g. {"train": ..., "val": ..., "test": ...}).
        norm: statistics to normalise with; default computed from the "train" split.
    """

    def __init__(
        self,
        cubes: np.ndarray,
        velocities: np.ndarray,
        splits: Mapping[str, np.ndarray],
        norm: NormStats | None = None,
    ):
        cubes = np.asarray(cubes)
        velocities = np.asarray(velocities)
        if cubes.ndim != 4 or not np.iscomplexobj(cubes):
            raise ValueError(
                f"cubes must be complex (N, range_bins, doppler_bins, angle_bins), got "
                f"{cubes.dtype} {cubes.shape}"
            )
        if velocities.shape != (cubes.shape[0], 3):
            raise ValueError(
                f"velocities must be (N, 3) = ({cubes.shape[0]}, 3), got {velocities.shape}"
            )
        self._splits = {}
        for name, idx in splits.items():
            idx = np.asarray(idx, dtype=np.int64)
            if idx.ndim != 1 or (idx.size and (idx.min() < 0 or idx.max() >= cubes.shape[0])):
                raise ValueError(
                    f"split {name!r}: indices must be 1-D in [0, {cubes.shape[0]}), got "
                    f"shape {idx.shape}, range [{idx.min() if idx.size else '-'}, "
                    f"{idx.max() if idx.size else '-'}]"
                )
            self._splits[name] = idx
        if norm is None:
            train = self._splits.get("train")
            if train is None or train.size == 0:
                raise ValueError("ArraySource needs a non-empty 'train' split to compute norm")
            norm = norm_stats_from_arrays(cubes[train], velocities[train])
        if np.asarray(norm.cube_scale).shape != (cubes.shape[1],):
            raise ValueError(
                f"norm.cube_scale must have one entry per range bin ({cubes.shape[1]}), got "
                f"{np.asarray(norm.cube_scale).shape}"
            )
        self.norm = norm
        self.cube_shape = tuple(int(v) for v in cubes.shape[1:])
        scale = np.asarray(norm.cube_scale, np.float32)[None, :, None, None]
        self._cubes = (cubes / scale).astype(np.complex64)
        self._velocity = np.asarray(norm.normalise_velocity(velocities), np.float32)
        # The labels in m/s and the rows of each split, named as the file-backed sources name
        # them (`train.mean_predictor_mae` reads them).
        self.velocity = velocities.astype(np.float64)
        self.split_rows = self._splits

    def _split(self, split: str) -> np.ndarray:
        if split not in self._splits:
            raise ValueError(f"unknown split {split!r}; this source has {sorted(self._splits)}")
        return self._splits[split]

    def num_frames(self, split: str) -> int:
        return int(self._split(split).size)

    def batches(
        self, split: str, batch_size: int, *, shuffle: bool, seed: int, epoch: int
    ) -> Iterator[Batch]:
        idx = self._split(split)
        if shuffle:
            idx = np.random.default_rng([seed, epoch]).permutation(idx)
        for rows in row_batches(idx, batch_size):
            yield Batch(cube=self._cubes[rows], velocity=self._velocity[rows], frame_id=rows)


def synthetic_source(
    num_frames: int = 64,
    cube_shape: tuple[int, int, int] = (8, 16, 16),
    *,
    seed: int = 0,
    num_scatterers: int = 6,
    noise: float = 0.05,
    max_speed: float = 1.5,
    split_fractions: tuple[float, float] = (0.6, 0.2),
) -> ArraySource:
    """A small learnable stand-in for simulated frames (for tests and smoke runs).

    Each frame: velocity v ~ U(-max_speed, max_speed)^3 m/s and static point scatterers at
    random ranges and directions u (azimuth +-60 deg, elevation +-15 deg). A scatterer's
    radial velocity `v_r = -u . v` sets its Doppler phase per loop, `pi v_r / v_max` with
    v_max = 2 m/s; azimuth sets its phase across the channels, `pi u_y` per element; a range
    bin holds its returns. Doppler and channel axes are Fourier transformed, as in the real
    cube, and complex noise is added. Splits are contiguous: the first `split_fractions[0]` of
    the frames train, the next `split_fractions[1]` validate, the rest test.
    """
    rng = np.random.default_rng(seed)
    range_bins, doppler_bins, angle_bins = cube_shape
    v = rng.uniform(-max_speed, max_speed, size=(num_frames, 3))
    az = np.deg2rad(rng.uniform(-60, 60, size=(num_frames, num_scatterers)))
    el = np.deg2rad(rng.uniform(-15, 15, size=(num_frames, num_scatterers)))
    u = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    v_radial = -np.einsum("nkc,nc->nk", u, v)
    amplitude = rng.uniform(0.5, 1.5, size=(num_frames, num_scatterers))
    phase0 = rng.uniform(0, 2 * np.pi, size=(num_frames, num_scatterers))
    range_bin = rng.integers(0, range_bins, size=(num_frames, num_scatterers))
    loops = np.arange(doppler_bins)
    elements = np.arange(angle_bins)
    v_max = 2.0
    slow = np.exp(1j * np.pi * (v_radial / v_max)[..., None] * loops)  # (N, K, D)
    array = np.exp(1j * np.pi * u[..., 1][..., None] * elements)  # (N, K, A)
    returns = (
        (amplitude * np.exp(1j * phase0))[..., None, None]
        * slow[..., :, None]
        * array[..., None, :]
    )  # (N, K, D, A)
    signal = np.zeros((num_frames, range_bins, doppler_bins, angle_bins), np.complex128)
    for k in range(num_scatterers):
        np.add.at(signal, (np.arange(num_frames), range_bin[:, k]), returns[:, k])
    signal += noise * (rng.standard_normal(signal.shape) + 1j * rng.standard_normal(signal.shape))
    cubes = np.fft.fftshift(np.fft.fft2(signal, axes=(2, 3)), axes=(2, 3)).astype(np.complex64)
    n_train = int(round(split_fractions[0] * num_frames))
    n_val = int(round(split_fractions[1] * num_frames))
    order = np.arange(num_frames)
    splits = {
        "train": order[:n_train],
        "val": order[n_train : n_train + n_val],
        "test": order[n_train + n_val :],
    }
    return ArraySource(cubes, v.astype(np.float32), splits)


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
            for b in row_batches(self.split_rows["train"], 8):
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

        yield from _prefetched((make(b) for b in row_batches(rows, batch_size)), self._prefetch)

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


# The write side lives in its own module; imported last because it builds on the names above.
from .dataset_build import build_dataset  # noqa: E402, F401
