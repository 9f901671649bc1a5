"""A cube-set build stopped by SIGTERM (a scheduler's kill, `kill PID`): its simulator processes
stop with it, nothing half-written survives, and the next build finishes from the parts kept."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from egovel_jax import cube_dataset as cd

PLAN = {"train_frames": 40, "val_frames": 10, "duration": 2.0, "seed": 5}  # build and rerun
BUILD = """
import json, sys
from egovel_jax import cube_dataset as cd
plan = cd.training_plan(**json.loads(sys.argv[2]))
cd.simulate_cube_dataset(sys.argv[1], plan, workers=2, progress=False)
"""


def _children(pid: int) -> set[int]:
    kids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.add(int(stat.parent.name))
    return kids


def _wait_for(condition, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc for child PIDs")
def test_sigterm_stops_the_workers_and_the_next_build_finishes(tmp_path):
    out = tmp_path / "cubes.h5"
    parts = out.with_name(out.name + ".parts")
    proc = subprocess.Popen(
        [sys.executable, "-c", BUILD, str(out), json.dumps(PLAN)], env=os.environ.copy()
    )
    try:
        # Both simulators at work: a part is being written under a worker's PID.
        _wait_for(lambda: list(parts.glob(".*.tmp")), 120.0, "a worker's temporary part")
        workers = _children(proc.pid)
        assert workers, "no worker processes found"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        proc.kill()
    # The workers went with the build (they used to run on as orphans to their sequence's end).
    _wait_for(lambda: not any(cd._process_alive(p) for p in workers), 10.0, "workers to exit")
    assert not out.exists()
    plan = cd.training_plan(**PLAN)
    kept = sorted(parts.glob("*.h5"))
    cd.simulate_cube_dataset(out, plan, workers=1, progress=False)
    assert not parts.exists() and not list(tmp_path.rglob(".*tmp"))
    with cd.CubeDataset(out) as ds:
        assert ds.num_frames("train") == 40 and ds.num_frames("val") == 10
    assert len(kept) < len(plan)  # the kill came before the end: the rerun had work to do


def test_stale_temporaries_of_dead_workers_are_removed_and_live_ones_kept(tmp_path):
    dead = 2**22 + 12345  # above the default pid_max of 4,194,304: no such process
    stale = tmp_path / f".00003.h5.{dead}.tmp"
    live = tmp_path / f".00004.h5.{os.getpid()}.tmp"
    for f in (stale, live):
        f.write_bytes(b"partial")
    assert cd._remove_stale_temporaries(tmp_path) == [stale]
    assert not stale.exists() and live.exists()
