"""The environment's own subgoal rule: the next region on a shortest route of parts.

A meta controller is any callable `(core, agents) -> directions`: for the agent indices `agents`
(which are outside their goal parts) it returns the direction of each one's next region, 1 up,
2 down, 3 left, 4 right, along an edge that `core.valid_directions(agents)` allows.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from .regions import RegionRoutes


class RoutedCore(Protocol):
    """What the route rule reads of a core (`envs.core.MAPFCore`): each agent's part, the goals'
    region routes and the env's seeded generator."""

    part: np.ndarray
    routes: RegionRoutes
    np_random: np.random.Generator


class MetaController(Protocol):
    def __call__(self, core: Any, agents: np.ndarray) -> np.ndarray: ...


def shortest_route(core: RoutedCore, agents: np.ndarray) -> np.ndarray:
    """A direction whose next part is one hop closer to the goal part, the one whose crossings lie
    nearest the goal among those (`RegionRoutes.next_edges`' cost; random among exact ties, with the
    environment's seeded generator). The hop count drops by one at every region entry and the
    subgoal maps never leave the agent's part, so a lone agent never goes round a cycle."""
    return next_route_step(core, agents)[0]


def next_route_step(core: RoutedCore, agents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`shortest_route`'s directions and the part edge each one takes."""
    edges, _, cost = core.routes.next_edges(agents, core.part[agents])
    # costs are integers: the noise < 1 only breaks exact ties (missing edges stay far above)
    pick = np.argmin(cost + core.np_random.random(cost.shape) * 0.5, axis=1)
    return pick + 1, edges.ravel()[pick + 4 * np.arange(pick.size)]
