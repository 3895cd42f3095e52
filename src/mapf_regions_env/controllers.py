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
