"""Microbatches with gradient accumulation (`TrainConfig.microbatches`, docs/training.md):
the accumulated gradient is the whole batch's, batch-norm running statistics follow the
documented rule, old run configs (without the field) keep working."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from two_devices import two_device_data_parallel_check

from egovel_jax import dataset as D
from egovel_jax import inference as I
from egovel_jax import parallel as P
from egovel_jax import steps as S
from egovel_jax import train as T
from egovel_jax.nn import complex_ops as cops
from egovel_jax.nn.config import ModelConfig
from egovel_jax.nn.loss import gaussian_nll, weighted_mean

CUBE = (4, 8, 8)
# No dropout: a microbatch draws its own dropout mask, so with dropout the two steps differ.
MODEL = ModelConfig(
    name="tiny", num_blocks=1, block_channels=4, extractor_channels=4, head_channels=2,
    spatial_kernel=(3, 3), dropout_rate=0.0,
).with_input_shape(CUBE)  # fmt: skip
BATCH = 8
K = 2  # each microbatch is one more unrolled copy of the step on CPU: compile time ~ K


def train_config(microbatches: int) -> I.TrainConfig:
    return I.TrainConfig(batch_size=BATCH, learning_rate=1e-2, microbatches=microbatches)


def state_and_batch(n_real: int = BATCH, repeat: bool = False, seed: int = 0):
    source = D.synthetic_source(40, CUBE, seed=seed)
    batch = next(source.batches("train", BATCH, shuffle=False, seed=0, epoch=0))
    if repeat:
        # Row r holds frame r // K, so every microbatch (rows i, i + K, ...) holds the same
        # frames: each microbatch's batch statistics are the whole batch's.
        rows = np.arange(BATCH) // K
        batch = D.Batch(batch.cube[rows], batch.velocity[rows], batch.frame_id[rows])
    batch = D.Batch(batch.cube[:n_real], batch.velocity[:n_real], batch.frame_id[:n_real])
    cube, velocity, weight, _ = P.pad_batch(batch, BATCH)
    graphdef, params, stats = S.create_model(MODEL, 0)
    return graphdef, params, stats, (jnp.asarray(cube), jnp.asarray(velocity), jnp.asarray(weight))


def one_step(step_fn, graphdef, params, stats, arrays, microbatches):
    config = train_config(microbatches)
    # A copy: the step donates its state, and the test uses the initial arrays again.
    state = jax.tree.map(jnp.copy, S.init_train_state(graphdef, params, stats, config, 0))
    return step_fn(graphdef, *S.train_step_args(config), state, *arrays)


def adam_mu(opt_state):
    """The first moment of Adam's state (0.1 x the first gradient after one step)."""
    found = [
        s.mu
        for s in jax.tree.leaves(opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
        if isinstance(s, optax.ScaleByAdamState)
    ]
    assert len(found) == 1
    return np.asarray(found[0])


def assert_same_step(full, micro):
    (s1, m1), (sk, mk) = full, micro
    np.testing.assert_allclose(float(mk["loss"]), float(m1["loss"]), rtol=1e-5)
    np.testing.assert_allclose(float(mk["grad_norm"]), float(m1["grad_norm"]), rtol=1e-4)
    mu1, muk = adam_mu(s1.opt_state), adam_mu(sk.opt_state)
    np.testing.assert_allclose(muk, mu1, rtol=1e-4, atol=1e-6 * np.abs(mu1).max())
    # Adam's first step moves every parameter by about lr * g / |g| (1e-2 here): a wrong or
    # missing update is ~1e-2 off. A gradient element near 0 turns rounding into ~1e-5.
    for a, b in zip(jax.tree.leaves(sk.params), jax.tree.leaves(s1.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-4)
    assert int(sk.step) == int(s1.step) == 1


@pytest.mark.slow  # ~50 s on 2 cores; the eval-mode and statistics tests below run in CI
def test_accumulated_gradient_equals_the_full_batch_gradient_in_training_mode():
    """The real train step (batch norm in training mode): with every microbatch holding the same
    frames, their statistics are the batch's, a frame's loss does not depend on how the batch is
    cut, and one effective step over K microbatches is the unsplit step (gradient, i.e. Adam's
    first moment, loss, gradient norm and updated parameters)."""
    graphdef, params, stats, arrays = state_and_batch(repeat=True)
    full = one_step(S.train_step, graphdef, params, stats, arrays, 1)
    micro = one_step(S.train_step, graphdef, params, stats, arrays, K)
    assert_same_step(full, micro)
    assert optax.MultiStepsState in {type(x) for x in jax.tree.leaves(
        micro[0].opt_state, is_leaf=lambda x: isinstance(x, optax.MultiStepsState))}  # fmt: skip


def _eval_mode_loss(graphdef, objective, params, batch_stats, cube, velocity, weight, key):
    model = nnx.merge(graphdef, params, batch_stats)
    mean, chol = model(cube, train=False)
    per_frame = gaussian_nll(
        mean, chol, velocity, lambda1=objective.lambda1, eps=objective.regulariser_eps
    )
    return weighted_mean(per_frame, weight), batch_stats


@pytest.mark.parametrize(
    "n_real",
    [pytest.param(BATCH, marks=pytest.mark.slow), 5, 1],  # the full batch: ~30 s
)
def test_accumulated_gradient_equals_the_full_batch_gradient_with_eval_mode_batch_norm(
    n_real, monkeypatch
):
    """Batch norm in eval mode (frames independent): the frame-weighted accumulation gives the
    full batch's gradient also for a short, padded batch (5 real frames: microbatches of
    unequal weight, 3 and 2; 1: the last microbatch is all padding)."""
    monkeypatch.setattr(S, "_loss_and_stats", _eval_mode_loss)

    def eval_mode_step(*args):  # a function of its own: jit's trace cache is per function
        return S.train_step_fn(*args)

    step = jax.jit(eval_mode_step, static_argnums=(0, 1, 2, 3, 4))
    graphdef, params, stats, arrays = state_and_batch(n_real)
    full = one_step(step, graphdef, params, stats, arrays, 1)
    micro = one_step(step, graphdef, params, stats, arrays, K)
    assert_same_step(full, micro)


def _moments(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel complex moments over (batch, Doppler, angle), as `complex_moments`."""
    axes = (0, 1, 2)
    mu_re, mu_im = x.real.mean(axes), x.imag.mean(axes)
    c_re, c_im = x.real - mu_re, x.imag - mu_im
    return {
        "mean_re": mu_re, "mean_im": mu_im, "cov_rr": (c_re * c_re).mean(axes),
        "cov_ri": (c_re * c_im).mean(axes), "cov_ii": (c_im * c_im).mean(axes),
    }  # fmt: skip


def test_batch_norm_running_statistics_follow_the_documented_rule():
    """After one effective step over K microbatches of different frames, every batch-norm layer
    holds `m r + (1 - m) mean_i s_i` (the running statistics r updated once, with the mean of the
    microbatches' statistics s_i): checked in numpy from the first layer's input, and for every
    layer against the per-microbatch updates of the model run on each microbatch alone."""
    graphdef, params, stats, (cube, velocity, weight) = state_and_batch()
    (state, _) = one_step(S.train_step, graphdef, params, stats, (cube, velocity, weight), K)
    m = MODEL.bn_momentum
    micro_rows = [np.arange(i, BATCH, K) for i in range(K)]

    # numpy: the first batch-norm layer's input is the first conv of the preprocessed cube.
    model = nnx.merge(graphdef, params, stats)
    x = cops.log_compress(cops.frame_normalise(cube), MODEL.compression_floor,
                          MODEL.compression_scale)  # fmt: skip
    bn1_input = np.asarray(model.block0.conv1(jnp.transpose(x, (0, 2, 3, 1))), np.complex128)
    per_micro = [_moments(bn1_input[rows]) for rows in micro_rows]
    whole = _moments(bn1_input)
    for name, running in stats["block0"]["bn1"].items():
        expected = m * np.asarray(running) + (1 - m) * np.mean([s[name] for s in per_micro], 0)
        got = np.asarray(state.batch_stats["block0"]["bn1"][name])
        np.testing.assert_allclose(got, expected, rtol=2e-4, atol=1e-6, err_msg=name)
    # Not k moving-average updates one after the other (the running statistics would then
    # decay by m^k per step instead of m).
    sequential = np.asarray(stats["block0"]["bn1"]["cov_rr"], np.float64)
    for s in per_micro:
        sequential = m * sequential + (1 - m) * s["cov_rr"]
    assert not np.allclose(state.batch_stats["block0"]["bn1"]["cov_rr"], sequential, rtol=1e-2)
    # The whole batch's variance adds the spread of the microbatch means, which the rule
    # leaves out: cov = mean_i cov_i + mean_i (mu_i - mu)^2 (equal microbatches).
    between = np.mean([(s["mean_re"] - whole["mean_re"]) ** 2 for s in per_micro], 0)
    mean_cov = np.mean([s["cov_rr"] for s in per_micro], 0)
    np.testing.assert_allclose(whole["cov_rr"], mean_cov + between, rtol=1e-9)

    # Every layer: the mean of the updates the model makes on each microbatch alone, all from
    # the same running statistics (not one after the other).
    expected = mean_of_updates(graphdef, params, stats, cube, weight, micro_rows)
    assert_trees_close(state.batch_stats, expected)


def mean_of_updates(graphdef, params, stats, cube, weight, row_sets):
    updates = []
    for rows in row_sets:
        alone = nnx.merge(graphdef, params, stats)
        alone(cube[rows], train=True, sample_weight=weight[rows])
        updates.append(nnx.to_pure_dict(nnx.state(alone, nnx.BatchStat)))
    return jax.tree.map(lambda *u: np.mean(np.stack(u), 0), *updates)


def assert_trees_close(got, want):
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), b, rtol=2e-4, atol=1e-6)


def test_an_all_padding_microbatch_contributes_nothing():
    """1 real frame in K = 2 microbatches: the last holds padding only (its batch statistics
    would be 0/0). The step stays finite and the running statistics are the update of the
    other (the real frame's) alone."""
    graphdef, params, stats, (cube, velocity, weight) = state_and_batch(1)
    state, metrics = one_step(S.train_step, graphdef, params, stats, (cube, velocity, weight), K)
    assert np.isfinite(float(metrics["loss"])) and np.isfinite(float(metrics["grad_norm"]))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state))
    rows = [np.arange(i, BATCH, K) for i in range(K - 1)]
    assert_trees_close(
        state.batch_stats, mean_of_updates(graphdef, params, stats, cube, weight, rows)
    )


def test_microbatches_must_divide_the_batch():
    with pytest.raises(ValueError, match="microbatches must be >= 1 and divide batch_size 8"):
        I.TrainConfig(batch_size=8, microbatches=3)
    with pytest.raises(ValueError, match="microbatches"):
        I.TrainConfig(batch_size=8, microbatches=0)
    assert I.TrainConfig().microbatches == 1  # the default is the unsplit step
    assert I.CONFIGS["paper"].train.batch_size == 128  # the paper's effective batch


@pytest.mark.slow  # two short trainings (~20 s); `make test-slow` runs it
def test_old_run_configs_without_new_fields_load_and_resume(tmp_path):
    """A run written before `microbatches` existed: its config.json lacks the field, which then
    reads as 1 (what it was trained with), so the run loads, resumes and is extended."""
    run = I.RunConfig("tiny", MODEL, dataclasses.replace(train_config(1), epochs=1))
    source = D.synthetic_source(24, CUBE, seed=0)
    out = tmp_path / "old"
    T.train(run, source, out, seed=0, progress=False)
    path = out / "config.json"
    old = json.loads(path.read_text())
    del old["train"]["microbatches"]
    path.write_text(json.dumps(old))

    assert I.RunConfig.from_dict(old).train.microbatches == 1
    assert I.with_defaults(old)["train"]["microbatches"] == 1
    assert I.with_defaults(old)["seed"] == 0  # keys outside the config are kept
    assert I.load_trained_model(out).config == MODEL
    longer = T.train(run, source, out, seed=0, resume=True, epochs=2, progress=False)
    assert longer.epochs_completed == 2


@pytest.mark.slow  # a subprocess with 2 host devices, ~50 s
def test_microbatches_over_two_devices_match_one_device():
    """Microbatch i (rows i, i + k, ...) spans both devices of a 2-device mesh: the losses,
    updated parameters and eval outputs equal the single-device run's."""
    run = I.RunConfig("tiny", MODEL, dataclasses.replace(train_config(2), grad_clip_norm=1.0))
    one = T.data_parallel_check(run, jax.devices()[:1])
    two = two_device_data_parallel_check(run)
    assert two["devices"] == 2 and two["batch_shards"] == 2 and two["params_replicated"]
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-5)
    np.testing.assert_allclose(two["eval_loss"], one["eval_loss"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(two["params"], one["params"], rtol=1e-4, atol=1e-6)
