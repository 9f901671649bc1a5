"""Reproduce the paper's Table II: every method on every test sequence.

    python -m experiments.evaluate [--seqs outdoor0 longboard2 longboard5 edgar_army5]
                                   [--checkpoint runs/cpu] [--out results]

Writes OUT/table.md (laid out like Table II: MSE and MAE per axis and mean sigma, with the paper's
Coloradar numbers beside ours, labelled as the paper's), OUT/table.csv, OUT/summary.json, and per
sequence the `experiments.fuse` outputs plus a calibration plot. Every row names its data source.

Every method carries two MAEs: `mae` against the scoring target (the simulator's exact velocity
on simulated data, the poses on real data) and `mae_poses` against the pose-derived target (the
10 Hz poses through the ground-truth spline, as real data is scored; `fusion.pose_target`). On
real data the two are equal; on simulated data their difference is the pose target's own error,
which `summary.json` gives per sequence as `pose_target`.
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egovel_jax import metrics, plots
from egovel_jax.coloradar.layout import PAPER_SPLITS
from egovel_jax.fusion import FuseConfig, fuse_sequence
from egovel_jax.fusion_outputs import bound_line, bound_misses

from .common import (
    add_filter_arguments,
    ensure_sequence,
    filter_config,
    require_checkpoint,
    run_reporting_errors,
    setup_logging,
)

TEST_SEQUENCES = PAPER_SPLITS["test"]
#: Paper Table II, CV-RDCNet + EKF (v_m), MAE (x, y, z) m/s on real Coloradar (docs/design.md §8).
PAPER_MAE = {
    "outdoors_run0": (0.1023, 0.0749, 0.0382),
    "longboard_run2": (0.1676, 0.3370, 0.0744),
    "longboard_run5": (0.2156, 0.5475, 0.0891),
    "edgar_army_run5": (0.0983, 0.0798, 0.0585),
}


@dataclass(frozen=True)
class EvaluateArgs:
    seqs: tuple[str, ...] = TEST_SEQUENCES
    checkpoint: Path = Path("runs/cpu")
    out: Path = Path("results")
    progress: bool = True
    fuse: FuseConfig = FuseConfig()


def _fmt(xs) -> list[str]:
    return [f"{x:.4f}" if x is not None and np.isfinite(x) else "n/a" for x in xs]


def _bound_over_sequences(sequences: dict) -> dict:
    """The fusion bound's cases summed over the sequences, with every miss named."""
    bounds = {name: s["fusion_bound"] for name, s in sequences.items()}
    return {
        "cases": sum(b["cases"] for b in bounds.values()),
        "within": sum(b["within"] for b in bounds.values()),
        "misses": [m for name, b in bounds.items() for m in bound_misses(b, name)],
    }


def run(args: EvaluateArgs) -> dict:
    require_checkpoint(args.checkpoint)
    args.out.mkdir(parents=True, exist_ok=True)
    rows, summary = [], {"checkpoint": str(args.checkpoint), "sequences": {}}
    for name in args.seqs:
        ensure_sequence(name)
        res = fuse_sequence(
            name, args.checkpoint, args.out, args.fuse, classical=True, progress=args.progress
        )
        summary["sequences"][res.sequence] = res.summary
        observed = {}
        for method, e in res.estimates.items():
            m = res.summary["methods"][method]
            rows.append(
                {
                    "sequence": res.sequence,
                    "source": res.source,
                    "method": method,
                    "frames": m["frames"],
                    "mse": m["mse"],
                    "mae": m["mae"],
                    "mae_poses": m.get("mae_poses"),
                    "mean_sigma": m.get("mean_sigma"),
                    "nll": m.get("nll"),
                    "coverage_1sigma": m.get("coverage_1sigma"),
                    "coverage_2sigma": m.get("coverage_2sigma"),
                }
            )
            if e.covariance is not None and m["frames"] > 0:
                levels, obs = metrics.calibration_curve(e.velocity, e.covariance, res.truth)
                observed[method] = obs
        plots.plot_calibration(
            levels,
            observed,
            args.out / res.sequence / "calibration.png",
            f"{res.sequence}: calibration",
        )
    summary["fusion_bound"] = _bound_over_sequences(summary["sequences"])
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    with open(args.out / "table.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "sequence",
                "source",
                "method",
                "frames",
                "mse_x",
                "mse_y",
                "mse_z",
                "mae_x",
                "mae_y",
                "mae_z",
                "mae_poses_x",
                "mae_poses_y",
                "mae_poses_z",
                "sigma_x",
                "sigma_y",
                "sigma_z",
                "nll",
                "cov1_x",
                "cov1_y",
                "cov1_z",
                "cov2_x",
                "cov2_y",
                "cov2_z",
            ]
        )
        for r in rows:
            w.writerow(
                [
                    r["sequence"],
                    r["source"],
                    r["method"],
                    r["frames"],
                    *r["mse"],
                    *r["mae"],
                    *(r["mae_poses"] or [""] * 3),
                    *(r["mean_sigma"] or [""] * 3),
                    r["nll"] or "",
                    *(r["coverage_1sigma"] or [""] * 3),
                    *(r["coverage_2sigma"] or [""] * 3),
                ]
            )
    md = [
        "# Table II (reproduction)",
        "",
        f"Checkpoint `{args.checkpoint}`. MSE in (m/s)^2, MAE and mean sigma in m/s, radar "
        "frame, at radar stamps. Rows marked *paper* are the paper's numbers on real Coloradar "
        "(CV-RDCNet + EKF (v_m), MAE only), for comparison; every other row was computed here, "
        "on the data source given. MAE is against the scoring target (simulated data: the "
        "simulator's exact velocity; real data: the poses), MAE poses against the pose-derived "
        "target (the 10 Hz poses through the ground-truth spline), as real data is scored.",
        "",
        "| sequence | source | method | frames | MSE x | MSE y | MSE z | MAE x | MAE y | MAE z "
        "| MAE poses x | MAE poses y | MAE poses z "
        "| sigma x | sigma y | sigma z | 1-sigma cov. (mean) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cov = f"{np.mean(r['coverage_1sigma']):.2f}" if r["coverage_1sigma"] else ""
        md.append(
            f"| {r['sequence']} | {r['source']} | {r['method']} | {r['frames']} | "
            + " | ".join(
                _fmt(r["mse"])
                + _fmt(r["mae"])
                + (_fmt(r["mae_poses"]) if r["mae_poses"] else [""] * 3)
                + (_fmt(r["mean_sigma"]) if r["mean_sigma"] else [""] * 3)
            )
            + f" | {cov} |"
        )
        if r["method"] == "cvrdcnet_ekf_vm" and r["sequence"] in PAPER_MAE:
            md.append(
                f"| {r['sequence']} | *paper (Coloradar)* | cvrdcnet_ekf_vm | | | | | "
                # Real data is scored against its poses: the paper's MAE is both columns.
                + " | ".join(_fmt(PAPER_MAE[r["sequence"]]) * 2)
                + " | | | | |"
            )
    bound = summary["fusion_bound"]
    md += ["", bound_line(bound, bound["misses"]) + "."]
    (args.out / "table.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seqs", nargs="+", default=list(TEST_SEQUENCES))
    p.add_argument("--checkpoint", type=Path, default=EvaluateArgs.checkpoint)
    p.add_argument("--out", type=Path, default=EvaluateArgs.out)
    add_filter_arguments(p)
    p.add_argument("--no-progress", dest="progress", action="store_false")
    a = p.parse_args(argv)
    setup_logging()
    return run_reporting_errors(
        lambda: run(
            EvaluateArgs(
                tuple(a.seqs),
                a.checkpoint,
                a.out,
                a.progress,
                filter_config(a),
            )
        )
    )


if __name__ == "__main__":
    raise SystemExit(main())
