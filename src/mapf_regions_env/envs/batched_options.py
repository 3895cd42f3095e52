"""B options-level instances stepped together: `OptionsCore`'s loop over one `BatchedCore`.

Each sub-instance takes its own options step: its deciding agents get their subgoals, then its low level
drives it one primitive step at a time until one of its options ends or its episode does. The primitive
steps of every instance still inside its options step are one vectorised call; an instance whose step
has ended rests until the others' end (``BatchedCore.step(active=...)``).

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
from ..rewards import extrinsic_reward, region_progress
from .batched import BatchedCore, BatchedVectorEnv, check_vector_options
from .core import allowed_directions
from .options import make_options_core, options_observation, options_observation_space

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
        n = core.num_envs * core.num_agents
        self.pending_reward = np.zeros(n)
        self.duration = np.zeros(n, dtype=np.int64)  # primitive steps since the agent's last decision
        self.invalid = np.zeros(n, dtype=bool)
        self.decided_in = np.zeros(n, dtype=np.int64)  # the region of each agent's last decision
        self.decided_part = np.zeros(n, dtype=np.int64)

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
        self.pending_reward[agents] = 0.0
        self.duration[agents] = 0
        self.invalid[agents] = False
        self.decided_in[agents] = core.region[agents]
        self.decided_part[agents] = core.part[agents]

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Subgoals for the deciding agents of the `active` instances (default all; the other entries
        are ignored), then primitive steps until each active instance's option ends; returns (B, M)
        rewards (the F of the options that ended) and durations."""
        core, b, m = self.core, self.num_envs, self.num_agents
        running = np.ones(b, dtype=bool) if active is None else np.array(active, dtype=bool)
        stepped = running[core.inst]
        deciding = np.flatnonzero(core.needs_subgoal & stepped)
        chosen = self._checked_choices(np.asarray(actions).reshape(-1)[deciding], deciding)
        self.invalid[stepped] = False
        if deciding.size:
            if self.config.invalid_subgoal == "shortest_route":
                ok = allowed_directions(core, deciding, chosen)
                if not ok.all():
                    self.invalid[deciding[~ok]] = True
                    chosen = chosen.copy()
                    chosen[~ok] = core.route_choice(deciding[~ok])[0]
            core.set_subgoals(deciding, chosen)
            self.decided_in[deciding] = core.region[deciding]
            self.decided_part[deciding] = core.part[deciding]
            self.duration[deciding] = 0
            self.pending_reward[deciding] = 0.0
        while running.any():
            obs = core.observe()
            obs["position"], obs["active"] = core.positions(), running.copy()
            core.step(core.check_actions(self.low_level(obs)), active=running)
            going = running[core.inst]
            self.duration += going
            self.pending_reward += extrinsic_reward(self.config, core.arrived & going)
            ended_here = core.needs_subgoal.reshape(b, m).any(axis=1) | core.terminated | core.truncated
            running &= ~ended_here
        ended = stepped & (core.needs_subgoal | (core.terminated | core.truncated)[core.inst])
        rewards = np.where(ended, self.pending_reward, 0.0)
        if self.config.region_progress_reward:
            moved = np.flatnonzero(ended & (core.region != self.decided_in))
            for i in np.unique(core.inst[moved]):
                g = moved[core.inst[moved] == i]
                rewards[g] += region_progress(
                    self.config, core.cores[i].routes, g - i * m, core.part[g], self.decided_part[g]
                )
        self.pending_reward[ended] = 0.0
        return rewards.reshape(b, m), self.duration.reshape(b, m).copy()

    def _checked_choices(self, chosen: np.ndarray, deciding: np.ndarray) -> np.ndarray:
        """With ``invalid_subgoal="raise"``: a ValueError for the first forbidden direction, before any
        state changes (as `MAPFCore.set_subgoals`' check)."""
        if self.config.invalid_subgoal == "raise" and deciding.size:
            self.core.check_directions(deciding, chosen)
        return chosen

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
        info["duration"] = self.duration.reshape(shape).copy()
        info["invalid_subgoal"] = self.invalid.reshape(shape).copy()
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
        a = np.asarray(actions)
        if a.shape != (self.num_envs, self.core.num_agents) or a.dtype.kind not in "iu":
            raise ValueError(
                f"actions must be an integer array of shape {(self.num_envs, self.core.num_agents)}, "
                f"got {a.dtype} {a.shape}"
            )
        if (a < 0).any() or (a > 4).any():
            i, j = np.argwhere((a < 0) | (a > 4))[0]
            raise ValueError(f"action {a[i, j].item()!r} for agent {j} of env {i} is outside [0, 5)")
        again = self._autoreset
        rewards, _ = core.step(a, active=~again)
        return self._ended(rewards, again)
