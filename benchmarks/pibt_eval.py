"""PIBT (the harness's `pibt` policy) at the paper's Table I scales, flat and under the default
hierarchy, with the controller's time per primitive step.

Run from the repository root::

    nice -n 10 .venv/bin/python benchmarks/pibt_eval.py --json benchmarks/results/pibt_eval.json

Per scale, `mapf_regions_env.evaluate.evaluate` runs the `pibt` policy (shortest region route +
`PIBTController`) on the generated cases (seeds `--seed` + k; 20 cases at 40/80/160, 5 at
240/320/400 by default) in two modes: `flat` (`region_size="map"`: the whole map is one region, so
the subgoal is the goal vertex from the start: plain PIBT) and `hierarchy` (10x10 regions, the
environment's default). Reported: SR, AS/LB, MS/LB, CA, CO (means over cases) and the controller's
time per call (one call per primitive step, around `PIBTController` alone: the env's step and
observations are not in it) over every step of every case: this thread's CPU time
(`time.thread_time`, mean / median / p90; on a shared machine the wall time also counts the time
the process waits for a core) and the wall time's median. `--flat-scales` defaults to 40..240: a
flat reset at 320 and 400 precomputes one goal-vertex heuristic map over the whole map per agent
(about a minute and 11 GB at 400), too much for this machine until the region maps shrink.

Output: a markdown table on stdout and `--json` with `date`, `machine`, `settings`, `summary` (one
entry per mode and scale) and `rows` (the harness's CSV rows).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

import numpy as np

from machine import cpu_model, git_state
from mapf_regions_env.controllers import ShortestRoutePolicy
from mapf_regions_env.evaluate import WHOLE_MAP, Policy, evaluate, table_i_cases
from mapf_regions_env.planners import PIBTController

SCALES = [40, 80, 160, 240, 320, 400]
CASES = {40: 20, 80: 20, 160: 20, 240: 5, 320: 5, 400: 5}
STEP_TIMES: list[tuple[float, float]] = []  # (wall, thread CPU) s per controller call, one process


class TimedController:
    """`PIBTController` with a stopwatch (wall and this thread's CPU time) around each call."""

    def __init__(self, seed: int):
        self.controller = PIBTController(seed)

    def __call__(self, obs):
        wall, cpu = time.perf_counter(), time.thread_time()
        actions = self.controller(obs)
        STEP_TIMES.append((time.perf_counter() - wall, time.thread_time() - cpu))
        return actions


def timed_pibt(seed: int) -> Policy:
    """The harness's `pibt` policy, timed."""
    return Policy(ShortestRoutePolicy(seed), TimedController(seed))


timed_pibt.name = "pibt"


def summarise(mode: str, side: int, rows: list[dict], times: list[tuple[float, float]]) -> dict:
    def mean(key: str) -> float:
        return float(np.nanmean([float(r[key]) for r in rows]))

    wall_ms, cpu_ms = (np.asarray(times) * 1e3).T
    return {
        "mode": mode,
        "scale": rows[0]["scale"],
        "side": side,
        "cases": len(rows),
        "SR": mean("success"),
        "AS_LB": mean("average_steps_ratio"),
        "MS_LB": mean("makespan_ratio"),
        "MS_LB_max": float(np.nanmax([float(r["makespan_ratio"]) for r in rows])),
        "CA": mean("collisions_agents"),
        "CO": mean("collisions_obstacles"),
        "AS": mean("average_steps"),
        "MS": mean("makespan"),
        "wall_s": mean("wall_s"),
        "steps": int(cpu_ms.size),
        "controller_cpu_ms_mean": float(cpu_ms.mean()),
        "controller_cpu_ms_median": float(np.median(cpu_ms)),
        "controller_cpu_ms_p90": float(np.percentile(cpu_ms, 90)),
        "controller_wall_ms_mean": float(wall_ms.mean()),
        "controller_wall_ms_median": float(np.median(wall_ms)),
        "controller_wall_ms_p90": float(np.percentile(wall_ms, 90)),
    }


def markdown(summary: list[dict]) -> str:
    lines = [
        "| mode | scale | cases | SR | AS/LB | MS/LB (max) | CA | CO |"
        " controller CPU ms/step mean / median / p90 | wall ms/step median | s/case |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['mode']} | {s['scale']} | {s['cases']} | {s['SR']:.2f} | {s['AS_LB']:.3f} | "
            f"{s['MS_LB']:.3f} ({s['MS_LB_max']:.3f}) | {s['CA']:.2f} | {s['CO']:.2f} | "
            f"{s['controller_cpu_ms_mean']:.2f} / {s['controller_cpu_ms_median']:.2f} / "
            f"{s['controller_cpu_ms_p90']:.2f} | {s['controller_wall_ms_median']:.2f} | "
            f"{s['wall_s']:.1f} |"
        )
    return "\n".join(lines)


def scale_list(text: str) -> list[int]:
    values = [int(x) for x in text.split(",") if x]
    bad = [v for v in values if v not in CASES]
    if bad:
        raise argparse.ArgumentTypeError(f"scales must be Table I sides {SCALES}, got {bad}")
    return values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--flat-scales", type=scale_list, default=[40, 80, 160, 240])
    parser.add_argument("--hierarchy-scales", type=scale_list, default=SCALES)
    parser.add_argument(
        "--cases-scale", type=float, default=1.0, help="multiply the case counts (smoke runs)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default="benchmarks/results/pibt_eval.json")
    args = parser.parse_args()

    load_before = os.getloadavg()
    git = git_state()  # the code that runs (edits made during the run do not count)
    started = time.perf_counter()
    summary, rows_all = [], []
    for mode, scales, region_size in (
        ("flat", args.flat_scales, WHOLE_MAP),
        ("hierarchy", args.hierarchy_scales, 10),
    ):
        for side in scales:
            count = max(1, round(CASES[side] * args.cases_scale))
            cases = table_i_cases([side], count, args.seed)
            STEP_TIMES.clear()
            rows = evaluate(cases, timed_pibt, {"region_size": region_size}, progress=False)
            for r in rows:
                r["mode"] = mode
            summary.append(summarise(mode, side, rows, STEP_TIMES))
            rows_all += rows
            print(markdown(summary[-1:]).splitlines()[-1], flush=True)
    text = markdown(summary)
    print()
    print(text)
    out = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {
            "cpu": cpu_model(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "load_before": load_before,
            "load_after": os.getloadavg(),
            "git": git,
        },
        "settings": {
            "flat_scales": args.flat_scales,
            "hierarchy_scales": args.hierarchy_scales,
            "cases": {str(k): max(1, round(v * args.cases_scale)) for k, v in CASES.items()},
            "seed": args.seed,
            "hierarchy_region_size": 10,
        },
        "total_wall_s": round(time.perf_counter() - started, 1),
        "summary": summary,
        "rows": rows_all,
    }
    with open(args.json, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
