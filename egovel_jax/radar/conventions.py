"""Detect a board's sign conventions from data with ground truth (issue 12; docs/conventions.md).

The hypotheses are the 16 `RadarConventions` (s_az, s_el, s_d = +-1, I/Q order "IQ" or "QI").
The measured model (docs/design.md §3 with signs) is

    x[m, q, l, n] = a exp(j (2 pi S tau t + s_d 2 pi f0 tau
                             + (2 pi / lambda)(s_az u_y y + s_el u_z z))),

stored as (I, Q) or (Q, I). They are told apart by two tests:

1. I/Q order from the range spectrum. Reading (Q, I) as (I, Q) gives `Q + j I = j conj(x)`:
   the beat tones `exp(+j 2 pi S tau t)` become `exp(-j 2 pi S tau t)` and land in the upper
   (negative-frequency) half of the range FFT. With `E+` the energy in bins 1 .. N/2 - 1 and
   `E-` in N/2 + 1 .. N - 1 (windowed FFT over the samples, all channels and chirps of the
   chosen frames), `E+ / E- >= iq_ratio` decides "IQ", `<= 1 / iq_ratio` "QI"; in between both
   orders are fitted (noise fills both halves equally; returns and the TX-RX leakage only the
   positive one).
2. The signs from the classical Doppler least squares (`egovel_jax.baselines.doppler_lsq` on
   `make_detector` point clouds): under the right signs the fitted radar velocity matches the
   ground truth; a wrong Doppler sign negates every radial velocity (so the fit is about -v), a
   wrong azimuth sign mirrors the points in y (the fit's v_y changes sign), a wrong elevation
   sign mirrors them in z. The detector runs once per (I/Q order, s_d): array signs enter only
   the direction estimate, where flipping s_az (s_el) negates u_y (u_z) exactly (the azimuth
   FFT peak is mapped by `u_y = s_az f lambda / d`; the elevation grid is symmetric), so the
   four array hypotheses are applied to the point cloud by negating y and z.

Score per hypothesis over the frames: `mae` the per-axis median |v_fit - v_target| over the
frames with a valid fit, `inlier_fraction` the mean inliers / points of those fits,
`valid_frames` their number. The best hypothesis has the least `sum(mae)` among those with at
least half the best valid count; it is `ambiguous` when the runner-up's sum is within a factor
`1 + margin` of it (or within `min_gap` m/s). The azimuth (elevation) sign is only observable
when the radar moves sideways (vertically): a forward-only recording leaves it ambiguous.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from ..coloradar import layout
from ..coloradar.calib import read_conventions, write_conventions
from ..coloradar.sequence import Sequence
from ..coloradar.types import IQ_ORDERS, RadarConventions
from .cube import window
from .detection import DetectionConfig, PointCloud, make_detector

log = logging.getLogger("egovel_jax.radar")


@dataclass(frozen=True)
class HypothesisScore:
    """How well one convention hypothesis explains the ground truth.

    Attributes:
        conventions: the hypothesis.
        mae: (3,) per-axis median absolute velocity error (m/s), NaN without valid frames.
        inlier_fraction: mean inliers / points of the valid fits (NaN without valid frames).
        valid_frames: frames where the Doppler LSQ returned a valid fit.
    """

    conventions: RadarConventions
    mae: tuple[float, float, float]
    inlier_fraction: float
    valid_frames: int

    @property
    def total(self) -> float:
        return float(np.sum(self.mae)) if self.valid_frames else float("inf")

    def to_dict(self) -> dict:
        return {
            **self.conventions.to_dict(),
            "mae": [_rounded(m, 5) for m in self.mae],
            "inlier_fraction": _rounded(self.inlier_fraction, 4),
            "valid_frames": int(self.valid_frames),
        }


def _rounded(value: float, digits: int) -> float | None:
    """JSON-ready: rounded, None for NaN/inf."""
    return round(float(value), digits) if np.isfinite(value) else None


@dataclass(frozen=True)
class ConventionCheck:
    """Result of `check_conventions`.

    Attributes:
        sequence, source: the sequence's name and source ("coloradar" or "sim").
        frames: the frame indices used.
        best: the chosen conventions.
        hypotheses: every scored hypothesis, best first.
        ambiguous: the best is not clearly better than the runner-up.
        iq_energy_ratio: E+ / E- of the range spectrum (module docstring, test 1).
        iq_decided: whether test 1 decided the I/Q order (else both were fitted).
    """

    sequence: str
    source: str
    frames: tuple[int, ...]
    best: RadarConventions
    hypotheses: tuple[HypothesisScore, ...]
    ambiguous: bool
    iq_energy_ratio: float
    iq_decided: bool

    def to_dict(self) -> dict:
        return {
            "sequence": self.sequence,
            "source": self.source,
            "frames": len(self.frames),
            **self.best.to_dict(),
            "ambiguous": bool(self.ambiguous),
            "iq_energy_ratio": round(float(self.iq_energy_ratio), 4),
            "iq_decided": bool(self.iq_decided),
            "hypotheses": [h.to_dict() for h in self.hypotheses],
        }


def range_half_energy_ratio(adc: np.ndarray) -> float:
    """E+ / E- of the Blackman-windowed range FFT of int16 frames read as (I, Q).

    Args:
        adc: int16 (B, tx, rx, chirp, sample, 2).

    Returns:
        the energy in bins 1 .. N/2 - 1 over that in N/2 + 1 .. N - 1 (DC and Nyquist left out).
    """
    x = adc[..., 0].astype(np.float32) + 1j * adc[..., 1].astype(np.float32)
    n = x.shape[-1]
    x = x - x.mean(axis=-1, keepdims=True)  # DC offsets say nothing about the order
    spec = np.fft.fft(x * window("blackman", n).astype(np.float32), axis=-1)
    power = (np.abs(spec) ** 2).reshape(-1, n).sum(axis=0)
    pos, neg = power[1 : n // 2].sum(), power[n // 2 + 1 :].sum()
    return float(pos / max(neg, 1e-30))


def pick_frames(valid: np.ndarray, num_frames: int) -> np.ndarray:
    """`num_frames` indices spread evenly over the frames where `valid` is True."""
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        raise ValueError("no frame has a ground-truth target velocity")
    if num_frames <= 0:
        raise ValueError(f"num_frames: expected > 0, found {num_frames}")
    pick = np.unique(np.linspace(0, idx.size - 1, min(num_frames, idx.size)).round().astype(int))
    return idx[pick]


def _mirror(cloud: PointCloud, s_az: int, s_el: int) -> PointCloud:
    """The cloud under flipped array signs: negate y (s_az = -1) and z (s_el = -1)."""
    return cloud._replace(y=cloud.y * s_az, z=cloud.z * s_el)


def score_hypothesis(
    conventions: RadarConventions, estimates, target: np.ndarray
) -> HypothesisScore:
    """Score Doppler-LSQ `estimates` (a batched `EgoVelocityEstimate`) against `target` (B, 3)."""
    ok = np.asarray(estimates.valid, bool) & np.all(np.isfinite(target), axis=1)
    if not ok.any():
        return HypothesisScore(conventions, (np.nan,) * 3, float("nan"), 0)
    v = np.asarray(estimates.velocity, np.float64)[ok]
    err = np.median(np.abs(v - target[ok]), axis=0)
    inl = np.asarray(estimates.num_inliers, np.float64)[ok]
    pts = np.maximum(np.asarray(estimates.num_points, np.float64)[ok], 1.0)
    return HypothesisScore(
        conventions, tuple(float(e) for e in err), float(np.mean(inl / pts)), int(ok.sum())
    )


def check_conventions(
    seq: Sequence,
    target: np.ndarray,
    valid: np.ndarray,
    *,
    num_frames: int = 20,
    batch_size: int = 8,
    seed: int = 0,
    iq_ratio: float = 3.0,
    margin: float = 0.25,
    min_gap: float = 0.02,
    detection: DetectionConfig | None = None,
) -> ConventionCheck:
    """Find the sign conventions of `seq`'s board that best explain its ground truth.

    Args:
        seq: an opened sequence (its `calib.conventions` are ignored: every hypothesis is tried).
        target: (N, 3) target radar-frame velocity at the frame stamps (m/s), e.g. from
            `egovel_jax.dataset.target_velocity`; valid: (N,) which frames have it.
        num_frames: frames to use, spread over the valid ones.
        batch_size: frames per detector call.
        seed: RANSAC key.
        iq_ratio: the range-energy ratio that decides the I/Q order (module docstring).
        margin, min_gap: the ambiguity test (module docstring).
        detection: detector settings (None: `DetectionConfig()`).

    Returns:
        `ConventionCheck`.

    Raises:
        ValueError: shapes of target/valid do not match the sequence, or no frame has a target.
    """
    from ..baselines import doppler_lsq  # the baseline depends on radar, not the reverse

    target = np.asarray(target, np.float64)
    valid = np.asarray(valid, bool)
    if target.shape != (seq.num_frames, 3) or valid.shape != (seq.num_frames,):
        raise ValueError(
            f"target/valid: expected ({seq.num_frames}, 3) and ({seq.num_frames},), found "
            f"{target.shape} and {valid.shape}"
        )
    if iq_ratio <= 1.0:
        raise ValueError(f"iq_ratio: expected > 1, found {iq_ratio}")
    detection = DetectionConfig() if detection is None else detection
    frames = pick_frames(valid, num_frames)
    adc = np.stack([np.asarray(seq.adc_frame_raw(int(i))) for i in frames])
    ratio = range_half_energy_ratio(adc)
    if ratio >= iq_ratio:
        iq_orders = ("IQ",)
    elif ratio <= 1.0 / iq_ratio:
        iq_orders = ("QI",)
    else:
        iq_orders = IQ_ORDERS
        log.warning(
            "%s: range-spectrum energy ratio E+/E- = %.2f does not decide the I/Q order "
            "(threshold %.1f); fitting both",
            seq.name,
            ratio,
            iq_ratio,
        )
    tgt = target[frames]
    scores = []
    for iq, s_d in itertools.product(iq_orders, (1, -1)):
        calib = dataclasses.replace(
            seq.calib, conventions=RadarConventions(doppler_sign=s_d, iq_order=iq)
        )
        detector = make_detector(calib, detection)
        clouds = [detector(adc[a : a + batch_size]) for a in range(0, adc.shape[0], batch_size)]
        cloud = jax.tree_util.tree_map(lambda *p: np.concatenate(p), *clouds)
        for s_az, s_el in itertools.product((1, -1), (1, -1)):
            conv = RadarConventions(s_az, s_el, s_d, iq)
            est = doppler_lsq(_mirror(cloud, s_az, s_el), jax.random.key(seed))
            scores.append(score_hypothesis(conv, est, tgt))
    # Eligible: at least half the best valid count; eligible ones first, each group by total.
    enough = max(1, max(h.valid_frames for h in scores) / 2)
    ranked = sorted(scores, key=lambda h: (h.valid_frames < enough, h.total))
    best, runner_up = ranked[0], ranked[1]
    if best.valid_frames < enough:
        raise ValueError(f"{seq.name}: no hypothesis gave a valid Doppler-LSQ fit on any frame")
    ambiguous = runner_up.valid_frames >= enough and (
        runner_up.total < best.total * (1.0 + margin) or runner_up.total - best.total < min_gap
    )
    if ambiguous:
        log.warning(
            "%s: conventions ambiguous: best %s (sum of median errors %.3f m/s) vs runner-up "
            "%s (%.3f m/s)",
            seq.name,
            best.conventions.to_dict(),
            best.total,
            runner_up.conventions.to_dict(),
            runner_up.total,
        )
    return ConventionCheck(
        sequence=seq.name,
        source=seq.source,
        frames=tuple(int(i) for i in frames),
        best=best.conventions,
        hypotheses=tuple(ranked),
        ambiguous=ambiguous,
        iq_energy_ratio=ratio,
        iq_decided=len(iq_orders) == 1,
    )


def check_sequence_conventions(
    seq: str | Path,
    *,
    root: str | Path | None = None,
    num_frames: int = 20,
    write: bool = True,
    seed: int = 0,
) -> tuple[ConventionCheck, Path | None]:
    """Open a sequence, fit every hypothesis against its ground truth, and store the best.

    Args:
        seq: a sequence name (short or full) or a path to its folder.
        root: look for the named sequence under this data root (default: the resolution order
            of docs/design.md §3, real data then simulated).
        num_frames: frames used (spread over those with a target).
        write: write `calib/cascade/conventions.json` beside the sequence (atomically); an
            ambiguous check leaves an existing file with other conventions as it is.
        seed: RANSAC key.

    Returns:
        (the check, the path written or None).

    Raises:
        FileNotFoundError: no such sequence (under `root`) or no calib folder.
        ValueError: malformed files, or no frame with ground truth.
    """
    from ..coloradar import open_sequence
    from ..dataset import target_velocity  # the dataset module builds on radar

    if root is not None and not Path(seq).is_dir():
        full = layout.canonical_name(str(seq))
        found = layout.find_in_root(Path(root), full)
        if found is None:
            raise FileNotFoundError(f"{root}: no sequence folder for {full!r}")
        seq = found
    s = open_sequence(seq)
    target, valid, where = target_velocity(s)
    log.info("%s (%s): target velocity from %s", s.name, s.source, where)
    check = check_conventions(s, target, valid, num_frames=num_frames, seed=seed)
    if not write:
        return check, None
    path = layout.find_calib_dir(s.path) / layout.CONVENTIONS
    # Sequences of one release share their calib: an ambiguous check (a forward-only ride cannot
    # tell the azimuth sign) must not replace what a clear one on another sequence found.
    stored = read_conventions(path) if check.ambiguous and path.is_file() else None
    if stored is not None and stored != check.best:
        log.warning(
            "%s: conventions ambiguous, %s kept as it is (%s; this check's best: %s); check a "
            "sequence with sideways and vertical motion, or delete the file to store this one",
            s.name,
            path,
            stored,
            check.best,
        )
        return check, None
    write_conventions(path, check.best)
    log.info("%s: wrote %s", s.name, path)
    return check, path
