"""FMCW TDM-MIMO ADC synthesis for the cascade radar (docs/design.md §3 signal convention, §9).

A propagation path k leaves the radar along unit direction u_tx,k, returns along u_rx,k (both in
the radar frame; equal for a direct echo, different for a multipath ghost) and has total length
L_k(t) (2 r for a direct echo; tau = L / c). On virtual element (TX m, RX q), loop l, ADC sample n
it contributes

    a_k exp(j [2 pi (S L_k(T_lm) / c + Ldot_k / lambda) n / fs      beat tone, range-rate term
               + 2 pi f0 L_k(T_lm) / c                               Doppler phase (slow time)
               + (2 pi / lambda) (u_tx,y y_m + u_tx,z z_m)           TX array phase
               + (2 pi / lambda) (u_rx,y y_q + u_rx,z z_q)])         RX array phase

with T_lm = (l M + m) Tc the start of TX m's chirp in loop l (TDM-MIMO: the 12 TX fire in file
order inside each loop), lambda = c / f0, y_m = az_m d, z_m = el_m d and d half a wavelength at
F_design. For a direct echo (u_tx = u_rx = u, L = 2 r) this is exactly docs/design.md §3's
`a exp(j (2 pi S tau t + 2 pi f0 tau + (2 pi / lambda)(u_y y_mq + u_z z_mq)))`, r at the chirp's
start, plus the within-chirp Doppler shift Ldot / lambda (the range-rate term of the beat
frequency). The slow-time phase uses the exact path length at every one of the L * M chirp starts,
so the Doppler phase advances across the TX slots inside a loop as well as across loops and
radial speeds beyond +-lambda_D / (4 M Tc) alias exactly as on the board (lambda_D = c / (f0 +
S N / 2 fs), see below: 1.995 m/s for the cascade waveform).

One approximation, for speed: the beat tone of loop l uses the path length averaged over that
loop's M slots, L_l = mean_m L(T_lm), and each slot's own offset dL_lm = L(T_lm) - L_l enters the
fast-time term only through its value at the centre sample,

    2 pi S L(T_lm) n / (c fs) = 2 pi S L_l n / (c fs) + 2 pi S dL_lm (N / 2) / (c fs)
                                + [2 pi S dL_lm (n - N / 2) / (c fs)   <- dropped],

(the middle term is folded into the slow-time factor, exactly). So the phase of every range
peak, and with it the Doppler phase across loops *and* TX slots, is that of the exact formula: it
advances with f0 + S N / (2 fs) (`Waveform.doppler_frequency`), as the board's does. The dropped
residual is zero-mean over the chirp and at most 2 pi S |dL| N / (2 c fs): over half a loop
(240 us) the range changes by 1.4 mm at 6 m/s, a residual phase ramp of +-0.07 rad across the
chirp (about 2 % of the signal, rms, for a target at 6 m/s; nothing for static ones).

Board conventions (`RadarConventions`, docs/conventions.md): with signs s_az, s_el, s_d the TX
and RX array phases become `(2 pi / lambda)(s_az u_y y + s_el u_z z)` and the Doppler phase
2 pi f0 L / c is multiplied by s_d, across loops and TX slots alike, as in docs/design.md §3's
formula; the fast-time beat tone, its centre-sample term above included, keeps its sign. So a
range peak's phase advances with `s_d f0 + S N / (2 fs)`: at s_d = -1 its carrier is
f0 - S N / (2 fs) (`Waveform.doppler_frequency_for`). The I/Q order is applied when the int16
pairs are written (`Receiver`). The default is docs/design.md §3's convention.

Per-element gains (`element_gains`, what the calib files do not tell): the formula above assumes
identical isotropic elements and a plane wave. Each TX and RX element m additionally gets a
complex gain G_m,k = (1 + eps_m(u_k)) exp(j (2 pi / lambda) nf_m,k) per path:
- eps_m(u) = c_m . (u_y, u_z, u_y^2) (`ElementPatterns`): the element's own pattern relative to
  the others (mutual coupling, the radome, feed lines), zero on boresight, where the phase
  calibration was measured (`sim.calib`), and growing off it: an angle-dependent calibration
  residual of 2.1-2.8 degrees and 0.35-0.45 dB rms per virtual element at 45-60 degrees;
- nf_m,k = |r_k u_k + e_m| - r_k - u_k . e_m: the exact spherical-wave path of element e_m
  (position (0, s_az y_m, s_el z_m), the array-phase convention's signs) minus the plane-wave
  term already in the array phase, for a scatterer at r_k = L_k / 2 (mid-frame; for a bistatic
  ghost both legs are given that mean distance). About (|e|^2 - (u . e)^2) / (2 r): 10 cm of
  the RX row at 2 m is 0.64 wavelengths; the whole range FFT lies inside the virtual array's
  far-field distance 2 D^2 / lambda (15 m for D = 17 cm).
Both are products of a TX and an RX factor, so they keep the separable form below (B_k[l, m]
times the TX factor, A_k[q] times the RX factor).

The sum over paths is separable per loop: with B_k[l, m] = a_k exp(j(slow + TX phase)),
A_k[q] = exp(j RX phase) and F_k[l, n] = exp(j 2 pi nu_kl n),

    x[m, q, l, n] = sum_k (B_k[l, m] A_k[q]) F_k[l, n],

i.e. one batched complex matrix product (L, M*Q, K) @ (L, K, N), which is where the time goes.
F is built by a baby-step/giant-step split n = B a + b of the exponent (two small tables and one
product), not by N complex exponentials per path.

The same sum is, per loop, a type-1 non-uniform FFT: M*Q transforms sharing the K points
theta_kl = 2 pi nu_kl (reduced to [-pi, pi)), x[mq, l, n] = sum_k c_kmq exp(j n theta_kl),
n = 0..N-1. Both NUFFT methods evaluate the modes -N/2..N/2-1 and shift them to n = 0..N-1 by
the factor exp(j (N/2) theta_kl) on the strengths (`_synthesize_nufft`):
- "spread" (`DEFAULT_METHOD`, `_synthesize_spread`): the kernel weights of each point (an
  exponential-of-semicircle kernel, `SPREAD_WIDTH` = 9 points on a 2N grid) are computed once
  for all M*Q channels, so the spreading is one sparse (2N x K) @ dense (K x M*Q) product, then
  a float32 FFT of the grid per channel and the kernel's Fourier transform divided out. About 3x
  faster than the matrix product for the whole synthesis at K = 896 on one core;
- "nufft" (`_synthesize_nufft`): finufft's type-1 plan (n_trans = M*Q, isign +1, double
  precision, eps `NUFFT_EPS`), kept as an independent check: finufft spreads every transform
  anew, so on 2 cores it is slower than the matrix product;
- "exact": the matrix product above, the reference.
"spread" and "nufft" agree to 1.4e-7 and each with "exact" to 4.5-4.9e-7 relative (frames of
896 paths before the receiver; the product's own float32 rounding, 3.9e-7 against a float64
direct sum), at most 1 int16 LSB after it (tests/test_sim_fmcw_nufft.py, docs/simulator.md
"Speed").
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from ..coloradar.types import IQ_ORDERS, SPEED_OF_LIGHT, Calib, RadarConventions

C = SPEED_OF_LIGHT

METHODS = ("exact", "nufft", "spread")
# The synthesis `synthesize` runs when given no method (module docstring).
DEFAULT_METHOD = "spread"
# finufft's requested relative accuracy for method="nufft" (double precision).
NUFFT_EPS = 1e-9
# method="spread": kernel width (grid points) of the exponential-of-semicircle kernel on the
# 2x oversampled grid (float32; 1.3e-7 relative error against a float64 direct sum).
SPREAD_WIDTH = 9


class RadarGeometry(NamedTuple):
    """Waveform and array constants the synthesis needs (from a `Calib`).

    Attributes:
        f0: start frequency (Hz); wavelength = c / f0.
        slope: Hz/s. fs: ADC rate (Hz). num_samples N, num_loops L, num_tx M, num_rx Q.
        chirp_period: Tc (s). slot_offsets: (L * M,) chirp start times (l M + m) Tc, l-major (s).
        tx_yz, rx_yz: (M, 2), (Q, 2) element (y, z) positions (m).
    """

    f0: float
    slope: float
    fs: float
    num_samples: int
    num_loops: int
    num_tx: int
    num_rx: int
    chirp_period: float
    slot_offsets: np.ndarray
    tx_yz: np.ndarray
    rx_yz: np.ndarray

    @property
    def wavelength(self) -> float:
        return C / self.f0

    @property
    def frame_duration(self) -> float:
        return self.num_loops * self.num_tx * self.chirp_period

    @property
    def max_range(self) -> float:
        """Range whose beat tone reaches fs (the edge of the range FFT)."""
        return C * self.fs / (2.0 * self.slope)


def radar_geometry(calib: Calib) -> RadarGeometry:
    wf, ant = calib.waveform, calib.antenna
    d = ant.element_spacing
    L, M = wf.num_chirps_per_frame, wf.num_tx
    slots = (np.arange(L)[:, None] * M + np.arange(M)[None, :]).ravel() * wf.chirp_period
    return RadarGeometry(
        f0=wf.start_frequency,
        slope=wf.frequency_slope,
        fs=wf.adc_sample_frequency,
        num_samples=wf.num_adc_samples_per_chirp,
        num_loops=L,
        num_tx=M,
        num_rx=wf.num_rx,
        chirp_period=wf.chirp_period,
        slot_offsets=slots,
        tx_yz=ant.tx_positions.astype(np.float64) * d,
        rx_yz=ant.rx_positions.astype(np.float64) * d,
    )


def _cis(cycles: np.ndarray) -> np.ndarray:
    """exp(j 2 pi cycles) as complex64, reducing cycles mod 1 in float64 before float32 trig."""
    frac = cycles - np.floor(cycles)
    ang = (2.0 * np.pi * frac).astype(np.float32)
    out = np.empty(ang.shape, np.complex64)
    out.real = np.cos(ang)
    out.imag = np.sin(ang)
    return out


def _split(n: int) -> tuple[int, int]:
    """n = A * B with B the power of two nearest sqrt(n) dividing n (else B = n)."""
    b = 1 << int(round(0.5 * np.log2(max(n, 1))))
    return (n // b, b) if n % b == 0 else (1, n)


def beat_cycles_per_sample(
    geom: RadarGeometry, path_length: np.ndarray, range_rate_term: np.ndarray
) -> np.ndarray:
    """nu = (S L / c + Ldot / lambda) / fs, the beat tone in cycles per ADC sample."""
    return (geom.slope * path_length / C + range_rate_term / geom.wavelength) / geom.fs


class Workspace:
    """Reusable buffers for `synthesize` (up to `max_paths` paths).

    Arrays above glibc's mmap threshold (32 MB) are returned to the OS on free, so allocating
    them per frame costs a page fault per 4 kB on first touch; reusing them avoids that.
    """

    def __init__(self, geom: RadarGeometry, max_paths: int):
        L, M, Q, N = geom.num_loops, geom.num_tx, geom.num_rx, geom.num_samples
        self.max_paths = int(max_paths)
        self._shapes = {"left": (L, M * Q, self.max_paths), "fast": (L, self.max_paths, N)}
        self._bufs: dict[str, np.ndarray] = {}
        self.out = np.empty((L, M * Q, N), np.complex64)

    def _buf(self, name: str) -> np.ndarray:
        # Only the matrix product ("exact") needs these two; allocated on first use.
        if name not in self._bufs:
            self._bufs[name] = np.empty(self._shapes[name], np.complex64)
        return self._bufs[name]

    @property
    def left(self) -> np.ndarray:
        return self._buf("left")

    @property
    def fast(self) -> np.ndarray:
        return self._buf("fast")


def synthesize(
    geom: RadarGeometry,
    path_length: np.ndarray,
    amplitude: np.ndarray,
    u_tx: np.ndarray,
    u_rx: np.ndarray,
    workspace: Workspace | None = None,
    threads: int = 1,
    conventions: RadarConventions | None = None,
    element_gain: tuple[np.ndarray, np.ndarray] | None = None,
    method: str | None = None,
) -> np.ndarray:
    """Noise-free baseband ADC samples of a sum of paths (module docstring), before receiver errors.

    Args:
        geom: from `radar_geometry`.
        path_length: (K, L * M) float64 total path length (m) at each chirp start, l-major.
        amplitude: (K,) complex, a_k (ADC counts).
        u_tx, u_rx: (K, 3) unit directions in the radar frame (x boresight, y left, z up).
        workspace: reuse its buffers (the result then lives in the workspace and is valid until
            the next call with it).
        threads: split the loops over this many threads (NumPy releases the GIL in every heavy
            step). Use with single-threaded BLAS (OPENBLAS_NUM_THREADS=1), or the threads
            oversubscribe the cores.
        conventions: the board's sign conventions (module docstring; None: the default).
            Its I/Q order is not applied here but by `Receiver`.
        element_gain: (TX (M, K), RX (Q, K)) complex gains per element and path
            (`element_gains`); None: ideal identical elements and plane waves.
        method: "spread" (a type-1 NUFFT per loop with the spreading shared by the channels),
            "nufft" (the same with finufft, one finufft thread per loop part) or "exact" (the
            batched matrix product; module docstring); None: `DEFAULT_METHOD`.

    Returns:
        (M, Q, L, N) complex64 (tx, rx, chirp, sample), a transposed view of a contiguous
        (L, M, Q, N) array.

    Raises:
        ValueError: inconsistent shapes, more paths than the workspace holds, an unknown method.
    """
    L, M, Q, N = geom.num_loops, geom.num_tx, geom.num_rx, geom.num_samples
    K = amplitude.shape[0]
    method = DEFAULT_METHOD if method is None else method
    if method not in METHODS:
        raise ValueError(f"synthesize: method expected one of {METHODS}, found {method!r}")
    if path_length.shape != (K, L * M) or u_tx.shape != (K, 3) or u_rx.shape != (K, 3):
        raise ValueError(
            f"synthesize: expected path_length (K, {L * M}), u_tx/u_rx (K, 3) with K = {K}; "
            f"found {path_length.shape}, {u_tx.shape}, {u_rx.shape}"
        )
    if workspace is not None and K > workspace.max_paths:
        raise ValueError(f"synthesize: {K} paths, the workspace holds {workspace.max_paths}")
    if K == 0:
        return np.zeros((L, M, Q, N), np.complex64).transpose(1, 2, 0, 3)
    lam = geom.wavelength
    conv = RadarConventions() if conventions is None else conventions
    # (y, z) position signs of the array phase; s_d on the slow-time phase.
    yz_sign = np.array([conv.array_phase_sign, conv.array_phase_sign_elevation], np.float64)
    s_d = float(conv.doppler_sign)
    # Every array below is built in the layout the matrix product reads (the K axis last in
    # `left`, N last in `fast`), so no elementwise pass runs over strided memory.
    # Slow-time (Doppler) + TX array phase, in cycles, at each chirp start: (L, M, K).
    lengths_t = np.ascontiguousarray(path_length.T).reshape(L, M, K)
    loop_mean = lengths_t.mean(axis=1)  # (L, K)
    tx_cyc = ((geom.tx_yz * yz_sign) @ u_tx[:, 1:].T) / lam  # (M, K)
    # Each slot's offset from the loop mean, in the beat term at the centre sample N / 2.
    centre_cyc = (lengths_t - loop_mean[:, None, :]) * (geom.slope * 0.5 * N / (C * geom.fs))
    # s_d signs the 2 pi f0 L / c term only; the centre-sample term belongs to the beat tone.
    slow = s_d * (lengths_t * (geom.f0 / C)) + centre_cyc
    b = _cis(slow + tx_cyc[None, :, :])
    b *= amplitude.astype(np.complex64)[None, None, :]
    rx = _cis(((geom.rx_yz * yz_sign) @ u_rx[:, 1:].T) / lam)  # (Q, K)
    if element_gain is not None:
        g_tx, g_rx = element_gain
        if g_tx.shape != (M, K) or g_rx.shape != (Q, K):
            raise ValueError(
                f"synthesize: element_gain expected ({M}, {K}) and ({Q}, {K}), found "
                f"{g_tx.shape} and {g_rx.shape}"
            )
        b *= g_tx.astype(np.complex64)[None, :, :]
        rx *= g_rx.astype(np.complex64)
    # Fast time: beat tone per loop from the loop-mean path length (module docstring).
    frame_time = geom.slot_offsets[-1] - geom.slot_offsets[0]
    rate = (path_length[:, -1] - path_length[:, 0]) / frame_time  # mean dL/dt over the frame
    nu = beat_cycles_per_sample(geom, loop_mean, rate[None, :])  # (L, K)
    if method in ("nufft", "spread"):
        out = np.empty((L, M * Q, N), np.complex64) if workspace is None else workspace.out
        fn = _synthesize_nufft if method == "nufft" else _synthesize_spread
        fn(b, rx, nu, out, threads)
        return out.reshape(L, M, Q, N).transpose(1, 2, 0, 3)
    na, nb = _split(N)
    if workspace is None:
        left = np.empty((L, M * Q, K), np.complex64)
        fast = np.empty((L, K, N), np.complex64)
        out = np.empty((L, M * Q, N), np.complex64)
    else:
        left = workspace.left[:, :, :K]
        fast = workspace.fast[:, :K, :]
        out = workspace.out

    def loops(l0: int, l1: int) -> None:
        np.multiply(
            b[l0:l1, :, None, :], rx[None, None, :, :], out=_split_axis(left[l0:l1], 1, M, Q)
        )
        giant = _cis(nu[l0:l1, :, None] * (nb * np.arange(na))[None, None, :])  # (l, K, A)
        baby = _cis(nu[l0:l1, :, None] * np.arange(nb)[None, None, :])  # (l, K, B)
        np.multiply(
            giant[:, :, :, None], baby[:, :, None, :], out=_split_axis(fast[l0:l1], 2, na, nb)
        )
        np.matmul(left[l0:l1], fast[l0:l1], out=out[l0:l1])  # (l, M*Q, N)

    run_split(loops, L, threads)
    return out.reshape(L, M, Q, N).transpose(1, 2, 0, 3)


_NUFFT_LOCAL = threading.local()


def _nufft_plan(n_modes: int, n_trans: int):
    """This thread's finufft type-1 plan (1 thread, isign +1, complex128, eps `NUFFT_EPS`)."""
    import finufft

    key = (n_modes, n_trans, NUFFT_EPS)
    plans = getattr(_NUFFT_LOCAL, "plans", None)
    if plans is None:
        plans = _NUFFT_LOCAL.plans = {}
    plan = plans.get(key)
    if plan is None:
        plan = plans[key] = finufft.Plan(
            1, (n_modes,), n_trans=n_trans, eps=NUFFT_EPS, isign=1, dtype="complex128", nthreads=1
        )
    return plan


def nufft_points(nu: np.ndarray) -> np.ndarray:
    """theta = 2 pi nu reduced to finufft's [-pi, pi) (float64), nu in cycles per sample."""
    frac = nu - np.floor(nu + 0.5)  # [-0.5, 0.5)
    return 2.0 * np.pi * frac


def _synthesize_nufft(
    b: np.ndarray, rx: np.ndarray, nu: np.ndarray, out: np.ndarray, threads: int
) -> None:
    """out[l, m Q + q, n] = sum_k b[l, m, k] rx[q, k] exp(j 2 pi nu[l, k] n), n = 0..N-1.

    finufft's type 1 returns f[j] = sum_k c_k exp(+j (j - N/2) theta_k) for j = 0..N-1 (modes
    -N/2..N/2-1 in increasing order), so the strengths carry exp(j (N/2) theta_k) and f[j] is
    then the sum at n = j; exp(j n theta_k) = exp(j 2 pi nu_k n) for integer n.
    """
    L, M, K = b.shape
    Q, N = rx.shape[0], out.shape[-1]
    theta = nufft_points(nu)  # (L, K)
    shift = np.exp(1j * (N // 2) * theta)  # (L, K) complex128

    def loops(l0: int, l1: int) -> None:
        plan = _nufft_plan(N, M * Q)
        strengths = np.empty((M, Q, K), np.complex128)
        res = np.empty((M * Q, N), np.complex128)
        rx128 = rx.astype(np.complex128)
        for l in range(l0, l1):
            bl = b[l] * shift[l][None, :]  # (M, K) complex128
            np.multiply(bl[:, None, :], rx128[None, :, :], out=strengths)
            plan.setpts(np.ascontiguousarray(theta[l]))
            plan.execute(strengths.reshape(M * Q, K), out=res)
            out[l] = res

    run_split(loops, L, threads)


class _SpreadKernel:
    """The exponential-of-semicircle kernel psi(s) = exp(beta (sqrt(1 - (2 s / w)^2) - 1)),
    |s| <= w / 2 grid points, on an nf = 2 N grid (beta = 2.30 w, finufft's choice for this
    oversampling), and 1 / psi_hat at the modes n - N/2 (psi_hat(omega) = int psi(s)
    exp(j omega s) ds by Gauss-Legendre quadrature)."""

    def __init__(self, n: int, width: int):
        self.n, self.width, self.nf = n, width, 2 * n
        self.beta = 2.30 * width
        self.h = 2.0 * np.pi / self.nf
        half = 0.5 * width
        xq, wq = np.polynomial.legendre.leggauss(4 * width + 40)
        s = half * xq
        psi = np.exp(self.beta * (np.sqrt(1.0 - xq**2) - 1.0))
        modes = np.arange(n) - n // 2
        phihat = (half * wq * psi) @ np.cos(np.outer(s, modes * self.h))
        self.inv_phihat = (1.0 / phihat).astype(np.float32)
        self.rows = modes % self.nf  # grid FFT index of mode n - N/2

    def weights(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K * w,) grid rows and float32 kernel values of the points theta (K,) (rad)."""
        w = self.width
        t = theta / self.h
        g = np.ceil(t - 0.5 * w)[:, None] + np.arange(w)[None, :]  # (K, w)
        z = (g - t[:, None]) * (2.0 / w)
        ker = np.exp(self.beta * (np.sqrt(np.maximum(1.0 - z * z, 0.0)) - 1.0))
        return (g.astype(np.int64) % self.nf).ravel(), ker.astype(np.float32).ravel()


_SPREAD_KERNELS: dict[tuple[int, int], _SpreadKernel] = {}


def _synthesize_spread(
    b: np.ndarray, rx: np.ndarray, nu: np.ndarray, out: np.ndarray, threads: int
) -> None:
    """`_synthesize_nufft`'s sum by a type-1 NUFFT whose spreading is shared by the M*Q
    channels: per loop one sparse (nf x K) kernel matrix S (w values per point, computed once
    for all channels) times the (K x M*Q) strengths, a float32 FFT of the (nf x M*Q) grid, the
    N modes -N/2..N/2-1 divided by psi_hat (`_SpreadKernel`). Strengths carry exp(j (N/2)
    theta) so that mode j - N/2 is sample n = j (`_synthesize_nufft`)."""
    import scipy.fft
    import scipy.sparse

    L, M, K = b.shape
    Q, N = rx.shape[0], out.shape[-1]
    key = (N, SPREAD_WIDTH)
    kern = _SPREAD_KERNELS.get(key)
    if kern is None:
        kern = _SPREAD_KERNELS[key] = _SpreadKernel(N, SPREAD_WIDTH)
    theta = nufft_points(nu)  # (L, K)
    shift = np.exp(1j * (N // 2) * theta).astype(np.complex64)  # (L, K)
    rx_t = np.ascontiguousarray(rx.T)  # (K, Q)
    indptr = np.arange(0, K * kern.width + 1, kern.width)

    def loops(l0: int, l1: int) -> None:
        strengths = np.empty((K, M, Q), np.complex64)
        for l in range(l0, l1):
            rows, vals = kern.weights(theta[l])
            spread = scipy.sparse.csc_matrix((vals, rows, indptr), shape=(kern.nf, K))
            bl = b[l].T * shift[l][:, None]  # (K, M)
            np.multiply(bl[:, :, None], rx_t[:, None, :], out=strengths)
            grid = spread @ strengths.reshape(K, M * Q).view(np.float32)  # (nf, 2 M Q)
            f = scipy.fft.ifft(grid.view(np.complex64), axis=0, norm="forward")
            res = f[kern.rows]
            res *= kern.inv_phihat[:, None]
            out[l] = res.T

    run_split(loops, L, threads)


class ElementPatterns(NamedTuple):
    """Each element's pattern relative to the ideal one: eps(u) = c . (u_y, u_z, u_y^2).

    Attributes:
        tx: (M, 3) complex coefficients of the TX elements; rx: (Q, 3) of the RX elements.
    """

    tx: np.ndarray
    rx: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, num_tx: int, num_rx: int, std: float = 0.05):
        """Coefficients N(0, std^2 / 2) in real and imaginary part: per virtual element (a TX
        times an RX factor) 0.6 degrees and 0.12 dB rms at 15 degrees azimuth, 2.1 degrees and
        0.35 dB at 45, 2.8 degrees and 0.44 dB at 60 (the default board, `calib`). At std 0.08
        (3.3 and 4.4 degrees at 45 and 60) tests/test_pipeline.py's doppler_lsq_ekf bound on a
        3 s walk was missed by 0.3 mm/s with the near field on too."""

        def draw(n):
            return rng.normal(0, std / np.sqrt(2), (n, 3)) + 1j * rng.normal(
                0, std / np.sqrt(2), (n, 3)
            )

        return cls(draw(num_tx), draw(num_rx))


def element_gains(
    geom: RadarGeometry,
    path_length: np.ndarray,
    u_tx: np.ndarray,
    u_rx: np.ndarray,
    patterns: ElementPatterns | None = None,
    near_field: bool = False,
    conventions: RadarConventions | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """(TX (M, K), RX (Q, K)) complex per-element gains of the paths (module docstring), or None
    when neither effect is on."""
    if patterns is None and not near_field:
        return None
    conv = RadarConventions() if conventions is None else conventions
    yz_sign = np.array([conv.array_phase_sign, conv.array_phase_sign_elevation], np.float64)
    r = 0.5 * path_length[:, path_length.shape[1] // 2]  # (K,)
    out = []
    for yz, u, coef in (
        (geom.tx_yz, u_tx, None if patterns is None else patterns.tx),
        (geom.rx_yz, u_rx, None if patterns is None else patterns.rx),
    ):
        g = np.ones((yz.shape[0], u.shape[0]), np.complex128)
        if coef is not None:
            basis = np.stack([u[:, 1], u[:, 2], u[:, 1] ** 2], 0)  # (3, K)
            g = g + coef @ basis
        if near_field:
            e = yz * yz_sign  # (n, 2) element (y, z) in the convention's signs
            ue = e @ u[:, 1:].T  # (n, K) u . e
            ee = np.einsum("ij,ij->i", e, e)[:, None]
            # |r u + e| - r - u . e, written to keep its precision for |e| << r
            rr = r[None, :]
            d = np.sqrt(rr**2 + 2 * rr * ue + ee)
            nf = (ee - ue**2) / (d + rr + ue)
            g = g * np.exp(2j * np.pi * nf / geom.wavelength)
        out.append(g)
    return out[0], out[1]


_POOLS: dict[int, ThreadPoolExecutor] = {}


def run_split(fn, n: int, threads: int) -> None:
    """fn(i0, i1) over `threads` contiguous parts of range(n), in a shared thread pool."""
    threads = max(1, min(int(threads), n))
    if threads == 1:
        fn(0, n)
        return
    pool = _POOLS.get(threads)
    if pool is None:
        pool = _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="egovel-sim")
    edges = np.linspace(0, n, threads + 1).round().astype(int)
    parts = zip(edges[:-1], edges[1:], strict=True)
    for f in [pool.submit(fn, int(a), int(b)) for a, b in parts]:
        f.result()


def _split_axis(x: np.ndarray, axis: int, n1: int, n2: int) -> np.ndarray:
    """A view of x with `axis` (uniformly strided, length n1 * n2) split into (n1, n2).

    Written out with as_strided so that it is a view for sliced workspace buffers too (an
    `out=` argument that silently became a copy would lose the result).
    """
    if x.shape[axis] != n1 * n2:
        raise ValueError(f"_split_axis: axis {axis} has {x.shape[axis]} != {n1} * {n2}")
    shape = x.shape[:axis] + (n1, n2) + x.shape[axis + 1 :]
    st = x.strides
    strides = st[:axis] + (n2 * st[axis], st[axis]) + st[axis + 1 :]
    return np.lib.stride_tricks.as_strided(x, shape, strides)


class ReceiverModel(NamedTuple):
    """What happens between the antennas and the int16 file.

    Attributes:
        gain: (M, Q) complex channel response relative to channel (0, 0): P[m, q] / P[0, 0].
        frequency_offset: (M, Q) beat-frequency offset of each channel in FFT bins of the current
            waveform: (F[m, q] - F[0, 0]) (slope / cal_slope) (cal_fs / fs).
        coupling: (M, Q, N) complex, TX->RX leakage in the *calibrated* domain (constant over
            chirps); the calib file holds its windowed range FFT.
        noise_std: thermal noise per I and Q component (ADC counts, before rounding).
    """

    gain: np.ndarray
    frequency_offset: np.ndarray
    coupling: np.ndarray
    noise_std: float

    def error_factor(self) -> np.ndarray:
        """(M, Q, N) complex: raw = calibrated * factor (docs/design.md §3's correction inverts)."""
        n = self.coupling.shape[-1]
        ramp = np.exp(2j * np.pi * self.frequency_offset[:, :, None] * np.arange(n) / n)
        return self.gain[:, :, None] * ramp


class Receiver:
    """Applies channel errors and coupling, adds thermal noise, quantises to int16 (I, Q last).

    raw[m, q, l, n] = (x[m, q, l, n] + g[m, q] coupling[m, q, n])
                      * G[m, q] exp(+j 2 pi dF[m, q] n / N) + noise,
    then rounded to the nearest integer and clipped to int16,

    g the frame's coupling gain (1, or the coupling drift's),

    the exact inverse of docs/design.md §3's correction
    `x *= (P[0] / P[tx, rx]) exp(-j 2 pi (F[tx, rx] - F[0]) (slope / cal_slope)(cal_fs / fs) n / N)`
    followed by the coupling subtraction after the range FFT. `iq_order` "QI" stores each pair
    as (Q, I) instead of (I, Q) (`RadarConventions.iq_order`).
    """

    def __init__(
        self,
        model: ReceiverModel,
        *,
        channel_errors: bool = True,
        thermal_noise: bool = True,
        iq_order: str = "IQ",
    ):
        if iq_order not in IQ_ORDERS:
            raise ValueError(f"Receiver: iq_order expected one of {IQ_ORDERS}, found {iq_order!r}")
        self.iq_order = iq_order
        self.model = model
        self.channel_errors = channel_errors
        self.thermal_noise = thermal_noise
        if channel_errors:
            f = model.error_factor()
            self._factor = f.astype(np.complex64)[:, :, None, :]
            self._coupling = (model.coupling * f).astype(np.complex64)[:, :, None, :]
        else:
            self._factor = None
            self._coupling = None
        self._buf: np.ndarray | None = None

    def __call__(
        self, x: np.ndarray, noise_rng, threads: int = 1, coupling_gain: np.ndarray | None = None
    ) -> np.ndarray:
        """x: (M, Q, L, N) complex (any strides) -> int16 (M, Q, L, N, 2).

        Args:
            x: calibrated-domain samples.
            noise_rng: a Generator, or a callable m -> Generator giving TX m's noise stream
                (the result is then independent of `threads`); unused without thermal noise.
            threads: split the TX rows over this many threads.
            coupling_gain: (M, Q) complex, this frame's leakage relative to the model's (the
                coupling drift: the calib file holds the model's); None: exactly the model's.
        """
        if coupling_gain is not None and self._coupling is not None:
            coupling = self._coupling * np.asarray(coupling_gain, np.complex64)[:, :, None, None]
        else:
            coupling = self._coupling
        if self.thermal_noise and noise_rng is None:
            raise ValueError("Receiver: thermal noise needs a random generator")
        if self._buf is None or self._buf.shape != x.shape:
            self._buf = np.empty(x.shape, np.complex64)
        buf = self._buf
        out = np.empty(x.shape + (2,), np.int16)
        if isinstance(noise_rng, np.random.Generator):
            shared = noise_rng
            noise_rng = lambda m: shared  # noqa: E731 (one stream, drawn in TX order)
            threads = 1

        def rows(m0: int, m1: int) -> None:
            b = buf[m0:m1]
            if self._factor is not None:
                np.multiply(x[m0:m1], self._factor[m0:m1], out=b)
                b += coupling[m0:m1]
            else:
                b[...] = x[m0:m1]
            iq = b.view(np.float32).reshape(b.shape + (2,))
            if self.thermal_noise:
                for m in range(m0, m1):
                    iq[m - m0] += gaussian_float32(noise_rng(m), iq.shape[1:], self.model.noise_std)
            np.rint(iq, out=iq)
            np.clip(iq, -32768, 32767, out=iq)
            out[m0:m1] = iq[..., ::-1] if self.iq_order == "QI" else iq

        run_split(rows, x.shape[0], threads)
        return out


def gaussian_float32(rng: np.random.Generator, shape, std: float) -> np.ndarray:
    """N(0, std^2) float32 samples by the Box-Muller transform of float32 uniforms.

    `r = std sqrt(-2 ln(1 - u1))`, `(r cos 2 pi u2, r sin 2 pi u2)`. Exact Gaussian up to the
    2^-24 resolution of the uniforms (tails cut at 5.8 sigma). `1 - u1` is exact in float32
    (u1 is a multiple of 2^-24 in [0, 1)), so `log` of it loses nothing against `log1p(-u1)`,
    and numpy's float32 `log` is vectorised where `log1p` is not: 10 ms against 19 ms for a
    frame's 1.6 M samples, 1.7x faster than `Generator.standard_normal` (float32, ziggurat).
    """
    n = int(np.prod(shape))
    half = (n + 1) // 2
    u = rng.random(2 * half, dtype=np.float32)
    r = np.subtract(np.float32(1.0), u[:half])  # in (0, 1]
    np.log(r, out=r)
    r *= np.float32(-2.0 * std * std)
    np.sqrt(r, out=r)
    th = u[half:]
    th *= np.float32(2.0 * np.pi)
    out = np.empty(2 * half, np.float32)
    np.cos(th, out=out[:half])
    np.sin(th, out=out[half:])
    out[:half] *= r
    out[half:] *= r
    return out[:n].reshape(shape)
