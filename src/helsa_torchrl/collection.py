"""The lower level's TorchRL collector: which env it steps (``num_envs``) and where (``collector.backend``).

Every backend steps `envs.BatchedMAPFEnv`, the one TorchRL bridge:

* ``collector.backend = local``: one `BatchedMAPFEnv` of ``num_envs`` = B instances in the training
  process (batch [B]; B = 1 plays one episode at a time), stepped by one vectorised call, so the
  actor and the critic see B x M agents per step. It carries the learned meta controller when the
  upper level learns, so the collected episodes follow its subgoals (with B = 1 it explores with
  the env's generator, with B > 1 with its own rng, reseeded every iteration). With
  ``num_workers > 1`` (and B = 1) a TorchRL `ParallelEnv` of ``num_workers`` of them, each worker
  with its own copy of the meta controller.
* ``collector.backend = multiprocess`` / ``ray``: ``num_workers`` (at least 1) `MultiSyncCollector`
  processes or `RayCollector` actors, each stepping a `BatchedMAPFEnv` of ``num_envs`` instances. Their
  episodes follow the env's own region route (the workers hold no copy of the Q network; the upper
  level still learns on the options env, see `helsa_torchrl.train`); the actor's weights go to the
  workers before every batch. Ray starts a local
  instance (``collector.ray_address = null``, ``collector.ray_num_cpus``, no dashboard) or joins the
  cluster at the address (``auto`` or ``host:port``); every worker needs one free Ray CPU.

A batch is [B, T] locally, [W, B, T] with worker processes (``ParallelEnv`` or the remote backends),
time last; ``frames_per_batch`` is rounded up to a multiple of the envs stepped together
(`collector_frames`).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import torch
from omegaconf import DictConfig
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.envs import ParallelEnv as TorchRLParallelEnv
from torchrl.envs.utils import ExplorationType

from .config import COLLECTOR_BACKENDS, env_kwargs
from .envs import BatchedMAPFEnv

__all__ = ["collector_frames", "collector_workers", "learned_subgoals", "make_collector"]

ENDLESS = 2**62  # RayCollector stops at total_frames (it reads -1 literally); the trainer stops itself


def collector_workers(cfg: DictConfig) -> int:
    """Worker processes / Ray actors of the remote backends (at least 1); 0 for the local one."""
    return max(1, int(cfg.num_workers)) if cfg.collector.backend != "local" else 0


def learned_subgoals(cfg: DictConfig) -> bool:
    """Whether the collected episodes follow the learned upper level's subgoals (see the module doc)."""
    return cfg.meta_controller == "learned" and cfg.collector.backend == "local"


def collector_frames(cfg: DictConfig) -> int:
    """``frames_per_batch`` rounded up to a multiple of the envs stepped together."""
    envs = int(cfg.num_envs) * max(1, collector_workers(cfg) or int(cfg.num_workers))
    return math.ceil(int(cfg.algorithm.lower.frames_per_batch) / envs) * envs


def make_collector(
    cfg: DictConfig, policy: Any, device: torch.device, meta_controller: Any = None
) -> tuple[EnvBase | None, BaseCollector]:
    """The env stepped in this process (None for the remote backends) and the collector over it;
    `meta_controller` goes into the local env (only where `learned_subgoals` holds)."""
    backend = cfg.collector.backend
    if backend not in COLLECTOR_BACKENDS:
        raise ValueError(f"collector.backend must be one of {list(COLLECTOR_BACKENDS)}, got {backend!r}")
    seed, frames = int(cfg.seed), collector_frames(cfg)
    options = env_kwargs(cfg)
    common = dict(
        frames_per_batch=frames,
        reset_at_each_iter=True,
        device=device,
        exploration_type=ExplorationType.RANDOM,
    )
    local = dict(auto_register_policy_transforms=False)  # a feed-forward policy: no InitTracker needed
    if backend == "local":
        workers = int(cfg.num_workers)
        make = functools.partial(BatchedMAPFEnv, int(cfg.num_envs), options, meta_controller=meta_controller)
        if workers <= 1:
            env: EnvBase = make(seed=seed)
        else:  # num_envs = 1 (validate): one BatchedMAPFEnv(1) per worker process
            env = TorchRLParallelEnv(workers, make)
            env.set_seed(seed)
        return env, Collector(env, policy, total_frames=-1, **common, **local)
    workers = collector_workers(cfg)
    factories = [
        functools.partial(BatchedMAPFEnv, int(cfg.num_envs), options, seed=seed + i) for i in range(workers)
    ]
    if backend == "multiprocess":
        collector: BaseCollector = MultiSyncCollector(
            factories, policy, total_frames=-1, update_at_each_batch=True, cat_results="stack", **common
        )
        return None, collector
    from torchrl.collectors.distributed import RayCollector

    init: dict[str, Any] = {"address": cfg.collector.ray_address}
    if cfg.collector.ray_address is None:  # a new local instance, even if a `ray start` cluster is up
        init.update(address="local", include_dashboard=False)
        if cfg.collector.ray_num_cpus is not None:
            init["num_cpus"] = int(cfg.collector.ray_num_cpus)
    collector = RayCollector(
        factories,
        policy,
        total_frames=ENDLESS,
        collector_class=Collector,
        collector_kwargs=local,
        sync=True,
        update_after_each_batch=True,
        ray_init_config=init,
        remote_configs={"num_cpus": 1},
        **common,
    )
    return None, collector
