"""`--set` overrides of the run config (docs/training.md): typed parsing, refusals, recording in
the run's config.json, and resume conflicts."""

import json
from pathlib import Path

import pytest

from egovel_jax import checkpoint as ckpt
from egovel_jax import dataset as D
from egovel_jax import inference as I
from egovel_jax import overrides as O
from egovel_jax import train as T
from egovel_jax.nn.config import ModelConfig

TINY_MODEL = ModelConfig(
    name="tiny", num_blocks=1, block_channels=4, extractor_channels=4, head_channels=2,
    spatial_kernel=(3, 3), dropout_rate=0.1,
)  # fmt: skip
TINY = I.RunConfig(
    "tiny", TINY_MODEL, I.TrainConfig(batch_size=8, learning_rate=1e-2, epochs=1, patience=10)
)


def test_overrides_parse_to_the_fields_types():
    parsed = O.parse_overrides(
        [
            "train.learning_rate=1e-3",
            "model.block_channels=16",
            "model.kernel_size=5,5",
            "model.padding=(zero, circular)",
            "train.grad_clip_norm=none",
            "train.augment_global_phase=false",
            "train.loss=beta_nll",
            "cube.range_bins=64",
            "model.range_bins=None",
        ]
    )
    assert parsed == {
        "train.learning_rate": 1e-3,
        "model.block_channels": 16,
        "model.kernel_size": (5, 5),
        "model.padding": ("zero", "circular"),
        "train.grad_clip_norm": None,
        "train.augment_global_phase": False,
        "train.loss": "beta_nll",
        "cube.range_bins": 64,
        "model.range_bins": None,
    }
    assert type(parsed["train.learning_rate"]) is float
    assert type(parsed["model.block_channels"]) is int
    assert O.parse_overrides(["train.grad_clip_norm=2"]) == {"train.grad_clip_norm": 2.0}
    run = O.apply_overrides(I.get_config("cpu"), parsed)
    assert run.train.learning_rate == 1e-3 and run.train.grad_clip_norm is None
    assert run.model.block_channels == 16 and run.model.kernel_size == (5, 5)
    assert run.cube.range_bins == 64 and run.name == "cpu"
    assert run.train.batch_size == I.get_config("cpu").train.batch_size  # the rest untouched


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("train.batch_size=abc", r"train\.batch_size=abc: expected int, got 'abc'"),
        ("train.batch_size=1.5", r"train\.batch_size=1\.5: expected int, got '1\.5'"),
        ("train.learning_rate=fast", r"expected float, got 'fast'"),
        ("train.grad_clip_norm=off", r"train\.grad_clip_norm=off: expected float or None"),
        ("train.augment_global_phase=maybe", r"expected bool \(true/false\), got 'maybe'"),
        ("model.kernel_size=3", r"model\.kernel_size=3: expected a tuple \(int, int\)"),
    ],
)
def test_values_not_of_the_fields_type_are_refused(item, expected):
    with pytest.raises(O.OverrideError, match=expected):
        O.parse_overrides([item])


def test_unknown_keys_and_malformed_items_are_refused():
    with pytest.raises(O.OverrideError, match=r"TrainConfig has no field 'learnin_rate'.*"):
        O.parse_overrides(["train.learnin_rate=1e-3"])
    with pytest.raises(O.OverrideError, match=r"--set optim\.lr: unknown key.*'cube', 'model'"):
        O.parse_overrides(["optim.lr=1e-3"])
    with pytest.raises(O.OverrideError, match=r"expected SECTION\.FIELD=VALUE"):
        O.parse_overrides(["train.learning_rate"])
    with pytest.raises(O.OverrideError, match="given twice"):
        O.parse_overrides(["train.beta=0.1", "train.beta=0.2"])
    # The dataclasses' own checks are reported against the key.
    with pytest.raises(O.OverrideError, match=r"train\.learning_rate=-1\.0: .*must be > 0"):
        O.apply_overrides(TINY, O.parse_overrides(["train.learning_rate=-1"]))


def test_cli_parses_set_and_refuses_bad_values(capsys):
    from experiments import train as cli

    base = ["--config", "cpu", "--data", "d.h5", "--out", "o"]
    args = cli.parse_args(base + ["--set", "train.learning_rate=1e-3", "model.block_channels=16"])
    assert args.overrides == {"train.learning_rate": 1e-3, "model.block_channels": 16}
    assert cli.parse_args(base).overrides == {}
    for bad, words in [
        ("train.batch_size=abc", ["train.batch_size", "int", "'abc'"]),
        ("train.nope=1", ["train.nope", "TrainConfig has no field 'nope'"]),
        ("train.patience=0", ["train.patience", ">= 1"]),
    ]:
        with pytest.raises(SystemExit) as e:
            cli.parse_args(base + ["--set", bad])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert all(w in err for w in words), err


@pytest.fixture(scope="module")
def overridden_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "overridden"
    source = D.synthetic_source(40, (4, 8, 8), seed=0)
    overrides = {"train.learning_rate": 5e-3, "train.grad_clip_norm": 1.0}
    result = T.train(TINY, source, out, seed=0, overrides=overrides, progress=False)
    return out, source, result


def test_overrides_are_recorded_in_the_run_config(overridden_run):
    out, _, result = overridden_run
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["overrides"] == {"train.learning_rate": 5e-3, "train.grad_clip_norm": 1.0}
    assert cfg["train"]["learning_rate"] == 5e-3 and cfg["train"]["grad_clip_norm"] == 1.0
    assert result.epochs_completed == 1
    # The run's model loads as any other.
    assert I.load_trained_model(out).config.name == "tiny"


def test_resume_accepts_the_same_tuple_override_and_refuses_another(tmp_path):
    """config.json stores a tuple field as a list and `with_defaults` returns it as a tuple: the
    same `--set cube.alias_hypotheses=-1,-2` agrees with either form; another value does not."""
    run_config = O.apply_overrides(I.get_config("cpu"), {"cube.alias_hypotheses": (-1, -2)})
    as_json = json.loads(json.dumps(run_config.to_dict()))
    assert as_json["cube"]["alias_hypotheses"] == [-1, -2]
    for stored in (as_json, I.with_defaults(as_json)):
        O.check_resume_overrides(tmp_path, stored, {"cube.alias_hypotheses": (-1, -2)})
        with pytest.raises(ckpt.ConfigMismatchError, match="cube.alias_hypotheses: the run has"):
            O.check_resume_overrides(tmp_path, stored, {"cube.alias_hypotheses": (-1,)})


def test_resume_refuses_conflicting_overrides_and_keeps_recorded_ones(overridden_run, capsys):
    out, source, _ = overridden_run
    with pytest.raises(ckpt.ConfigMismatchError) as e:
        T.train(TINY, source, out, seed=0, resume=True,
                overrides={"train.learning_rate": 1e-2}, progress=False)  # fmt: skip
    msg = str(e.value)
    assert "train.learning_rate: the run has 0.005, --set asks for 0.01" in msg
    assert "config.json" in msg and "another --out" in msg
    # Without --set the recorded overrides apply again; an agreeing one and a longer run are
    # fine (train.epochs may change on resume, as --epochs).
    again = T.train(TINY, source, out, seed=0, resume=True, progress=False)
    assert again.epochs_completed == 1
    longer = T.train(TINY, source, out, seed=0, resume=True, progress=False,
                     overrides={"train.learning_rate": 5e-3, "train.epochs": 2})  # fmt: skip
    assert longer.epochs_completed == 2
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["overrides"]["train.epochs"] == 2 and cfg["train"]["learning_rate"] == 5e-3

    # The command line reports the conflict in one line and exit code 2, before reading data.
    from experiments import train as cli

    data = out.parent / "d.h5"
    data.write_bytes(b"")
    argv = ["--config", "cpu", "--data", str(data), "--out", str(out), "--resume",
            "--set", "train.learning_rate=0.5"]  # fmt: skip
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "train.learning_rate: the run has 0.005, --set asks for 0.5" in err
    assert "Traceback" not in err
    assert Path(out / "config.json").exists()
