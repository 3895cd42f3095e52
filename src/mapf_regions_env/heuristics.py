"""Heuristic maps (paper Fig. 4): four boolean channels per cell, "moving up/down/left/right lowers
the BFS distance to the subgoal set", computed on the real grid (paths may leave the region).

A subgoal is identified by an integer key:
- `region * 5 + d` (d = 1..4): the region subgoal region -> its neighbour in direction d; the goal set
  is the neighbour's cells that an agent can step onto from `region` (the border crossings), less
  dead ends (see `Regions.subgoal_cells`);
- `5 * num_regions + cell`: the goal vertex `cell` (flat index), used in and near the goal region.

An agent reads a region subgoal's channels only inside the subgoal's origin region, so they are
stored over that region grown by the FoV radius; a goal vertex's are read up to `reach` cells
further out (see `EnvConfig.goal_approach`), so every slot covers the region grown by radius + reach
(the "interior"). The channels come from one bit-parallel BFS batched over many subgoals, each in a
window = interior grown by one cell plus a margin. A windowed distance is provably exact where it is
no longer than the shortest possible detour outside the window (an L1 bound through each open side
of the window); a window that fails the check is redone in a larger window, then with scipy's
full-map BFS.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.sparse.csgraph import dijkstra

from .graph import grid_graph
from .regions import Regions

INF = np.iinfo(np.int32).max
_ONE, _ZERO, _ALL = np.uint64(1), np.uint64(0), np.uint64(2**64 - 1)
_LOW = np.array([(1 << n) - 1 for n in range(65)], dtype=np.uint64)  # _LOW[n]: the n lowest bits set


def _interval(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """uint64 masks with bits lo..hi set (clipped to 0..63; empty where hi < lo)."""
    lo, hi = np.clip(lo, 0, 64), np.clip(hi + 1, 0, 64)
    return np.where(hi > lo, _LOW[hi] & ~_LOW[lo], _ZERO)


def _unpack(words: np.ndarray, width: int) -> np.ndarray:
    """(..., width) uint8 bits of uint64 words, bit 0 first."""
    bits = np.unpackbits(
        np.ascontiguousarray(words).view(np.uint8).reshape(*words.shape, 8), axis=-1, bitorder="little"
    )
    return bits[..., :width]


class HeuristicCache:
    """Lazily computed, bounded store of 4-channel heuristic maps, one slot per subgoal key."""

    def __init__(
        self,
        obstacles: np.ndarray,
        components: np.ndarray,
        regions: Regions,
        fov: int,
        margin: int = 10,
        reach: int = 0,
        max_bytes: int = 256 * 2**20,
    ):
        self.obstacles = obstacles
        self.components = components
        self.regions = regions
        self.radius = fov // 2
        self.reach = reach
        self.grow = self.radius + reach  # how far the stored interior extends past the region
        self.margin = margin
        hr, wr = regions.region_shape
        self.interior_shape = (hr + 2 * self.grow, wr + 2 * self.grow)
        h, w = obstacles.shape
        self.goal_key_base = 5 * regions.num_regions
        self.key_slot = np.full(self.goal_key_base + h * w, -1, dtype=np.int32)
        self.slot_key = np.zeros(0, dtype=np.int64)
        slot_bytes = 4 * self.interior_shape[0] * self.interior_shape[1]
        self.max_slots = max(1, max_bytes // slot_bytes)
        self.store = np.zeros((0, *self.interior_shape, 4), dtype=np.uint8)  # channels last: faster gathers
        self.num_used = 0
        self._view: np.ndarray | None = None
        self._view_fov = 0
        self._pad = -1  # padded copies of the map, made on first use
        self._graph = None
        self.stats = {"computed": 0, "windowed": 0, "full_bfs": 0, "evictions": 0}

    # ------------------------------------------------------------------ lookup
    def goal_key(self, cells: np.ndarray) -> np.ndarray:
        return self.goal_key_base + np.asarray(cells, dtype=np.int64)

    def slots(self, keys: np.ndarray, in_use: Callable[[], np.ndarray] | None = None) -> np.ndarray:
        """Slots holding the maps of `keys`, computing the missing ones. When the budget is full, every
        slot whose key is neither in `keys` nor in `in_use()` (the keys other agents still read) is freed."""
        keys = np.asarray(keys, dtype=np.int64)
        slots = self.key_slot[keys]
        if (slots < 0).any():
            missing = np.unique(keys[slots < 0])
            if self.num_used + missing.size > self.max_slots:
                live = keys[slots >= 0] if in_use is None else np.concatenate([keys[slots >= 0], in_use()])
                live = np.unique(live)
                self._evict(keep=live[self.key_slot[live] >= 0])
            self._reserve(self.num_used + missing.size)
            new = np.arange(self.num_used, self.num_used + missing.size, dtype=np.int32)
            self.store[new] = self.compute(missing)
            self.key_slot[missing] = new
            self.slot_key[new] = missing
            self.num_used += missing.size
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
            cap = max(n, 2 * len(self.store), 16)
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
        is_goal = keys >= self.goal_key_base
        cell = np.where(is_goal, keys - self.goal_key_base, 0)
        return np.where(is_goal, self.regions.cell_region_flat[cell], keys // 5)

    def goal_sets(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(owner index into keys, flat goal cell) pairs for every key's goal set."""
        keys = np.asarray(keys, dtype=np.int64)
        is_goal = keys >= self.goal_key_base
        rk = np.where(is_goal, 0, keys)
        lo, hi = self.regions.goal_ptr[rk], self.regions.goal_ptr[rk + 1]
        counts = np.where(is_goal, 1, hi - lo)
        owner = np.repeat(np.arange(keys.size), counts)
        pos = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
        targets = self.regions.goal_target
        if targets.size:  # (a one-region map has no crossings at all)
            crossing = targets[np.minimum(lo[owner] + pos, targets.size - 1)]
        else:
            crossing = np.zeros(owner.size, dtype=np.int64)
        cells = np.where(is_goal[owner], keys[owner] - self.goal_key_base, crossing)
        return owner, cells

    def compute(self, keys: np.ndarray) -> np.ndarray:
        """(len(keys), Hi, Wi, 4) uint8 channels, exact. Region subgoals are only read inside their
        region, so they cover the region grown by the FoV radius (centred in the slot, zeros around);
        goal vertices cover `reach` cells more."""
        keys = np.asarray(keys, dtype=np.int64)
        self.stats["computed"] += keys.size
        out = np.zeros((keys.size, *self.interior_shape, 4), dtype=np.uint8)
        is_goal = keys >= self.goal_key_base
        for sel, grow in ((~is_goal, self.radius), (is_goal, self.grow)):
            if sel.any():
                ch = self._compute_grown(keys[sel], grow)
                o = self.grow - grow
                out[sel, o : o + ch.shape[1], o : o + ch.shape[2]] = ch
        return out

    def _compute_grown(self, keys: np.ndarray, grow: int) -> np.ndarray:
        """Channels over the origin region grown by `grow`: a bit-parallel BFS in windows, a larger
        window for the keys it cannot certify, and a full-map BFS for whatever is left."""
        hr, wr = self.regions.region_shape
        shape = (hr + 2 * grow, wr + 2 * grow)
        out = np.empty((keys.size, *shape, 4), dtype=np.uint8)
        todo = np.arange(keys.size)
        for margin in self._margins(grow):
            ch, ok = self._window_channels(keys[todo], margin, grow)
            out[todo[ok]] = ch[ok]
            self.stats["windowed"] += int(ok.sum())
            todo = todo[~ok]
            if not todo.size:
                break
        if todo.size:
            self.stats["full_bfs"] += todo.size
            out[todo] = channels(self._full_bfs(keys[todo], grow), 1, shape)
        return out

    def _margins(self, grow: int) -> list[int]:
        """Window margins to try; a window row must fit one 64-bit word."""
        widest = 64 - max(self.regions.region_shape) - 2 * (grow + 1)
        if widest < 0:
            return []
        return sorted({min(self.margin, widest // 2), widest // 2})

    def _window_channels(self, keys: np.ndarray, margin: int, grow: int) -> tuple[np.ndarray, np.ndarray]:
        """Bit-parallel BFS in windows grown by `margin`: channels on the interior, and which are exact.

        Each window row is one uint64 word (bit j = column j), so one BFS level over all K windows is
        a handful of word operations. A cell reached at level t whose neighbour was in level t - 1
        gets that direction's channel bit (in an unweighted grid that is exactly "the distance drops").
        """
        h, w = self.obstacles.shape
        hr, wr = self.regions.region_shape
        ext = grow + 1 + margin
        hw, ww = hr + 2 * ext, wr + 2 * ext
        top = self.regions.origin[self.origin_region(keys)] - ext  # window top-left, map coords
        owner, cells = self.goal_sets(keys)
        gr, gc = np.divmod(cells, w)
        gr, gc = gr - top[owner, 0], gc - top[owner, 1]
        words, p = self._row_words(ext + max(hr, wr))
        rows = top[:, 0, None] + p + np.arange(hw)[None, :]
        free = words[rows, (top[:, 1] + p)[:, None]] & _LOW[ww]  # (K, hw)
        front = np.zeros_like(free)
        np.bitwise_or.at(front, (owner, gr), _ONE << gc.astype(np.uint64))
        front &= free
        unseen = free & ~front

        # A path from v leaving the window through side s is at least as long as the L1 distance from
        # v past side s and back to the nearest goal cell: side_d_s(v) + side_d_s(g) + the offset
        # along the side, bounded below with the goal set's row/column span. Cells reached later
        # than that bound might have a shorter path outside, so their window fails the certificate.
        open_side = np.stack([top[:, 0] > 0, top[:, 0] + hw < h, top[:, 1] > 0, top[:, 1] + ww < w], 1)
        side_d = np.stack([gr + 1, hw - gr, gc + 1, ww - gc], axis=1)
        goal_side = np.full((keys.size, 4), 1 << 30, dtype=np.int64)
        np.minimum.at(goal_side, owner, side_d)
        goal_side[~open_side] = 1 << 30
        a = margin  # interior + 1 spans rows/cols [a, hw - a) of the window
        inner_rows = (np.arange(hw) >= a) & (np.arange(hw) < hw - a)
        inner = np.where(inner_rows, _LOW[ww - a] & ~_LOW[a], _ZERO)[None, :]
        t_safe = a + 1 + int(goal_side.min())  # no cell can fail before this level
        row_idx = np.arange(hw)[None, :]
        span = np.full((keys.size, 4), 0, dtype=np.int64)  # goal rows [min, max], cols [min, max]
        span[:, 0] = span[:, 2] = 1 << 20
        np.minimum.at(span[:, 0], owner, gr)
        np.maximum.at(span[:, 1], owner, gr)
        np.minimum.at(span[:, 2], owner, gc)
        np.maximum.at(span[:, 3], owner, gc)
        off_rows = np.maximum(np.maximum(span[:, 0, None] - row_idx, row_idx - span[:, 1, None]), 0)
        bad = np.zeros(keys.size, dtype=bool)

        up, down, left, right = (np.zeros_like(free) for _ in range(4))
        s_up, s_down = np.zeros_like(free), np.zeros_like(free)
        t = 0
        while True:
            s_left, s_right = front << _ONE, front >> _ONE  # neighbour on the left / right is in front
            s_up[:, 1:] = front[:, :-1]
            s_down[:, :-1] = front[:, 1:]
            new = (s_left | s_right | s_up | s_down) & unseen
            if not new.any():
                break
            t += 1
            up |= new & s_up
            down |= new & s_down
            left |= new & s_left
            right |= new & s_right
            unseen &= ~new
            if t > t_safe:
                # per row: how far (along the row) from the goal columns a cell may be and still fail
                up_th = t - 1 - goal_side[:, 0, None] - row_idx
                down_th = t - goal_side[:, 1, None] - (hw - row_idx)
                band = _interval(span[:, 2, None] - up_th + 1, span[:, 3, None] + up_th - 1)
                band |= _interval(span[:, 2, None] - down_th + 1, span[:, 3, None] + down_th - 1)
                band |= _LOW[np.clip(t - 1 - goal_side[:, 2, None] - off_rows, 0, 64)]
                band |= ~_LOW[np.clip(ww - t + goal_side[:, 3, None] + off_rows + 1, 0, 64)]
                bad |= (new & inner & band).any(axis=1)
            front = new

        # Free cells never reached are exact only if no goal cell shares their component.
        lost = unseen & inner
        check = np.flatnonzero(lost.any(axis=1) & ~bad)
        if check.size:
            kk, lr, lc = np.nonzero(_unpack(lost[check], 64))
            k = check[kk]
            n_lab = np.int64(self.components.max()) + 1
            lab = self.components[top[k, 0] + lr, top[k, 1] + lc]
            shared = np.isin(k * n_lab + lab, owner * n_lab + self.components.ravel()[cells])
            bad[k[shared]] = True

        hi, wi = hr + 2 * grow, wr + 2 * grow
        sl = slice(a + 1, a + 1 + hi)
        ch = np.stack([_unpack(x[:, sl] >> np.uint64(a + 1), wi) for x in (up, down, left, right)], axis=-1)
        return ch, ~bad

    def _row_words(self, pad: int) -> tuple[np.ndarray, int]:
        """words[r, c]: 64 bits of free cells starting at (r, c) of the map padded by >= `pad`."""
        if self._pad < pad:
            free = np.pad(~self.obstacles, ((pad, pad), (pad, pad + 64)), constant_values=False)
            win = sliding_window_view(free, 64, axis=1)[:, : free.shape[1] - 63]
            self._words = np.packbits(win, axis=-1, bitorder="little").view(np.uint64)[..., 0]
            self._pad = pad
        return self._words, self._pad

    def _full_bfs(self, keys: np.ndarray, grow: int) -> np.ndarray:
        """Exact distances on interior + 1 from one full-map multi-source BFS per key."""
        h, w = self.obstacles.shape
        hi, wi = (n + 2 * grow for n in self.regions.region_shape)
        if self._graph is None:
            self._graph = grid_graph(self.obstacles)
        owner, cells = self.goal_sets(keys)
        top = self.regions.origin[self.origin_region(keys)] - grow - 1
        pad = grow + 1 + max(self.regions.region_shape)
        field = np.full((h + 2 * pad, w + 2 * pad), INF, dtype=np.int32)
        out = np.empty((keys.size, hi + 2, wi + 2), dtype=np.int32)
        for k in range(keys.size):
            full = dijkstra(self._graph, indices=cells[owner == k], unweighted=True, min_only=True)
            inner = np.where(np.isfinite(full), full, INF).reshape(h, w)
            inner[self.obstacles] = INF
            field[pad : pad + h, pad : pad + w] = inner
            r0, c0 = top[k] + pad
            out[k] = field[r0 : r0 + hi + 2, c0 : c0 + wi + 2]
        return out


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
