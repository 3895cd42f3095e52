"""LaCAM (`mapf_regions_env.planners.LaCAMPlanner`) on the paper's Table I instances, dense small
random maps and the MovingAI warehouse: solved or not, planner set-up (the distance tables) and
search time, high-level nodes, makespan.

Run from the repository root::

    nice -n 10 .venv/bin/python benchmarks/lacam_table1.py --json benchmarks/results/lacam_table1.json

Table I: `generate_instance(side, seed=s)` for each side of `--sides` (default all six) and the
seeds `--seed` .. `--seed + --cases - 1`. Dense: `--dense` 20x20 maps at obstacle density 0.2 with
64 agents (seeds 0..n-1; a random map may hold an unsolvable pocket, which the search then cannot
exhaust within the time limit: those count as unsolved). Warehouse: the first k agents of
`warehouse-10-20-10-2-1-random-1.scen` for each k of `--warehouse` (skipped when `--movingai` has no
such files). Times are wall seconds (`time.perf_counter`) and this thread's CPU seconds
(`time.thread_time`; on a shared machine the wall time also counts waiting for a core).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import time
from pathlib import Path

import numpy as np

from mapf_regions_env.instances import TABLE_I, Instance, generate_instance
from mapf_regions_env.movingai import load_movingai
from mapf_regions_env.planners import LaCAMPlanner, check_plan

WAREHOUSE = "warehouse-10-20-10-2-1"


def run_case(kind: str, inst: Instance, seed: int, time_limit: float, refine: bool) -> dict:
    """Build the planner and plan once; the plan is checked for conflicts."""
    wall, cpu = time.perf_counter(), time.thread_time()
    planner = LaCAMPlanner(inst.obstacles, inst.goals, seed=seed)
    setup_wall, setup_cpu = time.perf_counter() - wall, time.thread_time() - cpu
    result = planner.plan(inst.starts, time_limit=time_limit, refine=refine)
    total_wall, total_cpu = time.perf_counter() - wall, time.thread_time() - cpu
    if result.solved:
        check_plan(inst.obstacles, result.paths)
    h, w = inst.shape
    return {
        "kind": kind,
        "name": inst.name,
        "map": f"{h}x{w}",
        "agents": inst.num_agents,
        "seed": seed,
        "solved": result.solved,
        "timed_out": result.timed_out,
        "nodes": result.nodes,
        "makespan": None if result.paths is None else len(result.paths) - 1,
        "setup_s": setup_wall,
        "search_s": result.seconds,
        "total_s": total_wall,
        "setup_cpu_s": setup_cpu,
        "total_cpu_s": total_cpu,
    }


def summarise(rows: list[dict]) -> list[dict]:
    """Per (kind, map, agents): cases, solved, and the median / max of the times."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["kind"], r["map"], r["agents"]), []).append(r)
    out = []
    for (kind, size, agents), rs in groups.items():
        total = np.array([r["total_s"] for r in rs])
        out.append(
            {
                "kind": kind,
                "map": size,
                "agents": agents,
                "cases": len(rs),
                "solved": sum(r["solved"] for r in rs),
                "setup_s_median": float(np.median([r["setup_s"] for r in rs])),
                "search_s_median": float(np.median([r["search_s"] for r in rs])),
                "total_s_median": float(np.median(total)),
                "total_s_max": float(total.max()),
                "total_cpu_s_median": float(np.median([r["total_cpu_s"] for r in rs])),
                "nodes_median": float(np.median([r["nodes"] for r in rs])),
            }
        )
    return out


def markdown(summary: list[dict]) -> str:
    lines = [
        "| kind | map | agents | solved | set-up s (median) | search s (median) | total s (median / max) | "
        "CPU s (median) | nodes (median) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['kind']} | {s['map']} | {s['agents']} | {s['solved']}/{s['cases']} | "
            f"{s['setup_s_median']:.2f} | {s['search_s_median']:.2f} | "
            f"{s['total_s_median']:.2f} / {s['total_s_max']:.2f} | {s['total_cpu_s_median']:.2f} | "
            f"{s['nodes_median']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sides", default=",".join(map(str, TABLE_I)), help="Table I map sides")
    parser.add_argument("--cases", type=int, default=3, help="Table I cases per side")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dense", type=int, default=50, help="dense 20x20 / 64-agent cases (0: none)")
    parser.add_argument("--warehouse", default="60,100,400", help="warehouse agent counts ('' for none)")
    parser.add_argument("--movingai", default="/work/shared/data/movingai", help="folder of the .map/.scen")
    parser.add_argument("--time-limit", type=float, default=60.0)
    parser.add_argument("--refine", action="store_true", help="LaCAM*'s refinement until the time limit")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    rows = []
    for side in [int(s) for s in args.sides.split(",") if s]:
        for s in range(args.seed, args.seed + args.cases):
            inst = generate_instance(side, seed=s)
            rows.append(run_case("table_i", inst, s, args.time_limit, args.refine))
            print(json.dumps(rows[-1]), flush=True)
    for s in range(args.dense):
        inst = generate_instance(20, num_agents=64, seed=s)
        rows.append(run_case("dense", inst, s, min(args.time_limit, 10.0), args.refine))
    folder = Path(args.movingai)
    map_path, scen_path = folder / f"{WAREHOUSE}.map", folder / f"{WAREHOUSE}-random-1.scen"
    if args.warehouse and map_path.exists() and scen_path.exists():
        for k in [int(a) for a in args.warehouse.split(",")]:
            inst = load_movingai(map_path, scen_path, num_agents=k)
            rows.append(run_case("warehouse", inst, 0, args.time_limit, args.refine))
            print(json.dumps(rows[-1]), flush=True)
    summary = summarise(rows)
    print(markdown(summary))
    if args.json is not None:
        report = {
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "machine": {"platform": platform.platform(), "python": platform.python_version()},
            "settings": vars(args) | {"json": str(args.json)},
            "summary": summary,
            "rows": rows,
        }
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
