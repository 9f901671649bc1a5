"""Complex Residual Block and CV-RDCNet (docs/design.md §6): gradients, structure, equivariance."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.test_util import check_grads

from egovel_jax.nn import CPU, PAPER, CVRDCNet, ModelConfig, analytic_flops, count_parameters
from egovel_jax.nn.layers import ComplexResidualBlock, ParamInit

TINY = ModelConfig(
    name="tiny", range_bins=4, doppler_bins=8, angle_bins=8, block_channels=3,
    extractor_channels=4, head_channels=2, spatial_kernel=(3, 3), dropout_rate=0.25,
)  # fmt: skip


def crandn(rng, shape, dtype=np.complex64):
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)


def test_crb_check_grads(rng, x64):
    """Gradients of one CRB (train-mode batch norm) w.r.t. its parameters and its input."""
    block = ComplexResidualBlock(
        3, 2, spatial_kernel=(3, 3), attention_reduction=2, init=ParamInit(0),
        param_dtype=jnp.float64,
    )  # fmt: skip
    graphdef, params, stats = nnx.split(block, nnx.Param, nnx.BatchStat)
    params, stats = nnx.to_pure_dict(params), nnx.to_pure_dict(stats)
    x = crandn(rng, (2, 4, 5, 3), np.complex128)

    def f(params, x_re, x_im):
        y = nnx.merge(graphdef, params, stats)(jax.lax.complex(x_re, x_im), train=True)
        return y.real, y.imag

    args = (params, jnp.asarray(x.real), jnp.asarray(x.imag))
    assert jax.tree.leaves(params)[0].dtype == jnp.float64
    check_grads(jax.jit(f), args, order=1, modes=("rev",), eps=1e-6, atol=1e-4, rtol=1e-4)


def test_crb_concatenates_its_input():
    block = ComplexResidualBlock(3, 5, init=ParamInit(0))
    x = jnp.asarray(crandn(np.random.default_rng(1), (2, 4, 6, 3)))
    graphdef, state = nnx.split(block)
    y = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x, train=True))(state, x)
    assert y.shape == (2, 4, 6, 8) and y.dtype == jnp.complex64
    np.testing.assert_array_equal(np.asarray(y[..., :3]), np.asarray(x))


@pytest.fixture(scope="module")
def tiny_model():
    return CVRDCNet(TINY, seed=0)


def test_model_outputs_flops_and_input_checks(tiny_model, rng):
    cube = jnp.asarray(crandn(rng, (3, 4, 8, 8)))
    graphdef, state = nnx.split(tiny_model)
    compiled = (
        jax.jit(lambda s, x: nnx.merge(graphdef, s)(x, train=False)).lower(state, cube).compile()
    )
    mean, chol = compiled(state, cube)
    assert mean.shape == (3, 3) and chol.shape == (3, 3, 3)
    assert np.all(np.diagonal(np.asarray(chol), axis1=1, axis2=2) > 0)
    # The analytic count of the convolutions agrees with XLA's, which also counts elementwise
    # work (bounded by the estimate listed beside it).
    xla_flops = compiled.cost_analysis()["flops"] / 3
    ours = analytic_flops(TINY)
    upper = ours["conv"] + ours["dense"] + 4 * ours["elementwise_estimate"] + 5 * ours["attention"]
    assert ours["conv"] < xla_flops < upper
    with pytest.raises(ValueError, match=r"\(B, 4, 8, 8\)"):
        tiny_model(jnp.zeros((3, 4, 8, 9), jnp.complex64), train=False)
    with pytest.raises(ValueError, match="complex"):
        tiny_model(jnp.zeros((3, 4, 8, 8), jnp.float32), train=False)
    with pytest.raises(ValueError, match="dropout_key"):
        tiny_model(cube, train=True)


def test_dropout_only_in_training(tiny_model, rng):
    cube = jnp.asarray(crandn(rng, (4, 4, 8, 8)))
    graphdef, state = nnx.split(tiny_model)

    @jax.jit
    def run(state, key, train_key):
        model = nnx.merge(graphdef, state)  # a copy: training updates only its batch stats
        return (
            model(cube, train=True, dropout_key=train_key)[0],
            model(cube, train=False, dropout_key=key)[0],
        )

    k1, k2 = jax.random.split(jax.random.key(0))
    a, e1 = run(state, k1, k1)
    b, e2 = run(state, k2, k1)
    c, _ = run(state, k1, k2)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(a), np.asarray(c))
    np.testing.assert_array_equal(np.asarray(e1), np.asarray(e2))


def test_feature_extractor_commutes_with_doppler_roll(tiny_model, rng):
    """Doppler is circular in every conv and attention map, so rolling the cube's Doppler axis
    rolls the features (train and eval mode): a Doppler-aliased scene is seen the same way."""
    cube = crandn(rng, (2, 4, 8, 8))
    rolled = np.roll(cube, 3, axis=2)
    graphdef, state = nnx.split(tiny_model)

    @jax.jit
    def features(state, x):
        model = nnx.merge(graphdef, state)
        return model.features(x, train=False), model.features(x, train=True)

    for f, g in zip(features(state, cube), features(state, rolled), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.roll(np.asarray(f), 3, axis=1), atol=1e-4)


def expected_parameter_count(cfg: ModelConfig) -> int:
    r, _, _ = cfg.input_shape
    kh, kw = cfg.kernel_size
    g = cfg.block_channels
    hidden = max(1, g // cfg.attention_reduction)
    sa = cfg.spatial_kernel[0] * cfg.spatial_kernel[1] * 2 + 1
    total, c = 0, r
    for _ in range(cfg.num_blocks):
        total += 2 * kh * kw * c * g + 2 * kh * kw * g * g  # two complex convs, real pairs
        total += 2 * 5 * g  # two batch norms: gamma_rr, gamma_ri, gamma_ii, beta_re, beta_im
        total += c * 0 + g * hidden + hidden + hidden * g + g + sa
        c += g
    ek = cfg.extractor_kernel[0] * cfg.extractor_kernel[1]
    total += 2 * ek * c * cfg.extractor_channels
    total += 2 * (2 * cfg.extractor_channels * cfg.head_channels)
    total += (cfg.head_features + 1) * 3 + (cfg.head_features + 1) * 6
    return total


@pytest.mark.parametrize(
    "cfg", [TINY, CPU.with_input_shape((64, 16, 48)), PAPER], ids=lambda c: c.name
)
def test_parameter_count_and_flops(cfg):
    model = nnx.eval_shape(lambda: CVRDCNet(cfg, seed=0))
    assert count_parameters(model) == expected_parameter_count(cfg)
    flops = analytic_flops(cfg)
    assert flops["total"] == sum(v for k, v in flops.items() if k != "total")
    if cfg is PAPER:
        # 1.47e9 complex MACs in the convs (see nn.config), 8 real FLOPs each.
        assert 11.5e9 < flops["conv"] < 12.0e9


def test_config_validation_and_shape_resolution():
    with pytest.raises(ValueError, match="block_channels"):
        ModelConfig(name="bad", block_channels=0)
    with pytest.raises(ValueError, match="odd"):
        ModelConfig(name="bad", kernel_size=(2, 3))
    with pytest.raises(ValueError, match="padding"):
        ModelConfig(name="bad", padding=("circular", "reflect"))
    with pytest.raises(ValueError, match="no input shape"):
        _ = CPU.input_shape
    with pytest.raises(ValueError, match=r"'paper' expects input .*\(64, 16, 48\)"):
        PAPER.with_input_shape((64, 16, 48))
    resolved = CPU.with_input_shape((64, 16, 48))
    assert resolved.input_shape == (64, 16, 48) and resolved.head_features == 8 * 12 * 8
    assert ModelConfig.from_dict(resolved.to_dict()) == resolved
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        ModelConfig.from_dict({**resolved.to_dict(), "widht": 3})


def test_input_phase_drop_makes_the_output_blind_to_each_cell_s_phase(rng):
    """`input_phase="drop"`: rotating every input cell by its own random phase leaves the output
    exactly as it was; with the paper's complex input ("keep") it does not."""
    cube = crandn(rng, (2, 4, 8, 8))
    rotated = cube * np.exp(1j * rng.uniform(0, 2 * np.pi, cube.shape)).astype(np.complex64)
    outputs = {}
    for phase in ("keep", "drop"):
        model = CVRDCNet(dataclasses.replace(TINY, input_phase=phase), seed=0)
        a, b = (np.asarray(model(jnp.asarray(c), train=False)[0]) for c in (cube, rotated))
        outputs[phase] = np.max(np.abs(a - b)) / np.max(np.abs(a))
    assert outputs["drop"] < 1e-5
    assert outputs["keep"] > 1e-2
    with pytest.raises(ValueError, match="input_phase"):
        ModelConfig(name="bad", input_phase="ignore")
