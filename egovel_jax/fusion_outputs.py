"""What `experiments.fuse` writes and prints for one fused sequence: fuse.json, estimates.csv,
TUM trajectories, plots and the MSE/MAE table (docs/design.md §8)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .metrics import BOUND_FACTOR, BOUND_MARGIN

if TYPE_CHECKING:
    from .fusion import FuseResult


def write_outputs(res: FuseResult, out_dir: Path, plots: bool = True) -> Path:
    """fuse.json, estimates.csv, TUM trajectories and plots under out_dir/<sequence>/."""
    from . import plots as plotting

    d = Path(out_dir) / res.sequence
    d.mkdir(parents=True, exist_ok=True)
    (d / "fuse.json").write_text(json.dumps(res.summary, indent=1) + "\n")
    with open(d / "estimates.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "method", "vx", "vy", "vz", "sx", "sy", "sz", "gt_vx", "gt_vy", "gt_vz"])
        for name, e in res.estimates.items():
            sig = (
                np.sqrt(np.diagonal(e.covariance, axis1=1, axis2=2))
                if e.covariance is not None
                else np.full_like(e.velocity, np.nan)
            )
            for k in range(res.timestamps.size):
                w.writerow(
                    [
                        f"{res.timestamps[k]:.6f}",
                        name,
                        *(f"{x:.6f}" for x in e.velocity[k]),
                        *(f"{x:.6f}" for x in sig[k]),
                        *(f"{x:.6f}" for x in res.truth[k]),
                    ]
                )
    traj = d / "trajectories"
    traj.mkdir(exist_ok=True)
    for name, e in res.estimates.items():
        write_tum(traj / f"{name}.tum", res.timestamps, e.radar_position, e.radar_quaternion_xyzw)
    if plots:
        plotting.plot_velocities(res, d / "velocity.png")
        plotting.plot_network_sigma(res, d / "network_sigma.png")
        plotting.plot_nees(res, d / "nees.png")
    return d


def write_tum(path: Path, t, p, q):
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
    if not ok.any():
        return  # a method without a trajectory (doppler_lsq alone) gets no file
    rows = np.column_stack([t[ok], p[ok], q[ok]])
    np.savetxt(path, rows, fmt="%.6f", header="timestamp tx ty tz qx qy qz qw", comments="# ")


def format_table(summary: dict) -> str:
    """The per-method MSE/MAE table printed by `experiments.fuse`."""
    poses = all("mae_poses" in m for m in summary["methods"].values())
    width = max(24, *(len(name) for name in summary["methods"]))
    lines = [
        f"{summary['sequence']} ({summary['source']}, target from {summary['target_source']},"
        f" {summary['frames_scored']} frames)",
        f"{'method':{width}s} {'MSE x':>8s} {'MSE y':>8s} {'MSE z':>8s} "
        f"{'MAE x':>8s} {'MAE y':>8s} {'MAE z':>8s}"
        + (f" {'MAEp x':>8s} {'MAEp y':>8s} {'MAEp z':>8s}" if poses else ""),
    ]
    for name, m in summary["methods"].items():
        lines.append(
            f"{name:{width}s} "
            + " ".join(f"{v:8.4f}" for v in m["mse"])
            + " "
            + " ".join(f"{v:8.4f}" for v in m["mae"])
            + ("".join(f" {v:8.4f}" for v in m["mae_poses"]) if poses else "")
        )
    if poses:
        lines.append("MAEp: against the pose-derived target (10 Hz poses through the spline)")
    if "fusion_bound" in summary:
        lines.append(bound_line(summary["fusion_bound"]))
    return "\n".join(lines)


def bound_misses(bound: dict, sequence: str | None = None) -> list[str]:
    """The cases of `metrics.fusion_bound` that miss it, as "method axis: MAE > bound"."""
    where = f"{sequence} " if sequence else ""
    return [
        f"{where}{name} {axis}: {mae:.3f} > {b:.3f}"
        for name, m in bound["methods"].items()
        for axis, mae, b, ok in zip("xyz", m["mae"], m["bound"], m["within"], strict=True)
        if not ok
    ]


def bound_line(bound: dict, misses: list[str] | None = None) -> str:
    """One line: how many fused method-axis cases are within the fusion bound, and the misses."""
    misses = bound_misses(bound) if misses is None else misses
    line = (
        f"Within the fusion bound ({BOUND_FACTOR} x the better of input and IMU alone + "
        f"{BOUND_MARGIN} m/s): "
        f"{bound['within']} of {bound['cases']} method-axis cases"
    )
    return line + (f"; misses: {'; '.join(misses)}" if misses else "")
