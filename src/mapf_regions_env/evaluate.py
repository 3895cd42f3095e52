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

`--suite dense` runs the field's dense benchmark protocol instead (`DENSE_SUITE`: random 20x20 and
maze 21x21 maps, a warehouse, city crops, 32 cases per row at two agent counts each) and summarises CSR,
ISR, AS/LB, MS/LB and CA per row beside the published figures. `lacam` is the complete reference
planner: it plans each case centrally and the plan is replayed through the env.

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
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .animation import EpisodeRecorder
from .config import ON_GOAL, EnvConfig
from .controllers import CongestionAwarePolicy, GreedyController, ShortestRoutePolicy
from .envs.options import OptionsJointEnv
from .goal_files import read_goal_file
from .instances import TABLE_I, Instance, family_instance, generate_instance
from .movingai import load_movingai, read_map, read_scen
from .planners import LaCAMController, PIBTController
from .simulator import LIFELONG_METRIC_NAMES, METRIC_NAMES

METRICS = METRIC_NAMES  # the CSV columns of every case's metrics


@dataclass
class Policy:
    """The two controllers a hierarchical policy needs, on stacked observations. The harness hands
    `meta` the options observation plus ``needs_subgoal`` (M,) bool: the env reads only those
    agents' directions, so a meta controller may leave the other entries at any valid value.
    `bind`, if given, receives each case's `Instance` before its episode (a centralised planner
    plans from it; a decentralised policy needs none)."""

    meta: Callable[[dict[str, np.ndarray]], np.ndarray]
    low_level: Callable[[dict[str, np.ndarray]], np.ndarray]
    bind: Callable[[Instance], None] | None = None


LACAM_TIME_LIMIT = 60.0  # seconds of planning per case for `--policy lacam` (`--time-limit`)


def lacam_policy(seed: int, time_limit: float = LACAM_TIME_LIMIT) -> Policy:
    """LaCAM plans the whole case centrally (`bind`), the env replays the plan move by move; the
    region route only fills the options level's decisions, which the plan does not read."""
    low = LaCAMController(seed=seed, time_limit=time_limit)
    return Policy(ShortestRoutePolicy(seed), low, bind=low.bind)


BUILTIN_POLICIES: dict[str, Callable[[int], Policy]] = {
    "greedy": lambda seed: Policy(ShortestRoutePolicy(seed), GreedyController(seed)),
    "congestion": lambda seed: Policy(CongestionAwarePolicy(seed), GreedyController(seed)),
    "pibt": lambda seed: Policy(ShortestRoutePolicy(seed), PIBTController(seed)),
    "lacam": lacam_policy,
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
    """One evaluation episode: a generated Table I-style instance (seed), an instance of a map family
    (`family`, seed), a MovingAI file pair, or a MovingAI map with a goal-sequence file (`goal_path`:
    a lifelong episode replaying its tasks). `scale` is the summary's group: `HxW/M` (map size and
    agents), `<family>-HxW/M` for a family, or `<map>/M` for a MovingAI benchmark map or a goal file."""

    scale: str
    map_size: tuple[int, int]
    num_agents: int
    max_episode_steps: int | None
    seed: int
    map_path: str | None = None
    scen_path: str | None = None
    family: str | None = None
    goal_path: str | None = None

    @property
    def name(self) -> str:
        path = self.scen_path or self.goal_path
        return Path(path).stem if path else f"seed{self.seed}"

    def instance(self) -> Instance:
        """The case's instance, drawn or read the same way every time."""
        if self.goal_path:
            obstacles = read_map(self.map_path)
            return read_goal_file(self.goal_path, obstacles).instance(obstacles, name=self.name)
        if self.scen_path:
            return load_movingai(self.map_path, self.scen_path, num_agents=self.num_agents)
        if self.family:
            return family_instance(self.family, self.map_size, self.num_agents, seed=self.seed)
        return generate_instance(self.map_size, self.num_agents, seed=self.seed)


@dataclass(frozen=True)
class SuiteRow:
    """One row of a benchmark suite: a map family at one size and agent count, and its step limit."""

    family: str
    map_size: tuple[int, int]
    num_agents: int
    max_episode_steps: int

    @property
    def scale(self) -> str:
        h, w = self.map_size
        return f"{self.family}-{h}x{w}/{self.num_agents}"


# POGEMA's benchmark protocol (the sets MAPF-GPT, MAPF-GPT-DDG, SCRIMP and DCC publish on): the two
# largest agent counts of each set, 128 steps (256 on the city crops), agents stay on their goals.
# Mazes are 21x21: the maze lattice needs odd sides (POGEMA's generator also makes 21 of a 20).
DENSE_SUITE = (
    SuiteRow("random", (20, 20), 32, 128),
    SuiteRow("random", (20, 20), 64, 128),
    SuiteRow("maze", (21, 21), 32, 128),
    SuiteRow("maze", (21, 21), 64, 128),
    SuiteRow("warehouse", (33, 46), 128, 128),
    SuiteRow("warehouse", (33, 46), 192, 128),
    SuiteRow("city", (64, 64), 128, 256),
    SuiteRow("city", (64, 64), 256, 256),
)
SUITES: dict[str, tuple[SuiteRow, ...]] = {"dense": DENSE_SUITE}
SUITE_CASES = 32  # cases per suite row, as published


def suite_cases(
    name: str, cases: int = SUITE_CASES, seed: int = 0, families: Sequence[str] | None = None
) -> list[Case]:
    """`cases` per row of the suite `name`, case k of every row seeded `seed` + k; with `families`,
    only the rows of those map families (a CSR over 32 cases is noisy: this lets one family run many)."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}: use one of {sorted(SUITES)}")
    if isinstance(cases, bool) or not isinstance(cases, int) or cases < 1:
        raise ValueError(f"cases must be a positive int, got {cases!r}")
    known = sorted({row.family for row in SUITES[name]})
    for family in families or ():
        if family not in known:
            raise ValueError(f"families: suite {name!r} has no family {family!r} (it has {known})")
    return [
        Case(row.scale, row.map_size, row.num_agents, row.max_episode_steps, seed + k, family=row.family)
        for row in SUITES[name]
        if not families or row.family in families
        for k in range(cases)
    ]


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


def goal_file_case(map_path: str | Path, goal_path: str | Path, seed: int) -> Case:
    """The lifelong case of a goal-sequence file on its MovingAI map (checked against each other now:
    a bad file fails before any episode runs)."""
    for flag, path in (("--map", map_path), ("--goal-file", goal_path)):
        if not Path(path).is_file():
            raise ValueError(f"{flag} {str(path)!r} is not a file")
    obstacles = read_map(map_path)
    m = read_goal_file(goal_path, obstacles).num_agents
    h, w = obstacles.shape
    return Case(f"{Path(map_path).stem}/{m}", (h, w), m, None, seed, str(map_path), goal_path=str(goal_path))


def run_case(
    case: Case, policy_spec: PolicySpec, env_options: dict[str, Any], record: Path | None = None
) -> dict[str, Any]:
    """Run one episode; returns its CSV row."""
    start = time.perf_counter()
    instance = case.instance()
    options = dict(env_options)
    if options.get("region_size") == WHOLE_MAP:
        options["region_size"] = instance.shape
    if case.max_episode_steps is not None:
        options.setdefault("max_episode_steps", case.max_episode_steps)
    if case.goal_path:  # its tasks, one after another
        options.update(on_goal="restart", goal_sequences=case.goal_path)
    policy = load_policy(policy_spec)(seed=case.seed)
    bind = getattr(policy, "bind", None)
    if bind is not None:
        bind(instance)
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
    row["family"] = case.family or ("movingai" if case.scen_path else "table_i")
    row.update(map_height=instance.shape[0], map_width=instance.shape[1], num_agents=case.num_agents)
    row.update({k: metrics[k] for k in METRICS})
    if options.get("on_goal") == "restart":  # lifelong: goals reached and throughput too
        row.update({k: metrics[k] for k in LIFELONG_METRIC_NAMES})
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


def _scale_groups(
    rows: Sequence[dict[str, Any]],
) -> Iterator[tuple[str, list[dict[str, Any]], Callable[[str], float]]]:
    """(scale, its rows, the mean of a column over them) per scale, in the order scales first come."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(row["scale"], []).append(row)
    for scale, group in groups.items():
        yield scale, group, lambda key, g=group: float(np.nanmean([float(r[key]) for r in g]))


def summary_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """One row of means per scale (the cases' group: map size and agents, or a benchmark map's name
    and agents), with the paper's Table II rows beside a size group of the same map size and agents."""
    paper = paper_table()
    out = [
        "| scale | model | cases | SR | AS | MS | CA | CO | AS/LB | MS/LB | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scale, group, mean in _scale_groups(rows):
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


def published_dense() -> dict[tuple[str, int], dict[str, str]]:
    """The published CSR per (family, agents) of POGEMA's benchmark sets, method -> figure (shipped)."""
    text = resources.files("mapf_regions_env").joinpath("data/published_dense.csv").read_text()
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    out: dict[tuple[str, int], dict[str, str]] = {}
    for r in csv.DictReader(io.StringIO("\n".join(lines))):
        out.setdefault((r["set"], int(r["agents"])), {})[r["method"]] = r["CSR"]
    return out


PUBLISHED_METHODS = ("LaCAM", "MAPF-GPT-DDG-2M", "MAPF-GPT-85M", "SCRIMP", "DCC")


def soc_ratios(rows: Sequence[dict[str, Any]], reference: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Per scale, the mean ratio of sum of costs (AS x M) to `reference`'s (another run's rows, e.g.
    LaCAM's) over the cases both solved, matched by scale and seed; NaN where none is common."""
    ref = {(r["scale"], int(r["seed"])): r for r in reference if float(r["success"]) == 1.0}
    ratios: dict[str, list[float]] = {}
    for r in rows:
        other = ref.get((r["scale"], int(r["seed"])))
        ratios.setdefault(r["scale"], [])
        if other is not None and float(r["success"]) == 1.0 and float(other["average_steps"]) > 0:
            ratios[r["scale"]].append(float(r["average_steps"]) / float(other["average_steps"]))
    return {scale: float(np.mean(v)) if v else float("nan") for scale, v in ratios.items()}


def lifelong_summary_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """One row of means per scale for lifelong episodes (``--on-goal restart``): throughput (goals
    per step), per agent, goals per agent, CA, CO and the steps run."""
    out = [
        "| scale | model | cases | steps | throughput | per agent | goals/agent | CA | CO | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scale, group, mean in _scale_groups(rows):
        out.append(
            f"| {scale} | {group[0]['policy']} | {len(group)} | {mean('steps'):.0f} | "
            f"{mean('throughput'):.3f} | {mean('throughput_per_agent'):.4f} | "
            f"{mean('goals_per_agent'):.2f} | {mean('collisions_agents'):.1f} | "
            f"{mean('collisions_obstacles'):.1f} | {mean('wall_s'):.1f} |"
        )
    return "\n".join(out) + "\n"


def suite_summary_markdown(
    rows: Sequence[dict[str, Any]], reference: Sequence[dict[str, Any]] | None = None
) -> str:
    """One row of means per suite row in the field's terms: CSR (all agents on goal at the end), ISR
    (share of agents on goal), AS/LB, MS/LB, CA, CO, beside the published CSR of the same set; with
    `reference` rows (another run on the same cases), the sum-of-costs ratio to them (`soc_ratios`)."""
    published = published_dense()
    names = " / ".join(PUBLISHED_METHODS)
    ratio = soc_ratios(rows, reference) if reference is not None else None
    soc = " SoC / ref |" if ratio is not None else ""
    head = "| row | model | cases | CSR | ISR | AS/LB | MS/LB | CA | CO | wall s |"
    out = [
        f"{head}{soc} published CSR ({names}) |",
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if ratio is not None else "") + "---|",
    ]
    for scale, group, mean in _scale_groups(rows):
        figures = published.get((group[0]["family"], int(group[0]["num_agents"])), {})
        cited = " / ".join(figures.get(m, "-") for m in PUBLISHED_METHODS) if figures else ""
        out.append(
            f"| {scale} | {group[0]['policy']} | {len(group)} | {mean('success'):.2f} | "
            f"{mean('agents_on_goal'):.2f} | {mean('average_steps_ratio'):.2f} | "
            f"{mean('makespan_ratio'):.2f} | {mean('collisions_agents'):.1f} | "
            f"{mean('collisions_obstacles'):.1f} | {mean('wall_s'):.2f} |"
            + (f" {ratio[scale]:.2f} |" if ratio is not None else "")
            + f" {cited} |"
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
        "--cases",
        type=_int_list,
        help=f"cases per scale (one count or one per scale; default 20) or per --suite row ({SUITE_CASES})",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the first case; case k uses seed + k")
    parser.add_argument(
        "--instances", type=Path, help="a folder of MovingAI .map/.scen files instead of Table I"
    )
    parser.add_argument(
        "--suite",
        choices=sorted(SUITES),
        help=f"a named benchmark suite instead of Table I ({SUITE_CASES} cases per row unless --cases)",
    )
    parser.add_argument(
        "--families",
        type=lambda text: [x for x in text.split(",") if x],
        help="with --suite: only the rows of these comma-separated map families (e.g. maze,random)",
    )
    parser.add_argument(
        "--reference",
        type=Path,
        help="with --suite: another run's results.csv on the same cases (e.g. LaCAM's); the summary "
        "adds the sum-of-costs ratio to it over the cases both solved",
    )
    parser.add_argument(
        "--time-limit",
        type=float,
        default=LACAM_TIME_LIMIT,
        help="seconds of planning per case for --policy lacam",
    )
    parser.add_argument(
        "--goal-file",
        type=Path,
        help="a goal-sequence file (docs/env.md) on the MovingAI --map: one lifelong case of its tasks",
    )
    parser.add_argument("--map", type=Path, help="the MovingAI .map of --goal-file")
    parser.add_argument("--map-size", type=int, help="a custom square scale (with --num-agents)")
    parser.add_argument("--num-agents", type=int, help="agents for --map-size, or the first k of each .scen")
    parser.add_argument("--max-episode-steps", type=int)
    parser.add_argument(
        "--on-goal",
        choices=ON_GOAL,
        default="stay",
        help="restart: lifelong episodes (a new goal on arrival, run to --max-episode-steps); the rows "
        "add goals reached and throughput, the summary is the throughput table",
    )
    parser.add_argument(
        "--region-size",
        type=_region_size,
        default=EnvConfig.region_size,
        help=f"region side (an int >= 1), or {WHOLE_MAP!r}: the whole map is one region (flat)",
    )
    parser.add_argument("--fov", type=int, default=EnvConfig.fov)
    parser.add_argument(
        "--leave-part-farther",
        action="store_true",
        help="heuristic channels point back into the agent's part from just outside it (docs/env.md)",
    )
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--record", type=int, default=0, help="record the first N cases as animations")
    parser.add_argument("--record-format", choices=["gif", "mp4"], default="gif")
    parser.add_argument("--out", type=Path, default=Path("runs/evaluate"))
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    try:
        load_policy(args.policy)
        if not args.time_limit > 0:
            raise ValueError(f"--time-limit must be > 0, got {args.time_limit}")
        given = {"--suite": args.suite, "--instances": args.instances, "--goal-file": args.goal_file}
        sources = [flag for flag, value in given.items() if value is not None]
        if len(sources) > 1:
            raise ValueError(f"give one of {', '.join(sources)}, not several")
        if (args.goal_file is None) != (args.map is None):
            raise ValueError("--goal-file and --map go together")
        if args.families is not None and args.suite is None:
            raise ValueError("--families goes with --suite")
        reference = None
        if args.reference is not None:
            if args.suite is None:
                raise ValueError("--reference goes with --suite")
            if not args.reference.is_file():
                raise ValueError(f"--reference {str(args.reference)!r} is not a file")
            with open(args.reference, newline="") as f:
                reference = list(csv.DictReader(f))
        if args.suite is not None:
            count = args.cases[0] if args.cases else SUITE_CASES
            cases = suite_cases(args.suite, count, args.seed, args.families)
        elif args.instances is not None:
            cases = movingai_cases(args.instances, args.num_agents, args.seed)
        elif args.goal_file is not None:
            cases = [goal_file_case(args.map, args.goal_file, args.seed)]
        else:
            custom = None
            if args.map_size is not None:
                if args.num_agents is None:
                    raise ValueError("--map-size needs --num-agents")
                custom = (args.map_size, args.num_agents, args.max_episode_steps)
                scales = [args.map_size]
            else:
                scales = args.scales
            given = args.cases or [20]
            counts = given[0] if len(given) == 1 else given
            cases = table_i_cases(scales, counts, args.seed, custom)
    except ValueError as err:
        parser.error(str(err))
    options: dict[str, Any] = {"region_size": args.region_size, "fov": args.fov}
    if args.leave_part_farther:
        options["leave_part_farther"] = True
    if args.max_episode_steps is not None:
        options["max_episode_steps"] = args.max_episode_steps
    if args.on_goal != "stay":
        options["on_goal"] = args.on_goal
    policy: PolicySpec = args.policy
    if args.policy == "lacam" and args.time_limit != LACAM_TIME_LIMIT:
        policy = partial(lacam_policy, time_limit=args.time_limit)
        policy.name = "lacam"  # type: ignore[attr-defined]
    rows = evaluate(
        cases,
        policy,
        options,
        workers=args.workers,
        record=args.record,
        record_dir=args.out / "recordings",
        record_format=args.record_format,
        progress=not args.no_progress,
    )
    write_csv(rows, args.out / "results.csv")
    if args.on_goal == "restart" or args.goal_file is not None:
        table = lifelong_summary_markdown(rows)
    else:
        table = suite_summary_markdown(rows, reference) if args.suite else summary_markdown(rows)
    (args.out / "summary.md").write_text(table)
    print(table)
    print(f"rows: {args.out / 'results.csv'}", file=sys.stderr)
    return rows


if __name__ == "__main__":
    main()
