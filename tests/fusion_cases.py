"""Shared cases of the fusion tests: an IMU stream without radar frames, velocity sources of
known faults, and the never-hurts bound (docs/design.md §10). Used by test_fusion_matrix.py and
test_imu_noise_floor.py.
"""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np

from egovel_jax.sim import SimConfig
from egovel_jax.sim.generate import SequenceSimulator

DURATION = 24.0
SEQUENCE = "outdoors_run0"


def _imu_case(config: SimConfig, sequence: str = SEQUENCE):
    """A duck-typed sequence (calib, imu, stamps) and the radar truth, without radar frames."""
    sim = SequenceSimulator(sequence, config)
    imu, _ = sim.imu()
    gt, _, _ = sim.groundtruth()
    truth = sim.radar_kinematics(sim.radar_times)
    v_radar = truth.R_world_sensor.transpose(0, 2, 1) @ truth.velocity[..., None]
    seq = types.SimpleNamespace(
        name=sequence,
        calib=sim.calib,
        imu=imu,
        radar_timestamps=sim.t0 + sim.radar_times,
        path=Path("/nonexistent"),
        groundtruth=gt,
    )
    return seq, v_radar[..., 0]


def _source(kind: str, truth: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    n = truth.shape[0]
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    if kind == "honest":
        return truth + rng.normal(0, 0.05, truth.shape), 0.05**2 * eye.copy()
    if kind == "biased":  # a forward-speed bias the covariance does not know of
        return truth + np.array([0.3, 0, 0]) + rng.normal(0, 0.05, truth.shape), 0.05**2 * eye
    if kind == "overconfident":  # sigma 0.15 claimed as 0.02
        return truth + rng.normal(0, 0.15, truth.shape), 0.02**2 * eye.copy()
    if kind == "outlier_bursts":
        z = truth + rng.normal(0, 0.05, truth.shape)
        for start in (20, 55, 90):
            z[start : start + 3] += rng.normal(0, 3.0, (3, 3))
        return z, 0.05**2 * eye.copy()
    if kind in ("far_off", "fails_later"):  # a network on foreign data: ~10 m/s on a walk
        z = truth + np.array([9.0, -1.0, 0.5]) + rng.normal(0, 1.0, truth.shape)
        if kind == "fails_later":  # right for 3 s (the filter starts from it), then off
            z[:15] = truth[:15] + rng.normal(0, 0.05, (15, 3))
        return z, 0.3**2 * eye.copy()
    if kind == "dropout":
        z = truth + rng.normal(0, 0.05, truth.shape)
        z[40:45] = np.nan
        return z, 0.05**2 * eye.copy()
    raise ValueError(kind)


def _assert_never_hurts(summary: dict, pairs, case: str):
    imu = np.asarray(summary["imu_only"]["mae"])
    for fused, source in pairs:
        mae = np.asarray(summary[fused]["mae"])
        bound = 1.1 * np.minimum(np.asarray(summary[source]["mae"]), imu) + 0.02
        assert np.all(mae <= bound), f"{case}: {fused} MAE {mae} > bound {bound} (imu {imu})"
