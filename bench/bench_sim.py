"""Simulator speed: ADC frames/s of `egovel_jax.sim` per place, and one sequence written to disk.

    python -m bench.bench_sim [--frames 6] [--duration 2] [--json PATH]

- `synthesis`: `SequenceSimulator(name).adc_frame(i)` (propagation paths, FMCW synthesis of
  every scatterer on the 12 x 16 x 16 x 256 TDM-MIMO frame, receiver errors, noise, int16) for
  the first `frames` frames of one run per place, in memory, once per synthesis method
  (`fmcw.METHODS`: "exact", the matrix product, and "nufft", finufft; `frames_per_s` is the
  default method's, `frames_per_s_by_method` each one's);
- `write`: `simulate_sequence` of a `duration`-second sequence into a temporary folder (frames,
  IMU, ground truth, truth file, the set's calib), i.e. what `make data` does per sequence.

The reference is the sensor itself: the cascade radar records 5 frames/s, so `x_real_time` is
frames/s / 5. docs/design.md §10 asks >= 20 frames/s.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from bench import _timing
from egovel_jax.sim import SequenceSimulator, SimConfig, fmcw, simulate_sequence

PLACES = ("outdoors0", "longboard2", "edgar_army5", "ec_hallways0")
RADAR_RATE_HZ = 5.0


def run(
    frames: int = 6, duration: float = 2.0, places: tuple[str, ...] = PLACES, write: bool = True
) -> dict:
    """Frames/s per place (in memory) and of one written sequence; a JSON-ready dict.

    Raises:
        ValueError: frames < 1 or duration <= 0.
    """
    if frames < 1:
        raise ValueError(f"frames: expected >= 1, found {frames}")
    if duration <= 0:
        raise ValueError(f"duration: expected > 0 s, found {duration}")
    synthesis = []
    for name in places:
        cfg = SimConfig(duration=max(duration, frames / RADAR_RATE_HZ))
        by_method = {}
        for method in fmcw.METHODS:
            sim = SequenceSimulator(name, cfg, synthesis=method)
            n = min(frames, sim.num_frames)
            sim.adc_frame(0)  # warm-up (workspace allocation, BLAS threads, finufft plans)
            times, paths = [], []
            for i in range(n):
                t0 = time.perf_counter()
                fp = sim.frame_paths(i)
                sim.adc_frame(i, fp)
                times.append(time.perf_counter() - t0)
                paths.append(fp.num_paths)
            by_method[method] = _timing.summarize(times, n, 1, None)
        t = by_method[fmcw.DEFAULT_METHOD]
        synthesis.append(
            {
                "sequence": sim.name,
                "frames": n,
                "mean_paths_per_frame": sum(paths) / n,
                "method": fmcw.DEFAULT_METHOD,
                "timing_per_frame": t,
                "frames_per_s": 1.0 / t.median,
                "x_real_time": 1.0 / t.median / RADAR_RATE_HZ,
                "timing_per_frame_by_method": by_method,
                "frames_per_s_by_method": {m: 1.0 / v.median for m, v in by_method.items()},
            }
        )
    out = {"synthesis": synthesis}
    if write:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = simulate_sequence(places[0], d, SimConfig(duration=duration), progress=False)
            wall = time.perf_counter() - t0
        out["write"] = {
            "sequence": res.path.name,
            "duration_s": duration,
            "frames": res.frames,
            "bytes": res.bytes,
            "wall_s": wall,
            "frames_per_s": res.frames / wall,
            "x_real_time": res.frames / wall / RADAR_RATE_HZ,
        }
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--places", nargs="+", default=list(PLACES))
    ap.add_argument("--json", default=None, help="write the figures here")
    a = ap.parse_args(argv)
    res = _timing.wrap("sim", lambda: run(a.frames, a.duration, tuple(a.places)))
    for s in res["synthesis"]:
        per = "  ".join(f"{m} {v:6.2f}" for m, v in s["frames_per_s_by_method"].items())
        print(
            f"{s['sequence']:22s} frames/s: {per} "
            f"(default {s['method']}; {s['mean_paths_per_frame']:.0f} paths)"
        )
    w = res["write"]
    print(f"write {w['sequence']}: {w['frames_per_s']:.2f} frames/s ({w['frames']} frames)")
    if a.json:
        _timing.write_json(a.json, res)


if __name__ == "__main__":
    main()
