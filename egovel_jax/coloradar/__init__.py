"""The Coloradar dataset format, read and written (docs/design.md §3).

Public API: `open_sequence`, `Sequence`, `read_calib`, `write_calib`, `write_sequence`, the
per-file `read_*`/`write_*` parsers, name resolution (`canonical_name`, `resolve_sequence`,
`SEQUENCE_NAMES`) and the typed records in `types`.
"""

from .calib import (
    read_antenna,
    read_calib,
    read_conventions,
    read_coupling,
    read_heatmap,
    read_phase_frequency,
    read_transform,
    read_waveform,
    write_antenna,
    write_calib,
    write_conventions,
    write_coupling,
    write_heatmap,
    write_phase_frequency,
    write_transform,
    write_waveform,
)
from .errors import ColoradarFormatError, MissingFileError, UnknownSequenceError
from .layout import (
    PLACES,
    SEQUENCE_NAMES,
    canonical_name,
    find_calib_dir,
    real_data_root,
    resolve_sequence,
    sim_data_root,
)
from .sequence import Sequence, adc_frame_shape, open_sequence, write_sequence
from .textio import read_table, read_timestamps
from .types import (
    AntennaConfig,
    Calib,
    CouplingCalib,
    GroundTruth,
    HeatmapConfig,
    ImuData,
    PhaseFrequencyCalib,
    RadarConventions,
    Transform,
    Waveform,
)

resolve_sequence_name = canonical_name

__all__ = [
    "AntennaConfig",
    "Calib",
    "ColoradarFormatError",
    "CouplingCalib",
    "GroundTruth",
    "HeatmapConfig",
    "ImuData",
    "MissingFileError",
    "PLACES",
    "PhaseFrequencyCalib",
    "RadarConventions",
    "SEQUENCE_NAMES",
    "Sequence",
    "Transform",
    "UnknownSequenceError",
    "Waveform",
    "adc_frame_shape",
    "canonical_name",
    "find_calib_dir",
    "open_sequence",
    "read_antenna",
    "read_calib",
    "read_conventions",
    "read_coupling",
    "read_heatmap",
    "read_phase_frequency",
    "read_table",
    "read_timestamps",
    "read_transform",
    "read_waveform",
    "real_data_root",
    "resolve_sequence",
    "resolve_sequence_name",
    "sim_data_root",
    "write_antenna",
    "write_calib",
    "write_conventions",
    "write_coupling",
    "write_heatmap",
    "write_phase_frequency",
    "write_sequence",
    "write_transform",
    "write_waveform",
]
