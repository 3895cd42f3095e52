"""MAPF instances: the static map plus each agent's start and goal, with validation and generation.

`generate_instance` follows the paper's Table I recipe: an exact obstacle count, unique starts,
unique goals, and every goal in the same connected component as its start (so it is reachable).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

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


def as_shape(value: int | tuple[int, int] | list[int], name: str) -> tuple[int, int]:
    """Read `value` as a (height, width) pair of positive ints; an int means a square."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        pair = (int(value), int(value))
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        pair = (int(value[0]), int(value[1]))
        if pair != tuple(value):
            raise ValueError(f"{name} must hold integers, got {value!r}")
    else:
        raise ValueError(f"{name} must be an int or a (height, width) pair, got {value!r}")
    if min(pair) < 1:
        raise ValueError(f"{name} must be at least 1, got {value!r}")
    return pair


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
    # Goals: within each component, a random permutation of its cells hands out distinct goals.
    free_labels = labels[free]
    order = np.lexsort((rng.random(free.size), free_labels))  # cells grouped by label, shuffled within
    cells_by_label = free[order]
    label_start = np.searchsorted(free_labels[order], np.arange(labels.max() + 2))
    start_labels = labels[starts]
    # rank of each agent among the agents starting in its component
    agent_order = np.argsort(start_labels, kind="stable")
    sorted_labels = start_labels[agent_order]
    first_of_label = np.searchsorted(sorted_labels, sorted_labels)
    rank = np.empty(num_agents, dtype=np.int64)
    rank[agent_order] = np.arange(num_agents) - first_of_label
    goals = cells_by_label[label_start[start_labels] + rank]
    return Instance(
        obstacles=obstacles,
        starts=np.stack(np.divmod(starts, w), axis=1),
        goals=np.stack(np.divmod(goals, w), axis=1),
        name=f"random-{h}x{w}-{num_agents}",
    )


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
