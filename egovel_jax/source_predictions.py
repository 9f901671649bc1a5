"""The two velocity sources on a whole sequence, frame by frame (docs/design.md §8).

`network_predictions` runs CV-RDCNet on every frame with the run's own cube config and
normalisation; `doppler_lsq_predictions` runs the classical path (CFAR/DoA point cloud ->
REVE-style RANSAC-LSQ, unfolded by the detector's wrap test) and, given the network's velocity,
the same clouds with each point's wrap checked against it. `egovel_jax.fusion` feeds both to
the filter; `egovel_jax.sigma_calibration` and `experiments.tune_filter` use the network's.
"""

from __future__ import annotations

import jax
import numpy as np
from tqdm.auto import tqdm

from . import coloradar
from .inference import TrainedModel, predict
from .parallel import row_batches
from .radar import make_cube_fn


def network_predictions(
    seq: coloradar.Sequence, model: TrainedModel, *, batch_size: int = 8, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The network's mean (N, 3) and covariance (N, 3, 3) in m/s for every frame of `seq`.

    Cubes are formed with the run's own cube config and normalisation, exactly as in training.
    """
    cube_fn = make_cube_fn(seq.calib, model.cube)
    inv_scale = (1.0 / model.norm.cube_scale).astype(np.float32)[:, None, None]
    means, covs = [], []
    bar = tqdm(
        total=seq.num_frames, desc=f"CV-RDCNet {seq.name}", unit="frame", disable=not progress
    )
    for idx in row_batches(np.arange(seq.num_frames), batch_size):
        # The short last batch repeats its last frame up to the full size, so the cube and the
        # network compile once per sequence instead of again for the tail.
        adc = np.stack([seq.adc_frame_raw(i) for i in idx])
        adc = np.concatenate([adc, np.repeat(adc[-1:], batch_size - len(idx), axis=0)])
        cubes = np.asarray(cube_fn(adc)) * inv_scale
        m, c = predict(model, cubes, batch_size=batch_size)
        means.append(m[: len(idx)])
        covs.append(c[: len(idx)])
        bar.update(len(idx))
    bar.close()
    return np.concatenate(means), np.concatenate(covs)


def doppler_lsq_predictions(
    seq: coloradar.Sequence,
    *,
    velocity_prior: np.ndarray | None = None,
    batch_size: int = 8,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The classical estimate per frame: CFAR/DoA point cloud -> REVE RANSAC-LSQ.

    Args:
        velocity_prior: (N, 3) m/s per frame (the network's mean), to add the same clouds
            checked against it (`baselines.guided_doppler_lsq`, "consensus" rule: only the
            points whose detector wrap agrees with the prior's); NaN rows: none.

    Returns:
        {"doppler_lsq": (mean (N, 3), cov (N, 3, 3))} and, with a prior, "cvrdcnet_lsq" the
        same for the guided unfolding; NaN where the estimator reports failure.
    """
    from .baselines import detector_config, doppler_lsq, guided_doppler_lsq
    from .radar import make_detector

    if velocity_prior is not None and np.shape(velocity_prior) != (seq.num_frames, 3):
        raise ValueError(
            f"velocity_prior: expected ({seq.num_frames}, 3) for {seq.name}, found "
            f"{np.shape(velocity_prior)}"
        )
    prior = None if velocity_prior is None else np.asarray(velocity_prior, np.float32)
    detector = make_detector(seq.calib)
    config = detector_config(float(detector.prep.velocity_period))
    key = jax.random.key(seed)
    out: dict[str, tuple[list, list]] = {"doppler_lsq": ([], [])}
    if prior is not None:
        out["cvrdcnet_lsq"] = ([], [])
    bar = tqdm(
        total=seq.num_frames, desc=f"doppler_lsq {seq.name}", unit="frame", disable=not progress
    )
    for idx in row_batches(np.arange(seq.num_frames), batch_size):
        adc = np.stack([seq.adc_frame_raw(i) for i in idx])
        key, sub = jax.random.split(key)
        cloud = detector(adc)
        estimates = {"doppler_lsq": doppler_lsq(cloud, sub, config)}
        if prior is not None:
            estimates["cvrdcnet_lsq"] = guided_doppler_lsq(cloud, sub, prior[idx], config)
        for name, est in estimates.items():
            out[name][0].append(np.asarray(est.velocity, np.float64))
            out[name][1].append(np.asarray(est.covariance, np.float64))
        bar.update(len(idx))
    bar.close()
    return {name: (np.concatenate(m), np.concatenate(c)) for name, (m, c) in out.items()}
