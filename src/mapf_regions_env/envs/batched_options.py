"""B options-level instances stepped together: `OptionsCore`'s loop over one `BatchedCore`.

Each sub-instance takes its own options step: its deciding agents get their subgoals, then its low level
drives it one primitive step at a time until one of its options ends or its episode does. The primitive
steps of every instance still inside its options step are one vectorised call; an instance whose step
has ended rests until the others' end (``BatchedCore.step(active=...)``). The options step's rules
(the invalid-subgoal check or fallback, F, durations, the region-progress reward) are
`options.OptionsLedger`'s, as the single env's.

The low level is batched: a callable from the stacked primitive observations of all instances (the
(B, M, ...) arrays of `BatchedCore.observe`, ``position`` (B, M, 2) and ``active`` (B,) bool, the
instances that take this primitive step) to (B, M) moves; rows of resting instances are ignored. The
default runs one `GreedyController` per instance, seeded as the single env's (`reset(seed=s)`: s + i),
on the active instances only, so sub-instance i reset with seed s behaves exactly like `OptionsJointEnv`
reset with seed s + i, over whole episodes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..config import EnvConfig, OptionsConfig
from ..controllers import GreedyController
from ..observations import RegionObserver
from .batched import BatchedCore, BatchedVectorEnv, check_vector_options
from .core import check_actions
from .options import OptionsLedger, make_options_core, options_observation, options_observation_space

BatchedLowLevelFn = Callable[[dict[str, np.ndarray]], np.ndarray]


class GreedyPerInstance:
    """The options env's default low level for B instances: one seeded `GreedyController` each, called
    only for the instances that take the step (so each draws exactly what the single env's draws)."""

    def __init__(self, num_envs: int):
        self.controllers: list[GreedyController | None] = [None] * num_envs

    def reset(self, seed: int | None, which: np.ndarray) -> None:
        """As `OptionsCore.reset`: a new controller on a seeded reset (seed + i) or where none is yet."""
        for i in which:
            if seed is not None or self.controllers[i] is None:
                self.controllers[i] = GreedyController(seed=None if seed is None else seed + int(i))

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        active = obs["active"]
        moves = np.zeros(obs["action_mask"].shape[:2], dtype=np.int64)
        keys = ("agents", "heuristic", "action_mask")  # what the controller reads
        for i in np.flatnonzero(active):
            moves[i] = self.controllers[i]({key: obs[key][i] for key in keys})
        return moves


class BatchedOptionsCore:
    """`num_envs` options-level episodes as (B, M) arrays (see the module doc)."""

    def __init__(
        self,
        config: EnvConfig,
        options: OptionsConfig,
        num_envs: int,
        low_level: BatchedLowLevelFn | None = None,
    ):
        if low_level is not None and not callable(low_level):
            raise ValueError(f"low_level must be a callable from observations to actions, got {low_level!r}")
        self.core = core = BatchedCore(config, num_envs, auto_subgoals=False)
        self.config = options.check()
        self.num_envs, self.num_agents = core.num_envs, core.num_agents
        self.low_level = low_level if low_level is not None else GreedyPerInstance(core.num_envs)
        self._observers: list[RegionObserver | None] = [None] * core.num_envs
        self.ledger = OptionsLedger(self.config, core.num_envs * core.num_agents)

    @property
    def loaded(self) -> np.ndarray:
        return self.core.loaded

    @property
    def terminated(self) -> np.ndarray:
        return self.core.terminated

    @property
    def truncated(self) -> np.ndarray:
        return self.core.truncated

    def reset(self, seed: int | None = None, envs: np.ndarray | None = None) -> None:
        """`BatchedCore.reset` (instance i with seed + i), and each reset instance's options state."""
        core = self.core
        core.reset(seed, envs)
        which = np.arange(self.num_envs) if envs is None else np.flatnonzero(envs)
        if isinstance(self.low_level, GreedyPerInstance):
            self.low_level.reset(seed, which)
        agents = np.isin(core.inst, which)
        self.ledger.reset(agents, core.region[agents], core.part[agents])

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Subgoals for the deciding agents of the `active` instances (default all; the other entries
        are ignored), then primitive steps until each active instance's option ends; returns (B, M)
        rewards (the F of the options that ended) and durations."""
        core, b, m = self.core, self.num_envs, self.num_agents
        running = np.ones(b, dtype=bool) if active is None else np.array(active, dtype=bool)
        stepped = running[core.inst]
        deciding = np.flatnonzero(core.needs_subgoal & stepped)
        ledger = self.ledger
        ledger.invalid[stepped] = False
        if deciding.size:
            ledger.decide(core, deciding, np.asarray(actions).reshape(-1)[deciding])
        while running.any():
            obs = core.observe()
            obs["position"], obs["active"] = core.positions(), running.copy()
            if core.lifelong:  # the agents given a new goal by the last step
                obs["goal_reached"] = core.renewed.reshape(b, m)
            core.step(core.check_actions(self.low_level(obs)), active=running)
            ledger.tick(core.arrived, running[core.inst])
            ended_here = core.needs_subgoal.reshape(b, m).any(axis=1) | core.terminated | core.truncated
            running &= ~ended_here
        ended = stepped & (core.needs_subgoal | (core.terminated | core.truncated)[core.inst])
        routes = [single.routes for single in core.cores]
        rewards = ledger.finish(ended, core.region, core.part, routes)
        return rewards.reshape(b, m), ledger.duration.reshape(b, m).copy()

    def observe(self) -> dict[str, np.ndarray]:
        """(B, M, ...) options observations: `options_observation` of each instance (the one builder)."""
        parts = []
        for i in range(self.num_envs):
            single = self.core.instance_core(i)
            observer = self._observers[i]
            if observer is None or observer.regions is not single.regions:
                observer = self._observers[i] = RegionObserver(single.regions, self.config.region_view)
            parts.append(options_observation(single, observer))
        return {key: np.stack([p[key] for p in parts]) for key in parts[0]}

    def agent_info(self) -> dict[str, np.ndarray]:
        shape = (self.num_envs, self.num_agents)
        info = self.core.agent_info()
        info["needs_subgoal"] = self.core.needs_subgoal.reshape(shape).copy()
        info["duration"] = self.ledger.duration.reshape(shape).copy()
        info["invalid_subgoal"] = self.ledger.invalid.reshape(shape).copy()
        return info

    def metrics(self) -> dict[str, np.ndarray]:
        return self.core.metrics()


class OptionsVectorEnv(BatchedVectorEnv):
    """The options level's joint view (`OptionsJointEnv`) of `num_envs` instances as one `VectorEnv`,
    over `BatchedOptionsCore` (``low_level``: a batched low level, see the module doc).

    Autoreset, seeding and infos as `PrimitiveVectorEnv` (NEXT_STEP; sub-env i of `reset(seed=s)` is
    seeded with s + i); the reward is the mean F of each sub-env's agents (`rewards.team_reward`), the
    per-agent F in ``info["rewards"]``, with ``needs_subgoal``, ``duration`` and ``invalid_subgoal``.
    """

    def __init__(
        self,
        num_envs: int = 1,
        low_level: BatchedLowLevelFn | None = None,
        max_cycles: int | None = None,
        **options: Any,
    ):
        check_vector_options(options)
        single = make_options_core(None, None, max_cycles, options)  # bad options raise here
        self.core = BatchedOptionsCore(single.core.config, single.config, num_envs, low_level)
        self.config = self.core.core.config
        m = self.core.num_agents
        self._set_spaces(options_observation_space(m, single.config.region_view, stacked=m))

    def step(self, actions):
        core = self.core
        self._check_loaded()
        a = check_actions(actions, (self.num_envs, self.core.num_agents))
        again = self._autoreset
        rewards, _ = core.step(a, active=~again)
        return self._ended(rewards, again)
