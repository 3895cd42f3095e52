"""mapf_regions_env: a fast, torch-free MAPF environment with region subgoals (HELSA's two levels).

import mapf_regions_env
env = mapf_regions_env.parallel_env(map_size=40, num_agents=8)      # PettingZoo ParallelEnv
aec = mapf_regions_env.env()                                          # PettingZoo AECEnv
gym = gymnasium.make("mapf_regions_env:mapf_regions_env/MAPF-v0")     # gymnasium joint view
vec = gymnasium.make_vec("mapf_regions_env/MAPF-v0", num_envs=64)     # 64 instances, one call per step
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec

from .config import EnvConfig, OptionsConfig
from .envs import MAPFCore, OptionsJointEnv, OptionsParallelEnv, PrimitiveJointEnv, PrimitiveParallelEnv
from .instances import TABLE_I, Instance, generate_instance, plant_dead_end_swaps
from .movingai import load_movingai, save_movingai

__version__ = "0.2.0"
LEVELS = {"primitive": PrimitiveParallelEnv, "options": OptionsParallelEnv}


def parallel_env(level: str = "primitive", **kwargs: Any) -> PrimitiveParallelEnv | OptionsParallelEnv:
    """The PettingZoo ParallelEnv of `level` ("primitive": one move per agent per step; "options": one
    region subgoal per decision). Keyword options as in `EnvConfig`, plus `instance`, `render_mode`,
    and `meta_controller` (primitive) or `low_level` and the `OptionsConfig` fields (options)."""
    if level not in LEVELS:
        raise ValueError(f"level must be one of {tuple(LEVELS)}, got {level!r}")
    return LEVELS[level](**kwargs)


def options_env(**kwargs: Any):
    """The options level as a PettingZoo AECEnv."""
    return env(level="options", **kwargs)


def options_parallel_env(**kwargs: Any) -> OptionsParallelEnv:
    """The options level as a PettingZoo ParallelEnv (same as `parallel_env(level="options")`)."""
    return OptionsParallelEnv(**kwargs)


def env(level: str = "primitive", **kwargs: Any):
    """The same environment as a PettingZoo AECEnv (agents act in turn, the step resolves jointly)."""
    return parallel_to_aec(parallel_env(level=level, **kwargs))


def _register() -> None:
    import gymnasium
    import pettingzoo

    for env_id, joint, vector, parallel, aec in (
        (
            "mapf_regions_env/MAPF-v0",
            "envs.joint:PrimitiveJointEnv",
            "envs.batched:PrimitiveVectorEnv",
            "parallel_env",
            "env",
        ),
        (
            "mapf_regions_env/MAPFOptions-v0",
            "envs.options:OptionsJointEnv",
            "envs.batched_options:OptionsVectorEnv",
            "options_parallel_env",
            "options_env",
        ),
    ):
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=f"mapf_regions_env.{joint}",
                vector_entry_point=f"mapf_regions_env.{vector}",
            )
        if env_id not in pettingzoo.parallel_registry:
            pettingzoo.register("parallel", env_id, entry_point=f"mapf_regions_env:{parallel}")
            pettingzoo.register("aec", env_id, entry_point=f"mapf_regions_env:{aec}")


_register()

__all__ = [
    "TABLE_I",
    "EnvConfig",
    "Instance",
    "MAPFCore",
    "OptionsConfig",
    "OptionsJointEnv",
    "OptionsParallelEnv",
    "PrimitiveJointEnv",
    "PrimitiveParallelEnv",
    "env",
    "generate_instance",
    "plant_dead_end_swaps",
    "options_env",
    "options_parallel_env",
    "load_movingai",
    "parallel_env",
    "save_movingai",
]
