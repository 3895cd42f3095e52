"""Field-of-view observations <A, O, H> for all agents at once (paper II-B.1).

Two padded uint8 maps (obstacles, with cells off the map read as obstacles; and agents) are gathered
with one fancy index each over a sliding-window view, which copies every agent's l x l block; the
heuristic block comes the same way from the agent's subgoal slot in the `HeuristicCache`.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .heuristics import HeuristicCache


class FovObserver:
    """Builds the stacked (M, ...) observation arrays of the primitive level."""

    def __init__(self, obstacles: np.ndarray, cache: HeuristicCache, fov: int, blocked: np.ndarray):
        self.fov = fov
        self.radius = r = fov // 2
        self.cache = cache
        h, w = obstacles.shape
        self._obstacle_view = sliding_window_view(
            np.pad(obstacles.astype(np.uint8), r, constant_values=1), (fov, fov)
        )
        self.agent_grid = np.zeros((h + 2 * r, w + 2 * r), dtype=np.uint8)
        self._agent_view = sliding_window_view(self.agent_grid, (fov, fov))
        rows, cols = np.divmod(np.arange(h * w), w)
        self._grid_index = (rows + r) * (w + 2 * r) + cols + r  # map cell -> agent_grid flat index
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
        self, row: np.ndarray, col: np.ndarray, cells: np.ndarray, slots: np.ndarray, offset: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Stacked observations: agents/obstacles (M, l, l), heuristic (M, 4, l, l), action_mask (M, 5).

        `slots` index each agent's heuristic map in the cache; `offset` (M, 2) added to the agent's
        cell gives its FoV block's top-left inside that map.
        """
        agents = self._agent_view[row, col]  # a block's top-left in padded coords is the agent's cell
        agents[:, self.radius, self.radius] = 0  # "other agents": the centre is the observer itself
        heuristic = self.cache.window_view(self.fov)[slots, row + offset[:, 0], col + offset[:, 1]]
        return {
            "agents": agents,
            "obstacles": self._obstacle_view[row, col],
            "heuristic": heuristic,
            "action_mask": self.mask_table[cells],
        }
