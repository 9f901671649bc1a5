"""Test-wide JAX settings.

Strict dtype promotion and rank-promotion errors catch the two silent bugs this code base is most
exposed to: a complex array cast to real (dropping the imaginary part) and a (N,) vs (N, 1)
broadcast that quietly produces an (N, N) array.

Compiling, not running, is most of the suite's time. The session gets a persistent compilation
cache in a fresh folder, shared by the xdist workers, which tests/faults also hands to its
subprocesses: a process that
compiles a program that this process or another one already compiled (the tiny network's
training step: compiled here, then by each training subprocess) loads the executable instead.
It is XLA's same binary, so results are bit-identical. This process stores only programs that
take over a second to compile, so the many small eager-op compilations skip the disk write.
"""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

# A fresh folder per session: nothing carries over between runs, so a run's timings and results
# never depend on an earlier one. Set before anything compiles (JAX reads it once). Under xdist
# the controller loads this file before it starts its workers, which inherit the folder through
# the environment and share it (a program one worker compiled, the other loads); the
# process that made the folder removes it.
_CACHE_ENV = "EGOVEL_JAX_TEST_XLA_CACHE"
COMPILATION_CACHE = os.environ.get(_CACHE_ENV) or ""
if not Path(COMPILATION_CACHE or ".missing").is_dir():
    COMPILATION_CACHE = tempfile.mkdtemp(prefix="egovel-jax-tests-xla-")
    os.environ[_CACHE_ENV] = COMPILATION_CACHE
    atexit.register(shutil.rmtree, COMPILATION_CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", COMPILATION_CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture
def x64():
    """Run a test body with 64-bit JAX types (filter numerics compared to float64 references)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(0)


# --- xdist: the heaviest files first ------------------------------------------------------------

# `make test` runs two workers with --dist loadfile --no-loadscope-reorder: each file runs on one
# worker (its module fixtures once), files handed out in collection order. These files take
# 30-190 s each on 2 cores (measured with --durations=0), so they are collected first, longest
# first, and the many short files fill in around them; unlisted files keep their usual order.
HEAVY_FIRST = (
    "tests/test_pipeline.py",
    "tests/test_ekf.py",
    "tests/test_sigma_calibration.py",
    "tests/faults/test_fault_training.py",
    "tests/test_train.py",
    "tests/test_fusion_matrix.py",
    "tests/test_ekf_updates.py",
    "tests/test_train_microbatch.py",
    "tests/test_bench.py",
    "tests/test_nn_model.py",
    "tests/test_conventions.py",
    "tests/test_ekf_optimized.py",
    "tests/faults/test_fault_cube_build.py",
    "tests/test_imu_noise_floor.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(HEAVY_FIRST)}
    root = Path(config.rootpath)

    def key(item):
        rel = Path(item.fspath).relative_to(root).as_posix()
        return rank.get(rel, len(HEAVY_FIRST))

    items.sort(key=key)  # stable: the order within a file, and among the others, is kept
