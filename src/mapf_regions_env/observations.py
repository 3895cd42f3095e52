"""Field-of-view observations <A, O, H> for all agents at once (paper II-B.1).

One padded uint8 grid per instance (obstacles, with cells off the map read as obstacles, and agents
marked apart) is gathered with one fancy index over a sliding-window view, which copies every agent's
l x l block; the heuristic block comes the same way from the agent's subgoal map. `fov_observation`
is that gather for both cores (one instance, or B instances' agents at once).
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .heuristics import HeuristicCache
from .regions import UNREACHABLE, RegionRoutes, Regions

OBSTACLE, AGENT = 1, 2  # the marks of `FovObserver.grid` (0: a free cell)


class FovObserver:
    """Builds the stacked (M, ...) observation arrays of the primitive level of one instance."""

    def __init__(self, obstacles: np.ndarray, cache: HeuristicCache, fov: int, blocked: np.ndarray):
        self.fov = fov
        self.radius = r = fov // 2
        self.cache = cache
        h, w = obstacles.shape
        self.grid = padded_grid(obstacles, r)[None]  # (1, H + 2r, W + 2r), as `fov_observation` reads it
        self._grid_view = sliding_window_view(self.grid, (fov, fov), axis=(1, 2))
        self._static = self.grid.copy()
        rows, cols = np.divmod(np.arange(h * w), w)
        self._grid_index = (rows + r) * (w + 2 * r) + cols + r  # map cell -> grid flat index
        self.mask_table = (~blocked.reshape(h * w, 5)).astype(np.int8)  # stay is always valid
        self._inst = np.zeros(0, dtype=np.int64)

    def place(self, cells: np.ndarray) -> None:
        """Mark the agents on `cells` (at reset)."""
        self.grid[:] = self._static
        self.grid.ravel()[self._grid_index[cells]] = AGENT
        if self._inst.size != cells.size:
            self._inst = np.zeros(cells.size, dtype=np.int64)

    def move(self, old: np.ndarray, new: np.ndarray) -> None:
        """Move the agent marks from `old` to `new` cells (`move_marks`)."""
        move_marks(self.grid.reshape(-1), self._grid_index, old, new)

    def observe(
        self, row: np.ndarray, col: np.ndarray, cells: np.ndarray, slots: np.ndarray, offset: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Stacked observations: agents/obstacles (M, l, l), heuristic (M, 4, l, l), action_mask (M, 5).

        `slots` index each agent's heuristic map in the cache; `offset` (M, 2) added to the agent's
        cell gives its FoV block's top-left inside that map.
        """
        heuristic = self.cache.window_view(self.fov)
        obs = fov_observation(self._grid_view, heuristic, self._inst, row, col, slots, offset, self.radius)
        obs["action_mask"] = self.mask_table[cells]
        return obs


def padded_grid(obstacles: np.ndarray, radius: int) -> np.ndarray:
    """The map padded by `radius` with `OBSTACLE` marks on obstacles and off the map, uint8."""
    return np.pad(obstacles.astype(np.uint8) * OBSTACLE, radius, constant_values=OBSTACLE)


def centre_channels(
    store: np.ndarray, slots: np.ndarray, row: np.ndarray, col: np.ndarray, offset: np.ndarray, radius: int
) -> np.ndarray:
    """(N, 4) heuristic channels at each agent's own cell, the centre of its FoV block (`store`: the
    (S, h, w, 4) maps, `slots` / `offset` as in `fov_observation`)."""
    return store[slots, row + (offset[:, 0] + radius), col + (offset[:, 1] + radius)]


def move_marks(flat_grid: np.ndarray, grid_index: np.ndarray, old: np.ndarray, new: np.ndarray) -> None:
    """Move the `AGENT` marks of a flat grid view from `old` to `new` cells (`grid_index`: cell -> grid
    index); clears first, so rotations are safe."""
    flat_grid[grid_index[old]] = 0
    flat_grid[grid_index[new]] = AGENT


def fov_observation(
    grid_view: np.ndarray,
    heuristic_view: np.ndarray,
    inst: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    slots: np.ndarray,
    offset: np.ndarray,
    radius: int,
) -> dict[str, np.ndarray]:
    """The <A, O, H> blocks of N agents: agents / obstacles (N, l, l) and heuristic (N, 4, l, l).

    grid_view: the l x l windows over (B, H + 2r, W + 2r) grids of `padded_grid` marks plus `AGENT`
    (a block's top-left in padded coordinates is the agent's cell); heuristic_view: the l x l windows
    over the heuristic maps; inst / slots: each agent's grid and map; offset (N, 2): added to the
    agent's cell, its block's top-left inside its map.
    """
    cells = grid_view[inst, row, col]
    agents = cells >> 1
    agents[:, radius, radius] = 0  # "other agents": the centre is the observer itself
    return {
        "agents": agents,
        "obstacles": cells & OBSTACLE,
        "heuristic": heuristic_view[slots, row + offset[:, 0], col + offset[:, 1]],
    }


class RegionObserver:
    """The upper level's triad <N, T, H~> over the k x k regions centred on each agent's region (II-A.1).

    The heuristic and off-map channels of an agent depend only on its goal (the `routes`), its region
    and its part, so they are kept between calls and rebuilt only for the agents whose region, part
    or goal changed (an options step moves few agents across a border); the counts are rebuilt every
    call."""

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
            changed |= kept["goal"] != routes.goal_cell  # a lifelong agent's new goal: a new route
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
        kept["goal"] = routes.goal_cell.copy()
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
