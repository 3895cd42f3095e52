"""Heuristic maps (paper Fig. 4): four boolean channels per cell, "moving up/down/left/right lowers
the BFS distance to the subgoal set".

A subgoal is identified by an integer key:
- `e` < `regions.num_edges`: the part edge e = (p, d, q) of the region graph; the goal set is the
  cells of q that cells of p step onto across the border, and the distance is measured **inside
  part p** (paths never leave the agent's region, so following the channels always ends in q);
- `num_edges + cell`: the goal vertex `cell` (flat index), measured inside the goal's part, or with
  `reach` > 0 (see `EnvConfig.goal_approach`) inside the goal part and the parts next to it.

With `fence` (see `EnvConfig.leave_part_farther`) the distance is infinite outside the domain: a free
cell just outside it, next to a domain cell, points back at that cell, so stepping out of the domain
reads as a step away from the subgoal, as any step away does on a flat map (without it such a step
has no channel either way and a controller cannot tell it from waiting). The goal set of a part edge
(the border cells of the next region) is no fence source: the agent only crosses it, and the cells
past it stay blank, so a one-cell crossing never looks like a lone target (a goal vertex).

Each map is stored over its origin region grown by the FoV radius plus `reach` (one slot shape for
all keys, zeros outside the domain and its fence). Most maps come from one bit-parallel BFS batched
over many keys in windows = the domain's bounding box grown by one cell (one 64-bit word per window
row); domains wider than a word (large regions, flat mode) use scipy's BFS. Every result is exact:
the domain and its fence lie inside its window.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order, dijkstra

from .graph import grid_graph
from .regions import Regions

INF = np.iinfo(np.int32).max
_ONE, _ZERO = np.uint64(1), np.uint64(0)
_LOW = np.array([(1 << n) - 1 for n in range(65)], dtype=np.uint64)  # _LOW[n]: the n lowest bits set
CHUNK_BYTES = 32 * 2**20  # maps computed per batch, so that temporaries stay small


def _unpack(words: np.ndarray, width: int) -> np.ndarray:
    """(..., width) uint8 bits of uint64 words, bit 0 first."""
    bits = np.unpackbits(
        np.ascontiguousarray(words).view(np.uint8).reshape(*words.shape, 8), axis=-1, bitorder="little"
    )
    return bits[..., :width]


def _pack(bits: np.ndarray) -> np.ndarray:
    """(..., <= 64) bool -> (...) uint64 words, column j in bit j."""
    pad = np.zeros((*bits.shape[:-1], 64), dtype=bool)
    pad[..., : bits.shape[-1]] = bits
    return np.packbits(pad, axis=-1, bitorder="little").view(np.uint64)[..., 0]


class HeuristicCache:
    """Lazily computed, bounded store of 4-channel heuristic maps, one slot per subgoal key."""

    def __init__(
        self,
        obstacles: np.ndarray,
        components: np.ndarray,
        regions: Regions,
        fov: int,
        margin: int = 0,
        reach: int = 0,
        max_bytes: int = 256 * 2**20,
        fence: bool = False,
    ):
        self.obstacles = obstacles
        self.fence = fence
        self.components = components
        self.regions = regions
        self.radius = fov // 2
        self.reach = reach
        self.grow = self.radius + reach  # how far the stored interior extends past the region
        hr, wr = regions.region_shape
        h, w = obstacles.shape
        self.interior_shape = (min(hr, h) + 2 * self.grow, min(wr, w) + 2 * self.grow)
        self.goal_key_base = regions.num_edges
        self.key_slot = np.full(self.goal_key_base + h * w, -1, dtype=np.int32)
        self.slot_key = np.zeros(0, dtype=np.int64)
        self.slot_bytes = 4 * self.interior_shape[0] * self.interior_shape[1]
        self.max_slots = max(1, int(max_bytes // self.slot_bytes))
        self.store = np.zeros((0, *self.interior_shape, 4), dtype=np.uint8)  # channels last: faster gathers
        self.num_used = 0
        self._view: np.ndarray | None = None
        self._view_fov = 0
        self._graph = None
        self.stats = {"computed": 0, "windowed": 0, "full_bfs": 0, "evictions": 0}

    # ------------------------------------------------------------------ lookup
    def goal_key(self, cells: np.ndarray) -> np.ndarray:
        return self.goal_key_base + np.asarray(cells, dtype=np.int64)

    def slots(self, keys: np.ndarray, in_use: Callable[[], np.ndarray] | None = None) -> np.ndarray:
        """Slots holding the maps of `keys`, computing the missing ones. When the budget is full, every
        slot whose key is neither in `keys` nor in `in_use()` (the keys other agents still read) is freed,
        so the store holds at most max(max_slots, the keys in use) maps."""
        keys = np.asarray(keys, dtype=np.int64)
        slots = self.key_slot[keys]
        if (slots < 0).any():
            missing = np.unique(keys[slots < 0])
            if self.num_used + missing.size > self.max_slots:
                live = keys[slots >= 0] if in_use is None else np.concatenate([keys[slots >= 0], in_use()])
                live = np.unique(live)
                self._evict(keep=live[self.key_slot[live] >= 0])
            self._reserve(self.num_used + missing.size)
            step = max(1, CHUNK_BYTES // self.slot_bytes)
            for i in range(0, missing.size, step):
                part = missing[i : i + step]
                new = np.arange(self.num_used, self.num_used + part.size, dtype=np.int32)
                self.compute(part, out=self.store[self.num_used : self.num_used + part.size])
                self.key_slot[part] = new
                self.slot_key[new] = part
                self.num_used += part.size
            slots = self.key_slot[keys]
        return slots

    def window_view(self, fov: int) -> np.ndarray:
        """(slots, Hi-l+1, Wi-l+1, 4, l, l) view: `[slot, dr, dc]` is an agent's (4, l, l) FoV block."""
        if self._view is None or self._view_fov != fov:
            self._view = sliding_window_view(self.store, (fov, fov), axis=(1, 2))
            self._view_fov = fov
        return self._view

    def _reserve(self, n: int) -> None:
        if n > len(self.store):
            cap = max(n, min(2 * len(self.store), max(self.max_slots, n)), 16)
            store = np.zeros((cap, *self.store.shape[1:]), dtype=np.uint8)
            store[: self.num_used] = self.store[: self.num_used]
            self.store = store
            self._view = None
            slot_key = np.zeros(cap, dtype=np.int64)
            slot_key[: self.num_used] = self.slot_key[: self.num_used]
            self.slot_key = slot_key

    def _evict(self, keep: np.ndarray) -> None:
        """Drop every slot whose key is not in `keep`, compacting the live ones to the front."""
        self.stats["evictions"] += 1
        old = self.key_slot[keep]
        self.key_slot[self.slot_key[: self.num_used]] = -1
        self.store[: keep.size] = self.store[old]
        self.slot_key[: keep.size] = keep
        self.key_slot[keep] = np.arange(keep.size, dtype=np.int32)
        self.num_used = keep.size

    # ------------------------------------------------------------- computing
    def origin_region(self, keys: np.ndarray) -> np.ndarray:
        """Region whose interior each key's channels cover."""
        keys = np.asarray(keys, dtype=np.int64)
        reg = self.regions
        is_goal = keys >= self.goal_key_base
        cell = np.where(is_goal, keys - self.goal_key_base, 0)
        edge = np.where(is_goal, 0, keys)
        src_region = reg.part_region[reg.edge_src[edge]] if reg.num_edges else np.zeros_like(keys)
        return np.where(is_goal, reg.cell_region_flat[cell], src_region)

    def goal_sets(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(owner index into keys, flat goal cell) pairs for every key's goal set."""
        keys = np.asarray(keys, dtype=np.int64)
        reg = self.regions
        is_goal = keys >= self.goal_key_base
        ek = np.where(is_goal, 0, keys)
        if reg.num_edges:
            lo, hi = reg.edge_ptr[ek], reg.edge_ptr[ek + 1]
        else:  # (a one-region map has no crossings at all)
            lo = hi = np.zeros(keys.size, dtype=np.int64)
        counts = np.where(is_goal, 1, hi - lo)
        owner = np.repeat(np.arange(keys.size), counts)
        pos = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
        targets = reg.crossing_target
        if targets.size:
            crossing = targets[np.minimum(lo[owner] + pos, targets.size - 1)]
        else:
            crossing = np.zeros(owner.size, dtype=np.int64)
        cells = np.where(is_goal[owner], keys[owner] - self.goal_key_base, crossing)
        return owner, cells

    def domain_parts(self, keys: np.ndarray, parts: np.ndarray) -> np.ndarray:
        """Whether `parts` (shape (K, ...), -1 off the map or blocked) lie in each key's domain; the goal
        set's cells are in the domain too (see `domain`)."""
        keys = np.asarray(keys, dtype=np.int64)
        reg = self.regions
        shape = (-1,) + (1,) * (parts.ndim - 1)
        is_goal = (keys >= self.goal_key_base).reshape(shape)
        cell = np.where(is_goal, keys.reshape(shape) - self.goal_key_base, 0)
        edge = np.where(is_goal, 0, keys.reshape(shape))
        own = np.where(is_goal, reg.cell_part[cell], reg.edge_src[edge] if reg.num_edges else -2)
        inside = (parts == own) & (parts >= 0)
        if self.reach:
            inside |= is_goal & reg.adjacent(own, parts)
        return inside

    def domain(self, key: int) -> np.ndarray:
        """(H, W) bool: the cells the distance of `key` is measured on (for checks and tests)."""
        h, w = self.obstacles.shape
        inside = self.domain_parts(np.array([key]), self.regions.cell_part[None, :])[0]
        _, cells = self.goal_sets(np.array([key]))
        inside[cells] = True
        return inside.reshape(h, w)

    def compute(self, keys: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(len(keys), Hi, Wi, 4) uint8 channels, exact, centred on each key's origin region (written
        into `out` when given)."""
        keys = np.asarray(keys, dtype=np.int64)
        self.stats["computed"] += keys.size
        if out is None:
            out = np.zeros((keys.size, *self.interior_shape, 4), dtype=np.uint8)
        else:
            out[:] = 0
        is_goal = keys >= self.goal_key_base
        hr, wr = self.regions.region_shape
        for sel, ext in ((~is_goal, 1), (is_goal, self.reach + 1)):
            idx = np.flatnonzero(sel)
            if not idx.size:
                continue
            # window cell a sits at slot cell a - ext + grow
            o = self.grow - ext
            lo = max(0, -o)
            hi_r = min(hr + 2 * ext, self.interior_shape[0] - o)
            hi_c = min(wr + 2 * ext, self.interior_shape[1] - o)
            if max(hr, wr) + 2 * ext <= 64:
                ch = self._window_channels(keys[idx], ext)
                self.stats["windowed"] += idx.size
                out[idx, o + lo : o + hi_r, o + lo : o + hi_c] = ch[:, lo:hi_r, lo:hi_c]
            else:
                self.stats["full_bfs"] += idx.size
                for k, ch in zip(idx, self._bfs_channels(keys[idx], ext)):
                    out[k, o + lo : o + hi_r, o + lo : o + hi_c] = ch[lo:hi_r, lo:hi_c]
        return out

    def _windows(self, keys: np.ndarray, ext: int) -> tuple[np.ndarray, ...]:
        """Window top-lefts (K, 2), the domain (K, hw, ww) bool, the goal set (owner, row, col) in window
        coordinates, and the fence (K, hw, ww, 4) bool (None without `fence`), for windows = origin
        region grown by `ext`."""
        h, w = self.obstacles.shape
        hr, wr = self.regions.region_shape
        hw, ww = hr + 2 * ext, wr + 2 * ext
        top = self.regions.origin[self.origin_region(keys)] - ext
        rows = top[:, 0, None] + np.arange(hw)[None, :]
        cols = top[:, 1, None] + np.arange(ww)[None, :]
        on_map = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
        flat = np.clip(rows, 0, h - 1)[:, :, None] * w + np.clip(cols, 0, w - 1)[:, None, :]
        parts = np.where(on_map, self.regions.cell_part[flat], -1)
        inside = self.domain_parts(keys, parts)
        owner, cells = self.goal_sets(keys)
        gr, gc = np.divmod(cells, w)
        gr, gc = gr - top[owner, 0], gc - top[owner, 1]
        inside[owner, gr, gc] = True
        return top, inside, owner, np.stack([gr, gc]), self._fence(keys, inside, parts >= 0, owner, gr, gc)

    def _fence(
        self,
        keys: np.ndarray,
        inside: np.ndarray,
        free: np.ndarray,
        owner: np.ndarray,
        gr: np.ndarray,
        gc: np.ndarray,
    ) -> np.ndarray | None:
        """(K, hw, ww, 4) bool: channel d is set on a free cell outside the domain whose neighbour in
        direction d is a domain cell other than a part edge's goal set (module docstring)."""
        if not self.fence:
            return None
        fence = np.zeros((*inside.shape, 4), dtype=bool)
        source = inside.copy()
        crossing = keys[owner] < self.goal_key_base  # the goal sets of part edges
        source[owner[crossing], gr[crossing], gc[crossing]] = False
        outside = free & ~inside
        fence[:, 1:, :, 0] = outside[:, 1:] & source[:, :-1]  # the cell above is a source
        fence[:, :-1, :, 1] = outside[:, :-1] & source[:, 1:]  # below
        fence[:, :, 1:, 2] = outside[:, :, 1:] & source[:, :, :-1]  # left
        fence[:, :, :-1, 3] = outside[:, :, :-1] & source[:, :, 1:]  # right
        return fence

    def _window_channels(self, keys: np.ndarray, ext: int) -> np.ndarray:
        """Bit-parallel BFS inside each key's domain, all windows at once: (K, hw, ww, 4) channels.

        Each window row is one uint64 word (bit j = column j), so one BFS level over all K windows is
        a handful of word operations. A cell reached at level t whose neighbour was in level t - 1
        gets that direction's channel bit (in an unweighted grid that is exactly "the distance drops").
        """
        _, inside, owner, (gr, gc), fence = self._windows(keys, ext)
        hw, ww = inside.shape[1:]
        free = _pack(inside)  # (K, hw)
        front = np.zeros_like(free)
        np.bitwise_or.at(front, (owner, gr), _ONE << gc.astype(np.uint64))
        unseen = free & ~front
        up, down, left, right = (np.zeros_like(free) for _ in range(4))
        s_up, s_down = np.zeros_like(free), np.zeros_like(free)
        while True:
            s_left, s_right = front << _ONE, front >> _ONE  # neighbour on the left / right is in front
            s_up[:, 1:] = front[:, :-1]
            s_down[:, :-1] = front[:, 1:]
            new = (s_left | s_right | s_up | s_down) & unseen
            if not new.any():
                break
            up |= new & s_up
            down |= new & s_down
            left |= new & s_left
            right |= new & s_right
            unseen &= ~new
            front = new
        out = np.stack([_unpack(x, ww) for x in (up, down, left, right)], axis=-1)
        if fence is not None:
            out |= fence
        return out

    def _bfs_channels(self, keys: np.ndarray, ext: int):
        """scipy BFS inside each key's domain, one key at a time: yields (hw, ww, 4) channels."""
        h, w = self.obstacles.shape
        hr, wr = self.regions.region_shape
        hw, ww = hr + 2 * ext, wr + 2 * ext
        if self.regions.num_regions == 1:
            # one region: every domain is its goal's component, all the BFS reaches in the map's own
            # graph (built once), so no domain masks are needed
            graph = self._window_graph(np.array([-ext, -ext]), (hw, ww))
            owner, cells = self.goal_sets(keys)
            gr, gc = np.divmod(cells, w)
            src_all = (gr + ext) * ww + gc + ext
            inside = fence = None  # (no fence: no free cell outside a component touches it)
        else:
            _, inside, owner, (gr, gc), fence = self._windows(keys, ext)
            src_all = gr * ww + gc
        padded = np.full((1, hw + 2, ww + 2), INF, dtype=np.int32)
        for k in range(keys.size):
            src = src_all[owner == k]
            g = graph if inside is None else _int32_graph(grid_graph(~inside[k]))
            rank = _bfs_ranks(g, src)
            if inside is not None:
                rank[~inside[k].ravel()] = INF
            padded[0, 1:-1, 1:-1] = rank.reshape(hw, ww)
            ch = channels(padded, 1, (hw, ww))[0]
            if fence is not None:
                ch |= fence[k]
            yield ch

    def _window_graph(self, top: np.ndarray, shape: tuple[int, int]) -> sparse.csr_matrix:
        """The grid graph of free cells in the window at `top` (cells off the map blocked), cached."""
        key = (int(top[0]), int(top[1]), shape)
        if self._graph is None or self._graph[0] != key:
            h, w = self.obstacles.shape
            blocked = np.ones(shape, dtype=bool)
            r0, c0 = key[0], key[1]
            rs, cs = max(0, r0), max(0, c0)
            re, ce = min(h, r0 + shape[0]), min(w, c0 + shape[1])
            blocked[rs - r0 : re - r0, cs - c0 : ce - c0] = self.obstacles[rs:re, cs:ce]
            self._graph = (key, _int32_graph(grid_graph(blocked)))
        return self._graph[1]


def _int32_graph(graph) -> sparse.csr_matrix:
    """A csr_matrix with int32 indices: scipy's traversals would convert (copy) int64 ones per call."""
    g = sparse.csr_matrix(graph)
    g.indices = g.indices.astype(np.int32)
    g.indptr = g.indptr.astype(np.int32)
    return g


def _bfs_ranks(graph: sparse.csr_matrix, sources: np.ndarray) -> np.ndarray:
    """(n,) int32 values that order every neighbouring pair as their BFS distances from the sources
    do (INF where unreached), for `channels`.

    From one source: the position in BFS order. Order positions never decrease with the distance,
    and two neighbours of a grid graph (bipartite) never share a distance, so between neighbours
    "earlier in the order" is exactly "nearer". That skips computing depths. Several sources may
    sit on both colours of the grid, so they get real hop counts.
    """
    n = graph.shape[0]
    if sources.size != 1:
        d = dijkstra(graph, indices=sources, unweighted=True, min_only=True)
        return np.where(np.isfinite(d), d, INF).astype(np.int32)
    order = breadth_first_order(graph, int(sources[0]), directed=True, return_predecessors=False)
    rank = np.full(n, INF, dtype=np.int32)
    rank[order] = np.arange(order.size, dtype=np.int32)
    return rank


def channels(dist: np.ndarray, offset: int, shape: tuple[int, int]) -> np.ndarray:
    """(K, *shape, 4) uint8: channel d is 1 where moving in direction d (up, down, left, right)
    lowers the distance; read from `dist` (K, h, w) starting at (offset, offset)."""
    hi, wi = shape
    o = offset
    centre = dist[:, o : o + hi, o : o + wi]
    reach = centre < INF
    out = np.empty((dist.shape[0], hi, wi, 4), dtype=np.uint8)
    for c, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        nb = dist[:, o + dr : o + dr + hi, o + dc : o + dc + wi]
        out[..., c] = (nb < centre) & reach
    return out
