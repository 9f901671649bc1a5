"""The filter's problem for one sequence (docs/fusion.md): what `egovel_jax.fusion` runs.

`FuseConfig` (the settings of `experiments.fuse`), the IMU-radar extrinsics from the calib, the
IMU noise model (a datasheet preset raised to the stream's own floor), the sources' correlation
inflation, the filter's parameters with the robust rules, and `filter_problem`: the inputs, the
start (from the data, or the exact state behind `init="groundtruth"`) and which frames carry a
measurement. `_start_sigma` and `_widen_start` pick and widen the start shared by the methods.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from . import coloradar, ekf, groundtruth
from .coloradar import layout
from .ekf import FilterParams
from .ekf.imu_presets import (
    MIN_SAMPLES_FOR_FLOOR,
    ImuNoisePreset,
    bias_scale_from_floor,
    imu_preset,
    white_noise_from_data,
)
from .source_noise import SourceNoise

log = logging.getLogger("egovel_jax.fusion")
DEFAULT_NOISE = SourceNoise()
#: rad, the tilt standard deviation of a filter started from the data (`filter_problem`).
DATA_INIT_TILT_STD = 0.03

#: `FuseConfig.correlated_noise`: which sources get their correlation-time inflation.
CORRELATED_NOISE_MODES = ("network", "both", "off")
#: `FuseConfig.imu_noise`: the white densities from the preset raised to the stream's floor, or
#: the preset alone.
IMU_NOISE_MODES = ("data", "preset")
#: `FuseConfig.init`: the filter's start from the ground truth or from the data.
INIT_MODES = ("groundtruth", "data")


@dataclasses.dataclass(frozen=True)
class FuseConfig:
    """Filter settings of `fuse_sequence`.

    Attributes:
        init: "data" (`ekf.init_from_data`: attitude from the accelerometer, velocity from the
            first second of measurements; what a user of real data has) or "groundtruth" (the
            paper's setting: the exact state of the first IMU sample).
        imu: the IMU noise preset of the filter (`ekf.imu_presets`, from datasheets).
        imu_noise: "data" (default): each white density at least what the sequence's own IMU
            stream shows (`ekf.imu_presets.white_noise_from_data`: vibration and a noisier
            unit than the preset's raise it); "preset": the datasheet preset alone.
        robust: the robust fusion rules (`ekf.ROBUST_DEFAULTS`: per-axis Huber update, online
            noise scale, source health); False gives the paper's plain EKF with its
            chi-square gate.
        fixed_sigma: m/s, R = fixed_sigma^2 I for `cvrdcnet_ekf_vm`; None: the per-axis
            variance of the network's validation residuals (`source_noise.json` of the run).
        network_cov_scale: multiplies the network's Sigma_k in `cvrdcnet_ekf_vm_sigma`; None:
            the scale fitted on validation data.
        batch_size: frames per network call.
        update: the radar update of every filter method (`ekf.run_filter`'s `update`: "ekf",
            "iekf" or "ukf"; docs/filter_updates.md).
        correlated_noise: whose covariances are inflated by their errors' correlation time
            (`source_noise.json`, docs/fusion.md): "network" (default), "both" (Doppler LSQ
            too) or "off". Doppler LSQ's correlation comes from the scene, so our validation
            scenes' figure need not hold on other data: opt-in.
    """

    init: str = "data"
    imu: str = "3dm-gx5-25"
    imu_noise: str = "data"
    robust: bool = True
    fixed_sigma: float | None = None
    network_cov_scale: float | None = None
    batch_size: int = 8
    update: str = "ekf"
    correlated_noise: str = "network"

    def __post_init__(self):
        choices = {
            "update": ekf.UPDATES,
            "init": INIT_MODES,
            "correlated_noise": CORRELATED_NOISE_MODES,
            "imu_noise": IMU_NOISE_MODES,
        }
        for name, allowed in choices.items():
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"FuseConfig.{name}: expected one of {allowed}, found {value!r}")
        imu_preset(self.imu)  # raises on an unknown name, listing the known ones
        for name in ("fixed_sigma", "network_cov_scale"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"FuseConfig.{name}: expected > 0 or None, found {v}")


def imu_radar_extrinsics(calib: coloradar.Calib) -> tuple[np.ndarray, np.ndarray]:
    """(R_IR, p_IR): the radar pose in the IMU frame, T_imu_radar = T_base_imu^-1 T_base_cascade."""
    R_bi, p_bi = calib.T_base_imu.rotation, np.asarray(calib.T_base_imu.translation)
    R_bc, p_bc = calib.T_base_cascade.rotation, np.asarray(calib.T_base_cascade.translation)
    return R_bi.T @ R_bc, R_bi.T @ (p_bc - p_bi)


def _imu_truth_at(seq: coloradar.Sequence, t: float):
    """(q_WI xyzw, v_W, p_W) of the IMU at stamp t: simulator truth if present, else poses."""
    truth_file = seq.path / layout.SIM_TRUTH_FILE
    if truth_file.is_file():
        with np.load(truth_file) as z:
            ti = z["imu_timestamps"]
            k = int(np.argmin(np.abs(ti - t)))
            if abs(ti[k] - t) < 1e-6:
                return z["imu_quaternion_xyzw"][k], z["imu_velocity"][k], z["imu_position"][k]
    kin = groundtruth.sensor_kinematics(seq.groundtruth, seq.calib.T_base_imu, np.array([t]))
    q = Rotation.from_matrix(kin.R_world_sensor[0]).as_quat()
    return q, kin.v_world_sensor[0], kin.p_world_sensor[0]


class FilterProblem(NamedTuple):
    """What `ekf.run_filter` needs for one sequence, plus which frames carry a measurement."""

    inputs: ekf.FilterInputs
    init: ekf.FilterInit
    params: FilterParams
    valid: np.ndarray  # (N,) frames with a finite measurement and covariance
    t0: float  # Unix s of the first IMU sample used; filter stamps are relative to it


def imu_noise_model(seq: coloradar.Sequence, cfg: FuseConfig) -> ImuNoisePreset:
    """The filter's IMU noise model for `seq`: the preset, with its white densities raised to
    the stream's own floor when `cfg.imu_noise == "data"` (`white_noise_from_data`), and its
    biases scaled by how much noisier than the preset the quietest gyro axis is
    (`bias_scale_from_floor`: a unit of a lower grade than the preset)."""
    preset = imu_preset(cfg.imu)
    if cfg.imu_noise == "preset":
        return preset
    imu = seq.imu
    if imu.timestamps.size < MIN_SAMPLES_FOR_FLOOR:
        log.warning(
            "%s: %d IMU samples, fewer than the %d the data floor needs; the %s preset's "
            "densities are used as they are",
            seq.name, imu.timestamps.size, MIN_SAMPLES_FOR_FLOOR, preset.name,
        )  # fmt: skip
        return preset
    gyro_floor, accel_floor = white_noise_from_data(imu.timestamps, imu.gyro, imu.accel)
    scale = bias_scale_from_floor(preset, gyro_floor)
    return preset.with_floor(gyro_floor, accel_floor).with_bias_scale(scale)


def _imu_noise_report(seq: coloradar.Sequence, cfg: FuseConfig) -> dict:
    """The white densities the filter used, per axis, and where they came from (fuse.json)."""
    used, preset = imu_noise_model(seq, cfg), imu_preset(cfg.imu)
    vec = lambda x: [float(v) for v in np.broadcast_to(x, (3,))]  # noqa: E731
    return {
        "mode": cfg.imu_noise,
        "gyro_noise_density": vec(used.gyro_noise_density),
        "accel_noise_density": vec(used.accel_noise_density),
        "preset_gyro_noise_density": float(preset.gyro_noise_density),
        "preset_accel_noise_density": float(preset.accel_noise_density),
        # the factor on the preset's turn-on biases and bias random walks (1: the preset's)
        "bias_scale": float(used.gyro_bias_std / preset.gyro_bias_std),
    }


def source_inflation(
    seq: coloradar.Sequence, noise: SourceNoise, cfg: FuseConfig, source: str = "network"
) -> np.ndarray:
    """(3, 3) factors sqrt(f_i f_j) on a source's covariance, f = max(1, tau_i / dt): its
    errors' correlation time over the sequence's median radar frame interval
    (`SourceNoise.network_inflation`, or `lsq_inflation` for source="lsq"; 1 where the noise
    file has no correlation fit or `cfg.correlated_noise` leaves the source out)."""
    if source not in ("network", "lsq"):
        raise ValueError(f"source: expected 'network' or 'lsq', found {source!r}")
    if cfg.correlated_noise == "off" or (source == "lsq" and cfg.correlated_noise != "both"):
        return np.ones((3, 3))
    t = np.asarray(seq.radar_timestamps, np.float64)
    dt = float(np.median(np.diff(t))) if t.size > 1 else np.nan
    if not (np.isfinite(dt) and dt > 0):
        return np.ones((3, 3))
    f = np.sqrt(noise.lsq_inflation(dt) if source == "lsq" else noise.network_inflation(dt))
    return f[:, None] * f[None, :]


def filter_params(
    seq: coloradar.Sequence,
    cfg: FuseConfig,
    noise: SourceNoise = DEFAULT_NOISE,
    imu: ImuNoisePreset | None = None,
) -> FilterParams:
    """The filter's parameters for `seq`: extrinsics from its calib, the IMU preset, the
    sources' noise models, and the robust rules (network-covariance mode; `run_methods` derives
    the fixed-R mode). `imu`: `imu_noise_model(seq, cfg)`, when the caller already has it."""
    R_IR, p_IR = imu_radar_extrinsics(seq.calib)
    fixed = (
        np.diag(noise.network_variance) * source_inflation(seq, noise, cfg)
        if cfg.fixed_sigma is None
        else cfg.fixed_sigma**2 * np.eye(3)
    )
    scale = noise.network_cov_scale if cfg.network_cov_scale is None else cfg.network_cov_scale
    return ekf.make_params(
        **(imu_noise_model(seq, cfg) if imu is None else imu).filter_kwargs(),
        **(ekf.ROBUST_DEFAULTS if cfg.robust else {}),
        R_imu_radar=R_IR,
        p_imu_radar=p_IR,
        measurement_covariance=fixed,
        network_cov_scale=scale,
        network_cov_weight=1.0,
    )


def filter_problem(
    seq: coloradar.Sequence,
    mean: np.ndarray,
    cov: np.ndarray,
    cfg: FuseConfig,
    noise: SourceNoise = DEFAULT_NOISE,
) -> FilterProblem:
    """Filter inputs, initial state and parameters (network-covariance mode) for `seq`.

    The filter starts at the IMU sample at or before the first radar frame; stamps are taken
    relative to it, since float32 cannot hold Unix seconds to a microsecond. With
    `cfg.init == "data"` the initial velocity comes from these measurements.
    """
    imu, t_radar = seq.imu, seq.radar_timestamps
    i0 = max(int(np.searchsorted(imu.timestamps, t_radar[0], side="right")) - 1, 0)
    t0 = float(imu.timestamps[i0])
    ok = np.all(np.isfinite(mean), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    inputs = ekf.make_filter_inputs(
        imu.timestamps[i0:] - t0,
        imu.gyro[i0:],
        imu.accel[i0:],
        t_radar - t0,
        np.where(ok[:, None], mean, 0.0),
        np.where(ok[:, None, None], cov, np.eye(3)),
        ok,
    )
    imu_model = imu_noise_model(seq, cfg)  # the stream's floor, once for the model and the start
    params = filter_params(seq, cfg, noise, imu_model)
    if cfg.robust and cfg.init == "groundtruth":
        # Started from the truth the filter is a reference from the first frame: no warm-up.
        params = params._replace(health_warmup=params.health_warmup * 0.0)
    if cfg.init == "groundtruth":
        q, v, p = _imu_truth_at(seq, t0)
        init = ekf.init_from_groundtruth(q, v, p, **imu_model.init_kwargs())
    else:
        # Levelling on a moving platform: walking and riding accelerations in the first
        # half second tilt the accelerometer's gravity by up to ~0.1 rad, so P0 says so (a P0
        # that is too sure of the tilt makes good measurements look bad).
        init = ekf.init_from_data(
            params._replace(network_cov_weight=params.network_cov_weight * 0.0),
            inputs,
            tilt_std=DATA_INIT_TILT_STD,
            **imu_model.init_kwargs(),
        )
    return FilterProblem(inputs, init, params, ok, t0)


def _start_sigma(t: np.ndarray, mean: np.ndarray, cov: np.ndarray, window: float = 1.0) -> float:
    """A source's claimed sigma (m/s, median over frames and axes) in the first `window` s, if
    its frame-to-frame changes there are credible for it, else inf.

    Credible: on every axis the median |z_k+1 - z_k| is within 3 sqrt(2) sigma + 0.2 m/s
    (white noise of that sigma, plus what a walking or riding platform's speed changes in
    0.2 s). A source
    that folds or fails (Doppler LSQ aliasing on the longboard) jumps by far more; one that
    claims a sigma it has not got does too. Fewer than 3 valid frames: inf.
    """
    ok = np.all(np.isfinite(mean), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    if not ok.any():
        return np.inf
    use = ok & (t <= t[ok][0] + window)
    if use.sum() < 3:
        return np.inf
    sigma = float(np.median(np.sqrt(np.diagonal(cov[use], axis1=1, axis2=2))))
    jump = float(np.max(np.median(np.abs(np.diff(mean[use], axis=0)), axis=0)))  # worst axis
    return sigma if jump <= 3.0 * np.sqrt(2.0) * sigma + 0.2 else np.inf


def _widen_start(init: ekf.FilterInit, a: ekf.FilterInit, b: ekf.FilterInit) -> ekf.FilterInit:
    """`init` with a velocity standard deviation at least the largest difference between the
    start velocities from two sources (`a`, `b`).

    When the sources disagree on the start, the chosen one may be the wrong one (a classical
    estimate folded by Doppler aliasing is as smooth as a right one); a start as uncertain as
    the disagreement lets each filter method's own source pull the state in its first frames
    instead of distrusting it against a confident, wrong start.
    """
    d = float(np.max(np.abs(np.asarray(a.state.v_W) - np.asarray(b.state.v_W))))
    P = np.asarray(init.P).copy()
    std = np.sqrt(np.diagonal(P)[3:6])
    P[3:6, 3:6] = np.diag(np.maximum(std, d) ** 2)
    return init._replace(P=jnp.asarray(P, dtype=init.P.dtype))
