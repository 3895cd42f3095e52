"""What every facade over `MAPFCore` shares: the render-mode check, per-agent dicts built from stacked
arrays, read access to the episode (state, metrics, positions, instance, frames), for the two
PettingZoo ParallelEnvs the dict API built on their stacked-array twins, and for the two gymnasium
joint views their `reset` / `step`."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from ..instances import Instance
from ..render import render
from ..rewards import team_reward
from .core import MAPFCore

RENDER_MODES = ["rgb_array", "ansi", "human"]  # human: print the ANSI frame


def check_render_mode(mode: str | None) -> str | None:
    if mode is not None and mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be one of {RENDER_MODES} or None, got {mode!r}")
    return mode


def per_agent(names: list[str], arrays: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """{name: {key: row}} from stacked (M, ...) arrays; iterating an array yields its rows as views."""
    keys = list(arrays)
    return {name: dict(zip(keys, rows)) for name, rows in zip(names, zip(*arrays.values()))}


def info_dicts(names: list[str], arrays: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per-agent infos of plain Python scalars, the same keys at every step (metrics: `metrics()`)."""
    return per_agent(names, {k: v.tolist() for k, v in arrays.items()})


class CoreFacade:
    """Mixin: read access to the episode that `self.core` runs. A subclass provides `_start(seed)`
    (stacked observations of a new episode), `_run(joint)` (stacked observations and (M,) rewards
    after one env step of validated (M,) actions) and `_agent_info()` (the per-agent info arrays)."""

    core: MAPFCore
    render_mode: str | None

    def _start(self, seed: int | None) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _run(self, joint: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        raise NotImplementedError

    def _agent_info(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def state(self) -> np.ndarray:
        """Global state (3, H, W) uint8: obstacles, agents, goals."""
        return self.core.state()

    def metrics(self) -> dict[str, float]:
        """The paper's metrics (IV-A) for the episode so far; see `Simulator.metrics`."""
        return self.core.metrics()

    def positions(self) -> np.ndarray:
        """(M, 2) int array of (row, col) in agent order."""
        return self.core.positions()

    @property
    def instance(self) -> Instance | None:
        return self.core.instance

    def render(self):
        if self.render_mode is None or self.core.instance is None:
            return None
        return render(self.core, self.render_mode)

    def close(self) -> None:
        pass


class ParallelFacade(CoreFacade):
    """Mixin of the PettingZoo ParallelEnvs: `reset` / `step` with per-agent dicts, built on the
    stacked-array twins `reset_arrays` / `step_arrays` (the same episode), which vectorised wrappers
    (TorchRL's, in helsa_torchrl.envs) call directly instead of taking the dicts apart again.

    A subclass provides the `CoreFacade` hooks and may refuse a partial action dict in
    `_check_given(given)`.
    """

    possible_agents: list[str]
    agents: list[str]
    observation_spaces: dict[str, Any]
    action_spaces: dict[str, Any]
    _index: dict[str, int]

    def _set_agents(self, observation_space: spaces.Dict) -> None:
        """Agent names and their spaces: `observation_space` each, one `Discrete(5)` for every agent."""
        self.possible_agents = [f"agent_{i}" for i in range(self.core.num_agents)]
        self.agents = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.observation_spaces = dict.fromkeys(self.possible_agents, observation_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, spaces.Discrete(5))

    def observation_space(self, agent: str) -> Any:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        return self.action_spaces[agent]

    def _check_given(self, given: np.ndarray) -> None:
        """Hook: raise when the agents that got no action in a PettingZoo step may not go without."""

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.reset_arrays(seed)
        return per_agent(self.possible_agents, obs), info_dicts(self.possible_agents, infos)

    def step(self, actions: dict[str, Any]):
        self._check_running()
        agents = self.agents
        joint, given = joint_actions(actions, self.possible_agents, self._index)
        self._check_given(given)
        obs, rewards, term, trunc, infos = self._advance(joint)
        return (
            per_agent(self.possible_agents, obs),
            dict(zip(agents, rewards.tolist())),
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc),
            info_dicts(self.possible_agents, infos),
        )

    def reset_arrays(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """`reset` as stacked (M, ...) arrays in agent order: (observations, infos)."""
        obs = self._start(seed)
        self.agents = self.possible_agents[:]
        if seed is not None:  # one Discrete(5) object serves every agent
            self.action_spaces[self.possible_agents[0]].seed(seed)
        return obs, self._agent_info()

    def step_arrays(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, bool, bool, dict[str, np.ndarray]]:
        """`step` with an (M,) action array, as stacked arrays: (observations, rewards (M,), terminated,
        truncated, infos); the episode's metrics are `metrics()`."""
        self._check_running()
        return self._advance(self.core.check_actions(actions))

    def _check_running(self) -> None:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")

    def _advance(self, joint: np.ndarray):
        obs, rewards = self._run(joint)
        term, trunc = self.core.terminated, self.core.truncated
        if term or trunc:
            self.agents = []
        return obs, rewards, term, trunc, self._agent_info()


class JointFacade(CoreFacade):
    """Mixin of the gymnasium joint views (one Env, every agent's arrays stacked): `reset` / `step` on
    the `CoreFacade` hooks; the reward is `team_reward`, the per-agent rewards are in
    ``info["rewards"]``, and the infos have the same keys at every step (metrics: `metrics()`)."""

    action_space: spaces.MultiDiscrete

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        obs = self._start(seed)
        return obs, self._info(np.zeros(self.core.num_agents))

    def step(self, action):
        if self.core.instance is None:
            raise RuntimeError("call reset() before step()")
        obs, rewards = self._run(self.core.check_actions(action))
        return obs, team_reward(rewards), self.core.terminated, self.core.truncated, self._info(rewards)

    def _info(self, rewards: np.ndarray) -> dict[str, np.ndarray]:
        info = self._agent_info()
        info["rewards"] = rewards
        return info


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
