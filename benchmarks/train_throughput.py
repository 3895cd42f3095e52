"""Training throughput of the user-facing command, ``python -m helsa_torchrl.train +experiment=NAME``.

Run from the repository root with the project's venv::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/train_throughput.py --num-envs default,1,8,32,64

Each row is one subprocess running the command a user types, at the preset's own settings (40x40 / 8
agents for both presets), with only these overrides: ``max_train_time_s=--seconds``, no evaluation, no
periodic checkpoints, a temporary ``out_dir``; and, for a row B (an int), ``num_envs=B num_workers=0``
with ``algorithm.lower.frames_per_batch = B x env.max_episode_steps`` (every batch is one whole episode
of each of the B instances, a minibatch larger than that cut to it), one `BatchedMAPFEnv` of B.
``default`` runs the preset exactly as shipped.

The figures come from the run's own checkpoint counters (``last.pt``): ``agent_steps_per_s`` = frames x
agents / ``train_ms`` (every phase included: collection, COMA updates, the options-env episodes and
the IQL updates), with the COMA and IQL update counts per second and ``wall_s`` (the subprocess, its
start included). ``--repeats`` runs the rows that many times, alternating, so a loaded machine's
drift touches every row; compare ratios (``vs_first``: to the first row of the same repeat).

Presets: ``paper`` (``+experiment=paper``) and ``quickstart`` (``+experiment=quickstart`` without its
imitation phase and its marks, so only COMA fine-tuning is timed). Extra Hydra overrides for every
row: ``--override key=value`` (repeatable). Output: a markdown table on stdout and ``--json`` with
``date``, ``machine`` and ``git`` (from ``machine.py``), the settings and one row per run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import git_state, machine_facts

NO_MARKS = ["model.priority_marks=false", "model.intent_marks=false"]  # imitation-only inputs
PRESETS = {
    "paper": ["+experiment=paper"],
    "quickstart": ["+experiment=quickstart", "algorithm.imitation.episodes=0", *NO_MARKS],
}
FIXED = ["eval_after_train=false", "total_frames=1000000000", "checkpoint_interval=0", "logger=csv"]


def row_overrides(preset: str, num_envs: str, overrides: list[str]) -> list[str]:
    """The Hydra overrides of one row (`num_envs`: ``default`` or an int B, see the module doc)."""
    settings = [*PRESETS[preset], *overrides]
    if num_envs != "default":
        from helsa_torchrl.config import load_config

        cfg = load_config(settings)
        frames = int(cfg.env.max_episode_steps) * int(num_envs)
        settings += [f"num_envs={num_envs}", "num_workers=0", f"algorithm.lower.frames_per_batch={frames}"]
        if int(cfg.algorithm.lower.minibatch_size) > frames:  # paper at B < 4: one minibatch per batch
            settings.append(f"algorithm.lower.minibatch_size={frames}")
    return settings


def run_row(preset: str, num_envs: str, seconds: float, overrides: list[str]) -> dict:
    """One training run of the user-facing command in a subprocess; its checkpoint counters as rates."""
    from helsa_torchrl.checkpoints import checkpoint_info

    settings = row_overrides(preset, num_envs, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "helsa_torchrl.train",
            *settings,
            *FIXED,
            f"max_train_time_s={seconds}",
            f"out_dir={tmp}/run",
            f"hydra.run.dir={tmp}/hydra",
        ]
        started = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - started
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        info = checkpoint_info(Path(tmp) / "run" / "last.pt")
    c, cfg = info["counters"], info["config"]
    agents = int(cfg["env"]["num_agents"])
    train_s = c["train_ms"] / 1000.0
    return {
        "preset": preset,
        "num_envs": num_envs,
        "overrides": settings,
        "agents": agents,
        "frames": c["frames"],
        "iterations": c["iterations"],
        "lower_updates": c["lower_updates"],
        "upper_updates": c["upper_updates"],
        "upper_frames": c["upper_frames"],
        "train_s": train_s,
        "wall_s": wall,
        "agent_steps_per_s": c["frames"] * agents / max(train_s, 1e-9),
        "lower_updates_per_s": c["lower_updates"] / max(train_s, 1e-9),
        "upper_updates_per_s": c["upper_updates"] / max(train_s, 1e-9),
    }


def parse_sizes(text: str) -> list[str]:
    """``default`` or ints >= 1, comma-separated; ValueError naming the flag otherwise."""
    sizes = [s.strip() for s in text.split(",") if s.strip()]
    if not sizes or any(s != "default" and (not s.isdigit() or int(s) < 1) for s in sizes):
        raise ValueError(f"--num-envs must be comma-separated ints >= 1 or 'default', got {text!r}")
    return sizes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="max_train_time_s of every row")
    parser.add_argument("--presets", default="paper", help="comma-separated: paper,quickstart")
    parser.add_argument("--num-envs", default="default,1,64", help="rows: 'default' (as shipped) or ints B")
    parser.add_argument("--repeats", type=int, default=1, help="passes over the rows, alternating")
    parser.add_argument("--override", action="append", default=[], help="extra Hydra override")
    parser.add_argument("--json", default="benchmarks/results/train_throughput.json")
    args = parser.parse_args()
    presets = [p for p in args.presets.split(",") if p]
    unknown = sorted(set(presets) - set(PRESETS))
    if unknown:
        parser.error(f"unknown preset(s) {unknown}; choose from {sorted(PRESETS)}")
    try:
        sizes = parse_sizes(args.num_envs)
    except ValueError as err:
        parser.error(str(err))
    if not args.seconds > 0:
        parser.error(f"--seconds must be positive, got {args.seconds}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    load_before = os.getloadavg()
    rows = []
    for repeat in range(args.repeats):
        for preset in presets:
            first = None
            for b in sizes:
                row = {"repeat": repeat, **run_row(preset, b, args.seconds, args.override)}
                first = first or row
                row["vs_first"] = row["agent_steps_per_s"] / max(first["agent_steps_per_s"], 1e-9)
                rows.append(row)
                print(f"{preset} B={b}: {row['agent_steps_per_s']:.0f} agent-steps/s", file=sys.stderr)
    out = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {**machine_facts(), "load_before": load_before, "load_after": os.getloadavg()},
        "git": git_state(),
        "settings": {"seconds": args.seconds, "repeats": args.repeats, "overrides": args.override},
        "results": rows,
    }
    print("| repeat | preset | B | frames | train s | agent-steps/s | vs first row | COMA / IQL updates/s |")
    print("|---:|---|---|---:|---:|---:|---:|---|")
    for r in rows:
        print(
            f"| {r['repeat']} | {r['preset']} | {r['num_envs']} | {r['frames']} | {r['train_s']:.1f} | "
            f"{r['agent_steps_per_s']:.0f} | {r['vs_first']:.2f}x | "
            f"{r['lower_updates_per_s']:.2f} / {r['upper_updates_per_s']:.1f} |"
        )
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
