"""The learned upper level as the primitive env's meta controller, and the Q-value helpers.

:class:`LearnedMetaController` is a ``meta_controller`` for ``parallel_env(level="primitive")`` (and
`BatchedMAPFEnv`): the env calls it with ``(core, agents)`` whenever agents enter a region outside
their goal region; it builds their options-level observation from ``core`` with the options level's
own builder (`mapf_regions_env.envs.options.options_observation`: the triad <N, T, H~>,
``action_mask`` and ``came_from``) and picks an epsilon-greedy subgoal over the masked Q values
(epsilon from `helsa_torchrl.schedules`, set with ``set_epsilon``). It can record the decisions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from mapf_regions_env.envs.options import options_observation
from mapf_regions_env.observations import RegionObserver

from .modules.factories import (
    GROUP,
    UPPER_QNET_OBS,
)
from .schedules import check_epsilon

__all__ = [
    "Decision",
    "LearnedMetaController",
    "masked_argmax",
    "q_values",
]


def masked_argmax(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Argmax over the last dim among the allowed entries (mask True); rows with none allowed give 0."""
    mask = mask.to(torch.bool)
    masked = values.masked_fill(~mask, -torch.inf)
    best = masked.argmax(-1)
    return torch.where(mask.any(-1), best, torch.zeros_like(best))


def _options_td(obs: dict[str, np.ndarray], rows: np.ndarray | None = None) -> TensorDict:
    """Stacked options observations (M, ...) -> a tensordict with group batch (M,) for the Q network."""
    pick = (lambda x: x) if rows is None else (lambda x: x[rows])
    tensors = {key: torch.as_tensor(np.ascontiguousarray(pick(obs[key]))) for key in UPPER_QNET_OBS}
    m = next(iter(tensors.values())).shape[0]
    return TensorDict({GROUP: TensorDict({"observation": TensorDict(tensors, [m])}, [m])}, [])


@torch.no_grad()
def q_values(
    qnet: TensorDictModule, obs: dict[str, np.ndarray], rows: np.ndarray | None = None
) -> torch.Tensor:
    """The upper level's Q (k, 5) for the options observations of `rows` (all agents by default)."""
    return qnet(_options_td(obs, rows)).get((GROUP, "action_value"))


@dataclass
class Decision:
    """Upper-level decisions the `LearnedMetaController` took in one call: at primitive step `t`,
    agents `agents` saw `obs` (their options triad and `action_mask`) and took `actions`."""

    t: int
    agents: np.ndarray
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    greedy: np.ndarray = field(repr=False)


class LearnedMetaController:
    """The learned upper level as the primitive env's ``meta_controller`` (``f(core, agents)``).

    For the agents the env passes (those entering a region outside their goal region), it builds the
    options-level observation from ``core`` with the builder ``OptionsCore.observe`` uses
    (`options_observation`: triad, ``action_mask``, ``came_from``), so the Q network sees what it sees
    in the options env, and takes ``argmax`` of the masked Q values, or with probability `epsilon` (the
    value of `helsa_torchrl.schedules.LinearEpsilon` the trainer sets) a uniformly random allowed
    direction, drawn from `rng` (a Generator or a seed); ``rng=None`` draws from the env's own seeded
    generator ``core.np_random`` (over a `BatchedCore`, each instance's own), as the built-in
    ``shortest_route`` does, so that seeding the env (per worker, per episode) seeds the exploration
    too. Picklable (it is built into env factories); in
    worker processes update it with `load_state_dict` / `set_epsilon` / `seed` (through TorchRL's
    dispatch, e.g. ``parallel_env.core.meta_controller.load_state_dict(sd)``).

    With ``record=True`` every call appends a `Decision` to `records` (call `clear_records`); the
    trainer itself learns from the options env, see `helsa_torchrl.train`.
    """

    def __init__(
        self,
        qnet: TensorDictModule,
        epsilon: float = 0.0,
        rng: np.random.Generator | int | None = None,
        view: int = 5,
        record: bool = False,
    ):
        self.qnet = qnet
        self.epsilon = check_epsilon("epsilon", epsilon)
        self.rng = rng if rng is None or isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.view = view
        self.record = record
        self.records: list[Decision] = []
        self._observers: dict[int, RegionObserver] = {}  # per instance of a batch (-1: a single core)

    def __call__(self, core: Any, agents: np.ndarray) -> np.ndarray:
        agents = np.asarray(agents, dtype=np.int64)
        obs = self.observe(core, agents)
        mask = obs["action_mask"].astype(bool)
        greedy = masked_argmax(q_values(self.qnet, obs), torch.from_numpy(mask)).numpy()
        actions = greedy.copy()
        for rows, rng in self._generators(core, agents):
            explore = rows[rng.random(rows.size) < self.epsilon]
            if explore.size:
                scores = np.where(mask[explore], rng.random((explore.size, mask.shape[1])), -1.0)
                actions[explore] = scores.argmax(axis=1)
        bad = ~mask[np.arange(agents.size), actions]
        if bad.any():  # no allowed direction at all (cannot happen on a connected map): the env's route
            from mapf_regions_env.routing import shortest_route

            batch = hasattr(core, "instance_core")
            actions[bad] = (
                core.next_route_step(agents[bad])[0] if batch else shortest_route(core, agents[bad])
            )
        if self.record:
            t = int(core.sim.t) if hasattr(core, "sim") else -1  # a batch has a clock per instance
            self.records.append(Decision(t, agents.copy(), obs, actions.copy(), greedy))
        return actions.astype(np.int64)

    def _generators(self, core: Any, agents: np.ndarray) -> list[tuple[np.ndarray, np.random.Generator]]:
        """(rows of `agents`, the generator they explore with): all rows with `rng`; else each
        instance's rows with that instance's own generator (one instance for a `MAPFCore`)."""
        rows = np.arange(agents.size)
        if self.rng is not None:
            return [(rows, self.rng)]
        if not hasattr(core, "instance_core"):
            return [(rows, core.np_random)]
        inst = agents // core.num_agents
        return [(rows[inst == i], core.cores[int(i)].np_random) for i in np.unique(inst)]

    def observe(self, core: Any, agents: np.ndarray) -> dict[str, np.ndarray]:
        """The options-level observation of `agents` (rows of `options_observation` of ``core``): a
        `MAPFCore` and its agents, or a `BatchedCore` and ascending global agents (the rows of each
        instance from its `instance_core`)."""
        if not hasattr(core, "instance_core"):
            return self._rows(core, -1, agents)
        m = core.num_agents
        inst = agents // m
        parts = [
            self._rows(core.instance_core(i), int(i), agents[inst == i] - i * m) for i in np.unique(inst)
        ]
        return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}

    def _rows(self, core: Any, key: int, agents: np.ndarray) -> dict[str, np.ndarray]:
        observer = self._observers.get(key)
        if observer is None or observer.regions is not core.regions:
            observer = self._observers[key] = RegionObserver(core.regions, self.view)
        full = options_observation(core, observer)
        return {name: value[agents] for name, value in full.items()}

    # -- updates (local, or in worker processes through TorchRL's batched-env dispatch) --
    def set_epsilon(self, epsilon: float) -> float:
        """Explore with probability `epsilon` (in [0, 1]) from the next decision on; returns it."""
        self.epsilon = check_epsilon("epsilon", epsilon)
        return self.epsilon

    def seed(self, seed: int) -> int:
        self.rng = np.random.default_rng(seed)
        return seed

    def load_state_dict(self, state_dict: dict[str, torch.Tensor]) -> bool:
        self.qnet.load_state_dict(state_dict)
        return True

    def clear_records(self) -> list[Decision]:
        records, self.records = self.records, []
        return records
