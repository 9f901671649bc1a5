"""Build the training HDF5 file from Coloradar-layout sequences.

    python -m experiments.build_dataset [--root data/sim] [--out data/sim/dataset.h5] [--force]

The paper's splits (`egovel_jax.dataset.PAPER_SPLITS`) by default; `--train/--val/--test` take
sequence names or paths instead. Names are looked up under `--root` when given, else as everywhere
(real data root, then the simulated root).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from egovel_jax import dataset
from egovel_jax.coloradar import canonical_name, layout

from .common import run_reporting_errors, setup_logging


@dataclass(frozen=True)
class BuildConfig:
    out: Path = Path("data/sim/dataset.h5")
    root: Path | None = None
    train: tuple[str, ...] = dataset.PAPER_SPLITS["train"]
    val: tuple[str, ...] = dataset.PAPER_SPLITS["val"]
    test: tuple[str, ...] = dataset.PAPER_SPLITS["test"]
    compression: str | None = "lzf"
    force: bool = False


def _locate(name: str, root: Path | None) -> str | Path:
    if root is None or Path(name).is_dir():
        return name
    found = layout.find_in_root(root, canonical_name(name))
    if found is None:
        raise FileNotFoundError(f"sequence {name!r} not found under --root {root}")
    return found


def run(cfg: BuildConfig) -> Path:
    if cfg.out.exists() and not cfg.force:
        try:  # a damaged or foreign file must not pass for the dataset
            dataset.open_dataset(cfg.out).close()
        except (OSError, ValueError) as e:
            raise dataset.DatasetError(
                f"{cfg.out} exists but cannot be reused ({e}); rebuild it with --force"
            ) from None
        print(f"{cfg.out} exists; reusing it (--force rebuilds)")
        return cfg.out
    splits = {s: [_locate(n, cfg.root) for n in getattr(cfg, s)] for s in dataset.SPLITS}
    path = dataset.build_dataset(cfg.out, splits, compression=cfg.compression, overwrite=cfg.force)
    with dataset.open_dataset(path) as ds:
        counts = ", ".join(f"{s} {ds.num_frames(s)}" for s in dataset.SPLITS)
    print(f"wrote {path}: {counts} frames")
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=BuildConfig.out)
    p.add_argument("--root", type=Path, default=None)
    for s in dataset.SPLITS:
        p.add_argument(f"--{s}", nargs="+", default=None, help=f"{s} sequences")
    p.add_argument("--compression", choices=["lzf", "gzip", "none"], default="lzf")
    p.add_argument("--force", action="store_true")
    a = p.parse_args(argv)
    setup_logging()
    cfg = BuildConfig(
        out=a.out,
        root=a.root,
        compression=None if a.compression == "none" else a.compression,
        force=a.force,
        **{s: tuple(getattr(a, s)) for s in dataset.SPLITS if getattr(a, s)},
    )
    return run_reporting_errors(lambda: run(cfg))


if __name__ == "__main__":
    raise SystemExit(main())
