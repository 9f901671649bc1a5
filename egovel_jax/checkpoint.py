"""Training-run checkpoints on disk; the one module of the package that touches orbax.

A run directory holds everything needed to resume training or to predict:

    RUN/config.json          the run configuration (model + training + seed), JSON
    RUN/norm_stats.json      the dataset's normalisation statistics (`dataset.NormStats`)
    RUN/checkpoints/<epoch>/ orbax steps; each has the items
        model     {"params", "batch_stats"} (pure dicts of arrays)
        train     {"opt_state", "rng", "step"}
        progress  JSON: epoch, early-stopping state, metric history
    RUN/checkpoint_checksums/<epoch>.json  size and SHA-256 of every file of that step
    RUN/checkpoint_damaged/                steps found damaged, moved aside (kept for inspection)
    RUN/metrics.jsonl, RUN/learning_curve.png (written by `egovel_jax.train`)

orbax decides which steps stay (`preservation_policy`: any of LatestN(2), BestN(1)): the latest
step, the one before it and the step with the lowest validation loss. Saves are synchronous so
that a step on disk is complete before the training loop moves on (a kill leaves at worst an
orbax temporary directory, which is ignored and cleaned up). Reading a run (`read_only=True`,
what `inference.load_trained_model` does) creates, moves and deletes nothing.

Faults (docs/design.md §11):
- an output folder that cannot be created or written, or a disk with less than
  `MIN_FREE_BYTES` free, raises `OutputDirError` when the run's metadata is first written and
  when a writable `RunCheckpoints` is opened, i.e. before training starts; a save that would
  not fit on the disk is refused before orbax writes anything;
- a damaged step (a file whose size or SHA-256 differs from the one recorded at save time, or
  one orbax cannot read) is never restored silently. `restore("latest")` then falls back, with
  a warning, to the newest intact step (the step before the latest is kept for this). A
  writable store moves the damaged steps to `checkpoint_damaged/` so that training can save
  those epochs again. `restore("best")` or an explicit step raises `DamagedCheckpointError`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as preservation

from .dataset import NormStats

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
NORM_FILE = "norm_stats.json"
STEPS_DIR = "checkpoints"
CHECKSUMS_DIR = "checkpoint_checksums"
DAMAGED_DIR = "checkpoint_damaged"
ITEMS = ("model", "train", "progress")
BEST_METRIC = "val_loss"
#: Free space an output folder must have before a run starts writing into it.
MIN_FREE_BYTES = 64 << 20


class CheckpointError(ValueError):
    """A run directory or checkpoint that cannot be used as asked."""


class ConfigMismatchError(CheckpointError):
    """A checkpoint written by a different configuration than the one requested."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint step whose files differ from what was saved, or that orbax cannot read."""


class OutputDirError(CheckpointError):
    """An output folder that cannot be created or written, or whose disk is (nearly) full."""


def _mib(n: float) -> str:
    return f"{n / 2**20:.1f} MiB"


def check_output_dir(path: str | Path, min_free_bytes: int = MIN_FREE_BYTES) -> Path:
    """Create `path` if needed and check that a file can be written there and the disk has
    `min_free_bytes` free; raise `OutputDirError` naming the folder otherwise.

    A write test rather than `os.access`: permission bits do not stop root, and a read-only
    mount or a quota refuses writes whatever the bits say.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputDirError(
            f"{path}: cannot create the output folder ({e.strerror or e}); choose another one"
        ) from None
    try:
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test-")
        try:
            os.write(fd, b"x")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise OutputDirError(
            f"{path}: the output folder is not writable ({e.strerror or e}); choose another one"
        ) from None
    free = shutil.disk_usage(path).free
    if free < min_free_bytes:
        raise OutputDirError(
            f"{path}: only {_mib(free)} free on its disk, expected at least "
            f"{_mib(min_free_bytes)} for the run's checkpoints; free some space or choose "
            "another output folder"
        )
    return path


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"cannot serialise {type(x).__name__} to JSON")


def norm_to_dict(norm: NormStats) -> dict[str, list[float]]:
    """NormStats as JSON-ready lists (float32 -> float64 -> float32 round-trips exactly)."""
    return {
        "cube_scale": np.asarray(norm.cube_scale, np.float32).tolist(),
        "velocity_min": np.asarray(norm.velocity_min, np.float32).tolist(),
        "velocity_max": np.asarray(norm.velocity_max, np.float32).tolist(),
    }


def norm_from_dict(d: dict[str, Any], source: str = "norm stats") -> NormStats:
    missing = [k for k in ("cube_scale", "velocity_min", "velocity_max") if k not in d]
    if missing:
        raise CheckpointError(f"{source}: missing fields {missing}")
    norm = NormStats(
        cube_scale=np.asarray(d["cube_scale"], np.float32),
        velocity_min=np.asarray(d["velocity_min"], np.float32),
        velocity_max=np.asarray(d["velocity_max"], np.float32),
    )
    if norm.velocity_min.shape != (3,) or norm.velocity_max.shape != (3,):
        raise CheckpointError(
            f"{source}: velocity_min/max must have 3 entries, got "
            f"{norm.velocity_min.shape} and {norm.velocity_max.shape}"
        )
    return norm


def norm_equal(a: NormStats, b: NormStats) -> bool:
    return all(
        np.array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32))
        for x, y in zip(a, b, strict=True)
    )


def save_run_metadata(run_dir: str | Path, config: dict[str, Any], norm: NormStats) -> None:
    """Write `config.json` and `norm_stats.json` into the run directory (atomically).

    Raises:
        OutputDirError: the folder cannot be created or written, or its disk is full
            (`check_output_dir`), before anything is written.
    """
    run_dir = check_output_dir(run_dir)
    _atomic_write_text(
        run_dir / CONFIG_FILE, json.dumps(config, indent=2, sort_keys=True, default=_json_default)
    )
    _atomic_write_text(run_dir / NORM_FILE, json.dumps(norm_to_dict(norm), indent=1))


def has_run_metadata(run_dir: str | Path) -> bool:
    return (Path(run_dir) / CONFIG_FILE).is_file()


def load_run_metadata(run_dir: str | Path) -> tuple[dict[str, Any], NormStats]:
    """Read `config.json` and `norm_stats.json`; FileNotFoundError names the missing file."""
    run_dir = Path(run_dir)
    out = []
    for name in (CONFIG_FILE, NORM_FILE):
        path = run_dir / name
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: not found; {run_dir} is not a training run directory "
                f"(expected {CONFIG_FILE}, {NORM_FILE} and {STEPS_DIR}/)"
            )
        try:
            out.append(json.loads(path.read_text()))
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{path}: not valid JSON ({e})") from e
    return out[0], norm_from_dict(out[1], str(run_dir / NORM_FILE))


def check_config(
    run_dir: str | Path,
    stored: dict[str, Any],
    requested: dict[str, Any],
    *,
    ignore: Sequence[str] = (),
) -> None:
    """Raise ConfigMismatchError, naming both configs and the differing fields, unless equal.

    Configs are nested dicts (`{"name", "model": {...}, "train": {...}, ...}`); `ignore` lists
    dotted keys (e.g. "train.epochs") allowed to differ.
    """

    def flat(d, prefix=""):
        items = {}
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                items.update(flat(v, key + "."))
            else:
                items[key] = tuple(v) if isinstance(v, list) else v
        return items

    a, b = flat(stored), flat(requested)
    diffs = [
        f"  {k}: checkpoint {a.get(k, '<missing>')!r}, requested {b.get(k, '<missing>')!r}"
        for k in sorted(set(a) | set(b))
        if k not in ignore and a.get(k) != b.get(k)
    ]
    if diffs:
        raise ConfigMismatchError(
            f"checkpoint in {run_dir} was written with config {stored.get('name', '?')!r}, "
            f"which differs from the requested config {requested.get('name', '?')!r}:\n"
            + "\n".join(diffs)
        )


def _finite_metric(metrics: dict[str, Any]) -> float:
    v = float(metrics[BEST_METRIC])
    return v if math.isfinite(v) else math.inf


def _tree_bytes(*trees: Any) -> int:
    return sum(int(getattr(x, "nbytes", 0)) for t in trees for x in jax.tree_util.tree_leaves(t))


def _file_digests(step_dir: Path) -> dict[str, list]:
    """{relative path: [size, sha256 hex]} of every file under an orbax step directory."""
    out = {}
    for f in sorted(step_dir.rglob("*")):
        if f.is_file():
            h = hashlib.sha256()
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
            out[str(f.relative_to(step_dir))] = [f.stat().st_size, h.hexdigest()]
    return out


#: Steps orbax keeps besides the best one: the latest and the one before it, so that a damaged
#: latest step has an intact predecessor to fall back to.
KEEP_LATEST = 2


def _manager(path: Path, *, writable: bool, lightweight: bool = False) -> ocp.CheckpointManager:
    """orbax's manager of the step directory `path`.

    Writable: it creates the directory, removes the temporary directories of an interrupted save
    and retains steps by `preservation_policy`: any of LatestN(KEEP_LATEST), BestN(1) by
    validation loss. Otherwise it is the same manager, made not to create, clean up or delete
    anything (and never asked to save). It does not use orbax's `read_only` option: that option
    only adds a "Given directory is read only" warning to every open.

    `lightweight`: do not read the steps' metadata (their metrics) when opening; for a directory
    holding a step whose `_CHECKPOINT_METADATA` orbax cannot parse (it then fails to open).
    """
    policy = None
    if writable:
        policy = preservation.AnyPreservationPolicy(
            [
                preservation.LatestN(n=KEEP_LATEST),
                # BestN keeps the last n after an ascending sort; reverse=True so the
                # lowest validation loss is the one kept.
                preservation.BestN(get_metric_fn=_finite_metric, reverse=True, n=1),
            ]
        )
    options = ocp.CheckpointManagerOptions(
        preservation_policy=policy,
        best_fn=_finite_metric,
        best_mode="min",
        enable_async_checkpointing=False,
        create=writable,
        cleanup_tmp_directories=writable,
        lightweight_initialize=lightweight,
    )
    return ocp.CheckpointManager(
        path.absolute(),
        options=options,
        item_handlers={
            "model": ocp.StandardCheckpointHandler(),
            "train": ocp.StandardCheckpointHandler(),
            "progress": ocp.JsonCheckpointHandler(),
        },
    )


class RunCheckpoints:
    """The orbax step directory of one run: save, find latest/best, restore.

    Args:
        run_dir: the run directory; steps live in `run_dir/checkpoints`.
        read_only: open an existing run without creating, moving or deleting anything.
        min_free_bytes: a writable store first checks (`check_output_dir`) that the run
            directory can be written and that its disk has this much space free.

    Raises:
        OutputDirError: (writable store) the run directory is not writable or its disk full.
        FileNotFoundError: (read-only) there is no checkpoint directory.
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        read_only: bool = False,
        min_free_bytes: int = MIN_FREE_BYTES,
    ):
        self.run_dir = Path(run_dir)
        self.read_only = read_only
        path = self.run_dir / STEPS_DIR
        if read_only and not path.is_dir():
            raise FileNotFoundError(f"{path}: no checkpoints (directory not found)")
        if not read_only:
            check_output_dir(self.run_dir, min_free_bytes)
        self._writer = jax.process_index() == 0 and not read_only
        # Steps found damaged while opening (orbax reads every step's metadata at start-up and
        # fails on one it cannot parse); `restore("latest")` reports its fallback from them.
        self._damaged_at_open: dict[int, DamagedCheckpointError] = {}
        try:
            self._manager = _manager(path, writable=not read_only)
        except Exception as e:  # orbax raises what its JSON/tensorstore layers raise
            self._open_without_damaged_steps(path, e)

    def _open_without_damaged_steps(self, path: Path, error: Exception) -> None:
        damaged = {}
        for c in sorted(path.iterdir()):
            if not (c.is_dir() and c.name.isdigit()):
                continue
            try:
                self.verify(int(c.name))
                json.loads((c / "_CHECKPOINT_METADATA").read_text())
            except (DamagedCheckpointError, OSError, ValueError) as e:
                damaged[int(c.name)] = (
                    e
                    if isinstance(e, DamagedCheckpointError)
                    else DamagedCheckpointError(f"{c}: unreadable step metadata ({e})")
                )
        if not damaged:
            raise CheckpointError(
                f"{path}: orbax cannot open the checkpoints ({type(error).__name__}: {error})"
            ) from error
        for step, e in damaged.items():
            log.warning("checkpoint step %d is damaged: %s", step, e)
        self._damaged_at_open = damaged
        if self.read_only:  # change nothing: open without reading the steps' metadata
            self._manager = _manager(path, writable=False, lightweight=True)
            return
        self._set_aside(sorted(damaged))
        self._manager = _manager(path, writable=True)

    def __enter__(self) -> RunCheckpoints:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._manager.close()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def best_step(self) -> int | None:
        return self._manager.best_step()

    # -- paths ------------------------------------------------------------------------------
    def _step_dir(self, step: int) -> Path:
        return self.run_dir / STEPS_DIR / str(step)

    def _checksum_file(self, step: int) -> Path:
        return self.run_dir / CHECKSUMS_DIR / f"{step}.json"

    # -- saving -----------------------------------------------------------------------------
    def save(
        self,
        step: int,
        *,
        model: Any,
        train: Any,
        progress: dict[str, Any],
        val_loss: float,
    ) -> None:
        """Write one step (blocking) and record the sizes and SHA-256 of its files; orbax then
        deletes the steps its preservation policy no longer keeps (see `_manager`).

        Raises:
            CheckpointError: the store was opened read-only.
            OutputDirError: the disk has not room for the step (about the size of the arrays);
                nothing is written and the previous checkpoints are intact.
        """
        if self.read_only:
            raise CheckpointError(f"{self.run_dir / STEPS_DIR}: opened read-only, cannot save")
        progress = json.loads(json.dumps(progress, default=_json_default))
        need = int(1.5 * _tree_bytes(model, train)) + MIN_FREE_BYTES // 4
        free = shutil.disk_usage(self.run_dir).free
        if free < need:
            raise OutputDirError(
                f"{self.run_dir}: only {_mib(free)} free on its disk, about {_mib(need)} needed "
                f"to save checkpoint {step}; the last complete checkpoint is step "
                f"{self.latest_step()} (free some space and resume)"
            )
        self._manager.save(
            int(step),
            args=ocp.args.Composite(
                model=ocp.args.StandardSave(model),
                train=ocp.args.StandardSave(train),
                progress=ocp.args.JsonSave(progress),
            ),
            metrics={BEST_METRIC: float(val_loss)},
            force=True,
        )
        self._manager.wait_until_finished()
        if self._writer:
            self._record_checksums(int(step))

    def _record_checksums(self, step: int) -> None:
        d = self.run_dir / CHECKSUMS_DIR
        d.mkdir(exist_ok=True)
        _atomic_write_text(
            self._checksum_file(step), json.dumps(_file_digests(self._step_dir(step)))
        )
        kept = {str(s) for s in self.all_steps()}
        for f in d.glob("*.json"):
            if f.stem not in kept:
                f.unlink(missing_ok=True)

    # -- restoring --------------------------------------------------------------------------
    def resolve_step(self, which: int | str) -> int:
        """An explicit step, or "latest" / "best"; CheckpointError if there is none."""
        if isinstance(which, str):
            if which not in ("latest", "best"):
                raise CheckpointError(f"which must be 'latest', 'best' or a step, got {which!r}")
            if which == "best" and self._damaged_at_open:
                bad = sorted(self._damaged_at_open)
                raise DamagedCheckpointError(
                    f"{self.run_dir / STEPS_DIR}: step(s) {bad} are damaged, so the best step "
                    f"cannot be told ({self._damaged_at_open[bad[-1]]}); restore 'latest' (the "
                    "newest intact step) or an explicit step"
                )
            step = self.latest_step() if which == "latest" else self.best_step()
            if step is None:
                raise CheckpointError(f"{self.run_dir / STEPS_DIR}: holds no checkpoint")
            return int(step)
        if int(which) in self._damaged_at_open:
            raise self._damaged_at_open[int(which)]
        if int(which) not in self.all_steps():
            raise CheckpointError(
                f"{self.run_dir / STEPS_DIR}: no step {which}; available {self.all_steps()}"
            )
        return int(which)

    def verify(self, step: int) -> None:
        """Compare a step's files with the sizes and SHA-256 recorded when it was saved.

        Raises:
            DamagedCheckpointError: naming the first file that is missing or differs. A step
                saved without a record (an older run) passes; orbax's own checks remain.
        """
        sums = self._checksum_file(step)
        if not sums.is_file():
            return
        where = self._step_dir(step)
        try:
            recorded = json.loads(sums.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DamagedCheckpointError(f"{sums}: unreadable checksum record ({e})") from None
        have = _file_digests(where) if where.is_dir() else {}
        for rel, (size, digest) in recorded.items():
            if rel not in have:
                raise DamagedCheckpointError(f"{where / rel}: missing (saved with {size} bytes)")
            if have[rel][0] != size:
                raise DamagedCheckpointError(
                    f"{where / rel}: {have[rel][0]} bytes, saved with {size} (truncated or "
                    "overwritten)"
                )
            if have[rel][1] != digest:
                raise DamagedCheckpointError(
                    f"{where / rel}: content differs from what was saved (SHA-256 mismatch)"
                )

    def _check_shapes(self, manager, step: int, item: str, target: Any, where: Path) -> None:
        """Compare the stored tree's keys and array shapes with the target's before restoring
        (orbax would fail deep inside its async machinery, or not at all for a dtype change)."""
        try:
            stored = manager.item_metadata(step)[item]
        except Exception as e:  # orbax/tensorstore raise bare Exceptions for unreadable files
            raise DamagedCheckpointError(
                f"{where / item}: metadata unreadable ({type(e).__name__}: {e})"
            ) from None
        if stored is None:
            raise DamagedCheckpointError(f"{where / item}: metadata missing")

        def name(entry) -> str:  # orbax stores NamedTuple fields as dict keys
            for attr in ("key", "name", "idx"):
                if hasattr(entry, attr):
                    return str(getattr(entry, attr))
            return str(entry)

        def shapes(tree):
            return {
                "/".join(name(e) for e in path): (tuple(leaf.shape), np.dtype(leaf.dtype))
                for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
            }

        have, want = shapes(stored), shapes(target)
        problems = [
            f"  {k}: checkpoint {have.get(k, '<missing>')}, model {want.get(k, '<missing>')}"
            for k in sorted(set(have) | set(want))
            if have.get(k) != want.get(k)
        ]
        if problems:
            shown = "\n".join(problems[:8]) + (
                f"\n  ... and {len(problems) - 8} more" if len(problems) > 8 else ""
            )
            raise CheckpointError(
                f"{where / item}: does not match the model being restored into (a checkpoint of "
                f"another architecture or config?); (shape, dtype) differences:\n{shown}"
            )

    def _restore_step(
        self, step: int, model_target: Any, train_target: Any | None
    ) -> dict[str, Any]:
        where = self._step_dir(step)
        self.verify(step)
        manager = self._manager
        self._check_shapes(manager, step, "model", model_target, where)
        if train_target is not None:
            self._check_shapes(manager, step, "train", train_target, where)
        items = {
            "model": ocp.args.StandardRestore(model_target),
            "progress": ocp.args.JsonRestore(),
        }
        if train_target is not None:
            items["train"] = ocp.args.StandardRestore(train_target)
        try:
            restored = manager.restore(step, args=ocp.args.Composite(**items))
        except Exception as e:  # shapes matched, so an unreadable step is a damaged one
            raise DamagedCheckpointError(
                f"{where}: orbax cannot read it ({type(e).__name__}: "
                f"{str(e).splitlines()[0] if str(e) else ''})"
            ) from None
        out = {"step": step, "model": restored["model"], "progress": restored["progress"]}
        if train_target is not None:
            out["train"] = restored["train"]
        return out

    def restore(
        self,
        which: int | str,
        *,
        model_target: Any,
        train_target: Any | None = None,
    ) -> dict[str, Any]:
        """Restore a step into arrays shaped (and sharded) like the targets.

        Returns a dict with "step", "model", "progress" and, if `train_target` is given, "train".
        A structure or shape mismatch (a checkpoint from another architecture) is re-raised as
        CheckpointError naming the step directory. Every step is verified first (`verify`).
        For "latest", a damaged step is skipped with a warning and the newest intact step
        restored instead (orbax keeps the step before the latest for this, see `_manager`); a
        writable store moves the damaged steps to `checkpoint_damaged/`.

        Raises:
            DamagedCheckpointError: the requested step (or, for "latest", every step) is damaged.
        """
        if which != "latest":
            return self._restore_step(self.resolve_step(which), model_target, train_target)
        damaged: list[tuple[int, DamagedCheckpointError]] = sorted(
            self._damaged_at_open.items(), reverse=True
        )
        candidates = sorted(set(self.all_steps()) - set(self._damaged_at_open), reverse=True)
        if not candidates and not damaged:
            raise CheckpointError(f"{self.run_dir / STEPS_DIR}: holds no checkpoint")
        for step in candidates:
            try:
                out = self._restore_step(step, model_target, train_target)
            except DamagedCheckpointError as e:
                damaged.append((step, e))
                log.warning("checkpoint step %d is damaged: %s", step, e)
                continue
            newer = sorted((s for s, _ in damaged if s > step), reverse=True)
            if newer:
                log.warning(
                    "%s: restored step %d instead of the damaged latest step %d",
                    self.run_dir / STEPS_DIR,
                    step,
                    newer[0],
                )
                if self._writer:
                    self._set_aside(newer)
                    self._manager.reload()
            return out
        raise DamagedCheckpointError(
            f"{self.run_dir / STEPS_DIR}: every checkpoint is damaged ("
            + "; ".join(str(e) for _, e in damaged)
            + "); start a new run in another folder"
        )

    def _set_aside(self, steps: list[int]) -> None:
        """Move damaged steps out of orbax's directory (so training can save those epochs
        again); they are kept in `checkpoint_damaged/` for inspection."""
        dest = self.run_dir / DAMAGED_DIR
        for s in steps:
            src = self._step_dir(s)
            if not src.is_dir():
                continue
            dest.mkdir(exist_ok=True)
            target = dest / f"{s}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
            os.replace(src, target)
            self._checksum_file(s).unlink(missing_ok=True)
            log.warning("moved the damaged step %d to %s", s, target)
