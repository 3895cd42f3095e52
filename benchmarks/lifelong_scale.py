"""Scale check of issue 24: PIBT under the region hierarchy on one large random map, one-shot or
lifelong, with the reset time, primitive steps per second end to end, peak memory and goals reached.

Run from the repository root, one process at a time::

    nice -n 10 .venv/bin/python benchmarks/lifelong_scale.py --map-size 1000 --agents 10000 \
        --steps 1000 --on-goal restart --json benchmarks/results/lifelong_scale.json

The env is the harness's `pibt` policy (`mapf_regions_env.evaluate`): the options-level joint env
(`OptionsJointEnv`, 10x10 regions by default) with `ShortestRoutePolicy` deciding the region
subgoals and `PIBTController` moving the agents, on a Table I-style instance (obstacle density
`--density`, seed `--seed`). Reported: `build_s` (the env object), `reset_s` (instance generation,
regions, routes and the first subgoals' heuristic maps), `steps_per_s` (primitive steps over wall
seconds, everything in the loop: the meta controller, PIBT, the env's step and observations),
`peak_rss_mb` after the reset and at the end (`resource.getrusage`, the process's peak), and goals
reached, throughput, SR and CA from the simulator's counters. `--full-metrics` adds the harness's
`env.metrics()` and its time (`metrics_s`: its lower bounds are one single-agent BFS per agent).
With `--on-goal stay` the episode runs until every agent is on its goal or `--steps` primitive
steps have passed.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import resource
import time
from pathlib import Path

import numpy as np

from mapf_regions_env.envs.options import OptionsJointEnv
from mapf_regions_env.evaluate import BUILTIN_POLICIES
from mapf_regions_env.simulator import lifelong_metrics


def peak_rss_mb() -> float:
    """The process's peak resident set so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run(
    map_size: int,
    agents: int,
    steps: int,
    on_goal: str,
    density: float = 0.2,
    region_size: int = 10,
    seed: int = 0,
    progress_every: int = 0,
    full_metrics: bool = False,
) -> dict:
    """One episode of at most `steps` primitive steps; returns the measured figures."""
    policy = BUILTIN_POLICIES["pibt"](seed)  # the harness's: the shortest region route + PIBT
    meta, low = policy.meta, policy.low_level
    t0 = time.perf_counter()
    env = OptionsJointEnv(
        low_level=low,
        map_size=map_size,
        num_agents=agents,
        obstacle_density=density,
        region_size=region_size,
        on_goal=on_goal,
        max_episode_steps=steps,
    )
    t1 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    t2 = time.perf_counter()
    rss_reset = peak_rss_mb()
    sim = env.core.sim
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(
            np.asarray(meta({**obs, "needs_subgoal": info["needs_subgoal"]}))
        )
        done = terminated or truncated
        if progress_every and sim.t % progress_every == 0:
            rate = sim.t / (time.perf_counter() - t2)
            print(f"  step {sim.t}: {rate:.2f} steps/s, peak RSS {peak_rss_mb():.0f} MB", flush=True)
    t3 = time.perf_counter()
    m = sim.num_agents
    goals = sim.goals_reached.sum() if sim.lifelong else sim.num_on_goal
    metrics = {k: float(v[0]) for k, v in lifelong_metrics(np.array([goals]), np.array([sim.t]), m).items()}
    metrics.update(success=float(sim.num_on_goal == m), agents_on_goal=sim.num_on_goal / m)
    metrics.update(collisions_agents=float(sim.collisions_agents))
    metrics_s = None
    if full_metrics:  # the harness's metrics: one single-agent BFS per agent for the lower bounds
        t4 = time.perf_counter()
        metrics.update(env.metrics())
        metrics_s = round(time.perf_counter() - t4, 3)
    cache = env.core.cache
    routes = env.core.routes
    return {
        "map_size": map_size,
        "agents": agents,
        "density": density,
        "region_size": region_size,
        "on_goal": on_goal,
        "seed": seed,
        "steps": sim.t,
        "build_s": round(t1 - t0, 3),
        "reset_s": round(t2 - t1, 3),
        "loop_s": round(t3 - t2, 3),
        "steps_per_s": round(sim.t / (t3 - t2), 3) if sim.t else 0.0,
        "metrics_s": metrics_s,
        "peak_rss_reset_mb": round(rss_reset, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "success": metrics["success"],
        "agents_on_goal": metrics["agents_on_goal"],
        "goals_reached": metrics["goals_reached"],
        "throughput": metrics["throughput"],
        "collisions_agents": metrics["collisions_agents"],
        "makespan_ratio": metrics.get("makespan_ratio"),
        "regions_parts": env.core.regions.num_parts,
        "regions_edges": env.core.regions.num_edges,
        "route_rows": int(routes.dist.shape[0]),
        "cache_slots": int(cache.num_used),
        "cache_max_slots": int(cache.max_slots),
        "cache_stats": dict(cache.stats),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map-size", type=int, default=400)
    parser.add_argument("--agents", type=int, default=800)
    parser.add_argument("--steps", type=int, default=50, help="primitive steps (the episode limit)")
    parser.add_argument("--on-goal", choices=("stay", "restart"), default="restart")
    parser.add_argument("--density", type=float, default=0.2)
    parser.add_argument("--region-size", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--progress-every", type=int, default=0, help="print the rate every N steps")
    parser.add_argument(
        "--full-metrics", action="store_true", help="also the harness's env.metrics() (lower bounds), timed"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the result here")
    args = parser.parse_args(argv)
    row = run(
        args.map_size,
        args.agents,
        args.steps,
        args.on_goal,
        args.density,
        args.region_size,
        args.seed,
        args.progress_every,
        args.full_metrics,
    )
    result = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": platform.platform(),
        "result": row,
    }
    print(json.dumps(row, indent=1))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
