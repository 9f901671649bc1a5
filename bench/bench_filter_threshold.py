"""The XLA:CPU small-loop threshold against the filter's speed and compile time (one-off).

    python -m bench.bench_filter_threshold [--thresholds default 65536 1000000 ...]
        [--repeats 9] [--json out.json]

XLA:CPU emits a while loop as one kernel when its body accesses fewer bytes than
`xla_cpu_small_while_loop_byte_threshold` (about 1 kB by default); above it, every fused kernel
of the body is a separate task per iteration. The option is process-wide
(`XLA_FLAGS=--xla_backend_extra_options=...`, read once when JAX starts its backend), so each
threshold runs in its own process: the 60 s forward and realistic schedule, the gradient
against the forward (`bench.bench_filter`, EKF only), and the compile times of the forward, the
gradient and a gradient vmapped over 8 sequences. Not part of `make bench`; BENCHMARKS.md
(Notes) gives the figures it printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

THRESHOLDS = ("default", "65536", "1000000", "16000000", "1000000000")


def flags_for(threshold: str) -> str:
    if threshold == "default":
        return ""
    return f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={threshold}"


def compile_times() -> dict:
    """Seconds to compile the forward, the gradient and the vmapped gradient (this process)."""
    import jax
    import jax.numpy as jnp

    from bench import bench_filter as bf
    from egovel_jax import ekf

    streams = bf.make_streams(60.0)
    params, inputs = bf._params(), bf._inputs(streams)
    init = ekf.init_from_groundtruth(streams.q0, streams.v0)
    noise = jnp.stack([params.gyro_noise_density, params.accel_noise_density,
                       params.gyro_bias_random_walk, params.accel_bias_random_walk])  # fmt: skip
    # the forward first: compiling it here for the truth would leave the timed one a cache hit
    t0 = time.perf_counter()
    forward = ekf.jit_filter().lower(params, inputs, init).compile()
    out = {"forward_s": time.perf_counter() - t0}
    truth = forward(params, inputs, init).radar_velocity

    def batch(tree):
        return jax.tree_util.tree_map(lambda a: jnp.stack([a] * 8), tree)

    grad = jax.grad(bf._velocity_loss)
    cases = {
        "gradient_s": (ekf.jit_filter(grad), (noise, params, inputs, init, truth)),
        "gradient_vmap8_s": (
            ekf.jit_filter(jax.vmap(grad, in_axes=(None, None, 0, 0, 0))),
            (noise, params, batch(inputs), batch(init), batch(truth)),
        ),
    }
    for name, (fn, args) in cases.items():
        t0 = time.perf_counter()
        fn.lower(*args).compile()
        out[name] = time.perf_counter() - t0
    return out


def _run(cmd: list[str], env: dict) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd[1:])} (XLA_FLAGS={env['XLA_FLAGS']!r}) failed:\n{r.stderr[-2000:]}"
        )
    return r


def run_threshold(threshold: str, repeats: int) -> dict:
    # (XLA reads a value that does not start with "--" as a file name: no stray spaces)
    flags = " ".join(f for f in (os.environ.get("XLA_FLAGS", ""), flags_for(threshold)) if f)
    env = dict(os.environ, XLA_FLAGS=flags)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "filter.json"
        cmd = [sys.executable, "-m", "bench.bench_filter", "--batches", "8", "--repeats",
               str(repeats), "--baseline-repeats", "1", "--no-before", "--updates", "ekf",
               "--json", str(out)]  # fmt: skip
        _run(cmd, env)
        speed = json.loads(out.read_text())
        times = _run([sys.executable, "-m", "bench.bench_filter_threshold", "--compile-only"], env)
    return {
        "threshold": threshold,
        "steps_per_s": speed["jax"]["single"]["imu_steps_per_s"],
        "realistic_steps_per_s": speed["realistic"]["imu_steps_per_s"],
        "gradient_over_forward": speed["gradient"]["gradient_over_forward"],
        **json.loads(times.stdout.strip().splitlines()[-1]),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--thresholds", nargs="+", default=list(THRESHOLDS))
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--compile-only", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.compile_only:
        print(json.dumps(compile_times()))
        return
    rows = []
    print("| threshold | forward steps/s | realistic | gradient / forward | compile forward / "
          "gradient / vmapped gradient |")  # fmt: skip
    print("|---|---|---|---|---|")
    for t in a.thresholds:
        r = run_threshold(t, a.repeats)
        rows.append(r)
        print(f"| {t} | {r['steps_per_s'] / 1e6:.2f} M | {r['realistic_steps_per_s'] / 1e6:.2f} M "
              f"| x{r['gradient_over_forward']:.2f} | {r['forward_s']:.1f} / {r['gradient_s']:.1f} "
              f"/ {r['gradient_vmap8_s']:.1f} s |", flush=True)  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
