"""Shared helpers: tiny hand-drawn maps, an independent plain-Python BFS, and (for the HELSA tests,
importing torch lazily) an untrained smoke checkpoint and a one-torch-thread fixture."""

from __future__ import annotations

import os
from collections import deque

import numpy as np
import pytest

from mapf_regions_env.instances import Instance

# one torch / BLAS thread per test worker (pytest-xdist runs one worker per core): two threads per
# worker on shared cores wait on each other; subprocesses the tests start inherit it
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")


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


def plain_channels(dist: np.ndarray, center, fov: int, fence=None) -> np.ndarray:
    """(4, l, l) heuristic channels around `center`: moving up/down/left/right lowers `dist`.

    `fence` = (free, sources), (H, W) bools: a free cell where `dist` is infinite also points at each
    neighbour in `sources` (the fence of `EnvConfig.leave_part_farther`)."""
    h, w = dist.shape
    r0, c0 = center[0] - fov // 2, center[1] - fov // 2
    out = np.zeros((4, fov, fov), dtype=np.uint8)
    for i in range(fov):
        for j in range(fov):
            r, c = r0 + i, c0 + j
            if not (0 <= r < h and 0 <= c < w):
                continue
            for ch, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
                nr, nc = r + dr, c + dc
                if not (0 <= nr < h and 0 <= nc < w):
                    continue
                if dist[r, c] < np.inf:
                    out[ch, i, j] = dist[nr, nc] < dist[r, c]
                elif fence is not None:
                    out[ch, i, j] = fence[0][r, c] and fence[1][nr, nc]
    return out


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny networks on a few agents: one torch thread is faster than two that wait for each other."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained smoke-experiment checkpoint (its moves' values do not matter, its shape does)."""
    import torch

    from helsa_torchrl.checkpoints import save_checkpoint
    from helsa_torchrl.config import load_config
    from helsa_torchrl.models import build_models

    smoke = load_config(["+experiment=smoke"])
    torch.manual_seed(0)
    models = build_models(smoke)
    path = tmp_path_factory.mktemp("ckpt") / "untrained.pt"
    return save_checkpoint(path, modules=models.modules(), optimizers={}, counters={}, config=smoke)
