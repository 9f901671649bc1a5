"""The same error-state filter as `filter.run_filter`, as a plain NumPy loop over time.

It is the independent reference of the tests and the baseline of the benchmarks, so it is
written the obvious way: one Python iteration per IMU step (split at radar stamps), dense 12x12
matrices, `np.linalg.inv`, a closed-form measurement Jacobian, and no vectorisation over time.
The equations are those of `egovel_jax.ekf.filter` (module docstring): global (world-frame)
attitude error, midpoint-rule mechanisation (readings interpolated at the step midpoint),
first-order Phi and Qd, Joseph-form update, chi-square gate, error reset with
G = blockdiag(I + [dtheta/2]x, I, I, I). The iterated and unscented updates
(`egovel_jax.ekf.updates`) are here too (`update=`): the iterated one with the chart Jacobian in
closed form (through the SO(3) left Jacobian, where `run_filter` uses forward-mode autodiff),
the unscented one with explicit sigma-point loops.

Quaternions are xyzw here too.
"""

from __future__ import annotations

import math

import numpy as np

from egovel_jax.ekf.filter import FilterInit, FilterOutputs, FilterParams, NavState
from egovel_jax.ekf.robust import (
    DISTRUST_SIGMA,
    OFFSET_FRAMES,
    SourceState,
    initial_source_state,
)
from egovel_jax.ekf.updates import UKF_ALPHA

__all__ = ["run_filter_reference", "measurement_jacobian_closed_form"]


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _quat_mul(p, q):
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return np.array(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ]
    )


def _quat_exp(phi):
    theta = math.sqrt(float(phi @ phi))
    if theta < 1e-12:
        return np.array([0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2], 1.0])
    s = math.sin(0.5 * theta) / theta
    return np.array([s * phi[0], s * phi[1], s * phi[2], math.cos(0.5 * theta)])


def _quat_to_matrix(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def measurement_jacobian_closed_form(R_WI, v_W, R_IR, p_IR):
    """H = [R_IR^T R^T [v]x, R_IR^T R^T, R_IR^T [p_IR]x, 0] for the global attitude error."""
    H = np.zeros((3, 12))
    H[:, 0:3] = R_IR.T @ R_WI.T @ _skew(v_W)
    H[:, 3:6] = R_IR.T @ R_WI.T
    H[:, 6:9] = R_IR.T @ _skew(p_IR)
    return H


def _left_jacobian(phi):
    """J_l(phi) of SO(3): Exp(phi + d) = Exp(J_l(phi) d) Exp(phi) to first order in d."""
    theta = math.sqrt(float(phi @ phi))
    K = _skew(phi)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K
    return (
        np.eye(3)
        + (1.0 - math.cos(theta)) / theta**2 * K
        + (theta - math.sin(theta)) / theta**3 * K @ K
    )


def _measure(q, v, bg, gyro_r, R_IR, p_IR, dx):
    """h(x (+) dx) and its Jacobian in dx (the chart of x), closed form.

    With R' = Exp(dtheta) R: d(R'^T v') / d dtheta = R'^T [v']x J_l(dtheta).
    """
    R = _quat_to_matrix(_quat_mul(_quat_exp(dx[0:3]), q) / np.linalg.norm(q))
    v_i, bg_i = v + dx[3:6], bg + dx[6:9]
    z = R_IR.T @ (R.T @ v_i + np.cross(gyro_r - bg_i, p_IR))
    H = measurement_jacobian_closed_form(R, v_i, R_IR, p_IR)
    H[:, 0:3] = H[:, 0:3] @ _left_jacobian(dx[0:3])
    return z, H


def _prior(update, ukf, P, measure):
    """(z^, P_xz, P_zz, H) before the frame's noise: linearised at dx = 0, or unscented."""
    if update != "ukf":
        zhat, H = measure(np.zeros(12))
        return zhat, P @ H.T, H @ P @ H.T, H
    alpha, beta, kappa = ukf
    n = 12
    lam = alpha**2 * (n + kappa) - n
    L = np.linalg.cholesky((n + lam) * P)  # raises LinAlgError where P is not definite
    sigmas = [np.zeros(n)] + [L[:, i] for i in range(n)] + [-L[:, i] for i in range(n)]
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha**2 + beta
    zs = np.array([measure(s)[0] for s in sigmas])
    zhat = wm @ zs
    dz = zs - zhat
    P_xz = sum(w * np.outer(s, d) for w, s, d in zip(wc, sigmas, dz, strict=True))
    P_zz = sum(w * np.outer(d, d) for w, d in zip(wc, dz, strict=True))
    return zhat, P_xz, P_zz, None


def _correct(update, iterations, P, z, y, Rk, S, prior, measure):
    """dx and P+ (before the reset) of the update (`egovel_jax.ekf.updates`), the plain way."""
    zhat, P_xz, _, H = prior
    K = P_xz @ np.linalg.inv(S)
    dx = K @ y
    if update == "ukf":
        return dx, P - K @ S @ K.T
    if update == "iekf":
        for _ in range(iterations - 1):
            z_i, H = measure(dx)
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rk)
            dx = K @ (z - z_i + H @ dx)
    IKH = np.eye(12) - K @ H
    return dx, IKH @ P @ IKH.T + K @ Rk @ K.T


def run_filter_reference(
    params: FilterParams,
    imu_timestamps,
    gyro,
    accel,
    radar_timestamps,
    radar_velocity,
    radar_covariance,
    radar_valid,
    init: FilterInit,
    imu_valid=None,
    *,
    update: str = "ekf",
    iekf_iterations: int = 3,
    ukf_alpha: float = UKF_ALPHA,
    ukf_beta: float = 2.0,
    ukf_kappa: float = 0.0,
) -> FilterOutputs:
    """Run the filter step by step in float64. Arguments as `make_filter_inputs` (raw streams)
    and the update options of `run_filter`.

    Returns a `FilterOutputs` of float64 NumPy arrays with the same meaning as `run_filter`'s.
    """
    kind, ukf = update, (ukf_alpha, ukf_beta, ukf_kappa)  # `update` is the frame's function below
    f = np.dtype(np.float64)
    p = {k: np.asarray(v, dtype=f) for k, v in params._asdict().items()}
    t = np.asarray(imu_timestamps, dtype=np.float64)
    tr = np.asarray(radar_timestamps, dtype=np.float64)
    gyro = np.asarray(gyro, dtype=f)
    accel = np.asarray(accel, dtype=f)
    zs = np.asarray(radar_velocity, dtype=f)
    covs = np.asarray(radar_covariance, dtype=f)
    rvalid = np.asarray(radar_valid, dtype=bool)
    m, n = t.size, tr.size
    ivalid = np.ones(m, bool) if imu_valid is None else np.asarray(imu_valid, dtype=bool)

    # Zero-order hold over invalid or non-finite IMU rows.
    gyro_h, accel_h = gyro.copy(), accel.copy()
    for i in range(1, m):
        ok = ivalid[i] and np.all(np.isfinite(gyro[i])) and np.all(np.isfinite(accel[i]))
        if not ok:
            gyro_h[i], accel_h[i] = gyro_h[i - 1], accel_h[i - 1]

    s = init.state
    q = np.asarray(s.q_WI, f).copy()
    v = np.asarray(s.v_W, f).copy()
    pos = np.asarray(s.p_W, f).copy()
    bg = np.asarray(s.b_g, f).copy()
    ba = np.asarray(s.b_a, f).copy()
    P = np.asarray(init.P, f).copy()
    R_IR, p_IR, g_W = p["R_imu_radar"], p["p_imu_radar"], p["gravity_W"]
    Qc_g, Qc_a = p["gyro_noise_density"] ** 2, p["accel_noise_density"] ** 2
    Qc_bg, Qc_ba = p["gyro_bias_random_walk"] ** 2, p["accel_bias_random_walk"] ** 2
    alpha = p["network_cov_weight"]
    # The source state (robust fusion): noise scale, NIS average, health.
    src = init.source

    # Working copies of every SourceState field (NumPy, float64 / bool), frames as a counter.
    src = initial_source_state() if init.source is None else init.source
    lam, nis_avg, healthy, offset, off_avg, frames, gross, episode, settled = (
        np.array(x, dtype=bool if np.asarray(x).dtype == bool else f) for x in src
    )
    used = [float(frames)]
    src_trace = []

    def source_now() -> SourceState:
        arrays = (lam, nis_avg, healthy, offset, off_avg, np.asarray(used[0], f), gross)
        return SourceState(*(a.copy() for a in arrays + (episode, settled)))

    out_q = np.zeros((m, 4), f)
    out_v = np.zeros((m, 3), f)
    out_p = np.zeros((m, 3), f)
    out_bg = np.zeros((m, 3), f)
    out_ba = np.zeros((m, 3), f)
    out_Pd = np.zeros((m, 12), f)
    r = {
        "predicted": np.zeros((n, 3), f),
        "innovation": np.zeros((n, 3), f),
        "innovation_cov": np.zeros((n, 3, 3), f),
        "nis": np.zeros(n, f),
        "applied": np.zeros(n, bool),
        "gated": np.zeros(n, bool),
        "invalid": np.zeros(n, bool),
        "rejected": np.zeros(n, bool),
        "weight": np.ones((n, 3), f),
        "loglik": np.zeros(n, f),
        "q": np.zeros((n, 4), f),
        "v": np.zeros((n, 3), f),
        "p": np.zeros((n, 3), f),
        "bg": np.zeros((n, 3), f),
        "ba": np.zeros((n, 3), f),
        "P": np.zeros((n, 12, 12), f),
        "velocity": np.zeros((n, 3), f),
        "velocity_cov": np.zeros((n, 3, 3), f),
    }

    def record_imu(i):
        out_q[i], out_v[i], out_p[i], out_bg[i], out_ba[i] = q, v, pos, bg, ba
        out_Pd[i] = np.diag(P)

    def propagate(i, t_from, t_to):
        nonlocal q, v, pos, P
        dt = t_to - t_from
        # Readings linearly interpolated at the step midpoint, attitude at the midpoint.
        wgt = (0.5 * (t_from + t_to) - t[i]) / (t[i + 1] - t[i])
        w = (1.0 - wgt) * gyro_h[i] + wgt * gyro_h[i + 1] - bg
        a = (1.0 - wgt) * accel_h[i] + wgt * accel_h[i + 1] - ba
        R = _quat_to_matrix(_quat_mul(q, _quat_exp(0.5 * w * dt)))
        f_W = R @ a
        acc_W = f_W - g_W
        Phi = np.eye(12, dtype=f)
        Phi[0:3, 6:9] = -R * dt
        Phi[3:6, 0:3] = -_skew(f_W) * dt
        Phi[3:6, 9:12] = -R * dt
        Qd = np.zeros((12, 12), f)
        Qd[0:3, 0:3] = R @ np.diag(Qc_g) @ R.T * dt
        Qd[3:6, 3:6] = R @ np.diag(Qc_a) @ R.T * dt
        Qd[6:9, 6:9] = np.diag(Qc_bg) * dt
        Qd[9:12, 9:12] = np.diag(Qc_ba) * dt
        P = Phi @ P @ Phi.T + Qd
        q = _quat_mul(q, _quat_exp(w * dt))
        q = q / np.linalg.norm(q)
        pos = pos + v * dt + 0.5 * acc_W * dt * dt
        v = v + acc_W * dt

    def h(gyro_r):
        R = _quat_to_matrix(q)
        return R_IR.T @ (R.T @ v + np.cross(gyro_r - bg, p_IR))

    def update(j):
        nonlocal q, v, bg, ba, P
        # Gyro at the radar stamp: linear interpolation of the samples around it.
        i = min(max(int(np.searchsorted(t, tr[j], side="right")) - 1, 0), m - 2)
        wgt = min(max((tr[j] - t[i]) / (t[i + 1] - t[i]), 0.0), 1.0)
        gyro_r = (1.0 - wgt) * gyro_h[i] + wgt * gyro_h[i + 1]
        z, cov = zs[j], covs[j]
        in_span = t[0] <= tr[j] <= t[-1]
        cov_ok = bool(np.all(np.isfinite(cov)))
        valid = rvalid[j] and in_span and bool(np.all(np.isfinite(z)))
        valid = valid and (cov_ok or alpha == 0)

        def measure(dx):
            return _measure(q, v, bg, gyro_r, R_IR, p_IR, dx)

        try:
            prior = _prior(kind, ukf, P, measure)
        except np.linalg.LinAlgError:  # the unscented update needs a Cholesky factor of P
            prior, valid = _prior("ekf", ukf, P, measure), False
        zhat, _, HPH, _ = prior
        cov_use = cov if cov_ok else np.eye(3, dtype=f)
        Rk = (1 - alpha) * p["measurement_covariance"] + alpha * p["network_cov_scale"] * cov_use
        R_nom = 0.5 * (Rk + Rk.T)
        D = np.diag(np.sqrt(lam))
        Rk = D @ R_nom @ D
        S = HPH + Rk
        S = 0.5 * (S + S.T)
        try:
            np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            valid = False
        y = z - zhat if valid else np.zeros(3, f)
        nis = float(y @ np.linalg.solve(S, y)) if valid else 0.0
        gated = valid and nis > p["gate_threshold"]
        weight = np.ones(3, f)
        use = valid and not gated
        usable = [False, False, False]
        if use:
            # Per axis: covariance matching for the noise scale, the health average with
            # hysteresis and the failure offset, then the Huber weight.
            g, cap, beta = p["health_rate"], p["health_nis_cap"], p["noise_adapt_rate"]
            factor = np.ones(3, f)
            for i in range(3):
                e_i = y[i] ** 2 / S[i, i]
                lam_hat = (y[i] ** 2 - HPH[i, i]) / R_nom[i, i]
                lam_hat = min(max(lam_hat, p["noise_scale_min"]), p["noise_scale_max"])
                nis_avg[i] = (1 - g) * nis_avg[i] + g * min(e_i, cap)
                lam[i] = (1 - beta) * lam[i] + beta * lam_hat
                if healthy[i]:
                    off_avg[i], offset[i], episode[i] = nis_avg[i], y[i], 0.0
                    warm = used[0] + 1 > p["health_warmup"]
                    healthy[i] = nis_avg[i] <= p["health_off"] or not warm
                else:
                    e_o = (y[i] - offset[i]) ** 2 / S[i, i]
                    off_avg[i] = (1 - g) * off_avg[i] + g * min(e_o, cap)
                    episode[i] += 1.0
                    if episode[i] < OFFSET_FRAMES:  # the onset's mean innovation, then held
                        offset[i] += (y[i] - offset[i]) / (episode[i] + 1.0)
                    if episode[i] == OFFSET_FRAMES - 1:  # judged once, when the offset is held
                        settled[i] = offset[i] ** 2 / S[i, i] < 1.0
                    away = off_avg[i] > nis_avg[i]
                    clearly = off_avg[i] > p["health_off"] and off_avg[i] > 1.5 * nis_avg[i]
                    healthy[i] = (nis_avg[i] < p["health_on"] and (away or settled[i])) or clearly
                    if healthy[i]:  # trust returns: the average restarts at most at health_on
                        nis_avg[i] = min(nis_avg[i], p["health_on"])
                weight[i] = max(1.0, e_i / p["robust_threshold"])
            # No axis is used while a distrusted one is grossly off (its offset went beyond
            # health_off in this episode; latched until the axis is trusted again).
            for i in range(3):
                big = offset[i] ** 2 / S[i, i] > p["health_off"]
                gross[i] = (not healthy[i]) and (bool(gross[i]) or big)
                if healthy[i]:
                    episode[i], settled[i] = 0.0, False
            usable = [bool(healthy[i]) and not np.any(gross) for i in range(3)]
            for i in range(3):
                factor[i] = math.sqrt(weight[i]) * (1.0 if usable[i] else DISTRUST_SIGMA)
            Rk = np.diag(factor) @ Rk @ np.diag(factor)
            used[0] += 1
            S = HPH + Rk
            S = 0.5 * (S + S.T)
        rejected = use and not any(usable)
        applied = use and any(usable)
        if applied:
            dx, P = _correct(kind, iekf_iterations, P, z, y, Rk, S, prior, measure)
            P = 0.5 * (P + P.T)
            G = np.eye(12, dtype=f)
            G[0:3, 0:3] += 0.5 * _skew(dx[0:3])
            P = G @ P @ G.T
            P = 0.5 * (P + P.T)
            q = _quat_mul(_quat_exp(dx[0:3]), q)
            q = q / np.linalg.norm(q)
            v = v + dx[3:6]
            bg = bg + dx[6:9]
            ba = ba + dx[9:12]
            nis_w = float(y @ np.linalg.solve(S, y))
            r["loglik"][j] = -0.5 * (nis_w + np.log(np.linalg.det(S)) + 3 * math.log(2 * math.pi))
        r["rejected"][j], r["weight"][j] = rejected, weight
        src_trace.append(source_now())
        r["predicted"][j], r["innovation"][j], r["innovation_cov"][j] = zhat, y, S
        r["nis"][j], r["applied"][j], r["gated"][j], r["invalid"][j] = (
            nis,
            applied,
            gated,
            not valid,
        )
        r["q"][j], r["v"][j], r["p"][j], r["bg"][j], r["ba"][j], r["P"][j] = q, v, pos, bg, ba, P
        r["velocity"][j] = h(gyro_r)
        H_post = measurement_jacobian_closed_form(_quat_to_matrix(q), v, R_IR, p_IR)
        r["velocity_cov"][j] = H_post @ P @ H_post.T

    # Event loop. Radar stamps are clamped into the IMU span (out-of-span frames are invalid).
    trc = np.clip(tr, t[0], t[-1])
    record_imu(0)
    j = 0
    t_cur = t[0]
    while j < n and trc[j] <= t[0]:
        update(j)
        j += 1
    for i in range(m - 1):
        while j < n and trc[j] < t[i + 1]:
            propagate(i, t_cur, trc[j])
            t_cur = trc[j]
            update(j)
            j += 1
        propagate(i, t_cur, t[i + 1])
        t_cur = t[i + 1]
        record_imu(i + 1)
        while j < n and trc[j] <= t[i + 1]:
            update(j)
            j += 1

    return FilterOutputs(
        imu_state=NavState(out_q, out_v, out_p, out_bg, out_ba),
        imu_P_diag=out_Pd,
        radar_predicted=r["predicted"],
        radar_innovation=r["innovation"],
        radar_innovation_cov=r["innovation_cov"],
        radar_nis=r["nis"],
        radar_applied=r["applied"],
        radar_gated=r["gated"],
        radar_invalid=r["invalid"],
        radar_rejected=r["rejected"],
        radar_robust_weight=r["weight"],
        radar_source=SourceState(
            *(
                np.stack([getattr(t, name) for t in src_trace])
                if src_trace
                else np.zeros((0,) + np.shape(x0), np.asarray(x0).dtype)
                for name, x0 in source_now()._asdict().items()
            )
        ),
        radar_log_likelihood=r["loglik"],
        radar_state=NavState(r["q"], r["v"], r["p"], r["bg"], r["ba"]),
        radar_P=r["P"],
        radar_velocity=r["velocity"],
        radar_velocity_cov=r["velocity_cov"],
        log_likelihood=np.asarray(r["loglik"].sum(), f),
        final=FilterInit(
            NavState(q, v, pos, bg, ba),
            P,
            source_now(),
        ),
    )
