"""Read and write one Coloradar sequence folder (docs/design.md §3).

`open_sequence` checks everything that is cheap to check up front (counts, the first and last
frame's size, contiguous frame numbers, monotonic stamps in one unit, finite IMU and pose rows,
radar stamps that overlap the IMU and the poses) so that a damaged folder fails at open time
with the file named, not deep inside training; it logs what it accepts but a researcher should
know (frames outside the IMU or pose span, implausible rates, IMU rows that look like g or
deg/s). Every other frame's size is checked when it is read (and by `dataset.build_dataset`
before it writes). ADC frames are memory-mapped one file at a time.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import layout
from .calib import read_calib
from .errors import ColoradarFormatError, MissingFileError
from .textio import atomic_write_text, format_rows, format_timestamps, read_table, read_timestamps
from .types import Calib, GroundTruth, ImuData

_FRAME_FILE = re.compile(r"^frame_(\d+)\.bin$")

log = logging.getLogger("egovel_jax.coloradar")


def adc_frame_shape(calib: Calib) -> tuple[int, int, int, int, int]:
    """(tx, rx, chirp, sample, iq) of one ADC file, from the waveform."""
    wf = calib.waveform
    return (wf.num_tx, wf.num_rx, wf.num_chirps_per_frame, wf.num_adc_samples_per_chirp, 2)


@dataclass(frozen=True)
class Sequence:
    """One Coloradar sequence, opened and validated.

    Attributes:
        name: full Coloradar name (`outdoors_run0`) or the folder name for other paths.
        path: the sequence folder.
        source: "coloradar" (real data) or "sim" (written by `egovel_jax.sim`).
        radar_timestamps: (N,) Unix s, start of each frame's first chirp.
        imu: IMU data in the IMU frame.
        groundtruth: T_world_base poses.
        calib: the calibration folder's content.
        frame_files: (N,) paths of the ADC frames, in stamp order.
    """

    name: str
    path: Path
    source: str
    radar_timestamps: np.ndarray
    imu: ImuData
    groundtruth: GroundTruth
    calib: Calib
    frame_files: tuple[Path, ...]

    @property
    def num_frames(self) -> int:
        return len(self.frame_files)

    @property
    def frame_shape(self) -> tuple[int, int, int, int, int]:
        return adc_frame_shape(self.calib)

    def adc_frame_raw(self, i: int) -> np.ndarray:
        """Frame `i` as stored: int16 (tx, rx, chirp, sample, iq), memory-mapped (read-only)."""
        if not -self.num_frames <= i < self.num_frames:
            raise IndexError(f"{self.name}: frame {i} outside 0..{self.num_frames - 1}")
        path = self.frame_files[i]
        expected = int(np.prod(self.frame_shape)) * 2
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise MissingFileError(
                path, f"ADC frame {i} (it was there when the sequence was opened)"
            ) from None
        if size != expected:
            raise ColoradarFormatError(
                path,
                f"ADC frame of {size} bytes, expected {expected} "
                f"(int16 I/Q, tx x rx x chirp x sample = {self.frame_shape[:4]})",
            )
        return np.memmap(path, dtype="<i2", mode="r", shape=self.frame_shape)

    def adc_frame(self, i: int) -> np.ndarray:
        """Frame `i` as complex64 (tx, rx, chirp, sample): I + jQ.

        The I/Q order is `calib.conventions.iq_order`: for "IQ" the stored pair is (I, Q), for
        "QI" it is (Q, I) and is swapped here. The sign conventions (array, Doppler) are not
        applied to the samples; the cube and the detector apply them (`egovel_jax.radar`).
        """
        raw = self.adc_frame_raw(i)
        re, im = self.calib.conventions.iq_index
        out = np.empty(raw.shape[:-1], dtype=np.complex64)
        out.real = raw[..., re]
        out.imag = raw[..., im]
        return out


def _frame_files(seq_dir: Path) -> tuple[Path, ...]:
    data_dir = seq_dir / layout.ADC_DATA_DIR
    if not data_dir.is_dir():
        raise MissingFileError(data_dir, "folder of ADC frames frame_<N>.bin")
    numbered = []
    for p in data_dir.iterdir():
        m = _FRAME_FILE.match(p.name)
        if m:
            numbered.append((int(m.group(1)), p))
    if not numbered:
        raise ColoradarFormatError(data_dir, "no frame_<N>.bin files")
    numbered.sort()
    dup = [b for a, b in zip(numbered, numbered[1:], strict=False) if a[0] == b[0]]
    if dup:
        n = dup[0][0]
        names = sorted(p.name for k, p in numbered if k == n)
        raise ColoradarFormatError(
            data_dir, f"frame number {n} given by several files: {', '.join(names)}"
        )
    first = numbered[0][0]
    if first not in (0, 1):
        raise ColoradarFormatError(
            data_dir,
            f"frames must be numbered from 0 (original release) or 1 (plus release); "
            f"the first is frame_{first}.bin",
        )
    indices = np.array([n for n, _ in numbered])
    gaps = np.flatnonzero(indices != np.arange(first, first + len(indices)))
    if gaps.size:
        missing = first + int(gaps[0])
        raise ColoradarFormatError(
            data_dir,
            f"frame_{missing}.bin is missing (frames {first}..{indices[-1]} expected "
            f"contiguous, found {len(indices)} files)",
        )
    return tuple(p for _, p in numbered)


def open_sequence(
    path_or_name: str | os.PathLike, calib_dir: str | os.PathLike | None = None
) -> Sequence:
    """Open a Coloradar sequence folder by path or name (`outdoor0`, `longboard_run2`, ...).

    Args:
        path_or_name: a sequence folder, or a name resolved by `layout.resolve_sequence`.
        calib_dir: the `calib/` folder; default: beside the sequence or one level up.

    Raises:
        UnknownSequenceError: an unknown name (the message lists the known ones).
        MissingFileError / ColoradarFormatError: a missing or malformed file, named.
    """
    resolved = layout.resolve_sequence(path_or_name)
    seq_dir = resolved.path
    calib = read_calib(Path(calib_dir) if calib_dir is not None else layout.find_calib_dir(seq_dir))

    frames = _frame_files(seq_dir)
    radar_t = read_timestamps(seq_dir / layout.ADC_TIMESTAMPS)
    if radar_t.size != len(frames):
        raise ColoradarFormatError(
            seq_dir / layout.ADC_TIMESTAMPS,
            f"{radar_t.size} timestamps, but {len(frames)} ADC frames in {layout.ADC_DATA_DIR}",
        )
    expected = int(np.prod(adc_frame_shape(calib))) * 2
    for p in (frames[0], frames[-1]):
        if p.stat().st_size != expected:
            raise ColoradarFormatError(
                p,
                f"ADC frame of {p.stat().st_size} bytes, expected {expected} "
                f"(int16 I/Q, {adc_frame_shape(calib)[:4]} from waveform_cfg.txt)",
            )

    imu_t = read_timestamps(seq_dir / layout.IMU_TIMESTAMPS)
    imu_rows = read_table(seq_dir / layout.IMU_DATA, 6, "ax ay az wx wy wz")
    if imu_rows.shape[0] != imu_t.size:
        raise ColoradarFormatError(
            seq_dir / layout.IMU_DATA,
            f"{imu_rows.shape[0]} IMU rows, but {imu_t.size} lines in {layout.IMU_TIMESTAMPS}",
        )
    imu = ImuData(imu_t, imu_rows[:, :3], imu_rows[:, 3:])

    gt_t = read_timestamps(seq_dir / layout.GT_TIMESTAMPS)
    poses = read_table(seq_dir / layout.GT_POSES, 7, "px py pz qx qy qz qw")
    if poses.shape[0] != gt_t.size:
        raise ColoradarFormatError(
            seq_dir / layout.GT_POSES,
            f"{poses.shape[0]} poses, but {gt_t.size} lines in {layout.GT_TIMESTAMPS}",
        )
    qn = np.linalg.norm(poses[:, 3:], axis=1)
    bad = np.flatnonzero(np.abs(qn - 1.0) > 0.1)
    if bad.size:
        raise ColoradarFormatError(
            seq_dir / layout.GT_POSES,
            f"quaternion norm {qn[bad[0]]:.4f}, expected 1",
            int(bad[0]) + 1,
        )
    gt = GroundTruth(gt_t, poses[:, :3], poses[:, 3:] / qn[:, None])
    _check_streams(seq_dir, radar_t, imu, gt)
    return Sequence(resolved.name, seq_dir, resolved.source, radar_t, imu, gt, calib, frames)


# Plausible stream rates (Hz): outside them the stamps are almost surely in another unit (e.g.
# relative stamps in ms read as seconds), which no magnitude test on the first stamp can see.
_RATES = {"radar": (0.5, 100.0), "IMU": (20.0, 5000.0), "ground truth": (0.5, 1000.0)}
_GRAVITY = 9.81


def _check_streams(seq_dir: Path, radar_t: np.ndarray, imu: ImuData, gt: GroundTruth) -> None:
    """Cross-checks between the streams of one sequence (docs/design.md §11).

    Refused: radar stamps that overlap neither the IMU nor the ground truth (different clocks
    or units). Logged: frames outside either span (the filter skips those outside the IMU,
    the dataset drops those outside the poses), implausible rates, and IMU rows whose
    magnitudes look like g or deg/s rather than m/s^2 and rad/s.
    """
    streams = {"radar": radar_t, "IMU": imu.timestamps, "ground truth": gt.timestamps}
    files = {
        "radar": layout.ADC_TIMESTAMPS,
        "IMU": layout.IMU_TIMESTAMPS,
        "ground truth": layout.GT_TIMESTAMPS,
    }
    for name, t in streams.items():
        if t.size >= 2:
            rate = 1.0 / float(np.median(np.diff(t)))
            lo, hi = _RATES[name]
            if not lo <= rate <= hi:
                log.warning(
                    "%s: %s rate %.4g Hz is implausible (expected %g..%g Hz); are the stamps in "
                    "seconds?",
                    seq_dir / files[name],
                    name,
                    rate,
                    lo,
                    hi,
                )
    for name in ("IMU", "ground truth"):
        t = streams[name]
        outside = (radar_t < t[0]) | (radar_t > t[-1])
        span = f"[{float(t[0])!r}, {float(t[-1])!r}] s of {files[name]}"
        if outside.all():
            raise ColoradarFormatError(
                seq_dir / layout.ADC_TIMESTAMPS,
                f"no radar stamp ([{float(radar_t[0])!r}, {float(radar_t[-1])!r}] s) lies inside "
                f"the {name} "
                f"span {span}; the files are on different clocks or in different units",
            )
        if outside.any():
            log.warning(
                "%s: %d of %d radar frames lie outside the %s span %s",
                seq_dir,
                int(outside.sum()),
                outside.size,
                name,
                span,
            )
    if imu.accel.shape[0]:
        g = float(np.median(np.linalg.norm(imu.accel, axis=1)))
        if 0.7 <= g <= 1.3:
            log.warning(
                "%s: median |accel| is %.3f: the accelerometer looks like it is in g, but the "
                "format (and this reader) uses m/s^2 (%.2f at rest)",
                seq_dir / layout.IMU_DATA,
                g,
                _GRAVITY,
            )
        w = float(np.max(np.abs(imu.gyro)))
        if w > 35.0:  # 2000 deg/s, beyond the range of any MEMS gyro
            log.warning(
                "%s: |gyro| reaches %.1f: the gyro looks like it is in deg/s, but the format "
                "(and this reader) uses rad/s",
                seq_dir / layout.IMU_DATA,
                w,
            )


def write_sequence(
    seq_dir: str | os.PathLike,
    *,
    radar_timestamps: np.ndarray,
    adc_frames: Iterable[np.ndarray],
    imu: ImuData,
    groundtruth: GroundTruth,
    first_frame_index: int = 0,
    extra_files: dict[str, bytes] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a sequence folder in the Coloradar layout, atomically.

    Everything goes to a temporary sibling folder that is renamed to `seq_dir` only after the last
    file is written, so an interrupted write leaves nothing that `open_sequence` reads as complete.

    Args:
        seq_dir: the folder to create (e.g. `data/sim/outdoors_run0`); its parent holds `calib/`.
        radar_timestamps: (N,) Unix s, one per frame.
        adc_frames: N int16 arrays (tx, rx, chirp, sample, iq), consumed lazily.
        imu: IMU stamps and rows; groundtruth: T_world_base stamps and poses.
        first_frame_index: 0 (original release numbering) or 1 (plus release).
        extra_files: name -> bytes written at the top of the folder (e.g. the simulator's truth).
        overwrite: replace an existing folder (only once the new one is complete).

    Returns:
        `seq_dir` as a Path.
    """
    seq_dir = Path(seq_dir)
    if seq_dir.exists() and not overwrite:
        raise FileExistsError(f"{seq_dir}: already exists (pass overwrite=True to replace it)")
    if first_frame_index not in (0, 1):
        raise ValueError(f"first_frame_index: expected 0 or 1, found {first_frame_index}")
    radar_timestamps = np.asarray(radar_timestamps, dtype=np.float64)
    for name, t in (
        ("radar_timestamps", radar_timestamps),
        ("imu.timestamps", imu.timestamps),
        ("groundtruth.timestamps", groundtruth.timestamps),
    ):
        if t.ndim != 1 or np.any(np.diff(t) <= 0):
            raise ValueError(f"{name}: expected a strictly increasing 1-D array")
    seq_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=seq_dir.parent, prefix=f".{seq_dir.name}.partial-"))
    os.chmod(tmp, 0o755)  # mkdtemp makes 0700; the folder is renamed into place as is
    try:
        data_dir = tmp / layout.ADC_DATA_DIR
        data_dir.mkdir(parents=True)
        n = 0
        shape = None
        for frame in adc_frames:
            frame = np.asarray(frame)
            if frame.dtype != np.int16 or frame.ndim != 5 or frame.shape[-1] != 2:
                raise ValueError(
                    f"adc_frames[{n}]: expected int16 (tx, rx, chirp, sample, 2), found "
                    f"{frame.dtype} {frame.shape}"
                )
            if shape is not None and frame.shape != shape:
                raise ValueError(f"adc_frames[{n}]: shape {frame.shape}, earlier {shape}")
            shape = frame.shape
            frame.astype("<i2", copy=False).tofile(data_dir / f"frame_{n + first_frame_index}.bin")
            n += 1
        if n != radar_timestamps.size:
            raise ValueError(f"{n} ADC frames but {radar_timestamps.size} radar_timestamps")
        atomic_write_text(tmp / layout.ADC_TIMESTAMPS, format_timestamps(radar_timestamps))
        atomic_write_text(tmp / layout.IMU_TIMESTAMPS, format_timestamps(imu.timestamps))
        atomic_write_text(tmp / layout.IMU_DATA, format_rows(np.hstack([imu.accel, imu.gyro])))
        atomic_write_text(tmp / layout.GT_TIMESTAMPS, format_timestamps(groundtruth.timestamps))
        atomic_write_text(
            tmp / layout.GT_POSES,
            format_rows(np.hstack([groundtruth.positions, groundtruth.quaternions_xyzw])),
        )
        for fname, blob in (extra_files or {}).items():
            (tmp / fname).write_bytes(blob)
        if seq_dir.exists():
            trash = Path(tempfile.mkdtemp(dir=seq_dir.parent, prefix=f".{seq_dir.name}.old-"))
            os.replace(seq_dir, trash / "old")
            os.replace(tmp, seq_dir)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, seq_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return seq_dir
