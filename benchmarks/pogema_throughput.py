"""Throughput of POGEMA 1.4.0 at the Table I scales, for docs/benchmarks.md.

Runs only under the separate POGEMA venv (it does not import our package)::

    bash benchmarks/setup_pogema_venv.sh && \\
        .pogema-venv/bin/python benchmarks/pogema_throughput.py \\
        --json benchmarks/results/pogema.json

For every scale (map side / agents / max_episode_steps) it builds a random map
(obstacle density 0.2, obs_radius 5 i.e. 11x11 views, ``on_target="nothing"``, or ``"restart"``
with ``--on-target restart``: lifelong, a new goal on arrival)
and, with uniformly random actions, measures:

* ``reset_s``: wall time of the first ``reset()`` (map and task generation);
* ``agent_steps_per_s``: agents x env steps / wall second over ``--steps``
  steps after 10 untimed warm-up steps;
* ``peak_rss_mb``: the measuring process's peak RSS (``ru_maxrss``).

Both POGEMA's native multi-agent gymnasium API (``pogema_v0(GridConfig(...))``)
and its PettingZoo-style parallel API (``GridConfig(integration="PettingZoo")``,
i.e. ``pogema.integrations.pettingzoo.parallel_env``; dict-keyed, no pettingzoo
dependency) are measured. Each (scale, API, repeat) runs in a fresh subprocess
so peak RSS is per scale; the median over ``--repeats`` processes is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

SYSTEM = "pogema-1.4.0"
APIS = ("native", "pettingzoo")
WARMUP_STEPS = 10
DENSITY = 0.2
OBS_RADIUS = 5
# Table I: map side -> (num_agents, max_episode_steps)
SCALES: dict[int, tuple[int, int]] = {
    40: (8, 256),
    80: (32, 512),
    160: (128, 1024),
    240: (288, 1536),
    320: (512, 2048),
    400: (800, 2560),
}


def _peak_rss_mb() -> float:
    # Linux reports ru_maxrss in KiB.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure_once(map_size: int, api: str, steps: int, seed: int, on_target: str = "nothing") -> dict:
    """Measure one scale with one API in the current process."""
    import numpy as np
    from pogema import GridConfig, pogema_v0

    num_agents, max_episode_steps = SCALES[map_size]
    config = GridConfig(
        size=map_size,
        num_agents=num_agents,
        density=DENSITY,
        obs_radius=OBS_RADIUS,
        on_target=on_target,
        max_episode_steps=max_episode_steps,
        seed=seed,
        integration="PettingZoo" if api == "pettingzoo" else None,
    )
    env = pogema_v0(config)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 5, size=(WARMUP_STEPS + steps, num_agents))

    t0 = time.perf_counter()
    env.reset(seed=seed)
    reset_s = time.perf_counter() - t0

    if api == "native":

        def step(i: int) -> None:
            _, _, terminated, truncated, _ = env.step(actions[i].tolist())
            if all(terminated) or all(truncated):
                env.reset(seed=seed)

    else:
        names = list(env.possible_agents)

        def step(i: int) -> None:
            acts = dict(zip(names, actions[i].tolist(), strict=True))
            env.step(acts)
            if not env.agents:
                env.reset(seed=seed)

    for i in range(WARMUP_STEPS):
        step(i)
    t0 = time.perf_counter()
    for i in range(WARMUP_STEPS, WARMUP_STEPS + steps):
        step(i)
    elapsed = time.perf_counter() - t0

    return {
        "system": SYSTEM,
        "api": api,
        "map_size": map_size,
        "num_agents": num_agents,
        "on_target": on_target,
        "reset_s": reset_s,
        "agent_steps_per_s": num_agents * steps / elapsed,
        "peak_rss_mb": _peak_rss_mb(),
    }


def run_in_subprocess(map_size: int, api: str, steps: int, seed: int, on_target: str = "nothing") -> dict:
    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        "--worker",
        "--scales",
        str(map_size),
        "--api",
        api,
        "--steps",
        str(steps),
        "--seed",
        str(seed),
        "--on-target",
        on_target,
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def aggregate(runs: list[dict], steps: int) -> dict:
    row = {k: runs[0][k] for k in ("system", "api", "map_size", "num_agents")}
    for key in ("reset_s", "agent_steps_per_s", "peak_rss_mb"):
        row[key] = statistics.median(r[key] for r in runs)
    row["repeats"] = len(runs)
    row["steps"] = steps
    return row


def markdown_table(rows: list[dict]) -> str:
    lines = [
        ("| system | API | map | agents | reset (s) | agent-steps/s | peak RSS (MB) | repeats |"),
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['system']} | {r['api']} | {r['map_size']} | {r['num_agents']} "
            f"| {r['reset_s']:.3f} | {r['agent_steps_per_s']:,.0f} "
            f"| {r['peak_rss_mb']:.0f} | {r['repeats']} |"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--scales",
        default=",".join(str(s) for s in SCALES),
        help="comma-separated map sides from Table I (default: all)",
    )
    p.add_argument("--steps", type=int, default=200, help="timed env steps")
    p.add_argument("--repeats", type=int, default=3, help="fresh processes per scale")
    p.add_argument(
        "--repeats-large",
        type=int,
        default=None,
        help="repeats for the 320 and 400 scales (default: --repeats)",
    )
    p.add_argument("--apis", default=",".join(APIS), help="comma-separated: native,pettingzoo")
    p.add_argument("--seed", type=int, default=0, help="base seed (repeat r uses seed+r)")
    p.add_argument("--on-target", choices=("nothing", "restart"), default="nothing", help="restart: lifelong")
    p.add_argument("--json", dest="json_path", default=None, help="write results here")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--api", default="native", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.scales = [int(s) for s in args.scales.split(",") if s]
    unknown = [s for s in args.scales if s not in SCALES]
    if unknown:
        p.error(f"unknown scales {unknown}; choose from {list(SCALES)}")
    args.apis = [a for a in args.apis.split(",") if a]
    if any(a not in APIS for a in args.apis):
        p.error(f"--apis must be a subset of {APIS}")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.worker:
        print(json.dumps(measure_once(args.scales[0], args.api, args.steps, args.seed, args.on_target)))
        return

    rows = []
    for map_size in args.scales:
        repeats = args.repeats
        if args.repeats_large is not None and map_size >= 320:
            repeats = args.repeats_large
        for api in args.apis:
            runs = []
            for r in range(repeats):
                runs.append(run_in_subprocess(map_size, api, args.steps, args.seed + r, args.on_target))
                last = runs[-1]
                print(
                    f"{map_size}/{last['num_agents']} {api} "
                    f"repeat {r + 1}/{repeats}: "
                    f"{last['agent_steps_per_s']:,.0f} agent-steps/s",
                    file=sys.stderr,
                    flush=True,
                )
            rows.append(aggregate(runs, args.steps))

    print(markdown_table(rows))
    if args.json_path:
        os.makedirs(os.path.dirname(os.path.abspath(args.json_path)), exist_ok=True)
        with open(args.json_path, "w") as f:
            json.dump(rows, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
