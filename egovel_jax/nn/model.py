"""CV-RDCNet: complex residual CNN on the radar cube -> velocity mean and Cholesky factor.

Paper Sec. III-A, docs/design.md §6. Input S (batch, R, D, A) complex: the R range bins are complex
*channels* and (Doppler D, angle A) is the 2-D map, so internally the layout is NHWC =
(batch, D, A, R). Feature extractor: `num_blocks` Complex Residual Blocks, then one complex conv.
Heads: strided 1x1 complex conv -> |.| -> flatten -> dropout -> Linear_mu (3), and a second
strided 1x1 complex conv -> |.| -> flatten -> dropout -> Linear_Sigma (6) -> L (`head`).
Outputs are in normalised velocity units (the dataset's min-max map).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from . import complex_ops as cops
from .config import ModelConfig
from .head import RAW_COVARIANCE_SIZE, cholesky_from_raw
from .layers import ComplexConv, ComplexResidualBlock, Linear, ParamInit


def dropout(x: jax.Array, rate: float, key: jax.Array | None, train: bool) -> jax.Array:
    """Inverted dropout `x * Bernoulli(1 - rate) / (1 - rate)`, identity when not training.

    The key is an explicit argument (not module state) so that a jitted train step is a pure
    function of (parameters, batch, key) and a resumed run replays the same masks.
    """
    if not train or rate == 0.0:
        return x
    if key is None:
        raise ValueError("dropout in training mode needs a dropout_key")
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


class CVRDCNet(nnx.Module):
    """The network; `config` must have its input shape set (`ModelConfig.with_input_shape`).

    Args:
        config: architecture.
        seed: initial weights (`layers.ParamInit`).
        param_dtype: parameter precision (float64 for gradient checks under x64).
    """

    def __init__(self, config: ModelConfig, *, seed: int = 0, param_dtype=jnp.float32):
        self.config = config
        range_bins, _, _ = config.input_shape
        kw = dict(init=ParamInit(seed), param_dtype=param_dtype)
        channels = range_bins
        for i in range(config.num_blocks):
            block = ComplexResidualBlock(
                channels,
                config.block_channels,
                kernel_size=config.kernel_size,
                padding=config.padding,
                attention_reduction=config.attention_reduction,
                spatial_kernel=config.spatial_kernel,
                bn_momentum=config.bn_momentum,
                bn_eps=config.bn_eps,
                **kw,
            )
            setattr(self, f"block{i}", block)  # named attributes: checkpoint keys stay strings
            channels += config.block_channels
        self.extractor_conv = ComplexConv(
            channels, config.extractor_channels, config.extractor_kernel, padding=config.padding,
            **kw,
        )  # fmt: skip
        head_conv = dict(strides=config.head_stride, padding="valid", **kw)
        self.mean_conv = ComplexConv(
            config.extractor_channels, config.head_channels, (1, 1), **head_conv
        )
        self.cov_conv = ComplexConv(
            config.extractor_channels, config.head_channels, (1, 1), **head_conv
        )
        n = config.head_features
        head = dict(init_scale=config.head_init_scale, **kw)
        self.mean_linear = Linear(n, 3, bias_init=config.mean_bias_init, **head)
        cov_bias = jnp.array([config.cov_diag_bias_init] * 3 + [0.0] * 3, dtype=param_dtype)
        self.cov_linear = Linear(n, RAW_COVARIANCE_SIZE, bias_init=cov_bias, **head)

    def check_input(self, cube: jax.Array) -> None:
        expected = self.config.input_shape
        if cube.ndim != 4 or tuple(cube.shape[1:]) != expected:
            raise ValueError(
                f"CVRDCNet ({self.config.name!r}) expects cubes of shape (batch, range_bins, "
                f"doppler_bins, angle_bins) = (B, {expected[0]}, {expected[1]}, {expected[2]}), "
                f"got {tuple(cube.shape)}"
            )
        if not jnp.iscomplexobj(cube):
            raise ValueError(f"CVRDCNet expects a complex cube, got dtype {cube.dtype}")

    def features(
        self, cube: jax.Array, *, train: bool, sample_weight: jax.Array | None = None
    ) -> jax.Array:
        """Feature extractor output, complex (batch, D, A, extractor_channels)."""
        self.check_input(cube)
        if self.config.input_normalisation == "frame":
            cube = cops.frame_normalise(cube)
        if self.config.input_compression == "log":
            cube = cops.log_compress(
                cube, self.config.compression_floor, self.config.compression_scale
            )
        if self.config.input_phase == "drop":
            cube = cops.to_complex(cops.safe_abs(cube), jnp.zeros(cube.shape, cube.real.dtype))
        x = jnp.transpose(cube, (0, 2, 3, 1))  # range bins become the channel axis
        for i in range(self.config.num_blocks):
            x = getattr(self, f"block{i}")(x, train=train, sample_weight=sample_weight)
        return self.extractor_conv(x)

    def __call__(
        self,
        cube: jax.Array,
        *,
        train: bool,
        sample_weight: jax.Array | None = None,
        dropout_key: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """Mean (batch, 3) and lower-triangular L (batch, 3, 3), normalised velocity units.

        Args:
            cube: (batch, range_bins, doppler_bins, angle_bins) complex, normalised.
            train: batch statistics and dropout (True) or running statistics (False).
            sample_weight: (batch,) 1 for real frames, 0 for padding (batch-norm statistics).
            dropout_key: PRNG key for dropout; required when training with dropout_rate > 0.
        """
        if train and self.config.dropout_rate > 0.0 and dropout_key is None:
            raise ValueError(
                f"training with dropout_rate {self.config.dropout_rate} needs a dropout_key"
            )
        x = self.features(cube, train=train, sample_weight=sample_weight)
        batch = x.shape[0]
        mean_features = cops.safe_abs(self.mean_conv(x)).reshape(batch, -1)
        cov_features = cops.safe_abs(self.cov_conv(x)).reshape(batch, -1)
        if train and self.config.dropout_rate > 0.0 and dropout_key is not None:
            key_mean, key_cov = jax.random.split(dropout_key)
        else:
            key_mean = key_cov = dropout_key
        rate = self.config.dropout_rate
        mean = self.mean_linear(dropout(mean_features, rate, key_mean, train))
        raw = self.cov_linear(dropout(cov_features, rate, key_cov, train))
        chol = cholesky_from_raw(
            raw, diag_eps=self.config.cov_diag_eps, offdiag_bound=self.config.cov_offdiag_bound
        )
        return mean, chol


def count_parameters(model: nnx.Module) -> int:
    """Number of trainable scalars (nnx.Param), real; a complex weight counts as 2."""
    state = nnx.state(model, nnx.Param)
    return int(sum(x.size for x in jax.tree.leaves(state)))


def analytic_flops(config: ModelConfig) -> dict[str, int]:
    """Real floating-point operations of one frame's forward pass, counted layer by layer.

    A complex multiply-add is 8 real FLOPs (4 multiplies, 4 adds), so a complex conv costs
    `8 * H * W * k_h * k_w * C_in * C_out`; a real dense layer `2 * in * out`. Convolutions,
    dense layers and the attention convs/MLPs are counted; elementwise work (batch norm, CReLU,
    gates, magnitudes) is O(activations), listed separately as an estimate of ~10 FLOPs per
    complex activation per layer.
    """
    _, d, a = config.input_shape
    hw = d * a
    k2 = config.kernel_size[0] * config.kernel_size[1]
    sk2 = config.spatial_kernel[0] * config.spatial_kernel[1]
    conv = 0
    attention = 0
    elementwise = 0
    channels = config.input_shape[0]
    g = config.block_channels
    for _ in range(config.num_blocks):
        conv += 8 * hw * k2 * (channels * g + g * g)
        hidden = max(1, g // config.attention_reduction)
        attention += 2 * 2 * (2 * g * hidden) + 2 * hw * sk2 * 2
        elementwise += 10 * hw * g * 6  # 2 BN, CReLU, 2 magnitudes+gates, concat
        channels += g
    ek2 = config.extractor_kernel[0] * config.extractor_kernel[1]
    conv += 8 * hw * ek2 * channels * config.extractor_channels
    hh, hw_ = config.head_map_shape
    conv += 2 * 8 * hh * hw_ * config.extractor_channels * config.head_channels
    dense = 2 * config.head_features * 3 + 2 * config.head_features * RAW_COVARIANCE_SIZE
    total = conv + attention + dense + elementwise
    return {
        "conv": conv,
        "attention": attention,
        "dense": dense,
        "elementwise_estimate": elementwise,
        "total": total,
    }
