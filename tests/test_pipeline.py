"""End to end on a tiny simulated set: simulate -> dataset -> train -> fuse, files checked.

One module-scoped fixture pays for simulation and training once; every check reads its outputs.
"""

from __future__ import annotations

import csv
import json

import jax
import numpy as np
import pytest

from egovel_jax import dataset, sigma_calibration
from egovel_jax import inference as I
from egovel_jax import train as T
from egovel_jax.fusion import (
    CALIBRATED_METHOD,
    CLASSICAL_METHODS,
    FILTER_METHODS,
    GUIDED_METHODS,
    METHODS,
)
from egovel_jax.fusion_outputs import format_table
from egovel_jax.nn.config import ModelConfig
from egovel_jax.radar import CubeConfig
from egovel_jax.sim import SimConfig, simulate_sequence
from egovel_jax.source_noise import SourceNoise, calibrate_from_dataset

TINY = I.RunConfig(
    "tiny-pipeline",
    ModelConfig(
        name="tiny-pipeline",
        num_blocks=1,
        block_channels=4,
        extractor_channels=4,
        head_channels=2,
        spatial_kernel=(3, 3),
    ),
    I.TrainConfig(batch_size=8, learning_rate=1e-3, epochs=2, patience=5, grad_clip_norm=1.0),
    CubeConfig(range_bins=32, angle_bins=24),
)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    names = {
        "train": ["outdoors_run1", "longboard_run0"],
        "val": ["outdoors_run7"],
        "test": ["outdoors_run0"],
    }
    for split, ns in names.items():
        for n in ns:
            # 5 s of validation: Doppler LSQ needs 10 good frames there for its covariance fit
            duration = {"train": 2.0, "val": 5.0, "test": 3.0}[split]
            simulate_sequence(n, root, SimConfig(duration=duration), progress=False)
    ds_path = dataset.build_dataset(
        root / "ds.h5",
        {s: [root / n for n in ns] for s, ns in names.items()},
        cube_configs=(TINY.cube,),
        progress=False,
    )
    with dataset.open_dataset(ds_path, cube_config=TINY.cube) as src:
        T.train(TINY, src, root / "run", progress=False)
    calibrate_from_dataset(ds_path, root / "run", progress=False)
    sigma_calibration.calibrate_run(
        root / "run", [str(root / "outdoors_run7")], sigma_calibration.FitConfig(steps=3),
        progress=False,
    )  # fmt: skip
    out = root / "out"
    from experiments.evaluate import EvaluateArgs, run

    summary = run(EvaluateArgs((str(root / "outdoors_run0"),), root / "run", out, False))
    return summary, out, root


ALL = (*METHODS, CALIBRATED_METHOD, *CLASSICAL_METHODS, *GUIDED_METHODS)  # with a sigma map


def test_fuse_outputs(pipeline):
    _, out, _ = pipeline
    d = out / "outdoors_run0"
    summary = json.loads((d / "fuse.json").read_text())
    assert summary["sequence"] == "outdoors_run0" and summary["source"] == "sim"
    assert summary["frames"] == 15 and summary["target_source"] == "truth"
    assert list(summary["methods"]) == list(ALL)
    for name in (*FILTER_METHODS, "cvrdcnet", "doppler_lsq_ekf", *GUIDED_METHODS):
        m = summary["methods"][name]
        assert all(np.isfinite(m["mae"])) and all(np.isfinite(m["mse"])) and "nll" in m
    for f in ("velocity.png", "network_sigma.png", "nees.png", "calibration.png"):
        assert (d / f).stat().st_size > 10_000
    for name in (*METHODS, "doppler_lsq_ekf", "cvrdcnet_lsq_ekf", "groundtruth"):
        tum = np.loadtxt(d / "trajectories" / f"{name}.tum")
        assert tum.shape == (15, 8)
        np.testing.assert_allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-5)
    assert "cvrdcnet_ekf_vm_sigma" in format_table(summary)


def test_evaluate_tables(pipeline):
    summary, out, _ = pipeline
    table = (out / "table.md").read_text()
    for name in ALL:
        assert f"| outdoors_run0 | sim | {name} |" in table
    with open(out / "table.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == list(ALL)
    mae = summary["sequences"]["outdoors_run0"]["methods"]["cvrdcnet"]["mae"]
    np.testing.assert_allclose([float(rows[0][f"mae_{a}"]) for a in "xyz"], mae)
    assert "*paper (Coloradar)*" in table  # outdoors_run0 is a paper test sequence


def test_metrics_equal_a_recomputation_from_estimates_csv(pipeline):
    _, out, _ = pipeline
    d = out / "outdoors_run0"
    summary = json.loads((d / "fuse.json").read_text())
    with open(d / "estimates.csv") as f:
        rows = list(csv.DictReader(f))
    for name in ALL:
        r = [x for x in rows if x["method"] == name]
        v = np.array([[float(x[k]) for k in ("vx", "vy", "vz")] for x in r])
        gt = np.array([[float(x[k]) for k in ("gt_vx", "gt_vy", "gt_vz")] for x in r])
        e = v - gt
        e = e[np.all(np.isfinite(e), axis=1)]  # doppler_lsq reports failed frames as NaN
        np.testing.assert_allclose(summary["methods"][name]["mae"], np.abs(e).mean(0), atol=2e-6)
        np.testing.assert_allclose(summary["methods"][name]["mse"], (e**2).mean(0), atol=2e-6)
        sig = np.array([[float(x[k]) for k in ("sx", "sy", "sz")] for x in r])
        sig = sig[np.all(np.isfinite(sig), axis=1) & np.all(np.isfinite(v - gt), axis=1)]
        np.testing.assert_allclose(summary["methods"][name]["mean_sigma"], sig.mean(0), atol=2e-6)


# --- accuracy: these fail on a wrong extrinsic, input scale or sign -----------------------------


def test_network_in_fusion_sees_the_training_input(pipeline):
    """fusion's cube path equals the dataset's (a scaled or differently formed cube fails)."""
    from egovel_jax import coloradar
    from egovel_jax.source_predictions import network_predictions

    _, _, root = pipeline
    model = I.load_trained_model(root / "run")
    seq = coloradar.open_sequence(root / "outdoors_run0")
    mean, cov = network_predictions(seq, model, progress=False)
    with dataset.open_dataset(root / "ds.h5", cube_config=TINY.cube) as ds:
        rows = ds.split_rows["test"]
        ref_mean, ref_cov = I.predict(model, ds.cubes(rows), batch_size=8)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-3, atol=1e-7)


def _softplus(x):
    return np.log1p(np.exp(x))


def test_predict_maps_the_head_to_physical_units_by_the_stored_min_max(pipeline):
    """`predict`'s un-normalisation against what min-max normalisation means, not a copy of its
    formula. With the heads' weights zeroed the network outputs its biases on every frame: a mean
    bias of 0 must come out as the training labels' minimum and 1 as their maximum (read from
    norm_stats.json as JSON), and a covariance bias whose L_n is known in closed form
    (cholesky_from_raw: L = diag(softplus(d) + eps) U, U unit lower, U_ij = b tanh(u_ij / b)) as
    Sigma_ij = span_i span_j Sigma_n,ij, the covariance of v = v_min + span v_n."""
    _, _, root = pipeline
    model = I.load_trained_model(root / "run")
    stored = json.loads((root / "run" / "norm_stats.json").read_text())
    vmin = np.asarray(stored["velocity_min"], np.float64)
    vmax = np.asarray(stored["velocity_max"], np.float64)
    with dataset.open_dataset(root / "ds.h5", cube_config=TINY.cube) as ds:
        train_v = ds.velocity[ds.split_rows["train"]]
        cubes = ds.cubes(ds.split_rows["test"][:5])
    np.testing.assert_allclose(vmin, train_v.min(0), atol=1e-6)  # the training split's extremes
    np.testing.assert_allclose(vmax, train_v.max(0), atol=1e-5)
    d, u = np.array([0.3, -1.2, 2.0]), np.array([0.7, -0.4, 1.5])
    cfg = model.config
    lower = np.eye(3)
    lower[1, 0], lower[2, 0], lower[2, 1] = cfg.cov_offdiag_bound * np.tanh(
        u / cfg.cov_offdiag_bound
    )
    L_n = np.diag(_softplus(d) + cfg.cov_diag_eps) @ lower
    span = vmax - vmin
    expected_cov = np.outer(span, span) * (L_n @ L_n.T)
    for mean_bias, expected_mean in ((0.0, vmin), (1.0, vmax)):
        params = jax.tree.map(np.asarray, model.params)
        params["mean_linear"] = {
            "w": np.zeros_like(params["mean_linear"]["w"]),
            "b": np.full(3, mean_bias, np.float32),
        }
        params["cov_linear"] = {
            "w": np.zeros_like(params["cov_linear"]["w"]),
            "b": np.concatenate([d, u]).astype(np.float32),
        }
        mean, cov = I.predict(model._replace(params=params), cubes, batch_size=8)
        np.testing.assert_allclose(mean, np.broadcast_to(expected_mean, mean.shape), atol=1e-5)
        np.testing.assert_allclose(cov, np.broadcast_to(expected_cov, cov.shape), rtol=1e-4)


def test_classical_methods_are_accurate_against_the_simulator_truth(pipeline):
    """outdoors_run0 is a 1-1.5 m/s walk in a static world: cm/s-level errors."""
    summary, _, _ = pipeline
    m = summary["sequences"]["outdoors_run0"]["methods"]
    assert np.all(np.asarray(m["doppler_lsq"]["mae"]) < 0.06), m["doppler_lsq"]["mae"]
    assert np.all(np.asarray(m["doppler_lsq_ekf"]["mae"]) < 0.04), m["doppler_lsq_ekf"]["mae"]
    # unfolded by an untrained network: where its wraps lose inliers the detector's are kept
    assert np.all(np.asarray(m["cvrdcnet_lsq"]["mae"]) < 0.06), m["cvrdcnet_lsq"]["mae"]
    assert np.all(np.asarray(m["cvrdcnet_lsq_ekf"]["mae"]) < 0.04), m["cvrdcnet_lsq_ekf"]["mae"]


def test_fusion_never_hurts(pipeline):
    """doppler_lsq_ekf and cvrdcnet_lsq_ekf per axis <= 1.1 x min(input, imu_only) + 0.02.

    The tiny network here is untrained and the run 3 s long, so the filter started from its
    first second cannot yet have converged; the network methods are checked on 24 s runs in
    test_fusion_matrix.py.
    """
    summary, out, _ = pipeline
    m = summary["sequences"]["outdoors_run0"]["methods"]
    imu = np.asarray(m["imu_only"]["mae"])
    for fused, source in (("doppler_lsq_ekf", "doppler_lsq"), ("cvrdcnet_lsq_ekf", "cvrdcnet_lsq")):
        bound = 1.1 * np.minimum(np.asarray(m[source]["mae"]), imu) + 0.02
        assert np.all(np.asarray(m[fused]["mae"]) <= bound), (fused, m[fused]["mae"], bound)


def test_the_fusion_bound_is_reported_as_recomputed_here(pipeline):
    """fuse.json, summary.json and table.md report the bound of every fused method (five here:
    the run has a sigma map and the classical methods ran), and it agrees with a recomputation."""
    summary, out, _ = pipeline
    seq = summary["sequences"]["outdoors_run0"]
    m, reported = seq["methods"], seq["fusion_bound"]
    imu = np.asarray(m["imu_only"]["mae"])
    inputs = {"doppler_lsq_ekf": "doppler_lsq", "cvrdcnet_lsq_ekf": "cvrdcnet_lsq"}
    inputs |= {f: "cvrdcnet" for f in ALL if "_ekf_vm" in f}
    within = 0
    for fused, source in inputs.items():
        bound = 1.1 * np.minimum(np.asarray(m[source]["mae"]), imu) + 0.02
        ok = np.asarray(m[fused]["mae"]) <= bound
        np.testing.assert_allclose(reported["methods"][fused]["bound"], bound)
        assert reported["methods"][fused]["within"] == ok.tolist()
        within += int(ok.sum())
    assert (reported["cases"], reported["within"]) == (15, within)
    total = summary["fusion_bound"]
    assert (total["cases"], total["within"], len(total["misses"])) == (15, within, 15 - within)
    assert json.loads((out / "outdoors_run0" / "fuse.json").read_text())["fusion_bound"] == reported
    assert f"{within} of 15 method-axis cases" in (out / "table.md").read_text()


def test_sigma_map_is_stored_with_the_run_and_fused(pipeline):
    """calibrate_run writes sigma_map.json (map + before/after consistency) and fusion then
    runs cvrdcnet_ekf_vm_sigma_cal: the network's Sigma through that map, scale 1."""
    summary, out, root = pipeline
    stored = json.loads((root / "run" / sigma_calibration.FILE_NAME).read_text())
    assert set(stored["report"]) >= {"before", "after", "objective", "sequences"}
    assert stored["report"]["objective"]["end"] <= stored["report"]["objective"]["start"]
    m = summary["sequences"]["outdoors_run0"]["methods"]
    assert CALIBRATED_METHOD in m and np.all(np.isfinite(m[CALIBRATED_METHOD]["mae"]))
    fuse = json.loads((out / "outdoors_run0" / "fuse.json").read_text())
    assert CALIBRATED_METHOD in fuse["methods"]


def test_source_noise_is_fitted_and_reported(pipeline):
    summary, out, root = pipeline
    noise = SourceNoise.load(root / "run")
    assert noise.origin == "ds.h5:val"
    cov = noise.report["lsq_coverage_1sigma_after"]
    assert all(0.5 <= c <= 0.9 for c in cov), cov
    fuse = json.loads((out / "outdoors_run0" / "fuse.json").read_text())
    assert fuse["source_noise"]["origin"] == "ds.h5:val"
    assert fuse["config"]["init"] == "data" and fuse["imu_preset"] == "3dm-gx5-25"
    assert fuse["conventions"]["array_phase_sign"] == 1
    assert fuse["methods"]["doppler_lsq_ekf"]["filter"]["frames_applied"] > 10
    # the network's error correlation, fitted on the validation run's consecutive frames
    tau = np.asarray(noise.network_correlation_time)
    assert tau.shape == (3,) and np.all(tau >= 0.19)  # at least one frame of 0.2 s
    from egovel_jax import coloradar

    dt = np.median(np.diff(coloradar.open_sequence(root / "outdoors_run0").radar_timestamps))
    np.testing.assert_allclose(
        fuse["source_noise"]["network_inflation"], np.maximum(1.0, tau / dt), rtol=1e-3
    )
    # fitted and stored, applied only with --correlated-noise both (not the default)
    assert np.all(np.asarray(noise.lsq_correlation_time) >= 0)
    assert fuse["config"]["correlated_noise"] == "network"
    np.testing.assert_allclose(fuse["source_noise"]["lsq_inflation"], 1.0)


def test_fuse_cli_runs_the_classical_and_guided_methods_when_asked(pipeline, tmp_path):
    from experiments.fuse import main

    _, _, root = pipeline
    seq, run = str(root / "outdoors_run0"), str(root / "run")
    args = ["--seq", seq, "--checkpoint", run, "--out", str(tmp_path), "--no-progress"]
    assert main([*args, "--classical"]) == 0
    fuse = json.loads((tmp_path / "outdoors_run0" / "fuse.json").read_text())
    assert list(fuse["methods"]) == list(ALL)
    assert set(fuse["fusion_bound"]["methods"]) >= {"doppler_lsq_ekf", "cvrdcnet_lsq_ekf"}
