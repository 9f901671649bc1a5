"""Ground-truth kinematics of any rig sensor from the base poses (docs/design.md §5).

The Coloradar ground truth is T_world_base at about 10 Hz (lidar SLAM). The learning target is
the cascade radar's linear velocity in the radar frame at radar timestamps:

    v_r = R_br^T (R_wb^T v_wb + omega_b x p_br),

with v_wb = d p_wb / dt (world frame), omega_b the base's angular velocity in the base frame
(R_wb^T dR_wb/dt = [omega_b]x), and (R_br, p_br) = T_base_cascade. The same construction gives
any sensor S (e.g. the IMU, T_base_imu): its world position, orientation R_world_sensor,
world-frame velocity v_world_sensor = v_wb + R_wb (omega_b x p_bs), body-frame velocity
v_sensor = R_ws^T v_world_sensor and angular velocity omega_sensor = R_bs^T omega_b.

Fit (`fit_base_trajectory`):
- positions: a cubic smoothing spline per axis (scipy `make_smoothing_spline`), differentiated
  analytically;
- orientation: the quaternions are made sign-continuous (q and -q are the same rotation; each
  is flipped to the hemisphere of its predecessor), each of the 4 components gets the same
  smoothing spline, and the angular velocity comes from the exact identity, valid for a
  non-unit spline value q~ = s q:  omega_b = 2 vec(conj(q~) (x) dq~/dt) / |q~|^2
  (from dq/dt = 1/2 q (x) (0, omega_b)); the orientation is q~ / |q~|.

Smoothing. Both splines minimise sum_i |y_i - f(t_i)|^2 + lam int |f''|^2. For samples every
dt this is, away from the ends, a low-pass filter with gain 1 / (1 + (f / f_c)^4) where
lam = 1 / (dt (2 pi f_c)^4); the fit is parameterised by that cutoff f_c (Hz). The default
`DEFAULT_CUTOFF_HZ` = 1 Hz: white position noise sigma at rate 1/dt leaves a velocity error of
about sigma * sqrt(0.088 dt (2 pi f_c)^3), 1.5 cm/s for sigma = 1 cm at 10 Hz, while motion
below 0.4 Hz (walking, driving, turning) passes with under 3 % attenuation. A higher cutoff
follows faster motion but amplifies noise as f_c^1.5 (2 Hz: 4 cm/s); `cutoff_hz=None`
interpolates exactly (not-a-knot cubic), right only for noise-free poses. The splines' natural
ends bias the first and last ~1 / f_c seconds.

Stamps outside the ground truth (before the first pose, after the last, or inside a gap longer
than `max_gap` between two poses) are not extrapolated: `outside="raise"` (default) raises a
`GroundTruthSpanError` naming how many and where; `outside="nan"` returns NaN rows there and
`valid=False` in the result's mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from scipy.interpolate import CubicSpline, make_smoothing_spline
from scipy.spatial.transform import Rotation

from .coloradar.types import GroundTruth, Transform

#: Default smoothing cutoff (Hz) of the pose splines; see the module docstring.
DEFAULT_CUTOFF_HZ = 1.0
#: Default longest gap between two poses across which the fit is trusted (s).
DEFAULT_MAX_GAP = 0.5


class GroundTruthSpanError(ValueError):
    """Query stamps fall outside the ground-truth poses (or inside a gap)."""


class BaseKinematics(NamedTuple):
    """The base frame's pose and motion at query stamps (arrays have N rows)."""

    timestamps: np.ndarray  # (N,) s
    R_world_base: np.ndarray  # (N, 3, 3)
    p_world_base: np.ndarray  # (N, 3) m
    v_world_base: np.ndarray  # (N, 3) m/s, d p_world_base / dt
    omega_base: np.ndarray  # (N, 3) rad/s, in the base frame
    valid: np.ndarray  # (N,) bool: inside the poses' span and not in a gap


class SensorKinematics(NamedTuple):
    """A rig sensor's pose and motion at query stamps (arrays have N rows).

    Attributes:
        timestamps: (N,) s.
        R_world_sensor: (N, 3, 3), maps sensor-frame vectors into the world frame.
        p_world_sensor: (N, 3) m, the sensor origin in the world frame.
        v_world_sensor: (N, 3) m/s, velocity of the sensor origin, world frame.
        v_sensor: (N, 3) m/s, the same velocity in the sensor frame (R_world_sensor^T v_world).
        omega_sensor: (N, 3) rad/s, the sensor frame's angular velocity, sensor frame.
        valid: (N,) bool; rows with False are NaN (only with `outside="nan"`).
    """

    timestamps: np.ndarray
    R_world_sensor: np.ndarray
    p_world_sensor: np.ndarray
    v_world_sensor: np.ndarray
    v_sensor: np.ndarray
    omega_sensor: np.ndarray
    valid: np.ndarray


def _quat_conj_product_vec(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """vec(conj(q) (x) dq) for xyzw quaternions (Hamilton product), rows of (N, 4)."""
    qv, qw = q[:, :3], q[:, 3:4]
    dv, dw = dq[:, :3], dq[:, 3:4]
    return qw * dv - dw * qv - np.cross(qv, dv)


def _sign_continuous(quaternions: np.ndarray) -> np.ndarray:
    """Flip each quaternion to the hemisphere of its predecessor (q and -q: same rotation)."""
    dots = np.einsum("ij,ij->i", quaternions[1:], quaternions[:-1])
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0.0, -1.0, 1.0))])
    return quaternions * flips[:, None]


def _check_groundtruth(gt: GroundTruth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(gt.timestamps, np.float64)
    p = np.asarray(gt.positions, np.float64)
    q = np.asarray(gt.quaternions_xyzw, np.float64)
    k = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or p.shape != (k, 3) or q.shape != (k, 4):
        raise ValueError(
            f"groundtruth: expected timestamps (K,), positions (K, 3), quaternions_xyzw (K, 4), "
            f"found {t.shape}, {p.shape}, {q.shape}"
        )
    if k < 5:
        raise ValueError(f"groundtruth: need at least 5 poses to fit a spline, found {k}")
    for name, a in (("timestamps", t), ("positions", p), ("quaternions_xyzw", q)):
        bad = np.flatnonzero(~np.all(np.isfinite(a.reshape(k, -1)), axis=1))
        if bad.size:
            raise ValueError(
                f"groundtruth.{name}: non-finite values at pose {bad[0]} ({bad.size} poses)"
            )
    steps = np.diff(t)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0])
        raise ValueError(
            f"groundtruth.timestamps: expected strictly increasing, found t[{i}]={t[i]!r} then "
            f"t[{i + 1}]={t[i + 1]!r}"
        )
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-2):
        i = int(np.flatnonzero(np.abs(norms - 1.0) > 1e-2)[0])
        raise ValueError(
            f"groundtruth.quaternions_xyzw: expected unit quaternions, found norm {norms[i]:.4f} "
            f"at pose {i}"
        )
    return t, p, q / norms[:, None]


def _spline(t: np.ndarray, y: np.ndarray, cutoff_hz: float | None):
    """Smoothing (cutoff in Hz) or interpolating (None) cubic spline of y (K, d) over t (K,)."""
    if cutoff_hz is None:
        return CubicSpline(t, y, axis=0, bc_type="not-a-knot")
    if cutoff_hz <= 0:
        raise ValueError(f"cutoff_hz: expected > 0 or None, found {cutoff_hz}")
    dt = float(np.median(np.diff(t)))
    lam = 1.0 / (dt * (2.0 * np.pi * cutoff_hz) ** 4)
    return make_smoothing_spline(t, y, lam=lam, axis=0)


@dataclass(frozen=True)
class BaseTrajectory:
    """Smooth fit of T_world_base(t); call `evaluate(timestamps)`. Build with
    `fit_base_trajectory`."""

    pose_timestamps: np.ndarray  # (K,) the fitted poses' stamps, s
    t_ref: float  # fit time origin (first pose): Unix seconds lose precision in the basis
    position: object  # spline of p_world_base(t - t_ref), (K, 3)
    quaternion: object  # spline of the sign-continuous q_world_base(t - t_ref), (K, 4) xyzw
    max_gap: float
    cutoff_hz: float | None
    rotation_cutoff_hz: float | None

    def coverage(self, timestamps) -> np.ndarray:
        """(N,) bool: inside [first, last] pose stamp and not in a gap longer than max_gap."""
        ts = np.asarray(timestamps, np.float64)
        t = self.pose_timestamps
        inside = (ts >= t[0]) & (ts <= t[-1])
        j = np.clip(np.searchsorted(t, ts, side="right"), 1, t.size - 1)
        short = (t[j] - t[j - 1]) <= self.max_gap
        return inside & short

    def evaluate(self, timestamps, outside: Literal["raise", "nan"] = "raise") -> BaseKinematics:
        """Pose, world velocity and body angular velocity of the base at `timestamps` (N,)."""
        ts = np.asarray(timestamps, np.float64)
        if ts.ndim != 1:
            raise ValueError(f"timestamps: expected shape (N,), found {ts.shape}")
        if outside not in ("raise", "nan"):
            raise ValueError(f"outside: expected 'raise' or 'nan', found {outside!r}")
        valid = self.coverage(ts)
        if outside == "raise" and not np.all(valid):
            bad = np.flatnonzero(~valid)
            t = self.pose_timestamps
            raise GroundTruthSpanError(
                f"{bad.size} of {ts.size} query stamps lie outside the ground truth "
                f"[{t[0]!r}, {t[-1]!r}] or in a gap > {self.max_gap} s between poses (first: "
                f"index {bad[0]}, t={ts[bad[0]]!r}); pass outside='nan' to mask them"
            )
        x = np.where(valid, ts, self.pose_timestamps[0]) - self.t_ref
        p = self.position(x)
        v = self.position(x, 1)
        qs = self.quaternion(x)
        dqs = self.quaternion(x, 1)
        n2 = np.einsum("ij,ij->i", qs, qs)
        omega = 2.0 * _quat_conj_product_vec(qs, dqs) / n2[:, None]
        R = Rotation.from_quat(qs / np.sqrt(n2)[:, None]).as_matrix()
        if not np.all(valid):
            nan = ~valid
            p, v, omega, R = p.copy(), v.copy(), omega.copy(), R.copy()
            for a in (p, v, omega, R):
                a[nan] = np.nan
        return BaseKinematics(ts, R, p, v, omega, valid)


def fit_base_trajectory(
    groundtruth: GroundTruth,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
    rotation_cutoff_hz: float | None = None,
    max_gap: float = DEFAULT_MAX_GAP,
) -> BaseTrajectory:
    """Fit smoothing splines to the base poses (see the module docstring).

    Args:
        groundtruth: T_world_base poses (quaternions xyzw, scalar last).
        cutoff_hz: smoothing cutoff of the position spline (Hz); None interpolates.
        rotation_cutoff_hz: the same for the quaternion spline; None uses `cutoff_hz`.
        max_gap: longest interval between two poses (s) inside which stamps count as covered.

    Raises:
        ValueError: malformed ground truth (shapes, < 5 poses, non-finite values, stamps not
            strictly increasing, non-unit quaternions), naming the field and the pose.
    """
    t, p, q = _check_groundtruth(groundtruth)
    rot_cut = cutoff_hz if rotation_cutoff_hz is None else rotation_cutoff_hz
    x = t - t[0]
    return BaseTrajectory(
        pose_timestamps=t,
        t_ref=float(t[0]),
        position=_spline(x, p, cutoff_hz),
        quaternion=_spline(x, _sign_continuous(q), rot_cut),
        max_gap=float(max_gap),
        cutoff_hz=cutoff_hz,
        rotation_cutoff_hz=rot_cut,
    )


def sensor_kinematics(
    groundtruth: GroundTruth | BaseTrajectory,
    T_base_sensor: Transform,
    timestamps,
    *,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
    outside: Literal["raise", "nan"] = "raise",
    max_gap: float = DEFAULT_MAX_GAP,
) -> SensorKinematics:
    """Pose, velocity and angular velocity of the sensor S = T_base_sensor at `timestamps`.

    `v_world_sensor = v_wb + R_wb (omega_b x p_bs)`, `v_sensor = R_bs^T (R_wb^T v_wb +
    omega_b x p_bs)`, `omega_sensor = R_bs^T omega_b`, `R_world_sensor = R_wb R_bs`,
    `p_world_sensor = p_wb + R_wb p_bs` (docs/design.md §5).

    Args:
        groundtruth: the poses, or an already fitted `BaseTrajectory` (fit once, query for the
            radar and the IMU stamps; `cutoff_hz` and `max_gap` are then ignored).
        T_base_sensor: maps sensor-frame points into the base frame (Coloradar base_to_*.txt).
        timestamps: (N,) query stamps, same clock as the poses (Unix s).
        cutoff_hz: smoothing cutoff (Hz) when fitting here; None interpolates.
        outside: "raise" (GroundTruthSpanError) or "nan" (NaN rows, `valid` False) for stamps
            the poses do not cover.
        max_gap: see `fit_base_trajectory`.
    """
    traj = (
        groundtruth
        if isinstance(groundtruth, BaseTrajectory)
        else fit_base_trajectory(groundtruth, cutoff_hz=cutoff_hz, max_gap=max_gap)
    )
    base = traj.evaluate(timestamps, outside=outside)
    R_bs = T_base_sensor.rotation
    p_bs = np.asarray(T_base_sensor.translation, np.float64)
    v_base = np.einsum("nji,nj->ni", base.R_world_base, base.v_world_base)  # R_wb^T v_wb
    v_lever = v_base + np.cross(base.omega_base, p_bs[None, :])  # sensor origin, base frame
    return SensorKinematics(
        timestamps=base.timestamps,
        R_world_sensor=base.R_world_base @ R_bs,
        p_world_sensor=base.p_world_base + base.R_world_base @ p_bs,
        v_world_sensor=np.einsum("nij,nj->ni", base.R_world_base, v_lever),
        v_sensor=v_lever @ R_bs,  # rows: R_bs^T v
        omega_sensor=base.omega_base @ R_bs,
        valid=base.valid,
    )


def radar_velocity(
    groundtruth: GroundTruth | BaseTrajectory,
    T_base_cascade: Transform,
    timestamps,
    **kwargs,
) -> np.ndarray:
    """The network's target: the radar's linear velocity in the radar frame, (N, 3) m/s.

    `v_r = R_br^T (R_wb^T v_wb + omega_b x p_br)` at the radar `timestamps` (docs/design.md §5);
    keyword arguments as `sensor_kinematics`.
    """
    return sensor_kinematics(groundtruth, T_base_cascade, timestamps, **kwargs).v_sensor
