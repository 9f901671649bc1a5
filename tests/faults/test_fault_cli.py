"""The command-line entry points on damaged input: exit code != 0, one `error:` line naming
the file, no traceback (docs/design.md §11).

A few run as real subprocesses (`python -m experiments.X`, started together); the other cases
call the same `main(argv)` in-process, which is what the subprocess runs, without the ~4 s of
imports each.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from coloradar_fixtures import write_small_sequence

from egovel_jax import coloradar as cr
from egovel_jax.coloradar import layout
from experiments import build_dataset as build_cli
from experiments import simulate as simulate_cli
from experiments import train as train_cli

from .conftest import assert_one_line_error, finish, start_python


def _one_line(capsys, rc: int, *names: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


# --- subprocesses -----------------------------------------------------------------------------
# Each `python -m experiments.X` spends ~4 s importing before it reaches its input, so one module
# fixture prepares the three damaged inputs and starts the three processes together (a second
# core runs them side by side); each test then checks its own process.


class CliRun(NamedTuple):
    proc: subprocess.CompletedProcess
    root: Path  # the case's folder: the sequence(s), the run and the output path inside it


def _fuse_on_a_missing_frame(root: Path) -> list[str]:
    seq = write_small_sequence(root, np.random.default_rng(0))[0]
    (seq / layout.ADC_DATA_DIR / "frame_2.bin").unlink()
    run = root / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")  # past the "no trained model" check: the data fails
    return ["-m", "experiments.fuse", "--seq", str(seq), "--checkpoint", str(run),
            "--out", str(root / "out"), "--no-progress"]  # fmt: skip


def _build_dataset_on_a_truncated_frame(root: Path) -> list[str]:
    seq = write_small_sequence(root, np.random.default_rng(0))[0]
    calib = cr.read_calib(root / "calib")
    others = [
        write_small_sequence(root, np.random.default_rng(i), name=name, calib=calib)[0]
        for i, name in enumerate(("outdoors_run7", "outdoors_run2"))
    ]
    frame = seq / layout.ADC_DATA_DIR / "frame_3.bin"
    frame.write_bytes(frame.read_bytes()[:-2])
    return ["-m", "experiments.build_dataset", "--train", str(seq), "--val", str(others[0]),
            "--test", str(others[1]), "--out", str(root / "ds.h5")]  # fmt: skip


def _train_on_a_missing_dataset(root: Path) -> list[str]:
    data, out = root / "nothing.h5", root / "run"
    return ["-m", "experiments.train", "--data", str(data), "--out", str(out)]


SUBPROCESS_CASES = {
    "fuse": _fuse_on_a_missing_frame,
    "build_dataset": _build_dataset_on_a_truncated_frame,
    "train": _train_on_a_missing_dataset,
}


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory) -> dict[str, CliRun]:
    roots = {name: tmp_path_factory.mktemp(name) for name in SUBPROCESS_CASES}
    args = {name: make(roots[name]) for name, make in SUBPROCESS_CASES.items()}
    procs = {name: start_python(a) for name, a in args.items()}
    try:
        return {name: CliRun(finish(proc), roots[name]) for name, proc in procs.items()}
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


def test_fuse_cli_on_a_sequence_with_a_missing_frame(cli_runs):
    proc, root = cli_runs["fuse"]
    adc_dir = root / "outdoors_run0" / layout.ADC_DATA_DIR
    line = assert_one_line_error(proc, str(adc_dir), "frame_2.bin")
    assert "is missing" in line
    assert not (root / "out").exists()


def test_build_dataset_cli_on_a_truncated_frame(cli_runs):
    proc, root = cli_runs["build_dataset"]
    frame = root / "outdoors_run0" / layout.ADC_DATA_DIR / "frame_3.bin"
    line = assert_one_line_error(proc, str(frame))
    assert "ADC frame of 6142 bytes, expected 6144" in line
    assert not (root / "ds.h5").exists() and not list(root.glob(".ds.h5*"))


def test_train_cli_on_a_missing_dataset(cli_runs):
    proc, root = cli_runs["train"]
    assert_one_line_error(proc, str(root / "nothing.h5"))


# --- in-process main(argv) --------------------------------------------------------------------


def test_train_cli_on_a_damaged_dataset(tmp_path, capsys):
    data = tmp_path / "junk.h5"
    data.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)  # an HDF5 signature, then nothing
    rc = train_cli.main(["--data", str(data), "--out", str(tmp_path / "run"), "--no-progress"])
    _one_line(capsys, rc, str(data), "not a readable HDF5 file")


def test_build_dataset_cli_refuses_to_reuse_a_damaged_file(small_seq, tmp_path, capsys):
    out = tmp_path / "ds.h5"
    out.write_bytes(b"half a dataset")
    rc = build_cli.main(["--train", str(small_seq), "--out", str(out)])
    line = _one_line(capsys, rc, str(out))
    assert "exists but cannot be reused" in line and "--force" in line


def test_build_dataset_cli_on_an_unknown_sequence_name(tmp_path, capsys):
    out = str(tmp_path / "x.h5")
    rc = build_cli.main(["--root", str(tmp_path), "--train", "kitchen3", "--out", out])
    _one_line(capsys, rc, "unknown Coloradar sequence 'kitchen3'")


def test_build_dataset_cli_on_a_sequence_without_calib(small_seq, tmp_path, capsys):
    (small_seq.parent / "calib").rename(tmp_path / "elsewhere")
    rc = build_cli.main(["--train", str(small_seq), "--out", str(tmp_path / "ds.h5")])
    _one_line(capsys, rc, "no calib/ folder for", str(small_seq))


def test_simulate_cli_on_an_unknown_name_and_an_unwritable_output(tmp_path, capsys):
    rc = simulate_cli.main(["--seq", "kitchen3", "--out", str(tmp_path), "--no-progress"])
    _one_line(capsys, rc, "unknown Coloradar sequence 'kitchen3'")
    (tmp_path / "file").write_text("x")
    rc = simulate_cli.main(
        ["--seq", "outdoor0", "--duration", "0.4", "--out", str(tmp_path / "file" / "sim"),
         "--no-progress"]
    )  # fmt: skip
    _one_line(capsys, rc, str(tmp_path / "file"))
