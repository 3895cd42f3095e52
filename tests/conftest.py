"""Shared helpers: tiny hand-drawn maps and an independent plain-Python BFS."""

from __future__ import annotations

from collections import deque

import numpy as np

from mapf_regions_env.instances import Instance


def grid(text: str) -> np.ndarray:
    """A map from rows of '.' (free) and '@' (blocked)."""
    rows = [r.strip() for r in text.strip().splitlines()]
    return np.array([[c == "@" for c in r] for r in rows], dtype=bool)


def make_instance(text: str, starts, goals) -> Instance:
    return Instance(grid(text), np.array(starts), np.array(goals))


def plain_bfs(obstacles: np.ndarray, sources) -> np.ndarray:
    """Distances (float, inf where unreachable) from a set of (row, col) sources, one cell at a time."""
    h, w = obstacles.shape
    dist = np.full((h, w), np.inf)
    queue = deque()
    for r, c in sources:
        if not obstacles[r, c] and dist[r, c] > 0:
            dist[r, c] = 0
            queue.append((r, c))
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w and not obstacles[nr, nc] and dist[nr, nc] == np.inf:
                dist[nr, nc] = dist[r, c] + 1
                queue.append((nr, nc))
    return dist


def plain_channels(dist: np.ndarray, center, fov: int) -> np.ndarray:
    """(4, l, l) heuristic channels around `center`: moving up/down/left/right lowers `dist`."""
    h, w = dist.shape
    r0, c0 = center[0] - fov // 2, center[1] - fov // 2
    out = np.zeros((4, fov, fov), dtype=np.uint8)
    for i in range(fov):
        for j in range(fov):
            r, c = r0 + i, c0 + j
            if not (0 <= r < h and 0 <= c < w) or dist[r, c] == np.inf:
                continue
            for ch, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
                nr, nc = r + dr, c + dc
                if 0 <= nr < h and 0 <= nc < w and dist[nr, nc] < dist[r, c]:
                    out[ch, i, j] = 1
    return out
