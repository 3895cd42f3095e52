"""Lone-agent routing quality and flat-mode cost at the Table I scales.

1. Lone agents: the first `--agents` agents of a generated Table I instance, each run **alone** on
   the map with the deterministic `HeuristicFollower` (and the noisy `GreedyController`), under the
   default hierarchy (10 x 10 regions) and flat (one region, target = goal). Reports the success
   rate and AS/LB (steps / BFS distance) over agents with LB > 0.
2. Random small maps (`--random-maps`): every agent of 150 generated 20x20 / 30x30 maps per
   (size, region size, density) setting, alone, with the follower: how many fail to arrive.
3. Flat mode reset: `MAPFCore.reset` with `region_size` = map side at every Table I scale, in a
   fresh process each: wall and CPU time (the CPU time is what an idle machine would take) and the
   process's peak RSS.
4. Step cost (`--step-time`): `MAPFCore.step` with random actions (drawn up front) and the options
   level's observation (`observe`, the region triads with H~) under the default hierarchy, per call.

    nice -n 10 python benchmarks/lone_agents.py --json benchmarks/results/lone_agents.json
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from datetime import datetime, timezone

import numpy as np

from mapf_regions_env import Instance
from mapf_regions_env.config import EnvConfig
from mapf_regions_env.controllers import GreedyController, HeuristicFollower
from mapf_regions_env.envs.core import MAPFCore
from mapf_regions_env.instances import TABLE_I, generate_instance


def lone_run(inst: Instance, agent: int, region: int, controller) -> tuple[bool, int, float]:
    one = Instance(inst.obstacles, inst.starts[agent : agent + 1], inst.goals[agent : agent + 1])
    core = MAPFCore(EnvConfig(region_size=region, heuristic_cache_mb=1), instance=one)
    obs = core.reset(seed=agent)
    while not (core.terminated or core.truncated):
        obs, _ = core.step(controller(obs))
    return bool(core.terminated), core.sim.t, core.metrics()["average_steps_lb"]


def lone_agents(scales: list[int], agents: int, seed: int) -> list[dict]:
    rows = []
    for side in scales:
        inst = generate_instance(side, TABLE_I[side][0], 0.2, seed=seed)
        for mode, region in (("hierarchy", 10), ("flat", side)):
            for name, make in (("follower", HeuristicFollower), ("greedy", lambda: GreedyController(0))):
                if mode == "flat" and name == "greedy":
                    continue
                runs = [lone_run(inst, a, region, make()) for a in range(agents)]
                ok = np.array([r[0] for r in runs])
                ratio = np.array([r[1] / r[2] for r in runs if r[2] > 0 and r[0]])
                row = dict(
                    side=side,
                    mode=mode,
                    controller=name,
                    agents=agents,
                    success_rate=float(ok.mean()),
                    as_lb=float(ratio.mean()),
                    as_lb_max=float(ratio.max()),
                )
                print(json.dumps(row), flush=True)
                rows.append(row)
    return rows


RANDOM_SETTINGS = ((20, 5, 0.3), (30, 10, 0.25), (30, 5, 0.2), (20, 5, 0.25))


def random_maps(seeds: int = 150, agents: int = 4) -> dict:
    failed = total = 0
    for size, region, density in RANDOM_SETTINGS:
        for seed in range(seeds):
            inst = generate_instance(size, agents, density, seed=seed)
            for a in range(agents):
                failed += not lone_run(inst, a, region, HeuristicFollower())[0]
                total += 1
    return dict(settings=RANDOM_SETTINGS, lone_agents=total, failed=failed)


def flat_reset(side: int) -> dict:
    """Run in a fresh process: one flat reset at a Table I scale, timed, with the peak RSS."""
    core = MAPFCore(EnvConfig(map_size=side, region_size=side))
    t, cpu = time.perf_counter(), time.process_time()
    core.reset(seed=0)
    seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return dict(
        side=side,
        agents=core.num_agents,
        reset_s=seconds,
        reset_cpu_s=cpu,  # the process's own CPU time: what a machine free of other jobs would take
        peak_rss_mb=peak,
        cache_mb=core.cache.store.nbytes / 2**20,
    )


def step_time(side: int, steps: int = 200) -> dict:
    """Mean wall time of `MAPFCore.step` (random actions) and of the options level's `observe`."""
    from mapf_regions_env import OptionsJointEnv

    env = OptionsJointEnv(map_size=side)
    env.reset(seed=0)
    core = env.core
    actions = np.random.default_rng(0).integers(0, 5, size=(steps + 10, core.num_agents))
    for a in actions[:10]:
        core.step(a)
    t = time.perf_counter()
    for a in actions[10:]:
        core.step(a)
    step_ms = (time.perf_counter() - t) / steps * 1e3
    t = time.perf_counter()
    for _ in range(steps // 4):
        env.options.observe()
    observe_ms = (time.perf_counter() - t) / (steps // 4) * 1e3
    return dict(side=side, agents=core.num_agents, core_step_ms=step_ms, options_observe_ms=observe_ms)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scales", default="160,240,320,400")
    p.add_argument("--flat-scales", default="40,80,160,240,320,400")
    p.add_argument("--agents", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default="benchmarks/results/lone_agents.json")
    p.add_argument("--flat-one", type=int, help=argparse.SUPPRESS)
    p.add_argument("--random-maps", action="store_true", help="only the random small-map check")
    p.add_argument("--step-time", action="store_true", help="only the step cost at 40/8 and 400/800")
    a = p.parse_args()
    if a.step_time:
        for side in (40, 400):
            print(json.dumps(step_time(side)), flush=True)
        return
    if a.random_maps:
        print(json.dumps(random_maps()))
        return
    if a.flat_one:
        print(json.dumps(flat_reset(a.flat_one)))
        return
    flat = []
    for side in map(int, a.flat_scales.split(",")):
        out = subprocess.run(
            [sys.executable, __file__, "--flat-one", str(side)], capture_output=True, text=True, check=True
        )
        flat.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(json.dumps(flat[-1]), flush=True)
    lone = lone_agents(list(map(int, a.scales.split(","))), a.agents, a.seed)
    result = dict(date=datetime.now(timezone.utc).isoformat(timespec="seconds"), flat_reset=flat, lone=lone)
    with open(a.json, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
