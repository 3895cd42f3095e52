"""Imitation warm start of the lower level: teacher rollouts into TorchRL replay buffers, then behaviour
cloning of the COMA actor with the COMA critic learning the same rollouts (not in the paper).

* :func:`make_expert` builds the teacher (the config calls it the `expert`): PIBT
  (``mapf_regions_env.planners``), LaCAM (`LaCAMController`: a centralised plan, replanned from any
  state off the plan) or the greedy baseline. Each is a low-level controller ``obs -> (M,)`` moves on
  the stacked arrays (the primitive triad, ``action_mask`` and ``position``); one with a ``bind``
  method is bound to each episode's instance first.
* :func:`collect_rollouts` plays episodes of the primitive env's core directly on its arrays (no
  TorchRL env in between): the teacher drives, or, for DAgger, the actor drives
  (sampling) while the teacher labels every state it visits. Rows use the collector's keys (group
  ``"agents"``), one row per step with every agent, plus ``("agents", "expert_action")``,
  ``("agents", "expert_valid")`` (False where the teacher found no plan: BC skips those) and an
  ``"episode"`` id for the `SliceSampler`. With a `mix`, episode k is drawn from the k-th family item
  (round robin, `family_instance`), so the rows come grouped by agent count M.
* :func:`swap_instance` draws an episode's map with dead-end swaps planted (``dead_end_swaps``).
* :func:`make_buffer` is a `TensorDictReplayBuffer` over a `LazyTensorStorage` sampling slices of
  consecutive steps (the critic's TD(lambda) needs trajectories; BC reads the same rows);
  :class:`AgentCountBuffers` keeps one per agent count, since rows [T, M] of different M cannot share
  a storage.
* :func:`fit` runs the updates: `BCLoss` on the actor (Adam), `COMALoss`'s critic term on the critic.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from mapf_regions_env.config import EnvConfig
from mapf_regions_env.envs.primitive import make_core
from mapf_regions_env.instances import Instance, family_instance, generate_instance, plant_dead_end_swaps
from mapf_regions_env.planners import PriorityTracker, distance_preferences, rank_moves
from mapf_regions_env.planners import priority_marks as mark

from .modules.factories import GROUP, PRIMITIVE_OBS

__all__ = [
    "AgentCountBuffers",
    "PolicyMarks",
    "collect_rollouts",
    "fit",
    "make_buffer",
    "make_expert",
    "mix_instance",
    "swap_instance",
]

Controller = Callable[[dict[str, np.ndarray]], np.ndarray]


def make_expert(name: str, seed: int, time_limit: float = 5.0) -> Controller:
    """The teacher `name` (``pibt``, ``lacam`` or ``greedy``), seeded; `time_limit`: seconds per
    LaCAM plan."""
    if name == "pibt":
        from mapf_regions_env.planners import PIBTController

        return PIBTController(seed=seed)
    if name == "lacam":
        from mapf_regions_env.planners.central import LaCAMController

        return LaCAMController(seed=seed, time_limit=time_limit)
    if name == "greedy":
        from mapf_regions_env.controllers import GreedyController

        return GreedyController(seed)
    raise ValueError(f"expert must be 'pibt', 'lacam' or 'greedy', got {name!r}")


def _group(obs: list[dict[str, np.ndarray]], pos: list[np.ndarray]) -> dict[str, Any]:
    stacked = {key: torch.from_numpy(np.stack([o[key] for o in obs])) for key in PRIMITIVE_OBS}
    return {
        "observation": stacked,
        "action_mask": torch.from_numpy(np.stack([o["action_mask"] for o in obs])).to(torch.bool),
        "position": torch.from_numpy(np.stack(pos)).to(torch.int64),
    }


class PolicyMarks:
    """The priorities (and intents) the agents channel is marked with where the teacher keeps none
    (LaCAM): computed as `HELSAPolicy` computes its own when ``obs`` has no ``priority``, a
    `PriorityTracker` over the visited states and each agent's first choice by its own heuristic, so
    training rows and the evaluated policy see the same kind of marks."""

    def __init__(self, seed: int | None, intent: bool):
        self.rng = np.random.default_rng(seed)
        self.tracker = PriorityTracker(self.rng)
        self.intent = intent

    def __call__(self, obs: dict[str, np.ndarray], pos: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        priority = self.tracker(np.asarray(pos), np.asarray(obs["heuristic"]))
        if not self.intent:
            return priority, None
        prefs = distance_preferences(np.asarray(obs["heuristic"]), np.asarray(obs["agents"]))
        return priority, rank_moves(prefs, np.asarray(obs["action_mask"]), self.rng)[:, 0]


def _marks(
    expert: Controller, own: PolicyMarks | None, obs: dict[str, np.ndarray], pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None]:
    """(priority, intent or None) at a state the teacher has just labelled: a PIBT teacher's own,
    else `own`'s."""
    if getattr(expert, "priority", None) is not None:
        return expert.priority, expert.intent if own.intent else None
    return own(obs, pos)


def _teach(expert: Controller, obs: dict[str, np.ndarray], pos: np.ndarray) -> tuple[np.ndarray, bool]:
    """The teacher's moves at a state and whether they come from a plan (a teacher with a ``failed``
    counter, LaCAM, found none when the counter grew: the agents stay)."""
    failed = getattr(expert, "failed", 0)
    label = np.asarray(expert({**obs, "position": pos}), dtype=np.int64)
    return label, getattr(expert, "failed", 0) == failed


def mix_instance(item: Mapping[str, Any], seed: int, dead_end_swaps: int = 0) -> Instance:
    """An instance of the mix `item` (``family``, optional ``map_size``, ``num_agents``) drawn from
    `seed` by `family_instance`, with `dead_end_swaps` pairs planted (fewer where the map has fewer
    dead-end corridors)."""
    rng = np.random.default_rng(seed)
    instance = family_instance(item["family"], item.get("map_size"), item["num_agents"], seed=rng)
    return _plant(instance, dead_end_swaps, rng)


def _episode_core(
    env_options: Mapping[str, Any],
    recipe: EnvConfig,
    item: Mapping[str, Any] | None,
    dead_end_swaps: int,
    seed: int,
    flat: bool,
) -> Any:
    """The core of one episode when it needs its own instance (a mix item, planted swaps), else None
    (the env draws the map from the episode's seed by its own recipe). The env options stay the run's;
    map size and agent count are the instance's, and with `flat` its whole map is one region."""
    if item is None and not dead_end_swaps:
        return None
    if item is None:
        instance = swap_instance(recipe, dead_end_swaps, seed)
    else:
        instance = mix_instance(item, seed, dead_end_swaps)
    options = {**env_options, "map_size": None, "num_agents": None}
    if flat:
        options["region_size"] = max(instance.shape)
    return make_core(instance, None, None, options)


def collect_rollouts(
    env_options: Mapping[str, Any],
    expert_factory: Callable[[int], Controller],
    seeds: list[int],
    learner: Controller | None = None,
    first_episode: int = 0,
    priority_marks: tuple[bool, bool] = (False, False),
    dead_end_swaps: int = 0,
    mix: Sequence[Mapping[str, Any]] = (),
    flat: bool = False,
) -> tuple[dict[int, TensorDict], dict[str, float]]:
    """One episode per seed: the rows {M: [N] (every step of every episode with M agents)} and the
    driver's episode metrics.

    `learner` None: the teacher's moves are executed; otherwise the learner's (DAgger), while the
    teacher, called on every state of the trajectory (so it keeps its per-agent state or plan), labels
    them. A teacher with a ``bind`` method is bound to each episode's instance after the reset. An
    episode ends at the first state the teacher has no plan for (kept, with ``expert_valid`` False):
    what follows would cost a plan's time limit a step and teach nothing. Episodes are numbered from
    `first_episode` in the ``"episode"`` entry. `priority_marks` (``model.priority_marks``,
    ``model.intent_marks``): the rows' agents channel marks priorities (and intended moves), a PIBT
    teacher's or else `PolicyMarks`', which the learner gets as ``obs["priority"]`` (and
    ``obs["intent"]``). `dead_end_swaps` = k > 0: every episode's map gets k planted dead-end swaps
    (`swap_instance`). `mix` (items ``{family, map_size, num_agents}``): episode number e draws its
    instance from item e % len(mix) and its seed (`mix_instance`); with `flat` (``meta_controller=goal``)
    each such map is one region. Empty: the env's own recipe.
    The stats add ``teacher_failed_share`` (states without a plan) and ``teacher_failed_episodes``.
    """
    recipe = EnvConfig(**env_options).resolve(None)
    core = make_core(None, None, None, dict(env_options))
    parts: dict[int, list[TensorDict]] = {}
    success, steps, failed_episodes = [], [], []
    for k, seed in enumerate(seeds):
        item = mix[(first_episode + k) % len(mix)] if mix else None
        own_core = _episode_core(env_options, recipe, item, dead_end_swaps, int(seed), flat)
        core = core if own_core is None else own_core
        expert = expert_factory(int(seed))
        own = PolicyMarks(int(seed), priority_marks[1]) if priority_marks[0] else None
        obs = [core.reset(seed=int(seed))]
        if hasattr(expert, "bind"):
            expert.bind(core.instance)
        pos = [core.positions()]
        labels, valid, actions, rewards, collided = [], [], [], [], []
        while True:
            raw = obs[-1]
            label, planned = _teach(expert, raw, pos[-1])
            seen = {**raw, "position": pos[-1]}  # the learner marks them itself
            if own is not None:
                priority, intent = _marks(expert, own, raw, pos[-1])
                obs[-1] = {**raw, "agents": mark(raw["agents"], pos[-1], priority, intent)}
                seen["priority"] = priority
                if priority_marks[1]:
                    seen["intent"] = intent
            action = label if learner is None else np.asarray(learner(seen))
            labels.append(label)
            valid.append(planned)
            actions.append(action.astype(np.int64))
            o, r = core.step(core.check_actions(action))
            obs.append(o)
            pos.append(core.positions())
            rewards.append(np.asarray(r, dtype=np.float32))
            collided.append(core.last_events.collided.copy())  # the move was undone (a conflict)
            if core.terminated or core.truncated or not planned:
                break
        terminated = bool(core.terminated)
        # the bootstrap action at a cut-off state (and the last state's marks)
        final = _teach(expert, obs[-1], pos[-1])[0] if planned else np.zeros_like(labels[-1])
        if own is not None:
            priority, intent = _marks(expert, own, obs[-1], pos[-1])
            obs[-1] = {**obs[-1], "agents": mark(obs[-1]["agents"], pos[-1], priority, intent)}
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
        root.update(
            action=action,
            expert_action=torch.from_numpy(np.stack(labels)),
            expert_valid=torch.tensor(valid)[:, None].expand(t, m).clone(),
        )
        parts.setdefault(m, []).append(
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
        failed_episodes.append(not planned)
    rows = {m: torch.cat(group) for m, group in parts.items()}
    frames = sum(part.numel() for part in rows.values())
    unplanned = sum(int((~part.get((GROUP, "expert_valid"))[:, 0]).sum()) for part in rows.values())
    stats = {
        "success": float(np.mean(success)),
        "episode_steps": float(np.mean(steps)),
        "frames": frames,
        "teacher_failed_share": unplanned / max(frames, 1),
        "teacher_failed_episodes": float(np.mean(failed_episodes)),
    }
    return rows, stats


def swap_instance(config: EnvConfig, pairs: int, seed: int) -> Instance:
    """An instance drawn from `seed` by the env's recipe (`config`) with `pairs` dead-end swaps planted,
    fewer where the map has fewer dead-end corridors."""
    rng = np.random.default_rng(seed)
    instance = generate_instance(config.map_size, config.num_agents, config.obstacle_density, seed=rng)
    return _plant(instance, pairs, rng)


def _plant(instance: Instance, pairs: int, rng: np.random.Generator) -> Instance:
    """`instance` with up to `pairs` dead-end swaps planted (as many as its dead-end corridors allow)."""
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


class AgentCountBuffers:
    """One `make_buffer` buffer per agent count M, since rows [T, M] of different M cannot share a
    storage: `extend` routes rows by their M and `sample` draws each minibatch from one buffer, chosen
    with probability proportional to the frames it holds, so BC, the communication (neighbours of one
    step) and the critic always see one shape. Each buffer holds up to `size` frames."""

    def __init__(self, size: int, batch_size: int, slice_len: int):
        self.size, self.batch_size, self.slice_len = size, batch_size, slice_len
        self.buffers: dict[int, TensorDictReplayBuffer] = {}

    def extend(self, rows: TensorDictBase) -> None:
        """Add rows [N] (their group [N, M]) to the buffer of their agent count M."""
        m = rows.get(GROUP).shape[1]
        if m not in self.buffers:
            self.buffers[m] = make_buffer(self.size, self.batch_size, self.slice_len)
        self.buffers[m].extend(rows)

    def sample(self) -> TensorDictBase:
        buffers = list(self.buffers.values())
        if len(buffers) == 1:  # no draw: one agent count samples as a plain buffer
            return buffers[0].sample()
        sizes = torch.tensor([len(rb) for rb in buffers], dtype=torch.float64)
        return buffers[int(torch.multinomial(sizes, 1))].sample()

    def __len__(self) -> int:
        return sum(len(rb) for rb in self.buffers.values())


def fit(
    rb: TensorDictReplayBuffer | AgentCountBuffers,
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
