"""The TorchRL bridge of both HELSA levels: B instances as one `EnvBase`, batch size [B], for every B
(B = 1 is one episode at a time), in training, evaluation and TorchRL's worker processes.

`BatchedMAPFEnv` is the primitive level (over `BatchedCore`), `BatchedOptionsEnv` the options level
(over `BatchedOptionsCore`). No PettingZoo, no per-agent code and no transforms sit between the
env's stacked arrays and the tensordict: each step copies every key once. A step's tensordict (B
instances, M agents, FoV side l, map H x W):

======================================================  ==================  ========
key                                                     shape               dtype
======================================================  ==================  ========
``("agents", "observation", "agents" | "obstacles")``   (B, M, l, l)        uint8
``("agents", "observation", "heuristic")``              (B, M, 4, l, l)     uint8
``("agents", "action_mask")``                           (B, M, 5)           bool
``("agents", "info", "region" | "subgoal_region")``     (B, M)              int64
``("agents", "info", "subgoal_direction")``             (B, M)              int64
``("agents", "info", "row" | "col")``                   (B, M)              int64
``("agents", "info", "collided")``                      (B, M)              bool
``("agents", "info", "metrics_<name>")``                (B, M)              float32
``("agents", "position")``                              (B, M, 2)           int64
``"state"``                                             (B, 3, H, W)        uint8
``("agents", "action")``                                (B, M)              int64
``("next", "agents", "reward")``                        (B, M, 1)           float32
``("next", "agents", "done" | "terminated" | ...)``     (B, M, 1)           bool
``("next", "done" | "terminated" | "truncated")``       (B, 1)              bool
======================================================  ==================  ========

The options level observes ``agents``/``targets`` (B, M, v, v) int32, ``heuristic`` (B, M, 4, v, v)
uint8, ``off_map`` (B, M, v, v) uint8 and ``came_from`` (B, M, 5) int8 (v = ``region_view``), and its
info adds ``needs_subgoal`` (bool), ``duration`` (int64) and ``invalid_subgoal`` (bool). Read the
decision mask from ``("agents", "info", "needs_subgoal")`` at time t (whose actions the env applies)
and an option's length from ``("next", "agents", "info", "duration")`` where the next
``needs_subgoal`` or ``done`` is set: that is the N of the SMDP target ``F + gamma ** N * max Q``.

``metrics_<name>`` are the paper's metrics of the episode so far (``env.metrics()``: ``success``,
``average_steps``, ``makespan``, ``collisions_agents``, ...), the same for every agent; on a done step
they are the episode's final metrics (``metrics=False`` leaves them out). ``("agents", "position")``
holds each agent's (row, col) cell, which the communication modules and the COMA critic read to find
neighbours (``position=False`` leaves it out).

Sub-env i of ``set_seed(s)`` (or ``reset(seed=s)``) starts the episode of ``parallel_env(...).reset(
seed=s + i)`` and plays it exactly as the PettingZoo env does under the same actions; a partial reset
(``"_reset"`` (B, 1)) starts the next instance of each sub-env's own stream, as the single env's
unseeded reset does. Done sub-envs are not stepped again until reset. The action spec carries the
current ``action_mask``, so ``rand_action()`` takes allowed actions. For worker processes, wrap a
factory in TorchRL's `ParallelEnv` (batch [W, B]).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from mapf_regions_env.envs.batched import BatchedCore
from mapf_regions_env.envs.batched_options import BatchedLowLevelFn, BatchedOptionsCore
from mapf_regions_env.envs.options import make_options_core
from mapf_regions_env.envs.primitive import make_core
from mapf_regions_env.simulator import LIFELONG_METRIC_NAMES, METRIC_NAMES

__all__ = ["GROUP", "BatchedMAPFEnv", "BatchedOptionsEnv", "MaskedRandomPolicy"]

GROUP = "agents"  # the one agent group (TorchRL's MarlGroupMapType.ALL_IN_ONE_GROUP names it so)
METRICS_PREFIX = "metrics_"
INFO_DTYPES = {
    "row": torch.int64,
    "col": torch.int64,
    "region": torch.int64,
    "subgoal_region": torch.int64,
    "subgoal_direction": torch.int64,
    "collided": torch.bool,
}
OPTIONS_INFO_DTYPES = {
    **INFO_DTYPES,
    "needs_subgoal": torch.bool,
    "duration": torch.int64,
    "invalid_subgoal": torch.bool,
}
OBS_KEYS = ("agents", "heuristic", "obstacles")
OPTIONS_OBS_KEYS = ("agents", "came_from", "heuristic", "off_map", "targets")


def _env_options(
    env_options: Mapping[str, Any] | None, cls: str, argument: str
) -> tuple[dict[str, Any], int | None]:
    """(`env_options` without ``max_cycles``, ``max_cycles``); a ValueError for what a batch cannot take
    (`argument`: the controller `cls` takes as its own argument instead)."""
    options = dict(env_options or {})
    for name in ("instance", "meta_controller", "render_mode", "low_level"):
        if options.get(name) is not None:
            if name == argument:
                raise ValueError(f"{name}: pass it as {cls}({name}=...), not among the env options")
            raise ValueError(f"{name}: {cls} draws its own instances with the env's own rule")
        options.pop(name, None)
    return options, options.pop("max_cycles", None)


class _BatchedLevelEnv(EnvBase):
    """What both batched levels share: batch size [B], the agent group, info, done and reward specs,
    seeding and partial resets, and one copy per key from the core's arrays to the tensordict."""

    info_dtypes: Mapping[str, torch.dtype] = INFO_DTYPES
    obs_keys: tuple[str, ...] = OBS_KEYS

    def __init__(
        self, core: Any, device: str | torch.device, seed: int | None, metrics: bool, position: bool
    ):
        self.core = core
        super().__init__(device=device, batch_size=torch.Size([core.num_envs]))
        self.metrics = metrics
        self.position = position
        self._make_specs()
        self.core.reset()
        if seed is not None:
            self.set_seed(seed)

    @property
    def sim(self) -> BatchedCore:
        """The batched simulator (positions, state, map size)."""
        return self.core

    def _observation_spec(self) -> Composite:
        """The (B, M) spec of ``(GROUP, "observation")``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        b, m = self.core.num_envs, self.core.num_agents
        h, w = self.sim.height, self.sim.width
        dev = self.device
        info = {
            key: Unbounded(shape=(b, m), dtype=dtype, device=dev) for key, dtype in self.info_dtypes.items()
        }
        if self.metrics:
            for name in (*METRIC_NAMES, *LIFELONG_METRIC_NAMES):  # every key of the core's metrics()
                info[METRICS_PREFIX + name] = Unbounded(shape=(b, m), dtype=torch.float32, device=dev)
        group = {
            "observation": self._observation_spec(),
            "action_mask": Categorical(n=2, shape=(b, m, 5), dtype=torch.bool, device=dev),
            "info": Composite(info, shape=(b, m), device=dev),
        }
        if self.position:
            group["position"] = Unbounded(shape=(b, m, 2), dtype=torch.int64, device=dev)
        self.observation_spec = Composite(
            {
                GROUP: Composite(group, shape=(b, m), device=dev),
                "state": Bounded(low=0, high=1, shape=(b, 3, h, w), dtype=torch.uint8, device=dev),
            },
            shape=(b,),
            device=dev,
        )
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    action=Categorical(n=5, shape=(b, m), dtype=torch.int64, device=dev), shape=(b, m)
                )
            },
            shape=(b,),
            device=dev,
        )
        self.reward_spec = Composite(
            {
                GROUP: Composite(
                    reward=Unbounded(shape=(b, m, 1), dtype=torch.float32, device=dev), shape=(b, m)
                )
            },
            shape=(b,),
            device=dev,
        )
        flag = Categorical(n=2, shape=(b, 1), dtype=torch.bool, device=dev)
        agent_flag = Categorical(n=2, shape=(b, m, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=flag,
            terminated=flag.clone(),
            truncated=flag.clone(),
            **{
                GROUP: Composite(
                    done=agent_flag, terminated=agent_flag.clone(), truncated=agent_flag.clone(), shape=(b, m)
                )
            },
            shape=(b,),
            device=dev,
        )

    # ---------------------------------------------------------------- TorchRL
    def _set_seed(self, seed: int | None) -> None:
        self.reset(seed=seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        seed = kwargs.get("seed")
        mask = None
        if tensordict is not None:
            reset = tensordict.get("_reset", None)
            if reset is None:
                reset = tensordict.get((GROUP, "_reset"), None)
            if reset is not None:
                mask = reset.reshape(self.core.num_envs, -1).any(-1).cpu().numpy()
        if seed is not None or mask is None:
            self.core.reset(seed)
        elif mask.any():
            self.core.reset(envs=mask)
        falses = np.zeros(self.core.num_envs, dtype=bool)
        return self._output(falses, falses, None)

    def _output(self, term: np.ndarray, trunc: np.ndarray, rewards: np.ndarray | None) -> TensorDictBase:
        core, dev = self.core, self.device
        b, m = core.num_envs, core.num_agents
        obs = self.core.observe()  # (B, M, ...), action_mask among them
        mask = torch.from_numpy(np.asarray(obs["action_mask"])).to(dev, torch.bool)
        info = {key: torch.from_numpy(value).to(dev) for key, value in core.agent_info().items()}
        if self.metrics:
            for name, value in core.metrics().items():
                info[METRICS_PREFIX + name] = (
                    torch.from_numpy(value.astype(np.float32))[:, None].expand(b, m).to(dev).clone()
                )
        group: dict[str, Any] = {
            "observation": TensorDict(
                {key: torch.from_numpy(obs[key]).to(dev) for key in self.obs_keys},
                batch_size=(b, m),
                device=dev,
            ),
            "action_mask": mask,
            "info": TensorDict(info, batch_size=(b, m), device=dev),
        }
        if self.position:
            group["position"] = torch.from_numpy(self.sim.positions()).to(dev)
        term_t = torch.from_numpy(np.ascontiguousarray(term)).to(dev)[:, None]
        trunc_t = torch.from_numpy(np.ascontiguousarray(trunc)).to(dev)[:, None]
        done_t = term_t | trunc_t
        group["done"] = done_t[:, None].expand(b, m, 1).clone()
        group["terminated"] = term_t[:, None].expand(b, m, 1).clone()
        group["truncated"] = trunc_t[:, None].expand(b, m, 1).clone()
        if rewards is not None:
            group["reward"] = torch.from_numpy(rewards.astype(np.float32)).to(dev)[..., None]
        self.action_spec[GROUP, "action"].update_mask(mask)
        return TensorDict(
            {
                GROUP: TensorDict(group, batch_size=(b, m), device=dev),
                "state": torch.from_numpy(self.sim.state()).to(dev),
                "done": done_t,
                "terminated": term_t,
                "truncated": trunc_t,
            },
            batch_size=(b,),
            device=dev,
        )


class BatchedMAPFEnv(_BatchedLevelEnv):
    """`num_envs` primitive-level MAPF instances stepped by one vectorised call (see the module doc).

    `env_options`: `mapf_regions_env.parallel_env` keywords (``map_size``, ``num_agents``, ``fov``,
    ``max_cycles``, ...; no ``instance``). `meta_controller`: None (the env's region route) or one
    for every sub-env (`BatchedCore`'s, e.g. `helsa_torchrl.meta_controller.LearnedMetaController`
    with its own ``rng``, or drawing from each instance's generator); sub-env i plays the episodes of
    ``parallel_env(meta_controller=...)`` seeded s + i. `metrics` / `position`: see the module doc.
    """

    def __init__(
        self,
        num_envs: int,
        env_options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        metrics: bool = True,
        position: bool = True,
        meta_controller: Any = None,
    ):
        options, max_cycles = _env_options(env_options, "BatchedMAPFEnv", "meta_controller")
        config = make_core(None, None, max_cycles, options).config
        core = BatchedCore(config, num_envs, meta_controller=meta_controller)
        super().__init__(core, device, seed, metrics, position)

    def _observation_spec(self) -> Composite:
        b, m, fov = self.core.num_envs, self.core.num_agents, self.core.fov
        dev = self.device

        def box(*shape):
            return Bounded(low=0, high=1, shape=(b, m, *shape), dtype=torch.uint8, device=dev)

        return Composite(
            agents=box(fov, fov),
            heuristic=box(4, fov, fov),
            obstacles=box(fov, fov),
            shape=(b, m),
            device=dev,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        core = self.core
        action = tensordict.get((GROUP, "action"))
        actions = action.detach().cpu().numpy().astype(np.int64, copy=False)
        rewards = core.step(core.check_actions(actions))
        return self._output(core.terminated, core.truncated, rewards)


class BatchedOptionsEnv(_BatchedLevelEnv):
    """`num_envs` options-level instances as one TorchRL env over `BatchedOptionsCore`: batch size [B],
    the options level's keys of the module doc.

    Each step gives the deciding agents of every sub-env their subgoals, then that sub-env's low level
    drives it until one of its options ends (the primitive steps of all sub-envs still running are one
    vectorised call). `low_level`: a batched low level ((B, M, ...) primitive observations,
    ``position`` and ``active`` -> (B, M) moves, e.g. `helsa_torchrl.policies.BatchedLowLevel`); None is
    one seeded `GreedyController` per sub-env. Sub-env i of ``set_seed(s)`` starts the episode of
    ``parallel_env(level="options", ...).reset(seed=s + i)``. Done sub-envs, and those a partial step
    (``"_step"``, as `rollout(break_when_all_done=True)` sends) leaves out, rest until reset.
    """

    info_dtypes = OPTIONS_INFO_DTYPES
    obs_keys = OPTIONS_OBS_KEYS

    @property
    def sim(self) -> BatchedCore:
        return self.core.core

    def __init__(
        self,
        num_envs: int,
        env_options: Mapping[str, Any] | None = None,
        low_level: BatchedLowLevelFn | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        metrics: bool = True,
        position: bool = True,
    ):
        options, max_cycles = _env_options(env_options, "BatchedOptionsEnv", "low_level")
        single = make_options_core(None, None, max_cycles, options)  # bad options raise here
        self.view = single.config.region_view
        core = BatchedOptionsCore(single.core.config, single.config, num_envs, low_level)
        super().__init__(core, device, seed, metrics, position)

    def _observation_spec(self) -> Composite:
        b, m, v = self.core.num_envs, self.core.num_agents, self.view
        dev = self.device

        def grid(dtype, *shape, high=1):
            return Bounded(low=0, high=high, shape=(b, m, *shape), dtype=dtype, device=dev)

        return Composite(
            agents=grid(torch.int32, v, v, high=m),
            targets=grid(torch.int32, v, v, high=m),
            heuristic=grid(torch.uint8, 4, v, v),
            off_map=grid(torch.uint8, v, v),
            came_from=grid(torch.int8, 5),
            shape=(b, m),
            device=dev,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        core = self.core
        active = ~(core.terminated | core.truncated)
        partial = tensordict.get("_step", None)
        # rollout(break_when_all_done=True) writes "_neg_step" beside every done key but pops only the
        # root one; the group's would reach the stacked rows (only those after a sub-env ended: KeyError)
        tensordict.pop((GROUP, "_neg_step"), None)
        if partial is not None:
            active &= partial.reshape(-1).cpu().numpy()
        actions = tensordict.get((GROUP, "action")).detach().cpu().numpy().astype(np.int64, copy=False)
        rewards = np.zeros((core.num_envs, core.num_agents))
        if active.any():
            rewards, _ = core.step(actions, active=active)
        return self._output(core.terminated, core.truncated, rewards)


class MaskedRandomPolicy:
    """Uniformly random allowed actions: reads ``(group, "action_mask")``, writes ``(group, "action")``.

    Any batch shape (single or batched env, collector batches). For random exploration and baselines;
    ``Collector(env, policy=None)`` is no substitute, since its `RandomPolicy` clones the action spec
    once and so never sees the masks the env sets on its spec later.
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
