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


@dataclass
class StepEvents:
    """What happened in one primitive step (arrays are (M,), in agent order)."""

    moved: np.ndarray  # the agent changed cell
    hit_obstacle: np.ndarray  # its move left the map or hit an obstacle and was undone
    hit_agent: np.ndarray  # its move was undone by an agent conflict
    arrived: np.ndarray  # it stepped onto its goal this step
    collisions_agents: int  # CA pairs this step
    collisions_obstacles: int  # CO this step

    @property
    def collided(self) -> np.ndarray:
        return self.hit_obstacle | self.hit_agent


class Simulator:
    """Positions, goals and collision resolution for one instance; no observations, no dicts."""

    def __init__(self, instance: Instance):
        self.instance = instance
        self.height, self.width = h, w = instance.shape
        self.num_agents = instance.num_agents
        self.goal = instance.goals[:, 0] * w + instance.goals[:, 1]
        self._ids = np.arange(self.num_agents)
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
        self._claim = np.empty(h * w, dtype=np.int64)  # scratch for vertex-conflict detection
        self._none = np.zeros(self.num_agents, dtype=bool)
        self._none.setflags(write=False)
        self.reset()

    def reset(self) -> None:
        inst = self.instance
        self.pos = inst.starts[:, 0] * self.width + inst.starts[:, 1]
        self.row, self.col = inst.starts[:, 0].copy(), inst.starts[:, 1].copy()
        self.occ = np.full(self.height * self.width, -1, dtype=np.int64)
        self.occ[self.pos] = self._ids
        self.t = 0
        self.on_goal = self.pos == self.goal
        self.num_on_goal = int(np.count_nonzero(self.on_goal))
        self.arrival = np.zeros(self.num_agents, dtype=np.int64)  # valid where on_goal
        self.collisions_agents = 0
        self.collisions_obstacles = 0
        self.moves = np.zeros(self.num_agents, dtype=np.int64)  # steps in which each agent changed cell

    def positions(self) -> np.ndarray:
        """(M, 2) int array of (row, col)."""
        return np.stack([self.row, self.col], axis=1)

    def step(self, actions: np.ndarray) -> StepEvents:
        """Apply one joint action (M,) in {0..4}; resolve collisions; advance time by one."""
        pos = self.pos
        move = pos * 5 + actions
        target = self.next_cell[move]
        hit_obstacle = self.blocked[move]
        moved = target != pos
        hit_agent = self._none  # replaced by a fresh array only when an agent conflict happens
        ca = 0
        # Edge conflicts: i moves onto j's cell while j moves onto i's.
        other = self.occ[target]
        swap = moved & (other >= 0)
        if np.count_nonzero(swap):
            swap[swap] = target[other[swap]] == pos[swap]
            n_swap = np.count_nonzero(swap)
            if n_swap:
                ca += n_swap // 2
                target[swap] = pos[swap]
                hit_agent = swap
                moved &= ~swap
        # Vertex conflicts, undone round after round until none is left. The claim array detects
        # them in O(M): with repeated indices the last write wins, so losers read another id.
        claim = self._claim
        ids = self._ids
        claim[target] = ids
        if np.count_nonzero(claim[target] != ids):
            hit_agent = hit_agent.copy()
            ca += self._undo_vertex_conflicts(target, pos, hit_agent)
            moved = target != pos
        self.occ[pos] = -1
        self.occ[target] = ids
        self.moves += moved
        self.pos = target
        self.row, self.col = np.divmod(target, self.width)
        self.t += 1
        on_goal = target == self.goal
        arrived = on_goal > self.on_goal
        self.arrival[arrived] = self.t
        self.on_goal = on_goal
        self.num_on_goal = int(np.count_nonzero(on_goal))
        co = int(np.count_nonzero(hit_obstacle))
        self.collisions_agents += ca
        self.collisions_obstacles += co
        return StepEvents(moved, hit_obstacle, hit_agent, arrived, ca, co)

    def _undo_vertex_conflicts(self, target: np.ndarray, pos: np.ndarray, hit_agent: np.ndarray) -> int:
        """Send every mover on a shared cell back, repeatedly; returns the CA pairs found."""
        ca = 0
        while True:
            order = np.argsort(target, kind="stable")
            st = target[order]
            dup = st[1:] == st[:-1]
            if not dup.any():
                return ca
            in_group = np.zeros(self.num_agents, dtype=bool)
            in_group[1:] |= dup
            in_group[:-1] |= dup
            _, counts = np.unique(st[in_group], return_counts=True)
            ca += int((counts * (counts - 1) // 2).sum())
            members = order[in_group]
            movers = members[target[members] != pos[members]]
            target[movers] = pos[movers]
            hit_agent[movers] = True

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
        """The paper's IV-A metrics now, plus the lower bounds and the ratios to them.

        success: 1.0 when every agent is on its goal (the episode terminated), else 0.0.
        agents_on_goal: the share of agents on their goals now (POGEMA's ISR at an episode's end).
        average_steps / makespan: mean / max of `arrival_times()` (unfinished agents count the steps
        elapsed, i.e. the episode length at its end). Ratios are NaN when the bound is 0.
        average_moves: mean number of steps in which an agent changed cell (its path without waits).
        """
        arrival = self.arrival_times()
        lb = self.lower_bounds()
        avg, ms = float(arrival.mean()), float(arrival.max())
        avg_lb, ms_lb = float(lb.mean()), float(lb.max())
        return {
            "success": float(self.all_on_goal),
            "agents_on_goal": self.num_on_goal / self.num_agents,
            "average_steps": avg,
            "makespan": ms,
            "collisions_agents": float(self.collisions_agents),
            "collisions_obstacles": float(self.collisions_obstacles),
            "average_steps_lb": avg_lb,
            "makespan_lb": ms_lb,
            "average_steps_ratio": avg / avg_lb if avg_lb > 0 else float("nan"),
            "makespan_ratio": ms / ms_lb if ms_lb > 0 else float("nan"),
            "average_moves": float(self.moves.mean()),
            "steps": float(self.t),
        }
