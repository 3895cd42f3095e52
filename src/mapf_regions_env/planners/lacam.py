"""LaCAM (Okumura, AAAI 2023) with LaCAM*'s swap operation and anytime refinement (Okumura 2023): a
complete, search-based centralised MAPF planner over joint configurations.

LaCAM searches configurations (one cell per agent) depth-first: OPEN is a stack, EXPLORED maps each
configuration seen to its high-level node. A node grows, lazily and breadth-first, a tree of low-level
constraints: a constraint of depth d fixes the next cells of the first d agents of the node's agent
order, each child adding the next agent on one of its neighbour cells or its own cell. Each time a node
is visited it pops one constraint and PIBT fills in the other agents' next cells, which gives one
successor configuration. Since the trees end by fixing every agent on every cell it can reach in one
step, every successor of every configuration reached is generated eventually: the search is complete,
it finds a solution where one exists and, once everything is exhausted, says that none does.

What this implementation does:
- PIBT reads exact distance tables (4-connected BFS from each goal over the free cells, uint16 where
  the distances fit), computed once per `LaCAMPlanner` and kept between calls;
- PIBT runs LaCAM*'s swap operation, so two agents that must pass each other in a corridor do;
- agent order at a node: PIBT's dynamic priorities (steps off the goal since the agent last stood on
  it, ties by the initial distance to the goal), agents farther from their goal / off it first;
- a constraint whose own fixed moves already collide is dropped with its whole subtree (no extension
  of it can be valid), which keeps the exhaustive search on unsolvable instances short;
- `refine=True`: LaCAM*'s anytime part. After the first solution the search goes on, rewires the costs
  (sum of loss: every step an agent is not resting on its goal costs 1) when a known configuration is
  reached on a cheaper way, prunes nodes whose cost plus heuristic cannot beat the best, and returns
  the best solution at the time limit (optimal for that cost when the search empties first).

What it does not do: LaCAM3's extras (several PIBT runs per node, space-utilisation guidance, random
restarts, the refiner threads), nor any post-processing of the plan. Conflict rules are the
environment's: no two agents on one cell, no two agents swapping cells; following an agent into the
cell it leaves and rotations of three or more agents are allowed.
"""

from __future__ import annotations

import random
import sys
import time
from array import array
from collections import deque
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from ..graph import grid_graph
from ..instances import connected_components
from ..regions import DELTAS

# A low-level constraint node: (depth, agent, cell, parent); the root fixes nobody.
_ROOT = (0, -1, -1, None)


@dataclass(frozen=True)
class LaCAMResult:
    """The outcome of one `LaCAMPlanner.plan` call.

    paths: (T+1, M, 2) int64 (row, col), paths[0] = starts, paths[-1] = goals; None when not solved.
    timed_out: the time limit stopped the search (with `refine`, also after a solution was found);
    False with solved=False means the search was exhausted: no solution exists.
    nodes: high-level nodes (distinct configurations) generated. seconds: wall time of the call.
    """

    paths: np.ndarray | None
    solved: bool
    timed_out: bool
    nodes: int
    seconds: float


class LaCAMPlanner:
    """Plans on one map towards fixed goals; keeps the distance tables between calls (so a DAgger
    teacher can replan from many configurations cheaply).

    `distances` (M, V): agent i's BFS distance to its goal from each free cell (free cells in
    row-major order; uint16, or int32 on maps with longer distances; the dtype's maximum where the
    goal is unreachable). `seed` seeds each `plan` call alike (None: fresh randomness each call).
    """

    def __init__(self, obstacles: np.ndarray, goals: np.ndarray, seed: int | None = 0):
        self.obstacles = _check_obstacles(obstacles)
        self.goals = _check_cells("goals", goals, self.obstacles)
        self.seed = seed
        h, w = self.obstacles.shape
        self._labels = connected_components(self.obstacles).ravel()
        self._cells = np.flatnonzero(~self.obstacles.ravel())  # vertex -> flat cell
        self._vertex = np.full(h * w, -1, dtype=np.int64)  # flat cell -> vertex (-1 blocked)
        self._vertex[self._cells] = np.arange(self._cells.size)
        graph = grid_graph(self.obstacles)[self._cells][:, self._cells]
        self._neighbors = _adjacency_lists(graph)
        goal_vertices = self._vertex[self.goals[:, 0] * w + self.goals[:, 1]]
        self._goal = tuple(goal_vertices.tolist())
        self.distances = _distance_tables(graph, goal_vertices)
        self._dist = [memoryview(row) for row in self.distances]

    @property
    def num_agents(self) -> int:
        return len(self._goal)

    def plan(
        self,
        starts: np.ndarray,
        time_limit: float = 60.0,
        refine: bool = False,
        refine_time: float | None = None,
    ) -> LaCAMResult:
        """Plan from `starts` (M, 2) to the goals within `time_limit` seconds; with `refine`, keep
        improving the solution until the time limit (or until it is optimal), or for at most
        `refine_time` seconds after the first one, and return the best."""
        t0 = time.perf_counter()
        if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float)) or not time_limit > 0:
            raise ValueError(f"time_limit must be a number > 0, got {time_limit!r}")
        if refine_time is not None and not (
            isinstance(refine_time, (int, float)) and not isinstance(refine_time, bool) and refine_time >= 0
        ):
            raise ValueError(f"refine_time must be None or a number >= 0, got {refine_time!r}")
        starts = _check_cells("starts", starts, self.obstacles)
        if starts.shape != self.goals.shape:
            raise ValueError(
                f"starts must have shape {self.goals.shape} (one cell per goal), got {starts.shape}"
            )
        w = self.obstacles.shape[1]
        flat = starts[:, 0] * w + starts[:, 1]
        goal_flat = self.goals[:, 0] * w + self.goals[:, 1]
        bad = np.flatnonzero(self._labels[flat] != self._labels[goal_flat])
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"goals[{i}] = {tuple(self.goals[i].tolist())} is unreachable from "
                f"starts[{i}] = {tuple(starts[i].tolist())}"
            )
        rng = random.Random(self.seed)
        search = _Search(self, tuple(self._vertex[flat].tolist()), rng, refine)
        with _recursion_limit(self.num_agents + 1000):  # PIBT recurses once per pushed agent
            goal, timed_out = search.run(t0 + float(time_limit), refine_time)
        paths = None if goal is None else self._paths(_backtrack(goal))
        return LaCAMResult(paths, goal is not None, timed_out, len(search.explored), time.perf_counter() - t0)

    def _paths(self, configs: list[tuple[int, ...]]) -> np.ndarray:
        """(T+1, M, 2) int64 (row, col) of a list of configurations of vertices."""
        flat = self._cells[np.asarray(configs, dtype=np.int64)]
        return np.stack(np.divmod(flat, self.obstacles.shape[1]), axis=-1)


def lacam(
    obstacles: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    time_limit: float = 60.0,
    seed: int | None = 0,
    refine: bool = False,
) -> LaCAMResult:
    """One-shot LaCAM: build the planner (distance tables included in `time_limit` and `seconds`)
    and plan from `starts`."""
    t0 = time.perf_counter()
    if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float)) or not time_limit > 0:
        raise ValueError(f"time_limit must be a number > 0, got {time_limit!r}")
    planner = LaCAMPlanner(obstacles, goals, seed=seed)
    left = max(float(time_limit) - (time.perf_counter() - t0), 1e-9)
    result = planner.plan(starts, time_limit=left, refine=refine)
    return LaCAMResult(result.paths, result.solved, result.timed_out, result.nodes, time.perf_counter() - t0)


# ---------------------------------------------------------------------------- plans and actions


def plan_actions(paths: np.ndarray) -> np.ndarray:
    """(T, M) int64 env actions (0 stay, 1 up, 2 down, 3 left, 4 right) moving each agent from one row
    of `paths` (T+1, M, 2) to the next; ValueError on a move that is not one of them."""
    arr = _check_paths(paths)
    delta = np.diff(arr, axis=0)
    code = (delta[..., 0] + 1) * 3 + (delta[..., 1] + 1)
    lookup = np.full(9, -1, dtype=np.int64)
    lookup[(DELTAS[:, 0] + 1) * 3 + (DELTAS[:, 1] + 1)] = np.arange(len(DELTAS))
    inside = (np.abs(delta) <= 1).all(axis=-1)
    actions = np.where(inside, lookup[np.where(inside, code, 0)], -1)
    bad = np.argwhere(actions < 0)
    if bad.size:
        t, i = bad[0].tolist()
        raise ValueError(
            f"paths: agent {i} moves from {tuple(arr[t, i].tolist())} to {tuple(arr[t + 1, i].tolist())} "
            f"between paths[{t}] and paths[{t + 1}], not one 4-connected step"
        )
    return actions


def check_plan(obstacles: np.ndarray, paths: np.ndarray) -> None:
    """Raise ValueError naming the step and agents on the first illegal move (off the map, into an
    obstacle, more than one 4-connected step), vertex conflict or swap of `paths` (T+1, M, 2)."""
    obstacles = _check_obstacles(obstacles)
    arr = _check_paths(paths)
    h, w = obstacles.shape
    off = (arr[..., 0] < 0) | (arr[..., 0] >= h) | (arr[..., 1] < 0) | (arr[..., 1] >= w)
    if off.any():
        t, i = np.argwhere(off)[0].tolist()
        raise ValueError(f"paths[{t}]: agent {i} at {tuple(arr[t, i].tolist())} is off the {h}x{w} map")
    blocked = obstacles[arr[..., 0], arr[..., 1]]
    if blocked.any():
        t, i = np.argwhere(blocked)[0].tolist()
        raise ValueError(f"paths[{t}]: agent {i} at {tuple(arr[t, i].tolist())} is on an obstacle")
    plan_actions(arr)  # every move is one 4-connected step or a wait
    flat = arr[..., 0] * w + arr[..., 1]
    _check_vertex_conflicts(flat, w)
    _check_swaps(flat, w)


def _check_vertex_conflicts(flat: np.ndarray, w: int) -> None:
    """ValueError at the first time two agents share a cell (`flat` (T+1, M) flat cells)."""
    order = np.sort(flat, axis=1)
    dup = order[:, 1:] == order[:, :-1]
    if dup.any():
        t, k = np.argwhere(dup)[0].tolist()
        cell = int(order[t, k])
        agents = np.flatnonzero(flat[t] == cell)[:2].tolist()
        raise ValueError(f"paths[{t}]: agents {agents[0]} and {agents[1]} share cell {divmod(cell, w)}")


def _check_swaps(flat: np.ndarray, w: int) -> None:
    """ValueError at the first step two agents swap cells (`flat` (T+1, M), no vertex conflicts)."""
    for t in range(len(flat) - 1):
        here, there = flat[t], flat[t + 1]
        movers = np.flatnonzero(here != there)
        if not movers.size:
            continue
        owner = dict(zip(here.tolist(), range(len(here))))
        for i in movers.tolist():
            j = owner.get(int(there[i]), -1)
            if j >= 0 and there[j] == here[i]:
                raise ValueError(
                    f"paths[{t}] -> paths[{t + 1}]: agents {i} and {j} swap cells "
                    f"{divmod(int(here[i]), w)} and {divmod(int(here[j]), w)}"
                )


# ---------------------------------------------------------------------------- input checks


def _check_obstacles(obstacles: np.ndarray) -> np.ndarray:
    """A read-only (H, W) bool copy of `obstacles` (bool or 0/1, True = blocked)."""
    arr = np.asarray(obstacles)
    if arr.ndim != 2 or min(arr.shape) < 1:
        raise ValueError(f"obstacles must be a non-empty 2-D array, got shape {arr.shape}")
    if arr.dtype != bool:
        if not np.isin(arr, (0, 1)).all():
            raise ValueError("obstacles must be boolean (True = blocked) or 0/1")
    arr = np.array(arr, dtype=bool)
    arr.setflags(write=False)
    return arr


def _check_cells(name: str, cells: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """An (M, 2) int64 copy of `cells`, checked: integer, on the map, free, distinct, M >= 1."""
    arr = np.asarray(cells)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name} must have shape (M, 2) with M >= 1, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        if arr.dtype == bool or not np.array_equal(arr, np.round(arr)):
            raise ValueError(f"{name} must hold integer (row, col) cells, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    h, w = obstacles.shape
    off = np.flatnonzero((arr[:, 0] < 0) | (arr[:, 0] >= h) | (arr[:, 1] < 0) | (arr[:, 1] >= w))
    if off.size:
        i = int(off[0])
        raise ValueError(f"{name}[{i}] = {tuple(arr[i].tolist())} is off the {h}x{w} map")
    blocked = np.flatnonzero(obstacles[arr[:, 0], arr[:, 1]])
    if blocked.size:
        i = int(blocked[0])
        raise ValueError(f"{name}[{i}] = {tuple(arr[i].tolist())} is on an obstacle")
    flat = arr[:, 0] * w + arr[:, 1]
    uniq, counts = np.unique(flat, return_counts=True)
    if (counts > 1).any():
        cell = int(uniq[counts > 1][0])
        agents = np.flatnonzero(flat == cell)[:2].tolist()
        raise ValueError(f"duplicate {name}: agents {agents} share cell {divmod(cell, w)}")
    arr.setflags(write=False)
    return arr


def _check_paths(paths: np.ndarray) -> np.ndarray:
    """`paths` as a (T+1, M, 2) int64 array with T >= 0, M >= 1."""
    arr = np.asarray(paths)
    if arr.ndim != 3 or arr.shape[2] != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"paths must have shape (T+1, M, 2), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"paths must hold integer (row, col) cells, got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


# ---------------------------------------------------------------------------- distance tables


def _adjacency_lists(graph: sparse.csr_array) -> list[list[int]]:
    """Each vertex's neighbours as a Python list (the search reads them one at a time)."""
    graph = sparse.csr_array(graph)
    indices, indptr = graph.indices.tolist(), graph.indptr.tolist()
    return [indices[indptr[v] : indptr[v + 1]] for v in range(len(indptr) - 1)]


def _distance_tables(graph: sparse.csr_array, sources: np.ndarray) -> np.ndarray:
    """(M, V) BFS distances from each source vertex; unreachable vertices hold the dtype's maximum.
    uint16 while every distance fits (promoted to int32 on the first that does not)."""
    graph = sparse.csr_matrix(graph, dtype=np.float64)
    graph.indices = graph.indices.astype(np.int32)
    graph.indptr = graph.indptr.astype(np.int32)
    n = graph.shape[0]
    table = np.empty((len(sources), n), dtype=np.uint16)
    position = np.empty(n, dtype=np.int32)  # scratch: a vertex's index in the BFS order
    for k, s in enumerate(sources.tolist()):
        order, depth = _bfs_depths(graph, s, position)
        if depth[-1] >= np.iinfo(table.dtype).max:
            table = _promote(table)
        if order.size < n:
            table[k] = np.iinfo(table.dtype).max
        table[k, order] = depth
    return table


def _bfs_depths(graph: sparse.csr_matrix, source: int, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices reachable from `source` in BFS order and their depths (non-decreasing).

    scipy's BFS gives the order and each vertex's parent. Levels are contiguous runs of the order, and
    the vertices up to depth L + 1 are the root plus the children of those up to depth L, so the run
    ends follow from the cumulative child counts by order position, one scalar lookup per level.
    """
    order, pred = csgraph.breadth_first_order(graph, source, directed=True, return_predecessors=True)
    m = order.size
    position[order] = np.arange(m, dtype=np.int32)
    children = np.bincount(position[pred[order[1:]]], minlength=m)  # by the parent's order position
    upto = memoryview(np.cumsum(children))  # upto[k]: children of the first k + 1 vertices of the order
    ends = [1]  # ends[L]: one past the last vertex of depth L
    while ends[-1] < m:
        ends.append(1 + upto[ends[-1] - 1])
    depth = np.repeat(np.arange(len(ends), dtype=np.int32), np.diff(ends, prepend=0))
    return order, depth


def _promote(table: np.ndarray) -> np.ndarray:
    """A uint16 table as int32, keeping 'unreachable' as the new dtype's maximum."""
    if table.dtype == np.int32:
        return table
    out = table.astype(np.int32)
    out[table == np.iinfo(np.uint16).max] = np.iinfo(np.int32).max
    return out


# ---------------------------------------------------------------------------- the search


class _Node:
    """A high-level node: a configuration, its parent on the best way found, its PIBT priorities and
    agent order, and the unexplored part of its constraint tree (g, h, neighbours: refinement only)."""

    __slots__ = ("config", "parent", "priority", "order", "tree", "g", "h", "neighbors")

    def __init__(self, config, parent, priority, agents, g=0, h=0):
        self.config = config
        self.parent = parent
        self.priority = array("d", priority)
        self.order = sorted(agents, key=self.priority.__getitem__, reverse=True)
        self.tree = deque([_ROOT])
        self.g, self.h = g, h
        self.neighbors: set[_Node] | None = None


class _Search:
    """One LaCAM search from a start configuration (vertex ids) on a planner's map."""

    def __init__(self, planner: LaCAMPlanner, start: tuple[int, ...], rng: random.Random, refine: bool):
        self.neighbors = planner._neighbors
        self.dist = planner._dist
        self.goal = planner._goal
        self.rng = rng
        self.refine = refine
        self.generate = _pibt_generator(self.neighbors, self.dist, self.goal, rng)
        here = self.distances(start)
        scale = max(here) + 1.0
        self.agents = list(range(len(start)))  # shared by the nodes' orders
        root = _Node(start, None, [d / scale for d in here], self.agents, 0, sum(here))
        if refine:
            root.neighbors = set()
        self.root = root
        self.explored: dict[tuple[int, ...], _Node] = {start: root}
        self.open: list[_Node] = [root]
        self.best: _Node | None = None

    def distances(self, config: tuple[int, ...]) -> list[int]:
        dist = self.dist
        return [dist[i][v] for i, v in enumerate(config)]

    def run(self, deadline: float, refine_time: float | None = None) -> tuple[_Node | None, bool]:
        """Search until a solution (without refinement), an empty OPEN, or the deadline (with
        refinement, at most `refine_time` after the first solution); returns the goal node (None if
        none was found) and whether the deadline stopped the search."""
        open_, goal_config, refine = self.open, self.goal, self.refine
        clock = time.perf_counter
        while open_:
            if clock() > deadline:
                return self.best, True
            node = open_[-1]
            if self.best is not None and node.g + node.h >= self.best.g:
                open_.pop()  # cannot improve on the best solution
                continue
            if self.best is None and node.config == goal_config:
                self.best = node
                if not refine:
                    return node, False
                if refine_time is not None:
                    deadline = min(deadline, clock() + refine_time)
                continue
            if not node.tree:
                open_.pop()
                node.tree = None
                continue
            self.expand(node)
        return self.best, False

    def expand(self, node: _Node) -> None:
        """Pop one constraint of `node`: grow its children, generate its configuration, and push the
        new or known node that configuration belongs to."""
        constraint = node.tree.popleft()
        fixed = []
        c = constraint
        while c[0]:
            fixed.append((c[1], c[2]))
            c = c[3]
        config = self.generate(node.config, node.order, fixed)
        if config is False:
            return  # the fixed moves collide: so would those of every constraint below this one
        depth = constraint[0]
        if depth < len(node.config):
            agent = node.order[depth]
            here = node.config[agent]
            cells = self.neighbors[here] + [here]
            self.rng.shuffle(cells)
            node.tree.extend((depth + 1, agent, u, constraint) for u in cells)
        if config is None:
            return
        known = self.explored.get(config)
        if known is None:
            known = self.child(node, config)
            self.explored[config] = known
        elif self.refine:
            self.rewire(node, known)
        self.open.append(known)

    def child(self, parent: _Node, config: tuple[int, ...]) -> _Node:
        """A new node for `config` reached from `parent`, with PIBT's priority update: +1 off the goal,
        back to the fractional tie-breaker on it."""
        here = self.distances(config)
        priority = [p + 1.0 if d else p - int(p) for p, d in zip(parent.priority, here)]
        if not self.refine:
            return _Node(config, parent, priority, self.agents)
        g = parent.g + self.edge_cost(parent.config, config)
        node = _Node(config, parent, priority, self.agents, g, sum(here))
        node.neighbors = {parent}
        parent.neighbors.add(node)
        return node

    def edge_cost(self, a: tuple[int, ...], b: tuple[int, ...]) -> int:
        """Sum of loss of one step: the agents not resting on their goals."""
        goal = self.goal
        return sum(1 for x, y, g in zip(a, b, goal) if not x == y == g)

    def rewire(self, source: _Node, target: _Node) -> None:
        """Link `source` to `target` and propagate cheaper costs through the known links (label
        correcting: a node goes back on the queue whenever its cost drops); reopen the nodes that could
        now lead to a better solution."""
        source.neighbors.add(target)
        queue = deque([source])
        while queue:
            a = queue.popleft()
            for b in a.neighbors:
                g = a.g + self.edge_cost(a.config, b.config)
                if g < b.g:
                    b.g, b.parent = g, a
                    queue.append(b)
                    if self.best is not None and g + b.h < self.best.g:
                        self.open.append(b)


def _backtrack(node: _Node) -> list[tuple[int, ...]]:
    """The configurations from the root to `node` along parent links."""
    configs = []
    while node is not None:
        configs.append(node.config)
        node = node.parent
    return configs[::-1]


@contextmanager
def _recursion_limit(limit: int):
    """Raise Python's recursion limit to at least `limit` for the block."""
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, limit))
    try:
        yield
    finally:
        sys.setrecursionlimit(old)


# ---------------------------------------------------------------------------- PIBT


def _pibt_generator(
    neighbors: list[list[int]],
    dist: list[memoryview],
    goal: tuple[int, ...],
    rng: random.Random,
) -> Callable[[tuple[int, ...], list[int], list[tuple[int, int]]], tuple[int, ...] | None | bool]:
    """The configuration generator: `generate(q_from, order, fixed)` -> the next configuration (a
    tuple of vertices), None when PIBT fails, False when the `fixed` (agent, cell) moves themselves
    collide. Agents are planned by PIBT in `order`; `dist[i][v]` is agent i's distance to its goal."""
    num_vertices = len(neighbors)
    degree = [len(nb) for nb in neighbors]
    occ_now = [-1] * num_vertices  # who stands on a vertex now
    occ_next = [-1] * num_vertices  # who has reserved it for the next step
    random_, shuffle = rng.random, rng.shuffle

    def exits(at: int, came: int) -> tuple[int, int]:
        """How many ways on a walk along a corridor has at `at`, arriving from `came` (a dead end held
        by an agent resting on its goal does not count), and one of them."""
        n, last = 0, -1
        for u in neighbors[at]:
            if u == came:
                continue
            a = occ_now[u]
            if a >= 0 and degree[u] == 1 and goal[a] == u:
                continue
            n, last = n + 1, u
        return n, last

    def swap_required(pusher: int, puller: int, at_pusher: int, at_puller: int) -> bool:
        """The pusher, going on through the puller's cell, would drive it down a corridor with no room
        to pass, while the puller wants to go the pusher's way."""
        dp = dist[pusher]
        while dp[at_puller] < dp[at_pusher]:
            n, nxt = exits(at_puller, at_pusher)
            if n >= 2:
                return False  # room to pass here
            if n == 0:
                break
            at_pusher, at_puller = at_puller, nxt
        dq = dist[puller]
        return dq[at_pusher] < dq[at_puller] and (dp[at_pusher] == 0 or dp[at_puller] < dp[at_pusher])

    def swap_possible(at_pusher: int, at_puller: int) -> bool:
        """Walking back from `at_puller` away from `at_pusher` reaches a cell with two ways on."""
        origin = at_pusher
        while at_puller != origin:
            n, nxt = exits(at_puller, at_pusher)
            if n >= 2:
                return True
            if n == 0:
                return False
            at_pusher, at_puller = at_puller, nxt
        return False

    def swap_partner(i: int, here: int, best: int, q_to: list[int]) -> int:
        """The agent `i` must let pass (then `i` turns back and pulls it), or -1: the undecided one on
        `i`'s best cell, or (the clear operation) a neighbour that would have to pass `i`."""
        j = occ_now[best]
        if (
            j >= 0
            and j != i
            and q_to[j] < 0
            and swap_required(i, j, here, best)
            and swap_possible(best, here)
        ):
            return j
        if best != here:
            for u in neighbors[here]:
                k = occ_now[u]
                if k >= 0 and u != best and swap_required(k, i, here, best) and swap_possible(best, here):
                    return k
        return -1

    def candidates(d: memoryview, here: int) -> list[int]:
        """The cells an agent tries, best first: the grid is bipartite, so a neighbour is one step
        closer to the goal or one farther; closer neighbours, staying, farther ones, ties at random."""
        dv = d[here]
        closer, farther = [], []
        for u in neighbors[here]:
            (closer if d[u] < dv else farther).append(u)
        for side in (closer, farther):
            if len(side) == 2:
                if random_() < 0.5:
                    side.reverse()
            elif len(side) > 2:
                shuffle(side)
        closer.append(here)
        closer += farther
        return closer

    def pibt(i: int, q_from: tuple[int, ...], q_to: list[int]) -> bool:
        """Decide agent i's next cell, pushing the undecided agents in its way (priority inheritance);
        False when no cell is left (it then stays)."""
        here = q_from[i]
        cands = candidates(dist[i], here)
        partner = swap_partner(i, here, cands[0], q_to)
        if partner >= 0:
            cands.reverse()
        for k, u in enumerate(cands):
            if occ_next[u] >= 0:
                continue
            j = occ_now[u]
            if j >= 0 and q_to[j] == here:
                continue  # j comes the other way: a swap
            occ_next[u] = i
            q_to[i] = u
            if j >= 0 and u != here and q_to[j] < 0 and not pibt(j, q_from, q_to):
                continue
            if partner >= 0 and k == 0 and q_to[partner] < 0 and occ_next[here] < 0:
                occ_next[here] = partner  # the swap: pull the partner into the cell i leaves
                q_to[partner] = here
            return True
        occ_next[here] = i
        q_to[i] = here
        return False

    def generate(q_from: tuple[int, ...], order: list[int], fixed: list[tuple[int, int]]):
        """Check the fixed moves, then PIBT for everyone else; the scratch tables are left clean."""
        q_to = [-1] * len(q_from)
        for i, v in enumerate(q_from):
            occ_now[v] = i
        for i, u in fixed:
            q_to[i] = u
        ok = True
        for i, u in fixed:
            j = occ_now[u]
            if occ_next[u] >= 0 or (j >= 0 and j != i and q_to[j] == q_from[i]):
                ok = False  # vertex conflict or swap among the fixed moves
                break
            occ_next[u] = i
        result: tuple[int, ...] | None | bool = False
        if ok:
            result = None
            if len(fixed) == len(q_from) or all(q_to[i] >= 0 or pibt(i, q_from, q_to) for i in order):
                result = tuple(q_to)
        for v in q_from:
            occ_now[v] = -1
        for u in q_to:
            if u >= 0:
                occ_next[u] = -1
        return result

    return generate
