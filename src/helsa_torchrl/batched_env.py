"""The primitive level of B instances as one TorchRL `EnvBase` over `BatchedCore`: batch size [B].

No PettingZoo, no per-agent code and no transforms between the env's stacked arrays and the
tensordict: each step copies every key once. The keys, shapes (with a leading B) and dtypes are those
of `helsa_torchrl.envs.make_primitive_env` (see that module's table), so the same actor and critic
consume it: ``(GROUP, "observation", "agents" | "obstacles" | "heuristic")`` uint8,
``(GROUP, "action_mask")`` bool, ``(GROUP, "info", ...)`` in their real dtypes (``metrics_<name>``
float32, the episode so far), ``(GROUP, "position")`` (B, M, 2) int64 and ``"state"`` (B, 3, H, W).
Sub-env i of ``set_seed(s)`` (or ``reset(seed=s)``) starts the episode of ``parallel_env(...).reset(
seed=s + i)``; a partial reset (``"_reset"`` (B, 1)) starts the next instance of each sub-env's own
stream, as the single env's unseeded reset does. Done sub-envs are not stepped again until reset.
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
from mapf_regions_env.envs.primitive import make_core
from mapf_regions_env.simulator import METRIC_NAMES

from .envs import GROUP, METRICS_PREFIX

INFO_DTYPES = {
    "row": torch.int64,
    "col": torch.int64,
    "region": torch.int64,
    "subgoal_region": torch.int64,
    "subgoal_direction": torch.int64,
    "collided": torch.bool,
}
OBS_KEYS = ("agents", "heuristic", "obstacles")


class BatchedMAPFEnv(EnvBase):
    """`num_envs` primitive-level MAPF instances stepped by one vectorised call (see the module doc).

    `env_options`: `mapf_regions_env.parallel_env` keywords (``map_size``, ``num_agents``, ``fov``,
    ``max_cycles``, ...; no ``instance`` or ``meta_controller``). `metrics` / `position` as in
    `make_primitive_env`.
    """

    def __init__(
        self,
        num_envs: int,
        env_options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        metrics: bool = True,
        position: bool = True,
    ):
        options = dict(env_options or {})
        for name in ("instance", "meta_controller", "render_mode"):
            if options.get(name) is not None:
                raise ValueError(f"{name}: BatchedMAPFEnv draws its own instances with the env's own rule")
            options.pop(name, None)
        max_cycles = options.pop("max_cycles", None)
        config = make_core(None, None, max_cycles, options).config
        self.core = BatchedCore(config, num_envs)
        super().__init__(device=device, batch_size=torch.Size([self.core.num_envs]))
        self.metrics = metrics
        self.position = position
        self._make_specs()
        self._seed: int | None = None
        self.core.reset()
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        b, m, fov = self.core.num_envs, self.core.num_agents, self.core.fov
        h, w = self.core.height, self.core.width
        dev = self.device

        def box(*shape):
            return Bounded(low=0, high=1, shape=(b, m, *shape), dtype=torch.uint8, device=dev)

        observation = Composite(
            agents=box(fov, fov),
            heuristic=box(4, fov, fov),
            obstacles=box(fov, fov),
            shape=(b, m),
            device=dev,
        )
        info = {key: Unbounded(shape=(b, m), dtype=dtype, device=dev) for key, dtype in INFO_DTYPES.items()}
        if self.metrics:
            for name in METRIC_NAMES:
                info[METRICS_PREFIX + name] = Unbounded(shape=(b, m), dtype=torch.float32, device=dev)
        group = {
            "observation": observation,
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
        self._seed = seed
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

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        actions = action.detach().cpu().numpy().astype(np.int64, copy=False)
        rewards = self.core.step(self.core.check_actions(actions))
        return self._output(self.core.terminated, self.core.truncated, rewards)

    def _output(self, term: np.ndarray, trunc: np.ndarray, rewards: np.ndarray | None) -> TensorDictBase:
        core, dev = self.core, self.device
        b, m = core.num_envs, core.num_agents
        obs = core.observe()
        mask = torch.from_numpy(obs["action_mask"]).to(dev, torch.bool)
        info = {key: torch.from_numpy(value).to(dev) for key, value in core.agent_info().items()}
        if self.metrics:
            for name, value in core.metrics().items():
                info[METRICS_PREFIX + name] = (
                    torch.from_numpy(value.astype(np.float32))[:, None].expand(b, m).to(dev).clone()
                )
        group: dict[str, Any] = {
            "observation": TensorDict(
                {key: torch.from_numpy(obs[key]).to(dev) for key in OBS_KEYS}, batch_size=(b, m), device=dev
            ),
            "action_mask": mask,
            "info": TensorDict(info, batch_size=(b, m), device=dev),
        }
        if self.position:
            group["position"] = torch.from_numpy(core.positions()).to(dev)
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
                "state": torch.from_numpy(core.state()).to(dev),
                "done": done_t,
                "terminated": term_t,
                "truncated": trunc_t,
            },
            batch_size=(b,),
            device=dev,
        )
