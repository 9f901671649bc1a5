"""The optimiser's learning-rate schedule (`TrainConfig.lr_schedule`) against its closed form."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from egovel_jax import inference as I
from egovel_jax import steps as S


def _updates(config: I.TrainConfig, steps_per_epoch: int, n: int) -> np.ndarray:
    """The first coordinate of n Adam updates under a constant gradient.

    With a constant gradient Adam's bias-corrected m / sqrt(v) is exactly 1, so each update
    is minus the step size of that step (to Adam's eps and its float32 bias correction,
    1e-5), whatever the clipping did to g.
    """
    tx = S.make_optimizer(config, steps_per_epoch)
    params = jnp.zeros(5, jnp.float32)
    state = tx.init(params)
    grad = jnp.full(5, 3.0, jnp.float32)
    out = []
    for _ in range(n):
        with jax.numpy_dtype_promotion("standard"):  # optax's count arithmetic, as in steps
            updates, state = tx.update(grad, state, params)
        out.append(float(updates[0]))
    return np.asarray(out)


def test_cosine_schedule_follows_its_closed_form():
    lr, frac, epochs, per_epoch = 1e-2, 0.1, 3, 4
    config = I.TrainConfig(learning_rate=lr, epochs=epochs, grad_clip_norm=1.0,
                           lr_schedule="cosine", lr_final_fraction=frac)  # fmt: skip
    total = epochs * per_epoch
    k = np.arange(total + 3)
    expected = lr * (frac + (1 - frac) * 0.5 * (1 + np.cos(np.pi * np.minimum(k, total) / total)))
    np.testing.assert_allclose(-_updates(config, per_epoch, len(k)), expected, rtol=1e-4)


def test_constant_schedule_keeps_the_step_and_the_state_of_earlier_runs():
    config = I.TrainConfig(learning_rate=1e-3, grad_clip_norm=1.0)
    np.testing.assert_allclose(-_updates(config, None, 6), 1e-3, rtol=1e-4)
    # Checkpoints written before the option hold the state of this chain; the schedule must
    # not add a count to it.
    params = jnp.zeros(5, jnp.float32)
    old = optax.flatten(optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3)))
    assert jax.tree.structure(S.make_optimizer(config).init(params)) == jax.tree.structure(
        old.init(params)
    )


def test_cosine_with_microbatches_advances_once_per_effective_batch():
    lr, per_epoch = 1e-2, 2
    config = I.TrainConfig(learning_rate=lr, epochs=2, batch_size=4, microbatches=2,
                           lr_schedule="cosine", lr_final_fraction=0.5)  # fmt: skip
    u = _updates(config, per_epoch, 8)
    # Every second call applies the accumulated step; the others apply zero.
    np.testing.assert_allclose(u[0::2], 0.0, atol=1e-12)
    k = np.arange(4)
    expected = lr * (0.5 + 0.5 * 0.5 * (1 + np.cos(np.pi * k / 4)))
    np.testing.assert_allclose(-u[1::2], expected, rtol=1e-4)


def test_cosine_needs_the_epoch_length_and_bad_values_are_refused():
    with pytest.raises(ValueError, match="steps_per_epoch"):
        S.make_optimizer(I.TrainConfig(lr_schedule="cosine"))
    with pytest.raises(ValueError, match="lr_schedule"):
        I.TrainConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="lr_final_fraction"):
        I.TrainConfig(lr_final_fraction=0.0)
