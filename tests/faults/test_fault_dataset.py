"""Dataset build under faults (docs/design.md §11): an interrupted build (exception, full disk,
SIGKILL) leaves no file that reads as complete; damaged frames and a too-small disk stop it before
it writes. (A KeyboardInterrupt mid-build and an incomplete file's refusal are in
tests/test_dataset.py.)
"""

from __future__ import annotations

import errno
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from coloradar_fixtures import write_small_sequence

from egovel_jax import coloradar, dataset
from egovel_jax.coloradar import layout
from egovel_jax.radar import CubeConfig

from .conftest import kill_when, start_python

SMALL = (CubeConfig(range_bins=16, angle_bins=6),)

BUILD_SCRIPT = """
import pathlib, sys, time
from egovel_jax import coloradar, dataset
from egovel_jax.radar import CubeConfig

seq, out = sys.argv[1], sys.argv[2]
read = coloradar.Sequence.adc_frame_raw
calls = []


def pausing(self, i):  # stop at the third frame written, for the parent to SIGKILL
    calls.append(i)
    if len(calls) == 3:
        pathlib.Path(out + ".paused").write_text("paused")
        time.sleep(600)
    return read(self, i)


coloradar.Sequence.adc_frame_raw = pausing
dataset.build_dataset(
    out, {"train": [seq]}, cube_configs=(CubeConfig(range_bins=16, angle_bins=6),),
    progress=False,
)
"""


def _leftovers(folder: Path, name: str) -> list[Path]:
    return sorted(folder.glob(f".{name}.*"))


@pytest.fixture
def seq(tmp_path):
    return write_small_sequence(tmp_path, np.random.default_rng(0), name="outdoors_run1")[0]


def test_damaged_frame_stops_the_build_before_it_writes(seq, tmp_path):
    frame = seq / layout.ADC_DATA_DIR / "frame_3.bin"
    frame.write_bytes(frame.read_bytes()[:100])
    with pytest.raises(coloradar.ColoradarFormatError, match=r"frame_3\.bin: ADC frame of 100 "):
        dataset.build_dataset(tmp_path / "ds.h5", {"train": [seq]}, cube_configs=SMALL)
    assert not (tmp_path / "ds.h5").exists() and not _leftovers(tmp_path, "ds.h5")


def test_a_disk_too_small_stops_the_build_before_it_writes(seq, tmp_path, monkeypatch):
    real = shutil.disk_usage

    def tiny(path):
        total, _, _ = real(path)
        return shutil._ntuple_diskusage(total, total - 1000, 1000)

    monkeypatch.setattr(shutil, "disk_usage", tiny)
    with pytest.raises(
        dataset.DatasetError,
        match=r"ds\.h5: 0\.00 GB free on its disk, the dataset needs about 0\.00 GB",
    ):
        dataset.build_dataset(tmp_path / "ds.h5", {"train": [seq]}, cube_configs=SMALL)
    assert not (tmp_path / "ds.h5").exists() and not _leftovers(tmp_path, "ds.h5")


def test_disk_full_mid_build_leaves_nothing(seq, tmp_path, monkeypatch):
    read = coloradar.Sequence.adc_frame_raw
    calls = []

    def full(self, i):
        calls.append(i)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return read(self, i)

    monkeypatch.setattr(coloradar.Sequence, "adc_frame_raw", full)
    with pytest.raises(OSError, match="No space left"):
        dataset.build_dataset(tmp_path / "ds.h5", {"train": [seq]}, cube_configs=SMALL)
    assert not (tmp_path / "ds.h5").exists() and not _leftovers(tmp_path, "ds.h5")
    with pytest.raises(FileNotFoundError, match=r"ds\.h5: no such dataset file"):
        dataset.open_dataset(tmp_path / "ds.h5")


def test_sigkill_mid_build_leaves_nothing_that_reads_as_complete(seq, tmp_path, caplog):
    script = tmp_path / "build.py"
    script.write_text(BUILD_SCRIPT)
    out = tmp_path / "ds.h5"
    kill_when(start_python([str(script), str(seq), str(out)]), Path(str(out) + ".paused"))
    assert not out.exists()
    (partial,) = _leftovers(tmp_path, "ds.h5")  # the killed writer's temporary file
    # Killed before h5py flushed, it is not even valid HDF5; either way it is refused.
    with pytest.raises(
        dataset.DatasetError,
        match=rf"{partial.name}: (incomplete or not an egovel-jax dataset|not a readable HDF5)",
    ):
        dataset.open_dataset(partial)
    # The next build removes the dead writer's file, then writes a complete one.
    with caplog.at_level(logging.WARNING, logger="egovel_jax.dataset"):
        dataset.build_dataset(out, {"train": [seq]}, cube_configs=SMALL, progress=False)
    assert f"removing {partial.name}, left by an interrupted build" in caplog.text
    assert not partial.exists() and not _leftovers(tmp_path, "ds.h5")
    with dataset.open_dataset(out) as ds:
        assert ds.num_frames("train") == 5
