"""Filter throughput: `run_filter` (jit, vmap, grad) against a NumPy loop and filterpy.

    python -m bench.bench_filter [--duration 60] [--batches 8 64] [--repeats 15] [--json PATH]
        [--updates ekf iekf ukf]

(The targets these figures are held to: docs/design.md and BENCHMARKS.md.)

Workload: `duration` s of 200 Hz IMU and 5 Hz radar (`bench._filter_data`), float32 for JAX,
float64 for the NumPy baselines (what they would use). Figures, each from the same run:

- `jax`: IMU steps/s of `ekf.jit_filter()` on one sequence (12,000 propagation steps and 300
  updates for 60 s; timed interleaved with the gradient below, and `alone`: call after call,
  as a loop over sequences runs it), and of
  `jit_filter(vmap(run_filter))` over 8 and 64 sequences (steps of all sequences per second;
  `scaling` is that over the single-sequence rate);
- `realistic`: the same `run_filter` on a recorded-looking schedule of the same duration
  (`make_realistic_streams`: 20 us IMU and 1 ms radar stamp jitter, IMU 2 s before the first
  and 3 s after the last radar frame, a 1 s radar dropout; lead, trail and dropout shrink in
  proportion below 12 s), timed interleaved with the clean one, with its schedule's J
  intervals x K slots and padding ratio J K / (M + N), and `alone` as above; `unchunked` is
  the same sequence with one interval per radar frame, all padded to the longest
  (`steps_per_interval`, the schedule before chunks), timed back to back;
- `numpy_reference`: `egovel_jax.ekf.reference.run_filter_reference`, the straightforward per-step
  NumPy implementation of the same equations (dense 12x12 Phi, `np.linalg.inv`);
- `filterpy`: filterpy's `ExtendedKalmanFilter` driven with the same model: its `predict` with
  our Phi and Qd per step (the nominal state mechanised in `predict_x`), its Joseph-form `update`
  with our closed-form H, and our gate and error reset around it;
- `gradient`: `jax.grad` of the mean squared radar-frame velocity error with respect to the
  four noise densities of `FilterParams`, against the same loss without the gradient (`forward`)
  and against `run_filter`. `before` is the same gradient with the covariance step of the
  propagation not rematerialised (the code before that change), traced in the same run;
- `updates`: the same `run_filter`, loss forward and gradient with each radar update
  (`run_filter(..., update=...)`: "ekf", "iekf", "ukf" with their default options), timed
  interleaved with the figures above ("ekf" is `jax.single` and `gradient` themselves), each
  checked against `run_filter_reference` with the same update.

Each baseline's result is checked against the reference (max velocity difference), so the
speeds compare the same computation.
"""

from __future__ import annotations

import argparse
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bench import _timing
from bench._filter_data import (
    NOISE,
    P_IMU_RADAR,
    R_IMU_RADAR,
    REALISTIC,
    Streams,
    make_realistic_streams,
    make_streams,
)
from egovel_jax import ekf
from egovel_jax.ekf import filter as filter_module
from egovel_jax.ekf.reference import (  # the same NumPy rotation helpers as the reference
    _quat_exp,
    _quat_mul,
    _quat_to_matrix,
    _skew,
    run_filter_reference,
)
from egovel_jax.ekf.updates import update_config


def _params(dtype=None):
    return ekf.make_params(
        R_imu_radar=R_IMU_RADAR,
        p_imu_radar=P_IMU_RADAR,
        measurement_covariance=0.05**2,
        dtype=dtype,
        **NOISE,
    )


def _inputs(s: Streams, steps_per_interval=None):
    return ekf.make_filter_inputs(
        s.t_imu, s.gyro, s.accel, s.t_radar, s.z, s.radar_cov, steps_per_interval=steps_per_interval
    )


def _longest_radar_interval(s: Streams) -> int:
    """Steps of the longest radar interval plus one: the K of the schedule without chunks."""
    bounds = np.concatenate([s.t_imu[:1], s.t_radar, s.t_imu[-1:]])
    lo = np.searchsorted(s.t_imu, bounds[:-1], side="right")
    hi = np.searchsorted(s.t_imu, bounds[1:], side="left")
    return int(np.max(np.maximum(hi - lo, 0) + 1))


def _schedule_figures(inputs: ekf.FilterInputs) -> dict:
    j, k = (int(d) for d in inputs.schedule.slot_dt.shape)
    return {
        "intervals": j,
        "steps_per_interval": k,
        "slots": j * k,
        "padding_ratio": j * k / (inputs.num_imu + inputs.num_radar),
    }


# --- filterpy driven with the same model ------------------------------------------------------


def _filterpy_filter(init: ekf.FilterInit, nav: dict, g_W: np.ndarray):
    """filterpy's `ExtendedKalmanFilter` whose `predict_x` mechanises the nominal state `nav`."""
    from filterpy.kalman import ExtendedKalmanFilter

    class Nominal(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            w, a, dt = u
            R = _quat_to_matrix(_quat_mul(nav["q_WI"], _quat_exp(0.5 * w * dt)))
            acc = R @ a - g_W
            q = _quat_mul(nav["q_WI"], _quat_exp(w * dt))
            nav["q_WI"] = q / np.linalg.norm(q)
            nav["p_W"] = nav["p_W"] + nav["v_W"] * dt + 0.5 * acc * dt * dt
            nav["v_W"] = nav["v_W"] + acc * dt
            # the error state stays zero between updates (F 0 = 0)

    kf = Nominal(dim_x=12, dim_z=3)
    kf.x = np.zeros(12)
    kf.P = np.asarray(init.P, np.float64).copy()
    return kf


class _FilterpyRun:
    """One run of the error-state EKF on filterpy: our Phi, Qd, H, gate and reset around it."""

    def __init__(self, params: ekf.FilterParams, s: Streams, init: ekf.FilterInit):
        p = {k: np.asarray(v, dtype=np.float64) for k, v in params._asdict().items()}
        self.s, self.R_IR, self.p_IR = s, p["R_imu_radar"], p["p_imu_radar"]
        self.qc = [p[k] ** 2 for k in NOISE]  # gyro, accel, gyro walk, accel walk (FilterParams)
        self.R_meas = p["measurement_covariance"]
        self.gate = float(p["gate_threshold"])
        self.nav = {k: np.asarray(v, np.float64).copy() for k, v in init.state._asdict().items()}
        self.kf = _filterpy_filter(init, self.nav, p["gravity_W"])
        self.out = np.zeros((s.t_radar.size, 3))

    def propagate(self, i, t0, t1):
        t, nav, qc = self.s.t_imu, self.nav, self.qc
        dt = t1 - t0
        wgt = (0.5 * (t0 + t1) - t[i]) / (t[i + 1] - t[i])
        w = (1 - wgt) * self.s.gyro[i] + wgt * self.s.gyro[i + 1] - nav["b_g"]
        a = (1 - wgt) * self.s.accel[i] + wgt * self.s.accel[i + 1] - nav["b_a"]
        R = _quat_to_matrix(_quat_mul(nav["q_WI"], _quat_exp(0.5 * w * dt)))
        F = np.eye(12)
        F[0:3, 6:9] = -R * dt
        F[3:6, 0:3] = -_skew(R @ a) * dt
        F[3:6, 9:12] = -R * dt
        Q = np.zeros((12, 12))
        Q[0:3, 0:3] = R @ np.diag(qc[0]) @ R.T * dt
        Q[3:6, 3:6] = R @ np.diag(qc[1]) @ R.T * dt
        Q[6:9, 6:9] = np.diag(qc[2]) * dt
        Q[9:12, 9:12] = np.diag(qc[3]) * dt
        self.kf.F, self.kf.Q = F, Q
        self.kf.predict(u=(w, a, dt))

    def h(self, x, gyro_r):
        """h(nominal (+) x): the measurement model at the error state x."""
        nav = self.nav
        R = _quat_to_matrix(_quat_mul(_quat_exp(x[0:3]), nav["q_WI"]))
        w = gyro_r - nav["b_g"] - x[6:9]
        return self.R_IR.T @ (R.T @ (nav["v_W"] + x[3:6]) + np.cross(w, self.p_IR))

    def H_jac(self, x):
        A = self.R_IR.T @ _quat_to_matrix(self.nav["q_WI"]).T
        H = np.zeros((3, 12))
        H[:, 0:3] = A @ _skew(self.nav["v_W"])
        H[:, 3:6] = A
        H[:, 6:9] = self.R_IR.T @ _skew(self.p_IR)
        return H

    def update(self, j):
        t, tr, kf = self.s.t_imu, self.s.t_radar, self.kf
        i = min(max(int(np.searchsorted(t, tr[j], side="right")) - 1, 0), t.size - 2)
        wgt = min(max((tr[j] - t[i]) / (t[i + 1] - t[i]), 0.0), 1.0)
        gyro_r = (1 - wgt) * self.s.gyro[i] + wgt * self.s.gyro[i + 1]
        H = self.H_jac(kf.x)
        y = self.s.z[j] - self.h(kf.x, gyro_r)
        S = H @ kf.P @ H.T + self.R_meas
        if float(y @ np.linalg.solve(S, y)) <= self.gate:
            kf.update(self.s.z[j], self.H_jac, lambda x: self.h(x, gyro_r), R=self.R_meas)
            self.reset(kf.x)
        self.out[j] = self.h(np.zeros(12), gyro_r)

    def reset(self, dx):
        """Inject the error state into the nominal one and reset it (P <- G P G^T)."""
        nav, kf = self.nav, self.kf
        q = _quat_mul(_quat_exp(dx[0:3]), nav["q_WI"])
        nav["q_WI"] = q / np.linalg.norm(q)
        nav["v_W"] = nav["v_W"] + dx[3:6]
        nav["b_g"] = nav["b_g"] + dx[6:9]
        nav["b_a"] = nav["b_a"] + dx[9:12]
        G = np.eye(12)
        G[0:3, 0:3] += 0.5 * _skew(dx[0:3])
        P = G @ kf.P @ G.T
        kf.P = 0.5 * (P + P.T)
        kf.x = np.zeros(12)


def run_filterpy(params: ekf.FilterParams, s: Streams, init: ekf.FilterInit) -> np.ndarray:
    """The error-state EKF of `egovel_jax.ekf` on filterpy's `ExtendedKalmanFilter`.

    filterpy holds the 12-dim error state x (zero between updates) and P; `predict_x` mechanises
    the nominal state with the midpoint rule (module docstring of `egovel_jax.ekf.filter`), F and
    Q are Phi = I + F dt and Qd of that step; `update` is filterpy's Joseph-form EKF update with
    H = [R_IR^T R^T [v]x, R_IR^T R^T, R_IR^T [p_IR]x, 0]; the chi-square gate is applied before
    it and the error reset (injection, P <- G P G^T) after it.

    Returns:
        (N, 3) posterior radar-frame velocity h(x+) at the radar stamps (float64).
    """
    f = _FilterpyRun(params, s, init)
    t, tr = s.t_imu, s.t_radar
    j, t_cur = 0, t[0]
    for i in range(t.size - 1):
        while j < tr.size and tr[j] < t[i + 1]:
            f.propagate(i, t_cur, tr[j])
            t_cur = tr[j]
            f.update(j)
            j += 1
        f.propagate(i, t_cur, t[i + 1])
        t_cur = t[i + 1]
    return f.out


# --- the gradient -----------------------------------------------------------------------------


def _velocity_loss(noise, params, inputs, init, truth, update="ekf"):
    p = params._replace(
        gyro_noise_density=noise[0],
        accel_noise_density=noise[1],
        gyro_bias_random_walk=noise[2],
        accel_bias_random_walk=noise[3],
    )
    out = ekf.run_filter(p, inputs, init, update=update)
    err = out.radar_velocity - truth
    return jnp.mean(err * err)


def _propagate_covariance_without_remat(P0, N6, Qd):
    """The covariance scan as it was before the step was rematerialised (for `before`)."""

    def step(P, transition):
        n6, q = transition
        P = filter_module._transform(P, n6) + q
        return P, jnp.diagonal(P)

    return jax.lax.scan(step, P0, (N6, Qd))


def _grad_fn(update="ekf"):
    return ekf.jit_filter(jax.grad(functools.partial(_velocity_loss, update=update)))


def _update_calls(update, params, inputs, init, args) -> dict:
    """run_filter, the loss forward and its gradient with one update (for the interleaving)."""
    run_u = ekf.jit_filter(update=update)
    loss_u = ekf.jit_filter(functools.partial(_velocity_loss, update=update))
    grad_u = _grad_fn(update)
    return {
        f"{update}_run_filter": lambda: run_u(params, inputs, init),
        f"{update}_forward": lambda: loss_u(*args),
        f"{update}_gradient": lambda: grad_u(*args),
    }


def _update_figures(update, t, calls, steps, params, streams, ref_args, init) -> dict:
    """The `updates` entry of one update (module docstring), from the interleaved timings."""
    out = jax.tree_util.tree_map(np.asarray, calls[f"{update}_run_filter"]())
    ref = run_filter_reference(params, *ref_args, init, update=update)
    run_t, fwd_t, grad_t = (t[f"{update}_{k}"] for k in ("run_filter", "forward", "gradient"))
    grad = calls[f"{update}_gradient"]()
    cfg = update_config(update)
    options = {"iekf": {"iekf_iterations": cfg.iekf_iterations}}.get(update, {})
    if update == "ukf":
        options = {"ukf_alpha": cfg.ukf_alpha, "ukf_beta": cfg.ukf_beta, "ukf_kappa": cfg.ukf_kappa}
    return {
        "options": options,
        "run_filter": run_t,
        "imu_steps_per_s": run_t.rate(steps),
        "forward": fwd_t,
        "gradient": grad_t,
        "gradient_over_forward": grad_t.median / fwd_t.median,
        "gradient_over_run_filter": grad_t.median / run_t.median,
        "gradient_finite": bool(all(np.all(np.isfinite(np.asarray(g))) for g in grad)),
        "applied_frames": int(out.radar_applied.sum()),
        "velocity_rmse_vs_truth": float(
            np.sqrt(np.mean((out.radar_velocity - streams.z_true) ** 2))
        ),
        "max_abs_velocity_diff_vs_reference": float(
            np.max(np.abs(out.radar_velocity - ref.radar_velocity))
        ),
    }


class _Realistic(NamedTuple):
    """The realistic schedule's streams, inputs (chunked and not), outputs and figures."""

    schedule: dict
    streams: Streams
    inputs: ekf.FilterInputs
    unchunked: ekf.FilterInputs
    init: ekf.FilterInit
    steps: int
    out: object
    out_unchunked: object
    t_unchunked: _timing.Timing


def _realistic(duration, params, run_fn, baseline_repeats, block) -> _Realistic:
    """The realistic schedule (module docstring), chunked (the default) and without chunks; the
    unchunked one timed here, back to back."""
    shrink = min(1.0, duration / 12.0)
    schedule = {k: v * shrink if k in ("lead_s", "trail_s", "dropout_s") else v
                for k, v in REALISTIC.items()}  # fmt: skip
    real = make_realistic_streams(duration, **schedule)
    real_inputs = _inputs(real)
    real_unchunked = _inputs(real, steps_per_interval=_longest_radar_interval(real))
    real_init = ekf.init_from_groundtruth(real.q0, real.v0)
    real_out = jax.tree_util.tree_map(np.asarray, run_fn(params, real_inputs, real_init))
    real_out_u = jax.tree_util.tree_map(np.asarray, run_fn(params, real_unchunked, real_init))
    t_unchunked = _timing.time_call(
        lambda: run_fn(params, real_unchunked, real_init), repeats=baseline_repeats, block=block
    )
    steps = int(real.t_imu.size - 1)
    outputs = (real_out, real_out_u, t_unchunked)
    return _Realistic(schedule, real, real_inputs, real_unchunked, real_init, steps, *outputs)


def _ref_args(streams: Streams) -> tuple:
    """The raw-stream arguments of `run_filter_reference` (between params and init)."""
    return (
        streams.t_imu,
        streams.gyro,
        streams.accel,
        streams.t_radar,
        streams.z,
        streams.radar_cov,
        np.ones(int(streams.t_radar.size), bool),
    )


def _gradient_calls(params, inputs, init, streams, before, updates, calls) -> tuple:
    """Add the loss forward, the gradient(s) and the other updates' calls to `calls`.

    Returns:
        (args of the loss, the gradient's value, the before-change gradient's value or None).
    """
    truth = jnp.asarray(streams.z_true, dtype=inputs.gyro.dtype)
    noise = (
        params.gyro_noise_density,
        params.accel_noise_density,
        params.gyro_bias_random_walk,
        params.accel_bias_random_walk,
    )
    args = (noise, params, inputs, init, truth)
    loss_fn = ekf.jit_filter(_velocity_loss)
    grad_fn = _grad_fn()
    calls["forward"] = lambda: loss_fn(*args)
    calls["gradient"] = lambda: grad_fn(*args)
    grad = [np.asarray(g) for g in grad_fn(*args)]
    g_before = None
    if before:
        # `run_filter` looks `_propagate_covariance` up when it is traced, so a function
        # traced while the old step is in place is the code before the change.
        current = filter_module._propagate_covariance
        filter_module._propagate_covariance = _propagate_covariance_without_remat
        try:
            grad_before = _grad_fn()
            g_before = [np.asarray(g) for g in grad_before(*args)]
        finally:
            filter_module._propagate_covariance = current
        calls["gradient_before"] = lambda: grad_before(*args)
    for update in updates:
        if update == "ekf":  # the figures above are the EKF's
            calls.update(ekf_run_filter=calls["run_filter"], ekf_forward=calls["forward"])
            calls["ekf_gradient"] = calls["gradient"]
        else:
            calls.update(_update_calls(update, params, inputs, init, args))
    return args, grad, g_before


#: The EKF's calls of `updates` are those of `jax.single` and `gradient`: timed once.
_EKF_ALIASES = {
    "ekf_run_filter": "run_filter",
    "ekf_forward": "forward",
    "ekf_gradient": "gradient",
}


def _time_calls(calls: dict, repeats: int, block) -> dict:
    """Time `calls` interleaved, round by round; the EKF's aliases get their originals' times."""
    timed = {k: f for k, f in calls.items() if k not in _EKF_ALIASES}
    t = _timing.time_interleaved(timed, repeats=repeats, block=block)
    t.update({k: t[v] for k, v in _EKF_ALIASES.items() if k in calls})
    return t


def _baseline_figures(inputs, duration, steps, frames, t, out, ref, t_ref, t_fp, v_fp) -> dict:
    """`workload`, `jax` (its single-sequence figures), `numpy_reference` and `filterpy`."""
    t_jax = t["run_filter"]
    jax_rate = t_jax.rate(steps)
    return {
        "workload": {
            "duration_s": duration,
            "imu_rate_hz": 200.0,
            "radar_rate_hz": 5.0,
            "imu_steps": steps,
            "radar_frames": frames,
            **_schedule_figures(inputs),
            "dtype_jax": "float32",
            "dtype_baselines": "float64",
        },
        "jax": {
            "single": {"timing": t_jax, "imu_steps_per_s": jax_rate},
            "vmap": [],
            "max_abs_velocity_diff_vs_reference": float(
                np.max(np.abs(out.radar_velocity - ref.radar_velocity))
            ),
            "applied_frames": int(out.radar_applied.sum()),
            "speedup_vs_numpy_reference": jax_rate / t_ref.rate(steps),
            "speedup_vs_filterpy": jax_rate / t_fp.rate(steps),
        },
        "numpy_reference": {
            "timing": t_ref,
            "imu_steps_per_s": t_ref.rate(steps),
            "applied_frames": int(ref.radar_applied.sum()),
        },
        "filterpy": {
            "timing": t_fp,
            "imu_steps_per_s": t_fp.rate(steps),
            "max_abs_velocity_diff_vs_reference": float(np.max(np.abs(v_fp - ref.radar_velocity))),
        },
    }


def _realistic_figures(duration, real: _Realistic, t_real, jax_rate) -> dict:
    """The `realistic` entry (module docstring)."""
    return {
        "workload": {
            "duration_s": duration,
            **real.schedule,
            "imu_steps": real.steps,
            "radar_frames": int(real.streams.t_radar.size),
            **_schedule_figures(real.inputs),
        },
        "timed": "interleaved with run_filter on the clean schedule, round by round",
        "timing": t_real,
        "imu_steps_per_s": t_real.rate(real.steps),
        "over_clean": t_real.rate(real.steps) / jax_rate,
        "applied_frames": int(real.out.radar_applied.sum()),
        "max_abs_velocity_diff_vs_unchunked": float(
            np.max(np.abs(real.out.radar_velocity - real.out_unchunked.radar_velocity), initial=0.0)
        ),
        "unchunked": {
            "what": "one interval per radar frame, every one padded to the longest",
            **_schedule_figures(real.unchunked),
            "timing": real.t_unchunked,
            "imu_steps_per_s": real.t_unchunked.rate(real.steps),
        },
    }


def _gradient_figures(t, grad, g_before) -> dict:
    """The `gradient` entry, with its `before` where the before-change gradient was timed."""
    result = {
        "what": "jax.grad of mean squared radar-frame velocity error w.r.t. the 4 noise densities",
        "timed": "interleaved with run_filter and the forward loss, round by round",
        "forward": t["forward"],
        "gradient": t["gradient"],
        "gradient_over_forward": t["gradient"].median / t["forward"].median,
        "gradient_over_run_filter": t["gradient"].median / t["run_filter"].median,
        "finite": bool(all(np.all(np.isfinite(g)) for g in grad)),
    }
    if g_before is not None:
        result["before"] = {
            "what": "the same gradient without the rematerialised covariance step",
            "gradient": t["gradient_before"],
            "gradient_over_forward": t["gradient_before"].median / t["forward"].median,
            "max_rel_diff_vs_after": float(
                max(
                    np.max(np.abs(a - b) / (np.abs(b) + 1e-30))
                    for a, b in zip(g_before, grad, strict=True)
                )
            ),
        }
    return result


def _updates_figures(updates, t, calls, steps, params, streams, init) -> dict:
    """The `updates` entry (module docstring): one `_update_figures` per update."""
    result = {
        "what": "run_filter (IMU steps/s), the loss forward and the gradient of "
        "`gradient` with each radar update, on the workload of `jax.single`",
        "timed": "interleaved with run_filter and the gradient above, round by round",
    }
    jax_rate = t["run_filter"].rate(steps)
    for update in updates:
        figures = _update_figures(
            update, t, calls, steps, params, streams, _ref_args(streams), init
        )
        figures["imu_steps_per_s_over_ekf"] = figures["imu_steps_per_s"] / jax_rate
        result[update] = figures
    return result


def _vmap_figures(duration, batches, k, params, repeats, block, jax_rate) -> list[dict]:
    """`jax.vmap`: `run_filter` vmapped over each batch of sequences (one K for all)."""
    figures = []
    for b in batches:
        seqs = [make_streams(duration, seed=i) for i in range(b)]
        k = max(k, *(int(_inputs(x).schedule.slot_dt.shape[1]) for x in seqs))
        batch = ekf.stack_filter_inputs([_inputs(x, steps_per_interval=k) for x in seqs])
        inits = [ekf.init_from_groundtruth(x.q0, x.v0) for x in seqs]
        init_b = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *inits)
        vrun = ekf.jit_filter(jax.vmap(ekf.run_filter, in_axes=(None, 0, 0)))
        t_b = _timing.time_call(
            lambda vrun=vrun, batch=batch, init_b=init_b: vrun(params, batch, init_b),
            repeats=repeats if b <= 8 else max(3, repeats // 3),
            block=block,
        )
        total = sum(int(x.t_imu.size - 1) for x in seqs)
        figures.append(
            {
                "batch": b,
                "timing": t_b,
                "imu_steps_per_s": t_b.rate(total),
                "scaling_vs_single": t_b.rate(total) / jax_rate,
            }
        )
    return figures


def run(
    duration: float = 60.0,
    batches: tuple[int, ...] = (8, 64),
    repeats: int = 15,
    baseline_repeats: int = 3,
    before: bool = True,
    gradient: bool = True,
    updates: tuple[str, ...] = ekf.UPDATES,
) -> dict:
    """All filter figures as a JSON-ready dict (see the module docstring).

    Args:
        duration: seconds of data per sequence.
        batches: sequence counts for the vmapped runs.
        repeats, baseline_repeats: timed calls of the JAX functions and of the NumPy baselines.
        before: also time the gradient as traced before the covariance step was rematerialised.
        gradient: time the gradient at all (its compilation is the slowest part).
        updates: the radar updates of the `updates` entry (needs `gradient`; () skips it).
    """
    if duration <= 0:
        raise ValueError(f"duration: expected > 0 s, found {duration}")
    block = _timing.jax_block
    streams = make_streams(duration)
    params = _params()
    inputs = _inputs(streams)
    init = ekf.init_from_groundtruth(streams.q0, streams.v0)
    steps = int(streams.t_imu.size - 1)
    frames = int(streams.t_radar.size)

    run_fn = ekf.jit_filter()
    out = jax.tree_util.tree_map(np.asarray, run_fn(params, inputs, init))
    real = _realistic(duration, params, run_fn, baseline_repeats, block)

    # The NumPy baselines (seconds per call): a few calls, no warm-up needed.
    ref_args = _ref_args(streams)
    t_ref = _timing.time_call(
        lambda: run_filter_reference(params, *ref_args, init), repeats=baseline_repeats, warmup=0
    )
    ref = run_filter_reference(params, *ref_args, init)
    t_fp = _timing.time_call(
        lambda: run_filterpy(params, streams, init), repeats=baseline_repeats, warmup=0
    )
    v_fp = run_filterpy(params, streams, init)

    # run_filter, the loss forward and the gradient(s), interleaved round by round.
    calls = {
        "run_filter": lambda: run_fn(params, inputs, init),
        "realistic": lambda: run_fn(params, real.inputs, real.init),
    }
    if gradient:
        _, grad, g_before = _gradient_calls(params, inputs, init, streams, before, updates, calls)
    t = _time_calls(calls, repeats, block)
    jax_rate = t["run_filter"].rate(steps)
    # The filter alone, call after call (what a loop over sequences sees): in the rounds above
    # the gradient's working set passes through the caches between two calls of it.
    alone = {
        k: _timing.time_call(calls[k], repeats=repeats, block=block)
        for k in ("run_filter", "realistic")
    }

    result = _baseline_figures(inputs, duration, steps, frames, t, out, ref, t_ref, t_fp, v_fp)
    result["realistic"] = _realistic_figures(duration, real, t["realistic"], jax_rate)
    for entry, key, n in ((result["jax"]["single"], "run_filter", steps),
                          (result["realistic"], "realistic", real.steps)):  # fmt: skip
        entry["alone"] = {"timing": alone[key], "imu_steps_per_s": alone[key].rate(n)}
    if gradient:
        result["gradient"] = _gradient_figures(t, grad, g_before)
        if updates:
            result["updates"] = _updates_figures(updates, t, calls, steps, params, streams, init)
    k = int(inputs.schedule.slot_dt.shape[1])
    result["jax"]["vmap"] = _vmap_figures(duration, batches, k, params, repeats, block, jax_rate)
    return result


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--batches", type=int, nargs="*", default=[8, 64])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--baseline-repeats", type=int, default=3)
    ap.add_argument("--no-before", action="store_true", help="skip the before-change gradient")
    ap.add_argument(
        "--updates",
        nargs="*",
        default=list(ekf.UPDATES),
        choices=list(ekf.UPDATES),
        help="radar updates to time with their gradient (default: all; none: skip)",
    )
    ap.add_argument("--json", default=None, help="write the figures here")
    a = ap.parse_args(argv)
    res = _timing.wrap(
        "filter",
        lambda: run(
            a.duration,
            tuple(a.batches),
            a.repeats,
            a.baseline_repeats,
            not a.no_before,
            updates=tuple(a.updates),
        ),
    )
    j = res["jax"]
    w = res["workload"]
    print(
        f"run_filter: {j['single']['imu_steps_per_s']:.3g} IMU steps/s "
        f"({w['intervals']} x {w['steps_per_interval']} slots, padding x{w['padding_ratio']:.2f})"
    )
    r = res["realistic"]
    for label, x in (("realistic schedule", r), ("  unchunked", r["unchunked"])):
        f = x.get("workload", x)
        print(
            f"{label}: {x['imu_steps_per_s']:.3g} IMU steps/s ({f['intervals']} x "
            f"{f['steps_per_interval']} slots, padding x{f['padding_ratio']:.2f})"
        )
    for v in j["vmap"]:
        print(
            f"  vmap {v['batch']:3d}: {v['imu_steps_per_s']:.3g} steps/s "
            f"(x{v['scaling_vs_single']:.2f})"
        )
    print(
        f"numpy reference: {res['numpy_reference']['imu_steps_per_s']:.3g} steps/s "
        f"(jax x{j['speedup_vs_numpy_reference']:.1f}); filterpy "
        f"{res['filterpy']['imu_steps_per_s']:.3g} (jax x{j['speedup_vs_filterpy']:.1f})"
    )
    g = res["gradient"]
    print(f"gradient / forward: {g['gradient_over_forward']:.2f}")
    if "before" in g:
        print(f"  before: {g['before']['gradient_over_forward']:.2f}")
    for name, u in res.get("updates", {}).items():
        if isinstance(u, dict):
            print(
                f"update {name}: {u['imu_steps_per_s']:.3g} IMU steps/s "
                f"(x{u['imu_steps_per_s_over_ekf']:.2f} the EKF), gradient / forward "
                f"{u['gradient_over_forward']:.2f}, vs reference "
                f"{u['max_abs_velocity_diff_vs_reference']:.1e} m/s"
            )
    if a.json:
        _timing.write_json(a.json, res)


if __name__ == "__main__":
    main()
