"""Meta controllers above one trained controller at the Table I scales where congestion matters.

Run from the repository root (CHECKPOINT: a `+experiment=upper` or `pretrained` run's `last.pt` or
`policy.pt`, whose actor is the frozen controller and whose Q network is the learned upper level)::

    nice -n 10 .venv/bin/python benchmarks/upper_level_eval.py CHECKPOINT \\
        --json benchmarks/results/upper_level_eval.json

For each low level (`controller`: the checkpoint's actor, its moves decided by the checkpoint's own
evaluation rule, `helsa_torchrl.evaluate.checkpoint_rule`; `pibt`: `PIBTController`) and each meta
controller (`learned`: the checkpoint's Q network, masked argmax; `learned_no_return`: the same,
with a choice straight back into the region the agent came from replaced by the shortest route's
(`DecisionRule(no_return=True)`); `shortest_route`:
`ShortestRoutePolicy`; `congestion`: `CongestionAwarePolicy`), the harness
(`mapf_regions_env.evaluate.evaluate`) runs the same generated cases (seeds `--seed` + k) with the
checkpoint's env settings (10x10 regions, FoV 11). torch is seeded with each case's seed, so a row
does not depend on which rows ran before it. Output: a markdown table (SR, AS/LB, MS/LB, CA, CO, s/case,
means over cases) on stdout and `--json` with `date`, `machine`, `source`, `settings`, `summary`
and `rows` (the harness's CSV rows).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
from dataclasses import dataclass

import numpy as np
import torch

from helsa_torchrl.evaluate import checkpoint_policy, checkpoint_rule, eval_env_options
from helsa_torchrl.models import set_torch_threads
from helsa_torchrl.policies import load_helsa_policy
from machine import cpu_model, git_state
from mapf_regions_env.controllers import CongestionAwarePolicy, ShortestRoutePolicy
from mapf_regions_env.evaluate import Policy, evaluate, table_i_cases
from mapf_regions_env.planners import PIBTController

METAS = ("learned", "learned_no_return", "shortest_route", "congestion")
LOWS = ("controller", "pibt")


@dataclass(frozen=True)
class MetaOverLow:
    """A picklable policy factory: meta controller `meta` above low level `low` (see the module doc)."""

    checkpoint: str
    meta: str
    low: str

    @property
    def name(self) -> str:
        return f"{self.meta}/{self.low}"

    def __call__(self, seed: int = 0) -> Policy:
        torch.manual_seed(seed)  # the sampled controller draws from torch's global generator
        helsa = None
        learned = self.meta.startswith("learned")
        if learned or self.low == "controller":
            rule = checkpoint_rule(self.checkpoint, no_return=self.meta == "learned_no_return")
            helsa = load_helsa_policy(self.checkpoint, seed=seed, rule=rule)
        if learned:
            meta = helsa.meta
        else:
            meta = (ShortestRoutePolicy if self.meta == "shortest_route" else CongestionAwarePolicy)(seed)
        low = helsa.low_level if self.low == "controller" else PIBTController(seed)
        return Policy(meta, low)


def summarise(rows: list[dict]) -> dict:
    def mean(key: str) -> float:
        return float(np.mean([float(r[key]) for r in rows]))

    return {
        "cases": len(rows),
        "SR": mean("success"),
        "AS/LB": mean("average_steps_ratio"),
        "MS/LB": mean("makespan_ratio"),
        "CA": mean("collisions_agents"),
        "CO": mean("collisions_obstacles"),
        "s/case": mean("wall_s"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--scales", default="160,240,320,400")
    parser.add_argument("--cases", default="5,3,2,2", help="one count per scale")
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument("--metas", default=",".join(METAS))
    parser.add_argument("--lows", default=",".join(LOWS))
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", default=None)
    parser.add_argument("--append", action="store_true", help="add the rows to --json's existing ones")
    args = parser.parse_args()
    scales = [int(s) for s in args.scales.split(",")]
    counts = [int(c) for c in args.cases.split(",")]
    if len(counts) != len(scales):
        raise ValueError(f"--cases {args.cases!r} must give one count per scale ({len(scales)})")
    metas, lows = args.metas.split(","), args.lows.split(",")
    for name, given, allowed in (("--metas", metas, METAS), ("--lows", lows, LOWS)):
        if not set(given) <= set(allowed):
            raise ValueError(f"{name} {given!r}: each must be one of {list(allowed)}")
    set_torch_threads(args.workers)
    cfg, _ = checkpoint_policy(args.checkpoint)
    out = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version()},
        "source": git_state(),
        "settings": vars(args),
        "summary": [],
        "rows": [],
    }
    if args.append and args.json and os.path.exists(args.json):
        with open(args.json) as f:
            before = json.load(f)
        out["earlier"] = before.get("earlier", []) + [{k: before[k] for k in ("date", "source", "settings")}]
        out["summary"], out["rows"] = before["summary"], before["rows"]
    print("| scale | low level | meta controller | cases | SR | AS/LB | MS/LB | CA | CO | s/case |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for scale, count in zip(scales, counts):
        cases = table_i_cases([scale], count, args.seed)
        options = eval_env_options(cfg, scale)
        for low in lows:
            for meta in metas:
                factory = MetaOverLow(os.path.abspath(args.checkpoint), meta, low)
                rows = evaluate(cases, factory, options, workers=args.workers, progress=False)
                s = summarise(rows)
                out["summary"].append({"scale": rows[0]["scale"], "low": low, "meta": meta, **s})
                out["rows"] += rows
                print(
                    f"| {rows[0]['scale']} | {low} | {meta} | {s['cases']} | {s['SR']:.2f} | "
                    f"{s['AS/LB']:.2f} | {s['MS/LB']:.2f} | {s['CA']:.1f} | {s['CO']:.2f} | "
                    f"{s['s/case']:.1f} |",
                    flush=True,
                )
                if args.json:  # after every row: a stopped run keeps what it measured
                    with open(args.json, "w") as f:
                        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
