"""mapf_regions_env: a fast, torch-free MAPF environment with region subgoals (HELSA's two levels).

import mapf_regions_env
env = mapf_regions_env.parallel_env(map_size=40, num_agents=8)      # PettingZoo ParallelEnv
aec = mapf_regions_env.env()                                          # PettingZoo AECEnv
gym = gymnasium.make("mapf_regions_env:mapf_regions_env/MAPF-v0")     # gymnasium joint view
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec

from .config import EnvConfig
from .envs import MAPFCore, PrimitiveJointEnv, PrimitiveParallelEnv
from .instances import TABLE_I, Instance, generate_instance
from .movingai import load_movingai, save_movingai

__version__ = "0.1.0"
LEVELS = ("primitive",)


def parallel_env(level: str = "primitive", **kwargs: Any) -> PrimitiveParallelEnv:
    """The PettingZoo ParallelEnv of `level`; keyword options as in `EnvConfig`, plus `instance`,
    `meta_controller` and `render_mode`."""
    if level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}, got {level!r}")
    return PrimitiveParallelEnv(**kwargs)


def env(level: str = "primitive", **kwargs: Any):
    """The same environment as a PettingZoo AECEnv (agents act in turn, the step resolves jointly)."""
    return parallel_to_aec(parallel_env(level=level, **kwargs))


def _register() -> None:
    import gymnasium
    import pettingzoo

    gym_id = "mapf_regions_env/MAPF-v0"
    if gym_id not in gymnasium.registry:
        gymnasium.register(id=gym_id, entry_point="mapf_regions_env.envs.joint:PrimitiveJointEnv")
    if gym_id not in pettingzoo.parallel_registry:
        pettingzoo.register("parallel", gym_id, entry_point="mapf_regions_env:parallel_env")
        pettingzoo.register("aec", gym_id, entry_point="mapf_regions_env:env")


_register()

__all__ = [
    "TABLE_I",
    "EnvConfig",
    "Instance",
    "MAPFCore",
    "PrimitiveJointEnv",
    "PrimitiveParallelEnv",
    "env",
    "generate_instance",
    "load_movingai",
    "parallel_env",
    "save_movingai",
]
