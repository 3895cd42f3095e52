"""Field-of-view observations <A, O, H> for all agents at once (paper II-B.1).

Two padded uint8 maps (obstacles, with cells off the map read as obstacles; and agents) are gathered
with one fancy index each over a sliding-window view, which copies every agent's l x l block; the
heuristic block comes the same way from the agent's subgoal slot in the `HeuristicCache`.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .heuristics import HeuristicCache
from .regions import Regions


class FovObserver:
    """Builds the stacked (M, ...) observation arrays of the primitive level."""

    def __init__(
        self,
        obstacles: np.ndarray,
        regions: Regions,
        cache: HeuristicCache,
        goal_cache: HeuristicCache,
        fov: int,
        blocked: np.ndarray,
    ):
        self.fov = fov
        self.radius = r = fov // 2
        self.cache = cache
        self.goal_cache = goal_cache
        self._reach = goal_cache.grow - r
        h, w = obstacles.shape
        self._obstacle_view = sliding_window_view(
            np.pad(obstacles.astype(np.uint8), r, constant_values=1), (fov, fov)
        )
        self.agent_grid = np.zeros((h + 2 * r, w + 2 * r), dtype=np.uint8)
        self._agent_view = sliding_window_view(self.agent_grid, (fov, fov))
        rows, cols = np.divmod(np.arange(h * w), w)
        self._grid_index = (rows + r) * (w + 2 * r) + cols + r  # map cell -> agent_grid flat index
        # A cell's offset inside its region: where its FoV block starts in the region's heuristic slot.
        origin = regions.origin[regions.cell_region_flat]
        self._in_region = (rows - origin[:, 0], cols - origin[:, 1])
        self.mask_table = (~blocked.reshape(h * w, 5)).astype(np.int8)  # stay is always valid

    def place(self, cells: np.ndarray) -> None:
        """Mark the agents on `cells` (at reset)."""
        self.agent_grid[:] = 0
        self.agent_grid.ravel()[self._grid_index[cells]] = 1

    def move(self, old: np.ndarray, new: np.ndarray) -> None:
        """Move the agent marks from `old` to `new` cells (clears first, so rotations are safe)."""
        flat = self.agent_grid.ravel()
        flat[self._grid_index[old]] = 0
        flat[self._grid_index[new]] = 1

    def observe(
        self,
        row: np.ndarray,
        col: np.ndarray,
        cells: np.ndarray,
        slots: np.ndarray,
        goal_mode: np.ndarray,
        goal_origin: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """Stacked observations: agents/obstacles (M, l, l), heuristic (M, 4, l, l), action_mask (M, 5).

        `slots` index the region cache, or the goal cache where `goal_mode`; `goal_origin` (M, 2) is
        the top-left cell of each agent's goal region.
        """
        agents = self._agent_view[row, col]  # a block's top-left in padded coords is the agent's cell
        agents[:, self.radius, self.radius] = 0  # "other agents": the centre is the observer itself
        n_goal = np.count_nonzero(goal_mode)
        if n_goal == 0:
            heuristic = self._region_blocks(slots, cells)
        elif n_goal == len(goal_mode):
            heuristic = self._goal_blocks(slots, row, col, goal_origin)
        else:
            g, r = np.flatnonzero(goal_mode), np.flatnonzero(~goal_mode)
            heuristic = np.empty((len(row), 4, self.fov, self.fov), dtype=np.uint8)
            heuristic[r] = self._region_blocks(slots[r], cells[r])
            heuristic[g] = self._goal_blocks(slots[g], row[g], col[g], goal_origin[g])
        return {
            "agents": agents,
            "obstacles": self._obstacle_view[row, col],
            "heuristic": heuristic,
            "action_mask": self.mask_table[cells],
        }

    def _region_blocks(self, slots: np.ndarray, cells: np.ndarray) -> np.ndarray:
        return self.cache.window_view(self.fov)[slots, self._in_region[0][cells], self._in_region[1][cells]]

    def _goal_blocks(self, slots, row, col, goal_origin) -> np.ndarray:
        view = self.goal_cache.window_view(self.fov)
        return view[slots, row - goal_origin[:, 0] + self._reach, col - goal_origin[:, 1] + self._reach]
