"""CV-RDCNet: complex-valued layers, the model, its Cholesky covariance head and NLL loss.

Pure functions live in `complex_ops`, `head` and `loss`; Flax NNX modules in `layers` and
`model`; architecture presets in `config` (docs/design.md §6, paper Sec. III-A).
"""

from .complex_ops import (
    ComplexAffine,
    ComplexMoments,
    channel_attention,
    complex_batch_norm,
    complex_conv2d,
    complex_moments,
    complex_whiten,
    crelu,
    safe_abs,
    spatial_attention,
)
from .config import CPU, MODEL_CONFIGS, PAPER, ModelConfig
from .head import cholesky_from_raw, covariance_from_cholesky, denormalise_cholesky
from .layers import (
    ChannelAttention,
    ComplexBatchNorm,
    ComplexConv,
    ComplexResidualBlock,
    Linear,
    ParamInit,
    SpatialAttention,
)
from .loss import NllTerms, beta_nll, gaussian_nll, gaussian_nll_terms, weighted_mean
from .model import CVRDCNet, analytic_flops, count_parameters

__all__ = [
    "CPU",
    "MODEL_CONFIGS",
    "PAPER",
    "CVRDCNet",
    "ChannelAttention",
    "ComplexAffine",
    "ComplexBatchNorm",
    "ComplexConv",
    "ComplexMoments",
    "ComplexResidualBlock",
    "Linear",
    "ModelConfig",
    "NllTerms",
    "ParamInit",
    "SpatialAttention",
    "analytic_flops",
    "channel_attention",
    "cholesky_from_raw",
    "complex_batch_norm",
    "complex_conv2d",
    "complex_moments",
    "complex_whiten",
    "count_parameters",
    "covariance_from_cholesky",
    "crelu",
    "denormalise_cholesky",
    "beta_nll",
    "gaussian_nll",
    "gaussian_nll_terms",
    "safe_abs",
    "spatial_attention",
    "weighted_mean",
]
