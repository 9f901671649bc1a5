"""Robust fusion rules of the filter, per measurement axis (docs/fusion.md).

A radar velocity source (the network, Doppler LSQ) can be off in one axis only, overconfident,
or failing for a while. Per axis i of the measurement, with e_i = y_i^2 / S_ii:

- a Huber inflation of the axis's variance by w_i = max(1, e_i / c), which bounds any one
  frame's pull on the state, raised on every axis to at least (max_j w_j)^kappa, since a frame
  grossly off in one axis is suspect in all (`robust_factors`);
- an online variance scale lambda_i by covariance matching (`update_source`);
- a source-health state: the average of e_i with hysteresis and a failure-offset test, which
  stops using an axis that stays inconsistent and uses it again once it has come back
  (`update_source`); while one axis is grossly off, the frame is not used at all
  (`usable_axes`);
- a step test (`step_test`): a change of the source that the IMU did not see distrusts the
  axis at once, without moving its noise scale, until the source steps back;
- a fading memory on P along each trusted axis (`fading_factors`), driven by the lag-1
  products of the axis's normalised innovations: persistent innovations of one sign say the
  state is off, which the noise scale alone would read as a noisier source.

`SourceState` is carried by the filter's scan; `ROBUST_DEFAULTS` are the `make_params`
settings that turn the rules on (the defaults of `make_params` leave them off: the paper's
plain EKF). The NumPy reference (`egovel_jax.ekf.reference`) implements the same rules as
explicit per-axis loops.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from egovel_jax.ekf.linalg import default_float

__all__ = [
    "ROBUST_THRESHOLD",
    "ROBUST_DEFAULTS",
    "DISTRUST_SIGMA",
    "SourceState",
    "initial_source_state",
    "update_source",
    "step_test",
    "with_residual",
    "usable_axes",
    "robust_factors",
    "fading_factors",
    "fade_covariance",
]

#: chi2.ppf(0.99, 1): above it the robust update inflates an axis's variance.
ROBUST_THRESHOLD = 6.6348966010212145

#: A frame's change beyond 50 times its variance (7 sigma), with an innovation beyond the
#: Huber point, is a step of the source (`step_test`). Not the 99.9 % point of chi2(1), 10.8:
#: the variance comes from the noise scale, which for an overconfident source is often a
#: fifth of the truth while it is being learned (a running mean of chi2(1) terms); at 10.8
#: that made every tenth frame a step, and a step holds the scale where it is.
STEP_THRESHOLD = 50.0

#: `make_params` settings of the robust fusion. No hard gate: a hard gate that rejects good
#: frames once the state has drifted never lets the filter recover; the per-axis Huber
#: inflation bounds every frame's pull instead. The noise scale may move an axis's variance by
#: 1/4 .. 100 (sigma 1/2 .. 10). The health average (rate 0.2: about the last 5 frames) of
#: y_i^2 / S_ii is 1 for a consistent axis with a standard deviation of about 0.5; an axis is
#: distrusted when it exceeds 6 and trusted again under 2.5 once it has left its failure
#: offset. One frame adds at most 20, so one gross outlier does not switch an axis off and two
#: in a row do; after a 1 s failure an axis is trusted again about 2 s after it recovers. The
#: first 10 frames (2 s) only down-weight: a filter started from the data has first to converge
#: before it can judge its sources.
ROBUST_DEFAULTS = {
    "gate_threshold": math.inf,
    "robust_threshold": ROBUST_THRESHOLD,
    "robust_coupling": 0.5,
    "noise_adapt_rate": 0.2,
    "noise_scale_bounds": (0.25, 100.0),
    "health_rate": 0.2,
    "health_off": 6.0,
    "health_on": 2.5,
    "health_nis_cap": 20.0,
    "health_warmup": 10.0,
    "fading_onset": 0.5,
    "fading_gain": 1.0,
    "fading_max": 10.0,
    "step_threshold": STEP_THRESHOLD,
}


class SourceState(NamedTuple):
    """What the filter has learned about its measurement source, per measurement axis.

    The rules (`update_source`) work per axis of the measurement (radar x, y, z): a source
    can be off in one axis only (a biased forward speed, multipath in z) and still be the best
    information in the others.

    Attributes:
        noise_scale: (3,) lambda_i, the online variance scale of each axis.
        nis_average: (3,) the health average of y_i^2 / S_ii (1 = consistent).
        healthy: (3,) bool, whether the axis is trusted.
        offset: (3,) m/s, the failure offset of a distrusted axis: the mean innovation of the
            first `OFFSET_FRAMES` frames of the episode, then held (the latest innovation
            while trusted). Held, because the innovations of later frames also carry the
            dead-reckoning drift, which must not be mistaken for a persisting failure.
        offset_nis_average: (3,) the same average of (y_i - o_i)^2 / S_ii: small while the
            axis keeps its failure offset, large once it has come back.
        gross: (3,) bool, the axis is distrusted and its failure offset went beyond
            `health_off` in S_ii units during this episode (latched until it is trusted again):
            while any axis is, no axis is used (`usable_axes`).
        episode: (3,) frames since the axis was distrusted (0 while trusted).
        settled: (3,) bool, the failure offset, once learnt, was within 1 sigma
            (o_i^2 / S_ii < 1 then): an overconfident but unbiased axis. Judged once, when
            the offset is held: later P grows with dead reckoning and any offset would pass.
        frames: () the number of frames used so far (the health rules start after
            `health_warmup` of them: a filter started from the data first has to converge).
        lag_average: (3,) c_i, the health-rate average of u_i,t u_i,t-1, the lag-1 products
            of the normalised innovations u_i = y_i / sqrt(S_ii) (0 for white innovations,
            about e_i for an offset that persists), each product capped at `health_nis_cap`,
            and 0 where either innovation is beyond the Huber point (u^2 > c: the source's
            outliers and failures are not the state's offset).
        last_normalised: (3,) u_i of the last used frame.
        residual: (3,) m/s, z - h(x^+) of the last used frame (its innovation if it was not
            applied): the step test compares the next frame's innovation with it.
        residual_variance: (3,) diag(H P^+ H^T) of that frame.
        stepped: (3,) bool, the axis is distrusted and its episode began with a step.
    """

    noise_scale: Array
    nis_average: Array
    healthy: Array
    offset: Array
    offset_nis_average: Array
    frames: Array
    gross: Array
    episode: Array
    settled: Array
    lag_average: Array
    last_normalised: Array
    residual: Array
    residual_variance: Array
    stepped: Array


def initial_source_state(dtype=None) -> SourceState:
    """lambda = 1, averages = 1 (their expectation for a consistent axis), all trusted."""
    dtype = default_float() if dtype is None else jnp.dtype(dtype)
    one = jnp.ones((3,), dtype)
    return SourceState(
        noise_scale=one,
        nis_average=one,
        healthy=jnp.ones((3,), bool),
        offset=jnp.zeros((3,), dtype),
        offset_nis_average=one,
        frames=jnp.zeros((), dtype),
        gross=jnp.zeros((3,), bool),
        episode=jnp.zeros((3,), dtype),
        settled=jnp.zeros((3,), bool),
        lag_average=jnp.zeros((3,), dtype),
        last_normalised=jnp.zeros((3,), dtype),
        residual=jnp.zeros((3,), dtype),
        residual_variance=jnp.zeros((3,), dtype),
        stepped=jnp.zeros((3,), bool),
    )


def update_source(params, source: SourceState, y, e, s_diag, r_diag, hph_diag, use):
    """The source's per-axis noise scale and health after a frame (`use`: valid, not gated).

    Args:
        params: FilterParams (the robust fields).
        source: SourceState before the frame.
        y: (3,) innovation; e: (3,) y_i^2 / S_ii; s_diag, r_diag, hph_diag: (3,) the diagonals
            of S = H P H^T + R_k, of R_nom and of H P H^T (R_k the lambda-scaled R_nom).
        use: () bool, the frame is valid and not gated (otherwise nothing changes).

    Rules, per axis:
    - noise scale (covariance matching): E[y_i^2] = (H P H^T)_ii + lambda_i R_ii, so one
      frame's estimate is lambda_hat_i = (y_i^2 - (H P H^T)_ii) / R_ii, clipped to the bounds,
      and lambda_i <- (1 - beta) lambda_i + beta lambda_hat_i (also while distrusted: an
      overconfident source must be able to earn trust back);
    - health: m_i <- (1 - gamma) m_i + gamma min(e_i, cap); a trusted axis is distrusted when
      m_i > `health_off` (after `health_warmup` frames). Dead reckoning makes P grow, so e_i of
      an axis that is still off by the same amount falls with time; trust therefore returns
      only when m_i < `health_on` *and* either the axis has no failure offset
      (o_i^2 / S_ii < 1, o_i the mean innovation of the episode's first frames: an overconfident
      but unbiased source) or it has left it (the average of (y_i - o_i)^2 / S_ii exceeds
      m_i). An axis that came back jumps away from o_i; one that stays off by the same amount
      (or an IMU that slowly drifts) does not. An axis whose m_o exceeds both `health_off`
      and 1.5 m_i is trusted again whatever m_i: it has clearly left its failure offset, and the
      inconsistency left is the drift of a state that only this axis can correct;
    - step (`step_test`): an axis that steps away from the state is distrusted at once, also
      in the warm-up, and `stepped` while its episode lasts; lambda holds its value on every
      axis of that frame and on the axis during the episode; the episode also ends with a
      step back onto a frame within the Huber point (e_i <= c); a stepped axis is never
      `gross` (the other axes did not step: they stay in use).
    """
    lam_hat = (y * y - hph_diag) / r_diag
    lam_hat = jnp.clip(lam_hat, params.noise_scale_min, params.noise_scale_max)
    beta = params.noise_adapt_rate
    trusted = source.healthy
    step, returned = step_test(params, source, y, e, r_diag, hph_diag)
    # A step says nothing about the source's noise: lambda keeps its value on a frame with a
    # step in any axis and on an axis while its episode that began with one lasts.
    hold = jnp.any(step) | (source.stepped & ~trusted)
    lam = jnp.where(hold, source.noise_scale, (1.0 - beta) * source.noise_scale + beta * lam_hat)
    gamma, cap = params.health_rate, params.health_nis_cap
    m = (1.0 - gamma) * source.nis_average + gamma * jnp.minimum(e, cap)
    dy = y - source.offset
    e_o = dy * dy / s_diag
    m_o = jnp.where(
        trusted, m, (1.0 - gamma) * source.offset_nis_average + gamma * jnp.minimum(e_o, cap)
    )
    episode = jnp.where(trusted, 0.0, source.episode + 1.0)
    learn = ~trusted & (episode < OFFSET_FRAMES)
    running_mean = source.offset + (y - source.offset) / (episode + 1.0)
    offset = jnp.where(trusted, y, jnp.where(learn, running_mean, source.offset))
    held_now = ~trusted & (episode == OFFSET_FRAMES - 1.0)
    settled = ~trusted & jnp.where(held_now, offset * offset / s_diag < 1.0, source.settled)
    warm = source.frames + 1.0 > params.health_warmup
    # Clearly away from the failure offset: what inconsistency is left is the state's drift
    # while the axis was not used, which only using it again can take out.
    left = (m_o > params.health_off) & (m_o > 1.5 * m)
    back = ((m < params.health_on) & ((m_o > m) | settled)) | left
    # An episode that began with a step ends with a step back to a frame consistent with the
    # state dead-reckoned since (or by the rules above).
    back = back | (source.stepped & returned & (e <= params.robust_threshold))
    healthy = jnp.where(trusted, (m <= params.health_off) | ~warm, back) & ~step
    stepped = ~healthy & (step | (source.stepped & ~trusted))
    gross = ~healthy & ~stepped & (source.gross | (offset * offset / s_diag > params.health_off))
    # Trust that returns restarts the health average at most at `health_on`: the drift that
    # made m large is what the first updates take out.
    m = jnp.where(~trusted & healthy, jnp.minimum(m, params.health_on), m)
    u = y / jnp.sqrt(s_diag)
    # Only inlying innovations (both within the Huber point) say the state is off: a burst or
    # a failure of the source persists too, and fading P for it made the filter follow it.
    inlying = (u * u <= params.robust_threshold) & (
        source.last_normalised**2 <= params.robust_threshold
    )
    product = jnp.where(inlying, u * source.last_normalised, 0.0)
    lag = (1.0 - gamma) * source.lag_average + gamma * jnp.clip(product, -cap, cap)
    new = SourceState(
        noise_scale=lam,
        nis_average=m,
        healthy=healthy,
        offset=offset,
        offset_nis_average=m_o,
        frames=source.frames + 1.0,
        gross=gross,
        episode=jnp.where(healthy, 0.0, episode),
        settled=settled & ~healthy,
        lag_average=lag,
        last_normalised=u,
        residual=source.residual,  # set after the update (`with_residual`)
        residual_variance=source.residual_variance,
        stepped=stepped,
    )
    return jax.tree_util.tree_map(lambda n, o: jnp.where(use, n, o), new, source)


def step_test(params, source: SourceState, y, e, r_diag, hph_diag):
    """(step, back), (3,) bool each: axis i of the frame is a step of the source away from the
    state, or one back towards it.

    With r the last used frame's residual z - h(x^+) (`SourceState.residual`), d = y - r =
    (z_k - z_k-1) - (h(x_k^-) - h(x_k-1^+)) is the source's change less the change the IMU
    propagated. For a source whose errors are white with variance lambda R (its noise scale)
    and a consistent P,

        E[d_i^2] <= D_i = 2 lambda_i R_ii + max(0, (H P^- H^T)_ii - (H P^+ H^T)_ii,last),

    whatever the state's own error: the test reads changes, so it works before the filter
    has converged and after it has drifted, where the innovation test cannot tell a failing
    source from a state that is off. A step is d_i^2 > T D_i with T = `step_threshold`
    that moves away from the state: the innovation is beyond the Huber point (e_i > c) and
    larger than r_i. A jump towards the state (|y_i| < |r_i|) beyond the Huber point,
    d_i^2 > c D_i, is a step back, the end of a failure that began with a step (`update_source`
    also wants that frame consistent with the state, e_i <= c): a lower bar than a step's,
    since the source's return after a dropout is seen against the dead reckoning's growth.
    The platform cannot accelerate by metres per second within a frame period without the
    IMU seeing it, so a step is the source's (docs/fusion.md, "The step test").
    """
    d = y - source.residual
    grown = jnp.maximum(hph_diag - source.residual_variance, 0.0)
    D = 2.0 * source.noise_scale * r_diag + grown
    first = source.frames < 1.0
    away = (d * d > params.step_threshold * D) & (e > params.robust_threshold)
    back = d * d > params.robust_threshold * D
    towards = y * y < source.residual**2
    return away & ~towards & ~first, back & towards & ~first


def with_residual(source: SourceState, residual, residual_variance, use) -> SourceState:
    """`source` with the frame's post-update residual and its variance, if it was used."""
    return source._replace(
        residual=jnp.where(use, residual, source.residual),
        residual_variance=jnp.where(use, residual_variance, source.residual_variance),
    )


def usable_axes(source: SourceState):
    """The axes an update may use: the trusted ones, and none while any axis is grossly off.

    A source that is metres per second off in one axis (a network on data unlike its training
    data) is not to be believed in the others either; an axis that is off by a bias its
    covariance can absorb (the noise scale) is never distrusted and does not trigger this.
    """
    return source.healthy & ~jnp.any(source.gross)


#: Frames at the start of a distrust episode whose mean innovation is the failure offset.
OFFSET_FRAMES = 5.0

#: Standard-deviation factor on a distrusted axis: its variance x 1e6 carries no information.
DISTRUST_SIGMA = 1e3


def robust_factors(params, e, trusted, use):
    """Per-axis Huber weight and the standard-deviation factor sqrt(w_i') (x `DISTRUST_SIGMA`
    on a distrusted axis) that the update puts on R_k:

        w_i = max(1, e_i / c),    w_i' = max(w_i, (max_j w_j)^kappa),

    kappa = `robust_coupling`. The Huber weight bounds an axis's own pull; the coupling says
    that a frame grossly off in one axis is suspect in the others too. Without it, the first
    frame of a source that is metres per second off in x (before the health average can
    distrust it, `update_source`) is applied at full weight in z whenever its z error is
    within a few sigma, and the attitude that z update tilts is then dead-reckoned for as long
    as the source stays off (docs/fusion.md, "One frame of a failing source"). kappa = 1/2
    turns an x axis 80 sigma off (w = 965) into a factor of 31 on the other axes' variance;
    a consistent frame (every w_i = 1) is unchanged.

    With c = inf (the plain filter) e / c = 0: weight 1, factor 1, no NaN.
    """
    weight = jnp.where(use, jnp.maximum(1.0, e / params.robust_threshold), 1.0)
    weight = jnp.maximum(weight, jnp.max(weight) ** params.robust_coupling)
    factor = jnp.sqrt(weight) * jnp.where(trusted | ~use, 1.0, DISTRUST_SIGMA)
    return weight, factor


def fading_factors(params, source: SourceState):
    """(3,) alpha_i = min(1 + g max(0, c_i - c_0), alpha_max) on each usable axis
    (`usable_axes`), 1 elsewhere.

    Covariance matching (`update_source`) explains every innovation excess as source noise.
    When the state is what is off (a filter that followed a source's excursion, or drifted
    while an axis was inconsistent), the innovations persist with one sign, lambda grows,
    the pull back weakens, and the filter stays off while the source is right again
    (docs/fusion.md, "The foreign ride's miss"). A filter whose model is right has white
    innovations: E[u_t u_t-1] = 0 (Kalman; Mehra 1970), so c_i > 0 measures how much of the
    excess is the state's. Scaling P along that axis (a fading memory, Fagin 1964; here per
    axis) lets the next frames correct the state; once they have, the innovations are white
    again and alpha returns to 1. A source whose own errors persist also makes c_i > 0; the
    filter then follows it more closely, which is never worse than the source.

    Only on usable axes: the next frames correct what the fading frees only if they are
    applied. On an axis that is trusted but unused (another axis grossly off) c_i stays where
    the failure's first frames left it, and fading every frame by that alpha grew P by x5 a
    frame, until float32 lost its positive definiteness and then overflowed (a random stress
    case: a 6-frame burst, x and y grossly off, z trusted; its frames were then all invalid).
    """
    a = 1.0 + params.fading_gain * jnp.maximum(source.lag_average - params.fading_onset, 0.0)
    return jnp.where(usable_axes(source), jnp.minimum(a, params.fading_max), 1.0)


def fade_covariance(P, H, alpha):
    """P + sum_i (alpha_i - 1) (P h_i)(P h_i)^T / (h_i^T P h_i), h_i = H[i] (applied in turn).

    A rank-one inflation per axis: h_i^T P h_i becomes alpha_i h_i^T P h_i, every direction
    of the error state uncorrelated with axis i keeps its variance, and alpha_i = 1 leaves P
    exactly as it was.
    """
    for i in range(H.shape[0]):
        g = P @ H[i]
        s = jnp.maximum(H[i] @ g, jnp.finfo(P.dtype).tiny)
        P = P + ((alpha[i] - 1.0) / s) * jnp.outer(g, g)
    return P
