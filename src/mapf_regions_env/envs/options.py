"""The options level (paper II-A): each decision picks an agent's next region; a low-level controller
then moves the agents at the primitive level until some agent's option ends.

Option life cycle, per agent:
1. The agent needs a subgoal (at reset, or when its previous option ended): `needs_subgoal` is set.
2. `step(actions)` applies its action: 0 = head for the goal vertex (only in its goal region),
   1..4 = the neighbouring region up/down/left/right (only along region-graph edges).
   Actions of agents whose option is still running are ignored. A direction that `action_mask`
   forbids is replaced by the shortest-route direction and flagged in `info["invalid_subgoal"]`
   (`invalid_subgoal="raise"`: a ValueError instead).
3. The low-level controller drives everyone, one primitive step at a time, until at least one agent's
   option ends — it enters another region (normally the target), or it arrives on its goal vertex
   while heading for it — or the episode ends.
4. Its reward is the extrinsic reward F (`extrinsic_reward` per arrival on its goal vertex) summed
   over the primitive steps since its last decision; `info["duration"]` is that number of steps, so
   an SMDP learner discounts the next value by gamma ** duration. With `region_progress_reward` = c
   (opt-in shaping, not in the paper; default 0) an option that ends in another region adds +c when
   that region is closer to the agent's goal region in the region graph than the region it decided
   in, and -c otherwise (distances between the agent's parts in the part graph, which change by at
   most 1 per hop, so no cycle of options earns anything); options ending on the goal vertex or at
   the episode's end add nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..config import OptionsConfig
from ..controllers import GreedyController
from ..instances import Instance
from ..observations import RegionObserver
from ..rewards import extrinsic_reward, region_progress, team_reward
from ..routing import shortest_route
from .core import MAPFCore, allowed_directions
from .facade import RENDER_MODES, CoreFacade, ParallelFacade, check_render_mode
from .primitive import make_core

LowLevelFn = Callable[[dict[str, np.ndarray]], np.ndarray]
OPTIONS_FIELDS = tuple(f.name for f in fields(OptionsConfig))


def make_options_core(
    instance: Instance | None, low_level: LowLevelFn | None, max_cycles: int | None, options: dict[str, Any]
) -> OptionsCore:
    """The options loop from keyword options: `OptionsConfig` fields for the level, the rest `EnvConfig`."""
    level = OptionsConfig(**{k: v for k, v in options.items() if k in OPTIONS_FIELDS})
    env_options = {k: v for k, v in options.items() if k not in OPTIONS_FIELDS}
    core = make_core(instance, None, max_cycles, env_options, auto_subgoals=False, also_valid=OPTIONS_FIELDS)
    return OptionsCore(core, low_level, level)


def options_observation_space(m: int, view: int, stacked: int | None = None) -> spaces.Dict:
    """One agent's region triad <N, T, H~> over view x view regions (stacked: M agents at once)."""
    lead = () if stacked is None else (stacked,)
    grid = (*lead, view, view)
    return spaces.Dict(
        {
            "agents": spaces.Box(0, m, grid, np.int32),
            "targets": spaces.Box(0, m, grid, np.int32),
            "heuristic": spaces.Box(0, 1, (*lead, 4, view, view), np.uint8),
            "off_map": spaces.Box(0, 1, grid, np.uint8),
            "action_mask": spaces.Box(0, 1, (*lead, 5), np.int8),
            "came_from": spaces.Box(0, 1, (*lead, 5), np.int8),
        }
    )


def options_observation(core: MAPFCore, observer: RegionObserver) -> dict[str, np.ndarray]:
    """Every agent's options observation from `core`: the triad, ``action_mask`` and ``came_from``
    (one-hot direction of the previous region, 0 = none). The one builder, also for meta controllers."""
    heading_out = core.sub_target != core.region
    obs = observer.observe(core.region, core.sub_target, heading_out, core.routes, core.part)
    everyone = np.arange(core.num_agents)
    obs["action_mask"] = core.valid_directions(everyone).astype(np.int8)
    previous = core.came_from[:, None]  # -1 (none yet) must not match the -1 of off-map neighbours
    came = (core.regions.neighbor[core.region, 1:] == previous) & (previous >= 0)
    obs["came_from"] = np.concatenate([~came.any(axis=1, keepdims=True), came], axis=1).astype(np.int8)
    return obs


class OptionsCore:
    """Array-level options loop shared by the PettingZoo and gymnasium facades."""

    def __init__(self, core: MAPFCore, low_level: LowLevelFn | None, config: OptionsConfig):
        if low_level is not None and not callable(low_level):
            raise ValueError(f"low_level must be a callable from observations to actions, got {low_level!r}")
        self.core = core
        self.low_level = low_level
        self._default_low_level = low_level is None  # the built-in greedy controller, reseeded by reset
        self.config = config.check()
        self._observer: RegionObserver | None = None
        self.on_primitive_step: Callable[[MAPFCore], None] | None = None  # e.g. an EpisodeRecorder

    def reset(self, seed: int | None) -> dict[str, np.ndarray]:
        core = self.core
        self.primitive_obs = core.reset(seed)
        if self._default_low_level and (self.low_level is None or seed is not None):
            self.low_level = GreedyController(seed=seed)
        if self._observer is None or self._observer.regions is not core.regions:
            self._observer = RegionObserver(core.regions, self.config.region_view)
        m = core.num_agents
        self.pending_reward = np.zeros(m)
        self.duration = np.zeros(m, dtype=np.int64)  # primitive steps since the last decision
        self.invalid = np.zeros(m, dtype=bool)
        self.decided_in = core.region.copy()  # the region of each agent's last decision
        self.decided_part = core.part.copy()
        return self.observe()

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Apply subgoals, run the low level until an option ends; returns (obs, rewards, durations)."""
        core = self.core
        deciding = np.flatnonzero(core.needs_subgoal)
        self.invalid[:] = False
        if deciding.size:
            chosen = np.asarray(actions)[deciding]
            if self.config.invalid_subgoal == "shortest_route":
                ok = allowed_directions(core, deciding, chosen)
                if not ok.all():
                    self.invalid[deciding[~ok]] = True
                    chosen = chosen.copy()
                    chosen[~ok] = core._meta_directions(deciding[~ok], shortest_route)
            core.set_subgoals(deciding, chosen)
            self.decided_in[deciding] = core.region[deciding]
            self.decided_part[deciding] = core.part[deciding]
            self.duration[deciding] = 0
            self.pending_reward[deciding] = 0.0
            self.primitive_obs = core.observe()  # the new subgoals' heuristic channels
        while True:
            # the low level sees the stacked primitive observations plus every agent's cell
            low = np.asarray(self.low_level({**self.primitive_obs, "position": core.positions()}))
            self.primitive_obs, _ = core.step(core.check_actions(low))
            self.duration += 1
            if self.on_primitive_step is not None:
                self.on_primitive_step(core)
            self.pending_reward += extrinsic_reward(self.config, core.last_events.arrived)
            if core.needs_subgoal.any() or core.terminated or core.truncated:
                break
        ended = core.needs_subgoal | core.terminated | core.truncated
        rewards = np.where(ended, self.pending_reward, 0.0)
        if self.config.region_progress_reward:
            moved = np.flatnonzero(ended & (core.region != self.decided_in))
            rewards[moved] += region_progress(
                self.config, core.routes, moved, core.part[moved], self.decided_part[moved]
            )
        self.pending_reward[ended] = 0.0
        return self.observe(), rewards, self.duration.copy()

    def observe(self) -> dict[str, np.ndarray]:
        return options_observation(self.core, self._observer)

    def agent_info(self) -> dict[str, np.ndarray]:
        info = self.core.agent_info()
        info["needs_subgoal"] = self.core.needs_subgoal.copy()
        info["duration"] = self.duration.copy()
        info["invalid_subgoal"] = self.invalid.copy()
        return info


class OptionsParallelEnv(ParallelFacade, ParallelEnv):
    """Region subgoals as PettingZoo actions, with a low-level controller underneath (see module doc)."""

    metadata = {"name": "mapf_regions_env_options_v0", "render_modes": RENDER_MODES, "render_fps": 4}

    def __init__(
        self,
        instance: Instance | None = None,
        low_level: LowLevelFn | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        **options: Any,
    ):
        self.render_mode = check_render_mode(render_mode)
        self.options = make_options_core(instance, low_level, max_cycles, options)
        self.core = core = self.options.core
        region_view = self.options.config.region_view
        self.config = core.config
        self.possible_agents = [f"agent_{i}" for i in range(core.num_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        space = options_observation_space(core.num_agents, region_view)
        self.observation_spaces = dict.fromkeys(self.possible_agents, space)
        act = spaces.Discrete(5)
        self.action_spaces = dict.fromkeys(self.possible_agents, act)

    def _start(self, seed: int | None) -> dict[str, np.ndarray]:
        return self.options.reset(seed)

    def _run(self, joint: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Subgoals for the deciding agents (other entries are ignored), then primitive steps until an
        option ends; the rewards are the F of the options that ended."""
        obs, rewards, _ = self.options.step(joint)
        return obs, rewards

    def _agent_info(self) -> dict[str, np.ndarray]:
        return self.options.agent_info()

    def _check_given(self, given: np.ndarray) -> None:
        missing = np.flatnonzero(self.core.needs_subgoal & ~given)
        if missing.size:
            names = [self.possible_agents[i] for i in missing[:5]]
            raise ValueError(f"agents {names} need a subgoal but got no action")


class OptionsJointEnv(CoreFacade, gymnasium.Env):
    """The options level as one gymnasium Env: stacked region triads, `MultiDiscrete([5] * M)` actions
    (entries of agents whose option is running are ignored); reward = `team_reward`, the mean of the
    agents' F (as the primitive joint view), the per-agent F in `info["rewards"]`."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 4}

    def __init__(
        self,
        instance: Instance | None = None,
        low_level: LowLevelFn | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        **options: Any,
    ):
        self.render_mode = check_render_mode(render_mode)
        self.options = make_options_core(instance, low_level, max_cycles, options)
        self.core = core = self.options.core
        region_view = self.options.config.region_view
        m = core.num_agents
        self.observation_space = options_observation_space(m, region_view, stacked=m)
        self.action_space = spaces.MultiDiscrete([5] * m)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        obs = self.options.reset(seed)
        return obs, self._info(np.zeros(self.core.num_agents))

    def step(self, action):
        if self.core.instance is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action)
        if a.shape != (self.core.num_agents,) or a.dtype.kind not in "iu":
            raise ValueError(
                f"action must be an integer array of shape ({self.core.num_agents},), got {a.shape}"
            )
        if (a < 0).any() or (a > 4).any():
            raise ValueError("actions must be in [0, 5)")
        obs, rewards, _ = self.options.step(a)
        return obs, team_reward(rewards), self.core.terminated, self.core.truncated, self._info(rewards)

    def _info(self, rewards: np.ndarray) -> dict[str, np.ndarray]:
        """The same keys at every step (metrics: `metrics()`); the per-agent F in `rewards`."""
        info = self.options.agent_info()
        info["rewards"] = rewards
        return info
