"""The command-line entry points on damaged input: exit code != 0, one `error:` line naming
the file, no traceback (DESIGN 11).

A few run as real subprocesses (`python -m experiments.X`); the other cases call the same
`main(argv)` in-process, which is what the subprocess runs, without the ~4 s of imports each.
"""

from __future__ import annotations

import numpy as np
from coloradar_fixtures import write_small_sequence

from egovel_jax import coloradar as cr
from egovel_jax.coloradar import layout
from experiments import build_dataset as build_cli
from experiments import simulate as simulate_cli
from experiments import train as train_cli

from .conftest import assert_one_line_error, run_python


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


def test_fuse_cli_on_a_sequence_with_a_missing_frame(small_seq, tmp_path):
    (small_seq / layout.ADC_DATA_DIR / "frame_2.bin").unlink()
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")  # past the "no trained model" check: the data fails
    proc = run_python(
        ["-m", "experiments.fuse", "--seq", str(small_seq), "--checkpoint", str(run),
         "--out", str(tmp_path / "out"), "--no-progress"]
    )  # fmt: skip
    line = assert_one_line_error(proc, str(small_seq / layout.ADC_DATA_DIR), "frame_2.bin")
    assert "is missing" in line
    assert not (tmp_path / "out").exists()


def test_build_dataset_cli_on_a_truncated_frame(small_seq, tmp_path):
    calib = cr.read_calib(tmp_path / "calib")
    others = [
        write_small_sequence(tmp_path, np.random.default_rng(i), name=name, calib=calib)[0]
        for i, name in enumerate(("outdoors_run7", "outdoors_run2"))
    ]
    frame = small_seq / layout.ADC_DATA_DIR / "frame_3.bin"
    frame.write_bytes(frame.read_bytes()[:-2])
    out = tmp_path / "ds.h5"
    proc = run_python(
        ["-m", "experiments.build_dataset", "--train", str(small_seq), "--val", str(others[0]),
         "--test", str(others[1]), "--out", str(out)]
    )  # fmt: skip
    line = assert_one_line_error(proc, str(frame))
    assert "ADC frame of 6142 bytes, expected 6144" in line
    assert not out.exists() and not list(tmp_path.glob(".ds.h5*"))


def test_train_cli_on_a_missing_dataset(tmp_path):
    data = tmp_path / "nothing.h5"
    proc = run_python(
        ["-m", "experiments.train", "--data", str(data), "--out", str(tmp_path / "run")]
    )
    assert_one_line_error(proc, str(data))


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
