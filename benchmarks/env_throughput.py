"""Throughput of mapf_regions_env at the Table I scales, side by side with POGEMA 1.4.0.

Run from the repository root with the project's venv (POGEMA runs in its own venv, see README)::

    .venv/bin/python benchmarks/env_throughput.py \\
        --json benchmarks/results/env_throughput.json

Same conventions as ``benchmarks/pogema_throughput.py``: the Table I scales (map side / agents /
max_episode_steps, the defaults of ``map_size=side``), uniformly random actions in ``0..4`` drawn
up front with ``np.random.default_rng(seed)`` (so sampling is not timed), 10 untimed warm-up steps,
then ``--steps`` timed steps; each (scale, API, repeat) runs in a fresh subprocess, repeat ``r``
uses seed ``seed + r`` and the median over ``--repeats`` processes is reported. Measured:

* ``construct_s``: wall time of building the env object (imports excluded);
* ``reset_s``: wall time of the first ``reset(seed=...)`` on the fresh env (instance generation,
  regions and precomputing all heuristic maps);
* ``agent_steps_per_s``: agents x env steps / wall second over the timed steps;
* ``peak_rss_mb``: the measuring process's peak RSS (``ru_maxrss``).

Our APIs:

* ``pettingzoo``: ``mapf_regions_env.parallel_env(map_size=side)``; ``env.step({name: int})``.
  As in the POGEMA script, the per-step action dict is built *inside* the timed loop
  (``dict(zip(possible_agents, actions[i].tolist()))``), so its cost is included for both.
* ``joint``: ``mapf_regions_env.PrimitiveJointEnv(map_size=side)``; ``env.step(actions[i])`` with
  an int64 array of shape (M,) (POGEMA native gets ``actions[i].tolist()``, its own format).
* ``gymnasium-make``: the joint env through
  ``gymnasium.make("mapf_regions_env/MAPF-v0", map_size=side, disable_env_checker=True)``
  (adds gymnasium's OrderEnforcing wrapper only).
* ``vector`` (only with ``--apis vector``): ``--num-envs`` B instances in one batched env,
  ``gymnasium.make_vec("mapf_regions_env/MAPF-v0", num_envs=B, vectorization_mode="vector_entry_point",
  map_size=side)``; ``env.step(actions[i])`` with (B, M) int64 actions; agent-steps count B x M per
  step; sub-envs reset themselves (NEXT_STEP autoreset), counted in ``timed_resets``.

``--on-goal restart`` measures lifelong episodes: our envs get ``on_goal="restart"`` (an agent that
reaches its goal gets the next of its seeded stream, its heuristic maps with it) and POGEMA
``on_target="restart"``; both keep the full views (ours: the triad with the 4-channel heuristic).

If an episode ends (terminated or truncated) during warm-up or timing, the env is reset with the
same seed and stepping goes on; that reset's time is included, and the number of such resets in
the timed loop is recorded as ``timed_resets`` (summed over repeats). With random actions at the
Table I step limits (>= 256) no episode ends within 210 steps, so it is expected to be 0.

POGEMA is measured by running ``benchmarks/pogema_throughput.py`` under ``--pogema-python`` as a
subprocess (``--scales S --json TMP --repeats N --steps N --seed S``) right after our APIs at each
scale, so machine drift hits both similarly; pogema is never imported in this process. Each of our
rows gets ``x_pogema_native`` / ``x_pogema_pettingzoo``: its agent-steps/s over POGEMA's at the same
scale. Absolute numbers drift (~2x on shared machines); compare the ratios from one run.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
POGEMA_SCRIPT = os.path.join(HERE, "pogema_throughput.py")
DEFAULT_POGEMA_PYTHON = os.path.join(os.path.dirname(HERE), ".pogema-venv", "bin", "python")
DEFAULT_JSON = os.path.join("benchmarks", "results", "env_throughput.json")
GYM_ID = "mapf_regions_env/MAPF-v0"

APIS = ("pettingzoo", "joint", "gymnasium-make", "vector")
DEFAULT_APIS = ("pettingzoo", "joint", "gymnasium-make")
# The same scales, warm-up and memory reading as the POGEMA script (which imports nothing of ours).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine import cpu_model  # noqa: E402
from pogema_throughput import SCALES, WARMUP_STEPS, _peak_rss_mb  # noqa: E402


def measure_once(
    map_size: int, api: str, steps: int, seed: int, num_envs: int = 1, on_goal: str = "stay"
) -> dict:
    """Measure one scale with one of our APIs in the current process."""
    import numpy as np

    import mapf_regions_env as m

    if api in ("gymnasium-make", "vector"):
        import gymnasium

    t0 = time.perf_counter()
    if api == "pettingzoo":
        env = m.parallel_env(map_size=map_size, on_goal=on_goal)
    elif api == "joint":
        env = m.PrimitiveJointEnv(map_size=map_size, on_goal=on_goal)
    elif api == "vector":
        env = gymnasium.make_vec(
            GYM_ID,
            num_envs=num_envs,
            vectorization_mode="vector_entry_point",
            map_size=map_size,
            on_goal=on_goal,
        )
    else:
        env = gymnasium.make(GYM_ID, map_size=map_size, disable_env_checker=True, on_goal=on_goal)
    construct_s = time.perf_counter() - t0

    core = env.unwrapped.core if api == "gymnasium-make" else env.core
    batch = num_envs if api == "vector" else 1
    num_agents = core.num_agents
    max_episode_steps = core.config.max_episode_steps
    expected = SCALES[map_size]
    if (num_agents, max_episode_steps) != expected:
        raise RuntimeError(
            f"map_size={map_size}: env has (agents, max_episode_steps)="
            f"{(num_agents, max_episode_steps)}, Table I says {expected}"
        )
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 5, size=(WARMUP_STEPS + steps, num_agents))
    if api == "vector":
        actions = rng.integers(0, 5, size=(WARMUP_STEPS + steps, num_envs, num_agents))

    t0 = time.perf_counter()
    env.reset(seed=seed)
    reset_s = time.perf_counter() - t0

    resets = 0
    if api == "pettingzoo":
        names = list(env.possible_agents)

        def step(i: int) -> int:
            acts = dict(zip(names, actions[i].tolist(), strict=True))
            env.step(acts)
            if not env.agents:
                env.reset(seed=seed)
                return 1
            return 0

    elif api == "vector":

        def step(i: int) -> int:
            _, _, terminated, truncated, _ = env.step(actions[i])
            return int(np.count_nonzero(terminated | truncated))

    else:

        def step(i: int) -> int:
            _, _, terminated, truncated, _ = env.step(actions[i])
            if terminated or truncated:
                env.reset(seed=seed)
                return 1
            return 0

    for i in range(WARMUP_STEPS):
        step(i)
    t0 = time.perf_counter()
    for i in range(WARMUP_STEPS, WARMUP_STEPS + steps):
        resets += step(i)
    elapsed = time.perf_counter() - t0

    return {
        "system": f"mapf_regions_env-{m.__version__}",
        "api": api,
        "map_size": map_size,
        "num_agents": num_agents,
        "max_episode_steps": max_episode_steps,
        "construct_s": construct_s,
        "reset_s": reset_s,
        "num_envs": batch,
        "on_goal": on_goal,
        "agent_steps_per_s": batch * num_agents * steps / elapsed,
        "peak_rss_mb": _peak_rss_mb(),
        "timed_resets": resets,
    }


def run_in_subprocess(
    map_size: int, api: str, steps: int, seed: int, num_envs: int = 1, on_goal: str = "stay"
) -> dict:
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
        "--num-envs",
        str(num_envs),
        "--on-goal",
        on_goal,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(
            f"worker {map_size}/{api}/seed {seed} failed (rc {proc.returncode}):\n{proc.stderr}"
        )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def aggregate(runs: list[dict], steps: int) -> dict:
    row = {k: runs[0][k] for k in ("system", "api", "map_size", "num_agents", "max_episode_steps")}
    if runs[0].get("num_envs", 1) > 1:
        row["num_envs"] = runs[0]["num_envs"]
    for key in ("construct_s", "reset_s", "agent_steps_per_s", "peak_rss_mb"):
        row[key] = statistics.median(r[key] for r in runs)
    row["agent_steps_per_s_runs"] = [r["agent_steps_per_s"] for r in runs]
    row["timed_resets"] = sum(r["timed_resets"] for r in runs)
    row["repeats"] = len(runs)
    row["steps"] = steps
    return row


def run_pogema(
    python: str, map_size: int, repeats: int, steps: int, seed: int, on_goal: str = "stay"
) -> list[dict] | None:
    """Both POGEMA APIs at one scale via pogema_throughput.py; None (with a note) if it fails."""
    fd, tmp = tempfile.mkstemp(prefix=f"pogema_{map_size}_", suffix=".json")
    os.close(fd)
    cmd = [
        python,
        POGEMA_SCRIPT,
        "--scales",
        str(map_size),
        "--json",
        tmp,
        "--repeats",
        str(repeats),
        "--steps",
        str(steps),
        "--seed",
        str(seed),
        "--on-target",
        "restart" if on_goal == "restart" else "nothing",
    ]
    try:
        # stdout is its markdown table (we print our own); its stderr progress lines pass through.
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
        if proc.returncode != 0:
            print(f"note: POGEMA run at {map_size} failed (rc {proc.returncode})", file=sys.stderr)
            return None
        with open(tmp) as f:
            return json.load(f)
    finally:
        os.unlink(tmp)


def pogema_versions(python: str) -> dict | None:
    code = (
        "import json, platform, numpy, gymnasium, pogema; print(json.dumps({"
        "'python': platform.python_version(), 'numpy': numpy.__version__, "
        "'gymnasium': gymnasium.__version__, 'pogema': pogema.__version__}))"
    )
    proc = subprocess.run([python, "-c", code], capture_output=True, text=True)
    if proc.returncode != 0:
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def src_fingerprint() -> str | None:
    """sha256 over the package's sources as imported by the workers (to catch edits mid-run)."""
    import mapf_regions_env

    root = os.path.dirname(os.path.abspath(mapf_regions_env.__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            if name.endswith(".py"):
                path = os.path.join(dirpath, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    h.update(f.read())
    return h.hexdigest()


def git_state() -> dict:
    import mapf_regions_env

    where = os.path.dirname(os.path.abspath(mapf_regions_env.__file__))

    def git(*cmd: str) -> str | None:
        proc = subprocess.run(["git", "-C", where, *cmd], capture_output=True, text=True)
        return proc.stdout.strip() if proc.returncode == 0 else None

    status = git("status", "--porcelain")
    return {
        "commit": git("rev-parse", "HEAD"),
        "dirty": None if status is None else [line[3:] for line in status.splitlines()],
    }


def machine_facts(pogema_python: str | None) -> dict:
    from importlib.metadata import PackageNotFoundError, version

    import numpy as np

    import mapf_regions_env

    def dist_version(name: str) -> str | None:
        try:
            return version(name)
        except PackageNotFoundError:
            return None

    facts = {
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": dist_version("gymnasium"),
        "pettingzoo": dist_version("pettingzoo"),
        "mapf_regions_env": mapf_regions_env.__version__,
    }
    if pogema_python:
        facts["pogema_env"] = pogema_versions(pogema_python)
    return facts


def add_ratios(ours: list[dict], pogema: list[dict]) -> None:
    by_key = {(r["map_size"], r["api"]): r["agent_steps_per_s"] for r in pogema}
    for row in ours:
        for api in ("native", "pettingzoo"):
            ref = by_key.get((row["map_size"], api))
            row[f"x_pogema_{api}"] = row["agent_steps_per_s"] / ref if ref else None


def markdown_table(rows: list[dict]) -> str:
    lines = [
        "| scale | agents | API | reset s | agent-steps/s | peak RSS MB | x POGEMA native | x POGEMA PZ |",
        "|---:|---:|---|---:|---:|---:|---:|---:|",
    ]

    def ratio(v: float | None) -> str:
        return "—" if v is None else f"{v:.2f}"

    for r in rows:
        pogema = r["system"].startswith("pogema")
        api = f"POGEMA {r['api']}" if pogema else r["api"]
        if r.get("num_envs", 1) > 1:
            api += f" (B = {r['num_envs']})"
        lines.append(
            f"| {r['map_size']} | {r['num_agents']} | {api} | {r['reset_s']:.3f} "
            f"| {r['agent_steps_per_s']:,.0f} | {r['peak_rss_mb']:.0f} "
            f"| {ratio(r.get('x_pogema_native'))} | {ratio(r.get('x_pogema_pettingzoo'))} |"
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
    p.add_argument("--repeats", type=int, default=3, help="fresh processes per (scale, API)")
    p.add_argument(
        "--apis",
        default=",".join(DEFAULT_APIS),
        help=f"comma-separated subset of {','.join(APIS)} (default: {','.join(DEFAULT_APIS)})",
    )
    p.add_argument("--num-envs", type=int, default=64, help="instances of the `vector` API")
    p.add_argument(
        "--on-goal", choices=("stay", "restart"), default="stay", help="restart: lifelong episodes"
    )
    p.add_argument("--seed", type=int, default=0, help="base seed (repeat r uses seed+r)")
    p.add_argument(
        "--pogema-python",
        default=DEFAULT_POGEMA_PYTHON if os.path.exists(DEFAULT_POGEMA_PYTHON) else None,
        help=f"python of the POGEMA venv (default: {DEFAULT_POGEMA_PYTHON} if it exists)",
    )
    p.add_argument("--no-pogema", action="store_true", help="do not measure POGEMA")
    p.add_argument(
        "--src",
        default=None,
        help="import mapf_regions_env from this directory (e.g. a `git archive` export of a commit) "
        "instead of the installed package, so edits to the checkout during the run cannot leak in",
    )
    p.add_argument(
        "--commit",
        default=None,
        help="the commit that --src exports (a `git archive` has no git metadata); recorded in the JSON",
    )
    p.add_argument("--json", dest="json_path", default=DEFAULT_JSON, help="write results here")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--api", default="joint", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.scales = [int(s) for s in args.scales.split(",") if s]
    unknown = [s for s in args.scales if s not in SCALES]
    if unknown:
        p.error(f"unknown scales {unknown}; choose from {list(SCALES)}")
    args.apis = [a for a in args.apis.split(",") if a]
    if any(a not in APIS for a in args.apis):
        p.error(f"--apis must be a subset of {APIS}")
    if args.src is not None:
        args.src = os.path.abspath(args.src)
        if not os.path.isdir(os.path.join(args.src, "mapf_regions_env")):
            p.error(f"--src {args.src} has no mapf_regions_env package")
        # Workers inherit PYTHONPATH, which precedes the editable install's .pth entry.
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [args.src, os.environ.get("PYTHONPATH")]))
        sys.path.insert(0, args.src)
    if args.no_pogema:
        args.pogema_python = None
    elif args.pogema_python is None:
        print(f"note: {DEFAULT_POGEMA_PYTHON} not found; skipping POGEMA", file=sys.stderr)
    elif not os.path.exists(args.pogema_python):
        p.error(f"--pogema-python {args.pogema_python} does not exist")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.worker:
        row = measure_once(args.scales[0], args.api, args.steps, args.seed, args.num_envs, args.on_goal)
        print(json.dumps(row))
        return

    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    machine = machine_facts(args.pogema_python)
    machine["load_average_start"] = list(os.getloadavg())
    git = {"commit": args.commit, "dirty": []} if args.commit else git_state()
    source = {"git": git, "src_sha256_start": src_fingerprint()}
    rows: list[dict] = []
    for map_size in args.scales:
        ours = []
        for api in args.apis:
            runs = []
            for r in range(args.repeats):
                runs.append(
                    run_in_subprocess(map_size, api, args.steps, args.seed + r, args.num_envs, args.on_goal)
                )
                last = runs[-1]
                print(
                    f"{map_size}/{last['num_agents']} {api} repeat {r + 1}/{args.repeats}: "
                    f"{last['agent_steps_per_s']:,.0f} agent-steps/s, reset {last['reset_s']:.3f} s",
                    file=sys.stderr,
                    flush=True,
                )
            ours.append(aggregate(runs, args.steps))
        pogema = []
        if args.pogema_python:
            print(f"{map_size}: POGEMA (benchmarks/pogema_throughput.py)", file=sys.stderr, flush=True)
            pogema = (
                run_pogema(args.pogema_python, map_size, args.repeats, args.steps, args.seed, args.on_goal)
                or []
            )
        add_ratios(ours, pogema)
        rows.extend(ours)
        rows.extend(pogema)

    machine["load_average_end"] = list(os.getloadavg())
    source["src_sha256_end"] = src_fingerprint()
    source["src_changed_during_run"] = source["src_sha256_end"] != source["src_sha256_start"]
    if source["src_changed_during_run"]:
        print("WARNING: package sources changed during the run; rerun for clean numbers", file=sys.stderr)

    print(markdown_table(rows))
    if args.json_path:
        os.makedirs(os.path.dirname(os.path.abspath(args.json_path)), exist_ok=True)
        with open(args.json_path, "w") as f:
            json.dump({"date": date, "machine": machine, "source": source, "results": rows}, f, indent=2)
            f.write("\n")
        print(f"wrote {args.json_path}", file=sys.stderr)


if __name__ == "__main__":
    main()
