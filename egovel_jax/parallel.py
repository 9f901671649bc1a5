"""Data parallelism and fixed-size batches: the mesh, sharded arrays, padding, the batch loop.

This module exists to keep how arrays are laid out over devices, and how frames are cut into
fixed-size batches, apart from what training and prediction compute. Training and evaluation
(`egovel_jax.train`) run data-parallel over a 1-D `jax.sharding.Mesh` with axis "data": each
batch is split along its first axis (`shard_batch`), parameters and optimiser state are
replicated (`replicate`), and XLA inserts the reductions. Under `jax.distributed.initialize`
every process passes the same global batch and contributes its own slice; `to_host` gathers a
sharded result back onto every process.

Every loop over frames in batches in the package goes through `row_batches`, and every short
final batch is zero-padded by `pad_rows` (`pad_batch` adds the weight-0 mask training needs;
`map_batches` runs a function on padded batches and cuts the padding off again), so a run
compiles one train step, one eval step and one prediction function.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

if TYPE_CHECKING:  # dataset imports this module
    from .dataset import Batch


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis "data" over `devices` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, P()))


def shard_batch(mesh: Mesh, *arrays: np.ndarray) -> list[jax.Array]:
    """Global-batch numpy arrays -> arrays split over the "data" axis.

    Every process passes the same global batch and contributes its own slice (so the same call
    works on one host and, after `jax.distributed.initialize`, on many).
    """
    sharding = NamedSharding(mesh, P("data"))
    n_proc, proc = jax.process_count(), jax.process_index()
    out = []
    for a in arrays:
        local = a.shape[0] // n_proc
        out.append(
            jax.make_array_from_process_local_data(
                sharding, a[proc * local : (proc + 1) * local], a.shape
            )
        )
    return out


def to_host(x: jax.Array) -> np.ndarray:
    """A (possibly multi-host sharded) array as one numpy array on every process."""
    if jax.process_count() == 1:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def row_batches(rows: np.ndarray, batch_size: int) -> Iterator[np.ndarray]:
    """Consecutive chunks of `rows` of `batch_size` (the last may be short)."""
    for start in range(0, len(rows), batch_size):
        yield rows[start : start + batch_size]


def pad_rows(array: np.ndarray, size: int, dtype=None) -> np.ndarray:
    """`array` with zero rows appended along its first axis up to `size` rows."""
    array = np.asarray(array, dtype)
    n = array.shape[0]
    if n > size:
        raise ValueError(f"{n} rows do not fit a batch of {size}")
    if n == size:
        return array
    return np.concatenate([array, np.zeros((size - n,) + array.shape[1:], array.dtype)])


def pad_batch(batch: Batch, batch_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Pad to `batch_size` rows with zero cubes and weight 0; returns cube, velocity, weight, n."""
    n = int(batch.cube.shape[0])
    if n > batch_size or n == 0:
        raise ValueError(f"batch has {n} frames; expected 1..{batch_size}")
    cube = pad_rows(batch.cube, batch_size, np.complex64)
    velocity = pad_rows(batch.velocity, batch_size, np.float32)
    weight = pad_rows(np.ones((n,), np.float32), batch_size)
    return cube, velocity, weight, n


def map_batches(
    fn: Callable[[np.ndarray], tuple], x: np.ndarray, batch_size: int
) -> tuple[np.ndarray, ...]:
    """`fn` over `x` in batches of exactly `batch_size` rows (the tail zero-padded), its
    outputs (a tuple of arrays with a batch axis) concatenated with the padding cut off."""
    outputs: list[list[np.ndarray]] = []
    for rows in row_batches(np.arange(x.shape[0]), batch_size):
        result = fn(pad_rows(x[rows], batch_size))
        if not outputs:
            outputs = [[] for _ in result]
        for acc, r in zip(outputs, result, strict=True):
            acc.append(np.asarray(r)[: rows.size])
    return tuple(np.concatenate(acc) for acc in outputs)
