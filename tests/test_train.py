"""Training (docs/design.md §6): data source, padded steps, overfit, resume, early stop, predict."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from two_devices import two_device_data_parallel_check

from egovel_jax import dataset as D
from egovel_jax import inference as I
from egovel_jax import parallel as P
from egovel_jax import steps as S
from egovel_jax import train as T
from egovel_jax.dataset import Batch
from egovel_jax.nn.config import ModelConfig

# One CRB keeps the train step's XLA compile (the dominant cost of these tests) short; the
# three-block architecture is exercised in test_nn_model. Every test here shares one model
# config, one step config and batch size 8, so the train step compiles once per session.
TINY_MODEL = ModelConfig(
    name="tiny", num_blocks=1, block_channels=4, extractor_channels=4, head_channels=2,
    spatial_kernel=(3, 3), dropout_rate=0.1,
)  # fmt: skip
TINY = I.RunConfig(
    "tiny", TINY_MODEL, I.TrainConfig(batch_size=8, learning_rate=1e-2, epochs=4, patience=10)
)
STEP = S.train_step_args(TINY.train)  # (optimiser, objective, augmentations)
OBJECTIVE = STEP[1]
CUBE = (4, 8, 8)


@pytest.fixture(scope="module")
def source():
    return D.synthetic_source(40, CUBE, seed=0)


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(la, lb, strict=True)
    )


# --- the data source ------------------------------------------------------------------------


def test_array_source_protocol_batches_and_normalisation(source):
    assert isinstance(source, D.BatchSource)
    assert source.cube_shape == CUBE
    assert [source.num_frames(s) for s in T.SPLITS] == [24, 8, 8]
    batches = list(source.batches("train", 10, shuffle=True, seed=3, epoch=1))
    assert [b.cube.shape[0] for b in batches] == [10, 10, 4]  # last partial batch included
    ids = np.concatenate([b.frame_id for b in batches])
    np.testing.assert_array_equal(np.sort(ids), np.arange(24))
    again = np.concatenate(
        [b.frame_id for b in source.batches("train", 10, shuffle=True, seed=3, epoch=1)]
    )
    other = np.concatenate(
        [b.frame_id for b in source.batches("train", 10, shuffle=True, seed=3, epoch=2)]
    )
    np.testing.assert_array_equal(ids, again)
    assert not np.array_equal(ids, other)
    # Min-max normalisation from the training split: |re|, |im| <= 1 per range bin with the
    # peak reached, velocities in [0, 1] with both ends reached.
    train = next(source.batches("train", 24, shuffle=False, seed=0, epoch=0))
    assert train.cube.dtype == np.complex64 and train.velocity.dtype == np.float32
    peak = np.maximum(np.abs(train.cube.real), np.abs(train.cube.imag)).max(axis=(0, 2, 3))
    np.testing.assert_allclose(peak, 1.0, rtol=1e-6)
    np.testing.assert_allclose(train.velocity.min(axis=0), 0.0, atol=1e-6)
    np.testing.assert_allclose(train.velocity.max(axis=0), 1.0, rtol=1e-6)


def test_array_source_rejects_bad_input():
    cubes = np.zeros((4, 2, 3, 3), np.complex64)
    with pytest.raises(ValueError, match="complex"):
        D.ArraySource(cubes.real, np.zeros((4, 3)), {"train": [0]})
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        D.ArraySource(cubes, np.zeros((3, 3)), {"train": [0]})
    with pytest.raises(ValueError, match="split 'val'"):
        D.ArraySource(cubes, np.zeros((4, 3)), {"train": [0], "val": [7]})
    src = D.ArraySource(cubes + 1, np.zeros((4, 3)), {"train": [0, 1]})
    with pytest.raises(ValueError, match="unknown split 'test'"):
        src.num_frames("test")


# --- steps ----------------------------------------------------------------------------------


MESH = P.data_mesh(jax.devices()[:1])  # as train() uses it, so the compiled step is shared


def fresh_state(seed=0):
    graphdef, params, stats = S.create_model(TINY_MODEL.with_input_shape(CUBE), seed)
    return graphdef, P.replicate(
        S.init_train_state(graphdef, params, stats, TINY.train, seed), MESH
    )


def test_zero_weight_padding_has_no_influence(source, rng):
    """What pads a short batch (weight 0) changes neither the loss, the batch statistics nor
    the update: zeros or garbage in the padded rows give bit-for-bit the same step."""
    graphdef, state = fresh_state()
    batch = next(source.batches("train", 5, shuffle=False, seed=0, epoch=0))
    cube, velocity, weight, n = P.pad_batch(batch, 8)
    assert n == 5 and weight.tolist() == [1.0] * 5 + [0.0] * 3
    np.testing.assert_array_equal(cube[5:], 0)
    garbage_cube, garbage_velocity = cube.copy(), velocity.copy()
    garbage_cube[5:] = (100 * rng.standard_normal(cube[5:].shape)).astype(np.complex64)
    garbage_velocity[5:] = 50.0
    copy = jax.tree.map(jnp.copy, state)  # the step donates its input state
    padded, m_pad = S.train_step(
        graphdef, *STEP, state, *P.shard_batch(MESH, cube, velocity, weight)
    )
    garbage, m_garbage = S.train_step(
        graphdef, *STEP, copy, *P.shard_batch(MESH, garbage_cube, garbage_velocity, weight)
    )
    assert float(m_pad["loss"]) == float(m_garbage["loss"])
    assert leaves_equal(padded, garbage)
    with pytest.raises(ValueError, match="expected 1..8"):
        P.pad_batch(Batch(np.zeros((9,) + CUBE, np.complex64), np.zeros((9, 3)), np.arange(9)), 8)


def test_small_model_overfits_a_handful_of_frames(source):
    graphdef, state = fresh_state()
    batch = next(source.batches("train", 8, shuffle=False, seed=0, epoch=0))
    cube, velocity, weight = P.shard_batch(MESH, *P.pad_batch(batch, 8)[:3])
    _, mean0, _ = S.eval_step(graphdef, OBJECTIVE, state.params, state.batch_stats, cube, velocity)
    target = np.asarray(velocity)
    initial_mae = np.abs(np.asarray(mean0) - target).mean()
    mean_predictor_mae = np.abs(target - target.mean(axis=0)).mean()
    losses = []
    for _ in range(300):
        state, metrics = S.train_step(graphdef, *STEP, state, cube, velocity, weight)
        losses.append(float(metrics["loss"]))
    per, mean, _ = S.eval_step(graphdef, OBJECTIVE, state.params, state.batch_stats, cube, velocity)
    assert np.all(np.isfinite(losses)) and int(state.step) == 300
    # Gaussian NLL from the broad initial Sigma to a tight fit: the loss falls by several nats
    # (train mode, with dropout) and in eval mode (running batch statistics) the mean error
    # falls to a fraction of the initial one and of a predictor of the batch mean (the heads
    # start near their biases, so the initial error is already about the mean predictor's).
    assert np.mean(losses[-10:]) < losses[0] - 4.0, (losses[0], losses[-10:])
    assert float(np.mean(per)) < losses[0] - 4.0
    final_mae = np.abs(np.asarray(mean) - target).mean()
    assert final_mae < 0.25 * min(initial_mae, mean_predictor_mae), (final_mae, initial_mae)


def test_range_phase_augmentation_keeps_what_the_label_depends_on(source):
    cube = jnp.asarray(next(source.batches("train", 8, shuffle=False, seed=0, epoch=0)).cube)
    key = jax.random.key(3)
    rotated = np.asarray(S.random_range_phase(key, cube))
    original = np.asarray(cube)
    # Magnitudes, and the phase differences between the cells of one range bin (the Doppler
    # and channel progressions), are untouched; each (frame, range bin) gets its own rotation.
    np.testing.assert_allclose(np.abs(rotated), np.abs(original), rtol=1e-5, atol=1e-6)
    ratio = rotated / np.where(original == 0, 1, original)
    per_bin = ratio.reshape(ratio.shape[0], ratio.shape[1], -1)
    np.testing.assert_allclose(per_bin, np.broadcast_to(per_bin[..., :1], per_bin.shape), atol=1e-4)
    phases = np.angle(per_bin[..., 0])
    assert np.unique(np.round(phases, 4)).size == phases.size
    np.testing.assert_array_equal(rotated, np.asarray(S.random_range_phase(key, cube)))


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_mean_warmup_loss_fits_the_mean_by_squared_error_and_sigma_by_nll(source):
    model = dataclasses.replace(TINY_MODEL, dropout_rate=0.0).with_input_shape(CUBE)
    graphdef, params, stats = S.create_model(model, 0)
    batch = next(source.batches("train", 8, shuffle=False, seed=0, epoch=0))
    cube, velocity = jnp.asarray(batch.cube), jnp.asarray(batch.velocity)
    weight = jnp.ones((8,), jnp.float32)
    warm, plain = OBJECTIVE._replace(mean_warmup=True), OBJECTIVE._replace(mean_warmup=False)

    def loss(config, p):
        return S._loss_and_stats(graphdef, config, p, stats, cube, velocity, weight, None)[0]

    mean, _ = nnx.merge(graphdef, params, stats)(cube, train=True, sample_weight=weight)
    mse = float(jnp.mean(jnp.sum(jnp.square(velocity - mean), axis=-1)))
    np.testing.assert_allclose(
        float(loss(warm, params)), float(loss(plain, params)) + mse, rtol=1e-5
    )
    g_warm = jax.jit(jax.grad(lambda p: loss(warm, p)))(params)
    g_plain = jax.jit(jax.grad(lambda p: loss(plain, p)))(params)

    def g_mse(p):
        m, _ = nnx.merge(graphdef, p, stats)(cube, train=True, sample_weight=weight)
        return jnp.mean(jnp.sum(jnp.square(velocity - m), axis=-1))

    g_sq = jax.jit(jax.grad(g_mse))(params)
    # The mean head learns from the squared error alone; the covariance head from the NLL.
    np.testing.assert_allclose(
        g_warm["mean_linear"]["w"], g_sq["mean_linear"]["w"], rtol=1e-4, atol=1e-7
    )
    np.testing.assert_allclose(
        g_warm["cov_linear"]["w"], g_plain["cov_linear"]["w"], rtol=1e-4, atol=1e-7
    )
    assert not np.allclose(g_plain["mean_linear"]["w"], g_sq["mean_linear"]["w"], rtol=1e-2)


# --- the training loop ----------------------------------------------------------------------


class KilledSource:
    """Wraps a source and dies (as a kill would) partway through a given training epoch."""

    def __init__(self, inner, kill_epoch, after_batches):
        self.inner, self.kill_epoch, self.after = inner, kill_epoch, after_batches
        self.norm, self.cube_shape = inner.norm, inner.cube_shape
        self.train_batches_seen = 0

    def num_frames(self, split):
        return self.inner.num_frames(split)

    def batches(self, split, batch_size, *, shuffle, seed, epoch):
        for i, b in enumerate(
            self.inner.batches(split, batch_size, shuffle=shuffle, seed=seed, epoch=epoch)
        ):
            if split == "train" and epoch == self.kill_epoch and i == self.after:
                raise KeyboardInterrupt("simulated kill")
            if split == "train":
                self.train_batches_seen += 1
            yield b


@pytest.fixture(scope="module")
def uninterrupted(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "uninterrupted"
    return T.train(TINY, source, out, seed=0, progress=False)


def test_mean_predictor_baseline_by_hand():
    """Train labels (1, 0, 0) and (3, 0, 0): the mean predicts (2, 0, 0); on the validation
    labels (2, 1, 0), (2, 0, 0) and (5, 0, -1) its MAE is (1, 1/3, 1/3) (the validation mean
    would give 4/3 in x). A source that does not expose its labels has no baseline."""
    cubes = np.ones((5, *CUBE), np.complex64)
    v = np.array([[1.0, 0, 0], [3.0, 0, 0], [2.0, 1, 0], [2.0, 0, 0], [5.0, 0, -1]])
    src = D.ArraySource(cubes, v, {"train": [0, 1], "val": [2, 3, 4]})
    np.testing.assert_allclose(T.mean_predictor_mae(src), [1.0, 1 / 3, 1 / 3])
    assert T.mean_predictor_mae(object()) is None


def test_each_epoch_records_the_loss_it_trained_on():
    """The mean warm-up's epochs train on another loss than the later ones."""
    tc = dataclasses.replace(TINY.train, mean_warmup_epochs=2, loss="beta_nll")
    objectives = [T.train_objective(tc, e) for e in (1, 2, 3, 4)]
    assert objectives == ["mean_warmup", "mean_warmup", "beta_nll", "beta_nll"]


def test_train_writes_metrics_curve_and_checkpoints(uninterrupted, source):
    r = uninterrupted
    assert r.epochs_completed == 4 and len(r.history) == 4
    lines = (r.run_dir / T.METRICS_FILE).read_text().splitlines()
    records = [json.loads(x) for x in lines]
    assert [x["epoch"] for x in records] == [1, 2, 3, 4]
    assert records == r.history
    assert all(len(x["val_mae"]) == 3 and np.isfinite(x["val_loss"]) for x in records)
    baseline = T.mean_predictor_mae(source)
    assert len(baseline) == 3 and all(x["val_mae_mean_predictor"] == baseline for x in records)
    assert [x["step"] for x in records] == [3, 6, 9, 12]  # 24 frames / batch 8
    assert [x["train_objective"] for x in records] == [TINY.train.loss] * 4
    png = (r.run_dir / T.CURVE_FILE).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    best = min(range(4), key=lambda i: records[i]["val_loss"]) + 1
    assert r.best_epoch == best
    steps = sorted(int(p.name) for p in (r.run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == sorted({best, 3, 4})  # the best and the two latest (LatestN(2) + BestN(1))
    cfg = json.loads((r.run_dir / "config.json").read_text())
    assert cfg["name"] == "tiny" and cfg["model"]["range_bins"] == 4 and cfg["seed"] == 0


def test_resume_after_kill_continues_and_matches(source, uninterrupted, tmp_path):
    out = tmp_path / "killed"
    killed = KilledSource(source, kill_epoch=3, after_batches=2)
    with pytest.raises(KeyboardInterrupt):
        T.train(TINY, killed, out, seed=0, progress=False)
    assert killed.train_batches_seen == 3 + 3 + 2
    lines = (out / T.METRICS_FILE).read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]
    with pytest.raises(FileExistsError, match="resume"):
        T.train(TINY, source, out, seed=0, progress=False)

    counting = KilledSource(source, kill_epoch=-1, after_batches=-1)
    resumed = T.train(TINY, counting, out, seed=0, resume=True, progress=False)
    assert counting.train_batches_seen == 2 * 3  # only epochs 3 and 4 were run
    assert [h["step"] for h in resumed.history] == [3, 6, 9, 12]
    # Same parameters, batch statistics and metrics as the run that was never interrupted.
    assert leaves_equal(resumed.final.params, uninterrupted.final.params)
    assert leaves_equal(resumed.final.batch_stats, uninterrupted.final.batch_stats)
    for a, b in zip(resumed.history, uninterrupted.history, strict=True):
        assert a["val_loss"] == b["val_loss"] and a["train_loss"] == b["train_loss"]
    # Resuming a finished run does nothing more; extending it with --epochs runs on.
    again = T.train(TINY, counting, out, seed=0, resume=True, progress=False)
    assert again.epochs_completed == 4 and counting.train_batches_seen == 6
    longer = T.train(TINY, counting, out, seed=0, resume=True, epochs=5, progress=False)
    assert longer.epochs_completed == 5 and counting.train_batches_seen == 9


def test_checkpoints_selected_on_validation_mae_with_beta_nll(source, tmp_path):
    """selection="mae": the best epoch is the one of the lowest summed validation MAE (not of
    the lowest loss), it is the retained best checkpoint, and beta-NLL with global-phase
    augmentation trains (finite, recorded)."""
    train_config = I.TrainConfig(**{**TINY.train.to_dict(), "selection": "mae",
                                    "loss": "beta_nll", "augment_global_phase": True})  # fmt: skip
    run = I.RunConfig(TINY.name, TINY.model, train_config)
    r = T.train(run, source, tmp_path / "mae", seed=0, progress=False)
    maes = [sum(h["val_mae"]) for h in r.history]
    assert all(h["selection"] == "mae" for h in r.history)
    np.testing.assert_allclose([h["selection_value"] for h in r.history], maes)
    assert r.best_epoch == int(np.argmin(maes)) + 1
    assert all(np.isfinite(h["train_loss"]) for h in r.history)
    best = I.load_trained_model(tmp_path / "mae", which="best")
    assert best is not None and r.best_val_loss == min(maes)


def test_checkpoints_selected_on_validation_skill(source, tmp_path):
    """selection="mae_skill": each epoch's value is the sum over axes of its validation MAE
    over the training-mean predictor's, and the best epoch is the lowest of them. A source
    without labels is refused before training starts."""
    train_config = I.TrainConfig(**{**TINY.train.to_dict(), "selection": "mae_skill"})
    run = I.RunConfig(TINY.name, TINY.model, train_config)
    r = T.train(run, source, tmp_path / "skill", seed=0, progress=False)
    v, rows = source.velocity, source.split_rows
    baseline = np.abs(v[rows["val"]] - v[rows["train"]].mean(0)).mean(0)
    skill = [float(np.sum(np.asarray(h["val_mae"]) / baseline)) for h in r.history]
    np.testing.assert_allclose([h["selection_value"] for h in r.history], skill, rtol=1e-12)
    assert r.best_epoch == int(np.argmin(skill)) + 1

    class Unlabelled:
        norm, cube_shape = source.norm, source.cube_shape
        num_frames, batches = source.num_frames, source.batches

    with pytest.raises(ValueError, match="mae_skill.*labels"):
        T.train(run, Unlabelled(), tmp_path / "unlabelled", seed=0, progress=False)
    assert not (tmp_path / "unlabelled").exists()


def test_early_stopping_rule():
    state = T.EarlyStopping()
    seen = []
    for epoch, loss in enumerate([5.0, 4.0, 4.0, 3.99, 4.5, 4.2, 4.1], start=1):
        state, improved = T.update_early_stopping(state, epoch, loss, patience=3, min_delta=0.05)
        seen.append((improved, state.stopped))
        if state.stopped:
            break
    assert seen == [(True, False), (True, False), (False, False), (False, False), (False, True)]
    assert state.best_epoch == 2 and state.best_val_loss == 4.0
    nan_state, improved = T.update_early_stopping(
        T.EarlyStopping(), 1, float("nan"), patience=1, min_delta=0
    )
    assert not improved and nan_state.stopped


def test_train_stops_early_and_predicts_in_physical_units(source, tmp_path):
    train_config = I.TrainConfig(**{**TINY.train.to_dict(), "patience": 1, "min_delta": 1e9})
    stopping = I.RunConfig(TINY.name, TINY.model, train_config)
    r = T.train(stopping, source, tmp_path / "stop", seed=0, progress=False)
    assert r.stopped_early and r.epochs_completed == 2 and r.best_epoch == 1

    model = I.load_trained_model(tmp_path / "stop", which="best")
    test = next(source.batches("test", 8, shuffle=False, seed=0, epoch=0))
    mean, cov = I.predict(tmp_path / "stop", test.cube, batch_size=3)  # 3 + 3 + 2 (padded)
    assert mean.shape == (8, 3) and cov.shape == (8, 3, 3)
    _, mean_n, chol_n = S.eval_step(
        model.graphdef, OBJECTIVE, model.params, model.batch_stats,
        jnp.asarray(test.cube), jnp.asarray(test.velocity),
    )  # fmt: skip
    span = model.norm.velocity_span
    np.testing.assert_allclose(
        mean, np.asarray(mean_n) * span + model.norm.velocity_min, rtol=1e-5, atol=1e-6
    )
    sigma_n = np.asarray(chol_n) @ np.swapaxes(np.asarray(chol_n), 1, 2)
    np.testing.assert_allclose(cov, model.norm.denormalise_covariance(sigma_n), rtol=1e-5)
    for c in cov:
        np.linalg.cholesky(c.astype(np.float64))
    with pytest.raises(ValueError, match=r"\(N, 4, 8, 8\)"):
        I.predict(model, np.zeros((2, 4, 8, 9), np.complex64))


def test_train_rejects_unusable_sources(source, tmp_path):
    no_val = D.ArraySource(
        np.ones((4,) + CUBE, np.complex64), np.zeros((4, 3)), {"train": [0, 1], "val": []}
    )
    with pytest.raises(ValueError, match="no 'val' frames"):
        T.train(TINY, no_val, tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match="'paper' expects input"):
        T.train("paper", source, tmp_path / "b", progress=False)
    with pytest.raises(ValueError, match="unknown config 'huge'"):
        I.get_config("huge")


def test_cli_parses_typed_arguments_and_checks_data(tmp_path, capsys):
    from experiments import train as cli

    args = cli.parse_args(
        ["--config", "paper", "--data", "d.h5", "--out", "o", "--resume", "--epochs", "3"]
    )
    assert args == cli.TrainArgs("paper", Path("d.h5"), Path("o"), True, 3, 0, True)
    with pytest.raises(SystemExit):
        cli.parse_args(["--config", "gpu", "--data", "d.h5", "--out", "o"])
    missing = ["--data", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "o")]
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        cli.run(cli.parse_args(missing))
    # The command line reports it in one line and a nonzero exit instead of a traceback.
    assert cli.main(missing) == 2
    err = capsys.readouterr().err
    assert "missing.h5" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # 20-60 s on 2 cores: run by `make test-slow`
def test_two_device_data_parallel_matches_one_device():
    """Batch split over 2 (forced host) devices, parameters replicated: same losses, same
    updated parameters, same eval outputs as the single-device run in this process."""
    one = T.data_parallel_check(TINY, jax.devices()[:1])
    two = two_device_data_parallel_check(TINY)
    assert one["devices"] == 1 and two["devices"] == 2
    assert two["batch_shards"] == 2 and two["params_replicated"]
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-5)
    np.testing.assert_allclose(two["eval_loss"], one["eval_loss"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(two["params"], one["params"], rtol=1e-4, atol=1e-6)
