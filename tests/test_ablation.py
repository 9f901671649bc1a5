"""The realism ablation (`experiments.ablate_realism`): one effect switched per run from the same
seed, the cost's sign, the files it writes, and refused arguments. Simulation and fusion are
stubbed (each is tested where it lives); the stub is a known function of the switched field."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from egovel_jax.sim import SimConfig
from experiments import ablate_realism as A


def _fake_score(name, label, change, args, work):
    """MAE of a method = 0.1 + 0.05 per effect that is on (multipath, extrinsic_error), and a
    world term that moves with the seed: a known answer for every variant."""
    config = SimConfig(duration=args.duration, seed=args.seed)._replace(**change)
    mae = 0.1 + 0.05 * config.multipath + 0.05 * config.extrinsic_error + 0.01 * config.seed
    return {"doppler_lsq": {"mae": [mae, 2 * mae, 0.0], "mae_poses": None}}


def test_each_effect_is_switched_alone_from_the_reference_seed():
    variants = dict(A._variants(("multipath", "extrinsic_error"), seed=4))
    assert variants == {
        "reference": {},
        "multipath": {"multipath": False},  # on by default: the ablation switches it off
        "extrinsic_error": {"extrinsic_error": True},  # off by default: switched on
        A.SEED_YARDSTICK: {"seed": 5},
    }
    # Every effect name is a SimConfig switch whose default is the opposite of the ablation's.
    for field, value in A.EFFECTS.items():
        assert getattr(SimConfig(), field) is (not value)


def test_cost_is_what_the_effect_adds(tmp_path, monkeypatch):
    monkeypatch.setattr(A, "_score", _fake_score)
    args = A.AblationArgs(seqs=("outdoor0",), checkpoint=tmp_path, out=tmp_path / "out",
                          duration=1.0, effects=("multipath", "extrinsic_error"),
                          progress=False)  # fmt: skip
    monkeypatch.setattr(A, "require_checkpoint", lambda p: None)
    result = A.run(args)
    costs = {r["effect"]: r["cost"] for r in result["costs"]}
    # Both effects add 0.05 to x (and 0.1 to y) whichever way the ablation switched them.
    np.testing.assert_allclose(costs["multipath"], [0.05, 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(costs["extrinsic_error"], [0.05, 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(costs[A.SEED_YARDSTICK], [0.01, 0.02, 0.0], atol=1e-12)
    saved = json.loads((tmp_path / "out" / "ablation.json").read_text())
    assert set(saved["runs"]["outdoors_run0"]) == {"reference", "multipath", "extrinsic_error",
                                                   A.SEED_YARDSTICK}  # fmt: skip
    table = (tmp_path / "out" / "ablation.md").read_text()
    assert "| multipath | +0.050 / +0.100 / +0.000 |" in table
    assert "| *reference MAE* | 0.150 / 0.300 / 0.000 |" in table
    assert not any(p.name.startswith("ablation-") for p in (tmp_path / "out").iterdir())


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="--effects: unknown \\['thermal_noise'\\]"):
        A.AblationArgs(effects=("thermal_noise",))
    with pytest.raises(ValueError, match="--duration"):
        A.AblationArgs(duration=0.0)


def test_a_killed_ablation_continues_from_its_finished_runs(tmp_path, monkeypatch):
    """ablation.json is rewritten after every run; the same command again scores only the runs
    still missing, and a file made with other arguments is not reused."""
    calls, killed = [], []

    def score(name, label, change, args, work):
        calls.append(label)
        if label == "extrinsic_error" and not killed:
            killed.append(label)
            raise RuntimeError("killed")  # stopped during the second run, the first time
        return _fake_score(name, label, change, args, work)

    monkeypatch.setattr(A, "_score", score)
    monkeypatch.setattr(A, "require_checkpoint", lambda p: None)
    args = A.AblationArgs(seqs=("outdoor0",), checkpoint=tmp_path, out=tmp_path / "out",
                          duration=1.0, effects=("extrinsic_error",), progress=False)  # fmt: skip
    with pytest.raises(RuntimeError, match="killed"):
        A.run(args)
    saved = json.loads((tmp_path / "out" / "ablation.json").read_text())
    assert list(saved["runs"]["outdoors_run0"]) == ["reference"]  # the finished run survived
    calls.clear()
    result = A.run(args)
    assert calls == ["extrinsic_error", A.SEED_YARDSTICK]  # the reference is not run again
    costs = {r["effect"]: r["cost"] for r in result["costs"]}
    np.testing.assert_allclose(costs["extrinsic_error"], [0.05, 0.1, 0.0], atol=1e-12)
    # Another duration: nothing is reused.
    calls.clear()
    A.run(dataclasses.replace(args, duration=2.0))
    assert calls == ["reference", "extrinsic_error", A.SEED_YARDSTICK]
