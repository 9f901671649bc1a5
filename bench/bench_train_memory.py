"""Peak memory of a CV-RDCNet train step per configuration, with and without microbatches.

    python -m bench.bench_train_memory [--configs cpu cpu/4 paper/8] [--steps 2]
                                       [--markdown BENCHMARKS.md]

A configuration is a preset of `egovel_jax.inference.CONFIGS`, optionally with `/k` for
`TrainConfig.microbatches = k` (the effective batch stays the preset's; each microbatch holds
batch / k frames, docs/training.md "Microbatches"). Each one runs in a process of its own (a
process's peak resident memory only grows), on random cubes of the shape the preset's cube
config makes, and reports:

- `xla_temp_mib`: the compiled step's temporary buffers (`Compiled.memory_analysis()`, XLA's
  own plan: activations kept for the backward pass, gradients, workspace); what microbatches
  shrink. `xla_argument_mib`: its inputs (state and batch);
- `device_peak_mib`: `jax.devices()[0].memory_stats()["peak_bytes_in_use"]` where the backend
  reports it (GPU); None on CPU;
- `peak_rss_mib`: the process's peak resident memory (`resource.getrusage`, Linux kB), after
  the model, the compile and the steps (`rss_before_step_mib`: after the compile, before the
  first step);
- `step_s`: the mean wall time of the steps after the first.

Not part of `make bench` (the paper configuration is a GPU workload: on a 2-core CPU a step at
batch 128 takes minutes). `--markdown FILE` replaces the "## Training memory" section of FILE
with a table of the results (appending it when there is none).
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_CONFIGS = ("cpu", "cpu/4", "paper/8")
HEADING = "## Training memory"
MIB = 1 << 20


def cube_shape(cube) -> tuple[int, int, int]:
    """(channels, Doppler, angle) of the cube a `radar.CubeConfig` makes (`CubeConfig` doc)."""
    doppler, samples = 16, 256  # the cascade's chirp loops and samples per chirp
    if cube.angle_mode == "beams":
        groups = (cube.range_bins or samples) // cube.range_decimation
        return (groups * (1 + cube.elevation_beams), doppler, cube.azimuth_beams)
    return ((cube.range_bins or samples) // cube.range_decimation, doppler, cube.angle_bins or 192)


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def measure(spec: str, steps: int, seed: int = 0) -> dict:
    """One configuration in this process (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    from egovel_jax.inference import get_config
    from egovel_jax.overrides import apply_overrides
    from egovel_jax.steps import create_model, init_train_state, train_step, train_step_args

    name, _, k = spec.partition("/")
    run = apply_overrides(get_config(name), {"train.microbatches": int(k or 1)})
    tc = run.train
    model = run.model.with_input_shape(cube_shape(run.cube))
    rng = np.random.default_rng(seed)
    shape = (tc.batch_size, *model.input_shape)
    cube = jnp.asarray(
        ((rng.normal(size=shape) + 1j * rng.normal(size=shape)) / 3).astype(np.complex64)
    )
    velocity = jnp.asarray(rng.uniform(size=(tc.batch_size, 3)).astype(np.float32))
    weight = jnp.ones((tc.batch_size,), jnp.float32)
    graphdef, params, stats = create_model(model, seed)
    state = init_train_state(graphdef, params, stats, tc, seed, 1)  # schedule length: no cost
    t0 = time.perf_counter()
    compiled = train_step.lower(
        graphdef, *train_step_args(tc, steps_per_epoch=1), state, cube, velocity, weight
    ).compile()
    compile_s = time.perf_counter() - t0
    analysis = compiled.memory_analysis()
    rss_before = _peak_rss_mib()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, metrics = compiled(state, cube, velocity, weight)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    device_stats = jax.devices()[0].memory_stats()
    return {
        "config": spec,
        "device": str(jax.devices()[0].device_kind),
        "batch": tc.batch_size,
        "microbatches": tc.microbatches,
        "microbatch_frames": tc.batch_size // tc.microbatches,
        "input_shape": list(model.input_shape),
        "xla_temp_mib": None if analysis is None else analysis.temp_size_in_bytes / MIB,
        "xla_argument_mib": None if analysis is None else analysis.argument_size_in_bytes / MIB,
        "device_peak_mib": None
        if not device_stats
        else device_stats.get("peak_bytes_in_use", 0) / MIB,
        "rss_before_step_mib": rss_before,
        "peak_rss_mib": _peak_rss_mib(),
        "compile_s": compile_s,
        "step_s": float(np.mean(times[1:] or times)),
        "loss_finite": bool(np.isfinite(float(metrics["loss"]))),
    }


def run(configs, steps: int) -> list[dict]:
    """Each configuration in a subprocess of its own; their results."""
    out = []
    for spec in configs:
        proc = subprocess.run(
            [sys.executable, "-m", "bench.bench_train_memory", "--child", spec,
             "--steps", str(steps)],
            capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1],
        )  # fmt: skip
        line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
        if proc.returncode or line is None:
            out.append({"config": spec, "error": proc.stderr.strip().splitlines()[-1:]})
        else:
            out.append(json.loads(line[len("RESULT ") :]))
        print(json.dumps(out[-1]), flush=True)
    return out


def _mib(v) -> str:
    return "-" if v is None else f"{v:,.0f}"


def markdown(results: list[dict], machine: str, command: str) -> str:
    rows = [
        "| config | batch | microbatches (frames each) | XLA temp buffers | XLA arguments | "
        "device peak | peak RSS (before the first step) | step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            rows.append(f"| `{r['config']}` | failed: {' '.join(r['error'])} |||||||")
            continue
        rows.append(
            f"| `{r['config']}` | {r['batch']} | {r['microbatches']} ({r['microbatch_frames']}) "
            f"| {_mib(r['xla_temp_mib'])} MiB | {_mib(r['xla_argument_mib'])} MiB | "
            f"{_mib(r['device_peak_mib'])} | {_mib(r['peak_rss_mib'])} MiB "
            f"({_mib(r['rss_before_step_mib'])}) | {r['step_s']:.2f} s |"
        )
    return "\n".join(
        [
            HEADING,
            "",
            f"Written by `{command}` (`bench/bench_train_memory.py`; not part of `make bench`, "
            f"so `bench.report` does not write this section). Machine: {machine}. Input: random "
            "cubes of the preset's cube shape; `/k` is `TrainConfig.microbatches = k` at the "
            'preset\'s batch (docs/training.md, "Microbatches"). XLA temp buffers: the '
            "compiled step's own memory plan (activations for the backward pass, gradients, "
            "workspace), the part microbatches shrink; peak RSS: the whole process "
            "(`resource.getrusage`), compile included; device peak: `memory_stats()` where "
            "the backend has it (not on CPU).",
            "",
            *rows,
            "",
        ]
    )


def update_markdown(path: Path, section: str) -> None:
    text = path.read_text() if path.exists() else ""
    pattern = re.compile(rf"^{re.escape(HEADING)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section + "\n", text)
    else:
        text = text.rstrip() + "\n\n" + section
    path.write_text(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_train_memory", description=__doc__)
    p.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS))
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--markdown", type=Path, default=None)
    p.add_argument("--machine", default=None, help="machine description for --markdown")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print("RESULT " + json.dumps(measure(a.child, a.steps)), flush=True)
        return 0
    results = run(a.configs, a.steps)
    if a.markdown:
        import os
        import platform

        machine = (
            a.machine or f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
        )
        command = "python -m bench.bench_train_memory --configs " + " ".join(a.configs)
        command += f" --steps {a.steps}"
        update_markdown(a.markdown, markdown(results, machine, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
