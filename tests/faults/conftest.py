"""Shared pieces of the fault suite: a small valid sequence to damage, and CLI subprocesses.

Subprocesses run with the repository root as working directory and the session's JAX
compilation cache (the one tests/conftest.py sets up for the test process), so that a process
that compiles a program this process or an earlier subprocess already compiled (the training
step) loads it instead of compiling again (a bit-identical executable, so results are exact).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from coloradar_fixtures import write_small_sequence

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def small_seq(tmp_path):
    """A valid 5-frame sequence `tmp_path/outdoors_run0` with `tmp_path/calib` beside it."""
    seq_dir, calib, frames, imu, gt, radar_t = write_small_sequence(
        tmp_path, np.random.default_rng(0)
    )
    return seq_dir


@pytest.fixture(scope="session")
def jax_cache() -> Path:
    """The test session's persistent compilation cache (tests/conftest.py), handed to the
    subprocesses too: a program compiled in this process or in an earlier subprocess loads."""
    return Path(jax.config.jax_compilation_cache_dir)


def subprocess_env(jax_cache: Path | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("EGOVEL_TRACEBACK", None)
    if jax_cache is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = str(jax_cache)
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    return env


def run_python(args: list[str], *, jax_cache: Path | None = None, timeout: float = 240):
    """`python ARGS` from the repository root; returns the CompletedProcess (text)."""
    return subprocess.run(
        [sys.executable, *args],
        cwd=REPO,
        env=subprocess_env(jax_cache),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def start_python(args: list[str], *, jax_cache: Path | None = None) -> subprocess.Popen:
    """Start `python ARGS` from the repository root (stdout and stderr piped, as text)."""
    return subprocess.Popen(
        [sys.executable, *args],
        cwd=REPO,
        env=subprocess_env(jax_cache),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc: subprocess.Popen, *, timeout: float = 240) -> subprocess.CompletedProcess:
    """Wait for a started process; its CompletedProcess (killed if it runs past `timeout`)."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def kill_when(proc: subprocess.Popen, marker: Path, *, timeout: float = 240):
    """SIGKILL a started process once `marker` exists; returns its (stdout, stderr)."""
    deadline = time.monotonic() + timeout
    try:
        while not marker.exists():
            if proc.poll() is not None:
                out, err = proc.communicate()
                pytest.fail(f"process ended (rc {proc.returncode}) before {marker}:\n{err}")
            if time.monotonic() > deadline:
                pytest.fail(f"{marker} did not appear within {timeout} s")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    return out, err


def assert_one_line_error(proc: subprocess.CompletedProcess, *names: str) -> str:
    """Exit code != 0, no traceback, exactly one `error:` line, naming every one of `names`."""
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    for name in names:
        assert name in errors[0], (name, errors[0])
    return errors[0]
