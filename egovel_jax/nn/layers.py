"""Flax NNX modules around the pure complex operations (docs/design.md §6, paper Sec. III-A).

Every module holds real `nnx.Param`s (complex weights as `(w_re, w_im)` pairs) and, for batch
norm, real `nnx.BatchStat`s; the arithmetic lives in `complex_ops`. Activations are complex NHWC:
(batch, doppler_bins, angle_bins, channels).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from . import complex_ops as cops


class ParamInit:
    """Deterministic initial values: parameter k of a model built from `seed` is drawn from
    numpy's PCG64 seeded with (seed, k).

    Why not `nnx.Rngs`/`jax.random`: threefry compiles one XLA program per parameter shape,
    which costs seconds on a CPU for a model with dozens of shapes (and more under jit), while a
    numpy draw of the paper model's ~1e6 weights takes milliseconds. Works under `nnx.eval_shape`.
    """

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._count = 0

    def normal(self, shape, std: float, dtype) -> jax.Array:
        rng = np.random.default_rng([self.seed, self._count])
        self._count += 1
        return jnp.asarray((std * rng.standard_normal(shape)).astype(np.dtype(dtype)))


class ComplexConv(nnx.Module):
    """Complex 2-D convolution without bias, from real weight pairs.

    Initialisation: real and imaginary parts i.i.d. N(0, 1/fan_in), so E|W|^2 = 2/fan_in, the
    complex He initialisation (Trabelsi et al. 2018) suited to the CReLU that follows. No bias:
    batch norm follows the block convs, and a bias would break the linearity (and the global
    phase equivariance) of the extractor's last conv and of the head convs.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: tuple[int, int],
        *,
        strides: tuple[int, int] = (1, 1),
        padding: str | tuple[str, str] = ("circular", "zero"),
        init: ParamInit,
        param_dtype=jnp.float32,
    ):
        shape = (kernel_size[0], kernel_size[1], in_channels, out_channels)
        std = 1.0 / (in_channels * kernel_size[0] * kernel_size[1]) ** 0.5
        self.w_re = nnx.Param(init.normal(shape, std, param_dtype))
        self.w_im = nnx.Param(init.normal(shape, std, param_dtype))
        self.strides = tuple(strides)
        self.padding = padding

    def __call__(self, x: jax.Array) -> jax.Array:
        return cops.complex_conv2d(
            x, self.w_re[...], self.w_im[...], strides=self.strides, padding=self.padding
        )


class ComplexBatchNorm(nnx.Module):
    """Complex batch norm: per-channel 2x2 whitening, then 2x2 affine (Trabelsi et al. 2018).

    Parameters: the symmetric scale (gamma_rr, gamma_ri, gamma_ii), initialised to I/sqrt(2) so
    a whitened unit-variance output has E|y|^2 = 1, and the complex shift beta = 0. Running
    statistics: the complex mean and the full 2x2 (re, im) covariance, initialised to 0 and I.
    """

    def __init__(
        self,
        channels: int,
        *,
        momentum: float = 0.9,
        eps: float = 1e-5,
        param_dtype=jnp.float32,
    ):
        def full(v):
            return jnp.full((channels,), v, dtype=param_dtype)

        self.gamma_rr = nnx.Param(full(2.0**-0.5))
        self.gamma_ri = nnx.Param(full(0.0))
        self.gamma_ii = nnx.Param(full(2.0**-0.5))
        self.beta_re = nnx.Param(full(0.0))
        self.beta_im = nnx.Param(full(0.0))
        self.mean_re = nnx.BatchStat(full(0.0))
        self.mean_im = nnx.BatchStat(full(0.0))
        self.cov_rr = nnx.BatchStat(full(1.0))
        self.cov_ri = nnx.BatchStat(full(0.0))
        self.cov_ii = nnx.BatchStat(full(1.0))
        self.momentum = momentum
        self.eps = eps

    @property
    def affine(self) -> cops.ComplexAffine:
        return cops.ComplexAffine(
            self.gamma_rr[...], self.gamma_ri[...], self.gamma_ii[...],
            self.beta_re[...], self.beta_im[...],
        )  # fmt: skip

    @property
    def running(self) -> cops.ComplexMoments:
        return cops.ComplexMoments(
            self.mean_re[...], self.mean_im[...],
            self.cov_rr[...], self.cov_ri[...], self.cov_ii[...],
        )  # fmt: skip

    def __call__(
        self, x: jax.Array, *, train: bool, sample_weight: jax.Array | None = None
    ) -> jax.Array:
        y, new = cops.complex_batch_norm(
            x,
            self.affine,
            self.running,
            train=train,
            momentum=self.momentum,
            eps=self.eps,
            sample_weight=sample_weight,
        )
        if train:
            self.mean_re[...] = new.mean_re
            self.mean_im[...] = new.mean_im
            self.cov_rr[...] = new.cov_rr
            self.cov_ri[...] = new.cov_ri
            self.cov_ii[...] = new.cov_ii
        return y


class ChannelAttention(nnx.Module):
    """Complex channel attention: real per-channel gate from pooled magnitudes (shared MLP)."""

    def __init__(self, channels: int, *, reduction: int, init: ParamInit, param_dtype=jnp.float32):
        hidden = max(1, channels // reduction)
        self.w1 = nnx.Param(init.normal((channels, hidden), channels**-0.5, param_dtype))
        self.b1 = nnx.Param(jnp.zeros((hidden,), param_dtype))
        self.w2 = nnx.Param(init.normal((hidden, channels), hidden**-0.5, param_dtype))
        self.b2 = nnx.Param(jnp.zeros((channels,), param_dtype))

    def __call__(self, x: jax.Array) -> jax.Array:
        p = cops.ChannelAttentionParams(self.w1[...], self.b1[...], self.w2[...], self.b2[...])
        return cops.channel_attention(x, p)


class SpatialAttention(nnx.Module):
    """Complex spatial attention: real gate per (Doppler, angle) position from pooled magnitudes."""

    def __init__(
        self,
        *,
        kernel_size: tuple[int, int] = (7, 7),
        padding: str | tuple[str, str] = ("circular", "zero"),
        init: ParamInit,
        param_dtype=jnp.float32,
    ):
        shape = (kernel_size[0], kernel_size[1], 2, 1)
        std = (2 * kernel_size[0] * kernel_size[1]) ** -0.5
        self.w = nnx.Param(init.normal(shape, std, param_dtype))
        self.b = nnx.Param(jnp.zeros((1,), param_dtype))
        self.padding = padding

    def __call__(self, x: jax.Array) -> jax.Array:
        p = cops.SpatialAttentionParams(self.w[...], self.b[...])
        return cops.spatial_attention(x, p, padding=self.padding)


class ComplexResidualBlock(nnx.Module):
    """Complex Residual Block (paper Sec. III-A, docs/design.md §6).

    F1 = CReLU(CBN(CConv(S))); F2 = CBN(CConv(F1)); F3 = SA(CA(F2)); out = concat(S, F3), so the
    block adds `channels` complex channels to its input.
    """

    def __init__(
        self,
        in_channels: int,
        channels: int,
        *,
        kernel_size: tuple[int, int] = (3, 3),
        padding: str | tuple[str, str] = ("circular", "zero"),
        attention_reduction: int = 4,
        spatial_kernel: tuple[int, int] = (7, 7),
        bn_momentum: float = 0.9,
        bn_eps: float = 1e-5,
        init: ParamInit,
        param_dtype=jnp.float32,
    ):
        kw = dict(init=init, param_dtype=param_dtype)
        bn = dict(momentum=bn_momentum, eps=bn_eps, param_dtype=param_dtype)
        self.conv1 = ComplexConv(in_channels, channels, kernel_size, padding=padding, **kw)
        self.bn1 = ComplexBatchNorm(channels, **bn)
        self.conv2 = ComplexConv(channels, channels, kernel_size, padding=padding, **kw)
        self.bn2 = ComplexBatchNorm(channels, **bn)
        self.channel_attention = ChannelAttention(channels, reduction=attention_reduction, **kw)
        self.spatial_attention = SpatialAttention(kernel_size=spatial_kernel, padding=padding, **kw)

    def __call__(
        self, x: jax.Array, *, train: bool, sample_weight: jax.Array | None = None
    ) -> jax.Array:
        f1 = cops.crelu(self.bn1(self.conv1(x), train=train, sample_weight=sample_weight))
        f2 = self.bn2(self.conv2(f1), train=train, sample_weight=sample_weight)
        f3 = self.spatial_attention(self.channel_attention(f2))
        return jnp.concatenate([x, f3], axis=-1)


class Linear(nnx.Module):
    """Real dense layer `y = x W + b`, LeCun-normal W (times `init_scale`), a constant bias."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        bias_init: float | jax.Array = 0.0,
        init_scale: float = 1.0,
        init: ParamInit,
        param_dtype=jnp.float32,
    ):
        std = init_scale * in_features**-0.5
        self.w = nnx.Param(init.normal((in_features, out_features), std, param_dtype))
        bias = jnp.broadcast_to(jnp.asarray(bias_init, param_dtype), (out_features,))
        self.b = nnx.Param(jnp.array(bias))

    def __call__(self, x: jax.Array) -> jax.Array:
        return x @ self.w[...] + cops.per_channel(self.b[...], x.ndim)
