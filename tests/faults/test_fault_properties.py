"""Property-based tests (hypothesis) of the text parsers and the rotation helpers.

Parsers: random valid tables, stamps and key/value files round-trip exactly through the
writers' formats (with random blank/comment lines and separators mixed in); random bytes and
random mutations of valid calib files never raise anything but the documented
`ColoradarFormatError` / `MissingFileError`.

Rotations (`egovel_jax.so3`, float64): Log(Exp(phi)) = phi for |phi| < pi including near 0 and
near pi, Exp of any vector is orthonormal with det 1 (and Log returns the equivalent shorter
rotation beyond pi), and q and -q are the same rotation.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from coloradar_fixtures import small_calib
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from egovel_jax import coloradar as cr
from egovel_jax import so3
from egovel_jax.coloradar import textio

# A few dozen examples per property keep the suite fast; EGOVEL_HYPOTHESIS_EXAMPLES=2000 digs.
SETTINGS = settings(
    max_examples=int(os.environ.get("EGOVEL_HYPOTHESIS_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
DOCUMENTED = (cr.ColoradarFormatError, cr.MissingFileError)


_SCRATCH = tempfile.TemporaryDirectory(prefix="egovel-prop-")  # removed at interpreter exit


def _tmpfile(content: str | bytes, name: str = "f.txt") -> Path:
    p = Path(_SCRATCH.name) / name
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content)
    return p


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
separator = st.sampled_from([" ", "  ", "\t", ", ", ","])
filler = st.sampled_from(["", "   ", "# a comment", "\t"])


# --- parsers: round trips -----------------------------------------------------------------------


@SETTINGS
@given(
    st.integers(1, 7).flatmap(
        lambda k: st.lists(st.lists(finite, min_size=k, max_size=k), min_size=1, max_size=30)
    ),
    separator,
    st.lists(st.tuples(st.integers(0, 30), filler), max_size=5),
)
def test_table_round_trips_exactly(rows, sep, inserts):
    table = np.array(rows, dtype=np.float64)
    lines = [sep.join(repr(float(v)) for v in r) for r in table]
    for at, text in inserts:  # blank and comment lines anywhere
        lines.insert(min(at, len(lines)), text)
    back = textio.read_table(_tmpfile("\n".join(lines) + "\n"), table.shape[1], "test")
    assert back.shape == table.shape
    assert back.tobytes() == table.tobytes()  # bit-exact, -0.0 and subnormals included
    # The writer's own format reads back identically too.
    again = textio.read_table(_tmpfile(textio.format_rows(table)), table.shape[1], "test")
    assert again.tobytes() == table.tobytes()


@SETTINGS
@given(
    st.floats(1.0e9, 4.0e9),
    st.lists(st.floats(1e-6, 10.0), min_size=0, max_size=40),
    st.sampled_from([(1.0, "s"), (1e3, "ms"), (1e6, "us"), (1e9, "ns")]),
)
def test_timestamps_round_trip_in_every_unit(t0, steps, unit):
    t = t0 + np.concatenate([[0.0], np.cumsum(steps)])
    assume(np.all(np.diff(t) > 0))
    scale, name = unit
    if scale == 1.0:
        text = textio.format_timestamps(t)
        back = textio.read_timestamps(_tmpfile(text))
        np.testing.assert_array_equal(back, np.array([float(f"{v:.9f}") for v in t]))
        return
    text = "".join(f"{v * scale:.17g}\n" for v in t)
    back = textio.read_timestamps(_tmpfile(text))
    # float64 holds a Unix time in ns to ~256 ns, in s to ~0.24 us: the error bound of a
    # conversion through either.
    np.testing.assert_allclose(back, t, rtol=0, atol=1e-6)
    assert np.all(np.diff(back) > 0) or np.any(np.diff(t) < 1e-6)


key = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,11}", fullmatch=True)
value = st.from_regex(r"[A-Za-z0-9_.+\-]{1,8}( [A-Za-z0-9_.+\-]{1,8}){0,3}", fullmatch=True)


@SETTINGS
@given(
    st.dictionaries(key, value, min_size=1, max_size=10),
    st.lists(st.sampled_from([" ", ": ", ":", " : ", "\t", "  "]), min_size=10, max_size=10),
)
def test_key_value_lines_in_every_spelling(pairs, seps):
    text = "".join(f"{k}{seps[i % 10]}{v}\n" for i, (k, v) in enumerate(pairs.items()))
    out = textio.read_key_values(_tmpfile("# header\n\n" + text), "test")
    assert out == {k: [v] for k, v in pairs.items()}


# --- parsers: garbage -----------------------------------------------------------------------------

READERS = {
    "table": lambda p: textio.read_table(p, 6, "ax ay az wx wy wz"),
    "timestamps": textio.read_timestamps,
    "waveform": cr.read_waveform,
    "antenna": cr.read_antenna,
    "coupling": cr.read_coupling,
    "phase_frequency": cr.read_phase_frequency,
    "heatmap": cr.read_heatmap,
    "transform": cr.read_transform,
}


@SETTINGS
@given(st.sampled_from(sorted(READERS)), st.one_of(st.binary(max_size=300), st.text(max_size=300)))
def test_random_garbage_raises_only_documented_errors(reader, content):
    path = _tmpfile(content)
    try:
        READERS[reader](path)
    except DOCUMENTED as e:
        assert str(path) in str(e)


def _valid_calib_texts() -> dict[str, str]:
    d = Path(_SCRATCH.name) / "calib"
    calib = small_calib(np.random.default_rng(0))
    cr.write_calib(d, calib)
    from egovel_jax.coloradar import layout

    files = {
        "waveform": layout.WAVEFORM_CFG,
        "antenna": layout.ANTENNA_CFG,
        "coupling": layout.COUPLING_CALIB,
        "phase_frequency": layout.PHASE_FREQUENCY_CALIB,
        "heatmap": layout.HEATMAP_CFG,
        "transform": layout.TRANSFORMS_DIR / "base_to_cascade.txt",
    }
    return {k: (d / rel).read_text() for k, rel in files.items()}


VALID = _valid_calib_texts()
mutation = st.tuples(
    st.sampled_from(["delete", "insert", "replace", "duplicate_line", "drop_line"]),
    st.integers(0, 10_000),
    st.sampled_from(["0", "-", ".", ":", " ", "\n", "nan", "inf", "e", "x", "#", ",", "1e999"]),
)


def _mutate(text: str, mutations) -> str:
    for kind, pos, token in mutations:
        lines = text.splitlines(keepends=True)
        i = pos % max(len(text), 1)
        if kind == "delete":
            text = text[:i] + text[i + 1 :]
        elif kind == "insert":
            text = text[:i] + token + text[i:]
        elif kind == "replace":
            text = text[:i] + token + text[i + 1 :]
        elif kind == "duplicate_line" and lines:
            j = pos % len(lines)
            text = "".join(lines[: j + 1] + lines[j:])
        elif kind == "drop_line" and lines:
            j = pos % len(lines)
            text = "".join(lines[:j] + lines[j + 1 :])
    return text


@SETTINGS
@given(st.sampled_from(sorted(VALID)), st.lists(mutation, min_size=1, max_size=4))
def test_mutated_calib_files_raise_only_documented_errors(reader, mutations):
    path = _tmpfile(_mutate(VALID[reader], mutations))
    try:
        READERS[reader](path)
    except DOCUMENTED as e:
        assert str(path) in str(e)


@pytest.mark.parametrize("reader", ["waveform", "antenna", "heatmap"])
@pytest.mark.parametrize("bad", ["inf", "-inf", "nan", "1e999"])
def test_non_finite_numbers_in_key_value_files_are_refused(reader, bad):
    """A non-finite value (found by the fuzz above: int('inf') overflowed) names the file."""
    lines = VALID[reader].splitlines(keepends=True)
    j = next(i for i, line in enumerate(lines) if len(line.split()) == 2 and line[0].isalpha())
    key = lines[j].split()[0]
    lines[j] = f"{key} {bad}\n"
    path = _tmpfile("".join(lines))
    with pytest.raises(DOCUMENTED) as e:
        READERS[reader](path)
    assert str(path) in str(e.value)


# --- rotations ------------------------------------------------------------------------------------

_OPTS = {"xla_cpu_use_fusion_emitters": False}


@jax.jit
def _roundtrip(phi):
    q = so3.exp_quat(phi)
    R = so3.exp_matrix(phi)
    return q, R, so3.log_quat(q), so3.log_matrix(R), so3.log_quat(-q)


_ROUNDTRIP = jax.jit(_roundtrip, compiler_options=_OPTS)


def _direction(xyz):
    v = np.asarray(xyz, np.float64)
    n = np.linalg.norm(v)
    assume(n > 1e-3)
    return v / n


direction = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)
# Angles spread over (0, pi), with extra weight at the two ends where the formulas change.
angle = st.one_of(
    st.floats(0.0, math.pi - 1e-6),
    st.floats(0.0, 1e-3),  # the small-angle (Taylor) branches and around their threshold
    st.floats(1e-9, 1e-6).map(lambda e: math.pi - e),  # just below a half turn
)


@SETTINGS
@given(direction, angle)
def test_exp_log_round_trip_near_zero_and_near_pi(xyz, theta):
    phi = _direction(xyz) * theta
    with jax.enable_x64(True):
        q, R, log_q, log_R, log_minus_q = (
            np.asarray(a) for a in _ROUNDTRIP(jnp.asarray(phi, jnp.float64))
        )
    # Near pi the rotation vector is determined by R to ~eps / (pi - theta) (a half-turn's axis
    # sign flips there); elsewhere to a few ulps.
    tol = 1e-12 + 1e-15 / max(math.pi - theta, 1e-15) if theta > 3.0 else 1e-12
    np.testing.assert_allclose(log_q, phi, rtol=0, atol=tol)
    np.testing.assert_allclose(log_minus_q, phi, rtol=0, atol=tol)  # q and -q: one rotation
    np.testing.assert_allclose(log_R, phi, rtol=0, atol=max(tol, 1e-9))
    assert abs(np.linalg.norm(q) - 1.0) < 1e-15 * 4


@SETTINGS
@given(st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3))
def test_exp_is_orthonormal_and_log_takes_the_shorter_way(phi):
    phi = np.asarray(phi, np.float64)
    with jax.enable_x64(True):
        q, R, log_q, _, _ = (np.asarray(a) for a in _ROUNDTRIP(jnp.asarray(phi)))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    # Beyond pi, Log returns the equivalent rotation of angle <= pi: the same matrix.
    assert np.linalg.norm(log_q) <= math.pi + 1e-12
    with jax.enable_x64(True):
        R_back = np.asarray(so3.exp_matrix(jnp.asarray(log_q)))
    np.testing.assert_allclose(R_back, R, atol=1e-12)


@SETTINGS
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
    st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3),
)
def test_quaternion_sign_does_not_change_the_rotation(q, v):
    q = np.asarray(q, np.float64)
    assume(np.linalg.norm(q) > 1e-3)
    q = q / np.linalg.norm(q)
    with jax.enable_x64(True):
        qj, vj = jnp.asarray(q), jnp.asarray(v, jnp.float64)
        R_p, R_m = np.asarray(so3.quat_to_matrix(qj)), np.asarray(so3.quat_to_matrix(-qj))
        r_p, r_m = np.asarray(so3.rotate(qj, vj)), np.asarray(so3.rotate(-qj, vj))
        back = np.asarray(so3.matrix_to_quat(jnp.asarray(R_p)))
    np.testing.assert_array_equal(R_p, R_m)  # every entry is quadratic in q: exactly equal
    np.testing.assert_allclose(r_p, r_m, atol=1e-13)
    # matrix_to_quat returns a w >= 0 representative: +q or -q, nothing else (both when w = 0).
    assert back[3] >= 0.0
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-12, (back, q)
