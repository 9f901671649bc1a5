"""Error-state filter fusing an IMU with radar ego-velocity, as a pure `lax.scan`.

Paper: Rai et al., arXiv 2506.14294, Sec. III-B and Algorithm 1 (design notes: docs/design.md).
The state and measurement model are in `egovel_jax.ekf.model`, the radar update (the paper's
EKF, an iterated EKF or an unscented update, `run_filter(..., update=...)`) in
`egovel_jax.ekf.updates`; this module propagates and runs the scan.

Structure of `run_filter`
    The radar stamps cut the IMU stream into intervals (`inputs.StepSchedule`). An outer
    `lax.scan` runs over the intervals; each propagates its K IMU steps and ends with the masked
    update of the radar frame at the interval's end, i.e. at the frame's own stamp. Between two
    updates the biases are constant, so the nominal state of all K steps is computed at once
    (a running quaternion product and running sums); only the covariance recursion runs as an
    inner `lax.scan` over the steps. The result is the same as a plain per-step loop
    (`reference.run_filter_reference`, the same equations in NumPy).

Frames and conventions
    W world, ENU (z up); I the IMU frame; R the radar frame (x boresight, y left, z up).
    `q_WI` is the Hamilton unit quaternion, scalar-last `(x, y, z, w)`, mapping I-frame vectors
    into W (`so3` module). `R_imu_radar` (= R_IR) maps radar-frame vectors into I and
    `p_imu_radar` (= p_IR) is the radar origin in I, i.e. together they are T_imu_radar.

Nominal state (`NavState`)
    q_WI, v_W (IMU velocity in W), p_W (IMU position in W), b_g, b_a (gyro and accelerometer
    biases, in I).

Error state (12-dim, `x = [dtheta, dv, db_g, db_a]`)
    dtheta is the attitude error **in the world frame** ("global" error):
    `R_WI_true = Exp(dtheta) R_WI`. dv, db_g, db_a are additive. Position is propagated
    nominally and is not part of the error state (no update corrects it). The world-frame
    attitude error makes the transition matrix unipotent (no Exp(-w dt) block), which keeps
    the propagation cheap, and P[0:3, 0:3] reads directly as tilt (x, y) and yaw (z)
    uncertainty: yaw is unobservable from radar-frame velocity, and its variance only grows.

IMU mechanisation (midpoint rule), per step of length dt
    The readings w_m, a_m are the IMU samples linearly interpolated at the step's midpoint (a
    radar stamp splits an IMU step into two such sub-steps), and R is the attitude at the
    midpoint; both make the integration second-order accurate in dt.
    w = w_m - b_g,  a = a_m - b_a,  R = R(q (x) Exp(w dt / 2)),
    q <- q (x) Exp(w dt),   v <- v + (R a - g_W) dt,   p <- p + v dt + (R a - g_W) dt^2 / 2,
    biases constant (random walk in the error model). g_W = (0, 0, 9.81) in ENU is the
    specific force a stationary accelerometer reads, rotated to W.

Error propagation, first order (Phi = I + F dt, Qd = G Qc G^T dt)
    dtheta' = dtheta - R dt db_g              (+ noise R n_g dt)
    dv'     = dv - [R a]x dt dtheta - R dt db_a  (+ noise R n_a dt)
    db_g'   = db_g (+ n_bg dt),   db_a' = db_a (+ n_ba dt)
    Qd = blockdiag(R diag(s_g^2) R^T, R diag(s_a^2) R^T, diag(s_bg^2), diag(s_ba^2)) dt
    with the continuous noise densities s_g (rad/s/sqrt(Hz)), s_a (m/s^2/sqrt(Hz)), s_bg
    (rad/s^2/sqrt(Hz)), s_ba (m/s^3/sqrt(Hz)).

Measurement (a radar frame at its own stamp)
    z = R_IR^T (R_WI^T v_W + [w_I]x p_IR),  w_I = gyro(t_radar) - b_g,
    with gyro(t_radar) linearly interpolated between the IMU samples around the stamp.
    H = dh/dx at x = 0, in closed form (`model.measurement_and_jacobian`; the same as
    `measurement_jacobian`, by `jax.jacfwd`)
    H = [R_IR^T R^T [v]x,  R_IR^T R^T,  R_IR^T [p_IR]x,  0].
    Measurement covariance: R_k = (1 - alpha) R_fixed + alpha s Sigma_k, alpha =
    `network_cov_weight` (0: the paper's `ekf_vm`, 1: `ekf_vm_sigma`), s = `network_cov_scale`.
    Update ("ekf", the default): S = H P H^T + R_k, K = P H^T S^-1 (closed-form 3x3
    Cholesky), dx = K y, Joseph form P = (I - K H) P (I - K H)^T + K R_k K^T, symmetrised,
    its diagonal loaded by 16 eps (float32 definiteness); "iekf" and "ukf" replace how dx and
    P come about (`egovel_jax.ekf.updates`), not the rest. Chi-square gate: a frame whose
    NIS = y^T S^-1 y exceeds `gate_threshold` is not applied. A frame is invalid (skipped) when
    `radar_valid` is False, the measurement (or a needed Sigma) is not finite, or S is not
    positive definite; every quantity is computed on sanitised values and selected with
    `jnp.where`, so neither the outputs nor the gradients see a NaN.
    Error reset: q <- Exp(dtheta) (x) q, v += dv, b += db; P <- G P G^T with
    G = blockdiag(I + [dtheta/2]x, I, I, I) (the global-error reset Jacobian).
    Log-likelihood of an applied frame: -(NIS + log det S + 3 log 2 pi) / 2.

Robust fusion (off by default; `ROBUST_DEFAULTS` turns it on, docs/fusion.md)
    Per measurement axis i, with e_i = y_i^2 / S_ii: a Huber inflation of the axis's variance
    by max(1, e_i / c), an online variance scale lambda_i by covariance matching, and a source
    health state (average of e_i with hysteresis and a failure-offset test) that stops using an
    axis that stays inconsistent and uses it again once it has come back, and a fading memory
    on P along an axis whose normalised innovations persist with one sign (the state, not the
    source, is off) (`egovel_jax.ekf.robust`).
    The state of these rules (`SourceState`) is carried by the scan and returned in
    `FilterOutputs.final.source`.

Differentiability
    Every field of `FilterParams` is differentiable (the gate decision itself is a step
    function: its threshold has zero gradient, and a frame crossing it changes the loss
    discontinuously). Use `gate_threshold = inf` while tuning if that matters.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from egovel_jax import so3
from egovel_jax.ekf.inputs import FilterInputs
from egovel_jax.ekf.linalg import mm as _mm
from egovel_jax.ekf.linalg import mv as _mv
from egovel_jax.ekf.linalg import sym as _sym
from egovel_jax.ekf.linalg import transpose as _t
from egovel_jax.ekf.model import (
    ERROR_STATE_DIM,
    NavState,
    inject_error,
    measurement_covariance,
    measurement_jacobian,
    measurement_model,
)
from egovel_jax.ekf.params import DEFAULT_GATE, FilterParams, make_params
from egovel_jax.ekf.robust import ROBUST_DEFAULTS, SourceState, initial_source_state
from egovel_jax.ekf.updates import UKF_ALPHA, UPDATES, radar_update, update_config

__all__ = [
    "CPU_COMPILER_OPTIONS",
    "UPDATES",
    "UPDATE_OPTIONS",
    "jit_filter",
    "DEFAULT_GATE",
    "ERROR_STATE_DIM",
    "FilterParams",
    "NavState",
    "FilterInit",
    "FilterOutputs",
    "ROBUST_DEFAULTS",
    "SourceState",
    "initial_source_state",
    "make_params",
    "measurement_model",
    "measurement_jacobian",
    "measurement_covariance",
    "inject_error",
    "run_filter",
]

#: The keyword options of `run_filter` that choose the update; static under `jax.jit`.
UPDATE_OPTIONS = ("update", "iekf_iterations", "ukf_alpha", "ukf_beta", "ukf_kappa")

#: XLA options for `jax.jit(run_filter, compiler_options=CPU_COMPILER_OPTIONS)` on CPU (also under
#: vmap and grad). Measured with jax 0.10.2 on 2 cores: XLA:CPU's newer fusion emitters take about
#: twice as long to compile this graph (4 s instead of 2 s forward, 14 s instead of 7 s for the
#: gradient) and run it no faster, and every new input shape compiles anew; and under `vmap` the
#: batched 12x12 products are otherwise handed to YNNPACK one call per filter step, which made 8
#: batched sequences slower than 8 sequential runs. Results are unchanged (same equations).
CPU_COMPILER_OPTIONS = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_cpu_experimental_ynn_fusion_type": "",
}


def jit_filter(fn=None, **options):
    """`jax.jit(fn)` with `CPU_COMPILER_OPTIONS` when running on CPU.

    Args:
        fn: the function to compile (default `run_filter`, whose `UPDATE_OPTIONS` are then
            static: `jit_filter()(params, inputs, init, update="ukf")` works).
        **options: keyword arguments bound to `fn` before compiling (static), e.g.
            `jit_filter(update="iekf", iekf_iterations=5)`.
    """
    static = UPDATE_OPTIONS if fn is None else ()
    fn = run_filter if fn is None else fn
    if options:
        fn = functools.partial(fn, **options)
        static = tuple(k for k in static if k not in options)
    kw = {"compiler_options": CPU_COMPILER_OPTIONS} if jax.default_backend() == "cpu" else {}
    return jax.jit(fn, static_argnames=static, **kw)


class FilterInit(NamedTuple):
    """Initial (or final) filter state: the nominal state, the 12x12 error covariance and
    the source state (None: `initial_source_state`)."""

    state: NavState
    P: Array
    source: SourceState | None = None


class FilterOutputs(NamedTuple):
    """Everything `run_filter` returns (M IMU stamps, N radar frames).

    Attributes:
        imu_state: NavState with leading (M,): nominal state at every IMU stamp (after all
            radar updates at earlier stamps, before one at the same stamp).
        imu_P_diag: (M, 12) diagonal of the error covariance at IMU stamps.
        radar_predicted: (N, 3) m/s, predicted measurement h(x^-) at the radar stamp (the
            sigma-point mean for the unscented update).
        radar_innovation: (N, 3) z - h(x^-) (0 for invalid frames).
        radar_innovation_cov: (N, 3, 3) S = H P^- H^T + R_k (unscented: P_zz + R_k), with R_k
            as the update used it (noise scale, robust weight and distrusted axes applied).
        radar_measurement_cov: (N, 3, 3) that R_k. Per axis, 1 - R_ii / S_ii is the share
            of the innovation the update takes (its scalar gain).
        radar_nis: (N,) normalised innovation squared y^T S^-1 y (0 for invalid frames).
        radar_applied, radar_gated, radar_invalid, radar_rejected: (N,) bool; exactly one is
            True per frame (rejected: valid, not gated, but its source is distrusted).
        radar_robust_weight: (N, 3) w_i >= 1, the factor the robust update put on each
            axis's variance.
        radar_source: SourceState with leading (N,): noise scale, NIS average and health
            after each frame.
        radar_log_likelihood: (N,) Gaussian log-density of the innovation for applied frames
            (0 otherwise): -(NIS + log det S + 3 log 2 pi) / 2.
        radar_state: NavState with leading (N,): posterior state at the radar stamp.
        radar_P: (N, 12, 12) posterior error covariance at the radar stamp.
        radar_velocity: (N, 3) m/s, h(x^+): the filter's radar-frame velocity after the update.
        radar_velocity_cov: (N, 3, 3) H^+ P^+ H^+T, its covariance.
        log_likelihood: () sum of `radar_log_likelihood`.
        final: FilterInit at the last IMU stamp (to continue with the next chunk of data).
    """

    imu_state: NavState
    imu_P_diag: Array
    radar_predicted: Array
    radar_innovation: Array
    radar_innovation_cov: Array
    radar_measurement_cov: Array
    radar_nis: Array
    radar_applied: Array
    radar_gated: Array
    radar_invalid: Array
    radar_rejected: Array
    radar_robust_weight: Array
    radar_source: SourceState
    radar_log_likelihood: Array
    radar_state: NavState
    radar_P: Array
    radar_velocity: Array
    radar_velocity_cov: Array
    log_likelihood: Array
    final: FilterInit


# --- propagation --------------------------------------------------------------------------------


def _propagate_nominal(params: FilterParams, state: NavState, gyro, accel, dt):
    """Mechanise K midpoint-rule steps at once (the biases are constant between updates).

    The attitude is a running product of the step increments, velocity and position running
    sums. Returns the states at the ends of the steps (K, ...) and, for the covariance, the
    midpoint attitude R (K, 3, 3) and the specific force in W, R a (K, 3).
    """
    w = gyro - state.b_g[None, :]
    a = accel - state.b_a[None, :]
    half = so3.exp_quat(0.5 * w * dt[:, None])  # Exp(w dt / 2)
    dq = so3.multiply(half, half)  # Exp(w dt)
    q_rel = jax.lax.associative_scan(so3.multiply, dq)  # dq_0 (x) ... (x) dq_k
    q_end = so3.normalize(so3.multiply(state.q_WI[None, :], q_rel))
    q_start = jnp.concatenate([state.q_WI[None, :], q_end[:-1]], axis=0)
    R_mid = so3.quat_to_matrix(so3.multiply(q_start, half))
    f_W = _mv(R_mid, a)  # specific force in W
    acc_W = f_W - params.gravity_W[None, :]
    v_end = state.v_W[None, :] + jnp.cumsum(acc_W * dt[:, None], axis=0)
    v_start = jnp.concatenate([state.v_W[None, :], v_end[:-1]], axis=0)
    dp = v_start * dt[:, None] + 0.5 * acc_W * (dt * dt)[:, None]
    p_end = state.p_W[None, :] + jnp.cumsum(dp, axis=0)
    return q_end, v_end, p_end, R_mid, f_W


def _transition_rows(R_mid: Array, f_W: Array, dt: Array) -> Array:
    """The non-identity rows of Phi = I + N: N[0:6, :] as (K, 6, 12).

    Rows 0-2 (dtheta): -R dt at the db_g columns; rows 3-5 (dv): -[R a]x dt at dtheta and
    -R dt at db_a. Rows 6-11 of N are zero.
    """
    Rd = R_mid * dt[:, None, None]
    Wd = so3.skew(f_W) * dt[:, None, None]
    zero = jnp.zeros_like(Rd)
    top = jnp.concatenate([zero, zero, -Rd, zero], axis=-1)
    bottom = jnp.concatenate([-Wd, zero, zero, -Rd], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def _process_noise(params: FilterParams, R_mid: Array, dt: Array) -> Array:
    """Qd per step, (K, 12, 12): white gyro/accel noise rotated to W, bias walks in I."""
    dtc = dt[:, None, None]
    q_th = _mm(R_mid * (params.gyro_noise_density**2)[None, None, :], _t(R_mid)) * dtc
    q_v = _mm(R_mid * (params.accel_noise_density**2)[None, None, :], _t(R_mid)) * dtc
    eye = jnp.eye(3, dtype=dt.dtype)[None]
    q_bg = eye * (params.gyro_bias_random_walk**2)[None, None, :] * dtc
    q_ba = eye * (params.accel_bias_random_walk**2)[None, None, :] * dtc
    zero = jnp.zeros_like(q_th)
    return jnp.concatenate(
        [
            jnp.concatenate([q_th, zero, zero, zero], axis=-1),
            jnp.concatenate([zero, q_v, zero, zero], axis=-1),
            jnp.concatenate([zero, zero, q_bg, zero], axis=-1),
            jnp.concatenate([zero, zero, zero, q_ba], axis=-1),
        ],
        axis=-2,
    )


def _transform(P: Array, N6: Array) -> Array:
    """(I + E N6) P (I + E N6)^T for symmetric P, batched; E = [I_6; 0] (12x6).

    Phi = I + E N6 only changes the dtheta and dv rows, so with X = N6 P (6, 12):
    Phi P Phi^T = P + E X + (E X)^T + E (X N6^T) E^T, about a third of the dense product.
    """
    X = _mm(N6, P)
    return _add_rows(P, X, _mm(X, _t(N6)))


def _add_rows(P: Array, X: Array, Z: Array) -> Array:
    """P + E X + (E X)^T + E Z E^T for X (.., 6, 12) and Z (.., 6, 6).

    Assembled from its four 6x6 blocks: zero-padding X (the obvious form) costs XLA:CPU one
    more kernel per step of the covariance scan, and this sum is bit-identical to it.
    """
    X_l, X_r = X[..., :, :6], X[..., :, 6:]
    top = jnp.concatenate([P[..., :6, :6] + X_l + _t(X_l) + Z, P[..., :6, 6:] + X_r], axis=-1)
    bottom = jnp.concatenate([P[..., 6:, :6] + _t(X_r), P[..., 6:, 6:]], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def _propagate_covariance(P0: Array, N6: Array, Qd: Array) -> tuple[Array, Array]:
    """P_k = Phi_k P_k-1 Phi_k^T + Qd_k over the K steps of an interval, Phi_k = I + E N6_k.

    Returns P after the last step and diag(P_k) after every step, (K, 12). A `lax.scan`: on
    CPU each step is a few small fused kernels, so the structured product of `_transform`
    (no dense 12x12 Phi) is what keeps a step cheap. Padded steps (N6 = 0, Qd = 0) are exact
    identities.

    Under reverse-mode autodiff the step is rematerialised (`jax.checkpoint`): the linearised
    scan then stacks only the carry P per step, and the backward pass recomputes the two small
    products of `_transform` from it. On XLA:CPU every stacked intermediate is one more kernel
    per step in both directions, and those per-kernel costs, not the arithmetic, dominate the
    gradient (60 s at 200 Hz: about 20 % faster, BENCHMARKS.md). The forward pass is
    unchanged.
    """

    def step(P, transition):
        n6, q = transition
        P = _transform(P, n6) + q
        return P, jnp.diagonal(P)

    return jax.lax.scan(jax.checkpoint(step), P0, (N6, Qd))


# --- the filter ---------------------------------------------------------------------------------


class _Packing:
    """The scan's per-interval outputs as one array per dtype, and back.

    A `lax.scan` writes each of its stacked outputs into its result with one kernel per
    iteration; the filter's ~35 output arrays per interval then cost more than its update on
    XLA:CPU. Packed, the outputs of an interval are one float and one bool array (and the
    per-step ones one float array). `pack` records the layout while the scan body is traced,
    `unpack` reads it after the scan; the values are unchanged (a concatenation and slices).
    """

    def __init__(self, lead: int):
        self.lead = lead  # leading axes kept (1 for the per-step outputs of an interval)
        self.layout = None

    def pack(self, tree):
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        lead = leaves[0].shape[: self.lead]
        dtypes = list(dict.fromkeys(x.dtype for x in leaves))
        self.layout = (treedef, [(x.shape[self.lead :], x.dtype) for x in leaves], dtypes)
        return tuple(
            jnp.concatenate([x.reshape(lead + (-1,)) for x in leaves if x.dtype == d], axis=-1)
            for d in dtypes
        )

    def unpack(self, packed):
        treedef, shapes, dtypes = self.layout
        offsets = dict.fromkeys(dtypes, 0)
        leaves = []
        for shape, dtype in shapes:
            block = packed[dtypes.index(dtype)]
            start, size = offsets[dtype], math.prod(shape)
            offsets[dtype] = start + size
            leaves.append(block[..., start : start + size].reshape(block.shape[:-1] + shape))
        return jax.tree_util.tree_unflatten(treedef, leaves)


def _check_arguments(params: FilterParams, inputs: FilterInputs, init: FilterInit) -> None:
    """Shapes and dtypes are static under jit, so these checks run once, at trace time."""
    if inputs.imu_timestamps.ndim != 1:
        raise ValueError(
            "inputs: expected one sequence, imu_timestamps of shape (M,), found shape "
            f"{inputs.imu_timestamps.shape}; batch with jax.vmap(run_filter, in_axes=(None, 0, 0))"
        )
    if init.P.shape != (ERROR_STATE_DIM, ERROR_STATE_DIM):
        raise ValueError(f"init.P: expected shape (12, 12), found {init.P.shape}")
    for name, value in init.state._asdict().items():
        want = (4,) if name == "q_WI" else (3,)
        if value.shape != want:
            raise ValueError(f"init.state.{name}: expected shape {want}, found {value.shape}")
    dtype = init.P.dtype
    for label, tree in (("params", params), ("inputs", inputs), ("init", init)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            if jnp.issubdtype(leaf.dtype, jnp.floating) and leaf.dtype != dtype:
                raise ValueError(
                    f"{label}{jax.tree_util.keystr(path)}: expected dtype {dtype} (that of "
                    f"init.P), found {leaf.dtype}; build all three with the same dtype"
                )


def run_filter(
    params: FilterParams,
    inputs: FilterInputs,
    init: FilterInit,
    *,
    update: str = "ekf",
    iekf_iterations: int = 3,
    ukf_alpha: float = UKF_ALPHA,
    ukf_beta: float = 2.0,
    ukf_kappa: float = 0.0,
) -> FilterOutputs:
    """Run the error-state filter over one sequence (pure; jit, vmap and grad it from outside).

    Structure: an outer `lax.scan` over the J intervals of the schedule (the N + 1 intervals
    that radar stamps cut the IMU stream into, long ones split into chunks, `StepSchedule`);
    each interval propagates its K midpoint-rule steps (nominal state vectorised over the
    steps, covariance by an inner `lax.scan`) and ends with the masked radar update at the
    radar frame's own stamp, or with none. See the module docstring for the equations and
    `egovel_jax.ekf.updates` for the three updates.

    Args:
        params: FilterParams.
        inputs: FilterInputs from `make_filter_inputs` (or one row of `stack_filter_inputs`).
        init: FilterInit at the first IMU stamp (`init_from_groundtruth`, `init_from_data`).
        update: "ekf" (the paper's), "iekf" (iterated) or "ukf" (unscented). Static, like
            the options below (`UPDATE_OPTIONS`; `jit_filter` marks them so).
        iekf_iterations: Gauss-Newton steps of "iekf" (1 is the EKF update).
        ukf_alpha, ukf_beta, ukf_kappa: the scaled sigma points of "ukf".

    Returns:
        FilterOutputs (the same fields for every update).

    Raises:
        ValueError: batched inputs (use `jax.vmap`), wrong state shapes, mixed float dtypes,
            or an unknown update or bad update option.
    """
    config = update_config(
        update,
        iekf_iterations=iekf_iterations,
        ukf_alpha=ukf_alpha,
        ukf_beta=ukf_beta,
        ukf_kappa=ukf_kappa,
    )
    _check_arguments(params, inputs, init)
    xs = _interval_inputs(inputs, init.P.dtype)
    source0 = initial_source_state(init.P.dtype) if init.source is None else init.source
    # The carried source state is packed too: about 9 fewer copies per interval.
    per_step, per_interval, source_packing = _Packing(1), _Packing(0), _Packing(0)

    def interval(carry, xs):
        state, P, source = carry
        gyro, accel, dt, frame = xs
        q_end, v_end, p_end, R_mid, f_W = _propagate_nominal(params, state, gyro, accel, dt)
        N6 = _transition_rows(R_mid, f_W, dt)
        Qd = _process_noise(params, R_mid, dt)
        P, P_diag = _propagate_covariance(P, N6, Qd)
        P = _sym(P)  # rounding makes the propagated P drift from symmetry; undo it per interval
        state = NavState(q_WI=q_end[-1], v_W=v_end[-1], p_W=p_end[-1], b_g=state.b_g, b_a=state.b_a)
        source = source_packing.unpack(source)
        state, P, source, info = radar_update(params, state, P, source, frame, config)
        ys = (per_step.pack((q_end, v_end, p_end, P_diag)), per_interval.pack((info, state, P)))
        return (state, P, source_packing.pack(source)), ys

    (state_f, P_f, source_f), (slots, intervals) = jax.lax.scan(
        # Under reverse-mode autodiff, recompute each interval's forward pass in the backward
        # pass instead of storing its ~250 intermediate arrays per interval: each stored array
        # costs a copy per step of the scan, which made the gradient twice as slow (and memory
        # would grow with the sequence). The forward pass is unchanged.
        jax.checkpoint(interval, policy=jax.checkpoint_policies.nothing_saveable),
        (init.state, init.P, source_packing.pack(source0)),
        xs,
    )
    final = FilterInit(state=state_f, P=P_f, source=source_packing.unpack(source_f))
    return _outputs(inputs, init, per_step.unpack(slots), per_interval.unpack(intervals), final)


def _interval_inputs(inputs: FilterInputs, dtype):
    """The scan's inputs per interval: IMU readings at the slot midpoints (J, K, 3), the slot
    lengths (J, K) and the radar frame that closes the interval (velocity, covariance, valid,
    gyro at its stamp); intervals closed by none (`interval_frame` -1: the chunks inside a
    radar interval, the one after the last frame) get a dummy, invalid frame."""
    sched = inputs.schedule
    num_radar = inputs.radar_timestamps.shape[0]

    def interpolate(x, index, weight):
        w = weight[..., None]
        return (1.0 - w) * x[index] + w * x[index + 1]

    def pad1(x, fill):
        block = jnp.full((1,) + x.shape[1:], fill, dtype=x.dtype)
        return jnp.concatenate([x, block], axis=0)

    gyro_radar = interpolate(inputs.gyro, sched.radar_imu_index, sched.radar_imu_weight)
    closing = jnp.where(sched.interval_frame >= 0, sched.interval_frame, num_radar)
    frames = (
        pad1(inputs.radar_velocity, 0.0)[closing],
        jnp.concatenate([inputs.radar_covariance, jnp.eye(3, dtype=dtype)[None]], axis=0)[closing],
        pad1(inputs.radar_valid, False)[closing],
        pad1(gyro_radar, 0.0)[closing],
    )
    return (
        interpolate(inputs.gyro, sched.slot_imu_index, sched.slot_imu_weight),
        interpolate(inputs.accel, sched.slot_imu_index, sched.slot_imu_weight),
        sched.slot_dt,
        frames,
    )


def _outputs(inputs: FilterInputs, init: FilterInit, slots, intervals, final) -> FilterOutputs:
    """FilterOutputs from the scan's per-step (J, K, ..) and per-interval (J, ..) outputs."""
    sched = inputs.schedule
    q_s, v_s, p_s, Pd_s = slots
    info, radar_state, radar_P = intervals
    k = sched.slot_dt.shape[1]
    # Biases during interval j are the posterior biases of interval j - 1 (the initial ones for
    # j = 0); `radar_state` is still per interval here.
    bg_i = jnp.concatenate([init.state.b_g[None], radar_state.b_g[:-1]], axis=0)
    ba_i = jnp.concatenate([init.state.b_a[None], radar_state.b_a[:-1]], axis=0)
    # Each radar frame's outputs are those of the interval it closes.
    info, radar_state, radar_P = jax.tree_util.tree_map(
        lambda x: x[sched.frame_interval], (info, radar_state, radar_P)
    )

    def flat(x0, x):
        return jnp.concatenate([x0[None], x.reshape((-1,) + x.shape[2:])], axis=0)[sched.imu_slot]

    s0 = init.state
    imu_state = NavState(
        q_WI=flat(s0.q_WI, q_s),
        v_W=flat(s0.v_W, v_s),
        p_W=flat(s0.p_W, p_s),
        b_g=flat(s0.b_g, jnp.broadcast_to(bg_i[:, None, :], (bg_i.shape[0], k, 3))),
        b_a=flat(s0.b_a, jnp.broadcast_to(ba_i[:, None, :], (ba_i.shape[0], k, 3))),
    )
    return FilterOutputs(
        imu_state=imu_state,
        imu_P_diag=flat(jnp.diagonal(init.P), Pd_s),
        radar_predicted=info.predicted,
        radar_innovation=info.innovation,
        radar_innovation_cov=info.innovation_cov,
        radar_measurement_cov=info.measurement_cov,
        radar_nis=info.nis,
        radar_applied=info.applied,
        radar_gated=info.gated,
        radar_invalid=info.invalid,
        radar_rejected=info.rejected,
        radar_robust_weight=info.robust_weight,
        radar_source=info.source,
        radar_log_likelihood=info.log_likelihood,
        radar_state=radar_state,
        radar_P=radar_P,
        radar_velocity=info.velocity,
        radar_velocity_cov=info.velocity_cov,
        log_likelihood=jnp.sum(info.log_likelihood),
        final=final,
    )
