"""Cube-only training sets (`egovel_jax.cube_dataset`): contents against an independent
recomputation, splits and statistics, resumption after a kill, randomised simulators, errors."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from egovel_jax import cube_dataset as cd
from egovel_jax.dataset import BatchSource, DatasetError
from egovel_jax.radar import CubeConfig, make_cube_fn
from egovel_jax.sim import SequenceSimulator


def tiny_plan():
    return cd.training_plan(train_frames=4, val_frames=2, duration=0.4, seed=5)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("cubes") / "cubes.h5"
    plan = tiny_plan()
    cd.simulate_cube_dataset(out, plan, workers=1, progress=False)
    return out, plan


def test_plan_randomises_each_sequence_and_keeps_test_worlds_out():
    plan = cd.training_plan(train_frames=2000, val_frames=400, duration=40.0)
    assert sum(p.split == "train" for p in plan) == 10 and sum(p.split == "val" for p in plan) == 2
    levels = [p.config.adc_scale for p in plan]
    assert min(levels) >= 0.2 and max(levels) <= 5.0 and len(set(levels)) == len(plan)
    assert len({p.config.radar.noise_std for p in plan}) == len(plan)
    assert len({p.config.seed for p in plan}) == len(plan) and min(p.config.seed for p in plan) > 0
    assert {p.name for p in plan} <= set(cd.TRAIN_RUNS) | set(cd.VAL_RUNS)
    assert len({p.config.imu_mounting for p in plan}) > 1
    speeds = [p.config.speed_scale for p in plan]
    assert min(speeds) >= 0.8 and max(speeds) <= 1.3 and len(set(speeds)) == len(plan)
    train = [p for p in plan if p.split == "train"]
    assert sum(p.name.startswith("longboard") for p in train) == 0.4 * len(train)


def test_stored_cubes_are_the_frame_normalised_network_input(built):
    out, plan = built
    with cd.CubeDataset(out) as ds:
        assert isinstance(ds, BatchSource)
        assert ds.cube_shape == (128, 16, 64) and ds.cube_config == CubeConfig.cpu()
        assert ds.num_frames("train") == 4 and ds.num_frames("val") == 2
        # Recompute sequence 1 (train) independently: simulator -> cube -> divide by RMS.
        entry = plan[1]
        sim = SequenceSimulator(entry.name, entry.config, calib_seed=entry.calib_seed)
        raw = np.asarray(make_cube_fn(sim.calib, CubeConfig.cpu())(
            np.stack([sim.adc_frame(i) for i in range(sim.num_frames)])))  # fmt: skip
        rms = np.sqrt(np.mean(np.abs(raw.astype(np.complex128)) ** 2, axis=(1, 2, 3)))
        rows = np.flatnonzero(ds.sequence_id == 1)
        got = ds.cubes(rows)
        np.testing.assert_allclose(
            got, raw / rms[:, None, None, None], atol=2e-3 * np.abs(got).max()
        )
        truth = sim.radar_kinematics(sim.radar_times).velocity_sensor
        np.testing.assert_allclose(ds.velocity[rows], truth, rtol=1e-6, atol=1e-6)
        # Velocity statistics from the training split only.
        train_v = ds.velocity[ds.split_rows["train"]]
        np.testing.assert_allclose(ds.norm.velocity_min, train_v.min(axis=0))
        batch = next(ds.batches("val", 2, shuffle=True, seed=1, epoch=3))
        np.testing.assert_allclose(
            batch.velocity, ds.norm.normalise_velocity(ds.velocity[batch.frame_id]), rtol=1e-5
        )
        np.testing.assert_array_equal(batch.cube, ds.cubes(batch.frame_id))


def test_a_killed_build_keeps_finished_sequences_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "c.h5"
    plan = tiny_plan()
    real = cd._simulate_part
    calls = []

    def dies_on_third(job):
        calls.append(job[0])
        if len(calls) == 3:
            raise KeyboardInterrupt  # a kill while simulating the third sequence
        return real(job)

    monkeypatch.setattr(cd, "_simulate_part", dies_on_third)
    with pytest.raises(KeyboardInterrupt):
        cd.simulate_cube_dataset(out, plan, workers=1, progress=False)
    parts = out.with_name(out.name + ".parts")
    finished = sorted(parts.glob("*.h5"))
    assert len(finished) == 2 and not out.exists()
    stamps = {p: p.stat().st_mtime_ns for p in finished}
    # A smaller set from what is finished, parts kept.
    cd.assemble_finished(out, plan, progress=False)
    with cd.CubeDataset(out) as ds:
        assert ds.num_frames("train") + ds.num_frames("val") == 4
    out.unlink()
    monkeypatch.setattr(cd, "_simulate_part", real)
    monkeypatch.setattr(cd.shutil, "rmtree", lambda path: None)  # keep the parts to look at
    cd.simulate_cube_dataset(out, plan, workers=1, progress=False)
    # The finished parts were reused, not simulated again; the missing one was made.
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())
    assert len(list(parts.glob("*.h5"))) == 3 and not list(tmp_path.rglob(".*tmp"))
    with cd.CubeDataset(out) as ds:
        assert ds.num_frames("train") == 4 and ds.num_frames("val") == 2


def test_bad_files_are_refused_with_the_path(tmp_path, built):
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        cd.CubeDataset(tmp_path / "missing.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(DatasetError, match="junk.h5"):
        cd.CubeDataset(junk)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(DatasetError, match="other.h5"):
        cd.CubeDataset(other)
    assert cd.is_cube_dataset(built[0]) and not cd.is_cube_dataset(junk)
    with pytest.raises(FileExistsError, match="already exists"):
        cd.simulate_cube_dataset(built[0], tiny_plan(), workers=1, progress=False)


def test_a_set_with_alias_rows_and_parts_of_another_input(tmp_path, monkeypatch):
    """`--set cube.alias_hypotheses=-1,-2` adds two azimuth rows per range group (the stored
    input's shape and config say so, and the first four groups are the default input's); a
    build never reuses finished parts of another input."""
    import dataclasses

    from experiments.simulate_cubes import parse_args

    args = parse_args(["--out", str(tmp_path / "a.h5"), "--set", "cube.alias_hypotheses=-1,-2"])
    alias = args.cube_config()
    assert alias == dataclasses.replace(CubeConfig.cpu(), alias_hypotheses=(-1, -2))
    for bad in (["--set", "train.epochs=3"], ["--set", "cube.alias_hypotheses=0"]):
        with pytest.raises(SystemExit):
            parse_args(["--out", str(tmp_path / "b.h5"), *bad])
    plan = cd.training_plan(train_frames=2, val_frames=0, duration=0.4, seed=5)[:1]
    out = tmp_path / "alias.h5"
    monkeypatch.setattr(cd.shutil, "rmtree", lambda path: None)  # keep the parts
    cd.simulate_cube_dataset(out, plan, cube_config=alias, workers=1, progress=False)
    with cd.CubeDataset(out) as ds:
        assert ds.cube_config == alias and ds.cube_shape == (32 * 6, 16, 64)
        cubes = ds.cubes(np.arange(ds.num_frames("train")))
    sim = SequenceSimulator(plan[0].name, plan[0].config, calib_seed=plan[0].calib_seed)
    raw = np.asarray(make_cube_fn(sim.calib, CubeConfig.cpu())(sim.adc_frame(0)[None]))[0]
    # the default groups of frame 0, up to the per-frame RMS (which the extra rows change)
    got = cubes[0].reshape(32, 6, 16, 64)[:, :4]
    ref = raw.reshape(32, 4, 16, 64)
    scale = np.vdot(ref, got) / np.vdot(ref, ref)
    np.testing.assert_allclose(got, scale * ref, atol=3e-3 * np.abs(got).max())
    out.unlink()
    with pytest.raises(DatasetError, match="another input"):
        cd.simulate_cube_dataset(out, plan, workers=1, progress=False)  # the default input
    assert not out.exists()
