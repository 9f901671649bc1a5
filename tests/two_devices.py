"""The 2-device data-parallel check run in a subprocess (tests/test_train.py and
tests/test_train_microbatch.py): JAX fixes its device count when it starts, so 2 forced host CPU
devices need a process of their own."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys, jax
    jax.config.update("jax_numpy_dtype_promotion", "strict")
    jax.config.update("jax_numpy_rank_promotion", "raise")
    from egovel_jax import inference as I, train as T
    assert jax.device_count() == 2, jax.devices()
    run = I.RunConfig.from_dict(json.loads(sys.argv[1]))
    print("RESULT" + json.dumps(T.data_parallel_check(run, jax.devices())))
    """
)


def two_device_data_parallel_check(run) -> dict:
    """`train.data_parallel_check(run)` in a subprocess with 2 forced host CPU devices (the
    device count is fixed when JAX starts, so it cannot be changed in this process)."""
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu"
    )
    proc = subprocess.run(
        [sys.executable, "-c", TWO_DEVICE_SCRIPT, json.dumps(run.to_dict())], env=env,
        capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    return json.loads(line[len("RESULT") :])
