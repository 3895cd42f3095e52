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


BACKTRACK_COST = 1000.0  # region hops: going straight back is the last resort


def shortest_route(core: MAPFCore, agents: np.ndarray) -> np.ndarray:
    """Next region on a shortest region-graph route to the goal region, ties broken at random with the
    environment's seeded generator. The region the agent just came from is taken only when nothing
    else is allowed: a region route and the grid's shortest path can disagree (the path from the
    next region back to the goal may pass through the previous one), and sending the agent back
    would make it shuttle across that border forever."""
    region = core.region[agents]
    nbr = core.regions.neighbor[region, 1:]
    ok = core.routes.edge_mask(agents, region)[:, 1:]
    dist = core.routes.distance(agents, np.maximum(nbr, 0)).astype(np.float64)
    dist[~ok | (dist >= UNREACHABLE)] = np.inf
    dist += BACKTRACK_COST * (nbr == core.came_from[agents, None])
    dist += core.np_random.random(dist.shape) * 0.5  # hop counts are integers: < 1 only breaks ties
    return np.argmin(dist, axis=1) + 1


class GreedyController:
    """Low-level baseline: step along a heuristic channel that lowers the distance to the subgoal.

    Decentralised and vectorised: each agent reads only its own observation. It never steps onto a
    cell it sees occupied; when another agent is next to the cell it wants, it waits with
    probability `yield_prob` (both contenders would be sent back); with no free improving move it
    side-steps onto a random free cell with probability `sidestep_prob`, to break deadlocks; an agent
    on its goal vertex (all four channels 0 where it stands) with a neighbour steps aside with
    probability `goal_yield_prob`, so that it does not wall a corridor off for good. All choices use
    its own seeded generator, so episodes are reproducible.
    """

    def __init__(
        self,
        seed: int | None = 0,
        yield_prob: float = 0.5,
        sidestep_prob: float = 0.1,
        goal_yield_prob: float = 0.1,
    ):
        self.rng = np.random.default_rng(seed)
        self.yield_prob = yield_prob
        self.sidestep_prob = sidestep_prob
        self.goal_yield_prob = goal_yield_prob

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
        at_goal = ~heuristic[:, :, c, c].any(axis=1)  # distance 0 here: no direction lowers it
        p = np.where(at_goal, self.goal_yield_prob * (nbr == 1).any(axis=1), self.sidestep_prob)
        side = ~has_better & free.any(axis=1) & (self.rng.random(m) < p)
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


class ShortestRoutePolicy:
    """Options-level baseline: from the region triad, take a direction whose region heuristic channel
    says it lowers the region distance to the goal region (random among ties); 0 in the goal region.
    Same choices as the primitive level's default `shortest_route` meta controller."""

    def __init__(self, seed: int | None = 0):
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self._choose(obs, cost=np.zeros(obs["action_mask"].shape[:1] + (4,)))

    def _choose(self, obs: dict[str, np.ndarray], cost: np.ndarray) -> np.ndarray:
        c = obs["heuristic"].shape[-1] // 2
        mask = obs["action_mask"].astype(bool)
        lower = obs["heuristic"][:, :, c, c].astype(bool) & mask[:, 1:]
        # as `shortest_route`: the region the agent came from only as a last resort
        lower &= ~obs["came_from"][:, 1:].astype(bool)
        fallback = ~lower.any(axis=1)
        lower[fallback] = mask[fallback, 1:]  # nothing lowers the distance: any valid direction
        cost = cost + BACKTRACK_COST * obs["came_from"][:, 1:] + self.rng.random(cost.shape) * 0.5
        score = np.where(lower, cost, np.inf)
        actions = np.argmin(score, axis=1) + 1
        actions[mask[:, 0]] = 0  # in the goal region: head for the goal vertex
        return actions


class CongestionAwarePolicy(ShortestRoutePolicy):
    """Options-level baseline that uses N and T: among the directions that lower the region distance,
    take the neighbour region with the fewest agents in it plus agents heading into it."""

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        c = obs["agents"].shape[-1] // 2
        load = obs["agents"] + obs["targets"]
        cost = np.stack([load[:, c - 1, c], load[:, c + 1, c], load[:, c, c - 1], load[:, c, c + 1]], axis=1)
        return self._choose(obs, cost=cost.astype(np.float64))
