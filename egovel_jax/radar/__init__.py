"""Radar signal processing: ADC frames to the calibrated complex cube (docs/design.md §4), bin axes
and the virtual array (docs/design.md §3), and the reference cascade calibration.

Public API:
- `CubeConfig`, `CubePrep`, `prepare_cube`, `cube_shape`, `adc_to_cube` (jit, batched),
  `make_cube_fn`, `adc_to_range_doppler`, `adc_to_range_profiles`, `adc_to_cube_numpy` (NumPy
  reference), `phase_frequency_correction`, `window`;
- `virtual_array_positions`, `azimuth_row_indices`, `range_axis`, `velocity_axis`, `angle_axis`,
  `tdm_doppler_phase`;
- `ti_cascade_calib`, `ti_cascade_waveform`, `ti_cascade_antenna`;
- detection (`detection` module; CFAR in `cfar`, TDM and DoA in `doa`): `DetectionConfig`,
  `make_detector`, `detect_points` -> a CFAR point cloud (`PointCloud`) with position, radial
  velocity and SNR per point.

Not re-exported: `egovel_jax.radar.conventions` (`check_conventions`, fitting a board's
`RadarConventions` against ground truth) builds on `baselines` and `dataset`, which build on this
package; import it as a submodule.
"""

from .axes import (
    angle_axis,
    azimuth_row_indices,
    range_axis,
    tdm_doppler_phase,
    velocity_axis,
    virtual_array_positions,
)
from .cube import (
    WINDOWS,
    CubeConfig,
    CubePrep,
    adc_to_cube,
    adc_to_cube_numpy,
    adc_to_range_doppler,
    adc_to_range_profiles,
    cube_shape,
    make_cube_fn,
    phase_frequency_correction,
    prepare_cube,
    window,
)
from .detection import (
    CfarConfig,
    DetectionConfig,
    DetectionPrep,
    PointCloud,
    detect_points,
    make_detector,
    point_cloud,
    prepare_detection,
)
from .reference_calib import (
    identity_transform,
    ti_cascade_antenna,
    ti_cascade_calib,
    ti_cascade_waveform,
)

__all__ = [
    "CfarConfig",
    "DetectionConfig",
    "DetectionPrep",
    "PointCloud",
    "detect_points",
    "make_detector",
    "point_cloud",
    "prepare_detection",
    "WINDOWS",
    "CubeConfig",
    "CubePrep",
    "adc_to_cube",
    "adc_to_cube_numpy",
    "adc_to_range_doppler",
    "adc_to_range_profiles",
    "angle_axis",
    "azimuth_row_indices",
    "identity_transform",
    "make_cube_fn",
    "phase_frequency_correction",
    "prepare_cube",
    "cube_shape",
    "range_axis",
    "tdm_doppler_phase",
    "ti_cascade_antenna",
    "ti_cascade_calib",
    "ti_cascade_waveform",
    "velocity_axis",
    "virtual_array_positions",
    "window",
]
