"""Per-frame input normalisation: the network's prediction does not depend on the ADC level.

Boards and recording tools differ in ADC level by 10x; a network trained at one level must read
another. One simulated recording at levels 0.1 to 10 goes through the cube (the calibration's
coupling in the calibration scaled with it: a board's calib is measured at its own level) into a
network whose
heads read the features strongly (head_init_scale 1, so the outputs move with the input
rather than sitting at the biases).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from egovel_jax.nn import CVRDCNet
from egovel_jax.nn.complex_ops import frame_normalise
from egovel_jax.nn.config import CPU
from egovel_jax.radar import CubeConfig, make_cube_fn
from egovel_jax.sim import SequenceSimulator, SimConfig


@pytest.fixture(scope="module")
def cubes_by_level():
    """The same recording at ADC levels 0.1, 1, 3.7 and 10: x10 as int16 counts (exact integers),
    the others as complex samples (a tool writing floats), so every level is the same data.

    (Simulating at another gain ahead of the ADC is not the same data: the receiver's noise
    and the coupling do not scale with it, so that is another SNR, not another level.)
    """
    sim = SequenceSimulator("outdoors_run0", SimConfig(duration=0.4))
    adc = np.stack([sim.adc_frame(i) for i in range(2)])
    assert np.abs(adc).max() * 10 < 32767

    def cube_fn(level):
        coupling = dataclasses.replace(sim.calib.coupling, data=sim.calib.coupling.data * level)
        return make_cube_fn(dataclasses.replace(sim.calib, coupling=coupling), CubeConfig.cpu())

    as_complex = (adc[..., 0] + 1j * adc[..., 1].astype(np.float32)).astype(np.complex64)
    out = {1.0: np.asarray(cube_fn(1.0)(adc)), 10.0: np.asarray(cube_fn(10.0)(adc * np.int16(10)))}
    for level in (0.1, 3.7):
        out[level] = np.asarray(cube_fn(level)(as_complex * np.float32(level)))
    return out


def _predict(config, cube):
    model = CVRDCNet(config.with_input_shape(cube.shape[1:]), seed=3)
    graphdef, state = nnx.split(model)

    @jax.jit
    def run(state, x):
        return nnx.merge(graphdef, state)(x, train=False)

    mean, chol = run(state, jnp.asarray(cube))
    return np.asarray(mean), np.asarray(chol)


@pytest.mark.parametrize("normalisation", ["frame", "dataset"])
def test_prediction_is_independent_of_the_adc_level(cubes_by_level, normalisation):
    config = dataclasses.replace(CPU, head_init_scale=1.0, input_normalisation=normalisation)
    if normalisation == "dataset":
        config = dataclasses.replace(config, compression_floor=1e-2)
    ref_mean, ref_chol = _predict(config, cubes_by_level[1.0] / np.abs(cubes_by_level[1.0]).max())
    spread = np.abs(ref_mean - config.mean_bias_init).max()
    assert spread > 0.05  # the outputs do depend on the input
    changes = []
    for level in (0.1, 3.7, 10.0):
        # "dataset" normalisation divides by fixed statistics of the level-1 training data.
        cube = cubes_by_level[level] / np.abs(cubes_by_level[1.0]).max()
        mean, chol = _predict(config, cube)
        changes.append(np.abs(mean - ref_mean).max() / spread)
        changes.append(np.abs(chol - ref_chol).max() / np.abs(ref_chol).max())
    if normalisation == "frame":
        assert max(changes) <= 0.01, changes
    else:  # without it the same network moves far (this test can fail)
        assert max(changes) > 0.1, changes


def test_frame_normalise_is_scale_free_idempotent_and_keeps_padding_zero(rng):
    cube = (rng.normal(size=(3, 4, 5, 6)) + 1j * rng.normal(size=(3, 4, 5, 6))).astype(np.complex64)
    cube[2] = 0  # a padded frame
    out = np.asarray(frame_normalise(jnp.asarray(cube)))
    rms = np.sqrt(np.mean(np.abs(cube[:2].astype(np.complex128)) ** 2, axis=(1, 2, 3)))
    np.testing.assert_allclose(out[:2], cube[:2] / rms[:, None, None, None], rtol=1e-5)
    np.testing.assert_array_equal(out[2], 0)
    scaled = np.asarray(frame_normalise(jnp.asarray(cube * np.complex64(37.0 - 5j))))
    np.testing.assert_allclose(np.abs(scaled), np.abs(out), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(frame_normalise(jnp.asarray(out))), out, rtol=1e-5)
