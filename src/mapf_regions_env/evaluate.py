"""`python -m mapf_regions_env.evaluate`: run a policy on the paper's Table I scales or on MovingAI
files, write one CSV row per case and a markdown summary beside the paper's Table II.

A policy is a meta controller (options-level observations -> region directions) plus a low-level
controller (primitive observations -> moves), both on stacked (M, ...) arrays. Built-in names:
`greedy` (shortest region route + greedy moves), `congestion` (congestion-aware route + greedy
moves) and `pibt` (shortest region route + PIBT moves); `--region-size map` makes each case's whole
map one region ("flat": no region subgoals). Any `module:callable` works too: `callable(seed=...)`
must return an object with `meta` and `low_level` callables (see `Policy`). From Python, `evaluate`
also takes such a factory object itself (picklable for `workers` > 1, e.g.
`functools.partial(load, path)`); its `name` attribute, if any, fills the CSV's `policy` column.

Every case is seeded on its own (`--seed` + case index), so 1 or N `--workers` give the same rows.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import io
import re
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .animation import EpisodeRecorder
from .config import EnvConfig
from .controllers import CongestionAwarePolicy, GreedyController, ShortestRoutePolicy
from .envs.options import OptionsJointEnv
from .instances import TABLE_I, generate_instance
from .movingai import load_movingai, read_scen
from .planners import PIBTController
from .simulator import METRIC_NAMES

METRICS = METRIC_NAMES  # the CSV columns of every case's metrics


@dataclass
class Policy:
    """The two controllers a hierarchical policy needs, on stacked observations. The harness hands
    `meta` the options observation plus ``needs_subgoal`` (M,) bool: the env reads only those
    agents' directions, so a meta controller may leave the other entries at any valid value."""

    meta: Callable[[dict[str, np.ndarray]], np.ndarray]
    low_level: Callable[[dict[str, np.ndarray]], np.ndarray]


BUILTIN_POLICIES: dict[str, Callable[[int], Policy]] = {
    "greedy": lambda seed: Policy(ShortestRoutePolicy(seed), GreedyController(seed)),
    "congestion": lambda seed: Policy(CongestionAwarePolicy(seed), GreedyController(seed)),
    "pibt": lambda seed: Policy(ShortestRoutePolicy(seed), PIBTController(seed)),
}

WHOLE_MAP = "map"  # env_options["region_size"] = WHOLE_MAP: each case's map is one region (flat)


PolicySpec = str | Callable[..., Any]


def policy_name(spec: PolicySpec) -> str:
    """The CSV's `policy` value: the spec string, or a factory's `name` / function name."""
    if isinstance(spec, str):
        return spec
    name = getattr(spec, "name", None)
    if isinstance(name, str) and name:
        return name
    func = getattr(spec, "func", spec)  # functools.partial
    return getattr(func, "__name__", type(spec).__name__)


def load_policy(spec: PolicySpec) -> Callable[[int], Any]:
    """A policy factory from a built-in name, `module:callable`, or a factory given as is (any
    callable `factory(seed=...)`); ValueError if none of these works."""
    if callable(spec):
        return spec
    if not isinstance(spec, str):
        raise ValueError(f"a policy must be a name, 'module:callable' or a callable factory, got {spec!r}")
    if spec in BUILTIN_POLICIES:
        return BUILTIN_POLICIES[spec]
    if ":" not in spec:
        raise ValueError(
            f"unknown policy {spec!r}: use one of {sorted(BUILTIN_POLICIES)} or 'module:callable'"
        )
    module_name, _, attr = spec.partition(":")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"cannot load policy {spec!r}: {err}") from None
    if not callable(factory):
        raise ValueError(f"policy {spec!r} is not callable")
    return factory


# MovingAI benchmark scenarios are named `<map>-random-<k>.scen` / `<map>-even-<k>.scen`
BENCHMARK_SCEN = re.compile(r"^(?P<map>.+)-(?:random|even)-\d+$")


@dataclass(frozen=True)
class Case:
    """One evaluation episode: a generated Table I-style instance (seed) or a MovingAI file pair.
    `scale` is the summary's group: `HxW/M` (map size and agents), or `<map>/M` for a MovingAI
    benchmark map."""

    scale: str
    map_size: tuple[int, int]
    num_agents: int
    max_episode_steps: int | None
    seed: int
    map_path: str | None = None
    scen_path: str | None = None

    @property
    def name(self) -> str:
        return Path(self.scen_path).stem if self.scen_path else f"seed{self.seed}"


def table_i_cases(
    scales: Sequence[int],
    cases: Sequence[int] | int,
    seed: int,
    custom: tuple[int, int, int | None] | None = None,
) -> list[Case]:
    """`cases` per scale (an int, or one count per scale), seeds `seed`, `seed` + 1, ...; a scale not
    in Table I needs `custom` = (map_size, num_agents, max_episode_steps or None)."""
    counts = [cases] * len(scales) if isinstance(cases, int) else list(cases)
    if len(counts) != len(scales):
        raise ValueError(f"--cases gives {len(counts)} counts for {len(scales)} scales")
    out = []
    for side, count in zip(scales, counts):
        if side in TABLE_I and custom is None:
            agents, _, steps = TABLE_I[side]
        elif custom is not None and custom[0] == side:
            agents, steps = custom[1], custom[2]
        else:
            raise ValueError(
                f"scale {side} is not in Table I ({sorted(TABLE_I)}); give --map-size {side} and --num-agents"
            )
        out += [Case(f"{side}x{side}/{agents}", (side, side), agents, steps, seed + k) for k in range(count)]
    return out


def movingai_cases(folder: str | Path, num_agents: int | None, seed: int) -> list[Case]:
    """One case per `.scen` in `folder`, with the map its scenario names (which must be there too),
    grouped by map size and agent count, or by map name and agent count for a benchmark scenario."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"--instances {str(folder)!r} is not a folder")
    scens = sorted(folder.glob("*.scen"))
    if not scens:
        raise ValueError(f"--instances {str(folder)!r} holds no .scen files")
    out = []
    for scen in scens:
        entries = read_scen(scen)
        map_path = folder / Path(entries.map_names[0]).name
        if not map_path.exists():
            raise ValueError(f"{scen.name} names the map {entries.map_names[0]!r}, which is not in {folder}")
        k = len(entries) if num_agents is None else num_agents
        h, w = int(entries.heights[0]), int(entries.widths[0])
        bench = BENCHMARK_SCEN.match(scen.stem)
        group = map_path.stem if bench and bench["map"] == map_path.stem else f"{h}x{w}"
        out.append(Case(f"{group}/{k}", (h, w), k, None, seed, str(map_path), str(scen)))
    return out


def run_case(
    case: Case, policy_spec: PolicySpec, env_options: dict[str, Any], record: Path | None = None
) -> dict[str, Any]:
    """Run one episode; returns its CSV row."""
    start = time.perf_counter()
    if case.scen_path:
        instance = load_movingai(case.map_path, case.scen_path, num_agents=case.num_agents)
    else:
        instance = generate_instance(case.map_size, case.num_agents, seed=case.seed)
    options = dict(env_options)
    if options.get("region_size") == WHOLE_MAP:
        options["region_size"] = case.map_size
    if case.max_episode_steps is not None:
        options.setdefault("max_episode_steps", case.max_episode_steps)
    policy = load_policy(policy_spec)(seed=case.seed)
    env = OptionsJointEnv(instance=instance, low_level=policy.low_level, **options)
    obs, info = env.reset(seed=case.seed)
    recorder = None
    if record is not None:
        limit = env.core.config.max_episode_steps
        recorder = EpisodeRecorder(every=max(1, limit // 300))
        env.options.on_primitive_step = recorder
        recorder(env.core)
    done = False
    while not done:
        # only the deciding agents' directions are used: a meta controller may skip the others
        obs, _, terminated, truncated, info = env.step(
            np.asarray(policy.meta({**obs, "needs_subgoal": info["needs_subgoal"]}))
        )
        done = terminated or truncated
    metrics = env.metrics()
    if recorder is not None:
        recorder.save(record)
    row = {"policy": policy_name(policy_spec), "scale": case.scale, "case": case.name, "seed": case.seed}
    row.update(map_height=case.map_size[0], map_width=case.map_size[1], num_agents=case.num_agents)
    row.update({k: metrics[k] for k in METRICS})
    row["wall_s"] = round(time.perf_counter() - start, 4)
    return row


def _run_indexed(
    args: tuple[int, Case, PolicySpec, dict[str, Any], Path | None],
) -> tuple[int, dict[str, Any]]:
    index, case, policy, options, record = args
    return index, run_case(case, policy, options, record)


def evaluate(
    cases: Sequence[Case],
    policy: PolicySpec,
    env_options: dict[str, Any] | None = None,
    workers: int = 1,
    record: int = 0,
    record_dir: Path | None = None,
    record_format: str = "gif",
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Rows for every case, in case order, whatever the number of workers. `policy` is a name,
    `module:callable` or a factory callable (picklable when `workers` > 1)."""
    load_policy(policy)  # fail before any work
    env_options = env_options or {}
    jobs = []
    for i, case in enumerate(cases):
        path = None
        if i < record:
            path = (record_dir or Path(".")) / f"{case.scale.replace('/', '_')}_{case.name}.{record_format}"
        jobs.append((i, case, policy, env_options, path))
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc=f"evaluate {policy_name(policy)}", disable=not progress, unit="case")
    if workers <= 1:
        for job in jobs:
            i, row = _run_indexed(job)
            rows[i] = row
            bar.set_postfix(scale=row["scale"], SR=row["success"])
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for i, row in pool.map(_run_indexed, jobs):
                rows[i] = row
                bar.set_postfix(scale=row["scale"], SR=row["success"])
                bar.update()
    bar.close()
    return rows  # type: ignore[return-value]


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def paper_table() -> list[dict[str, str]]:
    """The paper's Table II rows (shipped with the package)."""
    text = resources.files("mapf_regions_env").joinpath("data/paper_table2.csv").read_text()
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    return list(csv.DictReader(io.StringIO("\n".join(lines))))


def summary_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """One row of means per scale (the cases' group: map size and agents, or a benchmark map's name
    and agents), with the paper's Table II rows beside a size group of the same map size and agents."""
    paper = paper_table()
    out = [
        "| scale | model | cases | SR | AS | MS | CA | CO | AS/LB | MS/LB | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(row["scale"], []).append(row)
    for scale, group in groups.items():

        def mean(key: str, g=group) -> float:
            return float(np.nanmean([float(r[key]) for r in g]))

        out.append(
            f"| {scale} | {group[0]['policy']} (ours) | {len(group)} | {mean('success'):.2f} | "
            f"{mean('average_steps'):.2f} | {mean('makespan'):.2f} | {mean('collisions_agents'):.2f} | "
            f"{mean('collisions_obstacles'):.2f} | {mean('average_steps_ratio'):.2f} | "
            f"{mean('makespan_ratio'):.2f} | {mean('wall_s'):.1f} |"
        )
        h, w, m = int(group[0]["map_height"]), int(group[0]["map_width"]), int(group[0]["num_agents"])
        for p in paper:
            if scale == f"{h}x{w}/{m}" and h == w and int(p["map_size"]) == h and int(p["n_agents"]) == m:
                out.append(
                    f"| {scale} | {p['model']} (paper) | 100 | {p['SR']} | {p['AS']} | {p['MS']} | "
                    f"{p['CA']} | {p['CO']} | | | |"
                )
    return "\n".join(out) + "\n"


def _int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _region_size(text: str) -> int | str:
    if text == WHOLE_MAP:
        return WHOLE_MAP
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an int >= 1 or {WHOLE_MAP!r}, got {text!r}")
    return value


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(
        prog="python -m mapf_regions_env.evaluate", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--policy", default="greedy", help=f"{sorted(BUILTIN_POLICIES)} or module:callable")
    parser.add_argument(
        "--scales", type=_int_list, default=[40, 80, 160, 240, 320, 400], help="Table I map sides"
    )
    parser.add_argument(
        "--cases", type=_int_list, default=[20], help="cases per scale (one value or one per scale)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the first case; case k uses seed + k")
    parser.add_argument(
        "--instances", type=Path, help="a folder of MovingAI .map/.scen files instead of Table I"
    )
    parser.add_argument("--map-size", type=int, help="a custom square scale (with --num-agents)")
    parser.add_argument("--num-agents", type=int, help="agents for --map-size, or the first k of each .scen")
    parser.add_argument("--max-episode-steps", type=int)
    parser.add_argument(
        "--region-size",
        type=_region_size,
        default=EnvConfig.region_size,
        help=f"region side (an int >= 1), or {WHOLE_MAP!r}: the whole map is one region (flat)",
    )
    parser.add_argument("--fov", type=int, default=EnvConfig.fov)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--record", type=int, default=0, help="record the first N cases as animations")
    parser.add_argument("--record-format", choices=["gif", "mp4"], default="gif")
    parser.add_argument("--out", type=Path, default=Path("runs/evaluate"))
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    try:
        load_policy(args.policy)
        if args.instances is not None:
            cases = movingai_cases(args.instances, args.num_agents, args.seed)
        else:
            custom = None
            if args.map_size is not None:
                if args.num_agents is None:
                    raise ValueError("--map-size needs --num-agents")
                custom = (args.map_size, args.num_agents, args.max_episode_steps)
                scales = [args.map_size]
            else:
                scales = args.scales
            counts = args.cases[0] if len(args.cases) == 1 else args.cases
            cases = table_i_cases(scales, counts, args.seed, custom)
    except ValueError as err:
        parser.error(str(err))
    options: dict[str, Any] = {"region_size": args.region_size, "fov": args.fov}
    if args.max_episode_steps is not None:
        options["max_episode_steps"] = args.max_episode_steps
    rows = evaluate(
        cases,
        args.policy,
        options,
        workers=args.workers,
        record=args.record,
        record_dir=args.out / "recordings",
        record_format=args.record_format,
        progress=not args.no_progress,
    )
    write_csv(rows, args.out / "results.csv")
    table = summary_markdown(rows)
    (args.out / "summary.md").write_text(table)
    print(table)
    print(f"rows: {args.out / 'results.csv'}", file=sys.stderr)
    return rows


if __name__ == "__main__":
    main()
