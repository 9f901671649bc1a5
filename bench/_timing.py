"""Shared timing and bookkeeping for the benchmarks (bench/*.py).

Every figure is a wall-clock time from `time.perf_counter` around a call that has finished
(JAX results are waited for with `jax.block_until_ready`), repeated after warm-up calls (the
first compiles), and reported as its median with the spread of the repeats: the interquartile
range and the minimum and maximum. Speeds are derived from the median.

The machine these run on is usually shared with other jobs, so the record carries the load
averages (`os.getloadavg()`) at the start and end of each benchmark: a 1-minute load above the
core count means the timings were taken while other processes competed for the cores.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = [
    "Timing",
    "jax_block",
    "time_call",
    "summarize",
    "time_interleaved",
    "wrap",
    "machine_info",
    "versions",
    "load_average",
    "write_json",
    "now_utc",
]


class Timing(dict):
    """Seconds per call of one measurement: median, quartiles, min, max and the repeats.

    A dict (so it serialises to JSON as is) with keys `median_s`, `q1_s`, `q3_s`, `iqr_s`,
    `min_s`, `max_s`, `repeats`, `warmup`, `first_call_s` (the first call, compilation included).
    """

    @property
    def median(self) -> float:
        return self["median_s"]

    def rate(self, items_per_call: float) -> float:
        """Items per second at the median time."""
        return items_per_call / self["median_s"]


def time_call(fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1, block=None) -> Timing:
    """Time `fn()` `repeats` times after `warmup` calls; `block(result)` waits for the result.

    The first warm-up call's time is kept as `first_call_s` (for a jitted function it includes
    tracing and compilation).

    Raises:
        ValueError: repeats < 1 or warmup < 0.
    """
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, found {repeats}")
    if warmup < 0:
        raise ValueError(f"warmup: expected >= 0, found {warmup}")
    wait = block if block is not None else (lambda r: r)
    first = None
    for i in range(warmup):
        t0 = time.perf_counter()
        wait(fn())
        if i == 0:
            first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        wait(fn())
        times.append(time.perf_counter() - t0)
    return summarize(times, repeats, warmup, first)


def summarize(times, repeats, warmup, first) -> Timing:
    t = np.asarray(times)
    q1, med, q3 = np.percentile(t, [25, 50, 75])
    return Timing(
        median_s=float(med),
        q1_s=float(q1),
        q3_s=float(q3),
        iqr_s=float(q3 - q1),
        min_s=float(t.min()),
        max_s=float(t.max()),
        repeats=int(repeats),
        warmup=int(warmup),
        first_call_s=None if first is None else float(first),
    )


def time_interleaved(
    fns: dict[str, Callable[[], object]], *, repeats: int = 5, warmup: int = 1, block=None
) -> dict[str, Timing]:
    """Time several calls in alternation (round i calls each once), for ratios between them.

    On a machine shared with other jobs the load changes over seconds; alternating the calls
    exposes each to the same conditions, so their ratio is steadier than that of timings taken
    one after the other.
    """
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, found {repeats}")
    wait = block if block is not None else (lambda r: r)
    first: dict[str, float | None] = {k: None for k in fns}
    for i in range(warmup):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            wait(fn())
            if i == 0:
                first[k] = time.perf_counter() - t0
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            wait(fn())
            times[k].append(time.perf_counter() - t0)
    return {k: summarize(times[k], repeats, warmup, first[k]) for k in fns}


def jax_block(result):
    """Wait for every array in a JAX result pytree."""
    import jax

    return jax.block_until_ready(result)


def load_average() -> list[float]:
    """(1, 5, 15)-minute load averages."""
    return [float(x) for x in os.getloadavg()]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """CPU model, logical cores, OS and Python build."""
    return {
        "cpu_model": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
    }


def versions() -> dict:
    """Versions of the numerical stack."""
    import flax
    import jax
    import jaxlib

    out = {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "flax": flax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
    }
    try:
        import filterpy

        out["filterpy"] = filterpy.__version__
    except ImportError:
        out["filterpy"] = None
    return out


def now_utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def write_json(path: str | os.PathLike, obj: dict) -> None:
    """Write `obj` as indented JSON (NaN/inf are refused: every figure must be a number)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False) + "\n")
    tmp.replace(path)


def wrap(name: str, fn: Callable[[], dict]) -> dict:
    """Run one benchmark body and wrap its figures with date, load averages and wall time."""
    start = now_utc()
    load0 = load_average()
    t0 = time.perf_counter()
    figures = fn()
    return {
        "benchmark": name,
        "date": start,
        "load_average_start": load0,
        "load_average_end": load_average(),
        "wall_s": time.perf_counter() - t0,
        "machine": machine_info(),
        "versions": versions(),
        **figures,
    }
