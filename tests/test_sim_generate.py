"""Simulated sequences on disk: the Coloradar layout, read back by the real reader.

docs/design.md §3 (the layout), §9 (the simulator).
"""

import json

import numpy as np
import pytest

from egovel_jax.coloradar import open_sequence
from egovel_jax.coloradar.layout import SIM_TRUTH_FILE
from egovel_jax.dataset import PAPER_SPLITS
from egovel_jax.groundtruth import radar_velocity
from egovel_jax.sim import (
    SequenceSimulator,
    SimConfig,
    default_set,
    default_set_bytes,
    generate,
    read_truth,
    simulate_sequence,
    write,
)
from egovel_jax.sim.generate import TEST_SEQUENCES, TRAIN_SEQUENCES, VAL_SEQUENCES
from egovel_jax.sim.scene import build_scene, place_route


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    res = simulate_sequence("edgar_army5", root, SimConfig(duration=1.0), progress=False)
    return root, res


def test_written_folder_reads_back(written):
    root, res = written
    assert res.path == root / "edgar_army_run5" and not res.reused and res.frames == 5
    seq = open_sequence(res.path)
    assert seq.source == "sim" and seq.name == "edgar_army_run5"
    assert seq.num_frames == 5 and seq.radar_timestamps.size == 5
    for t in (seq.radar_timestamps, seq.imu.timestamps, seq.groundtruth.timestamps):
        assert np.all(np.diff(t) > 0)
        assert 1.5e9 < t[0] < 1.7e9  # Unix seconds (2021)
    assert np.median(np.diff(seq.radar_timestamps)) == pytest.approx(0.2, abs=2e-3)
    assert np.median(np.diff(seq.imu.timestamps)) == pytest.approx(0.005, rel=1e-3)
    assert np.median(np.diff(seq.groundtruth.timestamps)) == pytest.approx(0.1, rel=1e-2)
    assert seq.imu.timestamps.size == pytest.approx(3.0 * 200, abs=2)  # [-1 s, duration + 1 s]
    assert seq.groundtruth.timestamps.size == pytest.approx(2.0 * 10, abs=1)
    assert seq.groundtruth.timestamps[0] < seq.radar_timestamps[0]
    assert seq.groundtruth.timestamps[-1] > seq.radar_timestamps[-1]
    frame = seq.adc_frame(0)
    assert frame.shape == (12, 16, 16, 256) and frame.dtype == np.complex64
    assert (res.path / "cascade/adc_samples/data/frame_0.bin").stat().st_size == 3_145_728
    raw = seq.adc_frame_raw(2)
    assert 4 < raw.astype(float).std() < 200  # noise of 8 counts plus returns and coupling
    assert np.abs(raw).max() < 32767  # no clipping
    # The calib folder beside it is the simulator's (with real channel errors).
    assert not np.allclose(seq.calib.phase_frequency.phase_calibration, 1.0)
    assert seq.calib.heatmap is not None
    truth = read_truth(res.path)
    assert truth["metadata"]["sequence"] == "edgar_army_run5"
    np.testing.assert_array_equal(truth["radar_timestamps"], seq.radar_timestamps)
    np.testing.assert_array_equal(truth["imu_timestamps"], seq.imu.timestamps)
    assert truth["num_paths"].shape == (5,) and truth["num_ghost_paths"].min() > 0


def test_file_contents_are_the_simulator_output(written):
    root, res = written
    sim = SequenceSimulator("edgar_army5", SimConfig(duration=1.0))
    seq = open_sequence(res.path)
    np.testing.assert_array_equal(np.asarray(seq.adc_frame_raw(3)), sim.adc_frame(3))
    imu, _ = sim.imu()
    np.testing.assert_array_equal(seq.imu.accel, imu.accel)  # repr round-trips exactly
    np.testing.assert_array_equal(seq.imu.timestamps, imu.timestamps)


def test_reuse_force_and_parameter_mismatch(written, monkeypatch):
    root, res = written
    mtime = (res.path / SIM_TRUTH_FILE).stat().st_mtime_ns
    again = simulate_sequence("edgar_army_run5", root, SimConfig(duration=1.0), progress=False)
    assert again.reused and (res.path / SIM_TRUTH_FILE).stat().st_mtime_ns == mtime
    with pytest.raises(FileExistsError, match="other parameters.*duration.*--force"):
        simulate_sequence("edgar_army5", root, SimConfig(duration=1.4), progress=False)
    with pytest.raises(ValueError, match="channel_errors=False"):
        simulate_sequence("outdoors2", root, SimConfig(channel_errors=False), progress=False)
    # A sequence written by an older simulator is not reused either.
    monkeypatch.setattr(generate, "SIM_VERSION", "0")
    with pytest.raises(FileExistsError, match="other parameters.*sim_version.*--force"):
        simulate_sequence("edgar_army5", root, SimConfig(duration=1.0), progress=False)
    monkeypatch.undo()
    # Written before a config field existed: reused where the field's default is asked for.
    real_read = write.read_truth

    def older(path):
        truth = dict(real_read(path))
        meta = json.loads(json.dumps(truth["metadata"]))
        del meta["config"]["speed_scale"], meta["config"]["radar"]["floor_paths"]
        return {**truth, "metadata": meta}

    monkeypatch.setattr(write, "read_truth", older)
    again = simulate_sequence("edgar_army5", root, SimConfig(duration=1.0), progress=False)
    assert again.reused
    with pytest.raises(FileExistsError, match="other parameters.*config"):
        simulate_sequence("edgar_army5", root, SimConfig(duration=1.0, speed_scale=1.2),
                          progress=False)  # fmt: skip
    monkeypatch.undo()
    (root / "outdoors_run3").mkdir()
    with pytest.raises(FileExistsError, match="not a simulated sequence"):
        simulate_sequence("outdoors3", root, SimConfig(duration=1.0), progress=False)
    # No half-written folder was left behind by the failed calls.
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


def test_groundtruth_velocity_from_written_poses_matches_analytic(tmp_path):
    """egovel_jax.groundtruth on the written 10 Hz poses vs the simulator's exact velocity."""
    res = simulate_sequence(
        "longboard2",
        tmp_path,
        SimConfig.noiseless(duration=1.6, moving_objects=False),
        progress=False,
    )
    seq = open_sequence(res.path)
    truth = read_truth(res.path)
    v_exact = truth["radar_velocity"]
    assert np.linalg.norm(v_exact, axis=1).min() > 2.5  # a longboard ride: not trivial
    # Interpolating noise-free poses: only the cubic spline's derivative error at 10 Hz.
    v_interp = radar_velocity(
        seq.groundtruth, seq.calib.T_base_cascade, seq.radar_timestamps, cutoff_hz=None
    )
    assert np.abs(v_interp - v_exact).max() < 0.02
    # Longer, in memory: the default 1 Hz smoothing fit away from the ends of the poses.
    sim = SequenceSimulator("longboard2", SimConfig.noiseless(duration=8.0))
    gt, _, _ = sim.groundtruth()
    v_fit = radar_velocity(gt, sim.calib.T_base_cascade, sim.t0 + sim.radar_times)
    v_true = sim.radar_kinematics(sim.radar_times).velocity_sensor
    inner = slice(5, -5)
    assert np.sqrt(np.mean((v_fit[inner] - v_true[inner]) ** 2)) < 0.05


def test_walking_groundtruth_velocity_is_the_smoothed_truth():
    """With SLAM noise on, the fitted GT velocity is close to the truth up to the gait."""
    sim = SequenceSimulator("outdoors0", SimConfig(duration=6.0, moving_objects=False))
    gt, _, _ = sim.groundtruth()
    stamps = sim.t0 + sim.radar_times
    v_fit = radar_velocity(gt, sim.calib.T_base_cascade, stamps)
    v_exact = sim.radar_kinematics(sim.radar_times).velocity_sensor
    err = (v_fit - v_exact)[5:-5]
    # The 1 Hz fit removes the ~2 Hz hand bob (about 0.1-0.2 m/s), mostly along z.
    assert np.sqrt(np.mean(err**2)) < 0.25
    assert np.sqrt(np.mean(err[:, 0] ** 2)) < 0.12


def test_determinism_and_run_dependence():
    a = SequenceSimulator("outdoors1", SimConfig(duration=1.0))
    b = SequenceSimulator("outdoors1", SimConfig(duration=1.0))
    c = SequenceSimulator("outdoors2", SimConfig(duration=1.0))
    fa = a.adc_frame(1)
    np.testing.assert_array_equal(fa, b.adc_frame(1))
    assert not np.array_equal(fa, c.adc_frame(1))
    np.testing.assert_array_equal(a.imu()[0].accel, b.imu()[0].accel)
    # Same world for every run of a place: the static points over an arc interval depend on
    # (place, seed) only, not on the run; the moving objects do depend on the run.
    route = place_route("outdoors", 0)
    s1 = build_scene("outdoors", 0, route, 100.0, 130.0, np.random.default_rng(1), 5.0)
    s2 = build_scene("outdoors", 0, route, 100.0, 130.0, np.random.default_rng(2), 5.0)
    s3 = build_scene(
        "outdoors", 1, place_route("outdoors", 1), 100.0, 130.0, np.random.default_rng(1), 5.0
    )
    np.testing.assert_array_equal(s1.static.position, s2.static.position)
    assert s1.static.position.shape != s3.static.position.shape or not np.allclose(
        s1.static.position, s3.static.position
    )
    assert not np.array_equal(s1.moving.s0, s2.moving.s0)
    with pytest.raises(ValueError, match="duration"):
        SequenceSimulator("outdoors1", SimConfig(duration=0.0))


def test_default_set_is_the_papers_split():
    names = [n for n, _ in default_set()]
    assert len(names) == 24 and len(set(names)) == 24
    assert set(TEST_SEQUENCES) == {
        "outdoors_run0",
        "longboard_run2",
        "longboard_run5",
        "edgar_army_run5",
    }
    assert {n.rsplit("_run", 1)[0] for n in TRAIN_SEQUENCES} == {
        "longboard",
        "edgar_army",
        "ec_hallways",
        "outdoors",
    }
    # The dataset's splits are exactly what the default set provides.
    assert set(PAPER_SPLITS["train"]) == set(TRAIN_SEQUENCES)
    assert set(PAPER_SPLITS["val"]) == set(VAL_SEQUENCES)
    assert set(PAPER_SPLITS["test"]) == set(TEST_SEQUENCES)
    # The test sequences at the paper's lengths (Table I), and their routes are long enough
    # (SequenceSimulator raises otherwise); the disk plan of docs/simulator.md: 12.1 GB.
    durations = dict(default_set())
    paper = {"outdoors_run0": 100, "longboard_run2": 170, "longboard_run5": 170}
    for name, at_least in (paper | {"edgar_army_run5": 150}).items():
        assert durations[name] >= at_least
        sim = SequenceSimulator(name, SimConfig(duration=durations[name], moving_objects=False))
        assert sim.num_frames == 5 * at_least
    frames = sum(SequenceSimulator.frame_count(SimConfig(duration=d)) for _, d in default_set())
    assert frames == 20 * 45 + 500 + 2 * 850 + 750
    assert default_set_bytes() == frames * 3_145_728 < 12.5e9
    with pytest.raises(ValueError, match="duration_scale"):
        default_set(0.0)


def test_interrupted_run_leaves_nothing_that_reads_as_complete(tmp_path):
    calls = []

    def interrupt(n):
        calls.append(n)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as a Ctrl-C between frames would

    with pytest.raises(KeyboardInterrupt):
        simulate_sequence(
            "ec_hallways1",
            tmp_path,
            SimConfig(duration=1.0),
            progress=False,
            progress_callback=interrupt,
        )
    assert not (tmp_path / "ec_hallways_run1").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["calib"]  # no partial folder left behind
    res = simulate_sequence("ec_hallways1", tmp_path, SimConfig(duration=1.0), progress=False)
    assert not res.reused and open_sequence(res.path).num_frames == 5


def test_default_set_refuses_a_disk_too_small(tmp_path, monkeypatch):
    from collections import namedtuple

    from egovel_jax.sim import sets as generate

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(generate.shutil, "disk_usage", lambda p: usage(0, 0, 10**9))
    with pytest.raises(OSError, match=r"needs 12.1 GB more.*1.0 GB free"):
        generate.simulate_default_set(tmp_path, progress=False)
    assert not list(tmp_path.iterdir())  # refused before writing anything
