"""The NUFFT syntheses, `synthesize(method="spread")` (the default: spreading shared by the
channels) and `method="nufft"` (finufft type 1 per loop), against the exact matrix product.

References: a float64 direct sum of the tones sum_k c_k exp(j 2 pi nu_k n) (n = 0..N-1), the
matrix-product path `synthesize(method="exact")` on random paths and on a whole simulated frame.
"""

import numpy as np
import pytest

from egovel_jax.sim import SequenceSimulator, SimConfig, fmcw
from egovel_jax.sim.calib import simulated_calib
from egovel_jax.sim.fmcw import (
    _synthesize_nufft,
    _synthesize_spread,
    nufft_points,
    radar_geometry,
    synthesize,
)

CALIB, _ = simulated_calib()
GEOM = radar_geometry(CALIB)
L, M, Q, N = GEOM.num_loops, GEOM.num_tx, GEOM.num_rx, GEOM.num_samples


def rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def tone_sum(b, rx, nu):
    """float64 reference: out[l, m Q + q, n] = sum_k b[l, m, k] rx[q, k] exp(j 2 pi nu[l, k] n)."""
    n = np.arange(N)
    f = np.exp(2j * np.pi * nu[:, :, None] * n[None, None, :])  # (L, K, N)
    left = (b[:, :, None, :] * rx[None, None, :, :]).reshape(b.shape[0], -1, b.shape[-1])
    return left @ f


def test_nufft_points_are_in_finufft_range():
    nu = np.array([-3.2, -0.5, -1e-12, 0.0, 0.4999999, 0.5, 0.75, 1.0, 17.25])
    th = nufft_points(nu)
    assert np.all(th >= -np.pi) and np.all(th < np.pi)
    np.testing.assert_allclose(np.exp(1j * th), np.exp(2j * np.pi * nu), atol=1e-12)


NUFFTS = {"nufft": _synthesize_nufft, "spread": _synthesize_spread}


@pytest.mark.parametrize("method", list(NUFFTS))
@pytest.mark.parametrize("sign", [+1, -1])
def test_nufft_tone_sum_equals_direct_sum(rng, sign, method):
    # Tones anywhere in and beyond the band, incl. the edges nu = 0, 1/2 (theta = -pi) and 1.
    k, loops = 9, 3
    nu = rng.uniform(-1.5, 2.5, (loops, k))
    nu[:, :5] = [0.0, 0.5, 1.0 - 1e-9, 0.5 - 1e-9, 1e-9]
    b = (rng.normal(size=(loops, 2, k)) + 1j * rng.normal(size=(loops, 2, k))).astype(np.complex64)
    rx = (rng.normal(size=(3, k)) + 1j * rng.normal(size=(3, k))).astype(np.complex64)
    out = np.empty((loops, 6, N), np.complex64)
    NUFFTS[method](b, rx, sign * nu, out, threads=2)
    ref = tone_sum(b.astype(complex), rx.astype(complex), nu)
    err = rel(out, ref)
    if sign == 1:
        # finufft: the complex64 output's rounding; spread: its float32 grid and FFT.
        assert err < (1e-7 if method == "nufft" else 4e-7)
    else:  # exp(-j ...) is a different signal: a flipped sign convention must not pass
        assert err > 0.5


def random_paths(rng, k, speed):
    u = rng.normal(size=(2, k, 3))
    u[:, :, 0] = np.abs(u[:, :, 0]) + 1.0
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    amp = rng.normal(size=k) + 1j * rng.normal(size=k)
    # Ranges over the whole range FFT, incl. near 0 and the far edge (beat tone -> fs).
    r0 = rng.uniform(0.05, 0.999, k) * GEOM.max_range
    r0[:2] = [1e-3, 0.9999 * GEOM.max_range]
    v = rng.uniform(-speed, speed, k)
    pl = 2 * (r0[:, None] + v[:, None] * GEOM.slot_offsets[None, :])
    return pl, amp, u[0], u[1]


@pytest.mark.parametrize("method", list(NUFFTS))
@pytest.mark.parametrize("speed", [0.0, 6.0])
def test_nufft_synthesis_equals_matrix_product(rng, speed, method):
    pl, amp, u_tx, u_rx = random_paths(rng, 40, speed)
    exact = synthesize(GEOM, pl, amp, u_tx, u_rx, method="exact")
    x1 = synthesize(GEOM, pl, amp, u_tx, u_rx, threads=1, method=method)
    assert x1.shape == (M, Q, L, N) and x1.dtype == np.complex64
    assert rel(x1, exact) < 1e-6
    # Loops are independent: the same result with any number of threads.
    x2 = synthesize(GEOM, pl, amp, u_tx, u_rx, threads=2, method=method)
    np.testing.assert_array_equal(x2, x1)


def test_default_is_a_nufft_and_workspace_reused(rng):
    assert fmcw.DEFAULT_METHOD == "spread"
    pl, amp, u_tx, u_rx = random_paths(rng, 30, 3.0)
    ws = fmcw.Workspace(GEOM, 32)
    x = synthesize(GEOM, pl, amp, u_tx, u_rx, ws)
    assert not ws._bufs  # the matrix product's buffers are not allocated for a NUFFT
    ref = synthesize(GEOM, pl, amp, u_tx, u_rx, method="exact")
    assert rel(x, ref) < 1e-6
    np.testing.assert_array_equal(
        synthesize(GEOM, pl[:3], amp[:3], u_tx[:3], u_rx[:3], ws)[0, 0],
        synthesize(GEOM, pl[:3], amp[:3], u_tx[:3], u_rx[:3])[0, 0],
    )


def test_unknown_method_is_refused(rng):
    pl, amp, u_tx, u_rx = random_paths(rng, 2, 0.0)
    with pytest.raises(ValueError, match="method expected one of"):
        synthesize(GEOM, pl, amp, u_tx, u_rx, method="fft")
    with pytest.raises(ValueError, match="synthesis: expected one of"):
        SequenceSimulator("outdoors0", SimConfig(duration=0.4), synthesis="fft")


def test_simulated_frame_equal_with_both_methods():
    # A whole frame of a place with moving objects, multipath and element gains: ~900 paths.
    cfg = SimConfig(duration=0.4)
    sims = {m: SequenceSimulator("outdoors0", cfg, synthesis=m) for m in fmcw.METHODS}
    fp = sims["exact"].frame_paths(1)
    assert fp.num_paths > 500
    xc = {m: s.adc_frame_complex(1, fp) for m, s in sims.items()}
    raw = {m: s.adc_frame(1, fp).astype(np.int32) for m, s in sims.items()}
    for m in NUFFTS:
        assert rel(xc[m], xc["exact"]) < 1e-6
        d = np.abs(raw[m] - raw["exact"])
        assert d.max() <= 2 and d.mean() < 0.01
    assert rel(xc["spread"], xc["nufft"]) < 5e-7
