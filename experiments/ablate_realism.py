"""What each realism effect of the simulator costs each method: one effect switched per run.

    python -m experiments.ablate_realism --checkpoint runs/cpu [--seqs outdoor0 edgar5]
        [--duration 60] [--effects multipath moving_objects ...] [--out results/ablation]

For every sequence the simulator writes the reference run (the default `SimConfig`, every
effect as in the default set) and one run per effect with only that effect switched (the
effects on by default are switched off, `extrinsic_error` and `stamp_offset` switched on),
all from the same world and run seed, so the pair differs by that effect alone. Each run is
fused with every method (`fusion.fuse_sequence`, classical included) and scored against the
simulator's exact truth (`mae`) and the pose-derived target (`mae_poses`).

The cost of an effect to a method is `MAE(with it) - MAE(without it)` per axis, in m/s:
positive where the effect makes the method worse. The runs are written to a temporary folder
under `--out` and removed after they are scored (an ADC frame is 3.1 MB); `ablation.json`
keeps every run's summary (rewritten after each run: run the same command again to continue a
killed ablation) and `ablation.md` the table. Receiver thermal noise and channel
errors are not switchable here: the calib files hold the channel errors either way, and the
simulator refuses to write frames without them (`SimConfig`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from egovel_jax.coloradar import canonical_name
from egovel_jax.coloradar.textio import atomic_write_text
from egovel_jax.fusion import FuseConfig, fuse_sequence
from egovel_jax.sim import SimConfig, simulate_sequence

from .common import require_checkpoint, setup_logging

log = logging.getLogger(__name__)

#: SimConfig switches and the value the ablation run gives them (the default's opposite).
EFFECTS = {
    "moving_objects": False,
    "multipath": False,
    "clutter_floor": False,
    "element_patterns": False,
    "near_field": False,
    "stamp_jitter": False,
    "imu_scale_misalignment": False,
    "imu_impulses": False,
    "coupling_drift": False,
    "gt_noise": False,
    "extrinsic_error": True,
    "stamp_offset": True,
}


@dataclasses.dataclass(frozen=True)
class AblationArgs:
    seqs: tuple[str, ...] = ("outdoors_run0", "edgar_army_run5")
    checkpoint: Path = Path("runs/cpu")
    out: Path = Path("results/ablation")
    duration: float = 60.0
    seed: int = 0
    effects: tuple[str, ...] = tuple(EFFECTS)
    progress: bool = True

    def __post_init__(self):
        unknown = [e for e in self.effects if e not in EFFECTS]
        if unknown:
            raise ValueError(f"--effects: unknown {unknown}; expected some of {list(EFFECTS)}")
        if not self.duration > 0:
            raise ValueError(f"--duration: expected > 0 s, found {self.duration}")


#: The pseudo-effect "another world": the reference with the next seed. Its "cost" is how much
#: a method's MAE moves from one world to another with every effect unchanged, the yardstick
#: below which an effect's cost is not resolved.
SEED_YARDSTICK = "seed_plus_1"


def _variants(effects, seed: int) -> list[tuple[str, dict]]:
    """("reference", {}), (effect, {field: value}) for each effect, then the seed yardstick."""
    return (
        [("reference", {})]
        + [(e, {e: EFFECTS[e]}) for e in effects]
        + [(SEED_YARDSTICK, {"seed": seed + 1})]
    )


def _score(name: str, label: str, change: dict, args: AblationArgs, work: Path) -> dict:
    """Simulate one variant of `name`, fuse it, delete its frames; the fused summary."""
    root = work / label
    config = SimConfig(duration=args.duration, seed=args.seed)._replace(**change)
    result = simulate_sequence(name, root, config, progress=False)
    try:
        fused = fuse_sequence(
            result.path, args.checkpoint, None, FuseConfig(), classical=True, progress=False
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    methods = fused.summary["methods"]
    return {m: {k: s.get(k) for k in ("mae", "mae_poses")} for m, s in methods.items()}


def cost_table(runs: dict) -> list[dict]:
    """One row per (sequence, effect, method): the per-axis cost of the effect, m/s.

    For an effect the reference has on, cost = reference - ablated (what it adds); for one the
    reference has off (`EFFECTS[e]` True) and for the seed yardstick, cost = ablated -
    reference.
    """
    rows = []
    for seq, variants in runs.items():
        ref = variants["reference"]
        for effect, methods in variants.items():
            if effect == "reference":
                continue
            sign = 1.0 if EFFECTS.get(effect, True) else -1.0
            for method, m in methods.items():
                ref_mae = ref[method]["mae"]
                cost = (
                    sign * (np.asarray(m["mae"], float) - np.asarray(ref_mae, float)) + 0.0
                )  # no -0
                rows.append({"sequence": seq, "effect": effect, "method": method,
                             "cost": cost.tolist(), "mae_reference": ref_mae})  # fmt: skip
    return rows


def _markdown(rows: list[dict], args: AblationArgs) -> str:
    methods = sorted({r["method"] for r in rows})
    lines = [
        f"# Realism ablation ({args.duration:g} s per run, seed {args.seed}, "
        f"checkpoint `{args.checkpoint}`)",
        "",
        "Cost of each effect to each method: MAE with it minus MAE without it, x / y / z in "
        "m/s against the exact truth (positive: the effect makes the method worse). "
        f"`{SEED_YARDSTICK}` is the reference in the next world: costs of that size are not "
        "resolved by one run.",
        "",
    ]
    for seq in dict.fromkeys(r["sequence"] for r in rows):
        lines += [f"## {seq}", "", "| effect | " + " | ".join(methods) + " |",
                  "|---" * (len(methods) + 1) + "|"]  # fmt: skip
        ref = {r["method"]: r["mae_reference"] for r in rows if r["sequence"] == seq}
        lines.append("| *reference MAE* | " + " | ".join(
            " / ".join(f"{v:.3f}" for v in ref[m]) for m in methods) + " |")  # fmt: skip
        for effect in dict.fromkeys(r["effect"] for r in rows if r["sequence"] == seq):
            cells = {r["method"]: r["cost"] for r in rows
                     if r["sequence"] == seq and r["effect"] == effect}  # fmt: skip
            lines.append(f"| {effect} | " + " | ".join(
                " / ".join(f"{v:+.3f}" for v in cells[m]) for m in methods) + " |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def _finished(args: AblationArgs, meta: dict) -> dict:
    """The runs of an earlier, interrupted ablation with the same duration, seed and checkpoint
    (`ablation.json` is rewritten after every run); {} when there is none or it differs."""
    path = args.out / "ablation.json"
    if not path.is_file():
        return {}
    try:
        earlier = json.loads(path.read_text())
    except json.JSONDecodeError:
        log.warning("%s: not JSON; starting the ablation afresh", path)
        return {}
    if earlier.get("args") != meta:
        log.info("%s: made with %s, not %s; starting afresh", path, earlier.get("args"), meta)
        return {}
    return earlier.get("runs", {})


def _write_json(path: Path, report: dict) -> None:
    atomic_write_text(path, json.dumps(report, indent=1))  # a kill leaves the previous file


def run(args: AblationArgs) -> dict:
    """Every (sequence, variant) run, scored; writes ablation.json and ablation.md.

    `ablation.json` is rewritten after each run, so a killed ablation keeps its finished runs,
    and running it again with the same duration, seed and checkpoint continues from them.
    """
    require_checkpoint(args.checkpoint)
    args.out.mkdir(parents=True, exist_ok=True)
    names = [canonical_name(s) for s in args.seqs]
    variants = _variants(args.effects, args.seed)
    meta = {"duration": args.duration, "seed": args.seed, "checkpoint": str(args.checkpoint)}
    earlier = _finished(args, meta)
    runs: dict = {**earlier, **{n: dict(earlier.get(n, {})) for n in names}}
    jobs = [(n, v) for n in names for v in variants if v[0] not in runs[n]]
    if len(jobs) < len(names) * len(variants):
        log.info("continuing: %d runs done, %d to go", len(names) * len(variants) - len(jobs),
                 len(jobs))  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="ablation-", dir=args.out) as tmp:
        for name, (label, change) in tqdm(jobs, desc="ablation", unit="run",
                                          disable=not args.progress):  # fmt: skip
            runs[name][label] = _score(name, label, change, args, Path(tmp))
            _write_json(args.out / "ablation.json", {"args": meta, "runs": runs})
            log.info("%s %s done", name, label)
    # The table covers this command's effects; the file keeps every finished run.
    wanted = {n: {label: runs[n][label] for label, _ in variants} for n in names}
    rows = cost_table(wanted)
    _write_json(args.out / "ablation.json", {"args": meta, "runs": runs, "costs": rows})
    atomic_write_text(args.out / "ablation.md", _markdown(rows, args))
    return {"runs": wanted, "costs": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=AblationArgs.checkpoint)
    p.add_argument("--seqs", nargs="+", default=list(AblationArgs.seqs))
    p.add_argument("--duration", type=float, default=AblationArgs.duration,
                   help="seconds of radar data per run (default 60)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="world and run seed of every run")
    p.add_argument("--effects", nargs="+", default=list(EFFECTS), choices=list(EFFECTS))
    p.add_argument("--out", type=Path, default=AblationArgs.out)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    setup_logging()
    args = AblationArgs(tuple(a.seqs), a.checkpoint, a.out, a.duration, a.seed,
                        tuple(a.effects), not a.no_progress)  # fmt: skip
    print(_markdown(run(args)["costs"], args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
