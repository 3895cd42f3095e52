"""The region partition and the region-part graph (paper II-A).

The map is cut into rectangles of `region_size` = (H_r, W_r) cells, row-major; when the map size is
not a multiple of the region size, the last region row / column is smaller. Directions follow the
primitive actions: 1 up, 2 down, 3 left, 4 right (0 means "stay here: head for the goal").

A region's free cells fall into **parts**: the 4-connected components of the region's own cells (a
wall through a region splits it in two; a pocket that opens only onto a neighbouring region is a
part of its own). Parts are the nodes of the routing graph: part p has an edge to part q of the
neighbouring region in direction d where a free cell of p lies next to a free cell of q across the
border. An agent always stands in exactly one part, and can walk from any cell of its part to any
crossing of that part without leaving the region, so a route of parts is always walkable; a region
edge in direction d (the options level's action) exists for an agent where its own part has one.
Edges join cells of one 4-connected component, so routes never mix components.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components, shortest_path

from .instances import as_shape

# (drow, dcol) for actions/directions 0 stay, 1 up, 2 down, 3 left, 4 right.
DELTAS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)
OPPOSITE = np.array([0, 2, 1, 4, 3], dtype=np.int64)
UNREACHABLE = np.iinfo(np.int32).max
ROUTE_BATCH_CELLS = 2**22  # hop counts per shortest-path batch (its float64 output is 8 bytes each)


class Regions:
    """Partition of an (H, W) map into regions and their parts, with the crossings between them."""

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
        # neighbor[r, d]: the region in direction d (d = 0 is r itself), -1 off the grid.
        nbr = np.stack([gr, gr - 1, gr + 1, gr, gr], axis=1), np.stack([gc, gc, gc, gc - 1, gc + 1], axis=1)
        inside = (nbr[0] >= 0) & (nbr[0] < nr) & (nbr[1] >= 0) & (nbr[1] < nc)
        self.neighbor = np.where(inside, nbr[0] * nc + nbr[1], -1).astype(np.int64)
        free = ~obstacles
        self._find_parts(free, components)
        self._find_crossings(free)

    def _find_parts(self, free: np.ndarray, components: np.ndarray) -> None:
        """Label the parts: connected components of the grid graph without its cross-border edges."""
        h, w = self.shape
        hr, wr = self.region_shape
        idx = np.arange(h * w).reshape(h, w)
        right = free[:, :-1] & free[:, 1:] & ((np.arange(w - 1) % wr) != wr - 1)[None, :]
        down = free[:-1, :] & free[1:, :] & ((np.arange(h - 1) % hr) != hr - 1)[:, None]
        a = np.concatenate([idx[:, :-1][right], idx[:-1, :][down]])
        b = np.concatenate([idx[:, 1:][right], idx[1:, :][down]])
        graph = sparse.csr_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(h * w, h * w))
        _, labels = connected_components(graph, directed=False)
        flat_free = free.ravel()
        uniq, part = np.unique(labels[flat_free], return_inverse=True)
        self.num_parts = uniq.size
        self.cell_part = np.full(h * w, -1, dtype=np.int64)
        self.cell_part[flat_free] = part
        first = np.zeros(uniq.size, dtype=np.int64)  # one cell of each part
        first[part[::-1]] = np.flatnonzero(flat_free)[::-1]
        self.part_region = self.cell_region_flat[first].astype(np.int64)
        self.part_component = components.ravel()[first].astype(np.int64)
        order = np.argsort(self.part_region, kind="stable")
        self.region_parts_ptr = np.searchsorted(self.part_region[order], np.arange(self.num_regions + 1))
        # region_members[r]: r's parts in ascending order, padded with the sentinel part num_parts
        counts = np.diff(self.region_parts_ptr)
        width = max(1, int(counts.max(initial=0)))
        slot = np.arange(order.size) - self.region_parts_ptr[self.part_region[order]]
        self.region_members = np.full((self.num_regions, width), self.num_parts, dtype=np.int64)
        self.region_members[self.part_region[order], slot] = order

    def _find_crossings(self, free: np.ndarray) -> None:
        """List every border crossing (source cell, direction, target cell), grouped into part edges."""
        h, w = self.shape
        hr, wr = self.region_shape
        src, dirs, target = [], [], []
        # Vertical moves across horizontal borders: row b (bottom of a region row) to b + 1.
        b = np.arange(hr - 1, h - 1, hr)
        bi, cc = np.nonzero(free[b] & free[b + 1])
        top, bottom = b[bi] * w + cc, (b[bi] + 1) * w + cc
        src += [top, bottom]
        dirs += [np.full(top.size, 2), np.full(top.size, 1)]
        target += [bottom, top]
        # Horizontal moves across vertical borders: column b (right edge of a region column) to b + 1.
        b = np.arange(wr - 1, w - 1, wr)
        rr, bi = np.nonzero(free[:, b] & free[:, b + 1])
        left, right = rr * w + b[bi], rr * w + b[bi] + 1
        src += [left, right]
        dirs += [np.full(left.size, 4), np.full(left.size, 3)]
        target += [right, left]
        src, dirs, target = (np.concatenate(x).astype(np.int64) for x in (src, dirs, target))
        sp, tp = self.cell_part[src], self.cell_part[target]
        # part edges (p, d, q), sorted; each crossing belongs to one
        pn = max(self.num_parts, 1)
        key = (sp * 5 + dirs) * pn + tp
        order = np.argsort(key, kind="stable")
        key, self.crossing_source, self.crossing_target = key[order], src[order], target[order]
        self.crossing_dir = dirs[order]
        edge_key, first, self.crossing_edge = np.unique(key, return_index=True, return_inverse=True)
        self.num_edges = edge_key.size
        self.edge_src = edge_key // (5 * pn)
        self.edge_dir = (edge_key // pn) % 5
        self.edge_dst = edge_key % pn
        self.edge_ptr = np.append(first, key.size)  # crossings of edge e: [edge_ptr[e], edge_ptr[e + 1])
        # edge_box[e]: (min row, max row, min col, max col) of e's target cells (a segment of one border)
        tr, tc = np.divmod(self.crossing_target, w)
        self.edge_box = np.zeros((self.num_edges, 4), dtype=np.int64)
        if self.num_edges:
            ops = [(tr, np.minimum), (tr, np.maximum), (tc, np.minimum), (tc, np.maximum)]
            for j, (x, op) in enumerate(ops):
                self.edge_box[:, j] = op.reduceat(x, first)
        # region edges: some part of r has an edge in direction d
        self.edges = np.zeros((self.num_regions, 5), dtype=bool)
        self.edges[self.part_region[self.edge_src], self.edge_dir] = True
        self.part_edges = np.zeros((self.num_parts, 5), dtype=bool)
        self.part_edges[self.edge_src, self.edge_dir] = True
        # edges of (part, direction), padded: seg[p, d - 1, :] lists them (-1 after the last)
        seg_key = self.edge_src * 4 + self.edge_dir - 1
        counts = np.bincount(seg_key, minlength=self.num_parts * 4)
        width = max(1, int(counts.max(initial=0)))
        start = np.searchsorted(seg_key, np.arange(self.num_parts * 4))
        pos = np.arange(self.num_edges) - start[seg_key]
        self.direction_edges = np.full((self.num_parts * 4, width), -1, dtype=np.int64)
        self.direction_edges[seg_key, pos] = np.arange(self.num_edges)
        self.direction_edges = self.direction_edges.reshape(self.num_parts, 4, width)
        dst = np.append(self.edge_dst, self.num_parts)  # -1 (no edge) -> the sentinel part num_parts
        self.direction_dst = dst[self.direction_edges]
        adj = np.unique(self.edge_src * pn + self.edge_dst)
        self.adjacent_key = adj  # sorted p * num_parts + q for every pair of adjacent parts

    # ------------------------------------------------------------- queries
    def crossing_cells(self, region: int, direction: int) -> np.ndarray:
        """Flat cells of the neighbour in `direction` that an agent in `region` can step onto."""
        sel = (self.part_region[self.edge_src[self.crossing_edge]] == region) & (
            self.crossing_dir == direction
        )
        return np.sort(self.crossing_target[sel])

    def edge_cells(self, edge: int) -> np.ndarray:
        """Target cells of part edge `edge`: the cells of its destination part its source steps onto."""
        return self.crossing_target[self.edge_ptr[edge] : self.edge_ptr[edge + 1]]

    def part_graph(self) -> sparse.csr_matrix:
        n = self.num_parts
        return sparse.csr_matrix((np.ones(self.num_edges), (self.edge_src, self.edge_dst)), shape=(n, n))

    def adjacent(self, parts: np.ndarray, others: np.ndarray) -> np.ndarray:
        """Whether each pair (parts, others) (broadcast) are neighbouring parts; -1 in `others` is never."""
        key = np.asarray(parts) * max(self.num_parts, 1) + np.asarray(others)
        i = np.searchsorted(self.adjacent_key, key)
        i = np.minimum(i, max(self.adjacent_key.size - 1, 0))
        hit = self.adjacent_key[i] == key if self.adjacent_key.size else np.zeros(key.shape, dtype=bool)
        return hit & (np.asarray(others) >= 0)


class RegionRoutes:
    """Part-graph hop counts toward each agent's goal part, and the next part in each direction.

    Among the edges with the fewest hops left, routes prefer the one whose crossings lie nearest the
    goal in a straight line (squared Euclidean distance from the goal to the crossings' border
    segment): hop counts alone tie between many region routes, and this keeps the route near the
    line to the goal, where a 4-connected walk through the regions loses least. The hop count still
    drops by one at every step of the route.

    One row of hop counts per goal part some agent heads for, computed when first needed; rows no
    agent reads any more are reused before the store grows, so it holds about twice the goal parts
    in use at most (and never more rows than parts). The distances from the goals to the crossings
    are computed from the edges' border segments when read, never stored per agent and edge."""

    def __init__(self, regions: Regions, goal_cells: np.ndarray):
        self.regions = regions
        self.goal_cell = np.array(goal_cells, dtype=np.int64)  # a copy: `set_goals` writes it
        self.scale = regions.shape[0] ** 2 + regions.shape[1] ** 2 + 1  # > any squared distance
        self.goal_region = regions.cell_region_flat[self.goal_cell].astype(np.int64)
        self.goal_part = regions.cell_part[self.goal_cell]
        self.goal_rc = np.stack(np.divmod(self.goal_cell, regions.shape[1]), axis=1)
        self._edge_box = np.concatenate([regions.edge_box, np.zeros((1, 4), dtype=np.int64)])
        # part_row[p]: the row of hop counts toward goal part p (-1: none); each row has a spare
        # last column (the sentinel part num_parts: missing edges, padding), always UNREACHABLE
        self.part_row = np.full(regions.num_parts, -1, dtype=np.int64)
        self.row_part = np.zeros(0, dtype=np.int64)
        self.num_rows = 0
        self._dist_ext = np.zeros((0, regions.num_parts + 1), dtype=np.int32)
        self._add_goal_parts(np.unique(self.goal_part))
        self.row = self.part_row[self.goal_part]

    @property
    def dist(self) -> np.ndarray:
        """(rows, parts) hop counts from every part to each row's goal part (a view)."""
        return self._dist_ext[: self.num_rows, :-1]

    def _reserve(self, k: int) -> None:
        """Room for `k` more rows: first reuse the rows no agent reads, then grow the store."""
        if self.num_rows + k <= self._dist_ext.shape[0]:
            return
        live = self.part_row[self.goal_part]  # the rows of the goal parts agents head for now
        used = np.zeros(self.num_rows, dtype=bool)
        used[live[live >= 0]] = True
        if np.count_nonzero(used) < self.num_rows:  # compact: the live rows move to the front
            keep = np.flatnonzero(used)
            self.part_row[self.row_part[: self.num_rows][~used]] = -1
            self._dist_ext[: keep.size] = self._dist_ext[keep]
            self.row_part[: keep.size] = self.row_part[keep]
            self.part_row[self.row_part[: keep.size]] = np.arange(keep.size)
            self.row = self.part_row[self.goal_part]
            self.num_rows = keep.size
        if self.num_rows + k > self._dist_ext.shape[0]:
            size = min(max(2 * (self.num_rows + k), 8), self.regions.num_parts)
            size = max(size, self.num_rows + k)
            grown = np.empty((size, self._dist_ext.shape[1]), dtype=np.int32)
            grown[: self.num_rows] = self._dist_ext[: self.num_rows]
            self._dist_ext = grown
            parts = np.zeros(size, dtype=np.int64)
            parts[: self.num_rows] = self.row_part[: self.num_rows]
            self.row_part = parts

    def _add_goal_parts(self, goal_parts: np.ndarray) -> None:
        """Rows of hop counts for new goal parts (unique), in batches that bound the temporaries."""
        regions = self.regions
        k = goal_parts.size
        self._reserve(k)
        start = self.num_rows
        out = self._dist_ext[start : start + k]
        out[:, -1] = UNREACHABLE
        if regions.num_edges:
            graph = regions.part_graph()
            step = max(1, ROUTE_BATCH_CELLS // max(regions.num_parts, 1))
            for i in range(0, k, step):
                # the part graph is symmetric: hops from the goal part equal hops to it
                d = shortest_path(graph, unweighted=True, directed=True, indices=goal_parts[i : i + step])
                d[~np.isfinite(d)] = UNREACHABLE
                out[i : i + step, :-1] = d
        else:
            out[:, :-1] = UNREACHABLE
            out[np.arange(k), goal_parts] = 0
        self.part_row[goal_parts] = np.arange(start, start + k)
        self.row_part[start : start + k] = goal_parts
        self.num_rows = start + k

    def set_goals(self, agents: np.ndarray, cells: np.ndarray) -> None:
        """New goal cells for `agents` (lifelong episodes): their goal regions, parts and rows of hop
        counts (a goal part's row is computed the first time an agent needs it)."""
        agents = np.asarray(agents, dtype=np.int64)
        cells = np.asarray(cells, dtype=np.int64)
        regions = self.regions
        self.goal_cell[agents] = cells
        self.goal_rc[agents] = np.stack(np.divmod(cells, regions.shape[1]), axis=1)
        self.goal_region[agents] = regions.cell_region_flat[cells]
        part = regions.cell_part[cells]
        self.goal_part[agents] = part
        new = np.unique(part[self.part_row[part] < 0])
        if new.size:
            self._add_goal_parts(new)
        self.row[agents] = self.part_row[part]

    def distance(self, agents: np.ndarray, part: np.ndarray) -> np.ndarray:
        """Part-graph hop count from `part` (broadcastable against agents) to each agent's goal part."""
        row = self._row(agents, part)
        return self._dist_ext[row, part]

    def _closest(self, agents: np.ndarray, region: np.ndarray) -> np.ndarray:
        """hops * (num_parts + 1) + part of the part of `region` closest to each agent's goal part
        (ties: lowest index; a region without parts: UNREACHABLE hops and the sentinel part)."""
        members = self.regions.region_members[region]  # (..., L)
        row = self._row(agents, region)[..., None]
        hops = self._dist_ext[row, members].astype(np.int64)
        return (hops * (self.regions.num_parts + 1) + members).min(axis=-1)

    def region_distance(self, agents: np.ndarray, region: np.ndarray) -> np.ndarray:
        """Hops from the closest part of `region` (broadcastable against agents) to the goal part."""
        return (self._closest(agents, region) // (self.regions.num_parts + 1)).astype(np.int32)

    def representative(self, agents: np.ndarray, region: np.ndarray) -> np.ndarray:
        """The part of `region` closest to each agent's goal part (0 for a region without parts)."""
        part = self._closest(agents, region) % (self.regions.num_parts + 1)
        return np.where(part == self.regions.num_parts, 0, part)

    def next_edges(self, agents: np.ndarray, part: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(edge, hops, cost), each (..., 4): for each direction 1..4, the part edge out of `part` with
        the lowest route cost = hops * `scale` + the squared distance from the agent's goal to the
        edge's crossings (hops: from the edge's destination to the goal part), with its hop count and
        cost (-1, UNREACHABLE and >= UNREACHABLE * scale where there is no edge)."""
        reg = self.regions
        cand = reg.direction_edges[part]  # (..., 4, L)
        row = self.row[agents] if np.ndim(part) == 1 else self._row(agents, part)
        # destinations, with the sentinel column num_parts (always UNREACHABLE) for missing edges
        dst = reg.direction_dst[part]
        hops = self._dist_ext.ravel()[row[..., None, None] * self._dist_ext.shape[1] + dst]
        agent = np.asarray(agents).reshape(row.shape)[..., None, None]
        # squared distance from the goal to each edge's border segment (0 for a missing edge, -1)
        box = self._edge_box[cand]  # (..., 4, L, 4); edge -1 reads the spare last row
        gr, gc = self.goal_rc[agent, 0], self.goal_rc[agent, 1]
        dr = np.maximum(np.maximum(box[..., 0] - gr, gr - box[..., 1]), 0)
        dc = np.maximum(np.maximum(box[..., 2] - gc, gc - box[..., 3]), 0)
        gap = np.where(cand >= 0, dr * dr + dc * dc, 0)
        cost = hops.astype(np.int64) * self.scale + gap
        if cand.shape[-1] == 1:
            return cand[..., 0], hops[..., 0], cost[..., 0]
        flat = np.argmin(cost, axis=-1).ravel() + np.arange(0, cost.size, cand.shape[-1])
        return tuple(x.ravel()[flat].reshape(cand.shape[:-1]) for x in (cand, hops, cost))

    def _row(self, agents: np.ndarray, other: np.ndarray) -> np.ndarray:
        row = self.row[agents]
        return row.reshape(row.shape + (1,) * (np.ndim(other) - row.ndim))
