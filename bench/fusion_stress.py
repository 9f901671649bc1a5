"""Random stress cases for the fusion bound (docs/fusion.md, "Random stress cases").

`tests/test_fusion_matrix.py` checks 21 hand-made cases. This draws many at random, each a
simulated IMU stream (place, IMU grade, mounting, IMU rate and seed drawn) and a velocity source
made from the exact radar velocity with faults drawn independently:

- white or AR(1) errors (rho 0, 0.5, 0.9 or 0.97 per frame), sigma 0.02-0.3 m/s per axis;
- a claimed sigma 0.2-3x the true one per axis (over- and underconfident);
- with probability 0.5 a constant bias (0.2 m/s per axis, normal), 0.3 a forward-speed scale
  error (0.8-1.2), 0.4 one to three bursts of 1-10 frames (1-10 m/s), 0.3 a failure of 5 frames
  or more with an offset of 1-10 m/s, 0.3 a dropout of 2-15 frames.

A source that fails within its first 5 frames cannot start the filter: those cases start from
the truth, the others from the data, as `experiments.fuse` does. Each case runs `_vm` and
`_vm_sigma` with the robust rules and checks the bound of docs/design.md §10 per axis (MAE <=
1.1 x the better of the source and the IMU alone + 0.02 m/s) and that every output is finite.

    python -m bench.fusion_stress --cases 80 --workers 2 --out results/fusion_stress.jsonl

Prints the cases outside the bound and a summary line; one JSON line per case in `--out`
(appended: a rerun with `--start` continues a run).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

PLACES = ("outdoors_run0", "longboard_run2", "edgar_army_run5", "ec_hallways_run1")
MOUNTINGS = ("default", "upside_down", "rotated", "upright")
FUSED = ("cvrdcnet_ekf_vm", "cvrdcnet_ekf_vm_sigma")
DURATION = 24.0
FRAMES_TO_START = 5  # a failure before this frame gives the filter its start


def _ar1(rng, n: int, rho: float, sigma: np.ndarray) -> np.ndarray:
    """(n, 3) stationary AR(1) errors of standard deviation sigma."""
    e = np.zeros((n, 3))
    e[0] = rng.normal(0.0, sigma)
    innovation = sigma * np.sqrt(1.0 - rho**2)
    for k in range(1, n):
        e[k] = rho * e[k - 1] + rng.normal(0.0, 1.0, 3) * innovation
    return e


def draw_source(rng, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict, bool]:
    """A faulty source around `truth` (N, 3): (mean, covariance, faults, fails_at_start)."""
    n = truth.shape[0]
    sigma = rng.uniform(0.02, 0.3, 3)
    rho = float(rng.choice([0.0, 0.5, 0.9, 0.97]))
    err = _ar1(rng, n, rho, sigma)
    claimed = sigma * rng.uniform(0.2, 3.0, 3)
    faults = {"sigma": sigma.round(3).tolist(), "rho": rho,
              "claim_factor": (claimed / sigma).round(2).tolist()}  # fmt: skip
    if rng.random() < 0.5:
        bias = rng.normal(0.0, 0.2, 3)
        err += bias
        faults["bias"] = bias.round(3).tolist()
    if rng.random() < 0.3:
        scale = rng.uniform(0.8, 1.2)
        err[:, 0] += (scale - 1.0) * truth[:, 0]
        faults["x_scale"] = round(float(scale), 3)
    if rng.random() < 0.4:
        bursts = []
        for _ in range(int(rng.integers(1, 4))):
            k0, length = int(rng.integers(0, n)), int(rng.integers(1, 11))
            err[k0 : k0 + length] += rng.normal(0.0, 1.0, 3) * rng.uniform(1.0, 10.0)
            bursts.append([k0, length])
        faults["bursts"] = bursts
    fails_at_start = False
    if rng.random() < 0.3:
        k0, length = int(rng.integers(0, n // 2)), int(rng.integers(5, n))
        offset = rng.normal(0.0, 1.0, 3) * rng.uniform(1.0, 10.0)
        err[k0 : k0 + length] += offset
        faults["failure"] = [k0, length, offset.round(2).tolist()]
        fails_at_start = k0 < FRAMES_TO_START
    mean = truth + err
    if rng.random() < 0.3:
        k0, length = int(rng.integers(0, n)), int(rng.integers(2, 16))
        mean[k0 : k0 + length] = np.nan
        faults["dropout"] = [k0, length]
    cov = np.broadcast_to(np.diag(claimed**2), (n, 3, 3)).copy()
    return mean, cov, faults, fails_at_start


def run_case(case: int, seed: int = 1000) -> dict:
    """Draw case `case` (its own generator, seed + case) and fuse it: one JSON-able row."""
    from egovel_jax.fusion import FuseConfig, run_methods, summarise
    from egovel_jax.sim import SimConfig, imu_only_sequence

    rng = np.random.default_rng(seed + case)
    place = str(rng.choice(PLACES))
    config = SimConfig(
        duration=DURATION,
        imu_grade=str(rng.choice(["tactical", "consumer"])),
        imu_mounting=str(rng.choice(MOUNTINGS)),
        seed=int(rng.integers(0, 1000)),
        imu_rate=float(rng.choice([100.0, 200.0, 400.0])),
    )
    t0 = time.perf_counter()
    seq, truth = imu_only_sequence(place, config)
    mean, cov, faults, fails_at_start = draw_source(rng, truth)
    init = "groundtruth" if fails_at_start else "data"
    estimates = run_methods(seq, mean, cov, truth, FuseConfig(init=init))
    summary = summarise(estimates, truth)
    imu, source = (np.asarray(summary[k]["mae"]) for k in ("imu_only", "cvrdcnet"))
    bound = 1.1 * np.minimum(source, imu) + 0.02
    row = {
        "case": case,
        "place": place,
        "imu_grade": config.imu_grade,
        "imu_mounting": config.imu_mounting,
        "imu_rate": config.imu_rate,
        "init": init,
        "faults": faults,
        "source": source.round(4).tolist(),
        "imu_only": imu.round(4).tolist(),
        "bound": bound.round(4).tolist(),
    }
    within, finite = True, True
    for name in FUSED:
        est = estimates[name]
        mae = np.asarray(summary[name]["mae"])
        row[name] = mae.round(4).tolist()
        within &= bool(np.all(mae <= bound))
        finite &= bool(np.isfinite(est.velocity).all() and np.isfinite(est.covariance).all())
    row |= {"within": within, "finite": finite, "seconds": round(time.perf_counter() - t0, 1)}
    return row


def summarise_rows(rows: list[dict]) -> dict:
    """Counts over cases: within the bound, finite, and per fault how often it is outside."""
    outside = [r for r in rows if not r["within"]]
    by_fault = {}
    for fault in ("bias", "x_scale", "bursts", "failure", "dropout"):
        with_fault = [r for r in rows if fault in r["faults"]]
        by_fault[fault] = [sum(not r["within"] for r in with_fault), len(with_fault)]
    return {
        "cases": len(rows),
        "within": len(rows) - len(outside),
        "finite": sum(r["finite"] for r in rows),
        "outside_by_fault": by_fault,
        "worst_excess": max((_excess(r) for r in rows), default=0.0),
    }


def _excess(row: dict) -> float:
    """The largest ratio of a fused MAE to its bound (<= 1 within)."""
    bound = np.asarray(row["bound"])
    return float(max(np.max(np.asarray(row[name]) / bound) for name in FUSED))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=80, help="how many cases (default 80)")
    parser.add_argument("--start", type=int, default=0, help="first case index (default 0)")
    parser.add_argument("--seed", type=int, default=1000, help="case i draws from seed + i")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--out", type=Path, default=Path("results/fusion_stress.jsonl"))
    args = parser.parse_args(argv)
    if args.cases < 1 or args.workers < 1:
        parser.error(f"--cases and --workers must be >= 1, got {args.cases}, {args.workers}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cases = range(args.start, args.start + args.cases)
    rows = []
    context = multiprocessing.get_context("spawn")  # JAX does not survive a fork
    with (
        ProcessPoolExecutor(args.workers, mp_context=context) as pool,
        args.out.open("a") as out,
    ):
        jobs = pool.map(run_case, cases, [args.seed] * len(cases))
        for row in tqdm(jobs, total=len(cases), desc="stress cases", unit="case"):
            out.write(json.dumps(row) + "\n")
            out.flush()
            rows.append(row)
            if not row["within"]:
                tqdm.write(
                    f"case {row['case']} outside: {row['place']} {row['imu_grade']} "
                    f"{row['imu_mounting']} {row['faults']}; source {row['source']}, IMU alone "
                    f"{row['imu_only']}, bound {row['bound']}, _vm {row[FUSED[0]]}, "
                    f"_vm_sigma {row[FUSED[1]]}"
                )
    print(json.dumps(summarise_rows(rows)))


if __name__ == "__main__":
    main()
