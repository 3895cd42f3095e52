"""Imitation warm start of the lower level: expert rollouts into a TorchRL replay buffer, then behaviour
cloning of the COMA actor with the COMA critic learning the same rollouts (not in the paper).

* :func:`make_expert` builds the labelling controller: PIBT (``mapf_regions_env.planners``) or the greedy
  baseline. Both are decentralised low-level controllers ``obs -> (M,)`` moves on the stacked arrays
  (the primitive triad, ``action_mask`` and ``position``), the same inputs the actor sees.
* :func:`collect_rollouts` plays episodes of the primitive env's core directly on its arrays (no
  PettingZoo/TorchRL per-agent conversion): the expert drives, or, for DAgger, the actor drives
  (sampling) while the expert labels every state it visits. Rows use the collector's keys (group
  ``"agents"``), one row per step with every agent, plus ``("agents", "expert_action")`` and an
  ``"episode"`` id for the `SliceSampler`.
* :func:`swap_instance` draws an episode's map with dead-end swaps planted (``dead_end_swaps``).
* :func:`make_buffer` is a `TensorDictReplayBuffer` over a `LazyTensorStorage` sampling slices of
  consecutive steps (the critic's TD(lambda) needs trajectories; BC reads the same rows).
* :func:`fit` runs the updates: `BCLoss` on the actor (Adam), `COMALoss`'s critic term on the critic.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from mapf_regions_env.config import EnvConfig
from mapf_regions_env.envs.primitive import make_core
from mapf_regions_env.instances import Instance, generate_instance, plant_dead_end_swaps
from mapf_regions_env.planners import priority_marks as mark

from .modules.policy import GROUP, PRIMITIVE_OBS

__all__ = ["collect_rollouts", "fit", "make_buffer", "make_expert", "swap_instance"]

Controller = Callable[[dict[str, np.ndarray]], np.ndarray]


def make_expert(name: str, seed: int) -> Controller:
    """The labelling controller `name` (``pibt`` or ``greedy``), seeded."""
    if name == "pibt":
        from mapf_regions_env.planners import PIBTController

        return PIBTController(seed=seed)
    if name == "greedy":
        from mapf_regions_env.controllers import GreedyController

        return GreedyController(seed)
    raise ValueError(f"expert must be 'pibt' or 'greedy', got {name!r}")


def _group(obs: list[dict[str, np.ndarray]], pos: list[np.ndarray]) -> dict[str, Any]:
    stacked = {key: torch.from_numpy(np.stack([o[key] for o in obs])) for key in PRIMITIVE_OBS}
    return {
        "observation": stacked,
        "action_mask": torch.from_numpy(np.stack([o["action_mask"] for o in obs])).to(torch.bool),
        "position": torch.from_numpy(np.stack(pos)).to(torch.int64),
    }


def _label(
    expert: Controller, obs: dict[str, np.ndarray], pos: np.ndarray, marks: tuple[bool, bool]
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The expert's move at a state (from its raw observation) and the state as the rows keep it:
    with `marks`, its agents channel marked with the expert's priorities (and intents)."""
    label = np.asarray(expert({**obs, "position": pos}), dtype=np.int64)
    if not marks[0]:
        return label, obs
    if getattr(expert, "priority", None) is None:
        raise ValueError(f"priority_marks needs an expert that keeps priorities (PIBT), got {expert!r}")
    intent = expert.intent if marks[1] else None
    return label, {**obs, "agents": mark(obs["agents"], pos, expert.priority, intent)}


def collect_rollouts(
    env_options: Mapping[str, Any],
    expert_factory: Callable[[int], Controller],
    seeds: list[int],
    learner: Controller | None = None,
    first_episode: int = 0,
    priority_marks: tuple[bool, bool] = (False, False),
    dead_end_swaps: int = 0,
) -> tuple[TensorDict, dict[str, float]]:
    """One episode per seed: rows [N] (every step of every episode) and the driver's episode metrics.

    `learner` None: the expert's moves are executed; otherwise the learner's (DAgger), while the
    expert, called on every state of the trajectory (so it keeps its per-agent state), labels them.
    Episodes are numbered from `first_episode` in the ``"episode"`` entry. `priority_marks`
    (``model.priority_marks``, ``model.intent_marks``): the rows' agents channel marks the expert's
    priorities (and intended moves; a `PIBTController`'s), which the learner gets as
    ``obs["priority"]`` (and ``obs["intent"]``). `dead_end_swaps` = k > 0: every episode's map (drawn
    from its seed by the env's recipe) gets k planted dead-end swaps (`swap_instance`).
    """
    core = make_core(None, None, None, dict(env_options))
    parts, success, steps = [], [], []
    for k, seed in enumerate(seeds):
        if dead_end_swaps:
            core = make_core(
                swap_instance(core.config, dead_end_swaps, int(seed)), None, None, dict(env_options)
            )
        expert = expert_factory(int(seed))
        obs = [core.reset(seed=int(seed))]
        pos = [core.positions()]
        labels, actions, rewards, collided = [], [], [], []
        while True:
            raw = obs[-1]
            label, obs[-1] = _label(expert, raw, pos[-1], priority_marks)
            seen = {**raw, "position": pos[-1]}  # the learner marks them itself
            if priority_marks[0]:
                seen["priority"] = expert.priority
            if priority_marks[1]:
                seen["intent"] = expert.intent
            action = label if learner is None else np.asarray(learner(seen))
            labels.append(label)
            actions.append(action.astype(np.int64))
            o, r = core.step(core.check_actions(action))
            obs.append(o)
            pos.append(core.positions())
            rewards.append(np.asarray(r, dtype=np.float32))
            collided.append(core.last_events.collided.copy())  # the move was undone (a conflict)
            if core.terminated or core.truncated:
                break
        terminated = bool(core.terminated)
        # the bootstrap action at a cut-off state (and the last state's marks)
        final, obs[-1] = _label(expert, obs[-1], pos[-1], priority_marks)
        if terminated:
            final = np.zeros_like(labels[-1])
        t, m = len(actions), core.num_agents
        done = torch.zeros(t, m, 1, dtype=torch.bool)
        done[-1] = True
        term = done & terminated
        action = torch.from_numpy(np.stack(actions))
        nxt = _group(obs[1:], pos[1:])
        nxt.update(
            reward=torch.from_numpy(np.stack(rewards)).unsqueeze(-1),
            done=done,
            terminated=term,
            action=torch.cat([action[1:], torch.from_numpy(final)[None]]),
            info={"collided": torch.from_numpy(np.stack(collided))},
        )
        root = _group(obs[:-1], pos[:-1])
        root.update(action=action, expert_action=torch.from_numpy(np.stack(labels)))
        parts.append(
            TensorDict(
                {
                    GROUP: TensorDict(root, [t, m]),
                    "next": {
                        GROUP: TensorDict(nxt, [t, m]),
                        "done": done[:, 0],
                        "terminated": term[:, 0],
                    },
                    "episode": torch.full((t,), first_episode + k, dtype=torch.int64),
                },
                [t],
            )
        )
        success.append(float(core.metrics()["success"]))
        steps.append(t)
    rows = torch.cat(parts)
    stats = {
        "success": float(np.mean(success)),
        "episode_steps": float(np.mean(steps)),
        "frames": rows.numel(),
    }
    return rows, stats


def swap_instance(config: EnvConfig, pairs: int, seed: int) -> Instance:
    """An instance drawn from `seed` by the env's recipe (`config`) with `pairs` dead-end swaps planted,
    fewer where the map has fewer dead-end corridors."""
    rng = np.random.default_rng(seed)
    instance = generate_instance(config.map_size, config.num_agents, config.obstacle_density, seed=rng)
    for k in range(pairs, 0, -1):
        try:
            return plant_dead_end_swaps(instance, k, seed=rng)
        except ValueError:
            continue
    return instance


def make_buffer(size: int, batch_size: int, slice_len: int) -> TensorDictReplayBuffer:
    """Replay buffer of expert-labelled rows sampling `batch_size // slice_len` slices of `slice_len`
    consecutive steps of one episode (episodes shorter than a slice are not sampled)."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size),
        sampler=SliceSampler(slice_len=slice_len, traj_key="episode", strict_length=True),
        batch_size=batch_size,
    )


def fit(
    rb: TensorDictReplayBuffer,
    updates: int,
    bc: nn.Module,
    bc_optimizer: torch.optim.Optimizer,
    actor: nn.Module,
    slice_len: int,
    critic_loss: nn.Module | None = None,
    critic_optimizer: torch.optim.Optimizer | None = None,
    critic: nn.Module | None = None,
    target_updater: Any = None,
    max_grad_norm: float = 10.0,
    critic_every: int = 1,
) -> dict[str, float]:
    """`updates` minibatches: BC on the actor, and (with `critic_loss`, a `COMALoss`) the critic's TD
    loss on the same slices of every `critic_every`-th one; returns the means of the BC loss, the
    accuracy, the actor's entropy (over the allowed moves) and the critic loss."""
    sums = {"loss_bc": 0.0, "accuracy": 0.0, "entropy": 0.0, "loss_critic": 0.0}
    critic_updates = 0
    for k in range(updates):
        sample = rb.sample()
        out = bc(sample)
        bc_optimizer.zero_grad(set_to_none=True)
        out["loss_bc"].backward()
        nn.utils.clip_grad_norm_(actor.parameters(), max_grad_norm)
        bc_optimizer.step()
        sums["loss_bc"] += float(out["loss_bc"].detach())
        sums["accuracy"] += float(out["accuracy"])
        sums["entropy"] += float(out["entropy"])
        if critic_loss is not None and k % critic_every == 0:
            slices = sample.reshape(-1, slice_len)
            loss = critic_loss(slices)["loss_critic"]
            critic_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(critic.parameters(), max_grad_norm)
            critic_optimizer.step()
            target_updater.step()
            sums["loss_critic"] += float(loss.detach())
            critic_updates += 1
    out = {key: value / max(updates, 1) for key, value in sums.items()}
    out["loss_critic"] = sums["loss_critic"] / max(critic_updates, 1)
    return out
