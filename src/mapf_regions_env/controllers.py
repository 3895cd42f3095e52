"""Built-in, torch-free controllers: honest baselines and the defaults of both levels.

A meta controller is any callable `(core, agents) -> directions`: for the agent indices `agents`
(which are outside their goal regions) it returns the direction of each one's next region,
1 up, 2 down, 3 left, 4 right, along an edge that `core.routes.edge_mask` allows.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from .regions import UNREACHABLE

if TYPE_CHECKING:
    from .envs.core import MAPFCore


class MetaController(Protocol):
    def __call__(self, core: MAPFCore, agents: np.ndarray) -> np.ndarray: ...


def shortest_route(core: MAPFCore, agents: np.ndarray) -> np.ndarray:
    """Next region on a shortest region-graph route to the goal region; ties broken at random
    with the environment's seeded generator."""
    region = core.region[agents]
    nbr = core.regions.neighbor[region, 1:]
    ok = core.routes.edge_mask(agents, region)[:, 1:]
    dist = core.routes.distance(agents, np.maximum(nbr, 0)).astype(np.float64)
    dist[~ok | (dist >= UNREACHABLE)] = np.inf
    dist += core.np_random.random(dist.shape) * 0.5  # hop counts are integers: < 1 only breaks ties
    return np.argmin(dist, axis=1) + 1


class GreedyController:
    """Low-level baseline: step along a heuristic channel that lowers the distance to the subgoal.

    Decentralised and vectorised: each agent reads only its own observation. It never steps onto a
    cell it sees occupied; when another agent is next to the cell it wants, it waits with
    probability `yield_prob` (both contenders would be sent back); with no free improving move it
    side-steps onto a random free cell with probability `sidestep_prob`, to break deadlocks. All
    choices use its own seeded generator, so episodes are reproducible.
    """

    def __init__(self, seed: int | None = 0, yield_prob: float = 0.5, sidestep_prob: float = 0.1):
        self.rng = np.random.default_rng(seed)
        self.yield_prob = yield_prob
        self.sidestep_prob = sidestep_prob

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(M,) actions from the stacked primitive observations."""
        agents, heuristic, mask = obs["agents"], obs["heuristic"], obs["action_mask"]
        c = agents.shape[-1] // 2
        # the four neighbour cells (up, down, left, right) and the cells next to each of them
        nbr = np.stack(
            [agents[:, c - 1, c], agents[:, c + 1, c], agents[:, c, c - 1], agents[:, c, c + 1]], 1
        )
        free = (nbr == 0) & (mask[:, 1:] == 1)
        better = (heuristic[:, :, c, c] == 1) & free
        crowd = _contenders(agents, c)
        m = agents.shape[0]
        score = self.rng.random((m, 4))
        pick = np.where(better, score, -1.0).argmax(axis=1)
        has_better = better.any(axis=1)
        actions = np.where(has_better, pick + 1, 0)
        wait = has_better & crowd[np.arange(m), pick] & (self.rng.random(m) < self.yield_prob)
        actions[wait] = 0
        side = ~has_better & free.any(axis=1) & (self.rng.random(m) < self.sidestep_prob)
        side &= heuristic[:, :, c, c].any(axis=1)  # an agent on its goal vertex has no lowering move
        actions[side] = np.where(free, score, -1.0).argmax(axis=1)[side] + 1
        return actions


def _contenders(agents: np.ndarray, c: int) -> np.ndarray:
    """(M, 4) bool: another agent is adjacent to the neighbour cell in each direction (not us)."""
    a = agents
    up = a[:, c - 2, c] | a[:, c - 1, c - 1] | a[:, c - 1, c + 1]
    down = a[:, c + 2, c] | a[:, c + 1, c - 1] | a[:, c + 1, c + 1]
    left = a[:, c, c - 2] | a[:, c - 1, c - 1] | a[:, c + 1, c - 1]
    right = a[:, c, c + 2] | a[:, c - 1, c + 1] | a[:, c + 1, c + 1]
    return np.stack([up, down, left, right], axis=1).astype(bool)
