"""The primitive-level simulator: agent positions as arrays, one vectorised step, and the metrics.

Collision rules (paper II-B.2, "recursively recover"):
1. A move off the map or into an obstacle is undone; one collision with an obstacle (CO) per agent.
2. Edge conflicts: two agents that would swap cells are both undone; one collision with agents (CA).
3. Vertex conflicts: every mover whose target cell is claimed by another agent (moving there or
   staying there) is undone; k agents on one cell are k(k-1)/2 CA pairs. Undone agents go back to
   their cells, which may cause new vertex conflicts with agents that followed them: those are
   undone too, round after round, until no conflict remains. Each conflicting pair counts once.
Following an agent into the cell it vacates, and rotations of three or more agents, are allowed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .instances import Instance
from .regions import DELTAS

# The keys of `Simulator.metrics()`, in order (the harness's CSV columns).
METRIC_NAMES = (
    "success",
    "agents_on_goal",
    "average_steps",
    "makespan",
    "collisions_agents",
    "collisions_obstacles",
    "average_steps_lb",
    "makespan_lb",
    "average_steps_ratio",
    "makespan_ratio",
    "average_moves",
    "steps",
)
# What `episode_metrics` adds for lifelong episodes (``on_goal="restart"``); not in the one-shot columns.
LIFELONG_METRIC_NAMES = ("goals_reached", "goals_per_agent", "throughput", "throughput_per_agent")


@dataclass
class StepEvents:
    """What happened in one primitive step (arrays are (M,), or (B * M,) for B instances, in agent order)."""

    moved: np.ndarray  # the agent changed cell
    hit_obstacle: np.ndarray  # its move left the map or hit an obstacle and was undone
    hit_agent: np.ndarray  # its move was undone by an agent conflict
    arrived: np.ndarray  # it stepped onto its goal this step
    collisions_agents: int | np.ndarray  # CA pairs this step ((B,) per instance for B instances)
    collisions_obstacles: int | np.ndarray  # CO this step

    @property
    def collided(self) -> np.ndarray:
        return self.hit_obstacle | self.hit_agent


class Simulator:
    """Positions, goals and collision resolution for one instance; no observations, no dicts."""

    def __init__(self, instance: Instance, lifelong: bool = False):
        self.instance = instance
        self.lifelong = lifelong  # goals change on arrival (`goals_reached` counts them)
        self.height, self.width = h, w = instance.shape
        self.num_agents = instance.num_agents
        self.goal = instance.goals[:, 0] * w + instance.goals[:, 1]
        self.agent_ids = np.arange(self.num_agents)
        self._lower_bounds: np.ndarray | None = None
        # Transition table: next_cell[cell * 5 + action] is where the move lands, the cell itself
        # when it would leave the map or enter an obstacle (then blocked[...] is True).
        free = np.pad(~instance.obstacles, 1, constant_values=False)
        cells = np.arange(h * w).reshape(h, w)
        nxt = np.empty((h, w, 5), dtype=np.int64)
        blocked = np.zeros((h, w, 5), dtype=bool)
        for a, (dr, dc) in enumerate(DELTAS):
            ok = free[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
            nxt[:, :, a] = np.where(ok, cells + dr * w + dc, cells)
            blocked[:, :, a] = ~ok
        self.next_cell = nxt.ravel()
        self.blocked = blocked.ravel()
        self.cell_row, self.cell_col = np.divmod(np.arange(h * w), w)
        # what `move_agents` reads besides the episode state: one instance, every agent's is 0
        self.num_envs, self.cells_per_env = 1, h * w
        self.inst = np.zeros(self.num_agents, dtype=np.int64)
        self.claim = np.empty(h * w, dtype=np.int64)  # scratch for vertex-conflict detection
        self.mark = np.zeros(h * w, dtype=bool)
        self.no_hits = np.zeros(self.num_agents, dtype=bool)
        self.no_hits.setflags(write=False)
        self.reset()

    def reset(self) -> None:
        inst = self.instance
        self.goal = inst.goals[:, 0] * self.width + inst.goals[:, 1]  # (a lifelong episode moves them)
        self.pos = inst.starts[:, 0] * self.width + inst.starts[:, 1]
        self.row, self.col = inst.starts[:, 0].copy(), inst.starts[:, 1].copy()
        self.occ = np.full(self.height * self.width, -1, dtype=np.int64)
        self.occ[self.pos] = self.agent_ids
        self.t = 0
        self.on_goal = self.pos == self.goal
        self.num_on_goal = int(np.count_nonzero(self.on_goal))
        self.arrival = np.zeros(self.num_agents, dtype=np.int64)  # valid where on_goal
        self.collisions_agents = 0
        self.collisions_obstacles = 0
        self.moves = np.zeros(self.num_agents, dtype=np.int64)  # steps in which each agent changed cell
        self.goals_reached = np.zeros(self.num_agents, dtype=np.int64)  # lifelong: goals each reached

    def positions(self) -> np.ndarray:
        """(M, 2) int array of (row, col)."""
        return np.stack([self.row, self.col], axis=1)

    def step(self, actions: np.ndarray) -> StepEvents:
        """Apply one joint action (M,) in {0..4}; resolve collisions; advance time by one."""
        return move_agents(self, actions)

    @property
    def all_on_goal(self) -> bool:
        return self.num_on_goal == self.num_agents

    # ------------------------------------------------------------------ metrics
    def arrival_times(self) -> np.ndarray:
        """Per agent, the step after which it stayed on its goal; the elapsed steps if it is off it."""
        return np.where(self.on_goal, self.arrival, self.t)

    def lower_bounds(self) -> np.ndarray:
        """Single-agent 4-connected BFS distance start -> goal per agent (computed once, lazily)."""
        if self._lower_bounds is None:
            from .graph import bfs_lengths

            inst = self.instance
            self._lower_bounds = np.asarray(bfs_lengths(inst.obstacles, inst.starts, inst.goals))
        return self._lower_bounds

    def metrics(self) -> dict[str, float]:
        """The paper's IV-A metrics now, plus the lower bounds and the ratios to them (see
        `episode_metrics`)."""
        table = episode_metrics(
            self.on_goal,
            self.arrival,
            np.array([self.t]),
            self.lower_bounds(),
            self.moves,
            np.array([self.collisions_agents]),
            np.array([self.collisions_obstacles]),
            self.goals_reached if self.lifelong else None,
        )
        return {key: float(value[0]) for key, value in table.items()}


def move_agents(state, actions: np.ndarray, ticks: int | np.ndarray = 1) -> StepEvents:
    """One primitive step of a `Simulator` or of B instances at once (`BatchedCore`): the collision
    rules (`resolve_moves`), then occupancy, positions, moves, clock, arrivals and collision counts.

    `state` holds the transition table and scratch arrays `resolve_moves` reads (next_cell, blocked,
    occ, claim, mark, inst, num_envs, cells_per_env), agent_ids (written to occ), cell_row / cell_col
    tables, no_hits (read-only all False), and the episode state pos, goal, moves, on_goal, arrival,
    t, num_on_goal, collisions_agents / collisions_obstacles: plain ints for one instance, (B,) arrays
    for B. `ticks`: what each instance's clock advances by (1, or (B,) 0/1 where some rest).
    """
    pos = state.pos
    target, moved, hit_obstacle, hit_agent, ca = resolve_moves(state, pos, actions)
    if hit_agent is None:
        hit_agent = state.no_hits
    state.occ[pos] = -1
    state.occ[target] = state.agent_ids
    state.moves += moved
    state.pos = target
    state.row, state.col = state.cell_row[target], state.cell_col[target]
    state.t += ticks
    on_goal = target == state.goal
    arrived = on_goal > state.on_goal
    state.on_goal = on_goal
    if isinstance(state.t, int):  # one instance: plain ints
        state.arrival[arrived] = state.t
        state.num_on_goal = int(np.count_nonzero(on_goal))
        ca, co = int(ca[0]), int(np.count_nonzero(hit_obstacle))
    else:
        state.arrival[arrived] = state.t[state.inst[arrived]]
        state.num_on_goal = np.count_nonzero(on_goal.reshape(state.num_envs, -1), axis=1)
        co = np.count_nonzero(hit_obstacle.reshape(state.num_envs, -1), axis=1)
    state.collisions_agents += ca
    state.collisions_obstacles += co
    return StepEvents(moved, hit_obstacle, hit_agent, arrived, ca, co)


def resolve_moves(
    state, pos: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """The collision rules (module doc) for agents of ``state.num_envs`` instances in one flat cell
    space (`move_agents` says what `state` holds).

    pos: (N,) cells; actions: (N,) in 0..4; next_cell / blocked: the transition table (`Simulator`);
    occ: the agent id on each cell (-1 free); claim (cells,) and mark (cells,) bool, all False: scratch
    (claim of agent_ids' dtype); inst: (N,) each agent's instance, whose cells are
    [inst * cells_per_env, (inst + 1) * ...).
    Returns (target, moved, hit_obstacle, hit_agent or None when no agent conflict, CA pairs (B,)).
    """
    num_envs, inst, ids, claim = state.num_envs, state.inst, state.agent_ids, state.claim
    next_cell, blocked, occ = state.next_cell, state.blocked, state.occ
    move = pos * 5 + actions
    target = np.asarray(next_cell[move], dtype=np.int64)
    hit_obstacle = blocked[move]
    moved = target != pos
    hit_agent = None
    ca = np.zeros(num_envs, dtype=np.int64)
    # Edge conflicts: i moves onto j's cell while j moves onto i's.
    other = occ[target]
    swap = moved & (other >= 0)
    if np.count_nonzero(swap):
        swap[swap] = target[other[swap]] == pos[swap]
        if np.count_nonzero(swap):
            ca += np.bincount(inst[swap], minlength=num_envs) // 2
            target[swap] = pos[swap]
            hit_agent = swap
            moved &= ~swap
    # Vertex conflicts: with repeated indices the last write wins, so the others read another id.
    claim[target] = ids
    if np.count_nonzero(claim[target] != ids):
        hit_agent = np.zeros(pos.size, dtype=bool) if hit_agent is None else hit_agent.copy()
        ca += _undo_vertex_conflicts(
            target, pos, hit_agent, claim, state.mark, ids, num_envs, state.cells_per_env
        )
        moved = target != pos
    return target, moved, hit_obstacle, hit_agent, ca


def _undo_vertex_conflicts(
    target: np.ndarray,
    pos: np.ndarray,
    hit_agent: np.ndarray,
    claim: np.ndarray,
    mark: np.ndarray,
    ids: np.ndarray,
    num_envs: int,
    cells_per_env: int,
) -> np.ndarray:
    """Send every mover on a shared cell back, round after round; returns the CA pairs per instance."""
    ca = np.zeros(num_envs, dtype=np.int64)
    while True:  # claim[target] holds the last writer: a cell with 2+ agents has a loser
        shared = target[claim[target] != ids]
        if not shared.size:
            return ca
        mark[shared] = True
        members = np.flatnonzero(mark[target])
        mark[shared] = False
        cells, counts = np.unique(target[members], return_counts=True)
        pairs = counts * (counts - 1) // 2
        if num_envs == 1:
            ca[0] += int(pairs.sum())
        else:
            ca += np.bincount(cells // cells_per_env, weights=pairs, minlength=num_envs).astype(np.int64)
        movers = members[target[members] != pos[members]]
        target[movers] = pos[movers]
        hit_agent[movers] = True
        claim[target] = ids


def episode_metrics(
    on_goal: np.ndarray,
    arrival: np.ndarray,
    t: np.ndarray,
    lower_bound: np.ndarray,
    moves: np.ndarray,
    collisions_agents: np.ndarray,
    collisions_obstacles: np.ndarray,
    goals_reached: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """`METRIC_NAMES` of B instances, each a (B,) float64 array, from (B * M,) agent arrays and (B,) clocks
    and counts (instance b's agents at [b * M, (b + 1) * M)).

    success: 1.0 when every agent is on its goal (the episode terminated), else 0.0.
    agents_on_goal: the share of agents on their goals now (POGEMA's ISR at an episode's end).
    average_steps / makespan: mean / max over agents of the step after which each stayed on its goal
    (unfinished agents count the steps elapsed, i.e. the episode length at its end). Ratios to the
    lower bounds are NaN when the bound is 0. average_moves: mean number of steps in which an agent
    changed cell (its path without waits).
    Lifelong (`LIFELONG_METRIC_NAMES`): goals_reached, the goals the agents reached in all (given
    `goals_reached` (B * M,) per agent; one-shot: the agents on their goals now); goals_per_agent, its
    mean per agent; throughput, goals per step; throughput_per_agent, goals per step and agent.
    """
    b = t.size
    m = on_goal.size // b
    arrival = np.where(on_goal, arrival, np.repeat(t, m)).reshape(b, m)
    lb = np.asarray(lower_bound, dtype=np.float64).reshape(b, m)
    avg, ms = arrival.mean(axis=1), arrival.max(axis=1).astype(np.float64)
    avg_lb, ms_lb = lb.mean(axis=1), lb.max(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        avg_ratio = np.where(avg_lb > 0, avg / avg_lb, np.nan)
        ms_ratio = np.where(ms_lb > 0, ms / ms_lb, np.nan)
    num_on_goal = np.count_nonzero(on_goal.reshape(b, m), axis=1)
    return {
        "success": (num_on_goal == m).astype(np.float64),
        "agents_on_goal": num_on_goal / m,
        "average_steps": avg,
        "makespan": ms,
        "collisions_agents": np.asarray(collisions_agents, dtype=np.float64),
        "collisions_obstacles": np.asarray(collisions_obstacles, dtype=np.float64),
        "average_steps_lb": avg_lb,
        "makespan_lb": ms_lb,
        "average_steps_ratio": avg_ratio,
        "makespan_ratio": ms_ratio,
        "average_moves": moves.reshape(b, m).mean(axis=1),
        "steps": np.asarray(t, dtype=np.float64),
        **lifelong_metrics(
            num_on_goal if goals_reached is None else goals_reached.reshape(b, m).sum(axis=1), t, m
        ),
    }


def lifelong_metrics(goals: np.ndarray, t: np.ndarray, m: int) -> dict[str, np.ndarray]:
    """`LIFELONG_METRIC_NAMES` from (B,) goals reached, clocks and M agents (0 throughput at t = 0)."""
    goals = np.asarray(goals, dtype=np.float64)
    steps = np.maximum(np.asarray(t, dtype=np.float64), 1.0)
    return {
        "goals_reached": goals,
        "goals_per_agent": goals / m,
        "throughput": goals / steps,
        "throughput_per_agent": goals / steps / m,
    }
