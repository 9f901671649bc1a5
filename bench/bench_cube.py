"""Cube throughput: the jitted JAX pipeline vs the NumPy (numpy.fft) reference on the same frames.

    python -m bench.bench_cube [--batches 1 8] [--repeats 10] [--sizes paper cpu] [--json PATH]

ADC int16 frames -> calibrated complex cube (docs/design.md §4) with `egovel_jax.radar.adc_to_cube`
against `adc_to_cube_numpy` (the same steps written with numpy.fft), at the paper's cube size
(256 range x 16 Doppler x 192 angle bins) and the CPU size (128 x 16 x 48), batch 1 and 8.
Both start from the same int16 frames in host memory (the Coloradar file layout, as a reader
hands them over), so the JAX time includes the host-to-device copy. Frames are random int16
(FFT cost does not depend on content) with a non-trivial calibration (phase, frequency and
coupling), so every stage of the pipeline runs.
"""

from __future__ import annotations

import argparse

import numpy as np

from bench import _timing
from egovel_jax.radar import (
    CubeConfig,
    adc_to_cube,
    adc_to_cube_numpy,
    prepare_cube,
    ti_cascade_calib,
)

SIZES = {"paper": CubeConfig.paper, "cpu": CubeConfig.cpu}


def run(
    batches: tuple[int, ...] = (1, 8),
    repeats: int = 10,
    sizes: tuple[str, ...] = ("paper", "cpu"),
    seed: int = 0,
) -> dict:
    """Frames/s of both paths per cube size and batch; a JSON-ready dict.

    Raises:
        ValueError: an unknown size name.
    """
    unknown = sorted(set(sizes) - set(SIZES))
    if unknown:
        raise ValueError(f"sizes: expected names from {sorted(SIZES)}, found {unknown}")
    rng = np.random.default_rng(seed)
    calib = ti_cascade_calib(
        phase_calibration=np.exp(1j * rng.uniform(0, 2 * np.pi, (12, 16))),
        frequency_calibration=rng.normal(0.0, 0.2, (12, 16)),
        coupling=rng.normal(size=(12, 16, 256)) + 1j * rng.normal(size=(12, 16, 256)),
    )
    results = []
    for name in sizes:
        config = SIZES[name]()
        prep = prepare_cube(calib, config)
        for b in batches:
            frames = rng.integers(-3000, 3000, size=(b, 12, 16, 16, 256, 2), dtype=np.int16)
            t = _timing.time_interleaved(
                {
                    "jax": lambda f=frames, p=prep, c=config: adc_to_cube(f, p, c),
                    "numpy": lambda f=frames, p=prep, c=config: adc_to_cube_numpy(f, p, c),
                },
                repeats=repeats,
                warmup=2,
                block=_timing.jax_block,
            )
            cube_jax = np.asarray(adc_to_cube(frames, prep, config))
            cube_np = adc_to_cube_numpy(frames, prep, config)
            scale = float(np.max(np.abs(cube_np)))
            results.append(
                {
                    "size": name,
                    "cube_shape": list(cube_np.shape[1:]),
                    "batch": b,
                    "jax": t["jax"],
                    "numpy": t["numpy"],
                    "jax_frames_per_s": t["jax"].rate(b),
                    "numpy_frames_per_s": t["numpy"].rate(b),
                    "speedup": t["numpy"].median / t["jax"].median,
                    "max_abs_diff_over_max": float(np.max(np.abs(cube_jax - cube_np))) / scale,
                }
            )
    return {
        "what": "ADC int16 -> cube, frames/s, median of interleaved repeats after 2 warm-ups",
        "results": results,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--sizes", nargs="+", default=["paper", "cpu"], choices=sorted(SIZES))
    ap.add_argument("--json", default=None, help="write the figures here")
    a = ap.parse_args(argv)
    res = _timing.wrap("cube", lambda: run(tuple(a.batches), a.repeats, tuple(a.sizes)))
    for r in res["results"]:
        print(
            f"{r['size']:5s} batch {r['batch']:2d}: jax {r['jax_frames_per_s']:8.1f} frames/s   "
            f"numpy.fft {r['numpy_frames_per_s']:8.1f} frames/s   x{r['speedup']:.2f}"
        )
    if a.json:
        _timing.write_json(a.json, res)


if __name__ == "__main__":
    main()
