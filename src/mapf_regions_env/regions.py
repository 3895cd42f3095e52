"""The region partition and the region graph (paper II-A).

The map is cut into rectangles of `region_size` = (H_r, W_r) cells, row-major; when the map size is
not a multiple of the region size, the last region row / column is smaller. Directions follow the
primitive actions: 1 up, 2 down, 3 left, 4 right (0 means "stay in this region: head for the goal").

A region edge r -> r' exists only where an agent can actually cross: a free cell of r next to a free
cell of r' across their shared border. Crossings are grouped by the 4-connected component they lie in,
so that routing for an agent uses only borders its own component reaches (matters on maps with
disconnected pockets, e.g. MovingAI maps).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from .instances import as_shape

# (drow, dcol) for actions/directions 0 stay, 1 up, 2 down, 3 left, 4 right.
DELTAS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
OPPOSITE = np.array([0, 2, 1, 4, 3], dtype=np.int64)
UNREACHABLE = np.iinfo(np.int32).max


class Regions:
    """Partition of an (H, W) map into regions, with the crossings between neighbouring regions."""

    def __init__(self, obstacles: np.ndarray, region_size: int | tuple[int, int], components: np.ndarray):
        self.shape = h, w = obstacles.shape
        self.region_shape = hr, wr = as_shape(region_size, "region_size")
        self.grid_shape = nr, nc = -(-h // hr), -(-w // wr)
        self.num_regions = n = nr * nc
        rows = np.arange(h) // hr
        cols = np.arange(w) // wr
        self.cell_region = (rows[:, None] * nc + cols[None, :]).astype(np.int32)
        self.cell_region_flat = self.cell_region.ravel()
        gr, gc = np.divmod(np.arange(n), nc)
        self.origin = np.stack([gr * hr, gc * wr], axis=1)  # top-left cell of each region
        self.extent = np.stack([np.minimum(hr, h - gr * hr), np.minimum(wr, w - gc * wr)], axis=1)
        # neighbour[r, d]: the region in direction d (d = 0 is r itself), -1 off the grid.
        nbr = np.stack([gr, gr - 1, gr + 1, gr, gr], axis=1), np.stack([gc, gc, gc, gc - 1, gc + 1], axis=1)
        inside = (nbr[0] >= 0) & (nbr[0] < nr) & (nbr[1] >= 0) & (nbr[1] < nc)
        self.neighbor = np.where(inside, nbr[0] * nc + nbr[1], -1).astype(np.int64)
        self._find_crossings(~obstacles, components)
        self._edges_by_label: dict[int, np.ndarray] = {}
        self._graph_by_label: dict[int, csr_matrix] = {}

    def _find_crossings(self, free: np.ndarray, components: np.ndarray) -> None:
        """List every border crossing as (region, direction, target cell, component label)."""
        h, w = self.shape
        hr, wr = self.region_shape
        nc = self.grid_shape[1]
        src, dirs, target, label = [], [], [], []
        # Vertical moves across horizontal borders: row b (bottom of a region row) to b + 1.
        b = np.arange(hr - 1, h - 1, hr)
        bi, cc = np.nonzero(free[b] & free[b + 1])
        top = (b[bi] // hr) * nc + cc // wr
        src += [top, top + nc]
        dirs += [np.full(top.size, 2), np.full(top.size, 1)]
        target += [(b[bi] + 1) * w + cc, b[bi] * w + cc]
        label += [components[b[bi], cc]] * 2
        # Horizontal moves across vertical borders: column b (right edge of a region column) to b + 1.
        b = np.arange(wr - 1, w - 1, wr)
        rr, bi = np.nonzero(free[:, b] & free[:, b + 1])
        left = (rr // hr) * nc + b[bi] // wr
        src += [left, left + 1]
        dirs += [np.full(left.size, 4), np.full(left.size, 3)]
        target += [rr * w + b[bi] + 1, rr * w + b[bi]]
        label += [components[rr, b[bi]]] * 2
        src, dirs, target, label = (np.concatenate(x).astype(np.int64) for x in (src, dirs, target, label))
        key = src * 5 + dirs
        order = np.argsort(key, kind="stable")
        self.crossing_key = key[order]  # region * 5 + direction, sorted
        self.crossing_target = target[order]  # flat cell in the neighbouring region
        self.crossing_label = label[order]
        self.crossing_ptr = np.searchsorted(self.crossing_key, np.arange(self.num_regions * 5 + 1))
        self.edges = np.zeros((self.num_regions, 5), dtype=bool)
        self.edges.ravel()[self.crossing_key] = True

        # Subgoal goal sets: the crossing cells, less the dead ends (a cell whose only free
        # neighbours lie back in the origin region; stepping there only leads back), unless every
        # crossing of that border is one.
        src_region = self.crossing_key // 5
        r, c = np.divmod(self.crossing_target, w)
        onward = np.zeros(r.size, dtype=bool)
        for dr, dc in DELTAS[1:]:
            nr, nc_ = r + dr, c + dc
            inside = (nr >= 0) & (nr < h) & (nc_ >= 0) & (nc_ < w)
            nr, nc_ = np.where(inside, nr, 0), np.where(inside, nc_, 0)
            onward |= inside & free[nr, nc_] & (self.cell_region[nr, nc_] != src_region)
        any_onward = np.zeros(self.num_regions * 5, dtype=bool)
        any_onward[self.crossing_key[onward]] = True
        keep = onward | ~any_onward[self.crossing_key]
        self.goal_target = self.crossing_target[keep]
        self.goal_ptr = np.searchsorted(self.crossing_key[keep], np.arange(self.num_regions * 5 + 1))

    def crossing_cells(self, region: int, direction: int) -> np.ndarray:
        """Flat cells of the neighbour in `direction` that an agent in `region` can step onto."""
        k = region * 5 + direction
        return self.crossing_target[self.crossing_ptr[k] : self.crossing_ptr[k + 1]]

    def subgoal_cells(self, region: int, direction: int) -> np.ndarray:
        """The goal set of the subgoal region -> its neighbour in `direction`: crossing cells that
        lead on into the neighbour (all crossing cells if none does)."""
        k = region * 5 + direction
        return self.goal_target[self.goal_ptr[k] : self.goal_ptr[k + 1]]

    def edges_for(self, label: int) -> np.ndarray:
        """(num_regions, 5) bool: edges whose crossings lie in component `label`."""
        edges = self._edges_by_label.get(label)
        if edges is None:
            edges = np.zeros((self.num_regions, 5), dtype=bool)
            edges.ravel()[self.crossing_key[self.crossing_label == label]] = True
            self._edges_by_label[label] = edges
        return edges

    def distances_to(self, label: int, goal_regions: np.ndarray) -> np.ndarray:
        """(len(goal_regions), num_regions) int32 region-graph hop counts to each goal region.

        Uses only the edges of component `label`; UNREACHABLE where no such route exists.
        """
        graph = self._graph_by_label.get(label)
        if graph is None:
            edges = self.edges_for(label)
            r, d = np.nonzero(edges[:, 1:])
            dst = self.neighbor[r, d + 1]
            graph = csr_matrix((np.ones(r.size), (r, dst)), shape=(self.num_regions,) * 2)
            self._graph_by_label[label] = graph
        # Crossings are symmetric, so distances from the goal equal distances to it.
        dist = shortest_path(graph, unweighted=True, indices=np.asarray(goal_regions), directed=True)
        dist = np.atleast_2d(dist)
        return np.where(np.isfinite(dist), dist, UNREACHABLE).astype(np.int32)


class RegionRoutes:
    """Routing tables toward each agent's goal region, over the edges of the goal's component."""

    def __init__(self, regions: Regions, goal_cells: np.ndarray, components: np.ndarray):
        self.regions = regions
        n = regions.num_regions
        self.goal_region = regions.cell_region_flat[goal_cells].astype(np.int64)
        goal_label = components.ravel()[goal_cells]
        labels, self.label_index = np.unique(goal_label, return_inverse=True)
        self.edges = np.stack([regions.edges_for(int(lab)) for lab in labels])  # (labels, n, 5)
        pairs, self.row = np.unique(self.label_index * n + self.goal_region, return_inverse=True)
        self.dist = np.empty((pairs.size, n), dtype=np.int32)
        pair_label, pair_goal = np.divmod(pairs, n)
        for li, lab in enumerate(labels):
            sel = np.flatnonzero(pair_label == li)
            self.dist[sel] = regions.distances_to(int(lab), pair_goal[sel])

    def edge_mask(self, agents: np.ndarray, region: np.ndarray) -> np.ndarray:
        """(k, 5) bool: directions from `region` that the agents' components can cross."""
        return self.edges[self.label_index[agents], region]

    def distance(self, agents: np.ndarray, region: np.ndarray) -> np.ndarray:
        """Region-graph hop count from `region` (broadcastable against agents) to each goal region."""
        row = self.row[agents]
        return self.dist[row.reshape(row.shape + (1,) * (np.ndim(region) - row.ndim)), region]
