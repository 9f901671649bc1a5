"""Synthetic Coloradar sequences, written in the real layout (docs/design.md §9).

The simulator is the embedded default when real Coloradar is absent. It aims to make the learning
problem as hard as the real one for the right physical reasons: an FMCW TDM-MIMO signal model of
the TI cascade with aliasing Doppler, dense static clutter and extended objects, moving objects
met ahead of and across the platform, multipath off walls, floors and the ground, a clutter
floor, open stretches with few returns, per-channel receiver errors and coupling (written to the
calib files), per-element antenna patterns and the near-field wavefront (not written: what the
calib files do not tell), optionally extrinsic and stamp errors, an IMU mounted upside down with
noise, biases, scale and misalignment errors, heel strikes and deck vibration, SLAM-like ground
truth and jittered stamps. docs/simulator.md lists each effect, its size and where it is on.

Modules:
- `route`: the place's centreline; `trajectory`: smooth analytic platform motion;
- `scene`: static and moving scatterers per place (built from `scene_primitives`, `movers` and
  `places`); `paths`: per-frame propagation paths;
- `fmcw`: ADC synthesis and the receiver (errors, noise, int16);
- `imu`: IMU measurements; `calib`: the set's calibration; `config`: `SimConfig`, what to
  simulate; `generate`: one sequence in memory (`SequenceSimulator`); `write`: sequences
  on disk and their reuse; `sets`: the default set, written in parallel.

Typical use: `simulate_sequence("longboard2")` or `simulate_default_set()`.
"""

from .calib import CALIB_SEED, ensure_calib, sim_transforms, simulated_calib
from .config import DEFAULT_TEST_DURATION, DEFAULT_TRAIN_DURATION, TEST_DURATIONS, SimConfig
from .fmcw import RadarGeometry, Receiver, ReceiverModel, radar_geometry, synthesize
from .generate import (
    SIM_VERSION,
    TEST_SEQUENCES,
    TRAIN_SEQUENCES,
    VAL_SEQUENCES,
    ImuOnlySequence,
    SequenceSimulator,
    imu_only_sequence,
    parse_sequence,
)
from .imu import ImuNoise, ImuTruth, simulate_imu, true_imu
from .paths import FramePaths, RadarModel, frame_paths
from .scene import KINDS, PLACE_MODELS, Scene, build_scene, place_route
from .sets import default_set, default_set_bytes, simulate_default_set
from .trajectory import GRAVITY, RIDE, WALK, Kinematics, SensorKinematics, Trajectory
from .write import SimResult, read_truth, simulate_sequence

__all__ = [
    "CALIB_SEED",
    "DEFAULT_TEST_DURATION",
    "DEFAULT_TRAIN_DURATION",
    "FramePaths",
    "GRAVITY",
    "ImuNoise",
    "ImuOnlySequence",
    "ImuTruth",
    "KINDS",
    "Kinematics",
    "PLACE_MODELS",
    "RIDE",
    "RadarGeometry",
    "RadarModel",
    "Receiver",
    "ReceiverModel",
    "SIM_VERSION",
    "Scene",
    "SensorKinematics",
    "SequenceSimulator",
    "SimConfig",
    "SimResult",
    "TEST_DURATIONS",
    "TEST_SEQUENCES",
    "TRAIN_SEQUENCES",
    "Trajectory",
    "VAL_SEQUENCES",
    "WALK",
    "build_scene",
    "default_set",
    "default_set_bytes",
    "ensure_calib",
    "frame_paths",
    "imu_only_sequence",
    "parse_sequence",
    "place_route",
    "radar_geometry",
    "read_truth",
    "sim_transforms",
    "simulate_default_set",
    "simulate_imu",
    "simulate_sequence",
    "simulated_calib",
    "synthesize",
    "true_imu",
]
