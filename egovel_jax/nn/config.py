"""CV-RDCNet architecture configurations as typed, frozen dataclasses (docs/design.md §6).

Two presets share one architecture (3 Complex Residual Blocks, one complex conv, two strided 1x1
heads) and differ in widths and input size:

- `paper`: the paper's input, R=256 range bins (complex channels) x D=16 Doppler x A=192 angle
  bins. The paper does not give the channel widths; we use 32 complex channels per CRB conv (the
  concatenation skip grows the features 256 -> 288 -> 320 -> 352), a 3x3 extractor conv to 64
  channels and 16-channel heads with stride (2, 4) (8 x 48 x 16 = 6144 magnitudes into each
  linear layer). That is 1.0e6 parameters and 1.5e9 complex multiply-adds (11.8 GFLOP) a frame,
  sized for the 200 ms real-time budget of docs/design.md §10 on a 2-core CPU (about 90 ms a frame
  measured with the cores to itself).
- `cpu`: the same architecture with 8-channel CRB convs, a 16-channel extractor and 8-channel
  heads; its input shape is left open and taken from the data (the dataset's reduced cube; on a
  64 range x 16 Doppler x 48 angle cube: 68k parameters, 0.19 GFLOP a frame), so `make train`
  runs in minutes on 2 cores.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from .complex_ops import PADDING_MODES

INPUT_COMPRESSIONS = ("log", "none")
INPUT_NORMALISATIONS = ("frame", "dataset")
INPUT_PHASES = ("keep", "drop")


def _tuple2(name: str, value: Any) -> tuple[int, int]:
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise ValueError(f"ModelConfig.{name} must be a pair of ints, got {value!r}")
    return (int(value[0]), int(value[1]))


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """CV-RDCNet hyper-parameters.

    Attributes:
        name: preset name, recorded in checkpoints.
        range_bins, doppler_bins, angle_bins: input cube shape (B, R, D, A); None = take it from
            the data (`with_input_shape`). R is the number of complex input channels.
        num_blocks: Complex Residual Blocks in the feature extractor (paper: 3).
        block_channels: complex channels of both convs in each CRB (the growth of the
            concatenation skip).
        kernel_size: CRB conv kernel (Doppler, angle).
        extractor_channels, extractor_kernel: the complex conv after the CRBs.
        head_channels, head_stride: the strided 1x1 complex convs of the two heads.
        attention_reduction: channel-attention MLP hidden size = max(1, channels // reduction).
        spatial_kernel: real conv kernel of the spatial attention.
        dropout_rate: dropout on the flattened head magnitudes (training only).
        bn_momentum, bn_eps: complex batch-norm running-average momentum and whitening eps.
        padding: (Doppler, angle) padding of the 'same' convs, "circular" or "zero" each. The
            default wraps the Doppler axis, a periodic DFT output on which returns beyond
            +-v_max alias, and zero-pads the angle axis, whose two ends (+-90 deg, little
            antenna gain) are not neighbours in the scene; zero padding is also the cheaper
            (it is fused into the convolution).
        cov_diag_eps, cov_offdiag_bound: Cholesky head floor and off-diagonal bound (`head`).
        input_compression: "log" (default) compresses each input cell's magnitude and keeps its
            phase (`complex_ops.log_compress`) before the first CRB; "none" feeds the min-max
            normalised cube as the paper does. Why the default differs from the paper: on the
            linear cube the network fits the few strong reflectors of each training frame and
            does not generalise (see the README's training notes); the compression is a fixed,
            phase-preserving gain per cell, so the architecture is otherwise unchanged.
        input_normalisation: "frame" (default) divides each frame by its own RMS magnitude
            (`complex_ops.frame_normalise`), so predictions do not depend on
            the ADC level or receiver gain of the board; "dataset" keeps only the dataset's
            fixed per-range scale (the training split's peak), as the paper's min-max
            normalisation does (checkpoints written before this option read as "dataset").
        input_phase: "keep" (the field's default and the paper preset's: the paper's complex
            input) or "drop" (the CPU preset): each cell becomes its (compressed) magnitude, a
            real value on the complex network. For the beam input, whose beams already
            turned the array and TDM phases into magnitudes, a cell's remaining phase is its
            scatterers' range phase, which carries no ego-velocity; "drop" makes the output
            exactly invariant to it. Runs saved before the field existed read as "keep".
        compression_floor, compression_scale: `log_compress`'s floor (in normalised input units:
            1 is the frame's RMS under "frame", where the median cell is ~0.6; under "dataset"
            the median cell is ~0.01) and scale.
        head_init_scale: the heads' linear layers start with weights of std
            `head_init_scale / sqrt(fan_in)`, so the first predictions stay near the biases
            (the flattened magnitudes they read are all positive, and a unit-variance start puts
            the first outputs far outside the [0, 1] target range).
        mean_bias_init: initial bias of Linear_mu (targets are min-max normalised to [0, 1]).
        cov_diag_bias_init: initial raw diagonal, softplus(-1) + eps ~ 0.31, about the standard
            deviation of a uniform target on [0, 1].
    """

    name: str
    range_bins: int | None = None
    doppler_bins: int | None = None
    angle_bins: int | None = None
    num_blocks: int = 3
    block_channels: int = 8
    kernel_size: tuple[int, int] = (3, 3)
    extractor_channels: int = 16
    extractor_kernel: tuple[int, int] = (3, 3)
    head_channels: int = 8
    head_stride: tuple[int, int] = (2, 4)
    attention_reduction: int = 4
    spatial_kernel: tuple[int, int] = (7, 7)
    dropout_rate: float = 0.1
    bn_momentum: float = 0.9
    bn_eps: float = 1e-5
    padding: tuple[str, str] = ("circular", "zero")
    cov_diag_eps: float = 1e-3
    cov_offdiag_bound: float = 5.0
    input_compression: str = "log"
    input_normalisation: str = "frame"
    input_phase: str = "keep"
    compression_floor: float = 0.5
    compression_scale: float = 0.5
    head_init_scale: float = 0.1
    mean_bias_init: float = 0.5
    cov_diag_bias_init: float = -1.0

    def __post_init__(self):
        for f in ("kernel_size", "extractor_kernel", "head_stride", "spatial_kernel"):
            object.__setattr__(self, f, _tuple2(f, getattr(self, f)))
        padding = self.padding
        if isinstance(padding, str):
            padding = (padding, padding)
        if not (isinstance(padding, (tuple, list)) and len(padding) == 2):
            raise ValueError(
                f"ModelConfig.padding must be a (doppler, angle) pair, got {padding!r}"
            )
        object.__setattr__(self, "padding", (str(padding[0]), str(padding[1])))
        positive = ("num_blocks", "block_channels", "extractor_channels", "head_channels")
        for f in positive + ("attention_reduction",):
            if int(getattr(self, f)) < 1:
                raise ValueError(f"ModelConfig.{f} must be >= 1, got {getattr(self, f)}")
        for f in ("range_bins", "doppler_bins", "angle_bins"):
            v = getattr(self, f)
            if v is not None and int(v) < 1:
                raise ValueError(f"ModelConfig.{f} must be >= 1 or None, got {v}")
        for f in ("kernel_size", "extractor_kernel", "spatial_kernel"):
            if any(k % 2 == 0 or k < 1 for k in getattr(self, f)):
                raise ValueError(
                    f"ModelConfig.{f} must be odd and positive, got {getattr(self, f)}"
                )
        if any(s < 1 for s in self.head_stride):
            raise ValueError(f"ModelConfig.head_stride must be >= 1, got {self.head_stride}")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f"ModelConfig.dropout_rate must be in [0, 1), got {self.dropout_rate}")
        if not 0.0 <= self.bn_momentum < 1.0:
            raise ValueError(f"ModelConfig.bn_momentum must be in [0, 1), got {self.bn_momentum}")
        if any(p not in ("circular", "zero") for p in self.padding):
            raise ValueError(
                f"ModelConfig.padding entries must be 'circular' or 'zero' (of {PADDING_MODES}), "
                f"got {self.padding!r}"
            )
        if self.input_compression not in INPUT_COMPRESSIONS:
            raise ValueError(
                f"ModelConfig.input_compression must be one of {INPUT_COMPRESSIONS}, got "
                f"{self.input_compression!r}"
            )
        if self.input_normalisation not in INPUT_NORMALISATIONS:
            raise ValueError(
                f"ModelConfig.input_normalisation must be one of {INPUT_NORMALISATIONS}, got "
                f"{self.input_normalisation!r}"
            )
        if self.input_phase not in INPUT_PHASES:
            raise ValueError(
                f"ModelConfig.input_phase must be one of {INPUT_PHASES}, got {self.input_phase!r}"
            )
        if not (self.compression_floor > 0 and self.compression_scale > 0):
            raise ValueError(
                f"ModelConfig.compression_floor and compression_scale must be > 0, got "
                f"{self.compression_floor}, {self.compression_scale}"
            )
        if not self.head_init_scale >= 0:
            raise ValueError(
                f"ModelConfig.head_init_scale must be >= 0, got {self.head_init_scale}"
            )
        if self.cov_diag_eps <= 0 or self.cov_offdiag_bound <= 0:
            raise ValueError("ModelConfig.cov_diag_eps and cov_offdiag_bound must be > 0")

    # --- input shape --------------------------------------------------------------------

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """(range_bins, doppler_bins, angle_bins); raises if the config leaves it open."""
        shape = (self.range_bins, self.doppler_bins, self.angle_bins)
        if any(v is None for v in shape):
            raise ValueError(
                f"model config {self.name!r} has no input shape (range_bins, doppler_bins, "
                f"angle_bins) = {shape}; resolve it from the data with with_input_shape()"
            )
        return tuple(int(v) for v in shape)  # type: ignore[return-value]

    def with_input_shape(self, cube_shape: tuple[int, int, int]) -> ModelConfig:
        """This config with the data's cube shape filled in; fixed fields must match it."""
        cube_shape = tuple(int(v) for v in cube_shape)
        if len(cube_shape) != 3:
            raise ValueError(f"cube_shape must be (range, doppler, angle), got {cube_shape}")
        names = ("range_bins", "doppler_bins", "angle_bins")
        for name, have in zip(names, cube_shape, strict=True):
            want = getattr(self, name)
            if want is not None and int(want) != have:
                raise ValueError(
                    f"model config {self.name!r} expects input (range_bins, doppler_bins, "
                    f"angle_bins) = {(self.range_bins, self.doppler_bins, self.angle_bins)} but "
                    f"the data has cubes of shape {cube_shape}"
                )
        return dataclasses.replace(
            self, range_bins=cube_shape[0], doppler_bins=cube_shape[1], angle_bins=cube_shape[2]
        )

    @property
    def feature_channels(self) -> int:
        """Channels after the CRBs: R + num_blocks * block_channels (concatenation skips)."""
        return self.input_shape[0] + self.num_blocks * self.block_channels

    @property
    def head_map_shape(self) -> tuple[int, int]:
        """(Doppler, angle) size after a strided 1x1 head conv."""
        _, d, a = self.input_shape
        return (math.ceil(d / self.head_stride[0]), math.ceil(a / self.head_stride[1]))

    @property
    def head_features(self) -> int:
        """Magnitudes flattened into each head's linear layer."""
        h, w = self.head_map_shape
        return h * w * self.head_channels

    # --- (de)serialisation ----------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig fields {unknown}; known: {sorted(known)}")
        if "input_normalisation" not in d:  # written before the option: the dataset scale
            d = {**d, "input_normalisation": "dataset", "compression_floor": d.get(
                "compression_floor", 1e-2)}  # fmt: skip
        return cls(**d)


PAPER = ModelConfig(
    name="paper",
    range_bins=256,
    doppler_bins=16,
    angle_bins=192,
    block_channels=32,
    extractor_channels=64,
    head_channels=16,
    head_stride=(2, 4),
    dropout_rate=0.2,
)

CPU = ModelConfig(
    name="cpu",
    block_channels=8,
    extractor_channels=16,
    head_channels=8,
    head_stride=(2, 4),
    dropout_rate=0.1,
    # The beam input's cells carry their velocity information in magnitude (docs/training.md,
    # "The cells' phase"): measured at 4 epochs, the longboard's x 2.6 -> 0.9-1.0 m/s.
    input_phase="drop",
)

MODEL_CONFIGS: dict[str, ModelConfig] = {"paper": PAPER, "cpu": CPU}


def config_diff(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Human-readable `key: a != b` lines for the fields where two config dicts differ."""
    keys = sorted(set(a) | set(b))
    return [
        f"{k}: {a.get(k, '<missing>')!r} != {b.get(k, '<missing>')!r}"
        for k in keys
        if a.get(k) != b.get(k)
    ]
