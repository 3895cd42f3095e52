"""The 4-connected grid graph of a map and single-agent shortest-path lengths on it.

Shared by the MovingAI writer (a scenario's `optimal_length`) and the metrics (lower bounds).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph


def grid_graph(obstacles: np.ndarray) -> sparse.csr_array:
    """The 4-connected adjacency of free cells as a symmetric (H*W, H*W) csr array of unit weights.

    Nodes are flat cell indices `row * W + col`; blocked cells are kept as isolated nodes so indices
    stay the same as on the map.
    """
    free = ~np.asarray(obstacles, dtype=bool)
    if free.ndim != 2:
        raise ValueError(f"obstacles must be a 2-D array, got shape {free.shape}")
    h, w = free.shape
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    right = free[:, :-1] & free[:, 1:]
    down = free[:-1, :] & free[1:, :]
    a = np.concatenate([idx[:, :-1][right], idx[:-1, :][down]])
    b = np.concatenate([idx[:, 1:][right], idx[1:, :][down]])
    rows = np.concatenate([a, b])
    cols = np.concatenate([b, a])
    data = np.ones(rows.size, dtype=np.float64)
    return sparse.csr_array((data, (rows, cols)), shape=(h * w, h * w))


def bfs_lengths(obstacles: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Each agent's 4-connected shortest start->goal length (moves), as an (M,) int64 array.

    One `breadth_first_order` per agent, then a walk up the predecessor tree from the goal: O(H*W)
    memory at a time (never an M x H*W distance block) and faster than unweighted `shortest_path`
    (docs/benchmarks.md, "Measurements behind the code").
    Raises ValueError if a cell is off the map or blocked, or a goal is unreachable from its start.
    """
    obstacles = np.asarray(obstacles, dtype=bool)
    if obstacles.ndim != 2:
        raise ValueError(f"obstacles must be a 2-D array, got shape {obstacles.shape}")
    starts = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    if len(starts) != len(goals):
        raise ValueError(f"starts and goals must have the same length, got {len(starts)} and {len(goals)}")
    h, w = obstacles.shape
    for name, cells in (("starts", starts), ("goals", goals)):
        off = np.flatnonzero((cells[:, 0] < 0) | (cells[:, 0] >= h) | (cells[:, 1] < 0) | (cells[:, 1] >= w))
        if off.size:
            i = int(off[0])
            raise ValueError(f"{name}[{i}] = {tuple(cells[i].tolist())} is off the {h}x{w} map")
        blocked = np.flatnonzero(obstacles[cells[:, 0], cells[:, 1]])
        if blocked.size:
            i = int(blocked[0])
            raise ValueError(f"{name}[{i}] = {tuple(cells[i].tolist())} is on an obstacle")
    src = (starts[:, 0] * w + starts[:, 1]).tolist()
    dst = (goals[:, 0] * w + goals[:, 1]).tolist()
    graph = grid_graph(obstacles)
    out = np.zeros(len(src), dtype=np.int64)
    for i, (s, g) in enumerate(zip(src, dst)):
        if s == g:
            continue
        _, pred = csgraph.breadth_first_order(graph, s, directed=True, return_predecessors=True)
        # pred[v] is v's parent in the BFS tree rooted at s (negative at s and at unreached cells),
        # so the tree path from g is a shortest path and its edge count is the BFS distance.
        n, v = 0, g
        while v != s:
            v = int(pred[v])
            if v < 0:
                raise ValueError(
                    f"goals[{i}] = {tuple(goals[i].tolist())} is unreachable from "
                    f"starts[{i}] = {tuple(starts[i].tolist())}"
                )
            n += 1
        out[i] = n
    return out
