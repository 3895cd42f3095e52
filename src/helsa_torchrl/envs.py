"""TorchRL environments for both HELSA levels, built on TorchRL's own `PettingZooWrapper`.

`mapf_regions_env` stays torch-free; this module is the only bridge. Each factory wraps a
`mapf_regions_env.parallel_env(...)` in a thin PettingZoo adapter (`TorchRLInfoAdapter`, see there for
why) and then in `torchrl.envs.PettingZooWrapper` with every agent in one group named ``"agents"``,
``done_on_any=False`` (the episode ends only when all agents are done; in our env they end together),
categorical actions and the global state. A `TransformedEnv` finally casts the info entries back to
their real dtypes. The tensordict of one environment step (M agents, FoV side l, map H x W):

======================================================  ==================  ========
key                                                     shape               dtype
======================================================  ==================  ========
``("agents", "observation", "agents" | "obstacles")``   (M, l, l)           uint8
``("agents", "observation", "heuristic")``              (M, 4, l, l)        uint8
``("agents", "action_mask")``                           (M, 5)              bool
``("agents", "info", "region" | "subgoal_region")``     (M,)                int64
``("agents", "info", "subgoal_direction")``             (M,)                int64
``("agents", "info", "collided")``                      (M,)                bool
``("agents", "info", "metrics_<name>")``                (M,)                float32
``("agents", "position")``                              (M, 2)              int64
``"state"``                                             (3, H, W)           uint8
``("agents", "action")``                                (M,)                int64
``("next", "agents", "reward")``                        (M, 1)              float32
``("next", "agents", "done" | "terminated" | ...)``     (M, 1)              bool
``("next", "done" | "terminated" | "truncated")``       (1,)                bool
======================================================  ==================  ========

The options level observes ``agents``/``targets`` (M, v, v) int32, ``heuristic`` (M, 4, v, v) uint8,
``off_map`` (M, v, v) uint8 and ``came_from`` (M, 5) int8 (v = ``region_view``), and its info adds
``needs_subgoal`` (bool), ``duration`` (int64) and ``invalid_subgoal`` (bool). Read the decision mask
from ``("agents", "info", "needs_subgoal")`` at time t (whose actions the env applies) and an option's
length from ``("next", "agents", "info", "duration")`` where the next ``needs_subgoal`` or ``done`` is
set: that is the N of the SMDP target ``F + gamma ** N * max Q``.

``metrics_<name>`` are the paper's metrics of the episode so far (``env.metrics()``: ``success``,
``average_steps``, ``makespan``, ``collisions_agents``, ...), the same for every agent; on a done step
they are the episode's final metrics. Pass ``metrics=False`` to leave them out.

``("agents", "position")`` holds each agent's (row, col) cell, which the communication modules and the
COMA critic read to find neighbours; `PositionTransform` builds it from the ``row`` / ``col`` infos at
reset and at every step (``position=False`` in the factories leaves it out).

Speed: the stock `PettingZooWrapper` works agent by agent in Python (spec indexing, encoding, one
``torch.tensor`` per agent and info value), which costs far more than the env's own step. The
factories therefore build `StackedPettingZooWrapper`, a subclass that fills the same tensordict from
the env's stacked arrays (``reset_arrays`` / ``step_arrays``), one copy per key, with identical
output (tested leaf by leaf against the stock wrapper).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from pettingzoo.utils.env import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import (
    ActionMask,
    Compose,
    DTypeCastTransform,
    EnvBase,
    SerialEnv,
    Transform,
    TransformedEnv,
)
from torchrl.envs import ParallelEnv as TorchRLParallelEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType

import mapf_regions_env

__all__ = [
    "GROUP",
    "MaskedRandomPolicy",
    "PartialResetActionMask",
    "PositionTransform",
    "StackedPettingZooWrapper",
    "TorchRLInfoAdapter",
    "make_batched_env",
    "make_options_env",
    "make_primitive_env",
    "wrap_parallel_env",
]

GROUP = "agents"  # the one agent group (MarlGroupMapType.ALL_IN_ONE_GROUP names it so)
METRICS_PREFIX = "metrics_"


class TorchRLInfoAdapter(BaseParallelWrapper):
    """A PettingZoo ParallelEnv wrapper that makes our infos and terminal step readable by TorchRL.

    TorchRL 0.14.1's `PettingZooWrapper` builds its info spec from the infos returned by ``reset``
    (one float32 ``Unbounded`` leaf per key) and writes every step's info value with ``torch.tensor``,
    so the keys must never change and the values must be flat numbers (our envs' infos are). With
    ``metrics=True`` this adapter adds the running `env.metrics()` to every info as flat floats
    ``metrics_<name>`` on *every* step; the last episode's final metrics are kept in `last_metrics`.

    It also reports `agents` as the agents of the last returned observation. PettingZoo empties
    ``env.agents`` on the final step, and TorchRL reads ``agents`` as "who is alive": it would then
    write an all-True ``action_mask`` instead of the env's (and an all-False ``mask`` with
    ``use_mask=True``) into the terminal ``next`` observation, which truncated episodes bootstrap from.
    Use this adapter under TorchRL only: a plain PettingZoo loop ``while env.agents`` never ends on it.

    `info_kinds` maps each info key to "bool", "int" or "float" (from the reset infos), so the factories
    can cast TorchRL's float32 info leaves back to bool / int64.
    """

    def __init__(self, env: ParallelEnv, metrics: bool = True):
        super().__init__(env)
        self.include_metrics = metrics
        self.last_metrics: dict[str, float] | None = None
        self.info_kinds: dict[str, str] = {}
        self._agents: list[str] = []

    @property
    def agents(self) -> list[str]:  # type: ignore[override]
        return self._agents

    @agents.setter
    def agents(self, value: list[str]) -> None:
        self._agents = list(value)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, infos = self.env.reset(seed=seed, options=options)
        self._agents = list(obs)
        infos = self._flatten(infos, None)
        first = next(iter(infos.values()), {})
        self.info_kinds = {key: _kind(value) for key, value in first.items()}
        return obs, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        self._agents = list(obs)
        final = None
        if any(terminations.values()) or any(truncations.values()):
            final = self.last_metrics = self.env.metrics()
        return obs, rewards, terminations, truncations, self._flatten(infos, final)

    def _flatten(
        self, infos: dict[str, dict[str, Any]], final: Mapping[str, float] | None
    ) -> dict[str, dict[str, Any]]:
        if self.include_metrics:
            values = final if final is not None else self.env.metrics()
            flat = {METRICS_PREFIX + key: float(value) for key, value in values.items()}
            for info in infos.values():
                info.update(flat)
        return infos

    # Stacked-array twins of reset/step (our envs' `reset_arrays` / `step_arrays`), same keys and values.
    @property
    def has_arrays(self) -> bool:
        return hasattr(self.env, "step_arrays")

    def reset_arrays(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        obs, infos = self.env.reset_arrays(seed)
        self._agents = list(self.env.possible_agents)
        infos = self._flatten_arrays(infos, None)
        self.info_kinds = {key: _kind(value) for key, value in infos.items()}
        return obs, infos

    def step_arrays(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, bool, bool, dict[str, np.ndarray]]:
        obs, rewards, term, trunc, infos = self.env.step_arrays(actions)
        final = None
        if term or trunc:
            final = self.last_metrics = self.env.metrics()
        return obs, rewards, term, trunc, self._flatten_arrays(infos, final)

    def _flatten_arrays(
        self, infos: dict[str, np.ndarray], final: Mapping[str, float] | None
    ) -> dict[str, np.ndarray]:
        if self.include_metrics:
            m = len(self.env.possible_agents)
            values = final if final is not None else self.env.metrics()
            for key, value in values.items():
                infos[METRICS_PREFIX + key] = np.full(m, value, dtype=np.float32)
        return infos


def _kind(value: Any) -> str:
    kind = np.asarray(value).dtype.kind
    return "bool" if kind == "b" else "int" if kind in "iu" else "float"


class StackedPettingZooWrapper(PettingZooWrapper):
    """`PettingZooWrapper` that moves whole (M, ...) arrays instead of one agent at a time.

    The stock wrapper encodes every agent's observation through its spec, deep-copies the observation
    dicts and builds one ``torch.tensor`` per agent and info value, far more work than our env's own
    step. When the env offers ``reset_arrays`` / ``step_arrays``
    (`TorchRLInfoAdapter` over our envs), every agent sits in one group in the env's order and no agent
    leaves early (``use_mask=False``), this class fills the same output tensordict from the stacked
    arrays with one copy per key; the specs, keys, dtypes and values are the stock wrapper's (tested
    against it), and every other case falls back to the stock per-agent code.
    """

    def _init_env(self):
        super()._init_env()
        env = self._env
        groups = list(self.group_map.items())
        self._stacked = (
            self.parallel
            and getattr(env, "has_arrays", False)
            and not self.use_mask
            and self.categorical_actions
            and len(groups) == 1
            and list(groups[0][1]) == list(env.possible_agents)
        )
        if self._stacked:
            group = self._group = groups[0][0]
            obs_spec = self.observation_spec[group, "observation"]
            self._obs_dtypes = {key: obs_spec[key].dtype for key in obs_spec.keys()}
            self._action_leaf = self.input_spec["full_action_spec", group, "action"]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if not self._stacked:
            return super()._reset(tensordict, **kwargs)
        if tensordict is not None:
            reset = tensordict.get("_reset", None)
            if reset is not None and not reset.all():
                raise RuntimeError(f"{type(self).__name__} resets whole episodes only, got _reset={reset}")
        obs, infos = self._env.reset_arrays(**kwargs)
        return self._fill(self.cached_reset_output_zero.clone(), obs, infos)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._stacked:
            return super()._step(tensordict)
        action = tensordict.get((self._group, "action")).cpu().numpy()
        obs, rewards, term, trunc, infos = self._env.step_arrays(action)
        out = self._fill(self.cached_step_output_zero.clone(), obs, infos)
        group = out.get(self._group)
        m = rewards.shape[0]
        group.set("reward", torch.tensor(rewards, dtype=torch.float32, device=self.device).reshape(m, 1))
        for key, value in (("done", term or trunc), ("terminated", term), ("truncated", trunc)):
            group.set(key, torch.full((m, 1), bool(value), dtype=torch.bool, device=self.device))
            out.set(key, torch.tensor([bool(value)], device=self.device))
        return out

    def _fill(
        self, out: TensorDictBase, obs: dict[str, np.ndarray], infos: dict[str, np.ndarray]
    ) -> TensorDictBase:
        """Observations, action mask, infos (float32, as the stock info spec) and state into `out`."""
        device = self.device
        group = out.get(self._group)
        observation = group.get("observation")
        for key, value in obs.items():
            if key == "action_mask":
                mask = torch.tensor(value, dtype=torch.bool, device=device)
                group.set("action_mask", mask)
                self._action_leaf.update_mask(mask.clone())
            else:  # torch.tensor copies: the env may reuse its buffers
                observation.set(key, torch.tensor(value, dtype=self._obs_dtypes[key], device=device))
        info = group.get("info", None)
        if info is not None:
            for key, value in infos.items():
                info.set(key, torch.tensor(value, dtype=torch.float32, device=device))
        if self.return_state:
            out.set("state", torch.tensor(self.state(), device=device))
        return out


def wrap_parallel_env(
    env: ParallelEnv,
    device: str | torch.device = "cpu",
    metrics: bool = True,
    position: bool = True,
    **wrapper_kwargs: Any,
) -> TransformedEnv:
    """Wrap one of our PettingZoo ParallelEnvs (either level) for TorchRL.

    `wrapper_kwargs` override the `PettingZooWrapper` defaults used here: ``group_map`` all agents in
    one group ``"agents"``, ``use_mask=False`` (nobody leaves early; ``True`` adds an all-True
    ``("agents", "mask")``), ``done_on_any=False``, ``categorical_actions=True``, ``return_state=True``
    (``"state"``, for a centralised critic). Info entries are cast back from TorchRL's float32 to
    bool / int64 by `DTypeCastTransform`s. With `position` (default), `PositionTransform` adds
    ``(group, "position")`` from the ``row`` / ``col`` infos.
    """
    adapter = TorchRLInfoAdapter(env, metrics=metrics)
    kwargs: dict[str, Any] = {
        "group_map": MarlGroupMapType.ALL_IN_ONE_GROUP,
        "use_mask": False,
        "done_on_any": False,
        "categorical_actions": True,
        "return_state": True,
        **wrapper_kwargs,
    }
    base = StackedPettingZooWrapper(adapter, device=device, **kwargs)  # resets once to read the infos
    groups = list(base.group_map)
    casts = []
    for kind, dtype in (("bool", torch.bool), ("int", torch.int64)):
        keys = [
            (group, "info", key)
            for group in groups
            for key, k in adapter.info_kinds.items()
            if k == kind and (group, "info", key) in base.observation_spec.keys(True, True)
        ]
        if keys:
            casts.append(DTypeCastTransform(torch.float32, dtype, in_keys=keys))
    positions = [
        PositionTransform(group)
        for group in groups
        if position and (group, "info", "row") in base.observation_spec.keys(True, True)
    ]
    return TransformedEnv(base, Compose(*casts, *positions, *_action_masks(base)))


class PartialResetActionMask(ActionMask):
    """`ActionMask` that, on a partial reset of a batched env, updates only the rows being reset.

    In TorchRL 0.14.1 a `TransformedEnv` over a `SerialEnv`/`ParallelEnv` hands ``_reset`` a tensordict
    whose rows for the workers *not* being reset are stale; the stock `ActionMask` copies them into the
    spec mask, and ``rand_action()`` then picks actions the env forbids. Whole resets behave as before.
    """

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        spec = self.action_spec
        if reset is None or bool(reset.all()) or spec.mask is None:
            return self._call(tensordict_reset)
        new = tensordict_reset.get(self.in_keys[1]).to(spec.device)
        rows = reset.reshape(*reset.shape[:-1], *([1] * (new.ndim - reset.ndim + 1)))
        spec.update_mask(torch.where(rows.to(new.device), new, spec.mask))
        return tensordict_reset


def _action_masks(env: EnvBase) -> list[ActionMask]:
    """`ActionMask` transforms keeping each group's action spec masked by its ``action_mask`` entry, so
    that ``env.rand_action()`` (and `check_env_specs`) only take allowed actions."""
    keys = env.observation_spec.keys(True, True)
    return [
        PartialResetActionMask(action_key=(*key[:-1], "action"), mask_key=key)
        for key in keys
        if isinstance(key, tuple) and key[-1] == "action_mask"
    ]


class PositionTransform(Transform):
    """Writes ``(group, "position")`` (..., M, 2) int64 = the agents' (row, col) cells, at reset and step.

    PettingZoo observations carry no positions, but the lower level's neighbour search (communication
    range, critic neighbours) needs them; the env reports them as the ``row`` / ``col`` infos, which
    this transform stacks (after the `DTypeCastTransform` that makes them int64).
    """

    def __init__(self, group: str = GROUP):
        self.group = group
        super().__init__(
            in_keys=[(group, "info", "row"), (group, "info", "col")], out_keys=[(group, "position")]
        )

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        row = next_tensordict.get(self.in_keys[0])
        col = next_tensordict.get(self.in_keys[1])
        next_tensordict.set(self.out_keys[0], torch.stack([row, col], dim=-1).to(torch.int64))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # e.g. on replay-buffer samples
        return self._call(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        row = observation_spec[self.in_keys[0]]
        group_spec = observation_spec[self.group]
        group_spec[self.out_keys[0][-1]] = Unbounded(
            shape=(*row.shape, 2), dtype=torch.int64, device=row.device
        )
        return observation_spec


class MaskedRandomPolicy:
    """Uniformly random allowed actions: reads ``(group, "action_mask")``, writes ``(group, "action")``.

    Any batch shape (single or batched env, collector batches). For random exploration and baselines;
    ``Collector(env, policy=None)`` is no substitute, since its `RandomPolicy` clones the action spec
    once and so never sees the masks that the env's `ActionMask` sets later.
    """

    def __init__(self, group: str = GROUP, seed: int | None = None):
        self.group = group
        self.generator = torch.Generator()
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(seed)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        mask = td.get((self.group, "action_mask"))
        flat = mask.reshape(-1, mask.shape[-1]).to(torch.float32)
        action = torch.multinomial(flat.cpu(), 1, generator=self.generator).reshape(mask.shape[:-1])
        td.set((self.group, "action"), action.to(mask.device))
        return td


def make_primitive_env(
    env_options: Mapping[str, Any] | None = None,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    metrics: bool = True,
    position: bool = True,
    **wrapper_kwargs: Any,
) -> TransformedEnv:
    """The primitive level (one move per agent per step) as a TorchRL env.

    `env_options` are `mapf_regions_env.parallel_env` keywords (``map_size``, ``num_agents``, ``fov``,
    ...). With `seed`, `set_seed(seed)` is called: the env is reset with it, and later resets draw the
    following instances of that seeded stream. ``env.reset(seed=s)`` starts exactly the episode of
    ``parallel_env(...).reset(seed=s)``. `position` adds ``("agents", "position")`` (the networks read
    it). See the module docstring for the tensordict keys.
    """
    env = mapf_regions_env.parallel_env(level="primitive", **dict(env_options or {}))
    out = wrap_parallel_env(env, device=device, metrics=metrics, position=position, **wrapper_kwargs)
    if seed is not None:
        out.set_seed(seed)
    return out


def make_options_env(
    env_options: Mapping[str, Any] | None = None,
    low_level: Callable[[dict], Any] | None = None,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    metrics: bool = True,
    position: bool = True,
    **wrapper_kwargs: Any,
) -> TransformedEnv:
    """The options level (one region subgoal per decision, `low_level` moving the agents in between).

    `low_level` is the primitive controller (stacked primitive observations -> (M,) moves); None is the
    env's built-in `GreedyController`, reseeded by ``reset(seed=...)``. For a multi-process
    `make_batched_env` it must be picklable. TorchRL sends an action for every agent each step; the env
    applies only those of agents whose ``needs_subgoal`` was set, so only those actions must respect
    ``("agents", "action_mask")``. Other arguments as in `make_primitive_env`.
    """
    options = dict(env_options or {})
    if low_level is not None:
        options["low_level"] = low_level
    env = mapf_regions_env.parallel_env(level="options", **options)
    out = wrap_parallel_env(env, device=device, metrics=metrics, position=position, **wrapper_kwargs)
    if seed is not None:
        out.set_seed(seed)
    return out


def make_batched_env(
    factory: Callable[[], EnvBase],
    num_envs: int,
    serial: bool = False,
    seed: int | None = None,
    action_mask: bool = True,
    **batched_kwargs: Any,
) -> EnvBase:
    """`num_envs` copies of ``factory()`` batched by TorchRL: `SerialEnv` (one process) when `serial`,
    else `ParallelEnv` (one worker process each; `factory` must be picklable, e.g. a
    `functools.partial` of `make_primitive_env`; startup takes tens of seconds on a small machine).

    With `seed`, ``set_seed(seed)`` seeds worker 0 with `seed` and worker i + 1 with TorchRL's
    ``seed_generator`` of worker i's seed, so workers draw different instances and two batched envs with
    the same `seed` run identical episodes under identical actions. To start given instances,
    ``env.reset(list_of_kwargs=[{"seed": s} for s in seeds])``. `batched_kwargs` go to the batched
    class (``device``, ``mp_start_method``, ...). Batch dims lead: ``("agents", "action")`` is (B, M).

    With `action_mask` (default) the batched env is wrapped in a `TransformedEnv` with an `ActionMask`
    per group: the workers' masked action specs do not reach the batched spec, so without it
    ``rand_action()`` on the batch ignores the masks (and fails at the options level).
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs!r}")
    cls = SerialEnv if serial else TorchRLParallelEnv
    env: EnvBase = cls(num_envs, factory, **batched_kwargs)
    if action_mask:
        masks = _action_masks(env)
        if masks:
            env = TransformedEnv(env, Compose(*masks))
    if seed is not None:
        env.set_seed(seed)
    return env
