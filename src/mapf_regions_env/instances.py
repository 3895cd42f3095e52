"""MAPF instances: the static map plus each agent's start and goal, with validation and generation.

`generate_instance` follows the paper's Table I recipe: an exact obstacle count, unique starts,
unique goals, and every goal in the same connected component as its start (so it is reachable).
`family_instance` draws the same way on the benchmark map families of `maps` (`FAMILIES`).
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from . import maps
from .maps import as_shape

# The paper's Table I: map side -> (agents, obstacles, max episode length). Robot density 0.005,
# obstacle density 0.2.
TABLE_I: dict[int, tuple[int, int, int]] = {
    40: (8, 320, 256),
    80: (32, 1280, 512),
    160: (128, 5120, 1024),
    240: (288, 11520, 1536),
    320: (512, 20480, 2048),
    400: (800, 32000, 2560),
}

_FOUR_CONNECTED = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)


def connected_components(obstacles: np.ndarray) -> np.ndarray:
    """Label the 4-connected components of free cells (0 on obstacles, 1..K on free cells)."""
    labels, _ = ndimage.label(~obstacles, structure=_FOUR_CONNECTED)
    return labels


@dataclass(frozen=True, eq=False)
class Instance:
    """A MAPF instance: `obstacles` (H, W) bool with True = blocked, `starts`/`goals` (M, 2) (row, col)."""

    obstacles: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    name: str = ""
    components: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        obstacles = np.asarray(self.obstacles)
        if obstacles.ndim != 2 or min(obstacles.shape, default=0) < 1:
            raise ValueError(f"obstacles must be a non-empty 2-D array, got shape {obstacles.shape}")
        if obstacles.dtype != bool:
            if not np.isin(obstacles, (0, 1)).all():
                raise ValueError("obstacles must be boolean (True = blocked) or 0/1")
            obstacles = obstacles.astype(bool)
        obstacles = np.ascontiguousarray(obstacles)
        obstacles.setflags(write=False)
        object.__setattr__(self, "obstacles", obstacles)
        for name in ("starts", "goals"):
            object.__setattr__(self, name, self._check_cells(name, getattr(self, name)))
        if len(self.starts) != len(self.goals):
            raise ValueError(
                f"starts and goals must have the same length, got {len(self.starts)} and {len(self.goals)}"
            )
        if len(self.starts) < 1:
            raise ValueError("starts must hold at least one agent")
        labels = connected_components(obstacles)
        labels.setflags(write=False)
        object.__setattr__(self, "components", labels)
        s_lab = labels[self.starts[:, 0], self.starts[:, 1]]
        g_lab = labels[self.goals[:, 0], self.goals[:, 1]]
        bad = np.flatnonzero(s_lab != g_lab)
        if bad.size:
            i = int(bad[0])
            goal, start = tuple(self.goals[i].tolist()), tuple(self.starts[i].tolist())
            raise ValueError(f"goals[{i}] = {goal} is unreachable from starts[{i}] = {start}")

    def _check_cells(self, name: str, cells: np.ndarray) -> np.ndarray:
        """Check an (M, 2) array of cells: integer, on the map, free, unique."""
        arr = np.asarray(cells)
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"{name} must have shape (M, 2), got {arr.shape}")
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.array_equal(arr, np.round(arr)):
                raise ValueError(f"{name} must hold integer (row, col) cells")
        arr = arr.astype(np.int64)
        h, w = self.obstacles.shape
        off = np.flatnonzero((arr[:, 0] < 0) | (arr[:, 0] >= h) | (arr[:, 1] < 0) | (arr[:, 1] >= w))
        if off.size:
            i = int(off[0])
            raise ValueError(f"{name}[{i}] = {tuple(arr[i].tolist())} is off the {h}x{w} map")
        blocked = np.flatnonzero(self.obstacles[arr[:, 0], arr[:, 1]])
        if blocked.size:
            i = int(blocked[0])
            raise ValueError(f"{name}[{i}] = {tuple(arr[i].tolist())} is on an obstacle")
        flat = arr[:, 0] * w + arr[:, 1]
        uniq, first, counts = np.unique(flat, return_index=True, return_counts=True)
        if (counts > 1).any():
            cell = int(uniq[counts > 1][0])
            agents = np.flatnonzero(flat == cell)[:2].tolist()
            raise ValueError(f"duplicate {name}: agents {agents} share cell {(cell // w, cell % w)}")
        arr.setflags(write=False)
        return arr

    @property
    def shape(self) -> tuple[int, int]:
        return self.obstacles.shape

    @property
    def num_agents(self) -> int:
        return len(self.starts)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Instance):
            return NotImplemented
        return (
            np.array_equal(self.obstacles, other.obstacles)
            and np.array_equal(self.starts, other.starts)
            and np.array_equal(self.goals, other.goals)
        )

    __hash__ = None  # type: ignore[assignment]


def generate_instance(
    map_size: int | tuple[int, int] = 40,
    num_agents: int | None = None,
    obstacle_density: float = 0.2,
    seed: int | np.random.Generator | None = None,
) -> Instance:
    """Draw a random instance by the paper's Table I recipe.

    Exactly round(density * H * W) obstacles at uniformly random cells, unique uniformly random free
    starts, and unique goals drawn in each start's connected component. `num_agents` defaults to the
    paper's robot density 0.005 (at least one agent).
    """
    h, w = as_shape(map_size, "map_size")
    if not (isinstance(obstacle_density, (int, float, np.floating)) and 0.0 <= obstacle_density < 1.0):
        raise ValueError(f"obstacle_density must be in [0, 1), got {obstacle_density!r}")
    if num_agents is None:
        num_agents = max(1, round(0.005 * h * w))
    if isinstance(num_agents, bool) or not isinstance(num_agents, (int, np.integer)) or num_agents < 1:
        raise ValueError(f"num_agents must be a positive int, got {num_agents!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    n_cells = h * w
    n_obstacles = int(round(obstacle_density * n_cells))
    n_free = n_cells - n_obstacles
    if num_agents > n_free:
        raise ValueError(
            f"num_agents = {num_agents} exceeds the {n_free} free cells of a {h}x{w} map "
            f"at obstacle_density {obstacle_density}"
        )
    obstacles = np.zeros(n_cells, dtype=bool)
    obstacles[rng.choice(n_cells, size=n_obstacles, replace=False)] = True
    obstacles = obstacles.reshape(h, w)

    labels = connected_components(obstacles).ravel()
    free = np.flatnonzero(labels)
    starts = rng.choice(free, size=num_agents, replace=False)
    goals = _goals_in_components(labels, starts, free, rng, w)
    return Instance(
        obstacles=obstacles,
        starts=np.stack(np.divmod(starts, w), axis=1),
        goals=np.stack(np.divmod(goals, w), axis=1),
        name=f"random-{h}x{w}-{num_agents}",
    )


def _goals_in_components(
    labels: np.ndarray, starts: np.ndarray, candidates: np.ndarray, rng: np.random.Generator, width: int
) -> np.ndarray:
    """Distinct goals (flat indices) from `candidates` (flat free cells), each in its start's component.

    Within each component a random permutation of its candidate cells hands out the goals in agent
    order. `labels` are the flat component labels; ValueError when a component has fewer candidates
    than agents starting in it (`width` turns flat indices back into cells for the message).
    """
    cand_labels = labels[candidates]
    order = np.lexsort((rng.random(candidates.size), cand_labels))  # grouped by label, shuffled within
    cells_by_label = candidates[order]
    label_start = np.searchsorted(cand_labels[order], np.arange(labels.max() + 2))
    start_labels = labels[starts]
    # rank of each agent among the agents starting in its component
    agent_order = np.argsort(start_labels, kind="stable")
    sorted_labels = start_labels[agent_order]
    first_of_label = np.searchsorted(sorted_labels, sorted_labels)
    rank = np.empty(len(starts), dtype=np.int64)
    rank[agent_order] = np.arange(len(starts)) - first_of_label
    capacity = np.diff(label_start)[start_labels]
    short = np.flatnonzero(rank >= capacity)
    if short.size:
        i = int(short[0])
        cell, agents = divmod(int(starts[i]), width), int((start_labels == start_labels[i]).sum())
        raise ValueError(
            f"the connected component of starts[{i}] = {cell} has {capacity[i]} goal cells "
            f"for its {agents} agents"
        )
    return cells_by_label[label_start[start_labels] + rank]


def plant_dead_end_swaps(
    instance: Instance, pairs: int, seed: int | np.random.Generator | None = None, max_depth: int = 6
) -> Instance:
    """`instance` with its last ``2 * pairs`` agents replaced by dead-end swaps: in each, agent A starts
    at the closed end of a dead-end corridor with its goal further out in it, agent B starts in the
    same corridor (or at the junction it opens on) with its goal at the closed end, so they must swap
    where the corridor meets a junction. The situation random Table I maps produce only rarely; for
    training data (the imitation phase's ``dead_end_swaps``). Other agents keep their starts and goals
    unless those fall on the planted cells, then get fresh ones in the same component. Raises
    ValueError when the map has fewer than `pairs` disjoint dead-end corridors."""
    m = instance.num_agents
    if isinstance(pairs, bool) or not isinstance(pairs, (int, np.integer)) or pairs < 0:
        raise ValueError(f"pairs must be an int >= 0, got {pairs!r}")
    if 2 * pairs > m:
        raise ValueError(f"pairs = {pairs} needs {2 * pairs} agents, the instance has {m}")
    if pairs == 0:
        return instance
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    free = ~instance.obstacles
    h, w = free.shape
    padded = np.pad(free, 1)
    degree = padded[:-2, 1:-1].astype(int) + padded[2:, 1:-1] + padded[1:-1, :-2] + padded[1:-1, 2:]
    deltas = ((-1, 0), (1, 0), (0, -1), (0, 1))

    def corridor(cell: tuple[int, int]) -> list[tuple[int, int]]:
        """The dead end's cells from its closed end up to the first junction (at most max_depth)."""
        cells, previous = [cell], None
        while len(cells) <= max_depth:
            r, c = cells[-1]
            nxt = [
                (r + dr, c + dc)
                for dr, dc in deltas
                if 0 <= r + dr < h
                and 0 <= c + dc < w
                and free[r + dr, c + dc]
                and (r + dr, c + dc) != previous
            ]
            if len(nxt) != 1:
                break
            previous = cells[-1]
            cells.append(nxt[0])
            if degree[nxt[0]] >= 3:
                break
        return cells

    used = np.zeros_like(free)
    starts, goals = [], []
    for d in rng.permutation(np.argwhere(free & (degree == 1))):
        cells = corridor((int(d[0]), int(d[1])))
        if len(cells) < 3 or degree[cells[-1]] < 3 or any(used[c] for c in cells):
            continue
        a, b = rng.integers(1, len(cells), size=2)
        starts += [cells[0], cells[b]]
        goals += [cells[a], cells[0]]
        for c in cells:
            used[c] = True
        if len(starts) == 2 * pairs:
            break
    if len(starts) < 2 * pairs:
        raise ValueError(f"the map has {len(starts) // 2} disjoint dead-end corridors, pairs = {pairs}")
    keep = m - 2 * pairs
    new_starts = [tuple(s) for s in instance.starts[:keep].tolist()] + starts
    new_goals = [tuple(g) for g in instance.goals[:keep].tolist()] + goals
    labels = instance.components
    for cells in (new_starts, new_goals):  # kept agents on a corridor cell move, within their component
        taken = set(cells)
        for i in range(keep):
            if used[cells[i]]:
                options = np.argwhere((labels == labels[new_starts[i]]) & ~used)
                options = [tuple(o) for o in options.tolist() if tuple(o) not in taken]
                cells[i] = options[int(rng.integers(len(options)))]
                taken.add(cells[i])
    return Instance(
        obstacles=instance.obstacles,
        starts=np.asarray(new_starts),
        goals=np.asarray(new_goals),
        name=f"{instance.name}+{pairs}swaps",
    )


# At most this share of a family instance's free cells (of its placement area) holds an agent.
MAX_AGENT_DENSITY = 0.25


def _city(
    shape: tuple[int, int],
    rng: np.random.Generator,
    source: np.ndarray | str | os.PathLike[str] | None = None,
    min_component: float = 0.5,
    max_tries: int = 100,
) -> np.ndarray:
    """A crop of `source` (an obstacle array or a MovingAI `.map` path; the shipped den520d if None)."""
    if source is None:
        source = maps.shipped_map("den520d")
    elif isinstance(source, (str, os.PathLike)):
        from .movingai import read_map  # movingai imports this module

        source = read_map(source)
    return maps.city_crop(source, shape, rng, min_component=min_component, max_tries=max_tries)


@dataclass(frozen=True)
class Family:
    """A benchmark map family: its map generator (called with the shape first, then `rng` where it
    takes one, then the caller's options) and its protocol defaults."""

    generator: Callable[..., np.ndarray | maps.WarehouseMap]
    map_size: tuple[int, int]
    num_agents: int
    largest_component: bool = False

    @property
    def options(self) -> tuple[str, ...]:
        """The option names the generator takes."""
        return tuple(p for p in inspect.signature(self.generator).parameters if p not in ("shape", "rng"))

    def draw(
        self, shape: tuple[int, int], rng: np.random.Generator, options: dict[str, Any]
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The map's obstacles and its start- and goal-cell masks (None where the family marks none)."""
        extra = {"rng": rng} if "rng" in inspect.signature(self.generator).parameters else {}
        result = self.generator(shape, **extra, **options)
        if isinstance(result, maps.WarehouseMap):
            return result.obstacles, result.start_cells, result.goal_cells
        return result, None, None


# POGEMA's benchmark sets (random, mazes, warehouse, cities) plus MovingAI-style rooms. Mazes default to
# 21x21: their lattice fits odd sides, and POGEMA's generator turns a requested 20 into 21. Random maps
# keep their agents in the largest component: a dense one puts agents into 2-5 cell pockets where they
# cannot pass each other, instances no planner can solve.
FAMILIES: dict[str, Family] = {
    "random": Family(maps.random_map, (20, 20), 32, largest_component=True),
    "maze": Family(maps.maze_map, (21, 21), 32),
    "rooms": Family(maps.rooms_map, (32, 32), 64),
    "warehouse": Family(maps.warehouse_map, (33, 46), 128),
    "city": Family(_city, (64, 64), 128, largest_component=True),
}


def _placement_area(labels: np.ndarray, largest: bool) -> np.ndarray:
    """Free cells agents may use: those of the largest component, or every free cell."""
    if not largest or labels.max() == 0:
        return labels > 0
    return labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))


def family_instance(
    family: str,
    map_size: int | tuple[int, int] | None = None,
    num_agents: int | None = None,
    seed: int | np.random.Generator | None = None,
    *,
    marked_cells: bool = True,
    largest_component: bool | None = None,
    max_agent_density: float = MAX_AGENT_DENSITY,
    **options: Any,
) -> Instance:
    """Draw an instance on a map of `family` (a key of `FAMILIES`), seeded by `seed`.

    Unique starts drawn uniformly, then unique goals in each start's connected component as in
    `generate_instance`. `map_size` and `num_agents` default to the family's protocol values;
    `options` go to its map generator. Where the family marks cells (the warehouse), starts and goals
    use only those unless `marked_cells` is False. `largest_component` (default: the family's; True
    for city crops) keeps agents in the largest component. At most `max_agent_density` of the usable
    free cells hold agents.
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {tuple(FAMILIES)}, got {family!r}")
    spec = FAMILIES[family]
    unknown = sorted(set(options) - set(spec.options))
    if unknown:
        raise ValueError(f"unknown options {unknown} for family {family!r}; it takes {list(spec.options)}")
    h, w = as_shape(spec.map_size if map_size is None else map_size, "map_size")
    num_agents = spec.num_agents if num_agents is None else num_agents
    if isinstance(num_agents, bool) or not isinstance(num_agents, (int, np.integer)) or num_agents < 1:
        raise ValueError(f"num_agents must be a positive int, got {num_agents!r}")
    if not (isinstance(max_agent_density, (int, float)) and 0.0 < max_agent_density <= 1.0):
        raise ValueError(f"max_agent_density must be in (0, 1], got {max_agent_density!r}")
    rng = maps.as_rng(seed, "seed")
    obstacles, start_mask, goal_mask = spec.draw((h, w), rng, options)
    labels = connected_components(obstacles)
    area = _placement_area(labels, spec.largest_component if largest_component is None else largest_component)
    limit = int(max_agent_density * area.sum())
    if num_agents > limit:
        raise ValueError(
            f"num_agents = {num_agents} exceeds max_agent_density = {max_agent_density} of the "
            f"{int(area.sum())} usable free cells of this {family} map ({limit} agents)"
        )
    use_marks = marked_cells and start_mask is not None
    start_cells = np.flatnonzero(area & start_mask if use_marks else area)
    goal_cells = np.flatnonzero(area & goal_mask if use_marks else area)
    if num_agents > start_cells.size:
        raise ValueError(f"num_agents = {num_agents} exceeds the {start_cells.size} start cells of this map")
    starts = rng.choice(start_cells, size=num_agents, replace=False)
    goals = _goals_in_components(labels.ravel(), starts, goal_cells, rng, w)
    return Instance(
        obstacles=obstacles,
        starts=np.stack(np.divmod(starts, w), axis=1),
        goals=np.stack(np.divmod(goals, w), axis=1),
        name=f"{family}-{h}x{w}-{num_agents}",
    )
