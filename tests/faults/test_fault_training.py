"""Training under faults (docs/design.md §6, §11): a SIGKILL mid-epoch, damaged checkpoints, an
unwritable output folder and a full disk.

The kill test runs a small training script (a tiny CV-RDCNet on `train.synthetic_source`) as a
subprocess, kills it with SIGKILL inside epoch 2 (after epoch 1's checkpoint), resumes it in a
new process with `resume=True` (what `experiments.train --resume` does) and requires the final
metrics JSONL (timing fields aside) and the parameters to equal those of an uninterrupted run
(the same training, in the test process) bit for bit.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import pytest

from egovel_jax import checkpoint as ckpt
from egovel_jax import dataset as D
from egovel_jax import inference as I
from egovel_jax import train as T
from egovel_jax.nn.config import ModelConfig

from .conftest import finish, kill_when, run_python, start_python

EPOCHS = 3
TIMING = ("train_seconds", "train_samples_per_s", "epoch_seconds")
MODEL = ModelConfig(
    name="tiny", num_blocks=1, block_channels=4, extractor_channels=4, head_channels=2,
    spatial_kernel=(3, 3), dropout_rate=0.1,
)  # fmt: skip
CONFIG = I.RunConfig(
    "tiny", MODEL, I.TrainConfig(batch_size=8, learning_rate=1e-2, epochs=EPOCHS, patience=10)
)

TRAIN_SCRIPT = '''
"""Train the tiny test model; --pause-at EPOCH:BATCH stops there (for the parent to kill);
--start-when FILE waits, after the imports, until FILE exists."""
import argparse, logging, pathlib, time

p = argparse.ArgumentParser()
p.add_argument("out")
p.add_argument("--epochs", type=int, default=3)
p.add_argument("--resume", action="store_true")
p.add_argument("--pause-at", default=None)
p.add_argument("--start-when", default=None)
a = p.parse_args()
logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
logging.getLogger("absl").setLevel(logging.ERROR)

from egovel_jax import dataset as D, inference as I, train as T
from egovel_jax.nn.config import ModelConfig

MODEL = ModelConfig(name="tiny", num_blocks=1, block_channels=4, extractor_channels=4,
                    head_channels=2, spatial_kernel=(3, 3), dropout_rate=0.1)
CONFIG = I.RunConfig("tiny", MODEL, I.TrainConfig(batch_size=8, learning_rate=1e-2,
                                                   epochs=a.epochs, patience=10))
source = D.synthetic_source(40, (4, 8, 8), seed=0)


class Pausing:
    """The source, except that it writes OUT.paused and sleeps at one training batch."""

    def __init__(self, inner, epoch, batch):
        self.inner, self.epoch, self.batch = inner, epoch, batch

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def batches(self, split, batch_size, *, shuffle, seed, epoch):
        it = self.inner.batches(split, batch_size, shuffle=shuffle, seed=seed, epoch=epoch)
        for i, b in enumerate(it):
            if split == "train" and epoch == self.epoch and i == self.batch:
                pathlib.Path(a.out + ".paused").write_text(f"epoch {epoch} batch {i}")
                time.sleep(600)
            yield b


if a.pause_at:
    epoch, batch = (int(x) for x in a.pause_at.split(":"))
    source = Pausing(source, epoch, batch)
while a.start_when and not pathlib.Path(a.start_when).exists():  # imported; wait for the go
    time.sleep(0.02)
T.train(CONFIG, source, a.out, seed=0, resume=a.resume, progress=False)
'''


class Runs(NamedTuple):
    script: Path
    uninterrupted: Path
    killed_dirs: tuple[list[int], list[dict]]  # (checkpoint steps, metrics) at the kill
    resumed: Path
    root: Path


def _metrics(run_dir: Path) -> list[dict]:
    lines = (run_dir / T.METRICS_FILE).read_text().splitlines()
    return [{k: v for k, v in json.loads(ln).items() if k not in TIMING} for ln in lines]


def _leaves(run_dir: Path, which="latest"):
    model = I.load_trained_model(run_dir, which=which)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((model.params, model.batch_stats))]


def _assert_same_run(a: Path, b: Path):
    ma, mb = _metrics(a), _metrics(b)
    assert [r["epoch"] for r in ma] == list(range(1, EPOCHS + 1))
    assert ma == mb  # every loss, MAE and step count, exactly
    la, lb = _leaves(a), _leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()


@pytest.fixture(scope="module")
def runs(tmp_path_factory, jax_cache) -> Runs:
    root = tmp_path_factory.mktemp("train_faults")
    script = root / "train_tiny.py"
    script.write_text(TRAIN_SCRIPT)
    a, b = root / "uninterrupted", root / "killed"
    go_kill, go_resume = root / "kill.go", root / "resume.go"
    # Both subprocesses start now and spend their ~4 s of imports beside the reference run
    # below (a second core), then wait for their go file: the resumed process looks at the
    # killed run's folder only after the kill.
    args = [str(script), str(b), "--epochs", str(EPOCHS)]
    killed = start_python(
        [*args, "--pause-at", "2:2", "--start-when", str(go_kill)], jax_cache=jax_cache
    )
    resumed = start_python([*args, "--resume", "--start-when", str(go_resume)], jax_cache=jax_cache)
    try:
        # The reference run trains in this process (what the script does); its compiled steps
        # land in the session's compilation cache, from which both subprocesses load the very
        # same executables instead of compiling them again.
        T.train(CONFIG, D.synthetic_source(40, (4, 8, 8), seed=0), a, seed=0, progress=False)
        go_kill.touch()
        kill_when(killed, Path(str(b) + ".paused"))
        at_kill = (
            sorted(int(p.name) for p in (b / ckpt.STEPS_DIR).iterdir() if p.name.isdigit()),
            _metrics(b),
        )
        go_resume.touch()
        done = finish(resumed)
    finally:
        for proc in (killed, resumed):
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert done.returncode == 0, done.stderr
    return Runs(script, a, at_kill, b, root)


def test_sigkill_mid_epoch_then_resume_ends_like_an_uninterrupted_run(runs):
    steps, metrics = runs.killed_dirs
    # Killed inside epoch 2, after two of its training steps: only epoch 1 was complete.
    assert steps == [1] and [r["epoch"] for r in metrics] == [1]
    _assert_same_run(runs.uninterrupted, runs.resumed)


def _damage_truncate(step: Path):
    f = max((step / "model" / "ocdbt.process_0" / "d").iterdir(), key=lambda p: p.stat().st_size)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _damage_flip_one_bit(step: Path):
    f = max((step / "model" / "ocdbt.process_0" / "d").iterdir(), key=lambda p: p.stat().st_size)
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0x01
    f.write_bytes(bytes(b))


def _damage_metadata(step: Path):
    (step / "model" / "_METADATA").write_text('{"tree_metadata": garbage')


def _damage_delete_file(step: Path):
    (step / "train" / "manifest.ocdbt").unlink()


def _damage_empty_every_file(step: Path):
    for f in step.rglob("*"):
        if f.is_file():
            f.write_bytes(b"")


DAMAGE = {
    "truncate": (_damage_truncate, r"model/ocdbt\.process_0/d/\w+: \d+ bytes, saved with \d+"),
    "flip_one_bit": (_damage_flip_one_bit, r"content differs from what was saved \(SHA-256"),
    "metadata": (_damage_metadata, r"model/_METADATA: \d+ bytes, saved with|content differs"),
    "delete_file": (_damage_delete_file, r"train/manifest\.ocdbt: missing \(saved with \d+"),
    "empty_every_file": (_damage_empty_every_file, r": 0 bytes, saved with \d+"),
}


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _tree_state(root: Path):
    return sorted((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*"))


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_damaged_latest_checkpoint_falls_back_to_the_previous_with_a_warning(
    kind, runs, tmp_path, caplog
):
    damage, why = DAMAGE[kind]
    run = _copy_run(runs.uninterrupted, tmp_path / "run")
    steps_dir = run / ckpt.STEPS_DIR
    best = max(r["epoch"] for r in _metrics(run) if r["best"])
    kept = sorted(int(p.name) for p in steps_dir.iterdir())
    assert kept == sorted({best, EPOCHS - 1, EPOCHS})  # orbax keeps the two latest and the best
    damage(steps_dir / str(EPOCHS))
    before = _tree_state(run)
    _, params, batch_stats = I.abstract_model(MODEL.with_input_shape((4, 8, 8)))
    with caplog.at_level(logging.WARNING, logger="egovel_jax.checkpoint"):
        with ckpt.RunCheckpoints(run, read_only=True) as store:
            out = store.restore(
                "latest", model_target={"params": params, "batch_stats": batch_stats}
            )
    assert out["step"] == EPOCHS - 1
    assert f"checkpoint step {EPOCHS} is damaged" in caplog.text
    assert re.search(why, caplog.text), caplog.text
    assert f"restored step {EPOCHS - 1} instead of the damaged latest step {EPOCHS}" in caplog.text
    # The fallback is the real epoch-2 state: its history is the run's first two epochs.
    history = [{k: v for k, v in r.items() if k not in TIMING} for r in out["progress"]["history"]]
    assert history == _metrics(runs.uninterrupted)[: EPOCHS - 1]
    # Read-only: nothing moved or written. "best" is refused when it is the damaged step, or
    # when the damage hides which step is best (orbax could not even read the step's metrics).
    assert _tree_state(run) == before
    if best == EPOCHS or kind == "empty_every_file":
        with pytest.raises(
            ckpt.DamagedCheckpointError,
            match=rf"checkpoints(/{EPOCHS}/|: step\(s\) \[{EPOCHS}\] are damaged)",
        ):
            I.load_trained_model(run, which="best")
    else:
        I.load_trained_model(run, which="best")  # an intact earlier step


def test_every_checkpoint_damaged_is_an_error(runs, tmp_path):
    run = _copy_run(runs.uninterrupted, tmp_path / "run")
    for step in (run / ckpt.STEPS_DIR).iterdir():
        _damage_flip_one_bit(step)
    with pytest.raises(ckpt.DamagedCheckpointError, match=r"every checkpoint is damaged"):
        I.load_trained_model(run, which="latest")


@pytest.mark.slow  # one more training subprocess (~10 s); the fallback itself is tested above
def test_resume_from_a_damaged_latest_checkpoint_ends_like_an_uninterrupted_run(
    runs, tmp_path, jax_cache
):
    run = _copy_run(runs.uninterrupted, tmp_path / "run")
    _damage_flip_one_bit(run / ckpt.STEPS_DIR / str(EPOCHS))
    proc = run_python(
        [str(runs.script), str(run), "--epochs", str(EPOCHS), "--resume"], jax_cache=jax_cache
    )
    assert proc.returncode == 0, proc.stderr
    assert f"restored step {EPOCHS - 1} instead of the damaged latest step {EPOCHS}" in (
        proc.stderr
    )
    moved = list((run / ckpt.DAMAGED_DIR).iterdir())
    assert len(moved) == 1 and moved[0].name.startswith(f"{EPOCHS}-")
    _assert_same_run(runs.uninterrupted, run)


# --- the output folder ------------------------------------------------------------------------


def _no_training(*args, **kwargs):
    raise AssertionError("a training step ran although the output folder is unusable")


def _unwritable(kind: str, tmp_path: Path, monkeypatch) -> Path:
    """An output path whose folder cannot be created.

    "read_only_parent": the parent is mode 0o500. Root ignores permission bits (and the CI runs
    as root), so there the kernel's answer to a non-root user, EACCES from mkdir(2) in that
    parent, is given by `os.mkdir` itself; as any other user the chmod alone refuses it.
    """
    if kind == "under_a_regular_file":
        (tmp_path / "not_a_folder").write_text("x")
        return tmp_path / "not_a_folder" / "run"
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    if os.geteuid() == 0:
        real_mkdir = os.mkdir

        def mkdir(path, *args, **kwargs):
            if Path(path).parent == locked:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
            return real_mkdir(path, *args, **kwargs)

        monkeypatch.setattr(os, "mkdir", mkdir)
    return locked / "run"


@pytest.mark.parametrize("kind", ["under_a_regular_file", "read_only_parent"])
def test_unwritable_output_folder_is_reported_before_training(kind, tmp_path, monkeypatch):
    out = _unwritable(kind, tmp_path, monkeypatch)
    monkeypatch.setattr(T, "train_step", _no_training)
    try:
        with pytest.raises(
            ckpt.OutputDirError, match=rf"{re.escape(str(out))}: cannot create the output"
        ):
            T.train(CONFIG, D.synthetic_source(16, (4, 8, 8)), out, progress=False)
        with pytest.raises(
            ckpt.OutputDirError, match=rf"{re.escape(str(out))}: cannot create the output"
        ):
            ckpt.RunCheckpoints(out)
        assert not out.exists()
    finally:
        if kind == "read_only_parent":
            out.parent.chmod(0o700)


def test_output_folder_that_cannot_take_a_file_is_reported(tmp_path, monkeypatch):
    # A folder that exists but refuses files (a read-only mount, a quota): the write test fails.
    out = tmp_path / "run"
    out.mkdir()

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(ckpt.tempfile, "mkstemp", refuse)
    monkeypatch.setattr(T, "train_step", _no_training)
    with pytest.raises(
        ckpt.OutputDirError, match=rf"{re.escape(str(out))}: the output folder is not writable"
    ):
        T.train(CONFIG, D.synthetic_source(16, (4, 8, 8)), out, progress=False)
    assert list(out.iterdir()) == []


def _full_disk(free_bytes: int):
    real = shutil.disk_usage

    def usage(path):
        total, used, _ = real(path)
        return shutil._ntuple_diskusage(total, total - free_bytes, free_bytes)

    return usage


def test_full_disk_is_reported_before_training(tmp_path, monkeypatch):
    out = tmp_path / "run"
    monkeypatch.setattr(shutil, "disk_usage", _full_disk(1 << 20))
    monkeypatch.setattr(T, "train_step", _no_training)
    with pytest.raises(
        ckpt.OutputDirError,
        match=rf"{re.escape(str(out))}: only 1\.0 MiB free on its disk, expected at least "
        r"64\.0 MiB",
    ):
        T.train(CONFIG, D.synthetic_source(16, (4, 8, 8)), out, progress=False)
    assert not (out / ckpt.CONFIG_FILE).exists() and not (out / ckpt.STEPS_DIR).exists()


def test_a_save_that_cannot_fit_is_refused_and_leaves_the_last_step(tmp_path, monkeypatch):
    tree = {"w": np.ones((256, 256), np.float32)}
    with ckpt.RunCheckpoints(tmp_path / "run") as store:
        store.save(1, model=tree, train={"step": np.int32(1)}, progress={}, val_loss=1.0)
        monkeypatch.setattr(shutil, "disk_usage", _full_disk(100 << 10))
        with pytest.raises(
            ckpt.OutputDirError,
            match=r"only 0\.1 MiB free on its disk, about 16\.\d MiB needed to save checkpoint "
            r"2; the last complete checkpoint is step 1",
        ):
            store.save(2, model=tree, train={"step": np.int32(2)}, progress={}, val_loss=0.5)
        assert store.all_steps() == [1]
    monkeypatch.undo()
    with ckpt.RunCheckpoints(tmp_path / "run", read_only=True) as store:
        out = store.restore("latest", model_target=tree)
    np.testing.assert_array_equal(out["model"]["w"], tree["w"])
