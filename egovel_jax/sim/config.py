"""What a simulated sequence holds and which error sources are on (`SimConfig`).

See docs/design.md §9, §12 and docs/simulator.md. `SimConfig()` is the default simulated set's
configuration; `SimConfig.foreign()` a second one, unlike it in each way docs/design.md §12
lists; `SimConfig.noiseless()` the default with every random error off. `generate` simulates
and writes sequences from it.
"""

from __future__ import annotations

from typing import NamedTuple

from ..coloradar.types import RadarConventions
from .paths import RadarModel

#: Default durations (s): 45 frames per training / validation sequence (the network trains on
#: `cube_dataset`'s 40 s sequences; these feed the dataset's validation split and the sources'
#: noise fits), and the paper's lengths (Table I) for the test sequences (`TEST_DURATIONS`):
#: 900 + 2950 frames, 12.1 GB of ADC frames (docs/simulator.md, the disk plan).
DEFAULT_TRAIN_DURATION = 9.0
#: A test sequence's duration where `TEST_DURATIONS` does not give one.
DEFAULT_TEST_DURATION = 100.0
#: The paper's test sequences at (at least) their lengths in Table I.
TEST_DURATIONS = {
    "outdoors_run0": 100.0,
    "longboard_run2": 170.0,
    "longboard_run5": 170.0,
    "edgar_army_run5": 150.0,
}


class SimConfig(NamedTuple):
    """What to simulate and which error sources are on.

    Attributes:
        duration: seconds of radar data (frames at 0, 1/rate, ... < duration).
        seed: world and run seed.
        thermal_noise, channel_errors: receiver thermal noise; per-channel gain/phase/frequency
            errors and coupling in the signal. The calib files hold the errors either way, so
            frames without them are for in-memory studies only (`simulate_sequence` refuses
            to write them).
        imu_noise: IMU white noise, biases, bias random walk and vibration.
        gt_noise: SLAM-sized pose errors on the written ground truth.
        stamp_jitter: jitter on all stamps.
        moving_objects, multipath: scene content: moving objects (ambient and met ahead of
            and across the platform, `movers`); multipath ghosts off the place's mirrors
            (walls in the mine and the hallways, the floor or ground everywhere but the rooms).
        clutter_floor: a share of the path budget stands in for the weak direct echoes it
            leaves out (`paths`, module docstring).
        radar: radar-equation and culling constants.
        radar_rate, imu_rate, gt_rate: Hz.
        conventions: the radar's sign conventions and I/Q order in the written ADC frames
            (`RadarConventions`, docs/conventions.md). Recorded in `sim_truth.npz`'s
            metadata only: like real foreign data, the folder gets no conventions.json.
        imu_grade: "tactical" (3DM-GX5-25 class, `ImuNoise()`) or "consumer"
            (`ImuNoise.consumer()`); the longboard vibration applies on top of either.
        adc_scale: gain ahead of the ADC: multiplies the signal, the thermal noise and the
            coupling before the int16 quantisation, which saturates (clipped samples are counted
            per frame in `sim_truth.npz`'s `clipped_fraction`). The calib then holds the
            coupling at that level.
        imu_mounting: the IMU's rotation in the base frame (`calib.IMU_MOUNTINGS`: "default",
            "upside_down", "rotated", "upright"), written to `calib/transforms/base_to_imu.txt`.
        scene_density: scales the number of static scatterers (`scene.scale_density`).
        speed_scale: scales the platform's speed range (`trajectory.WALK` 0.7-1.7 m/s,
            `trajectory.RIDE` 2.8-6.2 m/s); the gait follows the speed. Recorded in the metadata
            only where it is not 1, so sequences written before it existed are still reused.
        element_patterns: each antenna element's own pattern (`calib.element_patterns`): an
            angle-dependent calibration residual, zero on boresight, 2.1-2.8 degrees rms per
            virtual element at 45-60 degrees.
        near_field: the exact spherical wavefront at every element instead of a plane wave
            (`fmcw.element_gains`).
        extrinsic_error: the simulated cascade pose differs from the written base_to_cascade by
            0.5-1 degree and 1-2 cm (`calib.extrinsic_error`; the truth holds both).
        stamp_offset: the radar's written stamps are late by U(5, 30) ms per sequence (host
            latency): frames are taken at the written stamp minus it (the truth holds both).
        imu_scale_misalignment: per-sequence IMU scale-factor and axis-misalignment errors of
            the grade's datasheet size (`imu.SCALE_MISALIGNMENT`), with the IMU noise.
        imu_impulses: with the IMU noise, heel strikes on the walks and paving joints under
            the longboard (`imu.HEEL_STRIKES`, `imu.PAVING_JOINTS`).
        coupling_drift: with the channel errors, the TX-to-RX leakage drifts from the calib
            file's value by `generate.COUPLING_DRIFT_PER_MINUTE` (2 %) rms per channel and
            minute, linearly from the first frame, so the cube's coupling subtraction leaves a
            growing residual at near range.

    A set's calib folder holds one mounting and one ADC level: sequences with other values
    go under another root (`ensure_calib` refuses to mix them).
    """

    duration: float = DEFAULT_TRAIN_DURATION
    seed: int = 0
    thermal_noise: bool = True
    channel_errors: bool = True
    imu_noise: bool = True
    gt_noise: bool = True
    stamp_jitter: bool = True
    moving_objects: bool = True
    multipath: bool = True
    clutter_floor: bool = True
    radar: RadarModel = RadarModel()
    radar_rate: float = 5.0
    imu_rate: float = 200.0
    gt_rate: float = 10.0
    conventions: RadarConventions = RadarConventions()
    imu_grade: str = "tactical"
    adc_scale: float = 1.0
    imu_mounting: str = "default"
    scene_density: float = 1.0
    speed_scale: float = 1.0
    element_patterns: bool = True
    near_field: bool = True
    extrinsic_error: bool = False
    stamp_offset: bool = False
    imu_scale_misalignment: bool = True
    imu_impulses: bool = True
    coupling_drift: bool = True

    @classmethod
    def foreign(cls, **overrides) -> SimConfig:
        """A second simulator configuration, unlike the default in each way of docs/design.md §12.

        ADC level x10 (no clipping yet at this level: the default's peak, the board coupling,
        is ~700 counts, so clipping starts near x47), a consumer-grade IMU, the IMU mounted on
        its side ("rotated": gravity along the IMU's x axis; the default is already upside
        down), half the static scatterers, another seed (other worlds and runs) and the
        azimuth array phase sign flipped (`RadarConventions(array_phase_sign=-1)`); and every
        sensor error the calib files do not tell, the extrinsic error and the stamp offset
        included (off by default).
        """
        kw = dict(
            seed=7,
            adc_scale=10.0,
            imu_grade="consumer",
            imu_mounting="rotated",
            scene_density=0.5,
            # Another board's azimuth array phase sign (docs/design.md §3: a calibration parameter).
            conventions=RadarConventions(array_phase_sign=-1),
            extrinsic_error=True,
            stamp_offset=True,
        )
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def noiseless(cls, **overrides) -> SimConfig:
        """Every error the calib files do not describe off (the world and the motion stay the
        same): noise, jitter, and the sensor model's departures from what the estimators
        assume (element patterns, near field, extrinsic error, stamp offset, coupling drift).

        The receiver's channel errors and coupling stay on: they are deterministic, and the
        set's calib/ describes them, so written frames stay consistent with it.
        """
        kw = dict(
            thermal_noise=False,
            imu_noise=False,
            gt_noise=False,
            stamp_jitter=False,
            element_patterns=False,
            near_field=False,
            extrinsic_error=False,
            stamp_offset=False,
            coupling_drift=False,
        )
        kw.update(overrides)
        return cls(**kw)

    def flags(self) -> dict:
        d = self._asdict()
        d["radar"] = self.radar._asdict()
        d["conventions"] = self.conventions.to_dict()
        return d
