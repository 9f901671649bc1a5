"""Strict readers for Coloradar's text files: each problem names the file and the line."""

from __future__ import annotations

import logging
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from .errors import ColoradarFormatError, MissingFileError

log = logging.getLogger("egovel_jax.coloradar")

# Unix time in seconds for 2000..2100 lies in [9.5e8, 4.2e9]; the same instants in ms, us or ns are
# 1e3, 1e6, 1e9 times larger, so the scale is unambiguous from the magnitude.
_UNIX_SECONDS = (9.0e8, 5.0e9)
_SCALES = ((1.0, "s"), (1e-3, "ms"), (1e-6, "us"), (1e-9, "ns"))


def read_text(path: Path, what: str) -> str:
    """The file's text; MissingFileError if absent, ColoradarFormatError if it is not text."""
    if not path.is_file():
        raise MissingFileError(path, what)
    try:
        return path.read_text()
    except UnicodeDecodeError as e:
        raise ColoradarFormatError(
            path, f"not a text file (expected {what}; byte {e.start} is not UTF-8)"
        ) from None


def _lines(path: Path, what: str) -> list[str]:
    text = read_text(path, what)
    if not text.strip():
        raise ColoradarFormatError(path, f"empty file (expected {what})")
    return text.splitlines()


def read_table(path: Path, num_columns: int, what: str) -> np.ndarray:
    """Whitespace-separated floats, `num_columns` per non-blank line, all finite.

    Returns:
        (rows, num_columns) float64.

    Raises:
        MissingFileError, ColoradarFormatError (names the line, the expected and found content).
    """
    rows = []
    for i, raw in enumerate(_lines(path, what), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != num_columns:
            raise ColoradarFormatError(
                path, f"expected {num_columns} numbers ({what}), found {len(parts)}: {s!r}", i
            )
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ColoradarFormatError(path, f"expected numbers ({what}), found {s!r}", i) from None
        if not all(math.isfinite(v) for v in vals):
            raise ColoradarFormatError(path, f"non-finite value ({what}): {s!r}", i)
        rows.append(vals)
    return np.asarray(rows, dtype=np.float64).reshape(-1, num_columns)


def read_timestamps(path: Path) -> np.ndarray:
    """A `timestamps.txt`: one Unix time a line, strictly increasing, returned in seconds.

    Stamps written in ms, us or ns are detected from the first stamp's magnitude, converted and
    logged; every later stamp must then be a Unix time in the same unit (a file that switches
    units part way is refused, naming the line). Stamps that are no Unix time in any unit
    (e.g. relative to the start of the recording) are read as seconds, with a warning.

    Raises:
        MissingFileError, ColoradarFormatError (names the line, the expected and found content).
    """
    t = read_table(path, 1, "one Unix timestamp in seconds")[:, 0]
    if not t.size:
        raise ColoradarFormatError(path, "no timestamps (only blank or comment lines)")
    unit = None
    for scale, name in _SCALES:
        if _UNIX_SECONDS[0] <= t[0] * scale <= _UNIX_SECONDS[1]:
            unit = name
            if name != "s":
                log.warning("%s: timestamps look like %s; converted to seconds", path, name)
                t = t * scale
            break
    if unit is None:
        log.warning(
            "%s: the first stamp %r is no Unix time in s, ms, us or ns; reading the stamps as "
            "seconds on a clock of their own (they must share it with the other streams)",
            path,
            float(t[0]),
        )
    else:
        # A later stamp outside the Unix window is in another unit than the first (a file
        # concatenated from two recorders, or a stamp that lost its decimal point).
        off = np.flatnonzero((t < _UNIX_SECONDS[0]) | (t > _UNIX_SECONDS[1]))
        if off.size:
            i = int(off[0])
            raise ColoradarFormatError(
                path,
                f"stamp {float(t[i] / _scale_of(unit))!r} is no Unix time in {unit}, the unit "
                "of the first stamp (expected every stamp in one unit)",
                _data_line(path, i),
            )
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0])
        what = "repeats" if t[i + 1] == t[i] else "is before"
        raise ColoradarFormatError(
            path,
            f"timestamps must increase strictly: stamp {i + 2} ({float(t[i + 1])!r} s) {what} "
            f"stamp {i + 1} ({float(t[i])!r} s)",
            _data_line(path, i + 1),
        )
    return t


def _scale_of(unit: str) -> float:
    return dict((u, s) for s, u in _SCALES)[unit]


def _data_line(path: Path, index: int) -> int:
    """1-based file line of the `index`-th data row (blank and `#` lines do not count)."""
    n = -1
    for i, raw in enumerate(path.read_text().splitlines(), start=1):
        s = raw.strip()
        if s and not s.startswith("#"):
            n += 1
            if n == index:
                return i
    return index + 1


_KEY_VALUE = re.compile(r"^(?P<key>[^\s:]+)\s*(?::\s*|\s+|$)(?P<rest>.*)$")


def read_key_values(path: Path, what: str) -> dict[str, list[str]]:
    """`key value...` lines, split at the first run of blanks or tabs, or `key: value...` /
    `key:value` / `key : value` (the older colon-separated spelling of some Coloradar files).
    `#` starts a comment; a key given twice keeps every value in order."""
    out: dict[str, list[str]] = {}
    for i, raw in enumerate(_lines(path, what), start=1):
        s = raw.split("#", 1)[0].strip()
        if not s:
            continue
        m = _KEY_VALUE.match(s)
        if m is None:
            raise ColoradarFormatError(
                path, f"expected 'key value' or 'key: value', found {s!r}", i
            )
        out.setdefault(m.group("key"), []).append(m.group("rest").strip())
    return out


def atomic_write_text(path: Path, text: str) -> None:
    """Write via a temporary file in the same folder and rename, so a reader never sees half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; data files are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def format_rows(rows: np.ndarray) -> str:
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in np.atleast_2d(rows))


def format_timestamps(t: np.ndarray) -> str:
    return "".join(f"{float(v):.9f}\n" for v in np.asarray(t).ravel())
