"""HELSA's networks built from a config.

:func:`build_models` turns ``cfg.model`` / ``cfg.env`` into the three trainable networks
(:class:`Models`): the COMA actor (a ``ProbabilisticActor`` over masked primitive moves, with the
communication Table III asks for), the centralised COMA critic and the dueling upper-level Q network.
The policies that run them on the torch-free env are in `helsa_torchrl.policies`, the learned upper
level as the env's meta controller in `helsa_torchrl.meta_controller`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import ProbabilisticActor

from .modules.factories import (
    lower_actor,
    lower_actor_module,
    lower_critic_module,
    upper_qnet_module,
)

__all__ = [
    "Models",
    "N_ACTIONS",
    "build_models",
    "set_torch_threads",
]

N_ACTIONS = 5


def set_torch_threads(processes: int = 1) -> int:
    """Give torch ``cpu_count // processes`` intra-op threads (at least 1) and 1 inter-op thread.

    On a 2-core machine torch's default is fine for one process, but every collection worker takes
    the same default and they oversubscribe the cores; the entry points call this once. A positive
    ``OMP_NUM_THREADS`` in the environment caps the count, as it caps torch's own default: on a machine
    other jobs share, one thread per process avoids OpenMP threads waiting on descheduled peers (many
    times slower per update there). Returns the thread count set.
    """
    cores = os.cpu_count() or 1
    threads = max(1, cores // max(1, processes))
    cap = os.environ.get("OMP_NUM_THREADS", "")
    if cap.isdigit() and int(cap) > 0:
        threads = min(threads, int(cap))
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only allowed before the first parallel op in this process
        pass
    return threads


@dataclass
class Models:
    """The trainable networks of both levels (parameters shared, not copied, between the fields).

    actor: COMA actor, a ``ProbabilisticActor`` writing ``("agents", "action")`` and its log-prob.
    actor_logits: the actor's deterministic part (writes ``("agents", "logits")``), what `COMALoss` runs.
    critic: COMA's centralised critic, writes ``("agents", "state_action_value")`` (n, 5).
    qnet: the upper level's dueling Q network, writes ``("agents", "action_value")`` (n, 5).
    """

    actor: ProbabilisticActor
    actor_logits: TensorDictSequential
    critic: TensorDictSequential
    qnet: TensorDictModule

    def modules(self) -> dict[str, nn.Module]:
        """The networks by checkpoint name."""
        return {"actor": self.actor, "critic": self.critic, "qnet": self.qnet}

    def to(self, device: str | torch.device) -> Models:
        for module in self.modules().values():
            module.to(device)
        return self


def build_models(cfg: DictConfig | Any) -> Models:
    """The networks that `cfg` describes (``cfg.env.fov`` / ``region_view`` fix the input sizes)."""
    m, env = cfg.model, cfg.env
    lower = dict(  # what the actor and the critic share: the encoder, the actions, the neighbourhood
        fov=env.fov,
        channels=m.encoder_channels,
        blocks=m.encoder_blocks,
        n_actions=N_ACTIONS,
        max_neighbors=m.max_neighbors,
        radius=m.comm_radius,
        own_cell_skip=m.own_cell_skip,
    )
    logits = lower_actor_module(
        **lower, hidden=m.encoder_hidden, tau=m.gumbel_tau, comm=m.comm, merge=m.comm_merge
    )
    critic = lower_critic_module(**lower, hidden=m.critic_hidden)
    qnet = upper_qnet_module(
        view=env.region_view,
        n_actions=N_ACTIONS,
        hidden=m.upper_encoder_hidden,
        channels=m.upper_encoder_channels,
        blocks=m.upper_encoder_blocks,
        stream_hidden=m.dueling_hidden,
    )
    return Models(lower_actor(logits), logits, critic, qnet)
