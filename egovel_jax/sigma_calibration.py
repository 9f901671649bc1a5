"""The network's Sigma calibrated through the filter (the paper's future work, Sec. V).

The paper's uncertainty-aware EKF (v_m, Sigma_m) came out slightly worse than the fixed-R one,
which it blames on a Sigma that is not calibrated. Here a small per-axis map from the
network's Sigma_k to the measurement covariance R_k is learned by maximising the filter's own
log-likelihood of the measurements, with the gradient taken through `ekf.run_filter` and
vmapped over padded sequences:

    sigma_i = sqrt(Sigma_ii),  rho = Sigma / (sigma sigma^T)            (correlations kept)
    sigma'_i = exp(log_scale_i / 2) * sigma_i ** power_i                (power: optional)
    R_ij = rho_ij sigma'_i sigma'_j + delta_ij exp(2 log_floor_i)

The objective is `-(1/N) sum_k log N(y_k; 0, S_k)`, `S_k = H P_k^- H^T + R_k`, the filter's
innovation likelihood (`FilterOutputs.log_likelihood`) on sequences with ground-truth starts:
it rewards an R that explains the innovations the filter actually sees, which is what fusion
needs (a Sigma fitted to the network's errors alone ignores the errors' correlation over time
that the filter integrates). The map is stored in the run directory (`sigma_map.json`) and used
by fusion as the method `cvrdcnet_ekf_vm_sigma_cal`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import ekf

log = logging.getLogger("egovel_jax.sigma_calibration")

FILE_NAME = "sigma_map.json"


class SigmaMap(NamedTuple):
    """Per-axis parameters of the map (module docstring); a pytree, so `jax.grad` sees it."""

    log_scale: jax.Array  # (3,)
    log_floor: jax.Array  # (3,) log of the floor's standard deviation, m/s
    power: jax.Array  # (3,)

    @classmethod
    def identity(cls, scale: float = 1.0, floor: float = 1e-3) -> SigmaMap:
        return cls(
            jnp.full(3, np.log(scale)), jnp.full(3, np.log(floor)), jnp.ones(3)
        )  # fmt: skip

    def to_dict(self) -> dict:
        return {k: np.asarray(v, np.float64).tolist() for k, v in self._asdict().items()}

    @classmethod
    def from_dict(cls, d: dict) -> SigmaMap:
        missing = [k for k in cls._fields if k not in d]
        if missing:
            raise ValueError(f"sigma map: missing {missing}; has {sorted(d)}")
        values = [np.asarray(d[k], np.float64) for k in cls._fields]
        if any(v.shape != (3,) or not np.all(np.isfinite(v)) for v in values):
            raise ValueError(f"sigma map: expected three finite values per field, found {d}")
        return cls(*(jnp.asarray(v, jnp.float32) for v in values))


def apply_map(m: SigmaMap, cov: jax.Array) -> jax.Array:
    """(..., 3, 3) network covariances -> calibrated R (module docstring); differentiable."""
    var = jnp.diagonal(cov, axis1=-2, axis2=-1)
    sigma = jnp.sqrt(jnp.maximum(var, jnp.asarray(1e-12, var.dtype)))
    rho = cov / (sigma[..., :, None] * sigma[..., None, :])
    lead = (1,) * (cov.ndim - 2)  # explicit broadcasting over the leading axes
    scale = jnp.exp(0.5 * m.log_scale).astype(cov.dtype).reshape(lead + (3,))
    mapped = scale * jnp.power(sigma, m.power.astype(cov.dtype).reshape(lead + (3,)))
    floor = jnp.diag(jnp.exp(2.0 * m.log_floor)).astype(cov.dtype).reshape(lead + (3, 3))
    return rho * mapped[..., :, None] * mapped[..., None, :] + floor


class CalibrationProblem(NamedTuple):
    """Stacked sequences for the fit: inputs with the network's raw covariances, starts, params."""

    inputs: ekf.FilterInputs  # leading (S,)
    init: ekf.FilterInit  # leading (S,)
    params: ekf.FilterParams  # shared; network-covariance mode, scale 1, robust rules off


def stack_problem(
    inputs: Sequence[ekf.FilterInputs], inits: Sequence[ekf.FilterInit], params: ekf.FilterParams
) -> CalibrationProblem:
    stacked = ekf.stack_filter_inputs(list(inputs))
    init = jax.tree.map(lambda *x: jnp.stack(x), *inits)
    return CalibrationProblem(stacked, init, params)


def negative_log_likelihood(m: SigmaMap, problem: CalibrationProblem) -> jax.Array:
    """Mean over applied frames of the filter's negative innovation log-likelihood."""

    def one(inputs, init):
        mapped = inputs._replace(radar_covariance=apply_map(m, inputs.radar_covariance))
        out = ekf.run_filter(problem.params, mapped, init)
        return out.log_likelihood, jnp.sum(out.radar_applied.astype(out.log_likelihood.dtype))

    ll, frames = jax.vmap(one)(problem.inputs, problem.init)
    return -jnp.sum(ll) / jnp.maximum(jnp.sum(frames), 1)


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Optimisation of the map: Adam steps and rate, and whether the power is learned."""

    steps: int = 150
    learning_rate: float = 0.05
    fit_power: bool = True


def fit_sigma_map(
    problem: CalibrationProblem, start: SigmaMap, config: FitConfig = FitConfig()
) -> tuple[SigmaMap, list[float]]:
    """Adam on `negative_log_likelihood`; returns the map of the lowest objective seen and the
    objective per step."""
    opt = optax.adam(config.learning_rate)

    @jax.jit
    def step(m, state):
        loss, grad = jax.value_and_grad(negative_log_likelihood)(m, problem)
        if not config.fit_power:
            grad = grad._replace(power=jnp.zeros_like(grad.power))
        with jax.numpy_dtype_promotion("standard"):  # optax's count arithmetic
            updates, state = opt.update(grad, state, m)
        return optax.apply_updates(m, updates), state, loss

    m, state = start, opt.init(start)
    best, best_loss, history = start, np.inf, []
    for _ in range(config.steps):
        new, state, loss = step(m, state)
        loss = float(loss)
        history.append(loss)
        if np.isfinite(loss) and loss < best_loss:
            best, best_loss = m, loss  # the map that produced this loss
        m = new
    if not np.isfinite(best_loss):
        raise FloatingPointError("sigma map fit: the objective was never finite")
    return best, history


def save(m: SigmaMap, run_dir: str | Path, report: dict | None = None) -> Path:
    path = Path(run_dir) / FILE_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"map": m.to_dict(), "report": report or {}}, indent=1) + "\n")
    tmp.replace(path)
    return path


def load(run_dir: str | Path) -> SigmaMap | None:
    """The run's map, or None when it has none (fusion then skips the calibrated method)."""
    path = Path(run_dir) / FILE_NAME
    if not path.is_file():
        return None
    try:
        return SigmaMap.from_dict(json.loads(path.read_text())["map"])
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a sigma map ({e})") from None


# --- a run's calibration ------------------------------------------------------------------------


def consistency(cov: np.ndarray, mean: np.ndarray, truth: np.ndarray) -> dict:
    """How well (N, 3, 3) covariances describe the errors `mean - truth`: per-axis 1-sigma
    coverage (0.68 if Gaussian and right) and the mean NEES r^T R^-1 r (3 if right)."""
    ok = np.all(np.isfinite(mean), 1) & np.all(np.isfinite(truth), 1)
    r, c = (mean - truth)[ok], cov[ok]
    sigma = np.sqrt(np.diagonal(c, axis1=1, axis2=2))
    nees = np.einsum("ni,ni->n", r, np.linalg.solve(c, r[..., None])[..., 0])
    return {"coverage_1sigma": np.mean(np.abs(r) < sigma, axis=0).tolist(),
            "nees_mean": float(np.mean(nees)), "frames": int(ok.sum())}  # fmt: skip


@jax.jit
def _filter_nis_sums(m: SigmaMap, problem: CalibrationProblem):
    # Module-level and jitted once: the map is an argument, not a closure, so the before and
    # after reports of `calibrate_run` share one compilation.
    def one(inputs, init):
        mapped = inputs._replace(radar_covariance=apply_map(m, inputs.radar_covariance))
        out = ekf.run_filter(problem.params, mapped, init)
        applied = out.radar_applied.astype(out.radar_nis.dtype)
        return jnp.sum(out.radar_nis * applied), jnp.sum(applied)

    return jax.vmap(one)(problem.inputs, problem.init)


def filter_nis(m: SigmaMap, problem: CalibrationProblem) -> float:
    """Mean NIS of the applied frames under map `m` (3 for a consistent filter)."""
    nis, n = _filter_nis_sums(m, problem)
    return float(np.sum(nis) / max(float(np.sum(n)), 1.0))


def calibrate_run(
    run_dir: str | Path,
    sequences: Sequence[str],
    config: FitConfig = FitConfig(),
    *,
    progress: bool = True,
) -> tuple[SigmaMap, dict]:
    """Fit the run's map on `sequences` (training/validation runs with ground truth), starting
    from its validation Sigma scale, and store it with the run (`sigma_map.json`).

    The filter is the paper's EKF started from the truth (robust rules off: they would adapt to
    the very miscalibration being fitted), in network-covariance mode with the map in place of
    the scalar scale.
    """
    from . import coloradar
    from .dataset import target_velocity
    from .fusion import FuseConfig, filter_problem
    from .inference import load_trained_model
    from .source_noise import SourceNoise
    from .source_predictions import network_predictions

    model = load_trained_model(run_dir)
    noise = SourceNoise.load(run_dir)
    cfg = FuseConfig(init="groundtruth", robust=False)
    inputs, inits, means, covs, truths, params = [], [], [], [], [], None
    for name in sequences:
        seq = coloradar.open_sequence(name)
        mean, cov = network_predictions(seq, model, progress=progress)
        truth, ok, _ = target_velocity(seq)
        p = filter_problem(seq, mean, cov, cfg, noise)
        inputs.append(p.inputs)
        inits.append(p.init)
        means.append(mean)
        covs.append(cov)
        truths.append(np.where(ok[:, None], truth, np.nan))
        params = p.params._replace(network_cov_scale=p.params.network_cov_scale * 0 + 1.0)
    problem = stack_problem(inputs, inits, params)
    start = SigmaMap.identity(scale=float(noise.network_cov_scale))
    fitted, history = fit_sigma_map(problem, start, config)
    mean, cov, truth = (np.concatenate(x) for x in (means, covs, truths))
    report = {
        "sequences": list(sequences),
        "objective": {"start": history[0], "end": float(min(history)), "steps": len(history)},
        "before": {
            **consistency(
                np.asarray(apply_map(start, jnp.asarray(cov, jnp.float32)), np.float64), mean, truth
            ),
            "filter_nis_mean": filter_nis(start, problem),
        },  # fmt: skip
        "after": {
            **consistency(
                np.asarray(apply_map(fitted, jnp.asarray(cov, jnp.float32)), np.float64),
                mean,
                truth,
            ),
            "filter_nis_mean": filter_nis(fitted, problem),
        },  # fmt: skip
        "fit": dataclasses.asdict(config),
    }
    save(fitted, run_dir, report)
    log.info("sigma map for %s: %s; report %s", run_dir, fitted.to_dict(), report)
    return fitted, report
