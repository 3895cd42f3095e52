"""The primitive-level PettingZoo ParallelEnv: a thin dict facade over `MAPFCore`."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..config import EnvConfig
from ..instances import Instance
from .core import MAPFCore, MetaControllerFn
from .facade import RENDER_MODES, CoreFacade, ParallelFacade, check_render_mode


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
    also_valid: tuple[str, ...] = (),
) -> MAPFCore:
    """Build the core from keyword options; `max_cycles` is PettingZoo's name for the step limit.
    `also_valid`: the caller's own option names, listed in the unknown-option error."""
    if max_cycles is not None:
        if options.get("max_episode_steps") not in (None, max_cycles):
            raise ValueError("give max_episode_steps or max_cycles, not both")
        options = {**options, "max_episode_steps": max_cycles}
    known = EnvConfig.__dataclass_fields__
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown}; valid options: {sorted([*known, *also_valid])}")
    return MAPFCore(EnvConfig(**options), instance, meta_controller, auto_subgoals=auto_subgoals)


class PrimitiveLevel(CoreFacade):
    """Mixin of both primitive-level facades: the core from keyword options, and the `CoreFacade`
    hooks on it; a subclass sets its spaces in `_set_spaces()`."""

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
        self._set_spaces()

    def _set_spaces(self) -> None:
        raise NotImplementedError

    def _start(self, seed: int | None) -> dict[str, np.ndarray]:
        return self.core.reset(seed)

    def _run(self, joint: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        return self.core.step(joint)

    def _agent_info(self) -> dict[str, np.ndarray]:
        return self.core.agent_info()


class PrimitiveParallelEnv(PrimitiveLevel, ParallelFacade, ParallelEnv):
    """MAPF with region subgoals, one primitive action per agent per step (PettingZoo Parallel API).

    Actions: 0 stay, 1 up, 2 down, 3 left, 4 right. Agents missing from the action dict stay.
    """

    metadata = {
        "name": "mapf_regions_env_v0",
        "render_modes": RENDER_MODES,
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def _set_spaces(self) -> None:
        self._set_agents(primitive_observation_space(self.config.fov))
        h, w = self.config.map_size
        self.state_space = spaces.Box(0, 1, (3, h, w), np.uint8)
