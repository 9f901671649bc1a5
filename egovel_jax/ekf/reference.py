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


def _hold_invalid(gyro, accel, ivalid):
    """Zero-order hold over invalid or non-finite IMU rows."""
    gyro_h, accel_h = gyro.copy(), accel.copy()
    for i in range(1, gyro.shape[0]):
        ok = ivalid[i] and np.all(np.isfinite(gyro[i])) and np.all(np.isfinite(accel[i]))
        if not ok:
            gyro_h[i], accel_h[i] = gyro_h[i - 1], accel_h[i - 1]
    return gyro_h, accel_h


def _symmetric(A):
    return 0.5 * (A + A.T)


_RADAR_FIELDS = {  # name -> (shape after the frame axis, dtype, fill)
    "predicted": ((3,), np.float64, 0.0),
    "innovation": ((3,), np.float64, 0.0),
    "innovation_cov": ((3, 3), np.float64, 0.0),
    "measurement_cov": ((3, 3), np.float64, 0.0),
    "nis": ((), np.float64, 0.0),
    "applied": ((), bool, False),
    "gated": ((), bool, False),
    "invalid": ((), bool, False),
    "rejected": ((), bool, False),
    "weight": ((3,), np.float64, 1.0),
    "loglik": ((), np.float64, 0.0),
    "q": ((4,), np.float64, 0.0),
    "v": ((3,), np.float64, 0.0),
    "p": ((3,), np.float64, 0.0),
    "bg": ((3,), np.float64, 0.0),
    "ba": ((3,), np.float64, 0.0),
    "P": ((12, 12), np.float64, 0.0),
    "velocity": ((3,), np.float64, 0.0),
    "velocity_cov": ((3, 3), np.float64, 0.0),
}


class _ReferenceFilter:
    """The filter's state and its per-step operations; the event loop drives it.

    The state (nominal navigation state, P and the source state of the robust fusion) lives in
    float64 attributes that `propagate` and `update` change in place of the Python loop.
    """

    def __init__(self, params, t, tr, gyro_h, accel_h, radar, init, kind, iterations, ukf):
        f = np.float64
        self.p = {k: np.asarray(v, dtype=f) for k, v in params._asdict().items()}
        self.t, self.tr, self.gyro_h, self.accel_h = t, tr, gyro_h, accel_h
        self.zs, self.covs, self.rvalid = radar
        self.kind, self.iterations, self.ukf = kind, iterations, ukf
        s = init.state
        self.q, self.v, self.pos, self.bg, self.ba = (
            np.asarray(x, f).copy() for x in (s.q_WI, s.v_W, s.p_W, s.b_g, s.b_a)
        )
        self.P = np.asarray(init.P, f).copy()
        self.R_IR, self.p_IR = self.p["R_imu_radar"], self.p["p_imu_radar"]
        self.alpha = self.p["network_cov_weight"]
        # Working copies of every SourceState field (NumPy, float64 / bool), frames as a counter.
        src = initial_source_state() if init.source is None else init.source
        (
            self.lam,
            self.nis_avg,
            self.healthy,
            self.offset,
            self.off_avg,
            frames,
            self.gross,
            self.episode,
            self.settled,
            self.lag_avg,
            self.last_u,
            self.residual,
            self.residual_var,
            self.stepped,
        ) = (np.array(x, dtype=bool if np.asarray(x).dtype == bool else f) for x in src)
        self.used = float(frames)
        self.src_trace = []
        m, n = t.size, tr.size
        self.imu = {
            "q": np.zeros((m, 4), f),
            "v": np.zeros((m, 3), f),
            "p": np.zeros((m, 3), f),
            "bg": np.zeros((m, 3), f),
            "ba": np.zeros((m, 3), f),
            "Pd": np.zeros((m, 12), f),
        }
        self.r = {
            k: np.full((n,) + shape, fill, dtype)
            for k, (shape, dtype, fill) in _RADAR_FIELDS.items()
        }

    def source_now(self) -> SourceState:
        arrays = (self.lam, self.nis_avg, self.healthy, self.offset, self.off_avg)
        arrays += (np.asarray(self.used, np.float64), self.gross, self.episode, self.settled)
        arrays += (self.lag_avg, self.last_u, self.residual, self.residual_var, self.stepped)
        return SourceState(*(a.copy() for a in arrays))

    def nav_state(self):
        return self.q, self.v, self.pos, self.bg, self.ba

    def record_imu(self, i):
        o = self.imu
        o["q"][i], o["v"][i], o["p"][i], o["bg"][i], o["ba"][i] = self.nav_state()
        o["Pd"][i] = np.diag(self.P)

    def propagate(self, i, t_from, t_to):
        """Mechanise from t_from to t_to inside IMU interval i and propagate P (first order)."""
        t, p, f = self.t, self.p, np.float64
        dt = t_to - t_from
        # Readings linearly interpolated at the step midpoint, attitude at the midpoint.
        wgt = (0.5 * (t_from + t_to) - t[i]) / (t[i + 1] - t[i])
        w = (1.0 - wgt) * self.gyro_h[i] + wgt * self.gyro_h[i + 1] - self.bg
        a = (1.0 - wgt) * self.accel_h[i] + wgt * self.accel_h[i + 1] - self.ba
        R = _quat_to_matrix(_quat_mul(self.q, _quat_exp(0.5 * w * dt)))
        f_W = R @ a
        acc_W = f_W - p["gravity_W"]
        Phi = np.eye(12, dtype=f)
        Phi[0:3, 6:9] = -R * dt
        Phi[3:6, 0:3] = -_skew(f_W) * dt
        Phi[3:6, 9:12] = -R * dt
        Qd = np.zeros((12, 12), f)
        Qd[0:3, 0:3] = R @ np.diag(p["gyro_noise_density"] ** 2) @ R.T * dt
        Qd[3:6, 3:6] = R @ np.diag(p["accel_noise_density"] ** 2) @ R.T * dt
        Qd[6:9, 6:9] = np.diag(p["gyro_bias_random_walk"] ** 2) * dt
        Qd[9:12, 9:12] = np.diag(p["accel_bias_random_walk"] ** 2) * dt
        self.P = Phi @ self.P @ Phi.T + Qd
        q = _quat_mul(self.q, _quat_exp(w * dt))
        self.q = q / np.linalg.norm(q)
        self.pos = self.pos + self.v * dt + 0.5 * acc_W * dt * dt
        self.v = self.v + acc_W * dt

    def gyro_at(self, t_r):
        """Gyro at a radar stamp: linear interpolation of the samples around it."""
        t, m = self.t, self.t.size
        i = min(max(int(np.searchsorted(t, t_r, side="right")) - 1, 0), m - 2)
        wgt = min(max((t_r - t[i]) / (t[i + 1] - t[i]), 0.0), 1.0)
        return (1.0 - wgt) * self.gyro_h[i] + wgt * self.gyro_h[i + 1]

    def frame_valid(self, j):
        """(valid, cov_ok) of radar frame j before the filter looks at it."""
        z, cov = self.zs[j], self.covs[j]
        in_span = self.t[0] <= self.tr[j] <= self.t[-1]
        cov_ok = bool(np.all(np.isfinite(cov)))
        valid = self.rvalid[j] and in_span and bool(np.all(np.isfinite(z)))
        return valid and (cov_ok or self.alpha == 0), cov_ok

    def noise(self, cov, cov_ok):
        """(R_nom, Rk): the blended measurement covariance, then scaled by the noise scale."""
        p, alpha = self.p, self.alpha
        cov_use = cov if cov_ok else np.eye(3, dtype=np.float64)
        Rk = (1 - alpha) * p["measurement_covariance"] + alpha * p["network_cov_scale"] * cov_use
        R_nom = _symmetric(Rk)
        D = np.diag(np.sqrt(self.lam))
        return R_nom, D @ R_nom @ D

    def is_step(self, i, y, S, HPH, R_nom):
        """The step test of axis i, (away, back): the frame's change less the IMU's."""
        if self.used < 1:  # no residual to compare with yet
            return False, False
        p = self.p
        d = y[i] - self.residual[i]
        D = 2.0 * self.lam[i] * R_nom[i, i] + max(HPH[i, i] - self.residual_var[i], 0.0)
        c = p["robust_threshold"]
        towards = y[i] ** 2 < self.residual[i] ** 2
        away = d * d > p["step_threshold"] * D and y[i] ** 2 / S[i, i] > c and not towards
        return away, d * d > c * D and towards

    def adapt_axis(self, i, y, S, HPH, R_nom, steps, any_step):
        """Axis i's covariance matching for the noise scale, its health average with hysteresis
        and failure offset; returns its Huber weight."""
        p = self.p
        g, cap, beta = p["health_rate"], p["health_nis_cap"], p["noise_adapt_rate"]
        e_i = y[i] ** 2 / S[i, i]
        lam_hat = (y[i] ** 2 - HPH[i, i]) / R_nom[i, i]
        lam_hat = min(max(lam_hat, p["noise_scale_min"]), p["noise_scale_max"])
        self.nis_avg[i] = (1 - g) * self.nis_avg[i] + g * min(e_i, cap)
        step, returned = steps
        was_stepped = bool(self.stepped[i]) and not self.healthy[i]
        if not (any_step or was_stepped):  # a step says nothing about the source's noise
            self.lam[i] = (1 - beta) * self.lam[i] + beta * lam_hat
        u = y[i] / math.sqrt(S[i, i])
        c = p["robust_threshold"]  # only inlying pairs of innovations say the state is off
        product = u * self.last_u[i] if u**2 <= c and self.last_u[i] ** 2 <= c else 0.0
        self.lag_avg[i] = (1 - g) * self.lag_avg[i] + g * min(max(product, -cap), cap)
        self.last_u[i] = u
        if self.healthy[i]:
            self.off_avg[i], self.offset[i], self.episode[i] = self.nis_avg[i], y[i], 0.0
            warm = self.used + 1 > p["health_warmup"]
            self.healthy[i] = (self.nis_avg[i] <= p["health_off"] or not warm) and not step
        else:
            # an episode begun by a step ends with a step back to a consistent frame
            back = was_stepped and returned and e_i <= p["robust_threshold"]
            self.judge_distrusted_axis(i, y, S, back, step)
        self.stepped[i] = not self.healthy[i] and (step or was_stepped)
        return max(1.0, e_i / p["robust_threshold"])

    def judge_distrusted_axis(self, i, y, S, back, step):
        """The hysteresis of an axis that is not trusted: is it trusted again (or `back`)?"""
        p, nis_avg = self.p, self.nis_avg
        g, cap = p["health_rate"], p["health_nis_cap"]
        e_o = (y[i] - self.offset[i]) ** 2 / S[i, i]
        self.off_avg[i] = (1 - g) * self.off_avg[i] + g * min(e_o, cap)
        self.episode[i] += 1.0
        if self.episode[i] < OFFSET_FRAMES:  # the onset's mean innovation, then held
            self.offset[i] += (y[i] - self.offset[i]) / (self.episode[i] + 1.0)
        if self.episode[i] == OFFSET_FRAMES - 1:  # judged once, when the offset is held
            self.settled[i] = self.offset[i] ** 2 / S[i, i] < 1.0
        away = self.off_avg[i] > nis_avg[i]
        clearly = self.off_avg[i] > p["health_off"] and self.off_avg[i] > 1.5 * nis_avg[i]
        again = (nis_avg[i] < p["health_on"] and (away or self.settled[i])) or clearly
        self.healthy[i] = (again or back) and not step
        if self.healthy[i]:  # trust returns: the average restarts at most at health_on
            nis_avg[i] = min(nis_avg[i], p["health_on"])

    def robust(self, y, S, HPH, R_nom, Rk):
        """The robust rules on a valid, ungated frame: (Rk, S, usable axes, Huber weights)."""
        weight = np.ones(3, np.float64)
        steps = [self.is_step(i, y, S, HPH, R_nom) for i in range(3)]
        for i in range(3):
            weight[i] = self.adapt_axis(i, y, S, HPH, R_nom, steps[i], any(a for a, _ in steps))
        # A frame grossly off in one axis is suspect in all: w_i' = max(w_i, max_j w_j^kappa).
        largest = max(weight) ** float(self.p["robust_coupling"])
        for i in range(3):
            weight[i] = max(weight[i], largest)
        # No axis is used while a distrusted one is grossly off (its offset went beyond
        # health_off in this episode; latched until the axis is trusted again).
        for i in range(3):
            big = self.offset[i] ** 2 / S[i, i] > self.p["health_off"]
            off = not (self.healthy[i] or self.stepped[i])  # a stepped axis is not gross
            self.gross[i] = off and (bool(self.gross[i]) or big)
            if self.healthy[i]:
                self.episode[i], self.settled[i] = 0.0, False
        usable = [bool(self.healthy[i]) and not np.any(self.gross) for i in range(3)]
        factor = np.ones(3, np.float64)
        for i in range(3):
            factor[i] = math.sqrt(weight[i]) * (1.0 if usable[i] else DISTRUST_SIGMA)
        Rk = np.diag(factor) @ Rk @ np.diag(factor)
        self.used += 1
        return Rk, _symmetric(HPH + Rk), usable, weight

    def fade(self):
        """The fading memory on P along each usable axis, as explicit rank-one updates."""
        p = self.p
        H = measurement_jacobian_closed_form(_quat_to_matrix(self.q), self.v, self.R_IR, self.p_IR)
        for i in range(3):
            c = self.lag_avg[i] - p["fading_onset"]
            alpha = min(1.0 + p["fading_gain"] * max(c, 0.0), p["fading_max"])
            if not self.healthy[i] or np.any(self.gross) or alpha == 1.0:  # usable axes only
                continue
            g = self.P @ H[i]
            self.P = self.P + (alpha - 1.0) / float(H[i] @ g) * np.outer(g, g)

    def correct(self, z, y, Rk, S, prior, measure):
        """Apply the update's dx, reset the error (G) and return the frame's log-likelihood."""
        dx, P = _correct(self.kind, self.iterations, self.P, z, y, Rk, S, prior, measure)
        P = _symmetric(P)
        G = np.eye(12, dtype=np.float64)
        G[0:3, 0:3] += 0.5 * _skew(dx[0:3])
        self.P = _symmetric(G @ P @ G.T)
        q = _quat_mul(_quat_exp(dx[0:3]), self.q)
        self.q = q / np.linalg.norm(q)
        self.v = self.v + dx[3:6]
        self.bg = self.bg + dx[6:9]
        self.ba = self.ba + dx[9:12]
        nis_w = float(y @ np.linalg.solve(S, y))
        return -0.5 * (nis_w + np.log(np.linalg.det(S)) + 3 * math.log(2 * math.pi))

    def update(self, j):
        """Radar frame j: validity, innovation and gate, robust rules, then the correction."""
        z, f = self.zs[j], np.float64
        gyro_r = self.gyro_at(self.tr[j])
        valid, cov_ok = self.frame_valid(j)

        def measure(dx):
            return _measure(self.q, self.v, self.bg, gyro_r, self.R_IR, self.p_IR, dx)

        if valid:
            self.fade()
        try:
            prior = _prior(self.kind, self.ukf, self.P, measure)
        except np.linalg.LinAlgError:  # the unscented update needs a Cholesky factor of P
            prior, valid = _prior("ekf", self.ukf, self.P, measure), False
        zhat, _, HPH, _ = prior
        R_nom, Rk = self.noise(self.covs[j], cov_ok)
        S = _symmetric(HPH + Rk)
        try:
            np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            valid = False
        y = z - zhat if valid else np.zeros(3, f)
        nis = float(y @ np.linalg.solve(S, y)) if valid else 0.0
        gated = valid and nis > self.p["gate_threshold"]
        weight, use, usable = np.ones(3, f), valid and not gated, [False, False, False]
        if use:
            Rk, S, usable, weight = self.robust(y, S, HPH, R_nom, Rk)
        applied = use and any(usable)
        r = self.r
        if applied:
            r["loglik"][j] = self.correct(z, y, Rk, S, prior, measure)
        r["rejected"][j], r["weight"][j] = use and not any(usable), weight
        r["predicted"][j], r["innovation"][j], r["innovation_cov"][j] = zhat, y, S
        r["measurement_cov"][j] = Rk
        r["nis"][j], r["applied"][j], r["gated"][j], r["invalid"][j] = (
            nis,
            applied,
            gated,
            not valid,
        )
        self.record_radar(j, gyro_r)
        if use:  # the step test of the next frame compares with this frame's residual
            self.residual = z - r["velocity"][j]
            self.residual_var = np.diag(r["velocity_cov"][j]).copy()
        self.src_trace.append(self.source_now())

    def record_radar(self, j, gyro_r):
        """The post-update state of frame j and the velocity it implies, with its covariance."""
        r, R_IR, p_IR = self.r, self.R_IR, self.p_IR
        r["q"][j], r["v"][j], r["p"][j], r["bg"][j], r["ba"][j] = self.nav_state()
        r["P"][j] = self.P
        R = _quat_to_matrix(self.q)
        r["velocity"][j] = R_IR.T @ (R.T @ self.v + np.cross(gyro_r - self.bg, p_IR))
        H_post = measurement_jacobian_closed_form(R, self.v, R_IR, p_IR)
        r["velocity_cov"][j] = H_post @ self.P @ H_post.T

    def outputs(self) -> FilterOutputs:
        o, r, f = self.imu, self.r, np.float64
        trace = self.src_trace
        source = SourceState(
            *(
                np.stack([getattr(s, name) for s in trace])
                if trace
                else np.zeros((0,) + np.shape(x0), np.asarray(x0).dtype)
                for name, x0 in self.source_now()._asdict().items()
            )
        )
        return FilterOutputs(
            imu_state=NavState(o["q"], o["v"], o["p"], o["bg"], o["ba"]),
            imu_P_diag=o["Pd"],
            radar_predicted=r["predicted"],
            radar_innovation=r["innovation"],
            radar_innovation_cov=r["innovation_cov"],
            radar_measurement_cov=r["measurement_cov"],
            radar_nis=r["nis"],
            radar_applied=r["applied"],
            radar_gated=r["gated"],
            radar_invalid=r["invalid"],
            radar_rejected=r["rejected"],
            radar_robust_weight=r["weight"],
            radar_source=source,
            radar_log_likelihood=r["loglik"],
            radar_state=NavState(r["q"], r["v"], r["p"], r["bg"], r["ba"]),
            radar_P=r["P"],
            radar_velocity=r["velocity"],
            radar_velocity_cov=r["velocity_cov"],
            log_likelihood=np.asarray(r["loglik"].sum(), f),
            final=FilterInit(NavState(*self.nav_state()), self.P, self.source_now()),
        )


def _event_loop(filt: _ReferenceFilter):
    """Propagate between IMU samples, split at radar stamps, updating at each stamp.

    Radar stamps are clamped into the IMU span (out-of-span frames are invalid).
    """
    t, tr = filt.t, filt.tr
    m, n = t.size, tr.size
    trc = np.clip(tr, t[0], t[-1])
    filt.record_imu(0)
    j = 0
    t_cur = t[0]
    while j < n and trc[j] <= t[0]:
        filt.update(j)
        j += 1
    for i in range(m - 1):
        while j < n and trc[j] < t[i + 1]:
            filt.propagate(i, t_cur, trc[j])
            t_cur = trc[j]
            filt.update(j)
            j += 1
        filt.propagate(i, t_cur, t[i + 1])
        t_cur = t[i + 1]
        filt.record_imu(i + 1)
        while j < n and trc[j] <= t[i + 1]:
            filt.update(j)
            j += 1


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
    f = np.dtype(np.float64)
    t = np.asarray(imu_timestamps, dtype=np.float64)
    gyro = np.asarray(gyro, dtype=f)
    accel = np.asarray(accel, dtype=f)
    ivalid = np.ones(t.size, bool) if imu_valid is None else np.asarray(imu_valid, dtype=bool)
    gyro_h, accel_h = _hold_invalid(gyro, accel, ivalid)
    radar = (
        np.asarray(radar_velocity, dtype=f),
        np.asarray(radar_covariance, dtype=f),
        np.asarray(radar_valid, dtype=bool),
    )
    tr = np.asarray(radar_timestamps, dtype=np.float64)
    ukf = (ukf_alpha, ukf_beta, ukf_kappa)
    filt = _ReferenceFilter(
        params, t, tr, gyro_h, accel_h, radar, init, update, iekf_iterations, ukf
    )
    _event_loop(filt)
    return filt.outputs()
