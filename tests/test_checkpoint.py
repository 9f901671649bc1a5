"""Run checkpoints (orbax): exact round trips, retention by orbax's preservation policy, the
SHA-256 record and the fallback from a damaged latest step, reading without side effects, config
checks."""

import json
import logging
import shutil
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from egovel_jax import checkpoint as ckpt
from egovel_jax import dataset as D
from egovel_jax import inference as I
from egovel_jax import steps as S
from egovel_jax import train as T
from egovel_jax.dataset import NormStats
from egovel_jax.nn.config import ModelConfig


def random_tree(rng):
    return {
        "params": {
            "block0": {"w_re": rng.standard_normal((3, 3, 4, 2)).astype(np.float32)},
            "b": np.array([np.float32(1e-38), np.float32(-0.0), np.nan, np.inf], np.float32),
        },
        "batch_stats": {"cov_rr": rng.uniform(size=5).astype(np.float32)},
    }


def as_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def assert_bit_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()  # bit-exact, NaN payloads and -0.0 included


def test_save_restore_round_trip_is_bit_exact(rng, tmp_path):
    model = jax.tree.map(jnp.asarray, random_tree(rng))
    train = {
        "opt_state": S.make_optimizer(I.TrainConfig()).init(
            jnp.asarray(rng.standard_normal(7), jnp.float32)
        ),
        "rng": jax.random.key_data(jax.random.key(3)),
        "step": jnp.int32(41),
    }
    progress = {"epoch": 2, "history": [{"val_mae": [0.1, 0.2, 0.3]}], "best": float("inf")}
    with ckpt.RunCheckpoints(tmp_path) as store:
        store.save(2, model=model, train=train, progress=progress, val_loss=1.5)
    zeros = jax.tree.map(jnp.zeros_like, (model, train))
    with ckpt.RunCheckpoints(tmp_path, read_only=True) as store:
        out = store.restore("latest", model_target=zeros[0], train_target=zeros[1])
    assert out["step"] == 2
    assert_bit_equal(out["model"], model)
    assert_bit_equal(out["train"], train)
    assert out["progress"] == progress


def _save_all(store, model, losses):
    for step, loss in losses:
        w = jax.tree.map(lambda x, step=step: x + step, model)  # each step's arrays differ
        store.save(
            step, model=w, train={"step": jnp.int32(step)}, progress={"e": step}, val_loss=loss
        )


def test_orbax_keeps_the_two_latest_and_the_best(rng, tmp_path):
    model = jax.tree.map(jnp.asarray, random_tree(rng)["batch_stats"])
    with ckpt.RunCheckpoints(tmp_path) as store:
        _save_all(store, model, [(1, 3.0), (2, 1.0), (3, 2.0), (4, 2.5), (5, float("nan"))])
        assert store.all_steps() == [2, 4, 5] and store.latest_step() == 5
        assert store.best_step() == 2  # NaN is never best
    on_disk = sorted(int(p.name) for p in (tmp_path / ckpt.STEPS_DIR).iterdir())
    records = sorted(int(p.stem) for p in (tmp_path / ckpt.CHECKSUMS_DIR).iterdir())
    assert on_disk == records == [2, 4, 5]  # one SHA-256 record per kept step, no stale ones
    with ckpt.RunCheckpoints(tmp_path, read_only=True) as store:
        assert store.resolve_step("best") == 2
        with pytest.raises(ckpt.CheckpointError, match="no step 3"):
            store.resolve_step(3)
        with pytest.raises(ckpt.CheckpointError, match="read-only"):
            store.save(6, model=model, train={}, progress={}, val_loss=0.0)


def _tree_state(root):
    """Every path under root with its size and modification time."""
    return sorted((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*"))


def test_reading_a_run_warns_nothing_and_changes_nothing(rng, tmp_path, caplog):
    """The read path (what `load_trained_model`, i.e. every `fuse`, does) prints no orbax
    "Given directory is read only" warning and no Python warning, and leaves the run as it was
    (a kill's leftover temporary directory included: only a writer cleans it up)."""
    model = jax.tree.map(jnp.asarray, random_tree(rng)["batch_stats"])
    with ckpt.RunCheckpoints(tmp_path) as store:
        _save_all(store, model, [(1, 1.0), (2, 2.0), (3, 3.0)])
    leftover = tmp_path / ckpt.STEPS_DIR / "4.orbax-checkpoint-tmp-123"
    leftover.mkdir()
    before = _tree_state(tmp_path)
    caplog.clear()
    with caplog.at_level(logging.INFO), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with ckpt.RunCheckpoints(tmp_path, read_only=True) as store:
            assert store.all_steps() == [1, 2, 3] and store.best_step() == 1
            out = store.restore("best", model_target=model)
    assert out["step"] == 1 and out["progress"] == {"e": 1}
    assert_bit_equal(out["model"], jax.tree.map(lambda x: x + 1, model))
    loud = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert not loud, [r.getMessage() for r in loud]
    assert not any("read only" in r.getMessage() for r in caplog.records)
    assert not [w for w in caught if issubclass(w.category, UserWarning)], caught
    assert _tree_state(tmp_path) == before


def _empty_every_file(step_dir):
    for f in step_dir.rglob("*"):
        if f.is_file():
            f.write_bytes(b"")


def _flip_one_bit(step_dir):
    f = max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0x01
    f.write_bytes(bytes(b))


@pytest.mark.parametrize("damage", [_flip_one_bit, _empty_every_file], ids=["bit", "emptied"])
def test_damaged_latest_step_falls_back_to_the_one_before(rng, tmp_path, caplog, damage):
    """A bit flip (found by the SHA-256 record only: orbax reads the step) and an emptied step
    (orbax cannot even open the directory). Step 1 is the best; step 2, the fallback, is on disk
    only because orbax keeps the two latest steps."""
    model = jax.tree.map(jnp.asarray, random_tree(rng)["batch_stats"])
    run = tmp_path / "run"
    with ckpt.RunCheckpoints(run) as store:
        _save_all(store, model, [(1, 1.0), (2, 2.0), (3, 3.0)])
    damage(run / ckpt.STEPS_DIR / "3")
    before = _tree_state(run)
    with caplog.at_level(logging.WARNING, logger="egovel_jax.checkpoint"):
        with ckpt.RunCheckpoints(run, read_only=True) as store:
            out = store.restore("latest", model_target=model)
            with pytest.raises(ckpt.DamagedCheckpointError):
                store.restore(3, model_target=model)
    assert out["step"] == 2 and out["progress"] == {"e": 2}
    assert_bit_equal(out["model"], jax.tree.map(lambda x: x + 2, model))
    assert "checkpoint step 3 is damaged" in caplog.text
    assert "restored step 2 instead of the damaged latest step 3" in caplog.text
    assert _tree_state(run) == before  # read-only: nothing moved
    # A writable store (a resumed training run) moves the damaged step aside and goes on.
    with ckpt.RunCheckpoints(run) as store:
        assert store.restore("latest", model_target=model)["step"] == 2
        assert store.all_steps() == [1, 2]
        _save_all(store, model, [(3, 0.5)])
        assert store.all_steps() == [2, 3]
    moved = [p.name for p in (run / ckpt.DAMAGED_DIR).iterdir()]
    assert len(moved) == 1 and moved[0].startswith("3-")


def test_every_step_damaged_is_an_error(rng, tmp_path):
    model = jax.tree.map(jnp.asarray, random_tree(rng)["batch_stats"])
    with ckpt.RunCheckpoints(tmp_path) as store:
        _save_all(store, model, [(1, 1.0), (2, 2.0)])
    for step in (tmp_path / ckpt.STEPS_DIR).iterdir():
        _flip_one_bit(step)
    with ckpt.RunCheckpoints(tmp_path, read_only=True) as store:
        with pytest.raises(ckpt.DamagedCheckpointError, match="every checkpoint is damaged"):
            store.restore("latest", model_target=model)


def test_norm_stats_and_config_metadata_round_trip(tmp_path):
    norm = NormStats(
        cube_scale=np.array([1 / 3, 7e-5, 123.456], np.float32),
        velocity_min=np.array([-5.1, -2.2, -0.3], np.float32),
        velocity_max=np.array([6.0, 2.5, 0.35], np.float32),
    )
    config = {"name": "x", "model": {"k": [3, 3]}, "seed": 0}
    ckpt.save_run_metadata(tmp_path, config, norm)
    stored, back = ckpt.load_run_metadata(tmp_path)
    assert stored == config
    for a, b in zip(norm, back, strict=True):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    (tmp_path / ckpt.NORM_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="norm_stats.json"):
        ckpt.load_run_metadata(tmp_path)
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        ckpt.RunCheckpoints(tmp_path / "nothing", read_only=True)


TINY_MODEL = ModelConfig(
    name="tiny", num_blocks=1, block_channels=4, extractor_channels=4, head_channels=2,
    spatial_kernel=(3, 3), dropout_rate=0.1,
)  # fmt: skip
TINY = I.RunConfig(
    "tiny", TINY_MODEL, I.TrainConfig(batch_size=8, learning_rate=1e-2, epochs=1, patience=10)
)


@pytest.fixture(scope="module")
def one_epoch_run(tmp_path_factory):
    source = D.synthetic_source(40, (4, 8, 8), seed=0)
    run = T.train(TINY, source, tmp_path_factory.mktemp("ck") / "run", seed=0, progress=False)
    return source, run


def test_trained_model_restores_exactly(one_epoch_run):
    _, run = one_epoch_run
    loaded = I.load_trained_model(run.run_dir, which="latest")
    assert_bit_equal(loaded.params, as_numpy(run.final.params))
    assert_bit_equal(loaded.batch_stats, as_numpy(run.final.batch_stats))
    assert loaded.config == run.final.config and loaded.graphdef == run.final.graphdef
    assert ckpt.norm_equal(loaded.norm, run.final.norm)


def test_checkpoint_from_another_config_fails_clearly(one_epoch_run):
    source, run = one_epoch_run
    wider = I.RunConfig(
        "tiny-wide",
        ModelConfig(**{**TINY_MODEL.to_dict(), "name": "tiny-wide", "block_channels": 6}),
        TINY.train,
    )
    with pytest.raises(ckpt.ConfigMismatchError) as e:
        T.train(wider, source, run.run_dir, seed=0, resume=True, progress=False)
    msg = str(e.value)
    assert (
        "'tiny'" in msg
        and "'tiny-wide'" in msg
        and "model.block_channels: checkpoint 4, requested 6" in msg
    )
    with pytest.raises(ckpt.ConfigMismatchError, match="seed"):
        T.train(TINY, source, run.run_dir, seed=1, resume=True, progress=False)
    with pytest.raises(ckpt.ConfigMismatchError, match=r"'tiny'.*'cpu'"):
        I.load_trained_model(run.run_dir, expected_config="cpu")
    # A run directory whose config.json was swapped for another config's: the arrays on disk
    # no longer fit the model it describes, and restoring says so instead of loading garbage.
    stored = json.loads((run.run_dir / ckpt.CONFIG_FILE).read_text())
    stored["model"]["block_channels"] = 6
    (run.run_dir / ckpt.CONFIG_FILE).write_text(json.dumps(stored))
    try:
        with pytest.raises(ckpt.CheckpointError, match="does not match"):
            I.load_trained_model(run.run_dir)
    finally:
        stored["model"]["block_channels"] = 4
        (run.run_dir / ckpt.CONFIG_FILE).write_text(json.dumps(stored))


def test_resume_refuses_other_normalisation(one_epoch_run):
    source, run = one_epoch_run
    other = D.synthetic_source(40, (4, 8, 8), seed=5)
    with pytest.raises(ckpt.CheckpointError, match="normalisation"):
        T.train(TINY, other, run.run_dir, seed=0, resume=True, progress=False)


def test_the_sha256_record_catches_a_flip_orbax_restores_silently(rng, tmp_path):
    """Why the record exists: orbax reads a step with one flipped bit in an array's data file
    without complaint; with the record the same step is refused."""
    model = {"w": jnp.asarray(rng.standard_normal((64, 64)), jnp.float32)}
    for keep_record in (False, True):
        run = tmp_path / str(keep_record)
        with ckpt.RunCheckpoints(run) as store:
            store.save(1, model=model, train={"step": jnp.int32(1)}, progress={}, val_loss=1.0)
        data = run / ckpt.STEPS_DIR / "1" / "model" / "ocdbt.process_0" / "d"
        _flip_one_bit(data)
        if not keep_record:
            shutil.rmtree(run / ckpt.CHECKSUMS_DIR)
        with ckpt.RunCheckpoints(run, read_only=True) as store:
            if keep_record:
                with pytest.raises(ckpt.DamagedCheckpointError, match="SHA-256 mismatch"):
                    store.restore(1, model_target=model)
            else:
                w = np.asarray(store.restore(1, model_target=model)["model"]["w"])
                assert np.sum(w != np.asarray(model["w"])) == 1  # one wrong value, no error
