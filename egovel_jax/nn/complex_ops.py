"""Complex-valued network operations on real parameter pairs (docs/design.md §6, paper III-A).

Activations are complex arrays in NHWC layout, `(batch, doppler_bins, angle_bins, channels)`;
every learnable quantity is real (a complex weight is the pair `w_re, w_im`), because a real loss's
gradient with respect to a complex parameter is the conjugate of the descent direction and optax
would step the imaginary part the wrong way.

The functions here hold no state; `egovel_jax.nn.layers` wraps them in Flax NNX modules.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

_CONV_DIMENSIONS = ("NHWC", "HWIO", "NHWC")
PADDING_MODES = ("circular", "zero", "valid")


def to_complex(re: jax.Array, im: jax.Array) -> jax.Array:
    """`re + j im` without implicit dtype promotion."""
    return lax.complex(re, im)


def real_to_complex(x: jax.Array, like: jax.Array) -> jax.Array:
    """A real array cast to the complex dtype of `like` (e.g. a real gate applied to a feature)."""
    return x.astype(like.dtype)


def per_channel(v: jax.Array, ndim: int) -> jax.Array:
    """A (channels,) vector shaped (1, ..., 1, channels) to broadcast against an ndim array."""
    return jnp.reshape(v, (1,) * (ndim - 1) + (v.shape[-1],))


def safe_abs(z: jax.Array, eps: float = 1e-8) -> jax.Array:
    """|z| as `sqrt(re^2 + im^2 + eps)`.

    `jnp.abs` has an undefined (NaN under autodiff) gradient at z = 0, which zero-padded positions
    and dead CReLU outputs hit exactly; the eps keeps the gradient finite and bounded there.
    """
    return jnp.sqrt(jnp.square(z.real) + jnp.square(z.imag) + eps)


def log_compress(z: jax.Array, floor: float, scale: float = 1.0) -> jax.Array:
    """Magnitude compression that keeps the phase: `z -> scale * log(1 + |z| / floor) * z / |z|`.

    The radar cube spans ~60 dB: a few strong reflectors sit next to clutter and the noise floor
    that carry most of the velocity information (the static world's Doppler-angle curve). On a
    linear input the first convolution, and the magnitudes the heads read, are dominated by the
    strong cells; the compression makes every cell over the noise floor count. It is a real,
    positive gain per cell, so the map is equivariant to a global phase rotation and keeps each
    cell's phase (the angle and TDM information) exactly. Below `floor` it is ~linear
    (`z * scale / floor`); the small-|z| branch avoids the 0/0 of `log1p(|z|/f) / |z|` and its NaN
    gradient at exact zeros (zero-padded frames).

    Args:
        z: complex array.
        floor: the magnitude where compression begins (about the noise level of the input).
        scale: output scale.
    """
    m2 = jnp.square(z.real) + jnp.square(z.imag)
    tiny = (1e-6 * floor) ** 2
    big = m2 > tiny
    m = jnp.sqrt(jnp.where(big, m2, jnp.ones_like(m2)))
    gain = jnp.where(big, jnp.log1p(m / floor) / m, jnp.full_like(m2, 1.0 / floor))
    return z * (scale * gain).astype(z.dtype)


def frame_normalise(cube: jax.Array, tiny: float = 1e-30) -> jax.Array:
    """Divide each frame by its RMS magnitude: `S[b] / sqrt(mean_{r,d,a} |S[b, r, d, a]|^2)`.

    cube: (batch, channels, doppler, angle) complex. The RMS of a radar frame is carried by its
    strong returns, which scale exactly with the ADC level and the receiver gain (the noise floor
    does not: below a few LSB the ADC's quantisation sets it), so the result does not depend on
    either; one scale per frame keeps the relative level of the channels (the range falloff).
    Idempotent (a normalised frame passes unchanged). The scale is a statistic of the input,
    not a function to differentiate: its gradient is stopped. All-zero frames (padding) stay
    zero.
    """
    power = jnp.square(cube.real) + jnp.square(cube.imag)
    rms = jnp.sqrt(jnp.mean(power.reshape(cube.shape[0], -1), axis=-1))
    rms = jax.lax.stop_gradient(jnp.maximum(rms, jnp.asarray(tiny, rms.dtype)))
    return cube / rms.astype(cube.dtype)[:, None, None, None]


def crelu(z: jax.Array) -> jax.Array:
    """CReLU (Trabelsi et al. 2018): `ReLU(re z) + j ReLU(im z)`."""
    return to_complex(jax.nn.relu(z.real), jax.nn.relu(z.imag))


def _check_padding(padding) -> tuple[str, str]:
    """Normalise a padding spec to a (doppler_axis, angle_axis) pair of modes."""
    pair = (padding, padding) if isinstance(padding, str) else tuple(padding)
    if len(pair) != 2 or any(p not in PADDING_MODES for p in pair):
        raise ValueError(
            f"padding must be one of {PADDING_MODES} or a pair of them (doppler, angle), "
            f"got {padding!r}"
        )
    return pair  # type: ignore[return-value]


def real_conv2d(
    x: jax.Array,
    w: jax.Array,
    *,
    strides: tuple[int, int] = (1, 1),
    padding: str | tuple[str, str] = ("circular", "zero"),
) -> jax.Array:
    """Real 2-D cross-correlation, NHWC input, HWIO weights, `y = sum_{dy,dx,c} x w`.

    `padding` per spatial axis (a string applies to both): `circular` wraps around (the Doppler
    axis is a DFT output and hence periodic, so a Doppler-aliased return, |v_r| > v_max, sees the
    same neighbourhood as any other); `zero` pads zeros (left to the convolution itself, which is
    faster than padding first); `valid` pads nothing. `circular` and `zero` keep the size
    ("same" output at stride 1) and need odd kernels.
    """
    modes = _check_padding(padding)
    kernel = (w.shape[0], w.shape[1])
    wrap_pads = [(0, 0)] * 4
    conv_pads = []
    for axis, (mode, k) in enumerate(zip(modes, kernel, strict=True)):
        half = k // 2
        if mode != "valid" and k % 2 == 0:
            raise ValueError(f"kernel size must be odd for {mode!r} padding, got {kernel}")
        if mode == "circular":
            wrap_pads[axis + 1] = (half, half)
        conv_pads.append((half, half) if mode == "zero" else (0, 0))
    if any(p != (0, 0) for p in wrap_pads):
        x = jnp.pad(x, wrap_pads, mode="wrap")
    return lax.conv_general_dilated(
        x, w, window_strides=strides, padding=conv_pads, dimension_numbers=_CONV_DIMENSIONS
    )


def complex_conv2d(
    x: jax.Array,
    w_re: jax.Array,
    w_im: jax.Array,
    *,
    strides: tuple[int, int] = (1, 1),
    padding: str | tuple[str, str] = ("circular", "zero"),
) -> jax.Array:
    """Complex 2-D cross-correlation from real weight pairs (paper Sec. III-A, docs/design.md §6).

    `y = (x_r * W_r - x_i * W_i) + j (x_r * W_i + x_i * W_r)`, with `*` the real cross-correlation
    `y[n, h, w, o] = sum_{dy, dx, c} x[n, h*s_h + dy, w*s_w + dx, c] W[dy, dx, c, o]`.

    The four real products are one real convolution on the stacked input `[x_r, x_i]` with the
    block weight `[[W_r, W_i], [-W_i, W_r]]`: one large GEMM is faster than four small ones on CPU
    and GPU alike.

    Args:
        x: (batch, height, width, in_channels) complex.
        w_re, w_im: (kernel_h, kernel_w, in_channels, out_channels) real.
        strides: spatial strides.
        padding: per-axis (doppler, angle) "circular", "zero" or "valid" (see `real_conv2d`).

    Returns:
        (batch, height', width', out_channels) complex, same precision as `x`.
    """
    if w_re.shape != w_im.shape:
        raise ValueError(f"w_re {w_re.shape} and w_im {w_im.shape} must have the same shape")
    if x.shape[-1] != w_re.shape[2]:
        raise ValueError(f"input has {x.shape[-1]} channels but the kernel expects {w_re.shape[2]}")
    out_channels = w_re.shape[3]
    x_stacked = jnp.concatenate([x.real, x.imag], axis=-1)
    w_from_re = jnp.concatenate([w_re, w_im], axis=-1)  # rows fed by x_r
    w_from_im = jnp.concatenate([-w_im, w_re], axis=-1)  # rows fed by x_i
    w_block = jnp.concatenate([w_from_re, w_from_im], axis=2).astype(x_stacked.dtype)
    y = real_conv2d(x_stacked, w_block, strides=strides, padding=padding)
    return to_complex(y[..., :out_channels], y[..., out_channels:])


# --- complex batch normalisation (Trabelsi et al. 2018, Sec. 3.5) ---------------------------


class ComplexMoments(NamedTuple):
    """Per-channel first and second moments of a complex feature, as real numbers.

    The 2x2 covariance of (re, im) is `[[cov_rr, cov_ri], [cov_ri, cov_ii]]`.
    """

    mean_re: jax.Array  # (channels,)
    mean_im: jax.Array
    cov_rr: jax.Array
    cov_ri: jax.Array
    cov_ii: jax.Array


def complex_moments(x: jax.Array, sample_weight: jax.Array | None = None) -> ComplexMoments:
    """Per-channel mean and 2x2 (re, im) covariance over batch and spatial axes.

    `mu = sum_n w_n sum_hw x / (sum_n w_n * H * W)`, `V = E_w[(x - mu)(x - mu)^T]` (biased), where
    the (batch,) weights let padded samples of a short final batch drop out of the statistics.
    """
    if sample_weight is None:
        sample_weight = jnp.ones((x.shape[0],), dtype=x.real.dtype)
    w = sample_weight.astype(x.real.dtype)[:, None, None, None]
    spatial = x.shape[1] * x.shape[2]
    count = jnp.sum(sample_weight).astype(x.real.dtype) * spatial
    axes = (0, 1, 2)
    mean_re = jnp.sum(w * x.real, axis=axes) / count
    mean_im = jnp.sum(w * x.imag, axis=axes) / count
    c_re = x.real - per_channel(mean_re, x.ndim)
    c_im = x.imag - per_channel(mean_im, x.ndim)
    cov_rr = jnp.sum(w * c_re * c_re, axis=axes) / count
    cov_ri = jnp.sum(w * c_re * c_im, axis=axes) / count
    cov_ii = jnp.sum(w * c_im * c_im, axis=axes) / count
    return ComplexMoments(mean_re, mean_im, cov_rr, cov_ri, cov_ii)


def complex_whiten(x: jax.Array, moments: ComplexMoments, eps: float = 1e-5) -> jax.Array:
    """`x_hat = V^{-1/2} (x - mu)` per channel, the 2x2 whitening of Trabelsi et al. (2018).

    With `V = [[a, b], [b, c]] + eps I`, `s = sqrt(det V)`, `t = sqrt(a + c + 2 s)`:
    `V^{-1/2} = [[c + s, -b], [-b, a + s]] / (s t)` (closed form of the inverse square root of an
    SPD 2x2 matrix). The result has zero mean and identity (re, im) covariance per channel.
    """
    a = moments.cov_rr + eps
    c = moments.cov_ii + eps
    b = moments.cov_ri
    s = jnp.sqrt(a * c - b * b)
    t = jnp.sqrt(a + c + 2.0 * s)
    inv_st = 1.0 / (s * t)
    w_rr = per_channel((c + s) * inv_st, x.ndim)
    w_ii = per_channel((a + s) * inv_st, x.ndim)
    w_ri = per_channel(-b * inv_st, x.ndim)
    c_re = x.real - per_channel(moments.mean_re, x.ndim)
    c_im = x.imag - per_channel(moments.mean_im, x.ndim)
    return to_complex(w_rr * c_re + w_ri * c_im, w_ri * c_re + w_ii * c_im)


class ComplexAffine(NamedTuple):
    """The 2x2 symmetric scale `[[gamma_rr, gamma_ri], [gamma_ri, gamma_ii]]` and complex shift."""

    gamma_rr: jax.Array  # (channels,)
    gamma_ri: jax.Array
    gamma_ii: jax.Array
    beta_re: jax.Array
    beta_im: jax.Array


def complex_affine(x_hat: jax.Array, affine: ComplexAffine) -> jax.Array:
    """`y = Gamma x_hat + beta` on the (re, im) pair of every element."""
    g_rr, g_ri, g_ii, b_re, b_im = (per_channel(v, x_hat.ndim) for v in affine)
    re = g_rr * x_hat.real + g_ri * x_hat.imag + b_re
    im = g_ri * x_hat.real + g_ii * x_hat.imag + b_im
    return to_complex(re, im)


def update_moments(
    running: ComplexMoments, batch: ComplexMoments, momentum: float
) -> ComplexMoments:
    """Exponential moving average `r <- m r + (1 - m) b`, field by field (all five moments)."""
    return ComplexMoments(
        *(momentum * r + (1.0 - momentum) * b for r, b in zip(running, batch, strict=True))
    )


def complex_batch_norm(
    x: jax.Array,
    affine: ComplexAffine,
    running: ComplexMoments,
    *,
    train: bool,
    momentum: float = 0.9,
    eps: float = 1e-5,
    sample_weight: jax.Array | None = None,
) -> tuple[jax.Array, ComplexMoments]:
    """Complex batch norm: whitening then 2x2 affine (docs/design.md §6, Trabelsi et al. 2018).

    Training mode whitens with the batch statistics and returns the updated running statistics
    (the real/imag covariance is tracked in full, unlike a real BatchNorm applied to a complex
    array); eval mode whitens with the running statistics and returns them unchanged.

    Returns:
        (y, new_running_moments).
    """
    if train:
        moments = complex_moments(x, sample_weight)
        new_running = update_moments(running, moments, momentum)
    else:
        moments = running
        new_running = running
    return complex_affine(complex_whiten(x, moments, eps), affine), new_running


# --- attention ------------------------------------------------------------------------------


class ChannelAttentionParams(NamedTuple):
    """Shared two-layer MLP of the channel gate: channels -> hidden -> channels."""

    w1: jax.Array  # (channels, hidden)
    b1: jax.Array  # (hidden,)
    w2: jax.Array  # (hidden, channels)
    b2: jax.Array  # (channels,)


def channel_attention(x: jax.Array, p: ChannelAttentionParams, eps: float = 1e-8) -> jax.Array:
    """Complex channel attention: gate each channel by a real weight from pooled magnitudes.

    `g = sigmoid(MLP(avg_hw |x|) + MLP(max_hw |x|))` (CBAM-style, on magnitudes so the gate is
    invariant to the phase of the input), `y = g[c] x[..., c]`. A real gate keeps every element's
    phase, so the layer commutes with a global phase rotation.
    """
    magnitude = safe_abs(x, eps)
    pooled_avg = jnp.mean(magnitude, axis=(1, 2))
    pooled_max = jnp.max(magnitude, axis=(1, 2))

    def mlp(v):
        hidden = jax.nn.relu(v @ p.w1 + per_channel(p.b1, v.ndim))
        return hidden @ p.w2 + per_channel(p.b2, v.ndim)

    gate = jax.nn.sigmoid(mlp(pooled_avg) + mlp(pooled_max))
    return x * real_to_complex(gate[:, None, None, :], x)


class SpatialAttentionParams(NamedTuple):
    """Real conv from the 2 pooled maps (mean, max over channels) to 1 gate map."""

    w: jax.Array  # (kernel_h, kernel_w, 2, 1)
    b: jax.Array  # (1,)


def spatial_attention(
    x: jax.Array,
    p: SpatialAttentionParams,
    *,
    padding: str | tuple[str, str] = ("circular", "zero"),
    eps: float = 1e-8,
) -> jax.Array:
    """Complex spatial attention: gate each (Doppler, angle) position by a real weight.

    `g = sigmoid(conv([mean_c |x|, max_c |x|]))`, `y = g[h, w] x[h, w, :]`; like the channel gate
    it is phase invariant and commutes with circular shifts along circularly padded axes.
    """
    magnitude = safe_abs(x, eps)
    pooled = jnp.stack([jnp.mean(magnitude, axis=-1), jnp.max(magnitude, axis=-1)], axis=-1)
    gate = jax.nn.sigmoid(real_conv2d(pooled, p.w, padding=padding) + per_channel(p.b, 4))
    return x * real_to_complex(gate, x)
