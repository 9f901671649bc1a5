"""CV-RDCNet speed: train samples/s, achieved FLOP/s against one large complex conv, inference.

    python -m bench.bench_network [--configs cpu paper] [--paper-train-batch 4] [--json PATH]

The configurations are read from `egovel_jax.inference.CONFIGS` when this runs (architecture,
widths, batch size and the cube shape the model reads), so the figures follow the code:

- training: `egovel_jax.steps.train_step` (the jitted Adam step `make train` runs) at the
  config's batch size for `cpu`, and at a small batch for `paper` (a few steps: the paper's
  batch of 128 is a GPU workload);
- FLOPs: XLA's own count, `jax.jit(f).lower(...).cost_analysis()["flops"]` of the train step
  and of the inference function (convolutions 2 FLOPs per real multiply-add, plus elementwise
  work), next to `egovel_jax.nn.analytic_flops` (the layer-by-layer count of the forward pass);
- peak: the largest convolution of the paper network (the extractor conv, complex, from real
  weight pairs with `egovel_jax.nn.complex_conv2d`) at batch 8, timed alone: its analytic FLOPs
  over its time is the machine's convolution throughput, and `achieved / peak` says how much of
  it a train step uses;
- inference: `egovel_jax.inference.predict` (host cubes in, velocity and covariance out) at batch 1
  and 32, ms per frame. docs/design.md §10 asks <= 200 ms per frame for the paper network on CPU.

Inputs are random complex cubes of the normalised scale; cost does not depend on content.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from bench import _timing
from egovel_jax import inference, steps
from egovel_jax.dataset import NormStats
from egovel_jax.nn import analytic_flops, complex_conv2d


def model_config(run_config: inference.RunConfig):
    """The run's ModelConfig with its input shape filled in from the run's cube config."""
    m = run_config.model
    if None in (m.range_bins, m.doppler_bins, m.angle_bins):
        c = run_config.cube
        m = m.with_input_shape((c.range_bins or 256, 16, c.angle_bins or 192))
    return m


def _flops(lowered) -> float | None:
    cost = lowered.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def _cubes(rng, batch, shape):
    re = rng.normal(size=(batch, *shape)).astype(np.float32)
    im = rng.normal(size=(batch, *shape)).astype(np.float32)
    return ((re + 1j * im) / 3.0).astype(np.complex64)


def conv_peak(config, batch: int = 8, repeats: int = 3, seed: int = 0) -> dict:
    """FLOP/s of the extractor conv of `config` (the network's largest) alone."""
    rng = np.random.default_rng(seed)
    _, d, a = config.input_shape
    cin, cout = config.feature_channels, config.extractor_channels
    kh, kw = config.extractor_kernel
    x = jnp.asarray(_cubes(rng, batch, (d, a, cin)))
    w_re = jnp.asarray(rng.normal(size=(kh, kw, cin, cout)).astype(np.float32))
    w_im = jnp.asarray(rng.normal(size=(kh, kw, cin, cout)).astype(np.float32))
    fn = jax.jit(lambda x, wr, wi: complex_conv2d(x, wr, wi, padding=config.padding))
    t = _timing.time_call(lambda: fn(x, w_re, w_im), repeats=repeats, block=_timing.jax_block)
    flops = 8.0 * batch * d * a * kh * kw * cin * cout
    return {
        "layer": f"complex conv {kh}x{kw}, {cin} -> {cout} channels, map {d}x{a}, batch {batch}",
        "timing": t,
        "analytic_flops": flops,
        "xla_flops": _flops(fn.lower(x, w_re, w_im)),
        "flops_per_s": flops / t.median,
    }


def bench_train(run_config, batch: int, repeats: int, seed: int = 0) -> dict:
    config = model_config(run_config)
    rng = np.random.default_rng(seed)
    graphdef, params, stats = steps.create_model(config, seed)
    # The schedule's length does not change the step's cost: one step per "epoch" sizes it.
    state = steps.init_train_state(graphdef, params, stats, run_config.train, seed, 1)
    statics = steps.train_step_args(run_config.train, steps_per_epoch=1)
    cube = jnp.asarray(_cubes(rng, batch, config.input_shape))
    velocity = jnp.asarray(rng.uniform(size=(batch, 3)).astype(np.float32))
    weight = jnp.ones((batch,), jnp.float32)
    lowered = steps.train_step.lower(graphdef, *statics, state, cube, velocity, weight)
    flops = _flops(lowered)
    compiled = lowered.compile()
    holder = [state]

    def step():
        holder[0], metrics = compiled(holder[0], cube, velocity, weight)
        return holder[0], metrics

    t = _timing.time_call(step, repeats=repeats, block=_timing.jax_block)
    loss = float(step()[1]["loss"])
    return {
        "batch": batch,
        "timing": t,
        "samples_per_s": t.rate(batch),
        "xla_flops_per_step": flops,
        "achieved_flops_per_s": None if flops is None else flops / t.median,
        "loss_finite": bool(np.isfinite(loss)),
    }


def bench_inference(run_config, batches, repeats: dict, seed: int = 0) -> dict:
    config = model_config(run_config)
    rng = np.random.default_rng(seed)
    graphdef, params, stats = steps.create_model(config, seed)
    r = config.input_shape[0]
    norm = NormStats(
        cube_scale=np.ones(r, np.float32),
        velocity_min=np.zeros(3, np.float32),
        velocity_max=np.ones(3, np.float32),
    )
    model = inference.TrainedModel(graphdef, params, stats, config, norm, run_config.cube)
    out = {}
    for b in batches:
        cubes = _cubes(rng, b, config.input_shape)
        t = _timing.time_call(
            lambda c=cubes, b=b: inference.predict(model, c, batch_size=b),
            repeats=repeats.get(b, 3),
        )
        out[str(b)] = {"batch": b, "timing": t, "ms_per_frame": 1e3 * t.median / b}
    lowered = jax.jit(inference._predict_fn, static_argnums=(0,)).lower(
        graphdef,
        params,
        stats,
        jnp.zeros((1, *config.input_shape), jnp.complex64),
        jnp.ones(3, jnp.float32),
        jnp.zeros(3, jnp.float32),
    )
    return {
        "batches": out,
        "xla_flops_per_frame": _flops(lowered),
        "analytic_flops_per_frame": analytic_flops(config),
    }


def run(
    configs: tuple[str, ...] = ("cpu", "paper"),
    paper_train_batch: int = 4,
    train_repeats: int = 3,
    inference_batches: tuple[int, ...] = (1, 32),
    peak_batch: int = 8,
    overrides: dict | None = None,
) -> dict:
    """All network figures as a JSON-ready dict (see the module docstring).

    Args:
        overrides: {config name: RunConfig} used instead of `train.CONFIGS` (smoke tests).
    """
    overrides = overrides or {}
    out = {"configs": {}}
    for name in configs:
        rc = overrides.get(name) or inference.get_config(name)
        cfg = model_config(rc)
        batch = paper_train_batch if name == "paper" else rc.train.batch_size
        entry = {
            "model": cfg.to_dict(),
            "input_shape": list(cfg.input_shape),
            "parameters": int(sum(x.size for x in jax.tree.leaves(steps.create_model(cfg, 0)[1]))),
            "train": bench_train(rc, batch, train_repeats),
            "inference": bench_inference(
                rc, inference_batches, {b: (2 if b > 8 else 5) for b in inference_batches}
            ),
        }
        out["configs"][name] = entry
    peak_name = "paper" if "paper" in configs else configs[0]
    peak_rc = overrides.get(peak_name) or inference.get_config(peak_name)
    out["conv_peak"] = {"config": peak_name, **conv_peak(model_config(peak_rc), peak_batch)}
    peak = out["conv_peak"]["flops_per_s"]
    for entry in out["configs"].values():
        achieved = entry["train"]["achieved_flops_per_s"]
        entry["train"]["fraction_of_conv_peak"] = None if achieved is None else achieved / peak
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--paper-train-batch", type=int, default=4)
    ap.add_argument("--train-repeats", type=int, default=3)
    ap.add_argument("--inference-batches", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--peak-batch", type=int, default=8)
    ap.add_argument("--json", default=None, help="write the figures here")
    a = ap.parse_args(argv)
    res = _timing.wrap(
        "network",
        lambda: run(
            tuple(a.configs),
            a.paper_train_batch,
            a.train_repeats,
            tuple(a.inference_batches),
            a.peak_batch,
        ),
    )
    p = res["conv_peak"]
    print(f"conv peak: {p['flops_per_s'] / 1e9:.1f} GFLOP/s ({p['layer']})")
    for name, e in res["configs"].items():
        t = e["train"]
        frac = t["fraction_of_conv_peak"]
        print(
            f"{name}: train {t['samples_per_s']:.2f} samples/s at batch {t['batch']}"
            + ("" if frac is None else f", {frac:.0%} of conv peak")
        )
        for b in e["inference"]["batches"].values():
            print(f"  inference batch {b['batch']:3d}: {b['ms_per_frame']:.1f} ms/frame")
    if a.json:
        _timing.write_json(a.json, res)


if __name__ == "__main__":
    main()
