"""Classical instantaneous ego-velocity from one radar point cloud (REVE recipe; docs/design.md §8).

Model (Doer and Trommer's REVE, "radar ego velocity estimator"): every static scatterer seen
along unit direction u_i (sensor frame) with radial velocity v_r,i (receding positive, as in
`egovel_jax.radar.detection.PointCloud`) satisfies

    u_i^T v + v_r,i = 0,

v the sensor's linear velocity in its own frame. Moving objects and clutter violate it and
are rejected as outliers. Steps, per frame:

1. Filters: range in [min_range, max_range], SNR >= min_snr_db (off by default: CFAR decides,
   see `DopplerLsqConfig`), |azimuth| <= max_azimuth_deg
   and |elevation| <= max_elevation_deg (azimuth = atan2(y, x), elevation =
   atan2(z, sqrt(x^2 + y^2))), the cloud's own validity mask. Fewer than 3 points left:
   failure.
2. Zero-velocity test: if the (1 - allowed_outlier_fraction) quantile of |v_r| is below
   `zero_velocity_threshold` the sensor is at rest: v = 0 with covariance
   diag(sigma_zero_velocity^2); inliers are the points with |v_r| below the threshold.
3. 3-point RANSAC: `n = ceil(log(1 - p) / log(1 - (1 - e)^3))` hypotheses (p the success
   probability, e the assumed outlier probability; REVE's defaults p = 0.9999, e = 0.4 give
   38), each the exact solution of the 3 x 3 system of a random triple of valid points
   (triples whose `U^T U` has a condition number above `max_condition_number` are skipped);
   a point is an inlier of v when `|u^T v + v_r| < inlier_threshold` (0.15 m/s); the
   hypothesis with most inliers wins.
4. Least squares on its inliers, `v = -(H^T H)^-1 H^T v_r` (H the inlier directions), with
   `refits` further rounds of re-selecting inliers with the LSQ velocity and solving again (a
   common refinement; REVE itself stops after one solve, `refits=0`).
5. Covariance from the residuals e = H v + v_r: `sigma^2 = e^T e / (n - 3)`,
   `P = sigma^2 (H^T H)^-1 + diag(sigma_offset^2)`.
6. Rejection: condition number of H^T H above `max_condition_number` (degenerate geometry,
   e.g. all directions in a plane), fewer than `min_inliers` inliers, or a standard deviation
   above `max_sigma`.

A failed frame has `valid = False`, NaN velocity and covariance, an empty inlier mask and a
`status` code saying why; it never carries a number that looks like an estimate.

Aliasing: the cascade board folds radial speeds into +-v_max (about 2 m/s). A bare
`DopplerLsqConfig()` uses the folded speeds as they are, so fast motion breaks the model (as
the RIO rows of the paper's Table II show on the longboard sequences). `unwrap` offers two
unfoldings: "detection" adds `doppler_wrap * velocity_period` (the wrap the detector chose by
its TDM-MIMO consistency test), "prior" picks, per point, the wrap that brings v_r closest to
`-u^T v_prior` for a caller-supplied prior velocity (e.g. a filter's prediction).
`detector_config(velocity_period)` is the configuration for `radar.make_detector`'s clouds,
with "detection" on; fusion, the noise fit and evaluation use it.

Implementation: all JAX (jit, vmap over frames). RANSAC uses a fixed number of hypotheses
from a PRNG key, scored together as one (N, H) residual matrix; triples are drawn without
replacement among the valid points by the Gumbel top-k trick; the 3 x 3 inverses and
condition numbers are closed forms (vectorised over hypotheses, quick to compile). The
hypothesis count is computed in Python from the (static) config. An opt-in unwrapping is
applied to the radial velocities before the compiled core, so one compilation serves all
modes. No NumPy path is needed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..radar.detection import PointCloud

UNWRAP_MODES = ("none", "detection", "prior")

#: `EgoVelocityEstimate.status` codes.
STATUS_OK = 0
STATUS_TOO_FEW_POINTS = 1
STATUS_DEGENERATE = 2
STATUS_TOO_FEW_INLIERS = 3
STATUS_SIGMA_TOO_LARGE = 4


def ransac_hypotheses(
    success_probability: float, outlier_probability: float, sample_size: int = 3
) -> int:
    """`ceil(log(1 - p) / log(1 - (1 - e)^s))`: hypotheses for at least one all-inlier sample
    with probability p when a fraction e of the points are outliers."""
    if not 0.0 < success_probability < 1.0:
        raise ValueError(f"success_probability: expected in (0, 1), found {success_probability}")
    if not 0.0 <= outlier_probability < 1.0:
        raise ValueError(f"outlier_probability: expected in [0, 1), found {outlier_probability}")
    clean = (1.0 - outlier_probability) ** sample_size
    if clean >= 1.0:
        return 1
    return max(1, math.ceil(math.log(1.0 - success_probability) / math.log(1.0 - clean)))


@dataclass(frozen=True)
class DopplerLsqConfig:
    """Settings of the REVE-style estimator (static under jit; hashable).

    Defaults follow REVE's published configuration where it has one (min range 0.25 m,
    +-60 degree azimuth and elevation, zero-velocity threshold 0.05 m/s with 25 % allowed
    outliers, RANSAC p = 0.9999 and e = 0.4, inlier threshold 0.15 m/s, condition number
    1000). `sigma_zero_velocity` = 0.01 m/s and `refits` = 1 are this project's choices.

    SNR: REVE drops points under 5 dB of the single-chip radar's point cloud. `min_snr_db`
    refers to `PointCloud.snr_db`, the SNR of the range-Doppler cell of the non-coherent map
    averaged over 192 channels, where CFAR already holds its false-alarm rate at a per-channel
    SNR of about -6 dB. A 5 dB cut there keeps only the strongest 25-40 % of the detections: on
    the simulated longboard runs it left 3-5 points in most frames, and half of them failed.
    So the default is no cut (-inf); CFAR decides.

    Attributes:
        min_range, max_range: m.
        min_snr_db: dB.
        max_azimuth_deg, max_elevation_deg: field-of-view limits (degrees).
        zero_velocity_threshold: m/s.
        allowed_outlier_fraction: fraction of points allowed above the zero-velocity threshold.
        sigma_zero_velocity: m/s, per-axis standard deviation of a zero-velocity estimate.
        inlier_threshold: m/s on |u^T v + v_r|.
        success_probability, outlier_probability: RANSAC's p and e.
        max_hypotheses: cap on the hypothesis count.
        min_inliers: fewest inliers for a valid estimate (>= 4: the residual variance needs
            n - 3 >= 1 degrees of freedom).
        max_condition_number: of H^T H (eigenvalue ratio), for the final fit and each sample.
        refits: inlier re-selection rounds after the first least-squares solve.
        sigma_offset: (3,) m/s added in quadrature to the per-axis standard deviations.
        max_sigma: m/s; an estimate with any standard deviation above it is rejected.
        unwrap: "none" (default), "detection" or "prior" (module docstring).
        velocity_period: m/s, 2 v_max of the radar; required by the unwrap modes
            (`DetectionPrep.velocity_period` for the detector's points).
    """

    min_range: float = 0.25
    max_range: float = float("inf")
    min_snr_db: float = float("-inf")
    max_azimuth_deg: float = 60.0
    max_elevation_deg: float = 60.0
    zero_velocity_threshold: float = 0.05
    allowed_outlier_fraction: float = 0.25
    sigma_zero_velocity: float = 0.01
    inlier_threshold: float = 0.15
    success_probability: float = 0.9999
    outlier_probability: float = 0.4
    max_hypotheses: int = 1024
    min_inliers: int = 5
    max_condition_number: float = 1000.0
    refits: int = 1
    sigma_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_sigma: float = float("inf")
    unwrap: str = "none"
    velocity_period: float | None = None

    def __post_init__(self):
        if self.unwrap not in UNWRAP_MODES:
            raise ValueError(
                f"DopplerLsqConfig.unwrap: expected one of {UNWRAP_MODES}, found {self.unwrap!r}"
            )
        if self.unwrap != "none" and not (
            self.velocity_period is not None and self.velocity_period > 0
        ):
            raise ValueError(
                f"DopplerLsqConfig.velocity_period: unwrap={self.unwrap!r} needs the radar's "
                f"positive 2 v_max (m/s), found {self.velocity_period!r}"
            )
        if not isinstance(self.min_inliers, (int, np.integer)) or self.min_inliers < 4:
            raise ValueError(
                f"DopplerLsqConfig.min_inliers: expected an int >= 4, found {self.min_inliers!r}"
            )
        if not isinstance(self.refits, (int, np.integer)) or self.refits < 0:
            raise ValueError(f"DopplerLsqConfig.refits: expected an int >= 0, found {self.refits}")
        if len(self.sigma_offset) != 3:
            raise ValueError(
                f"DopplerLsqConfig.sigma_offset: expected 3 values, found {self.sigma_offset!r}"
            )
        if not 0.0 <= self.allowed_outlier_fraction < 1.0:
            raise ValueError(
                "DopplerLsqConfig.allowed_outlier_fraction: expected in [0, 1), found "
                f"{self.allowed_outlier_fraction}"
            )
        if self.inlier_threshold <= 0 or self.max_condition_number <= 1:
            raise ValueError(
                "DopplerLsqConfig: inlier_threshold must be > 0 and max_condition_number > 1, "
                f"found {self.inlier_threshold} and {self.max_condition_number}"
            )
        ransac_hypotheses(self.success_probability, self.outlier_probability)  # validates p, e

    @property
    def num_hypotheses(self) -> int:
        """RANSAC hypotheses per frame: `ransac_hypotheses(p, e)` capped at max_hypotheses."""
        n = ransac_hypotheses(self.success_probability, self.outlier_probability, 3)
        return min(n, int(self.max_hypotheses))


class EgoVelocityEstimate(NamedTuple):
    """One frame's estimate (or a batch: a leading axis B on every field).

    Attributes:
        velocity: (3,) m/s, the radar's linear velocity in the sensor frame; NaN if not valid.
        covariance: (3, 3) (m/s)^2; NaN if not valid.
        valid: bool.
        inlier_mask: (N,) bool over the input points (all False if not valid).
        num_inliers: int32 (0 if not valid).
        num_points: int32 points that passed the filters.
        zero_velocity: bool, the zero-velocity test fired.
        condition_number: float32 of H^T H of the final fit (NaN for zero velocity/failure
            before the fit).
        status: int32, `STATUS_OK` or the reason for failure.
    """

    velocity: jax.Array
    covariance: jax.Array
    valid: jax.Array
    inlier_mask: jax.Array
    num_inliers: jax.Array
    num_points: jax.Array
    zero_velocity: jax.Array
    condition_number: jax.Array
    status: jax.Array


# Closed forms for 3 x 3 matrices: elementwise arithmetic that vectorises over hypotheses and
# compiles in a fraction of the time of the LAPACK-backed batched eigh/solve/inv.


def _inverse3(m: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(..., 3, 3) -> (inverse, determinant): the columns of M^-1 are the cross products of
    M's rows, (m1 x m2, m2 x m0, m0 x m1) / det, det = m0 . (m1 x m2). The inverse is only
    meaningful where det != 0 (callers mask)."""
    r0, r1, r2 = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    cols = jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], axis=-1)
    det = jnp.sum(r0 * cols[..., :, 0], axis=-1)
    safe = jnp.where(det != 0, det, 1.0)
    return cols / safe[..., None, None], det


def _condition_number(gram: jax.Array) -> jax.Array:
    """Eigenvalue ratio lambda_max / lambda_min of symmetric PSD (..., 3, 3); inf if singular.

    Trigonometric closed form of the eigenvalues (Smith 1961): with q = tr(A) / 3,
    p = sqrt(tr((A - q I)^2) / 6), B = (A - q I) / p and phi = arccos(det(B) / 2) / 3,
    lambda_max = q + 2 p cos(phi), lambda_min = q + 2 p cos(phi + 2 pi / 3). In float32 the
    smallest eigenvalue carries an absolute error of order 1e-7 lambda_max, so ratios up to
    about 1e5 are resolved: ample for thresholds of 1e3.
    """
    q = jnp.trace(gram, axis1=-2, axis2=-1) / 3.0
    eye = jnp.broadcast_to(jnp.eye(3, dtype=gram.dtype), gram.shape)
    shifted = gram - q[..., None, None] * eye
    p = jnp.sqrt(jnp.sum(shifted**2, axis=(-2, -1)) / 6.0)
    isotropic = p <= 1e-12 * jnp.maximum(q, 1e-30)
    b = shifted / jnp.where(isotropic, 1.0, p)[..., None, None]
    r0, r1, r2 = b[..., 0, :], b[..., 1, :], b[..., 2, :]
    half_det = 0.5 * jnp.sum(r0 * jnp.cross(r1, r2), axis=-1)
    phi = jnp.arccos(jnp.clip(half_det, -1.0, 1.0)) / 3.0
    largest = q + 2.0 * p * jnp.cos(phi)
    smallest = q + 2.0 * p * jnp.cos(phi + 2.0 * np.pi / 3.0)
    largest = jnp.where(isotropic, q, largest)
    smallest = jnp.where(isotropic, q, smallest)
    ok = smallest > 0
    return jnp.where(ok, largest / jnp.where(ok, smallest, 1.0), jnp.inf)


def _filter_mask(cloud: PointCloud, config: DopplerLsqConfig) -> tuple[jax.Array, jax.Array]:
    """Unit directions (N, 3) and the mask of points passing the filters (step 1)."""
    x = jnp.asarray(cloud.x, jnp.float32)
    y = jnp.asarray(cloud.y, jnp.float32)
    z = jnp.asarray(cloud.z, jnp.float32)
    rng = jnp.sqrt(x**2 + y**2 + z**2)
    azimuth = jnp.degrees(jnp.arctan2(y, x))
    elevation = jnp.degrees(jnp.arctan2(z, jnp.sqrt(x**2 + y**2)))
    vr = jnp.asarray(cloud.radial_velocity, jnp.float32)
    mask = (
        jnp.asarray(cloud.valid, jnp.bool_)
        & (rng > 0)
        & (rng >= config.min_range)
        & (rng <= config.max_range)
        & (jnp.asarray(cloud.snr_db, jnp.float32) >= config.min_snr_db)
        & (jnp.abs(azimuth) <= config.max_azimuth_deg)
        & (jnp.abs(elevation) <= config.max_elevation_deg)
        & jnp.isfinite(vr)
        & jnp.isfinite(rng)
    )
    safe = jnp.where(mask, rng, 1.0)
    directions = jnp.stack([x / safe, y / safe, z / safe], axis=-1)
    return jnp.where(mask[:, None], directions, 0.0), mask


def _least_squares(u, vr, weights, config: DopplerLsqConfig):
    """Weighted (0/1) LSQ fit of u^T v = -v_r: velocity, covariance, cond, count (steps 4-5)."""
    w = weights.astype(jnp.float32)
    gram = (u * w[:, None]).T @ u
    cond = _condition_number(gram)
    count = jnp.sum(weights).astype(jnp.int32)
    usable = jnp.isfinite(cond) & (count >= 3)
    gram_safe = jnp.where(usable, gram, jnp.eye(3, dtype=jnp.float32))
    inverse, _ = _inverse3(gram_safe)
    velocity = -(inverse @ ((u * w[:, None]).T @ vr))
    residual = u @ velocity + vr
    dof = jnp.maximum(count - 3, 1).astype(jnp.float32)
    sigma2 = jnp.sum(w * residual**2) / dof
    offset = jnp.asarray(config.sigma_offset, jnp.float32) ** 2
    covariance = sigma2 * inverse + jnp.diag(offset)
    return velocity, covariance, cond, count, residual


def _unwrap(cloud: PointCloud, priors: jax.Array | None, config: DopplerLsqConfig) -> PointCloud:
    """The radial velocities unfolded as `config.unwrap` says (module docstring), fields
    (..., N), priors (..., 3) (only for "prior")."""
    vr = jnp.asarray(cloud.radial_velocity, jnp.float32)
    period = jnp.float32(config.velocity_period)
    if config.unwrap == "detection":
        vr = vr + jnp.asarray(cloud.doppler_wrap, jnp.float32) * period
    else:
        pos = jnp.stack([jnp.asarray(c, jnp.float32) for c in (cloud.x, cloud.y, cloud.z)], -1)
        rng = jnp.sqrt(jnp.sum(pos**2, axis=-1))
        u = pos / jnp.where(rng > 0, rng, 1.0)[..., None]
        expected = -jnp.sum(u * priors[..., None, :], axis=-1)
        vr = vr + jnp.round((expected - vr) / period) * period
    return cloud._replace(radial_velocity=vr)


def _estimate_frame(cloud: PointCloud, key: jax.Array, config: DopplerLsqConfig):
    """One frame, fields (N,), radial velocities already unwrapped if asked. Traceable."""
    u, mask = _filter_mask(cloud, config)
    vr = jnp.where(mask, jnp.asarray(cloud.radial_velocity, jnp.float32), 0.0)
    n_points = vr.shape[0]
    num_valid = jnp.sum(mask).astype(jnp.int32)
    threshold = config.inlier_threshold

    # Zero-velocity test (step 2): REVE's nth_element at index floor(n (1 - f)).
    speeds = jnp.sort(jnp.where(mask, jnp.abs(vr), jnp.inf))
    q_index = jnp.floor(num_valid.astype(jnp.float32) * (1.0 - config.allowed_outlier_fraction))
    q_index = jnp.clip(q_index.astype(jnp.int32), 0, jnp.maximum(num_valid - 1, 0))
    at_rest = (num_valid >= 3) & (speeds[q_index] < config.zero_velocity_threshold)
    rest_inliers = mask & (jnp.abs(vr) < config.zero_velocity_threshold)

    # RANSAC (step 3): triples without replacement among valid points (Gumbel top-k).
    num_h = config.num_hypotheses
    gumbel = jax.random.gumbel(key, (num_h, n_points), jnp.float32)
    gumbel = jnp.where(mask[None, :], gumbel, -jnp.inf)
    top, triples = jax.lax.top_k(gumbel, 3)
    sample_ok = jnp.all(jnp.isfinite(top), axis=-1)
    us = u[triples]  # (H, 3, 3)
    sample_cond = _condition_number(jnp.swapaxes(us, -1, -2) @ us)
    sample_ok = sample_ok & (sample_cond < config.max_condition_number)
    us_inverse, us_det = _inverse3(us)
    sample_ok = sample_ok & (us_det != 0)
    hypotheses = jnp.einsum("hij,hj->hi", us_inverse, -vr[triples])  # (H, 3)
    residual = jnp.abs(u @ hypotheses.T + vr[:, None])  # (N, H)
    inliers = (residual < threshold) & mask[:, None]
    score = jnp.where(sample_ok, jnp.sum(inliers, axis=0), -1)
    best = jnp.argmax(score)
    any_hypothesis = score[best] >= 0
    weights = inliers[:, best]

    # Least squares and refits (steps 4-5).
    velocity, covariance, cond, count, resid = _least_squares(u, vr, weights, config)
    for _ in range(config.refits):
        weights = mask & (jnp.abs(resid) < threshold)
        velocity, covariance, cond, count, resid = _least_squares(u, vr, weights, config)

    sigma = jnp.sqrt(jnp.maximum(jnp.diagonal(covariance), 0.0))
    status = jnp.select(
        [
            num_valid < 3,
            at_rest,
            ~any_hypothesis,
            count < config.min_inliers,
            ~(cond <= config.max_condition_number),
            jnp.any(sigma > config.max_sigma),
        ],
        [
            STATUS_TOO_FEW_POINTS,
            STATUS_OK,
            STATUS_DEGENERATE,
            STATUS_TOO_FEW_INLIERS,
            STATUS_DEGENERATE,
            STATUS_SIGMA_TOO_LARGE,
        ],
        STATUS_OK,
    ).astype(jnp.int32)
    valid = status == STATUS_OK
    zero = at_rest & valid

    rest_cov = jnp.eye(3, dtype=jnp.float32) * jnp.float32(config.sigma_zero_velocity**2)
    velocity = jnp.where(zero, jnp.zeros(3, jnp.float32), velocity)
    covariance = jnp.where(zero, rest_cov, covariance)
    inlier_mask = jnp.where(zero, rest_inliers, weights) & valid
    nan = jnp.float32(jnp.nan)
    return EgoVelocityEstimate(
        velocity=jnp.where(valid, velocity, nan),
        covariance=jnp.where(valid, covariance, nan),
        valid=valid,
        inlier_mask=inlier_mask,
        num_inliers=jnp.sum(inlier_mask).astype(jnp.int32),
        num_points=num_valid,
        zero_velocity=zero,
        condition_number=jnp.where(at_rest | ~any_hypothesis, nan, cond).astype(jnp.float32),
        status=status,
    )


def detector_config(velocity_period: float, **fields) -> DopplerLsqConfig:
    """The configuration for the clouds of `radar.make_detector`: unfolded by its wrap test.

    The detector picks each point's wrap count k by the TDM-MIMO consistency test on redundant
    virtual elements (`PointCloud.doppler_wrap`); "detection" adds `k * velocity_period` to the
    folded radial velocity. On the simulated longboard runs (3-6 m/s against v_max = 2 m/s)
    98.8 % of the static points got the right k, and the fit went from off by 3.7 m/s in x to
    2 cm/s (median), with no change on the walks.

    Args:
        velocity_period: 2 v_max of the radar, m/s (the detector's `prep.velocity_period`).
        **fields: further `DopplerLsqConfig` fields.
    """
    return DopplerLsqConfig(unwrap="detection", velocity_period=float(velocity_period), **fields)


@partial(jax.jit, static_argnames="config")
def _estimate_batch(cloud, keys, config):
    return jax.vmap(lambda c, k: _estimate_frame(c, k, config))(cloud, keys)


def doppler_lsq(
    cloud: PointCloud,
    key: jax.Array,
    config: DopplerLsqConfig = DopplerLsqConfig(),
    velocity_prior=None,
) -> EgoVelocityEstimate:
    """REVE-style ego-velocity of one point cloud (fields (N,)) or a batch (fields (B, N)).

    Args:
        cloud: a `PointCloud` (from `egovel_jax.radar.detection.detect_points` or
            `point_cloud`).
        key: a JAX PRNG key; for a batch it is split into one key per frame.
        config: static settings.
        velocity_prior: (3,) or (B, 3) m/s, only with `config.unwrap == "prior"`.

    Returns:
        `EgoVelocityEstimate`, fields with a leading B for a batch.

    Raises:
        ValueError: fields of inconsistent shapes, or velocity_prior missing/unexpected.
    """
    shape = jnp.shape(cloud.x)
    if len(shape) not in (1, 2):
        raise ValueError(f"cloud: expected fields of shape (N,) or (B, N), found {shape}")
    for name, value in zip(PointCloud._fields, cloud, strict=True):
        if jnp.shape(value) != shape:
            raise ValueError(
                f"cloud.{name}: expected shape {shape} like cloud.x, found {jnp.shape(value)}"
            )
    single = len(shape) == 1
    batch = 1 if single else shape[0]
    if (config.unwrap == "prior") != (velocity_prior is not None):
        raise ValueError(
            "velocity_prior: needed exactly when config.unwrap == 'prior' (found unwrap="
            f"{config.unwrap!r}, velocity_prior {'given' if velocity_prior is not None else None})"
        )
    priors = None
    if velocity_prior is not None:
        expected = (3,) if single else (batch, 3)
        if jnp.shape(velocity_prior) != expected:
            raise ValueError(
                f"velocity_prior: expected shape {expected}, found {jnp.shape(velocity_prior)}"
            )
        priors = jnp.asarray(velocity_prior, jnp.float32).reshape(batch, 3)
    frames = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], cloud) if single else cloud
    keys = key[None] if single else jax.random.split(key, batch)
    if config.unwrap != "none":
        # Unfolded outside the compiled core, which then serves every unwrap mode.
        frames = _unwrap(frames, priors, config)
        config = dataclasses.replace(config, unwrap="none", velocity_period=None)
    out = _estimate_batch(frames, keys, config)
    return jax.tree_util.tree_map(lambda a: a[0], out) if single else out


#: `guided_doppler_lsq`'s rules for combining the prior's unfolding with the detector's.
GUIDED_SELECT = ("consensus", "inliers", "prior")


def guided_doppler_lsq(
    cloud: PointCloud,
    key: jax.Array,
    velocity_prior,
    config: DopplerLsqConfig,
    select: str = "consensus",
) -> EgoVelocityEstimate:
    """Doppler LSQ with each point's Doppler wrap checked against a velocity prior (e.g. the
    network's estimate).

    The detector's TDM wrap test picks each point's wrap count k_det from the phase of a
    handful of redundant element pairs; at low SNR it misfires (on the simulated walks, where
    nothing wraps, 9-16 % of the points get k != 0). A prior velocity v_p within v_max of the
    truth along a direction (|u^T (v_p - v)| < v_max, about 2 m/s) gives a static point its
    wrap independently,

        k_prior,i = round((-u_i^T v_p - v_r,i) / (2 v_max)).

    The velocity is always the least-squares fit of unfolded radial speeds, so its precision is
    Doppler LSQ's (cm/s), not the prior's.

    Args:
        cloud: point cloud, fields (N,) or (B, N).
        key: PRNG key (the same RANSAC draws serve every fit).
        velocity_prior: (3,) or (B, 3) m/s in the sensor frame; a NaN row (no prior for that
            frame) gives the detector's unfolding.
        config: a configuration with `velocity_period` (`detector_config`); its `unwrap` is
            ignored.
        select: "consensus" (default): only the points whose two wraps agree, k_det = k_prior,
            are fitted. A point the two tests disagree on is a misfired wrap test, a mover or a
            prior more than v_max off along its direction; dropping it is a quality cut. A
            frame whose consensus fit fails (too few points agree: a prior far off) gets the
            detector's fit. "inliers": the prior's unfolding of every point, or the
            detector's where that fit keeps more inliers. "prior": the prior's unfolding.

    Returns:
        `EgoVelocityEstimate` of the chosen fit per frame.
    """
    if select not in GUIDED_SELECT:
        raise ValueError(f"select: expected one of {GUIDED_SELECT}, found {select!r}")
    if config.velocity_period is None:
        raise ValueError("config.velocity_period: guided_doppler_lsq needs the radar's 2 v_max")
    prior = jnp.asarray(velocity_prior, jnp.float32)
    expected_shape = tuple(jnp.shape(cloud.x)[:-1]) + (3,)
    if prior.shape != expected_shape:
        raise ValueError(f"velocity_prior: expected shape {expected_shape}, found {prior.shape}")
    usable = jnp.all(jnp.isfinite(prior), axis=-1)
    safe_prior = jnp.where(usable[..., None], prior, 0.0)
    by_test_config = dataclasses.replace(config, unwrap="detection")
    by_prior_config = dataclasses.replace(config, unwrap="prior")
    detected = doppler_lsq(cloud, key, by_test_config)
    if select == "consensus":
        by_test = _unwrap(cloud, None, by_test_config)
        by_prior = _unwrap(cloud, safe_prior, by_prior_config)
        agree = jnp.abs(by_prior.radial_velocity - by_test.radial_velocity) < (
            0.5 * config.velocity_period
        )
        consensus = by_test._replace(valid=jnp.asarray(cloud.valid) & agree)
        plain = dataclasses.replace(config, unwrap="none", velocity_period=None)
        guided = doppler_lsq(consensus, key, plain)
    else:
        guided = doppler_lsq(cloud, key, by_prior_config, velocity_prior=safe_prior)
    take = usable & guided.valid
    if select == "inliers":
        take &= ~detected.valid | (guided.num_inliers >= detected.num_inliers)

    def pick(g, d):
        t = take.reshape(take.shape + (1,) * (g.ndim - take.ndim))
        return jnp.where(t, g, d)

    return jax.tree_util.tree_map(pick, guided, detected)
