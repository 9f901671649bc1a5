"""Writing the HDF5 frame dataset (docs/design.md §6): `build_dataset` and its steps.

This module is the write side of `egovel_jax.dataset` (which re-exports `build_dataset` and
holds the file format's reader, `FrameDataset`). A build is a sequence of named steps:
`_plan` (open and check the sequences, pick the frames that have a target), `_write_index` (the
per-frame arrays and the splits), `_write_frames` (the raw ADC frames, with the training split's
normalisation statistics accumulated on the way) and `_write_norm`, all inside `_atomic_file`,
which writes under a temporary name and renames only a complete file.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from collections.abc import Sequence as SequenceABC
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np
from tqdm.auto import tqdm

from . import coloradar
from .coloradar import layout
from .dataset import (
    FORMAT_VERSION,
    SPLITS,
    TARGETS,
    DatasetError,
    NormStats,
    _config_key,
    _StatsAccumulator,
    target_velocity,
)
from .radar import CubeConfig, make_cube_fn

log = logging.getLogger("egovel_jax.dataset")


class _BuildPlan(NamedTuple):
    """What a build writes, decided before anything is written."""

    entries: list  # (split, coloradar.Sequence), in SPLITS order; the index is the sequence id
    calib: coloradar.Calib
    calib_blob: bytes
    frame_shape: tuple[int, ...]
    rows: list  # (split, seq_id, frame index, stamp, velocity) of the frames that have a target
    target_sources: list[str]  # per sequence, "truth" or "poses"

    @property
    def names(self) -> list[str]:
        return [seq.name for _, seq in self.entries]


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
    velocity for simulated data unless `target="poses"`), the stamp and the sequence id.
    Normalisation statistics are computed on the training split only, for each of
    `cube_configs`. The file is written under a temporary name (`.<name>.<pid>.<random>.tmp`,
    flagged incomplete until the last write) and renamed when complete, so an interrupted build
    leaves nothing that `open_dataset` accepts; an exception removes the temporary file, and the
    next build removes one that a killed build left. Before writing, every ADC file used is
    checked for its size and the disk for room (`DatasetError` if the raw frames cannot fit).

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
    plan = _plan(splits, cube_configs, target)
    for seq_id, (_, seq) in enumerate(plan.entries):
        _check_frame_files(seq, [r[2] for r in plan.rows if r[1] == seq_id])
    cube_fns = [make_cube_fn(plan.calib, c) for c in cube_configs]
    out_path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(out_path)
    _check_free_space(out_path, len(plan.rows) * int(np.prod(plan.frame_shape)) * 2, compression)
    with _atomic_file(out_path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["complete"] = False
        _write_index(f, plan)
        stats = _write_frames(f, plan, cube_fns, compression, batch_frames, out_path, progress)
        _write_norm(f, stats, cube_configs, out_path)
        f.attrs["complete"] = True
    return out_path


def _plan(
    splits: Mapping[str, SequenceABC[str | os.PathLike]],
    cube_configs: SequenceABC[CubeConfig],
    target: str,
) -> _BuildPlan:
    """Check the arguments and the sequences; the frames to write and their targets."""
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
    if not cube_configs:
        raise ValueError("cube_configs: expected at least one CubeConfig")
    if target not in TARGETS:
        raise ValueError(f"target: expected one of {TARGETS}, found {target!r}")
    rows, target_sources = [], []
    for seq_id, (split, seq) in enumerate(entries):
        v, ok, used = target_velocity(seq, target)
        target_sources.append(used)
        for i in np.flatnonzero(ok):
            rows.append((split, seq_id, int(i), float(seq.radar_timestamps[i]), v[i]))
    return _BuildPlan(
        entries, calib, blobs.pop(), coloradar.adc_frame_shape(calib), rows, target_sources
    )


def _write_index(f: h5py.File, plan: _BuildPlan) -> None:
    """The per-frame arrays (target, stamp, sequence, frame), the sequences and the splits."""
    rows, n = plan.rows, len(plan.rows)
    strings = h5py.string_dtype()
    f.create_dataset("velocity", data=np.array([r[4] for r in rows], np.float32).reshape(n, 3))
    f.create_dataset("timestamp", data=np.array([r[3] for r in rows], np.float64))
    f.create_dataset("sequence_id", data=np.array([r[1] for r in rows], np.int32))
    f.create_dataset("frame_index", data=np.array([r[2] for r in rows], np.int32))
    f.create_dataset("sequence_name", data=np.array(plan.names, dtype=strings))
    sources = [s.source for _, s in plan.entries]
    f.create_dataset("sequence_source", data=np.array(sources, dtype=strings))
    f.create_dataset("target_source", data=np.array(plan.target_sources, dtype=strings))
    f.create_dataset("calib", data=np.frombuffer(plan.calib_blob, np.uint8))
    for split in SPLITS:
        f.create_dataset(
            f"splits/{split}",
            data=np.array([j for j, r in enumerate(rows) if r[0] == split], np.int64),
        )


def _write_frames(
    f: h5py.File,
    plan: _BuildPlan,
    cube_fns: list,
    compression: str | None,
    batch_frames: int,
    out_path: Path,
    progress: bool,
) -> list[_StatsAccumulator]:
    """The raw ADC frames; the training split's statistics, per cube function, on the way.

    Training frames are cubed in runs of consecutive rows (at most `batch_frames`), read back
    from the file so that the statistics see exactly what is stored.
    """
    n = len(plan.rows)
    adc = f.create_dataset(
        "adc",
        shape=(n, *plan.frame_shape),
        dtype=np.int16,
        chunks=(1, *plan.frame_shape),
        compression=compression,
        shuffle=compression is not None,
    )
    stats = [_StatsAccumulator() for _ in cube_fns]
    pending: list[int] = []

    def flush():
        frames = np.stack([adc[j] for j in pending])
        v = f["velocity"][pending[0] : pending[-1] + 1]
        for acc, fn in zip(stats, cube_fns, strict=True):
            acc.add(np.asarray(fn(frames)), v)
        pending.clear()

    bar = tqdm(total=n, desc=f"dataset {out_path.name}", unit="frame", disable=not progress)
    for j, (split, seq_id, i, _, _) in enumerate(plan.rows):
        adc[j] = plan.entries[seq_id][1].adc_frame_raw(i)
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
    return stats


def _write_norm(
    f: h5py.File,
    stats: list[_StatsAccumulator],
    cube_configs: SequenceABC[CubeConfig],
    out_path: Path,
) -> None:
    """One `norm/<config key>` group per cube config; the first config is the default."""
    for acc, cfg in zip(stats, cube_configs, strict=True):
        key, cfg_text = _config_key(cfg)
        _write_stats(f.create_group(f"norm/{key}"), acc.result(out_path), cfg_text)
    f.attrs["default_norm"] = _config_key(cube_configs[0])[0]


@contextlib.contextmanager
def _atomic_file(out_path: Path) -> Iterator[Path]:
    """A temporary path next to `out_path`, renamed onto it when the block completes.

    The writer's pid in the name lets a later build tell a killed build's leftover from one
    that is still running; an exception removes the temporary file.
    """
    fd, tmp_name = tempfile.mkstemp(
        dir=out_path.parent, prefix=f".{out_path.name}.{os.getpid()}.", suffix=".tmp"
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        _fsync(tmp)  # the rename must not reach the disk before the data it names
        os.replace(tmp, out_path)
        _fsync(out_path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _calib_blob(calib_dir: Path) -> bytes:
    """The calib/ folder as an npz of its files' bytes: the file carries its own calibration."""
    files = {
        str(p.relative_to(calib_dir)): np.frombuffer(p.read_bytes(), np.uint8)
        for p in sorted(calib_dir.rglob("*.txt"))
    }
    buf = io.BytesIO()
    np.savez(buf, **files)
    return buf.getvalue()


def _write_stats(group: h5py.Group, stats: NormStats, cfg_text: str) -> None:
    group.create_dataset("cube_scale", data=stats.cube_scale)
    group.create_dataset("velocity_min", data=stats.velocity_min)
    group.create_dataset("velocity_max", data=stats.velocity_max)
    group.attrs["cube_config"] = cfg_text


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
