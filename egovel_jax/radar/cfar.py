"""2-D CFAR on the non-coherent range-Doppler map (steps 2-3 of `egovel_jax.radar.detection`).

`CfarConfig`; the threshold scale for a design false-alarm rate under correlated (windowed) cells
and unequal channel gains (NumPy/SciPy, once per config); and the JAX tests and statistics on
(..., range, Doppler) maps, both axes circular.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize, stats

CFAR_KINDS = ("ca", "os")


@dataclass(frozen=True)
class CfarConfig:
    """2-D CFAR on the non-coherent range-Doppler map (static under jit; hashable).

    The training region is the box of half-widths (guard + train) around the cell under test
    minus the guard box of half-widths guard, in range and Doppler bins.

    Attributes:
        kind: "ca" (cell averaging: noise = mean of the training cells) or "os" (ordered
            statistic: noise = the k-th smallest training cell, robust to other targets and
            clutter edges in the training region).
        guard_range, guard_doppler: guard half-widths (bins). The defaults cover the window
            correlation spans (a periodic Blackman window correlates range bins up to 4 apart,
            a Hann window Doppler bins up to 2 apart), so the CUT is independent of its
            training cells, as the threshold formula assumes.
        train_range, train_doppler: training half-widths beyond the guard (bins).
        false_alarm_rate: design probability that a noise-only cell is declared a detection.
        os_rank: for "os", k as a fraction of the number of training cells (k = round(f N)).
    """

    kind: str = "os"
    guard_range: int = 4
    guard_doppler: int = 2
    train_range: int = 8
    train_doppler: int = 2
    false_alarm_rate: float = 1e-3
    os_rank: float = 0.75

    def __post_init__(self):
        if self.kind not in CFAR_KINDS:
            raise ValueError(f"CfarConfig.kind: expected one of {CFAR_KINDS}, found {self.kind!r}")
        for name in ("guard_range", "guard_doppler", "train_range", "train_doppler"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"CfarConfig.{name}: expected an int >= 0, found {value!r}")
        if self.train_range + self.train_doppler == 0:
            raise ValueError("CfarConfig: train_range and train_doppler are both 0 (no training)")
        if not 0.0 < self.false_alarm_rate < 1.0:
            raise ValueError(
                f"CfarConfig.false_alarm_rate: expected in (0, 1), found {self.false_alarm_rate}"
            )
        if not 0.0 < self.os_rank <= 1.0:
            raise ValueError(f"CfarConfig.os_rank: expected in (0, 1], found {self.os_rank}")

    def training_offsets(self) -> np.ndarray:
        """(N, 2) int (range, Doppler) offsets of the training cells from the CUT."""
        ar, ad = self.guard_range + self.train_range, self.guard_doppler + self.train_doppler
        dr, dd = np.meshgrid(np.arange(-ar, ar + 1), np.arange(-ad, ad + 1), indexing="ij")
        guard = (np.abs(dr) <= self.guard_range) & (np.abs(dd) <= self.guard_doppler)
        return np.stack([dr[~guard], dd[~guard]], axis=1)


# ---------------------------------------------------------------------------------------------
# CFAR threshold (NumPy/SciPy, once per config)


def _power_correlation(w: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """|rho(lag)|^2: correlation of |X_k|^2 and |X_{k+lag}|^2 for white noise through window w.

    For a windowed FFT of white complex Gaussian noise, `E[X_k conj(X_{k+l})]` is proportional
    to `sum_n w_n^2 exp(j 2 pi l n / N)`; for complex Gaussians the power correlation is its
    squared modulus (normalised).
    """
    n = w.size
    w2 = w.astype(np.float64) ** 2
    rho = np.exp(2j * np.pi * np.outer(lags, np.arange(n)) / n) @ w2 / w2.sum()
    return np.abs(rho) ** 2


def effective_training_cells(
    cfar: CfarConfig, range_window: np.ndarray, doppler_window: np.ndarray
) -> float:
    """N_eff = N^2 / sum_ij corr(P_i, P_j) over the training cells (Satterthwaite).

    Windowed FFT bins are correlated, so the training mean averages fewer independent values
    than N; this is the number of independent cells with the same variance of the mean.
    """
    off = cfar.training_offsets()
    dr = off[:, 0][:, None] - off[:, 0][None, :]
    dd = off[:, 1][:, None] - off[:, 1][None, :]
    # Correlations of the distinct lags only, then looked up (lag + max_lag indexes them).
    lag_r, lag_d = int(np.abs(dr).max()), int(np.abs(dd).max())
    corr_r = _power_correlation(range_window, np.arange(-lag_r, lag_r + 1))
    corr_d = _power_correlation(doppler_window, np.arange(-lag_d, lag_d + 1))
    corr = corr_r[dr + lag_r] * corr_d[dd + lag_d]
    return float(off.shape[0] ** 2 / corr.sum())


def effective_channels(channel_gain: np.ndarray) -> float:
    """K_eff = (sum g)^2 / sum g^2 for noise powers g per channel summed non-coherently."""
    g = np.asarray(channel_gain, np.float64).ravel()
    return float(g.sum() ** 2 / (g**2).sum())


def _os_quantiles(k_eff: float, rank: float, n: float) -> np.ndarray:
    """Gamma(K) values at 1000 equal-probability nodes of the rank-th order statistic of n
    cells: its quantile q = F(Z_(rank)) is Beta(rank, n - rank + 1), so the mean over these
    nodes of a smooth function of Z is a midpoint rule for its expectation."""
    t = (np.arange(1000) + 0.5) / 1000
    return stats.gamma.ppf(stats.beta.ppf(t, rank, n - rank + 1), k_eff)


def cfar_threshold_scale(
    cfar: CfarConfig,
    num_channels: float,
    range_window: np.ndarray,
    doppler_window: np.ndarray,
) -> tuple[float, float]:
    """The CFAR scale alpha for the design false-alarm rate, and the noise-mean factor.

    Noise model: in each cell the non-coherent sum of K channels of complex Gaussian noise is
    Gamma(K, theta) (K = `num_channels`, possibly an effective non-integer K from unequal
    channel gains, `effective_channels`). Correlated training cells are replaced by N_eff
    independent ones (`effective_training_cells`).

    - CA: Z = mean of N cells, N_eff Z / theta ~ Gamma(N_eff K) approximately, so
      `X / Z ~ F(2K, 2 N_eff K)` and `alpha = F.isf(Pfa; 2K, 2 N_eff K)`. For K = 1 and
      independent cells this is the classical `N (Pfa^(-1/N) - 1)`.
    - OS: Z = k-th smallest; `Pfa(alpha) = E_q[Gamma_K.sf(alpha Gamma_K.ppf(q))]`,
      q ~ Beta(k', N_eff - k' + 1) with k' = k N_eff / N (the order statistic of N correlated
      cells spreads like that of N_eff independent ones); solved for alpha with Brent's method.

    Returns:
        (alpha, noise_scale): noise_scale turns Z into the noise mean K theta (1 for CA,
        K / Gamma_K.ppf(k / (N + 1)) for OS).
    """
    k_eff = float(num_channels)
    n = cfar.training_offsets().shape[0]
    n_eff = effective_training_cells(cfar, range_window, doppler_window)
    pfa = cfar.false_alarm_rate
    if cfar.kind == "ca":
        return float(stats.f.isf(pfa, 2.0 * k_eff, 2.0 * n_eff * k_eff)), 1.0
    rank = _os_rank(cfar, n)
    rank_eff = max(1.0, rank * n_eff / n)
    z = _os_quantiles(k_eff, rank_eff, n_eff)

    def false_alarm(alpha):
        return float(np.mean(stats.gamma.sf(alpha * z, k_eff)))

    noise_scale = k_eff / stats.gamma.ppf(rank / (n + 1.0), k_eff)
    return _solve_false_alarm(false_alarm, pfa), float(noise_scale)


def _solve_false_alarm(false_alarm, pfa: float) -> float:
    """The alpha with `false_alarm(alpha) = pfa`, for a false-alarm rate falling in alpha.

    The bracket [1e-3, hi] doubles hi until the rate is below `pfa`; the root is found in
    log alpha (alpha spans decades across K and Pfa) to a relative 1e-12.
    """
    lo, hi = 1e-3, 1.0
    while false_alarm(hi) > pfa:
        hi *= 2.0
        if hi > 1e8:
            raise ValueError(f"CfarConfig: no threshold reaches false_alarm_rate {pfa}")
    log_alpha = optimize.brentq(
        lambda u: false_alarm(math.exp(u)) - pfa, math.log(lo), math.log(hi), xtol=1e-12
    )
    return math.exp(log_alpha)


# ---------------------------------------------------------------------------------------------
# JAX path


def range_doppler_power(rd: jax.Array) -> jax.Array:
    """Non-coherent range-Doppler map `P[..., r, d] = sum_c |X[..., r, d, c]|^2` (float32)."""
    return jnp.sum(jnp.real(rd) ** 2 + jnp.imag(rd) ** 2, axis=-1)


def _box_sum(power: jax.Array, half_range: int, half_doppler: int) -> jax.Array:
    """Circular box sum over (2 a + 1) x (2 b + 1) cells, separable (rolls, no FFT: an FFT
    convolution's float32 error scales with the strongest cell and would swamp the noise sums
    around a strong target)."""
    acc = power
    for s in range(1, half_range + 1):
        acc = acc + jnp.roll(power, s, axis=-2) + jnp.roll(power, -s, axis=-2)
    out = acc
    for s in range(1, half_doppler + 1):
        out = out + jnp.roll(acc, s, axis=-1) + jnp.roll(acc, -s, axis=-1)
    return out


def _os_rank(cfar: CfarConfig, n: int) -> int:
    return max(1, min(n, int(round(cfar.os_rank * n))))


def _training_values(power: jax.Array, cfar: CfarConfig) -> jax.Array:
    """(..., R, D, N) training values of every cell: `power[..., r + dr_i, d + dd_i]`
    (circular), one gather with indices built in the graph."""
    offsets = cfar.training_offsets()
    *lead, num_range, num_doppler = power.shape
    rows = (
        jnp.arange(num_range, dtype=jnp.int32)[:, None, None]
        + jnp.asarray(offsets[:, 0], jnp.int32)[None, None, :]
    ) % num_range
    cols = (
        jnp.arange(num_doppler, dtype=jnp.int32)[None, :, None]
        + jnp.asarray(offsets[:, 1], jnp.int32)[None, None, :]
    ) % num_doppler
    flat = power.reshape(*lead, num_range * num_doppler)
    return flat[..., rows * num_doppler + cols]


def cfar_statistic(power: jax.Array, cfar: CfarConfig) -> jax.Array:
    """The CFAR training statistic Z of every cell of `power` (..., R, D), both axes circular.

    CA: the mean of the N training cells. OS: their k-th smallest, k = round(os_rank N).
    The full OS map needs a selection over N values per cell (slow on CPU: tens of ms per
    256 x 16 map); `cfar_detect` does not need it, and the detector evaluates Z only at the
    reported points (`cfar_statistic_at`).
    """
    n = cfar.training_offsets().shape[0]
    if cfar.kind == "ca":
        outer = _box_sum(
            power, cfar.guard_range + cfar.train_range, cfar.guard_doppler + cfar.train_doppler
        )
        inner = _box_sum(power, cfar.guard_range, cfar.guard_doppler)
        return (outer - inner) / n
    # k-th smallest = (n - k + 1)-th largest.
    return jax.lax.top_k(_training_values(power, cfar), n - _os_rank(cfar, n) + 1)[0][..., -1]


def cfar_statistic_at(
    power: jax.Array, range_bin: jax.Array, doppler_bin: jax.Array, cfar: CfarConfig
) -> jax.Array:
    """Z (as `cfar_statistic`) only at the cells (range_bin[i], doppler_bin[i]) of a (R, D) map.

    Returns:
        (P,) float32.
    """
    offsets = cfar.training_offsets()
    num_range, num_doppler = power.shape
    rows = (range_bin[:, None] + jnp.asarray(offsets[:, 0], jnp.int32)[None, :]) % num_range
    cols = (doppler_bin[:, None] + jnp.asarray(offsets[:, 1], jnp.int32)[None, :]) % num_doppler
    training = power[rows, cols]  # (P, N)
    n = offsets.shape[0]
    if cfar.kind == "ca":
        return jnp.mean(training, axis=-1)
    return jax.lax.top_k(training, n - _os_rank(cfar, n) + 1)[0][..., -1]


def cfar_detect(power: jax.Array, threshold_scale, cfar: CfarConfig) -> jax.Array:
    """2-D CFAR test `P > alpha Z` on every cell of `power` (..., R, D), both axes circular.

    CA: Z the training mean. OS: `P > alpha Z_(k)` holds exactly when at least k training
    cells satisfy `alpha T_i < P`, so the test counts instead of selecting (a comparison and
    a sum; a per-cell selection over N values is more than ten times slower on CPU).

    Returns:
        detections, bool (..., R, D).
    """
    if cfar.kind == "ca":
        return power > threshold_scale * cfar_statistic(power, cfar)
    n = cfar.training_offsets().shape[0]
    below = threshold_scale * _training_values(power, cfar) < power[..., None]
    return jnp.sum(below.astype(jnp.int32), axis=-1) >= _os_rank(cfar, n)


def _local_maximum(power: jax.Array) -> jax.Array:
    """True where a cell is >= its 8 neighbours (circular)."""
    best = jnp.full_like(power, -jnp.inf)
    for dr in (-1, 0, 1):
        for dd in (-1, 0, 1):
            if dr or dd:
                best = jnp.maximum(best, jnp.roll(power, (dr, dd), axis=(-2, -1)))
    return power >= best
