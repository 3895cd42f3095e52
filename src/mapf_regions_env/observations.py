"""Field-of-view observations <A, O, H> for all agents at once (paper II-B.1).

Two padded uint8 maps (obstacles, with cells off the map read as obstacles; and agents) are gathered
with one fancy index each over a sliding-window view, which copies every agent's l x l block; the
heuristic block comes the same way from the agent's subgoal slot in the `HeuristicCache`.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .heuristics import HeuristicCache
from .regions import UNREACHABLE, RegionRoutes, Regions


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


class RegionObserver:
    """The upper level's triad <N, T, H~> over the k x k regions centred on each agent's region (II-A.1).

    The heuristic and off-map channels of an agent depend only on its goal (the `routes`), its region
    and its part, so they are kept between calls and rebuilt only for the agents whose region or part
    changed (an options step moves few agents across a border); the counts are rebuilt every call."""

    def __init__(self, regions: Regions, view: int = 5):
        self.regions = regions
        self.view = view
        self.half = view // 2
        nr, nc = regions.grid_shape
        ids = np.pad(np.arange(regions.num_regions).reshape(nr, nc), self.half, constant_values=-1)
        self._ids_view = sliding_window_view(ids, (view, view))  # [gr, gc] -> region ids around
        self._kept: dict | None = None  # the last call's routes, region, part and per-agent channels

    def observe(
        self,
        region: np.ndarray,
        target: np.ndarray,
        heading_out: np.ndarray,
        routes: RegionRoutes,
        part: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """agents (M, k, k): agents now in each region; targets (M, k, k): agents heading into it
        (next region != own region); heuristic (M, 4, k, k): moving up/down/left/right from that region
        is the env's own route choice toward the agent's goal part, one hop closer with the crossings
        nearest the goal (`RegionRoutes.next_edges`; from the agent's own `part` at the centre, from the
        region's part closest to the goal elsewhere); off_map (M, k, k): 1 outside the region grid."""
        n = self.regions.num_regions
        counts = np.bincount(region, minlength=n)
        incoming = np.bincount(target[heading_out], minlength=n)
        kept = self._kept
        if (
            kept is None
            or kept["routes"] is not routes
            or kept["region"].shape != region.shape
            or (kept["part"] is None) != (part is None)
        ):
            rows = None  # everyone
        else:
            changed = kept["region"] != region
            if part is not None:
                changed |= kept["part"] != part
            rows = np.flatnonzero(changed)
        if rows is None:
            safe, off, heuristic = self._static(np.arange(region.size), region, routes, part)
            kept = self._kept = {"routes": routes, "safe": safe, "off": off, "heuristic": heuristic}
        elif rows.size:
            sub = None if part is None else part[rows]
            safe, off, heuristic = self._static(rows, region[rows], routes, sub)
            kept["safe"][rows], kept["off"][rows], kept["heuristic"][rows] = safe, off, heuristic
        kept["region"] = np.array(region, copy=True)
        kept["part"] = None if part is None else np.array(part, copy=True)
        safe, off = kept["safe"], kept["off"]
        return {
            "agents": np.where(off, 0, counts[safe]).astype(np.int32),
            "targets": np.where(off, 0, incoming[safe]).astype(np.int32),
            "heuristic": kept["heuristic"].copy(),
            "off_map": off.astype(np.uint8),
        }

    def _static(
        self, agents: np.ndarray, region: np.ndarray, routes: RegionRoutes, part: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(region ids with 0 off the map (k, v, v), off-map (k, v, v), heuristic (k, 4, v, v)) of
        `agents` in `region` (and `part`)."""
        gr, gc = np.divmod(region, self.regions.grid_shape[1])
        ids = self._ids_view[gr, gc]  # (k, v, v)
        off = ids < 0
        safe = np.where(off, 0, ids)
        agents_ = agents[:, None, None]
        parts = routes.representative(agents_, safe)
        valid = ~off & (routes.region_distance(agents_, safe) < UNREACHABLE)
        if part is not None:
            parts[:, self.half, self.half] = part
            valid[:, self.half, self.half] = True
        dist = routes.distance(agents_, parts)  # (k, v, v)
        _, nbr_hops, cost = routes.next_edges(agents_, parts)  # (k, v, v, 4)
        # the directions the env's own rule draws from there: a hop closer, crossings nearest the goal
        best = cost.min(axis=-1, keepdims=True)
        lower = (cost == best) & (nbr_hops < dist[..., None]) & valid[..., None]
        return safe, off, np.moveaxis(lower, -1, 1).astype(np.uint8)
