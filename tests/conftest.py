"""Test-wide JAX settings.

Strict dtype promotion and rank-promotion errors catch the two silent bugs this code base is most
exposed to: a complex array cast to real (dropping the imaginary part) and a (N,) vs (N, 1)
broadcast that quietly produces an (N, N) array.

Compiling, not running, is most of the suite's time. The session gets a persistent compilation
cache in a fresh folder, which tests/faults also hands to its subprocesses: a process that
compiles a program that this process or another one already compiled (the tiny network's
training step: compiled here, then by each training subprocess) loads the executable instead.
It is XLA's same binary, so results are bit-identical. This process stores only programs that
take over a second to compile, so the many small eager-op compilations skip the disk write.
"""

import atexit
import shutil
import tempfile

import jax
import numpy as np
import pytest

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

# A fresh folder per session: nothing carries over between runs, so a run's timings and results
# never depend on an earlier one. Set before anything compiles (JAX reads it once).
COMPILATION_CACHE = tempfile.mkdtemp(prefix="egovel-jax-tests-xla-")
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
