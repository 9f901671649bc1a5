"""Classical baselines: REVE-style Doppler RANSAC + least-squares ego-velocity (docs/design.md §8).

Public API: `DopplerLsqConfig`, `EgoVelocityEstimate`, `doppler_lsq`, `guided_doppler_lsq`,
`detector_config`, `ransac_hypotheses` and the `STATUS_*` codes (see
`egovel_jax.baselines.doppler_lsq`); the point clouds come from `egovel_jax.radar.detection`.
"""

from .doppler_lsq import (
    GUIDED_SELECT,
    STATUS_DEGENERATE,
    STATUS_OK,
    STATUS_SIGMA_TOO_LARGE,
    STATUS_TOO_FEW_INLIERS,
    STATUS_TOO_FEW_POINTS,
    DopplerLsqConfig,
    EgoVelocityEstimate,
    detector_config,
    doppler_lsq,
    guided_doppler_lsq,
    ransac_hypotheses,
)

__all__ = [
    "STATUS_DEGENERATE",
    "STATUS_OK",
    "STATUS_SIGMA_TOO_LARGE",
    "STATUS_TOO_FEW_INLIERS",
    "STATUS_TOO_FEW_POINTS",
    "DopplerLsqConfig",
    "GUIDED_SELECT",
    "EgoVelocityEstimate",
    "detector_config",
    "doppler_lsq",
    "guided_doppler_lsq",
    "ransac_hypotheses",
]
