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
from ..regions import RegionRoutes
from ..rewards import extrinsic_reward, region_progress
from .core import MAPFCore, allowed_directions, check_directions
from .facade import RENDER_MODES, CoreFacade, JointFacade, ParallelFacade, check_render_mode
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


class OptionsLedger:
    """What the options step keeps per agent, for one instance (M agents) or B (B * M, instance b's at
    [b * M, (b + 1) * M)): the F pending since its last decision, that decision's region and part,
    the primitive steps since (``duration``) and whether its last subgoal was replaced (``invalid``).
    Its methods are the options step's rules for both `OptionsCore` and `BatchedOptionsCore`."""

    def __init__(self, config: OptionsConfig, num_agents: int):
        self.config = config
        self.pending_reward = np.zeros(num_agents)
        self.duration = np.zeros(num_agents, dtype=np.int64)
        self.invalid = np.zeros(num_agents, dtype=bool)
        self.decided_in = np.zeros(num_agents, dtype=np.int64)  # the region of each agent's last decision
        self.decided_part = np.zeros(num_agents, dtype=np.int64)

    def reset(self, agents: np.ndarray | slice, region: np.ndarray, part: np.ndarray) -> None:
        """A fresh episode for `agents`, now in `region` / `part` (theirs)."""
        self.pending_reward[agents] = 0.0
        self.duration[agents] = 0
        self.invalid[agents] = False
        self.decided_in[agents] = region
        self.decided_part[agents] = part

    def decide(self, core: Any, deciding: np.ndarray, chosen: np.ndarray) -> None:
        """Subgoals `chosen` for the `deciding` agents of `core` (a `MAPFCore` or `BatchedCore`): with
        ``invalid_subgoal="raise"`` a ValueError for a forbidden one before any state changes, else
        forbidden ones replaced by the env's own route (``core.route_directions``) and flagged."""
        if self.config.invalid_subgoal == "raise":
            check_directions(core, deciding, chosen)
        else:
            ok = allowed_directions(core, deciding, chosen)
            if not ok.all():
                self.invalid[deciding[~ok]] = True
                chosen = chosen.copy()
                chosen[~ok] = core.route_directions(deciding[~ok])
        core.set_subgoals(deciding, chosen)
        self.decided_in[deciding] = core.region[deciding]
        self.decided_part[deciding] = core.part[deciding]
        self.duration[deciding] = 0
        self.pending_reward[deciding] = 0.0

    def tick(self, arrived: np.ndarray, going: np.ndarray | None = None) -> None:
        """One primitive step of the agents `going` (default all): their durations and the F of those
        that `arrived` on their goal vertex."""
        if going is None:
            self.duration += 1
            self.pending_reward += extrinsic_reward(self.config, arrived)
        else:
            self.duration += going
            self.pending_reward += extrinsic_reward(self.config, arrived & going)

    def finish(
        self, ended: np.ndarray, region: np.ndarray, part: np.ndarray, routes: list[RegionRoutes]
    ) -> np.ndarray:
        """The rewards of the options that `ended` (agents now in `region` / `part`; `routes`: each
        instance's): their pending F plus, with ``region_progress_reward``, `region_progress` of those
        that ended in another region than they decided in; 0 elsewhere. Their pending F is paid."""
        rewards = np.where(ended, self.pending_reward, 0.0)
        if self.config.region_progress_reward:
            m = ended.size // len(routes)
            moved = np.flatnonzero(ended & (region != self.decided_in))
            for i in np.unique(moved // m):
                g = moved[moved // m == i]
                rewards[g] += region_progress(
                    self.config, routes[i], g - i * m, part[g], self.decided_part[g]
                )
        self.pending_reward[ended] = 0.0
        return rewards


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
        self.ledger = OptionsLedger(self.config, core.num_agents)
        self.ledger.reset(slice(None), core.region, core.part)
        return self.observe()

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Apply subgoals, run the low level until an option ends; returns (obs, rewards, durations)."""
        core = self.core
        ledger = self.ledger
        deciding = np.flatnonzero(core.needs_subgoal)
        ledger.invalid[:] = False
        if deciding.size:
            ledger.decide(core, deciding, np.asarray(actions)[deciding])
            self.primitive_obs = core.observe()  # the new subgoals' heuristic channels
        while True:
            # the low level sees the stacked primitive observations plus every agent's cell
            low_obs = {**self.primitive_obs, "position": core.positions()}
            if core.lifelong:  # the agents given a new goal by the last step
                low_obs["goal_reached"] = core.renewed
            low = np.asarray(self.low_level(low_obs))
            self.primitive_obs, _ = core.step(core.check_actions(low))
            ledger.tick(core.last_events.arrived)
            if self.on_primitive_step is not None:
                self.on_primitive_step(core)
            if core.needs_subgoal.any() or core.terminated or core.truncated:
                break
        ended = core.needs_subgoal | core.terminated | core.truncated
        rewards = ledger.finish(ended, core.region, core.part, [core.routes])
        return self.observe(), rewards, ledger.duration.copy()

    def observe(self) -> dict[str, np.ndarray]:
        return options_observation(self.core, self._observer)

    def agent_info(self) -> dict[str, np.ndarray]:
        info = self.core.agent_info()
        info["needs_subgoal"] = self.core.needs_subgoal.copy()
        info["duration"] = self.ledger.duration.copy()
        info["invalid_subgoal"] = self.ledger.invalid.copy()
        return info


class OptionsLevel(CoreFacade):
    """Mixin of both options-level facades: the options loop from keyword options (`OptionsCore`, its
    primitive `core`), and the `CoreFacade` hooks on it; a subclass sets its spaces in
    `_set_spaces(region_view)`."""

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
        self.core = self.options.core
        self.config = self.core.config
        self._set_spaces(self.options.config.region_view)

    def _set_spaces(self, region_view: int) -> None:
        raise NotImplementedError

    def _start(self, seed: int | None) -> dict[str, np.ndarray]:
        return self.options.reset(seed)

    def _run(self, joint: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Subgoals for the deciding agents (other entries are ignored), then primitive steps until an
        option ends; the rewards are the F of the options that ended."""
        obs, rewards, _ = self.options.step(joint)
        return obs, rewards

    def _agent_info(self) -> dict[str, np.ndarray]:
        return self.options.agent_info()


class OptionsParallelEnv(OptionsLevel, ParallelFacade, ParallelEnv):
    """Region subgoals as PettingZoo actions, with a low-level controller underneath (see module doc)."""

    metadata = {"name": "mapf_regions_env_options_v0", "render_modes": RENDER_MODES, "render_fps": 4}

    def _set_spaces(self, region_view: int) -> None:
        self._set_agents(options_observation_space(self.core.num_agents, region_view))

    def _check_given(self, given: np.ndarray) -> None:
        missing = np.flatnonzero(self.core.needs_subgoal & ~given)
        if missing.size:
            names = [self.possible_agents[i] for i in missing[:5]]
            raise ValueError(f"agents {names} need a subgoal but got no action")


class OptionsJointEnv(OptionsLevel, JointFacade, gymnasium.Env):
    """The options level as one gymnasium Env: stacked region triads, `MultiDiscrete([5] * M)` actions
    (entries of agents whose option is running are ignored); reward = `team_reward`, the mean of the
    agents' F (as the primitive joint view), the per-agent F in `info["rewards"]`."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 4}

    def _set_spaces(self, region_view: int) -> None:
        m = self.core.num_agents
        self.observation_space = options_observation_space(m, region_view, stacked=m)
        self.action_space = spaces.MultiDiscrete([5] * m)
