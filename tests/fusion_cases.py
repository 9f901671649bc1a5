"""Shared cases of the fusion tests: an IMU stream without radar frames, velocity sources of
known faults, and the never-hurts bound (docs/design.md §10). Used by test_fusion_matrix.py and
test_imu_noise_floor.py.
"""

from __future__ import annotations

import numpy as np

from egovel_jax.sim import SimConfig, imu_only_sequence

DURATION = 24.0
SEQUENCE = "outdoors_run0"


def _imu_case(config: SimConfig, sequence: str = SEQUENCE):
    """A sequence without radar frames (calib, imu, stamps, poses) and the radar truth."""
    return imu_only_sequence(sequence, config)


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
