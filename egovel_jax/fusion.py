"""One sequence end to end: network on every frame, the EKF variants, metrics (docs/design.md §8).

`fuse_sequence` is what `python -m experiments.fuse --seq outdoor0` runs. Methods, all scored at
the radar stamps in the radar frame:

- `imu_only`: the EKF with no radar update (dead reckoning from the initial state);
- `cvrdcnet`: the network's velocity alone (its covariance is scored too);
- `cvrdcnet_ekf_vm`: the EKF fed the network's velocity with a fixed R = sigma^2 I;
- `cvrdcnet_ekf_vm_sigma`: the EKF fed the network's velocity and covariance Sigma_k;
- `cvrdcnet_ekf_vm_sigma_cal` (when the run has a `sigma_map.json`): the same with Sigma_k
  through the per-axis map learned through the filter (`egovel_jax.sigma_calibration`);
- with `classical=True`: `doppler_lsq` (CFAR point cloud -> REVE RANSAC-LSQ, its covariance
  from the residuals; failed frames are NaN, scored as missing) and `doppler_lsq_ekf` (the same
  EKF fed those velocities and covariances, RIO-like);
- with `classical=True` too: `cvrdcnet_lsq` (the same point clouds, fitted on the points
  whose Doppler wrap from the detector's test agrees with the one the network's velocity
  implies, `baselines.guided_doppler_lsq`) and `cvrdcnet_lsq_ekf` (the EKF fed it). The
  network checks the aliasing, the Doppler fit gives the precision.

The filter starts from the data alone by default (`FuseConfig.init = "data"`: attitude from the
accelerometer, velocity from the first second of measurements) or, behind
`init="groundtruth"`, from the exact state (the paper's setting); that set-up, per sequence, is
`egovel_jax.fusion_problem` (re-exported here). Its IMU model is a datasheet
preset (`FuseConfig.imu`), the sources' noise models are fitted on validation data
(`source_noise.json` of the run), and the robust rules (`ekf.ROBUST_DEFAULTS`) keep a source
that is off, overconfident or failing from pulling the state away.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from . import coloradar, ekf, groundtruth, metrics, sigma_calibration
from .coloradar import layout
from .dataset import target_velocity
from .ekf import FilterParams
from .ekf.imu_presets import imu_preset
from .fusion_outputs import write_outputs, write_tum
from .fusion_problem import (  # noqa: F401  (re-exported: the set-up is part of fusion's API)
    CORRELATED_NOISE_MODES,
    DATA_INIT_TILT_STD,
    DEFAULT_NOISE,
    IMU_NOISE_MODES,
    FilterProblem,
    FuseConfig,
    _imu_noise_report,
    _start_sigma,
    _widen_start,
    filter_params,
    filter_problem,
    imu_noise_model,
    imu_radar_extrinsics,
    source_inflation,
)
from .inference import load_trained_model
from .source_noise import SourceNoise
from .source_predictions import doppler_lsq_predictions, network_predictions

log = logging.getLogger("egovel_jax.fusion")
#: `fuse_sequence`'s settings when none are given (frozen: safe to share).
DEFAULT_CONFIG = FuseConfig()

FILTER_METHODS = ("imu_only", "cvrdcnet_ekf_vm", "cvrdcnet_ekf_vm_sigma")
METHODS = ("cvrdcnet", *FILTER_METHODS)
CLASSICAL_METHODS = ("doppler_lsq", "doppler_lsq_ekf")
#: Doppler LSQ with its wraps checked by the network's velocity, alone and fused (with
#: `classical`).
GUIDED_METHODS = ("cvrdcnet_lsq", "cvrdcnet_lsq_ekf")
#: Lower bound of the online noise scale lambda of `cvrdcnet_ekf_vm` (the robust rules' is 1/4).
#: Its fixed R is one number for every frame: the validation MSE times the correlation-time
#: inflation (sigma x 0.89 m/s for a network whose validation MAE is 0.35), so on a sequence
#: where the network does better than on validation the source must be able to earn more trust.
#: Measured on cached predictions of runs/exp_cos10 (docs/fusion.md): `_vm` x on the four
#: default test runs 0.115 / 0.197 / 0.232 / 0.031 -> 0.097 / 0.181 / 0.217 / 0.025 m/s, and the
#: foreign mine 0.106 -> 0.088 (bound 0.097). The network-covariance modes keep 1/4: their scale
#: is calibrated per frame, and 1/16 there cost the foreign ride 0.41 -> 0.46 in x.
FIXED_R_NOISE_SCALE_MIN = 1.0 / 16.0
#: The EKF fed the network's Sigma through the run's learned map (`egovel_jax.sigma_calibration`;
#: only when the run has a `sigma_map.json`).
CALIBRATED_METHOD = "cvrdcnet_ekf_vm_sigma_cal"
#: Each fused method and its instantaneous input, for the fusion bound (`metrics.fusion_bound`).
FUSED_INPUTS = {
    "cvrdcnet_ekf_vm": "cvrdcnet",
    "cvrdcnet_ekf_vm_sigma": "cvrdcnet",
    CALIBRATED_METHOD: "cvrdcnet",
    "doppler_lsq_ekf": "doppler_lsq",
    "cvrdcnet_lsq_ekf": "cvrdcnet_lsq",
}


class MethodEstimate(NamedTuple):
    velocity: np.ndarray  # (N, 3) radar frame, m/s
    covariance: np.ndarray | None  # (N, 3, 3) or None
    radar_position: np.ndarray  # (N, 3) world frame: the radar's trajectory
    radar_quaternion_xyzw: np.ndarray  # (N, 4) q_world_radar
    nees: np.ndarray | None  # (N,) filter NEES of the radar-frame velocity


class FuseResult(NamedTuple):
    sequence: str
    source: str
    target_source: str
    timestamps: np.ndarray  # (N,) Unix s
    truth: np.ndarray  # (N, 3)
    estimates: dict[str, MethodEstimate]
    summary: dict


def _radar_truth_trajectory(seq: coloradar.Sequence, t: np.ndarray):
    truth_file = seq.path / layout.SIM_TRUTH_FILE
    if truth_file.is_file():
        with np.load(truth_file) as z:
            if z["radar_timestamps"].shape == t.shape:
                return z["radar_position"], z["radar_quaternion_xyzw"]
    kin = groundtruth.sensor_kinematics(seq.groundtruth, seq.calib.T_base_cascade, t, outside="nan")
    return kin.p_world_sensor, Rotation.from_matrix(kin.R_world_sensor).as_quat()


def _filter_trajectory(out: ekf.FilterOutputs, R_IR: np.ndarray, p_IR: np.ndarray):
    """Radar position and attitude in the world from the filter's posterior at radar stamps."""
    q_WI = np.asarray(out.radar_state.q_WI, np.float64)
    R_WI = Rotation.from_quat(q_WI)
    p = np.asarray(out.radar_state.p_W, np.float64) + R_WI.apply(p_IR)
    q = (R_WI * Rotation.from_matrix(R_IR)).as_quat()
    return p, q


def _nees(est: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> np.ndarray:
    e = est - truth
    ok = np.all(np.isfinite(e), axis=1)
    out = np.full(e.shape[0], np.nan)
    out[ok] = np.einsum("ni,ni->n", e[ok], np.linalg.solve(cov[ok], e[ok][..., None])[..., 0])
    return out


def _filter_report(out: ekf.FilterOutputs, params: FilterParams) -> dict:
    """How the filter treated a method's source (reported in fuse.json)."""
    healthy = np.asarray(out.radar_source.healthy)
    stepped = np.asarray(out.radar_source.stepped)
    onsets = stepped & ~np.concatenate([np.zeros((1, 3), bool), stepped[:-1]], axis=0)
    return {
        "frames_applied": int(np.asarray(out.radar_applied).sum()),
        "frames_rejected": int(np.asarray(out.radar_rejected).sum()),
        "frames_gated": int(np.asarray(out.radar_gated).sum()),
        "frames_invalid": int(np.asarray(out.radar_invalid).sum()),
        "axis_distrusted_fraction": [float(x) for x in 1.0 - healthy.mean(axis=0)]
        if healthy.size
        else [0.0, 0.0, 0.0],
        # distrust episodes that began with a step of the source (`ekf.robust.step_test`)
        "source_steps": [int(x) for x in onsets.sum(axis=0)],
        "noise_scale_final": [float(x) for x in np.asarray(out.final.source.noise_scale)],
        "noise_scale_bounds": [float(params.noise_scale_min), float(params.noise_scale_max)],
        "mean_nis": float(np.asarray(out.radar_nis)[np.asarray(out.radar_applied)].mean())
        if np.asarray(out.radar_applied).any()
        else None,
        # > 2 sigma: the source's errors are not the white noise the filter assumes.
        "innovation_lag1": metrics.innovation_whiteness(
            out.radar_innovation, out.radar_innovation_cov, out.radar_applied
        ),
    }


def _network_methods(seq, problem: FilterProblem, cfg: FuseConfig, noise: SourceNoise, sigma_map):
    """Parameters and inputs of imu_only and the network's filter methods (`run_methods`)."""
    inputs, base = problem.inputs, problem.params
    fixed_r = base._replace(network_cov_weight=base.network_cov_weight * 0.0)
    if cfg.robust:
        fixed_r = fixed_r._replace(
            noise_scale_min=jnp.minimum(fixed_r.noise_scale_min, FIXED_R_NOISE_SCALE_MIN)
        )
    params = {"imu_only": base, "cvrdcnet_ekf_vm": fixed_r, "cvrdcnet_ekf_vm_sigma": base}
    runs = {name: inputs for name in params}
    runs["imu_only"] = inputs._replace(radar_valid=np.zeros_like(np.asarray(inputs.radar_valid)))
    # The network's correlated errors (fixed R: in filter_params); the map's output likewise.
    inflation = source_inflation(seq, noise, cfg)[None]  # (1, 3, 3) over the frames
    net_cov_in = jnp.asarray(inputs.radar_covariance)
    runs["cvrdcnet_ekf_vm_sigma"] = inputs._replace(
        radar_covariance=net_cov_in * jnp.asarray(inflation, net_cov_in.dtype)
    )
    if sigma_map is not None:
        from .sigma_calibration import apply_map

        params[CALIBRATED_METHOD] = base._replace(
            network_cov_scale=base.network_cov_scale * 0.0 + 1.0
        )
        mapped = apply_map(sigma_map, jnp.asarray(inputs.radar_covariance, jnp.float32))
        runs[CALIBRATED_METHOD] = inputs._replace(
            radar_covariance=mapped * jnp.asarray(inflation, mapped.dtype)
        )
    return params, runs


def _lsq_method(seq, problem: FilterProblem, pair, cfg: FuseConfig, noise):
    """(params, lsq problem) of a filter fed a Doppler-LSQ source (`pair` = calibrated (mean,
    cov)): the network filter's parameters with the source's covariance at scale 1, and the
    inputs with the white-noise equivalent of its correlated errors."""
    base = problem.params
    lsq_cov = pair[1] * source_inflation(seq, noise, cfg, "lsq")[None]
    params = base._replace(network_cov_scale=base.network_cov_scale * 0.0 + 1.0)
    return params, filter_problem(seq, pair[0], lsq_cov, cfg, noise)


def _classical_method(seq, problem: FilterProblem, classical, cfg: FuseConfig, noise, net):
    """`doppler_lsq_ekf`'s parameters, inputs and, from the data, the start it picks.

    Returns (params, inputs, init, start source name). The start is Doppler LSQ's when it
    claims the smaller credible sigma in the first second (`_start_sigma`, on the per-frame
    claims, before the correlation inflation), the network's otherwise, widened to cover both
    (`_widen_start`).
    """
    params, lsq_problem = _lsq_method(seq, problem, classical, cfg, noise)
    init, start_source = problem.init, "cvrdcnet"
    if cfg.init != "data":
        return params, lsq_problem.inputs, init, "groundtruth"
    base = problem.params
    t_radar = seq.radar_timestamps
    net_sigma = _start_sigma(t_radar, net[0], net[1] * float(base.network_cov_scale))
    if _start_sigma(t_radar, *classical) < net_sigma:
        init, start_source = lsq_problem.init, "doppler_lsq"
    return (
        params,
        lsq_problem.inputs,
        _widen_start(init, problem.init, lsq_problem.init),
        start_source,
    )


def _run_filters(seq, params: dict, runs: dict, init, cfg: FuseConfig, truth, reports) -> dict:
    """Each filter method from the one start: its `MethodEstimate`; its report into `reports`."""
    R_IR, p_IR = imu_radar_extrinsics(seq.calib)
    run = ekf.jit_filter(update=cfg.update)
    estimates: dict[str, MethodEstimate] = {}
    for name, prm in params.items():
        start = init
        if cfg.robust and cfg.init == "data":
            start = init._replace(source=ekf.source_from_data(prm, runs[name]))
        out = jax.block_until_ready(run(prm, runs[name], start))
        v = np.asarray(out.radar_velocity, np.float64)
        c = np.asarray(out.radar_velocity_cov, np.float64)
        pos, quat = _filter_trajectory(out, R_IR, p_IR)
        rep = _filter_report(out, prm)
        if name != "imu_only" and (rep["frames_rejected"] or rep["frames_gated"]):
            log.info(
                "%s %s: of %d frames %d rejected (source distrusted), %d gated; axes distrusted "
                "%s of the time; episodes begun by a step of the source %s",
                seq.name,
                name,
                v.shape[0],
                rep["frames_rejected"],
                rep["frames_gated"],
                ", ".join(f"{x:.0%}" for x in rep["axis_distrusted_fraction"]),
                "/".join(str(n) for n in rep["source_steps"]),
            )
        reports[name] = rep
        estimates[name] = MethodEstimate(v, c, pos, quat, _nees(v, c, truth))
    return estimates


def _network_alone(seq, net_mean, net_cov, valid, ref: MethodEstimate, truth) -> MethodEstimate:
    """The network's own estimate; its trajectory integrates its velocity with the attitude of
    the `ekf_vm` filter `ref` (the network measures no attitude)."""
    R_WR = Rotation.from_quat(ref.radar_quaternion_xyzw)
    v_world = R_WR.apply(np.where(valid[:, None], net_mean, ref.velocity))
    dt = np.diff(seq.radar_timestamps)
    pos = np.concatenate(
        [ref.radar_position[:1], ref.radar_position[:1] + np.cumsum(v_world[:-1] * dt[:, None], 0)]
    )
    return MethodEstimate(
        np.where(valid[:, None], net_mean, np.nan),
        net_cov,
        pos,
        ref.radar_quaternion_xyzw,
        _nees(net_mean, net_cov, truth),
    )


def run_methods(
    seq: coloradar.Sequence,
    net_mean: np.ndarray,
    net_cov: np.ndarray,
    truth: np.ndarray,
    cfg: FuseConfig,
    classical: tuple[np.ndarray, np.ndarray] | None = None,
    noise: SourceNoise = DEFAULT_NOISE,
    reports: dict | None = None,
    sigma_map=None,
    guided: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, MethodEstimate]:
    """Run the filter variants and assemble every method's estimates.

    All filter methods (imu_only included) start from one state, so that each is compared with
    dead reckoning from the same start. With `cfg.init == "data"` its velocity comes from the
    first second of the source that claims the smaller sigma there and whose frame-to-frame
    changes are credible for it (`_start_sigma`): the network or, when it runs, Doppler LSQ.

    Args:
        classical: (mean, cov) of `doppler_lsq_predictions`, to add the two classical methods;
            its covariance is calibrated with `noise` first.
        noise: the sources' noise models (`SourceNoise.load(run_dir)`).
        reports: if given, filled with each filter method's `_filter_report`.
        sigma_map: the run's `sigma_calibration.SigmaMap`, to add `cvrdcnet_ekf_vm_sigma_cal`
            (the network's Sigma through the map, scale 1).
        guided: (mean, cov) of Doppler LSQ unfolded by the network (`doppler_lsq_predictions`
            with a prior), to add `cvrdcnet_lsq` and `cvrdcnet_lsq_ekf`; needs `classical`.
            The same estimator on the same clouds, so Doppler LSQ's calibration and
            correlation time apply to it.
    """
    if guided is not None and classical is None:
        raise ValueError("guided: the network-unfolded Doppler LSQ comes with `classical`")
    reports = {} if reports is None else reports
    problem = filter_problem(seq, net_mean, net_cov, cfg, noise)
    params, runs = _network_methods(seq, problem, cfg, noise, sigma_map)
    init = problem.init
    start_source = "groundtruth" if cfg.init == "groundtruth" else "cvrdcnet"
    if classical is not None:
        classical = (classical[0], noise.calibrate_lsq(classical[1]))
        lsq_params, lsq_inputs, init, start_source = _classical_method(
            seq, problem, classical, cfg, noise, (net_mean, net_cov)
        )
        params["doppler_lsq_ekf"], runs["doppler_lsq_ekf"] = lsq_params, lsq_inputs
    if guided is not None:
        guided = (guided[0], noise.calibrate_lsq(guided[1]))
        g_params, g_problem = _lsq_method(seq, problem, guided, cfg, noise)
        params["cvrdcnet_lsq_ekf"], runs["cvrdcnet_lsq_ekf"] = g_params, g_problem.inputs
    reports["init_source"] = start_source
    reports["init_velocity_std"] = float(np.sqrt(np.asarray(init.P)[3, 3]))
    estimates = _run_filters(seq, params, runs, init, cfg, truth, reports)
    estimates["cvrdcnet"] = _network_alone(
        seq, net_mean, net_cov, problem.valid, estimates["cvrdcnet_ekf_vm"], truth
    )
    ref = estimates["cvrdcnet_ekf_vm"]
    for name, pair in (("doppler_lsq", classical), ("cvrdcnet_lsq", guided)):
        if pair is not None:  # no trajectory of its own: an instantaneous estimate
            mean, cov = pair
            estimates[name] = MethodEstimate(
                mean, cov, ref.radar_position * np.nan, ref.radar_quaternion_xyzw,
                _nees(mean, cov, truth),
            )  # fmt: skip
    order = METHODS + ((CALIBRATED_METHOD,) if sigma_map is not None else ())
    order += CLASSICAL_METHODS if classical is not None else ()
    order += GUIDED_METHODS if guided is not None else ()
    return {m: estimates[m] for m in order}


def pose_target(seq: coloradar.Sequence) -> np.ndarray:
    """The pose-derived target: what real data can be scored against (docs/design.md §5, §8).

    The 10 Hz base poses through the ground-truth smoothing spline (`groundtruth`), moved to the
    radar by the calib's T_base_cascade and evaluated at the radar stamps, in the radar frame:
    `dataset.target_velocity(seq, "poses")`, the same target a real sequence is trained and
    scored on. Frames the poses do not cover are NaN (not scored).
    """
    v, ok, _ = target_velocity(seq, "poses")
    return np.where(ok[:, None], v, np.nan)


def summarise(
    estimates: dict[str, MethodEstimate],
    truth: np.ndarray,
    poses: np.ndarray | None = None,
) -> dict:
    """Per method: `metrics.error_metrics` (and `uncertainty_metrics` where it has a covariance)
    against `truth`, plus `mse_poses`, `mae_poses` and `frames_poses` against the pose-derived
    target `poses` (`pose_target`) when given.

    On simulated data `truth` is the simulator's exact velocity and the two columns differ by
    the pose target's own error (the spline's low-pass of the motion, the SLAM noise, and what
    the calib files do not say); on real data both are the poses and `mae_poses` equals `mae`.
    """
    out = {}
    for name, e in estimates.items():
        m = metrics.error_metrics(e.velocity, truth)
        if poses is not None:
            p = metrics.error_metrics(e.velocity, poses)
            m |= {"mse_poses": p["mse"], "mae_poses": p["mae"], "frames_poses": p["frames"]}
        if e.covariance is not None:
            m |= metrics.uncertainty_metrics(e.velocity, e.covariance, truth)
        out[name] = m
    return out


def fuse_sequence(
    sequence: str | Path,
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    cfg: FuseConfig = DEFAULT_CONFIG,
    *,
    classical: bool = False,
    progress: bool = True,
) -> FuseResult:
    """Run every method on one sequence and (if `out_dir`) write the outputs.

    Args:
        classical: also run `doppler_lsq`, `doppler_lsq_ekf`, `cvrdcnet_lsq` and
            `cvrdcnet_lsq_ekf` (as `experiments.evaluate`).
    """
    seq = coloradar.open_sequence(sequence)
    model = load_trained_model(run_dir)
    truth, truth_ok, target_source = target_velocity(seq)
    truth = np.where(truth_ok[:, None], truth, np.nan)
    poses = truth if target_source == "poses" else pose_target(seq)
    net_mean, net_cov = network_predictions(
        seq, model, batch_size=cfg.batch_size, progress=progress
    )
    lsq = (
        doppler_lsq_predictions(seq, velocity_prior=net_mean, progress=progress)
        if classical
        else {}
    )
    noise = SourceNoise.load(run_dir)
    reports: dict = {}
    sigma_map = sigma_calibration.load(run_dir)
    estimates = run_methods(
        seq, net_mean, net_cov, truth, cfg, lsq.get("doppler_lsq"), noise, reports,
        sigma_map=sigma_map, guided=lsq.get("cvrdcnet_lsq"),
    )  # fmt: skip
    gt_p, gt_q = _radar_truth_trajectory(seq, seq.radar_timestamps)
    summary = {
        "sequence": seq.name,
        "source": seq.source,
        "target_source": target_source,
        "frames": int(seq.num_frames),
        "frames_scored": int(truth_ok.sum()),
        "run_dir": str(run_dir),
        "config": dataclasses.asdict(cfg),
        "imu_preset": imu_preset(cfg.imu).name,
        "imu_noise": _imu_noise_report(seq, cfg),
        "conventions": seq.calib.conventions.to_dict(),
        "source_noise": {
            "origin": noise.origin,
            **dataclasses.asdict(noise),
            # per-axis factor on the network's R and Sigma for its correlated errors
            "network_inflation": [float(x) for x in np.diag(source_inflation(seq, noise, cfg))],
            "lsq_inflation": [float(x) for x in np.diag(source_inflation(seq, noise, cfg, "lsq"))],
        },
        "methods": summarise(estimates, truth, poses),
        # How far the pose-derived target itself is from the scoring target (zero on real
        # data, where the two are the same): the floor under every method's mae_poses.
        "pose_target": metrics.error_metrics(poses, truth),
    }
    # each fused MAE against 1.1 x the better of its input and the IMU alone, + 0.02 m/s
    summary["fusion_bound"] = metrics.fusion_bound(summary["methods"], FUSED_INPUTS)
    summary["init_source"] = reports.pop("init_source")
    summary["init_velocity_std"] = reports.pop("init_velocity_std")
    for name, rep in reports.items():
        summary["methods"][name]["filter"] = rep
    res = FuseResult(
        seq.name, seq.source, target_source, seq.radar_timestamps, truth, estimates, summary
    )
    if out_dir is not None:
        d = write_outputs(res, Path(out_dir))
        write_tum(d / "trajectories" / "groundtruth.tum", seq.radar_timestamps, gt_p, gt_q)
    return res
