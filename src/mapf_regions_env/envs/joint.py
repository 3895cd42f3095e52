"""The gymnasium joint view: one Env whose observation stacks every agent's arrays (no dicts per agent).

Reward: `rewards.team_reward`, the mean of the per-agent rewards (in team mode they are all equal),
as at the options level; the per-agent rewards are in `info["rewards"]`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from ..instances import Instance
from ..rewards import team_reward
from .core import MetaControllerFn
from .facade import RENDER_MODES, CoreFacade, check_render_mode
from .primitive import make_core


def joint_observation_space(m: int, fov: int) -> spaces.Dict:
    """Stacked observations of all M agents, in `agent_0..agent_{M-1}` order."""
    return spaces.Dict(
        {
            "agents": spaces.Box(0, 1, (m, fov, fov), np.uint8),
            "obstacles": spaces.Box(0, 1, (m, fov, fov), np.uint8),
            "heuristic": spaces.Box(0, 1, (m, 4, fov, fov), np.uint8),
            "action_mask": spaces.Box(0, 1, (m, 5), np.int8),
        }
    )


class PrimitiveJointEnv(CoreFacade, gymnasium.Env):
    """All agents as one gymnasium Env: Dict of stacked arrays in, `MultiDiscrete([5] * M)` out."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 4}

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
        m = self.core.num_agents
        self.observation_space = joint_observation_space(m, self.config.fov)
        self.action_space = spaces.MultiDiscrete([5] * m)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        obs = self.core.reset(seed)
        return obs, self._info(np.zeros(self.core.num_agents))

    def step(self, action):
        if self.core.instance is None:
            raise RuntimeError("call reset() before step()")
        obs, rewards = self.core.step(self.core.check_actions(action))
        return obs, team_reward(rewards), self.core.terminated, self.core.truncated, self._info(rewards)

    def _info(self, rewards: np.ndarray) -> dict[str, np.ndarray]:
        """The same keys at every step (metrics: `metrics()`); the per-agent rewards in `rewards`."""
        info = self.core.agent_info()
        info["rewards"] = rewards
        return info
