"""Upper-level episode throughput: options-env episodes played one by one vs B at once.

Run from the repository root with the project's venv::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/upper_throughput.py --num-envs 1,8 --episodes 8 \
        --json benchmarks/results/upper_throughput.json

Each row builds the upper-only run of ``+experiment=pretrained`` (the shipped ``pretrained``'s
controller frozen below, 80x80 / 32 agents, moves sampled as evaluated) with
``algorithm.upper.num_envs=B``. It then plays ``--episodes`` options-env episodes through the training
loop's own `upper_phase`: B instances are one `BatchedOptionsEnv`
whose `BatchedLowLevel` moves all B x 32 agents in one actor call. ``learning_starts`` is set out of
reach, so no IQL update runs and the time is collection alone (``upper_rollout_s``).

Reported per row: episodes, decisions, primitive steps (summed over episodes), the rollout seconds,
and the rates, each also as a ratio to the B = 1 row of the same run:
``agent_steps_per_s`` (primitive steps x agents / rollout seconds) and ``decisions_per_s``. Output: a
markdown table on stdout, and ``--json`` with ``date``, ``machine``, ``git``, the settings and the rows.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import tempfile

from machine import git_state, machine_facts

BASE = ["+experiment=pretrained", "device=cpu", "eval_after_train=false", "checkpoint_interval=0"]
BASE += ["algorithm.upper.learning_starts=1000000000"]  # collection alone: no IQL update


def run_variant(num_envs: int, episodes: int, overrides: list[str]) -> dict:
    from helsa_torchrl.config import load_config, validate
    from helsa_torchrl.train import build_run, upper_phase

    settings = [
        *BASE,
        f"algorithm.upper.num_envs={num_envs}",
        f"algorithm.upper.episodes_per_iteration={episodes}",
        *overrides,
    ]
    cfg = load_config(settings)
    validate(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        run = build_run(cfg, tmp)
        try:
            upper_phase(run, 0, float(cfg.algorithm.upper.eps_start))
        finally:
            run.close()
    c, seconds = run.counters, run.stats.timing["upper_rollout_s"]
    agents = int(cfg.env.num_agents)
    return {
        "num_envs": num_envs,
        "overrides": settings,
        "scale": f"{cfg.env.map_size}x{cfg.env.map_size}/{agents}",
        "episodes": c["upper_episodes"],
        "decisions": c["decisions"],
        "primitive_steps": c["upper_frames"],
        "rollout_s": round(seconds, 3),
        "agent_steps_per_s": c["upper_frames"] * agents / max(seconds, 1e-9),
        "decisions_per_s": c["decisions"] / max(seconds, 1e-9),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", default="1,8", help="comma-separated B values (1 is the baseline)")
    parser.add_argument("--episodes", type=int, default=8, help="episodes per row (every B must divide it)")
    parser.add_argument("--override", action="append", default=[], help="extra Hydra override")
    parser.add_argument("--json", default="benchmarks/results/upper_throughput.json")
    args = parser.parse_args()
    try:
        sizes = [int(b) for b in args.num_envs.split(",") if b]
    except ValueError:
        parser.error(f"--num-envs must be comma-separated ints, got {args.num_envs!r}")
    if not sizes or min(sizes) < 1 or 1 not in sizes:
        parser.error(f"--num-envs must be ints >= 1 including 1 (the baseline), got {args.num_envs!r}")
    if args.episodes < 1 or any(args.episodes % b for b in sizes):
        parser.error(f"--episodes must be >= 1 and divisible by every B, got {args.episodes}")
    load_before = os.getloadavg()
    rows = [run_variant(b, args.episodes, args.override) for b in sizes]
    base = rows[sizes.index(1)]
    for row in rows:
        for key in ("agent_steps_per_s", "decisions_per_s"):
            row[f"{key}_vs_b1"] = row[key] / base[key]
        print(f"B={row['num_envs']}: {row['agent_steps_per_s']:.0f} agent-steps/s", file=sys.stderr)
    out = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_facts(),
        "git": git_state(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "settings": {"episodes": args.episodes, "num_envs": sizes, "overrides": args.override},
        "rows": rows,
    }
    with open(args.json, "w") as f:
        json.dump(out, f, indent=2)
    print(
        "| scale | B | episodes | decisions | primitive steps | rollout s | agent-steps/s | vs B = 1 "
        "| decisions/s | vs B = 1 |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    for r in rows:
        print(
            f"| {r['scale']} | {r['num_envs']} | {r['episodes']} | {r['decisions']:,} | "
            f"{r['primitive_steps']:,} | {r['rollout_s']:.1f} | {r['agent_steps_per_s']:,.0f} | "
            f"{r['agent_steps_per_s_vs_b1']:.1f}x | {r['decisions_per_s']:,.1f} | "
            f"{r['decisions_per_s_vs_b1']:.1f}x |"
        )


if __name__ == "__main__":
    main()
