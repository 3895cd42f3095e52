"""The gymnasium joint view: one Env whose observation stacks every agent's arrays (no dicts per agent).

Reward: `rewards.team_reward`, the mean of the per-agent rewards (in team mode they are all equal),
as at the options level; the per-agent rewards are in `info["rewards"]`.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from .facade import RENDER_MODES, JointFacade
from .primitive import PrimitiveLevel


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


class PrimitiveJointEnv(PrimitiveLevel, JointFacade, gymnasium.Env):
    """All agents as one gymnasium Env: Dict of stacked arrays in, `MultiDiscrete([5] * M)` out."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 4}

    def _set_spaces(self) -> None:
        m = self.core.num_agents
        self.observation_space = joint_observation_space(m, self.config.fov)
        self.action_space = spaces.MultiDiscrete([5] * m)
