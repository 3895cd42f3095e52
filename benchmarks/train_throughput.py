"""Training throughput of HELSA (`helsa_torchrl.train`) at the paper's training scale, on the CPU.

Run from the repository root with the project's venv::

    .venv/bin/python benchmarks/train_throughput.py --json benchmarks/results/train_throughput.json

Each variant is one real training run (`helsa_torchrl.train.train`, the loop that
``python -m helsa_torchrl.train`` runs) of ``+experiment=quickstart`` (40x40, 8 agents, the quickstart's
learning settings) for ``--seconds`` of training (``max_train_time_s``), without the evaluation, in a
temporary folder, ``--threads`` torch threads (the loop's own choice: 1 without worker processes).

* ``helsa``: both levels learn (the learned upper level sets the subgoals of the collected episodes,
  and every iteration adds an options-env episode and one IQL update per decision);
* ``lower_only``: ``meta_controller=shortest_route``, only the COMA controller learns.

Reported per variant: frames (primitive steps of all 8 agents) collected, the seconds spent in each
phase (``collect_s``: the TorchRL collector, env and actor; ``lower_update_s``: COMA losses, backward
passes and optimiser steps; ``upper_rollout_s`` / ``upper_update_s``: the options-env episodes and
the IQL updates), and the rates:

* ``collect_agent_steps_per_s``: agent-steps per second of collection alone;
* ``agent_steps_per_s``: agent-steps collected **and learned** per second of training wall time
  (frames x agents / the whole loop's time, every phase included), the headline figure;
* ``lower_updates_per_s`` and ``upper_updates_per_s``.

Extra Hydra overrides for every variant: ``--override key=value`` (repeatable). Output: a markdown
table on stdout and ``--json`` with ``date``, ``machine`` and ``git`` (from
``policy_decision_time.py``), the settings and one row per variant.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import tempfile
import time

from policy_decision_time import git_state, machine_facts

VARIANTS = {"helsa": [], "lower_only": ["meta_controller=shortest_route"]}


def run_variant(name: str, seconds: float, overrides: list[str]) -> dict:
    from helsa_torchrl.config import load_config
    from helsa_torchrl.train import train

    cfg = load_config(
        [
            "+experiment=quickstart",
            "eval_after_train=false",
            f"max_train_time_s={seconds}",
            "total_frames=100000000",
            "checkpoint_interval=0",
            *VARIANTS[name],
            *overrides,
        ]
    )
    agents = int(cfg.env.num_agents)
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        result = train(cfg, out_dir=tmp, progress=False)
        wall = time.perf_counter() - started
    c, t = result["counters"], result["timing"]
    train_s = c["train_ms"] / 1000.0
    steps = c["frames"] * agents
    return {
        "variant": name,
        "overrides": [*VARIANTS[name], *overrides],
        "agents": agents,
        "frames": c["frames"],
        "agent_steps": steps,
        "lower_updates": c["lower_updates"],
        "upper_updates": c["upper_updates"],
        "upper_frames": c["upper_frames"],
        "decisions": c["decisions"],
        "train_s": train_s,
        "wall_s_with_setup": wall,
        **{k: round(v, 3) for k, v in t.items()},
        "collect_agent_steps_per_s": steps / max(t["collect_s"], 1e-9),
        "agent_steps_per_s": steps / max(train_s, 1e-9),
        "lower_updates_per_s": c["lower_updates"] / max(train_s, 1e-9),
        "upper_updates_per_s": c["upper_updates"] / max(train_s, 1e-9),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=90.0, help="training time per variant")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated: helsa,lower_only")
    parser.add_argument("--override", action="append", default=[], help="extra Hydra override")
    parser.add_argument("--json", default="benchmarks/results/train_throughput.json")
    args = parser.parse_args()
    names = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variant(s) {unknown}; choose from {sorted(VARIANTS)}")
    if not args.seconds > 0:
        parser.error(f"--seconds must be positive, got {args.seconds}")
    load_before = os.getloadavg()
    rows = [run_variant(name, args.seconds, args.override) for name in names]
    out = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {**machine_facts(), "load_before": load_before, "load_after": os.getloadavg()},
        "git": git_state(),
        "settings": {"seconds": args.seconds, "experiment": "quickstart", "overrides": args.override},
        "results": rows,
    }
    print(
        "| variant | frames | agent-steps/s (collected and learned) | collection only | "
        "collect / lower / upper rollout / upper update s | lower updates/s |"
    )
    print("|---|---:|---:|---:|---|---:|")
    for r in rows:
        phases = " / ".join(
            f"{r[k]:.1f}" for k in ("collect_s", "lower_update_s", "upper_rollout_s", "upper_update_s")
        )
        print(
            f"| {r['variant']} | {r['frames']} | {r['agent_steps_per_s']:.0f} | "
            f"{r['collect_agent_steps_per_s']:.0f} | {phases} | {r['lower_updates_per_s']:.1f} |"
        )
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
