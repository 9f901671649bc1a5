"""The default simulated set on disk: what it holds, what it needs, and its parallel writer.

`simulate_default_set` writes the paper's training and test sequences and one validation run per
training place (`default_set`) through `egovel_jax.sim.write.simulate_sequence`, several
sequences at a time in worker processes, after checking the disk can hold them (docs/simulator.md,
the disk plan).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..coloradar import sim_data_root
from ..coloradar.layout import SIM_TRUTH_FILE
from .calib import CALIB_SEED, ensure_calib, simulated_calib
from .config import DEFAULT_TEST_DURATION, DEFAULT_TRAIN_DURATION, TEST_DURATIONS, SimConfig
from .generate import TEST_SEQUENCES, TRAIN_SEQUENCES, VAL_SEQUENCES, SequenceSimulator
from .write import SimResult, simulate_sequence

__all__ = ["FRAME_BYTES", "default_set", "default_set_bytes", "simulate_default_set"]


def default_set(duration_scale: float = 1.0) -> list[tuple[str, float]]:
    """(sequence, duration) of the default simulated set: the paper's training and test
    sequences (these at the paper's lengths, `TEST_DURATIONS`) and one validation run per
    training place."""
    if not duration_scale > 0:
        raise ValueError(f"duration_scale: expected > 0, found {duration_scale}")
    return [
        (s, DEFAULT_TRAIN_DURATION * duration_scale) for s in TRAIN_SEQUENCES + VAL_SEQUENCES
    ] + [(s, TEST_DURATIONS.get(s, DEFAULT_TEST_DURATION) * duration_scale) for s in TEST_SEQUENCES]


#: Bytes of one ADC frame on disk (12 TX x 16 RX x 16 chirps x 256 samples x 2 int16).
FRAME_BYTES = 3_145_728


def default_set_bytes(duration_scale: float = 1.0) -> int:
    """Bytes the default set's ADC frames take (the rest of a sequence is under 1 % of it)."""
    return FRAME_BYTES * sum(
        SequenceSimulator.frame_count(SimConfig(duration=d)) for _, d in default_set(duration_scale)
    )


def _worker(args):
    name, out_root, config, force, calib_seed, queue = args
    cb = (lambda n: queue.put(n)) if queue is not None else None
    return simulate_sequence(
        name,
        out_root,
        config,
        force=force,
        progress=False,
        calib_seed=calib_seed,
        progress_callback=cb,
        threads=1,
    )


def simulate_default_set(
    out_root: str | os.PathLike | None = None,
    *,
    seed: int = 0,
    duration_scale: float = 1.0,
    workers: int | None = None,
    force: bool = False,
    progress: bool = True,
    calib_seed: int = CALIB_SEED,
) -> list[SimResult]:
    """Write the default set (`default_set`) under `out_root`, `workers` sequences at a time.

    Each worker process runs single-threaded BLAS (the frame synthesis is one batched matrix
    product per frame, so two processes on two cores beat one process with two threads).
    """
    out_root = Path(out_root) if out_root is not None else sim_data_root()
    jobs = default_set(duration_scale)
    _check_free_space(out_root, jobs, force)
    workers = min(workers or min(2, os.cpu_count() or 1), len(jobs))
    # The calib folder is shared: write (or check) it once before the workers start.
    ensure_calib(out_root, simulated_calib(calib_seed)[0], force=force)
    configs = [SimConfig(duration=d, seed=seed) for _, d in jobs]
    total = sum(SequenceSimulator.frame_count(c) for c in configs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="simulating default set", unit="frame")
    results: list[SimResult] = []
    if workers <= 1:
        for (name, _), cfg in zip(jobs, configs, strict=True):
            results.append(
                simulate_sequence(
                    name,
                    out_root,
                    cfg,
                    force=force,
                    progress=False,
                    calib_seed=calib_seed,
                    progress_callback=bar.update if bar is not None else None,
                )
            )
            if bar is not None and results[-1].reused:
                bar.update(results[-1].frames)
    else:
        results = _run_parallel(jobs, configs, out_root, force, calib_seed, workers, bar)
    if bar is not None:
        bar.close()
    return results


def _check_free_space(out_root: Path, jobs, force: bool) -> None:
    """Refuse to start a set the disk cannot hold (sequences already there are reused)."""
    need = 0
    for name, d in jobs:
        if force or not (out_root / name / SIM_TRUTH_FILE).is_file():
            need += FRAME_BYTES * SequenceSimulator.frame_count(SimConfig(duration=d))
    probe = out_root
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if need > free:
        raise OSError(
            f"{out_root}: the default set needs {need / 1e9:.1f} GB more of ADC frames, "
            f"{free / 1e9:.1f} GB free (docs/simulator.md: the disk plan; a smaller set with "
            f"--duration-scale)"
        )


def _run_parallel(jobs, configs, out_root, force, calib_seed, workers, bar):
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    saved = {
        k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    }
    for k in saved:
        os.environ[k] = "1"  # inherited by the spawned workers before they import numpy
    try:
        with ctx.Manager() as manager:
            q = manager.Queue()
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futures = [
                    pool.submit(_worker, (name, out_root, cfg, force, calib_seed, q))
                    for (name, _), cfg in zip(jobs, configs, strict=True)
                ]
                pending = set(futures)
                while pending:
                    try:
                        n = q.get(timeout=0.2)
                        if bar is not None:
                            bar.update(n)
                    except queue_mod.Empty:
                        pass
                    for f in [f for f in pending if f.done()]:
                        pending.discard(f)
                        res = f.result()  # re-raises a worker's exception here
                        if res.reused and bar is not None:
                            bar.update(res.frames)
                while True:  # drain the last updates
                    try:
                        n = q.get_nowait()
                        if bar is not None:
                            bar.update(n)
                    except queue_mod.Empty:
                        break
                return [f.result() for f in futures]
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
