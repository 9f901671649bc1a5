"""Where Coloradar things live on disk, and how names resolve (docs/design.md §3).

A sequence folder is `<name>` or `<date>_<name>` (e.g. `2_28_2021_outdoors_run0`); short names
used on the command line (`outdoor0`, `longboard2`, `edgar_army5`) map to the full ones.
Resolution order for `resolve_sequence`: an existing path; the real data root
(`$EGOVEL_DATA`, default `data/coloradar/`); the simulated root (`$EGOVEL_SIM_DATA`, default
`data/sim/`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

from .errors import UnknownSequenceError

#: Places and run counts of the 52 Coloradar sequences.
PLACES: dict[str, int] = {
    "arpg_lab": 5,
    "ec_hallways": 5,
    "longboard": 8,
    "edgar_army": 6,
    "edgar_classroom": 6,
    "aspen": 12,
    "outdoors": 10,
}

SEQUENCE_NAMES: tuple[str, ...] = tuple(
    f"{place}_run{i}" for place, n in PLACES.items() for i in range(n)
)

#: The paper's sequences (Table I): training on these places' other runs, testing on four.
#: Validation uses held-out runs of the same places that the paper does not use, so that no
#: training sequence is given up for early stopping.
PAPER_SPLITS: dict[str, tuple[str, ...]] = {
    "train": (
        "longboard_run0",
        "longboard_run1",
        "longboard_run3",
        "longboard_run4",
        "longboard_run6",
        "edgar_army_run0",
        "edgar_army_run1",
        "edgar_army_run2",
        "ec_hallways_run0",
        "ec_hallways_run1",
        "outdoors_run1",
        "outdoors_run2",
        "outdoors_run3",
        "outdoors_run4",
        "outdoors_run5",
        "outdoors_run6",
    ),
    "val": ("longboard_run7", "edgar_army_run3", "ec_hallways_run2", "outdoors_run7"),
    "test": ("outdoors_run0", "longboard_run2", "longboard_run5", "edgar_army_run5"),
}

# Short spellings of a place on the command line ("outdoor0" is the paper's name for outdoors_run0).
_PLACE_ALIASES = {"outdoor": "outdoors", **{p: p for p in PLACES}}
_SHORT = re.compile(r"^(?P<place>[a-z_]+?)_?(?:run)?(?P<run>\d+)$")
_DATE_PREFIX = re.compile(r"^\d{1,2}_\d{1,2}_\d{4}_")

#: File names inside a sequence folder.
ADC_DIR = Path("cascade") / "adc_samples"
ADC_DATA_DIR = ADC_DIR / "data"
ADC_TIMESTAMPS = ADC_DIR / "timestamps.txt"
IMU_TIMESTAMPS = Path("imu") / "timestamps.txt"
IMU_DATA = Path("imu") / "imu_data.txt"
GT_TIMESTAMPS = Path("groundtruth") / "timestamps.txt"
GT_POSES = Path("groundtruth") / "groundtruth_poses.txt"
#: Files inside `calib/`.
WAVEFORM_CFG = Path("cascade") / "waveform_cfg.txt"
ANTENNA_CFG = Path("cascade") / "antenna_cfg.txt"
PHASE_FREQUENCY_CALIB = Path("cascade") / "phase_frequency_calib.txt"
COUPLING_CALIB = Path("cascade") / "coupling_calib.txt"
HEATMAP_CFG = Path("cascade") / "heatmap_cfg.txt"
#: Not in the Coloradar release: the board's sign conventions found by
#: `experiments.check_conventions` (optional; absent means the default of docs/conventions.md).
CONVENTIONS = Path("cascade") / "conventions.json"
TRANSFORMS_DIR = Path("transforms")
TRANSFORM_NAMES = (
    "base_to_cascade",
    "base_to_imu",
    "base_to_lidar",
    "base_to_single_chip",
    "base_to_vicon",
)
REQUIRED_TRANSFORMS = ("base_to_cascade", "base_to_imu")
#: Marker the simulator leaves in each folder it writes (not part of the Coloradar layout).
SIM_TRUTH_FILE = "sim_truth.npz"


def canonical_name(name: str) -> str:
    """Map a short or full or date-prefixed sequence name to its full Coloradar name.

    `outdoor0` -> `outdoors_run0`, `longboard2` -> `longboard_run2`,
    `2_28_2021_outdoors_run0` -> `outdoors_run0`.

    Raises:
        UnknownSequenceError: the name is none of the 52 sequences (the message lists them).
    """
    bare = _DATE_PREFIX.sub("", name.strip().rstrip("/"))
    if bare in SEQUENCE_NAMES:
        return bare
    m = _SHORT.match(bare)
    if m:
        place = _PLACE_ALIASES.get(m.group("place").rstrip("_"))
        if place is not None:
            full = f"{place}_run{int(m.group('run'))}"
            if full in SEQUENCE_NAMES:
                return full
    raise UnknownSequenceError(
        f"unknown Coloradar sequence {name!r}: expected a path to a sequence folder or one of "
        f"{', '.join(SEQUENCE_NAMES)} (short forms like 'outdoor0', 'longboard2' also work)"
    )


def real_data_root() -> Path:
    return Path(os.environ.get("EGOVEL_DATA", "data/coloradar"))


def sim_data_root() -> Path:
    return Path(os.environ.get("EGOVEL_SIM_DATA", "data/sim"))


def find_in_root(root: Path, full_name: str) -> Path | None:
    """The folder for `full_name` under `root`, with or without a date prefix (None if absent)."""
    if not root.is_dir():
        return None
    direct = root / full_name
    if direct.is_dir():
        return direct
    for child in sorted(root.iterdir()):
        if child.is_dir() and _DATE_PREFIX.sub("", child.name) == full_name:
            return child
    return None


class ResolvedSequence(NamedTuple):
    path: Path
    name: str  # full Coloradar name, or the folder name for an arbitrary path
    source: str  # "coloradar" (real data) or "sim" (written by egovel_jax.sim)


def source_of(path: Path) -> str:
    return "sim" if (path / SIM_TRUTH_FILE).is_file() else "coloradar"


def resolve_sequence(path_or_name: str | os.PathLike) -> ResolvedSequence:
    """Find a sequence folder: a path, else the real data root, else the simulated root.

    Raises:
        UnknownSequenceError: not a path and not a known name.
        FileNotFoundError: a known name found in neither root (says where it looked and how to
            make the simulated one).
    """
    p = Path(path_or_name)
    if p.is_dir():
        try:
            name = canonical_name(p.name)
        except UnknownSequenceError:
            name = p.name
        return ResolvedSequence(p, name, source_of(p))
    if len(p.parts) > 1:
        raise FileNotFoundError(f"{p}: no such sequence folder")
    full = canonical_name(str(path_or_name))
    for root in (real_data_root(), sim_data_root()):
        found = find_in_root(root, full)
        if found is not None:
            return ResolvedSequence(found, full, source_of(found))
    raise FileNotFoundError(
        f"sequence {full!r} found neither in the real data root {real_data_root()} "
        f"(set $EGOVEL_DATA) nor in the simulated root {sim_data_root()}; "
        f"make it with: python -m experiments.simulate --seq {full}"
    )


def find_calib_dir(seq_dir: Path) -> Path:
    """`calib/` beside the sequence (Coloradar's layout) or one level up."""
    candidates = [seq_dir.parent / "calib", seq_dir.parent.parent / "calib"]
    for c in candidates:
        if c.is_dir():
            return c
    raise FileNotFoundError(
        f"no calib/ folder for {seq_dir}: looked in {', '.join(str(c) for c in candidates)}; "
        "pass calib_dir= explicitly"
    )
