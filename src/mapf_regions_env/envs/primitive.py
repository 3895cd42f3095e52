"""The primitive-level PettingZoo ParallelEnv: a thin dict facade over `MAPFCore`."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..config import EnvConfig
from ..instances import Instance
from .core import MAPFCore, MetaControllerFn
from .facade import RENDER_MODES, CoreFacade, check_render_mode, info_dicts, per_agent


def primitive_observation_space(fov: int) -> spaces.Dict:
    """One agent's observation: the triad <A, O, H> over its l x l FoV, plus the action mask."""
    cell = spaces.Box(0, 1, (fov, fov), np.uint8)
    return spaces.Dict(
        {
            "agents": cell,
            "obstacles": spaces.Box(0, 1, (fov, fov), np.uint8),
            "heuristic": spaces.Box(0, 1, (4, fov, fov), np.uint8),
            "action_mask": spaces.Box(0, 1, (5,), np.int8),
        }
    )


def make_core(
    instance: Instance | None,
    meta_controller: MetaControllerFn | None,
    max_cycles: int | None,
    options: dict[str, Any],
    auto_subgoals: bool = True,
) -> MAPFCore:
    """Build the core from keyword options; `max_cycles` is PettingZoo's name for the step limit."""
    if max_cycles is not None:
        if options.get("max_episode_steps") not in (None, max_cycles):
            raise ValueError("give max_episode_steps or max_cycles, not both")
        options = {**options, "max_episode_steps": max_cycles}
    known = EnvConfig.__dataclass_fields__
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown}; valid options: {sorted(known)}")
    return MAPFCore(EnvConfig(**options), instance, meta_controller, auto_subgoals=auto_subgoals)


class PrimitiveParallelEnv(CoreFacade, ParallelEnv):
    """MAPF with region subgoals, one primitive action per agent per step (PettingZoo Parallel API).

    Actions: 0 stay, 1 up, 2 down, 3 left, 4 right. Agents missing from the action dict stay.
    """

    metadata = {
        "name": "mapf_regions_env_v0",
        "render_modes": RENDER_MODES,
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        instance: Instance | None = None,
        meta_controller: MetaControllerFn | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        **options: Any,
    ):
        self.render_mode = check_render_mode(render_mode)
        self.core = make_core(instance, meta_controller, max_cycles, options)
        self.config = self.core.config
        self.possible_agents = [f"agent_{i}" for i in range(self.core.num_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        obs_space = primitive_observation_space(self.config.fov)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        act_space = spaces.Discrete(5)
        self.action_spaces = {a: act_space for a in self.possible_agents}
        h, w = self.config.map_size
        self.state_space = spaces.Box(0, 1, (3, h, w), np.uint8)

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.reset_arrays(seed)
        return per_agent(self.possible_agents, obs), info_dicts(self.possible_agents, infos, None)

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        agents = self.agents
        joint = joint_actions(actions, self.possible_agents, self._index)[0]
        obs, rewards, term, trunc, infos = self._advance(joint)
        final = self.core.metrics() if term or trunc else None
        return (
            per_agent(self.possible_agents, obs),
            dict(zip(agents, rewards.tolist())),
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc),
            info_dicts(self.possible_agents, infos, final),
        )

    # The same episode as stacked (M, ...) arrays in agent order, for vectorised wrappers (TorchRL's, in
    # helsa_torchrl.envs) that would otherwise take the per-agent dicts apart again.
    def reset_arrays(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """`reset` as stacked arrays: (observations, infos)."""
        obs = self.core.reset(seed)
        self.agents = self.possible_agents[:]
        if seed is not None:  # one Discrete(5) object serves every agent
            self.action_spaces[self.possible_agents[0]].seed(seed)
        return obs, self.core.agent_info()

    def step_arrays(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, bool, bool, dict[str, np.ndarray]]:
        """`step` with an (M,) action array, as stacked arrays: (observations, rewards (M,), terminated,
        truncated, infos); the final metrics are `metrics()`."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        return self._advance(self.core.check_actions(actions))

    def _advance(self, joint: np.ndarray):
        obs, rewards = self.core.step(joint)
        term, trunc = self.core.terminated, self.core.truncated
        if term or trunc:
            self.agents = []
        return obs, rewards, term, trunc, self.core.agent_info()


def joint_actions(
    actions: dict[str, Any], agents: list[str], index: dict[str, int]
) -> tuple[np.ndarray, np.ndarray]:
    """(M,) int64 actions from a PettingZoo action dict (missing agents get 0), and which agents
    were given one; a ValueError names an unknown agent or a value outside [0, 5)."""
    names = list(actions)
    values = np.array(list(actions.values()))
    if names == agents:  # the usual case: every agent, in order
        joint, given = values, np.ones(len(agents), dtype=bool)
    else:
        try:
            idx = [index[a] for a in names]
        except KeyError as err:
            raise ValueError(f"action for unknown agent {err.args[0]!r}") from None
        joint, given = np.zeros(len(agents), dtype=np.int64), np.zeros(len(agents), dtype=bool)
        given[idx] = True
    if values.size:
        if values.ndim != 1 or values.dtype.kind not in "iu":
            bad = next(v for v in actions.values() if not _is_int(v))
            raise ValueError(f"actions must be integers in [0, 5), got {bad!r}")
        if values.min() < 0 or values.max() > 4:
            i = int(np.flatnonzero((values < 0) | (values > 4))[0])
            raise ValueError(f"action {values[i].item()!r} for {names[i]} is outside the action space [0, 5)")
        if joint is not values:
            joint[idx] = values
    return joint.astype(np.int64, copy=False), given


def _is_int(v: Any) -> bool:
    return np.ndim(v) == 0 and np.issubdtype(np.asarray(v).dtype, np.integer)
