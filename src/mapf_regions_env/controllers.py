"""Built-in, torch-free controllers: honest baselines for both levels.

The primitive level's own subgoal rule (the default meta controller) is `routing.shortest_route`;
`ShortestRoutePolicy` makes the same choices from the options-level observation.
"""

from __future__ import annotations

import numpy as np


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


class HeuristicFollower:
    """Low-level reference: every agent steps along its first heuristic channel that is set (up, down,
    left, right), else stays. Deterministic and blind to other agents: for single-agent checks."""

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        c = obs["heuristic"].shape[-1] // 2
        here = obs["heuristic"][:, :, c, c].astype(bool)
        return np.where(here.any(axis=1), np.argmax(here, axis=1) + 1, 0)


def _contenders(agents: np.ndarray, c: int) -> np.ndarray:
    """(M, 4) bool: another agent is adjacent to the neighbour cell in each direction (not us)."""
    a = agents
    up = a[:, c - 2, c] | a[:, c - 1, c - 1] | a[:, c - 1, c + 1]
    down = a[:, c + 2, c] | a[:, c + 1, c - 1] | a[:, c + 1, c + 1]
    left = a[:, c, c - 2] | a[:, c - 1, c - 1] | a[:, c + 1, c - 1]
    right = a[:, c, c + 2] | a[:, c - 1, c + 1] | a[:, c + 1, c + 1]
    return np.stack([up, down, left, right], axis=1).astype(bool)


class ShortestRoutePolicy:
    """Options-level baseline: a direction whose region heuristic channel (at the agent's own region)
    is set, random among ties; 0 in the goal part. H~ marks the set the primitive level's
    `routing.shortest_route` draws from, so the choices are the same: every chosen hop is one closer
    to the goal, so a lone agent never goes round a cycle."""

    def __init__(self, seed: int | None = 0):
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self._choose(obs, cost=np.zeros(obs["action_mask"].shape[:1] + (4,)))

    def _choose(self, obs: dict[str, np.ndarray], cost: np.ndarray) -> np.ndarray:
        choices = route_option_mask(obs["heuristic"], obs["action_mask"])
        score = np.where(choices[:, 1:], cost + self.rng.random(cost.shape) * 0.5, np.inf)
        actions = np.argmin(score, axis=1) + 1
        actions[choices[:, 0]] = 0  # in the goal part: head for the goal vertex
        return actions


def route_option_mask(heuristic: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
    """(M, 5) bool: the options `ShortestRoutePolicy` picks among, from the options observation's H~
    (M, 4, k, k) and `action_mask` (M, 5): only 0 in the goal part, else the valid directions H~ marks
    at the agent's own region (every valid one where it marks none, which a valid instance never
    shows outside the goal part)."""
    c = heuristic.shape[-1] // 2
    mask = np.asarray(action_mask).astype(bool)
    lower = np.asarray(heuristic)[:, :, c, c].astype(bool) & mask[:, 1:]
    fallback = ~lower.any(axis=1)
    lower[fallback] = mask[fallback, 1:]
    out = np.zeros(mask.shape, dtype=bool)
    goal = mask[:, 0]
    out[:, 0] = goal
    out[:, 1:] = lower & ~goal[:, None]
    return out


class CongestionAwarePolicy(ShortestRoutePolicy):
    """Options-level baseline that uses N and T: among the directions H~ marks (the env rule's
    choice set, several only on exact ties), take the neighbour region with the fewest agents in it
    plus agents heading into it."""

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        c = obs["agents"].shape[-1] // 2
        load = obs["agents"] + obs["targets"]
        cost = np.stack([load[:, c - 1, c], load[:, c + 1, c], load[:, c, c - 1], load[:, c, c + 1]], axis=1)
        return self._choose(obs, cost=cost.astype(np.float64))
