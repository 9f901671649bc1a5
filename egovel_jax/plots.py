"""Figures of docs/design.md §8 (matplotlib, Agg): velocities vs truth, network +-2 sigma, NEES."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.stats import chi2  # noqa: E402

AXES = ("x", "y", "z")


def _time(res) -> np.ndarray:
    return res.timestamps - res.timestamps[0]


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _per_axis_figure(res, path: Path, title: str, draw) -> Path:
    """Three stacked per-axis panels over time; `draw(ax, i, t)` fills panel i."""
    t = _time(res)
    fig, axs = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for i, ax in enumerate(axs):
        draw(ax, i, t)
        ax.set_ylabel(f"v_{AXES[i]} (m/s)")
        ax.grid(alpha=0.3)
    axs[0].legend(ncol=3, fontsize=8)
    axs[0].set_title(title)
    axs[-1].set_xlabel("time (s)")
    return _save(fig, path)


def plot_velocities(res, path: Path) -> Path:
    """Radar-frame velocity per axis of every method against the ground truth."""

    def draw(ax, i, t):
        ax.plot(t, res.truth[:, i], "k-", lw=2.0, label="ground truth")
        for name, e in res.estimates.items():
            ax.plot(t, e.velocity[:, i], lw=1.0, label=name)

    return _per_axis_figure(res, path, f"{res.sequence} ({res.source}): radar-frame velocity", draw)


def plot_network_sigma(res, path: Path, method: str = "cvrdcnet") -> Path:
    """The network's mean +-2 sigma band per axis against the ground truth."""
    e = res.estimates[method]
    sig = np.sqrt(np.diagonal(e.covariance, axis1=1, axis2=2))

    def draw(ax, i, t):
        lo, hi = e.velocity[:, i] - 2 * sig[:, i], e.velocity[:, i] + 2 * sig[:, i]
        ax.fill_between(t, lo, hi, alpha=0.3, label="+-2 sigma")
        ax.plot(t, e.velocity[:, i], lw=1.0, label=method)
        ax.plot(t, res.truth[:, i], "k-", lw=1.5, label="ground truth")

    return _per_axis_figure(res, path, f"{res.sequence}: {method} mean +-2 sigma", draw)


def plot_nees(res, path: Path) -> Path:
    """NEES of the radar-frame velocity over time, with the 95 % chi-square(3) band."""
    t = _time(res)
    fig, ax = plt.subplots(figsize=(11, 4))
    for name, e in res.estimates.items():
        if e.nees is not None:
            ax.semilogy(t, np.maximum(e.nees, 1e-4), lw=1.0, label=name)
    lo, hi = chi2.ppf([0.025, 0.975], 3)
    ax.axhspan(lo, hi, color="g", alpha=0.15, label="95 % band, chi2(3)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("NEES")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(f"{res.sequence}: velocity NEES")
    return _save(fig, path)


def plot_calibration(
    levels: np.ndarray, observed: dict[str, np.ndarray], path: Path, title: str = ""
) -> Path:
    """Expected vs observed coverage per method (mean over axes), the diagonal is calibrated."""
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], "k--", lw=1)
    for name, obs in observed.items():
        ax.plot(levels, obs.mean(1), "o-", ms=3, label=name)
    ax.set_xlabel("expected coverage")
    ax.set_ylabel("observed coverage")
    ax.set_title(title or "calibration")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)
