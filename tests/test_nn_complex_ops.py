"""Complex layers (docs/design.md §6): conv vs complex numpy, batch-norm statistics, symmetry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from egovel_jax.nn import complex_ops as cops
from egovel_jax.nn.layers import ComplexBatchNorm


def crandn(rng, shape, dtype=np.complex64):
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)


def conv_reference(x, w, *, padding, strides=(1, 1)):
    """Direct complex sum y[n,h,w,o] = sum_{dy,dx,c} xpad[n, h s + dy, w s + dx, c] W[dy,dx,c,o]."""
    kh, kw = w.shape[:2]
    pads = [(0, 0), (kh // 2, kh // 2), (kw // 2, kw // 2), (0, 0)]
    modes = (padding, padding) if isinstance(padding, str) else padding
    xp = x.astype(np.complex128)
    for axis, mode in zip((1, 2), modes, strict=True):
        if mode == "valid":
            continue
        width = [(0, 0)] * 4
        width[axis] = pads[axis]
        xp = np.pad(xp, width, mode="wrap" if mode == "circular" else "constant")
    out_h = (xp.shape[1] - kh) // strides[0] + 1
    out_w = (xp.shape[2] - kw) // strides[1] + 1
    y = np.zeros((x.shape[0], out_h, out_w, w.shape[3]), np.complex128)
    for h in range(out_h):
        for v in range(out_w):
            patch = xp[
                :, h * strides[0] : h * strides[0] + kh, v * strides[1] : v * strides[1] + kw
            ]
            y[:, h, v] = np.einsum("nijc,ijco->no", patch, w)
    return y


@pytest.mark.parametrize(
    "padding,strides,kernel",
    [
        ("zero", (1, 1), (3, 3)),
        ("circular", (1, 1), (3, 5)),
        (("circular", "zero"), (1, 1), (3, 3)),
        ("valid", (2, 3), (1, 1)),
    ],
)
def test_complex_conv_matches_direct_complex_sum(rng, padding, strides, kernel):
    x = crandn(rng, (2, 6, 7, 3))
    w_re = rng.standard_normal(kernel + (3, 4)).astype(np.float32)
    w_im = rng.standard_normal(kernel + (3, 4)).astype(np.float32)
    y = cops.complex_conv2d(
        jnp.asarray(x), jnp.asarray(w_re), jnp.asarray(w_im), strides=strides, padding=padding
    )
    ref = conv_reference(x, w_re + 1j * w_im, padding=padding, strides=strides)
    assert y.dtype == jnp.complex64 and y.shape == ref.shape
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-4, atol=1e-4)


def test_complex_conv_1d_equals_np_convolve(rng):
    """A 1 x k single-channel conv is np.convolve with the flipped kernel ('same', zero pad)."""
    x = crandn(rng, (1, 1, 11, 1))
    w = crandn(rng, (1, 5, 1, 1))
    y = cops.complex_conv2d(
        jnp.asarray(x),
        jnp.asarray(w.real.astype(np.float32)),
        jnp.asarray(w.imag.astype(np.float32)),
        padding="zero",
    )
    ref = np.convolve(x[0, 0, :, 0], w[0, ::-1, 0, 0], mode="same")
    np.testing.assert_allclose(np.asarray(y)[0, 0, :, 0], ref, rtol=1e-5, atol=1e-5)


def test_complex_conv_is_complex_linear(rng):
    """conv(a x + b z) = a conv(x) + b conv(z) for complex a, b (no bias, C-linear)."""
    x, z = crandn(rng, (2, 5, 6, 3)), crandn(rng, (2, 5, 6, 3))
    w_re = jnp.asarray(rng.standard_normal((3, 3, 3, 2)).astype(np.float32))
    w_im = jnp.asarray(rng.standard_normal((3, 3, 3, 2)).astype(np.float32))
    a, b = np.complex64(0.3 - 1.2j), np.complex64(np.exp(1j * 2.1))

    def conv(v):
        return np.asarray(cops.complex_conv2d(jnp.asarray(v), w_re, w_im))

    np.testing.assert_allclose(conv(a * x + b * z), a * conv(x) + b * conv(z), atol=2e-4)


def test_complex_conv_translation_equivariance(rng):
    """Circular axes: exact equivariance to rolls; zero-padded axes: away from the border."""
    x = crandn(rng, (1, 8, 10, 2))
    w_re = jnp.asarray(rng.standard_normal((3, 3, 2, 2)).astype(np.float32))
    w_im = jnp.asarray(rng.standard_normal((3, 3, 2, 2)).astype(np.float32))

    def conv(v):
        return np.asarray(cops.complex_conv2d(jnp.asarray(v), w_re, w_im))

    # Doppler axis circular (default): rolling the input rolls the output, everywhere.
    np.testing.assert_allclose(conv(np.roll(x, 3, axis=1)), np.roll(conv(x), 3, axis=1), atol=1e-5)
    # Angle axis zero-padded: a shift by 2 agrees on the interior columns only.
    shifted = np.roll(x, 2, axis=2)
    np.testing.assert_allclose(conv(shifted)[:, :, 3:-1], conv(x)[:, :, 1:-3], atol=1e-5)
    assert not np.allclose(conv(shifted)[:, :, :1], np.roll(conv(x), 2, axis=2)[:, :, :1])


def test_conv_rejects_bad_shapes():
    x = jnp.zeros((1, 4, 4, 3), jnp.complex64)
    with pytest.raises(ValueError, match="channels"):
        cops.complex_conv2d(x, jnp.zeros((3, 3, 2, 1)), jnp.zeros((3, 3, 2, 1)))
    with pytest.raises(ValueError, match="padding"):
        cops.complex_conv2d(x, jnp.zeros((3, 3, 3, 1)), jnp.zeros((3, 3, 3, 1)), padding="same")
    with pytest.raises(ValueError, match="odd"):
        cops.complex_conv2d(x, jnp.zeros((2, 2, 3, 1)), jnp.zeros((2, 2, 3, 1)))


def test_crelu_definition_and_positive_homogeneity(rng):
    z = crandn(rng, (100,))
    y = np.asarray(cops.crelu(jnp.asarray(z)))
    np.testing.assert_array_equal(y, np.maximum(z.real, 0) + 1j * np.maximum(z.imag, 0))
    # CReLU commutes with positive real scaling (it is not equivariant to a phase rotation).
    np.testing.assert_allclose(np.asarray(cops.crelu(jnp.asarray(2.5 * z))), 2.5 * y, rtol=1e-6)


def test_safe_abs_value_and_finite_gradient_at_zero():
    z = jnp.asarray(np.array([0.0, 3 + 4j], np.complex64))
    np.testing.assert_allclose(np.asarray(cops.safe_abs(z)), [1e-4, 5.0], rtol=1e-3)
    grad = jax.grad(lambda re: cops.safe_abs(jax.lax.complex(re, jnp.zeros_like(re))).sum())(
        jnp.zeros(3)
    )
    assert np.all(np.isfinite(np.asarray(grad)))


def test_log_compress_matches_numpy_keeps_phase_and_has_finite_gradients(rng, x64):
    floor, scale = 1e-2, 0.5
    z = crandn(rng, (200,), np.complex128) * np.logspace(-6, 1, 200)
    z[:3] = 0.0  # exact zeros: zero-padded frames
    want = scale * np.log1p(np.abs(z) / floor) * np.exp(1j * np.angle(z))
    got = np.asarray(cops.log_compress(jnp.asarray(z), floor, scale))
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    nonzero = np.abs(z) > 0
    np.testing.assert_allclose(np.angle(got[nonzero]), np.angle(z[nonzero]), atol=1e-9)
    # A global phase rotation commutes with the compression (a real gain per cell).
    rot = np.exp(0.7j)
    np.testing.assert_allclose(
        np.asarray(cops.log_compress(jnp.asarray(rot * z), floor, scale)), rot * got, atol=1e-12
    )

    def loss(re, im):
        return jnp.sum(jnp.abs(cops.log_compress(jax.lax.complex(re, im), floor, scale)) ** 2)

    re, im = jnp.asarray(z.real), jnp.asarray(z.imag)
    g_re, g_im = jax.grad(loss, argnums=(0, 1))(re, im)
    assert np.all(np.isfinite(np.asarray(g_re))) and np.all(np.isfinite(np.asarray(g_im)))
    # Away from zero the gradient is the analytic one: d/dm (s log1p(m/f))^2 along z/|z|.
    m = np.abs(z[nonzero])
    dm = 2 * scale**2 * np.log1p(m / floor) / (floor + m)
    np.testing.assert_allclose(np.asarray(g_re)[nonzero], dm * z.real[nonzero] / m, rtol=1e-6)
    check_grads(
        lambda r, i: cops.log_compress(jax.lax.complex(r, i), floor, scale).real,
        (re[100:110], im[100:110]), order=1, modes=("rev",), eps=1e-7,
    )  # fmt: skip


# --- complex batch norm ---------------------------------------------------------------------


def correlated_features(rng, shape=(16, 5, 6, 3)):
    """Complex features with a non-zero mean and correlated, unequal re/im variances."""
    base = rng.standard_normal(shape + (2,))
    mix = np.array([[2.0, 0.0], [1.5, 0.4]])
    re_im = base @ mix.T + np.array([3.0, -1.0])
    return (re_im[..., 0] + 1j * re_im[..., 1]).astype(np.complex64)


def moments_np(y, weight=None):
    if weight is not None:
        y = y[weight > 0]
    flat = y.reshape(-1, y.shape[-1])
    mean = flat.mean(axis=0)
    centred = flat - mean
    cov = np.stack(
        [
            np.mean(centred.real**2, 0),
            np.mean(centred.real * centred.imag, 0),
            np.mean(centred.imag**2, 0),
        ],
        axis=-1,
    )
    return mean, cov


def test_whitening_gives_zero_mean_identity_covariance(rng):
    x = jnp.asarray(correlated_features(rng))
    x_hat = np.asarray(cops.complex_whiten(x, cops.complex_moments(x), eps=0.0))
    mean, cov = moments_np(x_hat.astype(np.complex128))
    np.testing.assert_allclose(mean, 0, atol=1e-5)
    np.testing.assert_allclose(cov, np.tile([1.0, 0.0, 1.0], (3, 1)), atol=1e-4)


def test_batch_norm_training_output_statistics(rng):
    """Train mode: per-channel zero mean and covariance Gamma Gamma^T (I with Gamma = I)."""
    x = jnp.asarray(correlated_features(rng))
    bn = ComplexBatchNorm(3, eps=0.0)
    y = np.asarray(bn(x, train=True)).astype(np.complex128)
    mean, cov = moments_np(y)
    np.testing.assert_allclose(mean, 0, atol=1e-5)
    np.testing.assert_allclose(cov, np.tile([0.5, 0.0, 0.5], (3, 1)), atol=1e-4)  # I/sqrt2 init
    bn.gamma_rr[...] = jnp.ones(3)
    bn.gamma_ii[...] = jnp.ones(3)
    y = np.asarray(bn(x, train=True)).astype(np.complex128)
    mean, cov = moments_np(y)
    np.testing.assert_allclose(mean, 0, atol=1e-5)
    np.testing.assert_allclose(cov, np.tile([1.0, 0.0, 1.0], (3, 1)), atol=1e-4)


def test_batch_norm_running_statistics_and_eval_mode(rng):
    x = correlated_features(rng)
    bn = ComplexBatchNorm(3, momentum=0.75, eps=1e-5)
    bn(jnp.asarray(x), train=True)
    mean, cov = moments_np(x.astype(np.complex128))
    # One update from (0, I): r = 0.75 r0 + 0.25 batch, for all five moments (incl. cov_ri).
    np.testing.assert_allclose(np.asarray(bn.mean_re[...]), 0.25 * mean.real, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(bn.mean_im[...]), 0.25 * mean.imag, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(bn.cov_rr[...]), 0.75 + 0.25 * cov[:, 0], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(bn.cov_ri[...]), 0.25 * cov[:, 1], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(bn.cov_ii[...]), 0.75 + 0.25 * cov[:, 2], rtol=1e-4)
    running = [np.asarray(v[...]) for v in (bn.mean_re, bn.cov_rr)]

    # Eval mode: the affine map given by the running statistics, independent of the batch, and
    # it leaves the running statistics alone.
    z = correlated_features(np.random.default_rng(1), (2, 5, 6, 3))
    y = np.asarray(bn(jnp.asarray(z), train=False))
    m_re, m_im, c_rr, c_ri, c_ii = (
        np.asarray(v[...], np.float64)
        for v in (bn.mean_re, bn.mean_im, bn.cov_rr, bn.cov_ri, bn.cov_ii)
    )
    ref = np.empty(z.shape, np.complex128)
    for c in range(3):
        v = np.array([[c_rr[c], c_ri[c]], [c_ri[c], c_ii[c]]]) + 1e-5 * np.eye(2)
        evals, evecs = np.linalg.eigh(v)
        inv_sqrt = evecs @ np.diag(evals**-0.5) @ evecs.T
        centred = np.stack([z[..., c].real - m_re[c], z[..., c].imag - m_im[c]], axis=-1)
        white = centred @ (inv_sqrt.T / np.sqrt(2))  # Gamma = I / sqrt 2, beta = 0
        ref[..., c] = white[..., 0] + 1j * white[..., 1]
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(bn.mean_re[...]), running[0])
    np.testing.assert_array_equal(np.asarray(bn.cov_rr[...]), running[1])
    y_single = np.asarray(bn(jnp.asarray(z[:1]), train=False))
    np.testing.assert_allclose(y_single, y[:1], rtol=1e-5, atol=1e-6)


def test_batch_norm_ignores_zero_weight_padding(rng):
    x = correlated_features(rng, (6, 4, 5, 2))
    padded = np.concatenate([x, np.zeros((3,) + x.shape[1:], np.complex64)])
    weight = np.array([1.0] * 6 + [0.0] * 3, np.float32)
    m_full = cops.complex_moments(jnp.asarray(x))
    m_pad = cops.complex_moments(jnp.asarray(padded), jnp.asarray(weight))
    for a, b in zip(m_full, m_pad, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_batch_norm_invariances(rng):
    """Train-mode whitening is invariant to a positive scale and a per-channel complex offset,
    and commutes with a global phase rotation (V -> R V R^T, so V^-1/2 -> R V^-1/2 R^T)."""
    x = correlated_features(rng)
    offset = np.array([1 - 2j, 0.5j, -3.0], np.complex64)

    def whiten(v):
        v = jnp.asarray(v)
        return np.asarray(cops.complex_whiten(v, cops.complex_moments(v), eps=0.0))

    ref = whiten(x)
    np.testing.assert_allclose(whiten(3.0 * x + offset), ref, atol=2e-4)
    phase = np.complex64(np.exp(0.7j))
    np.testing.assert_allclose(whiten(phase * x), phase * ref, atol=2e-4)
    perm = rng.permutation(x.shape[0])
    np.testing.assert_allclose(whiten(x[perm]), ref[perm], atol=1e-4)


# --- attention ------------------------------------------------------------------------------


def attention_params(rng, channels=4, hidden=2, kernel=(3, 5)):
    ca = cops.ChannelAttentionParams(
        jnp.asarray(rng.standard_normal((channels, hidden)).astype(np.float32)),
        jnp.asarray(rng.standard_normal(hidden).astype(np.float32)),
        jnp.asarray(rng.standard_normal((hidden, channels)).astype(np.float32)),
        jnp.asarray(rng.standard_normal(channels).astype(np.float32)),
    )
    sa = cops.SpatialAttentionParams(
        jnp.asarray(0.2 * rng.standard_normal(kernel + (2, 1)).astype(np.float32)),
        jnp.asarray(rng.standard_normal(1).astype(np.float32)),
    )
    return ca, sa


def test_attention_gates_match_numpy_and_keep_phase(rng):
    ca, sa = attention_params(rng)
    x = crandn(rng, (2, 6, 8, 4))
    y = np.asarray(cops.channel_attention(jnp.asarray(x), ca))
    mag = np.sqrt(np.abs(x) ** 2 + 1e-8)
    w1, b1, w2, b2 = (np.asarray(p, np.float64) for p in ca)

    def mlp(v):
        return np.maximum(v @ w1 + b1, 0) @ w2 + b2

    gate = 1 / (1 + np.exp(-(mlp(mag.mean(axis=(1, 2))) + mlp(mag.max(axis=(1, 2))))))
    np.testing.assert_allclose(y, x * gate[:, None, None, :], rtol=1e-5, atol=1e-6)
    # Real gates in (0, 1): the phase of every element is kept.
    np.testing.assert_allclose(np.angle(y), np.angle(x), atol=1e-5)
    ys = np.asarray(cops.spatial_attention(jnp.asarray(x), sa))
    ratio = ys / x
    np.testing.assert_allclose(ratio.imag, 0, atol=1e-5)
    assert np.all((ratio.real > 0) & (ratio.real <= 1))
    # One gate per (Doppler, angle) position, shared by the channels.
    np.testing.assert_allclose(
        ratio.real, np.broadcast_to(ratio.real[..., :1], ratio.shape), rtol=1e-5
    )


def test_attention_equivariances(rng):
    """Both gates depend on magnitudes only: a global phase passes through; the spatial gate
    commutes with a circular Doppler roll; the channel gate with any spatial permutation."""
    ca, sa = attention_params(rng)
    x = crandn(rng, (2, 6, 8, 4))
    phase = np.complex64(np.exp(-1.3j))
    for f in (
        lambda v: cops.channel_attention(jnp.asarray(v), ca),
        lambda v: cops.spatial_attention(jnp.asarray(v), sa),
    ):
        np.testing.assert_allclose(np.asarray(f(phase * x)), phase * np.asarray(f(x)), atol=1e-5)
    sa_x = np.asarray(cops.spatial_attention(jnp.asarray(x), sa))
    sa_rolled = np.asarray(cops.spatial_attention(jnp.asarray(np.roll(x, 2, axis=1)), sa))
    np.testing.assert_allclose(sa_rolled, np.roll(sa_x, 2, axis=1), atol=1e-5)
    perm = rng.permutation(6 * 8)
    xp = x.reshape(2, 48, 4)[:, perm].reshape(x.shape)
    ca_x = np.asarray(cops.channel_attention(jnp.asarray(x), ca)).reshape(2, 48, 4)[:, perm]
    np.testing.assert_allclose(
        np.asarray(cops.channel_attention(jnp.asarray(xp), ca)), ca_x.reshape(x.shape), atol=1e-5
    )
