"""`python -m helsa_torchrl.train +experiment=NAME`: HELSA's two levels trained together (Algorithm 1).

`train` reads top to bottom: `build_run` (the networks, then the two levels, `build_lower` and
`build_upper`, each owning its loss, target, optimisers, envs and collector or buffer; counters,
logger and a resumed run's state), the optional `imitation_phase`, then a loop of `lower_phase` and
`upper_phase` one iteration at a time, then the checkpoint (``last.pt``; ``policy.pt``, its networks only, for
inference) and the evaluation. Every checkpoint records the command line that made the run and the
source's git commit (`checkpoint_info`).

(0) **Imitation warm start** (``algorithm.imitation.episodes`` > 0; not in the paper, see
    `helsa_torchrl.imitation`). Teacher episodes (PIBT or LaCAM) of the primitive env, played on its
    arrays (the env's maps, or a mix of map families), fill TorchRL replay buffers; the actor learns
    them by behaviour cloning (`BCLoss`, states without a teacher's plan left out) while the COMA
    critic learns TD(lambda) targets on the same slices; DAgger rounds let the actor drive while the
    teacher labels. The phase ends with ``imitation.pt`` (the imitation-only policy) and a frozen
    copy of the actor for the fine-tuning's KL term; a resumed run after it does not repeat it.
(a) **Lower level, COMA** (III-B.3). A TorchRL collector plays ``frames_per_batch`` steps of the
    primitive env with the current actor (sampling), ``num_envs`` instances at once, in this process or
    on worker processes / Ray actors (``collector.backend``, `helsa_torchrl.collection`). With the
    hierarchy, the env's meta controller is (local backend; the remote workers follow the env's
    route) the learned one (`LearnedMetaController`: epsilon-greedy over the masked upper Q values,
    the same epsilon as (b); over ``num_envs`` > 1 it draws from its own rng, reseeded every
    iteration), so the controller learns on the subgoals the upper level actually sets; with
    ``meta_controller=goal`` the whole map is one region and every subgoal is the goal vertex; with
    ``meta_controller=shortest_route`` the env's own region route sets them. The batch then gives
    ``num_epochs`` passes of `COMALoss` updates (minibatches are time slices), RMSProp (lr 1e-3, alpha
    0.99) on actor and critic, and the target critic follows by `HardUpdate` / `SoftUpdate`.
(b) **Upper level, IQL** (III-A; ``meta_controller=learned`` only).
    ``episodes_per_iteration`` whole episodes of the *options* env, whose ``low_level`` is the current
    actor (sampling, as in (a)), with epsilon-greedy dueling-Q subgoals. Each rollout is compacted
    into one row per decision (`decision_transitions`), the PER buffer's `SMDPMultiStepTransform`
    turns the rows into 2-step SMDP targets (gamma 0.99 per primitive step, ``gamma ** N`` for an
    option of N steps), and, as Algorithm 1 does, the Q network takes one gradient step (batch 32,
    Huber) per stored decision, priorities updated after every step, the target network copied every
    ``target_update_interval`` steps, epsilon annealed linearly over ``eps_anneal_steps`` decisions.

(c) **Upper level alone on a trained controller** (``lower_checkpoint=PATH``, `upper_only_phase`).
    The checkpoint's actor loads into the run and is frozen (`load_controller`); there is no COMA and
    no primitive collection (``total_frames`` 0), only (b) with that actor below, until
    ``algorithm.upper.total_episodes`` or ``max_train_time_s``.

Why the options env for (b), rather than the decisions `LearnedMetaController` can record in (a): the
options env gives every option's exact extrinsic reward F (arrivals on the goal vertex, summed over
the option) and its duration N, and it asks for a decision in the goal region too (where the
primitive env silently heads for the goal vertex, so the option that actually earns F is not a learned
decision there); rebuilding F and N from primitive rollouts would duplicate the env's bookkeeping,
and recorded decisions would stay in the worker processes of a multi-process collector. The price is
a second rollout per iteration, cheap next to (a): the actor moves the options env's B x M agents in
one batch.

Determinism and resuming: every iteration reseeds the envs (``seed``, iteration) and the collector
resets them at the start of each batch (``reset_at_each_iter``), so an iteration depends only on the
networks, optimisers, replay buffer, target-updater counters and the global RNG states, which the
checkpoint stores. A run stopped after k iterations and resumed (``resume=PATH``) therefore ends with
the same counters and, in-process (``num_workers <= 1``), the same parameters as an unbroken one.

Units: a *frame* is one step of the collector's primitive env (all agents). ``total_frames`` counts
those; the options env's primitive steps are counted separately (``upper_frames``).

Fine-tuning (after imitation): the actor learns only after ``critic_warmup_frames``, its lr ramps
from 0 over ``algorithm.imitation.actor_lr_ramp_frames``, and ``kl_coef * KL(warm start || actor)``
decays to 0 over ``kl_decay_frames``. Every logged iteration records the share of "stay" among agents
off their subgoal, the share of agent-steps whose move the env undid (conflicts) and the entropy, so a
collapse onto "stay" (docs/experiments.md: COMA from scratch on these CPUs) shows in the CSV logs.
"""

from __future__ import annotations

import copy
import functools
import math
import random
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import HardUpdate, SoftUpdate, ValueEstimators
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from mapf_regions_env.controllers import route_option_mask

from . import cli
from .checkpoints import command_line, export_policy, load_checkpoint, save_checkpoint, source_commit
from .collection import learned_subgoals, make_collector
from .config import conf_dir, config_to_dict, env_kwargs, resolve_device, resolve_out_dir, validate
from .decision import DecisionRule
from .envs import GROUP, BatchedOptionsEnv
from .imitation import AgentCountBuffers, collect_rollouts, fit, make_expert
from .malloc import retain_freed_memory
from .meta_controller import LearnedMetaController
from .models import Models, build_models, set_torch_threads
from .modules.factories import upper_qvalue_actor
from .objectives import (
    BCLoss,
    COMALoss,
    IQLLoss,
    make_egreedy,
    make_replay_buffer,
    make_target_updater,
    policy_kl,
)
from .policies import BatchedLowLevel, HELSAPolicy
from .schedules import epsilon_at

__all__ = [
    "LowerLevel",
    "Run",
    "Stats",
    "UpperLevel",
    "build_lower",
    "build_run",
    "build_upper",
    "decision_spec",
    "decision_transitions",
    "epsilon_at",
    "imitation_phase",
    "load_controller",
    "lower_phase",
    "main",
    "run_command",
    "train",
    "upper_only_phase",
    "upper_phase",
]

CHECKPOINT_NAME = "last.pt"
IMITATION_CHECKPOINT_NAME = "imitation.pt"  # the policy right after the imitation phase
POLICY_NAME = "policy.pt"  # the run's result for inference only (`export_policy` of the last checkpoint)
METRICS = ("success", "average_steps", "makespan", "collisions_agents", "collisions_obstacles")


# ------------------------------------------------------------------------------------------ helpers
def decision_spec(n_actions: int = 5) -> Composite:
    """The action spec of the compacted decision rows (one agent per row) for the IQL value network."""
    action = Categorical(n_actions, shape=(1,), dtype=torch.int64)
    return Composite({GROUP: Composite({"action": action}, shape=(1,))})


def decision_transitions(traj: TensorDictBase, group: str = GROUP) -> TensorDict:
    """Options-env rollout [T] (all M agents every row) -> one row per decision whose option ended [K],
    with the shortest region route's choices (`route_option_mask`, stored as ``route_choices``) beside
    the taken action. A rollout [B, T] of B sub-envs (``break_when_all_done``) counts each sub-env's
    first episode, its B x M agents as one group.

    The env applies an agent's action only where ``needs_subgoal`` was set; that option ends at the
    first row e >= t where the next ``needs_subgoal`` or ``done`` is set, and row e's ``next`` holds its
    reward F (summed over the option), its duration N and the next decision's observation. The rows
    (group batch (K, 1)) are ordered by agent, then time, so that consecutive rows are one agent's
    consecutive options, the layout `SMDPMultiStepTransform` aggregates over; each agent's last row is
    marked ``done`` (terminated only if the episode terminated), so no window crosses two agents and a
    cut-off option bootstraps from its next observation. Options that never ended are dropped.
    """
    g, nxt = traj.get(group), traj.get(("next", group))
    alive = None
    if traj.batch_dims == 2:  # [B, T] of `BatchedOptionsEnv`: sub-env b's agents are agents b * M + m
        b, T, M = g.batch_size[:3]
        alive = first_episode(traj).T.unsqueeze(-1).expand(T, b, M).reshape(T, b * M)
        g = g.transpose(0, 1).reshape(T, b * M)
        nxt = nxt.transpose(0, 1).reshape(T, b * M)
    T, M = g.batch_size[:2]
    decide = g.get(("info", "needs_subgoal")).to(torch.bool)
    ends = nxt.get(("info", "needs_subgoal")).to(torch.bool) | nxt.get("done").squeeze(-1).to(torch.bool)
    if alive is not None:
        decide, ends = decide & alive, ends & alive
    rows = torch.arange(T).unsqueeze(-1).expand(T, M)
    end_at = torch.where(ends, rows, torch.full_like(rows, T))
    end_at = end_at.flip(0).cummin(0).values.flip(0)  # first end at or after each row
    agent, t = (decide & (end_at < T)).T.nonzero(as_tuple=True)  # sorted by agent, then time
    e = end_at[t, agent]
    k = agent.numel()
    root = g.select("observation", "action_mask", "action")[t, agent]
    root.batch_size = [k]
    # the shortest region route's choices at each decision (the IQL loss's optional margin term)
    heuristic, mask = root.get(("observation", "heuristic")), root.get("action_mask")
    choices = route_option_mask(heuristic.cpu().numpy(), mask.cpu().numpy())
    root.set("route_choices", torch.from_numpy(choices).to(mask.device))
    after = nxt.select("observation", "action_mask", "reward", "done", "terminated")[e, agent]
    after.batch_size = [k]
    after.set("duration", nxt.get(("info", "duration"))[e, agent].unsqueeze(-1))
    last = torch.ones(k, dtype=torch.bool)
    if k > 1:
        last[:-1] = agent[1:] != agent[:-1]
    after.set("done", after.get("done") | last.unsqueeze(-1))
    out = TensorDict({group: root.unsqueeze(1), "next": {group: after.unsqueeze(1)}}, batch_size=[k])
    return out


def first_episode(traj: TensorDictBase) -> torch.Tensor:
    """(B, T) bool: the rows of each sub-env's first episode in a [B, T] rollout (up to and including
    its first done; `rollout(break_when_all_done=True)` repeats that row until every sub-env is done)."""
    done = traj.get(("next", "done")).reshape(traj.batch_size).to(torch.int64)
    return (done.cumsum(-1) - done) == 0


def episode_metrics(
    batch: TensorDictBase, group: str = GROUP, first: torch.Tensor | None = None
) -> dict[str, float]:
    """Means of the paper's metrics over the episodes that ended in `batch` ({} if none did); `first`
    (a `first_episode` mask) counts only the rows it marks."""
    done = batch.get(("next", "done")).squeeze(-1)
    if first is not None:
        done = done & first
    if not bool(done.any()):
        return {}
    info = batch.get(("next", group, "info"))
    out = {name: float(info.get(f"metrics_{name}")[done][..., 0].mean()) for name in METRICS}
    out["episodes"] = float(done.sum())
    return out


def make_optimizer(
    name: str, params: Any, lr: float, alpha: float, eps: float = 1e-8
) -> torch.optim.Optimizer:
    """RMSProp (the paper's, with decay rate `alpha`) or Adam."""
    params = list(params)
    if name == "rmsprop":
        return torch.optim.RMSprop(params, lr=lr, alpha=alpha, eps=eps)
    return torch.optim.Adam(params, lr=lr, eps=eps)


def run_command(module: str = "helsa_torchrl.train") -> str | None:
    """``python -m MODULE override ...``, this run's command line rebuilt from Hydra's task overrides
    (shell-quoted); None outside a Hydra run (e.g. `train` called in-process)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    return command_line(HydraConfig.get().overrides.task, module)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def iteration_seed(seed: int, iteration: int, stream: int) -> int:
    """A distinct, reproducible env seed per (run seed, iteration, stream)."""
    return int(np.random.SeedSequence([seed, iteration, stream]).generate_state(1)[0])


def _grad_step(
    loss: torch.Tensor, optimizers: list[torch.optim.Optimizer], modules: list[nn.Module], clip: float
):
    for opt in optimizers:
        opt.zero_grad(set_to_none=True)
    loss.backward()
    for module in modules:
        nn.utils.clip_grad_norm_(module.parameters(), clip)
    for opt in optimizers:
        opt.step()


def load_controller(models: Any, path: str | Path, device: torch.device) -> None:
    """Load a trained controller's actor (``lower_checkpoint``) into `models` and freeze it (no
    gradients; nothing updates it in an upper-only run). ValueError naming the field if it does not fit."""
    try:
        load_checkpoint(path, {"actor": models.actor}, {}, restore_rng=False, map_location=device)
    except ValueError as err:
        raise ValueError(f"lower_checkpoint = {str(path)!r}: {err}") from None
    models.actor.requires_grad_(False)


# ------------------------------------------------------------------------------------------ the run
@dataclass
class LowerLevel:
    """COMA on the primitive env: the loss and its target critic, the actor's and critic's optimisers,
    the collector (and the env it steps in this process, None for the remote backends), the learned
    meta controller that sets the collected episodes' subgoals, and the frozen warm-start actor."""

    loss: COMALoss
    target: HardUpdate | SoftUpdate
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer
    env: Any
    collector: Any  # a TorchRL collector (helsa_torchrl.collection)
    batches: Iterator[TensorDictBase]
    meta: LearnedMetaController | None
    reference: nn.Module | None  # the warm-start actor (logits), frozen, for the fine-tuning KL term

    def close(self) -> None:
        self.collector.shutdown()


@dataclass
class UpperLevel:
    """IQL on the options env: the loss, its target network, the optimiser and the PER buffer; the
    options env and its epsilon-greedy policy when the upper level learns (None otherwise)."""

    loss: IQLLoss
    target: HardUpdate
    opt: torch.optim.Optimizer
    rb: Any
    env: Any
    policy: Any
    egreedy: Any

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


@dataclass
class Stats:
    """What the run reports: the last scalars, seconds per phase, the episode SR's moving average and
    the imitation phase's last round."""

    scalars: dict[str, float] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    success_ema: float | None = None
    imitation: dict[str, float] = field(default_factory=dict)


@dataclass
class Run:
    """One training run: its config and output folder, the networks, the two levels, counters, stats,
    logger and provenance (the command line and the source's commit, stored in every checkpoint)."""

    cfg: DictConfig
    out: Path
    device: torch.device
    models: Any
    lower: LowerLevel
    upper: UpperLevel
    counters: dict[str, int]
    stats: Stats
    logger: Any
    provenance: dict[str, str | None]

    @property
    def learn_upper(self) -> bool:
        return self.cfg.meta_controller == "learned"

    @property
    def modules(self) -> dict[str, nn.Module]:
        """What a checkpoint stores and `resume` restores, by name."""
        out = {**self.models.modules(), "coma_loss": self.lower.loss, "iql_loss": self.upper.loss}
        if self.lower.reference is not None:
            out["reference_actor"] = self.lower.reference
        return out

    @property
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.lower.actor_opt, "critic": self.lower.critic_opt, "qnet": self.upper.opt}

    def log(self, step: int, scalars: dict[str, float] | None = None) -> None:
        if self.logger is not None:
            for key, value in (self.stats.scalars if scalars is None else scalars).items():
                self.logger.log_scalar(key, value, step=step)

    def save(self, path: Path) -> Path:
        self.counters["coma_target_counter"] = int(getattr(self.lower.target, "counter", 0))
        self.counters["iql_target_counter"] = int(self.upper.target.counter)
        return save_checkpoint(
            path,
            modules=self.modules,
            optimizers=self.optimizers,
            counters=self.counters,
            replay_buffers={"upper": self.upper.rb} if self.learn_upper else None,
            config=self.cfg,
            **self.provenance,
        )

    def restore(self, path: str | Path) -> None:
        """The state of the checkpoint at `path` (``resume``): networks, optimisers, buffer, counters."""
        buffers = {"upper": self.upper.rb} if self.learn_upper else None
        self.counters.update(load_checkpoint(path, self.modules, self.optimizers, buffers)["counters"])
        if isinstance(self.lower.target, HardUpdate):
            self.lower.target.counter = self.counters["coma_target_counter"]
        self.upper.target.counter = self.counters["iql_target_counter"]

    def close(self) -> None:
        self.lower.close()
        self.upper.close()


COUNTERS = (
    "frames",
    "iterations",
    "episodes",
    "lower_updates",
    "upper_updates",
    "decisions",
    "upper_episodes",
    "upper_frames",
    "train_ms",
    "coma_target_counter",
    "iql_target_counter",
    "imitation_done",
    "imitation_frames",
    "imitation_updates",
)
TIMING = ("collect_s", "lower_update_s", "upper_rollout_s", "upper_update_s")


def build_run(cfg: DictConfig, out_dir: str | Path | None) -> Run:
    """Networks, both levels, counters and logger for `cfg`; restores ``cfg.resume``."""
    retain_freed_memory()
    set_torch_threads(max(1, int(cfg.num_workers)))
    device = torch.device(resolve_device(cfg.device))
    out = Path(out_dir) if out_dir is not None else resolve_out_dir(cfg)
    seed_everything(int(cfg.seed))
    models = build_models(cfg).to(device)
    if cfg.lower_checkpoint:  # before anything is written: a checkpoint that does not fit fails first
        load_controller(models, cfg.lower_checkpoint, device)
    out.mkdir(parents=True, exist_ok=True)
    up = cfg.algorithm.upper
    epsilon = epsilon_at(0, up.eps_start, up.eps_end, up.eps_anneal_steps)
    lower = build_lower(cfg, models, device, epsilon)
    upper = build_upper(cfg, models, device, epsilon)
    run = Run(
        cfg=cfg,
        out=out,
        device=device,
        models=models,
        lower=lower,
        upper=upper,
        counters=dict.fromkeys(COUNTERS, 0),
        stats=Stats(timing=dict.fromkeys(TIMING, 0.0)),
        logger=get_logger(
            cfg.logger,
            logger_name=str(out),
            experiment_name="logs",
            wandb_kwargs={"project": "helsa", "name": str(cfg.name), "config": config_to_dict(cfg)},
        ),
        provenance={"command": run_command(), "git_commit": source_commit()},
    )
    if cfg.resume:  # after everything that draws random numbers at construction: the RNG states match
        run.restore(cfg.resume)
    return run


def build_lower(cfg: DictConfig, models: Models, device: torch.device, epsilon: float) -> LowerLevel:
    """The lower level: COMA with TD(lambda) targets and its target critic, RMSProp (or Adam) on actor
    and critic, the primitive env's collector (with the learned meta controller where it sets the
    collected episodes' subgoals; `helsa_torchrl.collection`) and, with imitation, the warm-start
    actor (filled after the imitation phase)."""
    low = cfg.algorithm.lower
    coma = COMALoss(
        models.actor_logits,
        models.critic,
        loss_critic_type=low.critic_loss,
        entropy_coef=low.entropy_coef,
        actor_loss=low.actor_loss,
        delay_critic=True,
    )
    coma.make_value_estimator(ValueEstimators.TDLambda, gamma=low.gamma, lmbda=low.td_lambda)
    if low.target_update == "soft":
        target: HardUpdate | SoftUpdate = SoftUpdate(coma, tau=low.tau)
    else:
        target = make_target_updater(coma, low.target_update_interval)  # type: ignore[arg-type]
    opt = functools.partial(make_optimizer, low.optimizer, alpha=low.rmsprop_alpha, eps=low.rmsprop_eps)
    meta = None
    if learned_subgoals(cfg):  # one env: the env's generator explores; B envs: its own, per iteration
        rng = None if int(cfg.num_envs) == 1 else int(cfg.seed)
        meta = LearnedMetaController(models.qnet, epsilon, rng=rng, view=cfg.env.region_view)
    env, collector = make_collector(cfg, models.actor, device, meta)
    reference = None
    if int(cfg.algorithm.imitation.episodes) > 0:
        reference = copy.deepcopy(models.actor_logits).requires_grad_(False)
    return LowerLevel(
        coma,
        target,
        opt(models.actor.parameters(), low.lr),
        opt(models.critic.parameters(), low.critic_lr),
        env=env,
        collector=collector,
        batches=iter(collector),
        meta=meta,
        reference=reference,
    )


def build_upper(cfg: DictConfig, models: Models, device: torch.device, epsilon: float) -> UpperLevel:
    """The upper level: dueling IQL on options, PER with 2-step SMDP targets, periodic target copies;
    when it learns, the options env (`make_upper_env`) and its epsilon-greedy Q policy."""
    up = cfg.algorithm.upper
    iql = IQLLoss(
        upper_qvalue_actor(decision_spec(), models.qnet),
        gamma=up.gamma,
        double_dqn=up.double_dqn,
        margin=up.margin,
    )
    target = make_target_updater(iql, up.target_update_interval)
    opt = make_optimizer(up.optimizer, models.qnet.parameters(), up.lr, up.rmsprop_alpha)
    rb = make_replay_buffer(up.buffer_size, up.batch_size, up.per_alpha, up.per_beta, up.n_steps, up.gamma)
    env = policy = egreedy = None
    if cfg.meta_controller == "learned":
        env = make_upper_env(cfg, models, device)
        egreedy = make_egreedy(env.full_action_spec, epsilon=epsilon, action_mask_key=(GROUP, "action_mask"))
        policy = TensorDictSequential(upper_qvalue_actor(env.full_action_spec, models.qnet), egreedy)
    return UpperLevel(iql, target, opt, rb, env, policy, egreedy)


def sampling_low_level(cfg: DictConfig, models: Models, device: torch.device, eval_rule: bool = False) -> Any:
    """The actor as a low-level controller on stacked arrays, sampling (DAgger's driver, the options
    env's low level), with the observation marks its config asks for; with `eval_rule`, the logits
    as the evaluation samples them (``decision.temperature``, ``decision.occupied_penalty``)."""
    return sampling_policy(cfg, models, device, eval_rule).low_level


def sampling_policy(
    cfg: DictConfig, models: Models, device: torch.device, eval_rule: bool = False
) -> HELSAPolicy:
    """The `HELSAPolicy` whose low level `sampling_low_level` is."""
    m, rule = cfg.model, DecisionRule.of(cfg.decision)
    sampled = DecisionRule(greedy=False)
    if eval_rule:
        sampled = DecisionRule(False, rule.temperature, rule.occupied_penalty)
    return HELSAPolicy(
        models.actor,
        meta_mode="goal",
        rule=sampled,
        device=device,
        priority_marks=bool(m.priority_marks),
        intent_marks=bool(m.intent_marks),
    )


def make_upper_env(cfg: DictConfig, models: Models, device: torch.device) -> EnvBase:
    """The options env of the upper phase, the actor below sampling as evaluated: one `BatchedOptionsEnv`
    of ``algorithm.upper.num_envs`` = B instances (the actor moves its B x M agents in one batch)."""
    b, options, seed = int(cfg.algorithm.upper.num_envs), env_kwargs(cfg, "options"), int(cfg.seed)
    policy = sampling_policy(cfg, models, device, eval_rule=True)  # moves as evaluated
    return BatchedOptionsEnv(b, options, low_level=BatchedLowLevel(policy, b, seed), seed=seed)


# -------------------------------------------------------------------------------- imitation phase
def imitation_phase(run: Run, progress: bool = True, deadline: float | None = None) -> None:
    """Teacher episodes -> replay buffers (one per agent count) -> BC (actor) + TD (critic); then
    DAgger rounds (the actor drives, sampling; the teacher labels), none started after `deadline`
    (``time.perf_counter``). Writes ``imitation.pt`` (the imitation-only policy)."""
    cfg, imi, models = run.cfg, run.cfg.algorithm.imitation, run.models
    seed = int(cfg.seed)
    env_options = env_kwargs(
        cfg
    )  # the env's own region route sets subgoals (the upper level is not trained yet)
    expert = functools.partial(make_expert, str(imi.expert), time_limit=float(imi.teacher_time_limit))
    mix = [dict(item) for item in imi.mix]  # {family, map_size, num_agents} items, round robin
    rb = AgentCountBuffers(int(imi.buffer_size), int(imi.batch_size), int(imi.slice_len))
    bc = BCLoss(models.actor_logits)
    bc.set_keys(mask=(GROUP, "expert_valid"))  # states the teacher found no plan for are not learned
    bc_opt = torch.optim.Adam(models.actor.parameters(), lr=float(imi.lr))
    marks = (bool(cfg.model.priority_marks), bool(cfg.model.intent_marks))
    learner = sampling_low_level(cfg, models, run.device, eval_rule=imi.dagger_driver == "eval")
    rounds = [(int(imi.episodes), float(imi.epochs), None)]
    rounds += [(int(imi.dagger_episodes), float(imi.dagger_epochs), learner)] * int(imi.dagger_rounds)
    run.stats.timing.update(imitation_collect_s=0.0, imitation_update_s=0.0)
    episodes = 0
    for k, (count, epochs, driver) in enumerate(rounds):
        tick = time.perf_counter()
        if k and deadline is not None and tick >= deadline:
            print(f"imitation: the time cap ends the DAgger rounds after {k - 1}", file=sys.stderr)
            break
        seeds = [iteration_seed(seed, episodes + i, 2) for i in range(count)]
        with torch.no_grad():
            rows, stats = collect_rollouts(
                env_options,
                expert,
                seeds,
                learner=driver,
                first_episode=episodes,
                priority_marks=marks,
                dead_end_swaps=int(imi.dead_end_swaps),
                mix=mix,
                flat=cfg.meta_controller == "goal",
            )
        episodes += count
        for part in rows.values():
            rb.extend(part)
        run.counters["imitation_frames"] += stats["frames"]
        run.stats.timing["imitation_collect_s"] += time.perf_counter() - tick
        tick = time.perf_counter()
        updates = max(1, round(epochs * len(rb) / int(imi.batch_size)))
        fitted = fit(
            rb,
            updates,
            bc,
            bc_opt,
            models.actor,
            int(imi.slice_len),
            run.lower.loss if imi.critic else None,
            run.lower.critic_opt,
            models.critic,
            run.lower.target,
            float(cfg.algorithm.lower.max_grad_norm),
            int(imi.critic_every),
        )
        run.counters["imitation_updates"] += updates
        run.stats.timing["imitation_update_s"] += time.perf_counter() - tick
        name = "expert" if driver is None else f"dagger{k}"
        _report_round(run, k, name, count, stats, rows, len(rb), updates, fitted, progress)
    if run.lower.reference is not None:
        run.lower.reference.load_state_dict(models.actor_logits.state_dict())
    run.counters["imitation_done"] = 1
    run.save(run.out / IMITATION_CHECKPOINT_NAME)


def _report_round(
    run: Run,
    k: int,
    name: str,
    count: int,
    stats: dict[str, float],
    rows: dict[int, TensorDict],
    buffered: int,
    updates: int,
    fitted: dict[str, float],
    progress: bool,
) -> None:
    """Imitation round `k`'s scalars (logged, and kept as `run.stats.imitation`) and its progress line."""
    driven = behaviour_scalars(_agent_steps(rows))  # the driver's moves: stays off the subgoal, conflicts
    run.stats.imitation = {
        "imitation/round": float(k),
        "imitation/driver_success": stats["success"],  # the teacher's (round 0) or the actor's SR
        "imitation/driver_stay_share": driven["lower/stay_share"],
        "imitation/driver_conflict_rate": driven["lower/conflict_rate"],
        "imitation/teacher_failed_share": stats["teacher_failed_share"],  # states left out of BC
        "imitation/buffer": float(buffered),
        **{f"imitation/{key}": value for key, value in fitted.items()},
    }
    run.log(run.counters["imitation_updates"], run.stats.imitation)
    if progress:
        print(
            f"imitation {name}: {count} episodes (driver SR {stats['success']:.2f}, no teacher plan "
            f"{stats['teacher_failed_share']:.3f} of the states), buffer {buffered}, "
            f"{updates} updates: BC loss {fitted['loss_bc']:.3f} accuracy {fitted['accuracy']:.3f}",
            file=sys.stderr,
        )


def _agent_steps(rows: dict[int, TensorDict]) -> TensorDictBase:
    """The rows of one agent count as they are; of several, every agent-step as one [K, 1] batch of
    the entries `behaviour_scalars` reads."""
    if len(rows) == 1:
        return next(iter(rows.values()))
    keys = [(GROUP, "action"), (GROUP, "observation", "heuristic"), ("next", GROUP, "info", "collided")]
    flat = [part.select(*keys).get(GROUP).reshape(-1, 1) for part in rows.values()]
    nxt = [part.select(*keys).get(("next", GROUP)).reshape(-1, 1) for part in rows.values()]
    return TensorDict({GROUP: torch.cat(flat), "next": {GROUP: torch.cat(nxt)}}, [sum(map(len, flat))])


# ------------------------------------------------------------------------ lower phase: COMA
def _fine_tuning(run: Run) -> tuple[bool, float]:
    """Whether the actor learns now, and the KL coefficient toward the warm-start policy."""
    low, imi = run.cfg.algorithm.lower, run.cfg.algorithm.imitation
    frames = run.counters["frames"]
    actor_learns = frames > low.critic_warmup_frames  # the critic ranks actions first
    ramp = int(imi.actor_lr_ramp_frames)
    scale = min(1.0, (frames - low.critic_warmup_frames) / ramp) if ramp else 1.0
    for group in run.lower.actor_opt.param_groups:
        group["lr"] = float(low.lr) * max(scale, 0.0)
    kl = 0.0
    if run.lower.reference is not None and int(imi.kl_decay_frames) > 0:
        kl = float(imi.kl_coef) * max(0.0, 1.0 - frames / int(imi.kl_decay_frames))
    return actor_learns, kl


def lower_phase(run: Run, iteration: int) -> TensorDictBase:
    """Collect ``frames_per_batch`` frames with the current actor, then COMA updates on time slices."""
    cfg, low, models = run.cfg, run.cfg.algorithm.lower, run.models
    run.lower.collector.set_seed(iteration_seed(int(cfg.seed), iteration, 0))  # this iteration's episodes
    if (
        run.lower.meta is not None and run.lower.meta.rng is not None
    ):  # over B envs: its exploration, likewise
        run.lower.meta.seed(iteration_seed(int(cfg.seed), iteration, 3))
    tick = time.perf_counter()
    batch = next(run.lower.batches)
    collect_s = time.perf_counter() - tick
    run.stats.timing["collect_s"] += collect_s
    run.counters["frames"] += batch.numel()
    lower = episode_metrics(batch)
    run.counters["episodes"] += int(lower.get("episodes", 0))
    time_len = batch.shape[-1]
    chunk = max(1, int(low.minibatch_size) // max(1, batch.numel() // time_len))
    actor_learns, kl_coef = _fine_tuning(run)
    kl_sum = 0.0
    for _ in range(int(low.num_epochs)):
        for start in range(0, time_len, chunk):
            minibatch = batch[..., start : start + chunk]
            loss = run.lower.loss(minibatch)
            if actor_learns:
                total = loss["loss_actor"] + loss["loss_critic"] + loss.get("loss_entropy", 0.0)
                if kl_coef > 0:
                    kl = reference_kl(run, minibatch)
                    total = total + kl_coef * kl
                    kl_sum += float(kl.detach())
                _grad_step(
                    total,
                    [run.lower.actor_opt, run.lower.critic_opt],
                    [models.actor, models.critic],
                    low.max_grad_norm,
                )
            else:
                _grad_step(loss["loss_critic"], [run.lower.critic_opt], [models.critic], low.max_grad_norm)
            run.lower.target.step()
            run.counters["lower_updates"] += 1
    run.stats.timing["lower_update_s"] += time.perf_counter() - tick - collect_s
    s = run.stats.scalars
    for key in ("loss_actor", "loss_critic", "entropy", "advantage_std"):
        s[f"lower/{key}"] = float(loss[key].detach())
    s.update(behaviour_scalars(batch))
    s["lower/kl_coef"] = kl_coef
    s["lower/kl"] = kl_sum / max(1, int(low.num_epochs) * math.ceil(time_len / chunk))
    s["lower/actor_lr"] = float(run.lower.actor_opt.param_groups[0]["lr"]) if actor_learns else 0.0
    s.update({f"lower/episode_{k}": v for k, v in lower.items() if k != "episodes"})
    if "success" in lower:
        ema = run.stats.success_ema
        run.stats.success_ema = lower["success"] if ema is None else 0.9 * ema + 0.1 * lower["success"]
    s["fps"] = batch.numel() / max(collect_s, 1e-9)
    return batch


def reference_kl(run: Run, minibatch: TensorDictBase) -> torch.Tensor:
    """KL(warm-start policy || actor) on a minibatch's observations (gradient into the actor)."""
    keys = [*run.models.actor_logits.in_keys]
    td = minibatch.select(*keys, strict=False)
    with torch.no_grad():
        ref = run.lower.reference(td.clone(False)).get((GROUP, "logits"))
    cur = run.models.actor_logits(td.clone(False)).get((GROUP, "logits"))
    return policy_kl(ref, cur, minibatch.get((GROUP, "action_mask")))


def behaviour_scalars(batch: TensorDictBase) -> dict[str, float]:
    """What the collected moves look like, so that a collapse shows: the share of "stay" among agents
    not on their subgoal (any heuristic bit set at their cell), the share of agent-steps whose move
    the env undid (a conflict), and the mean policy entropy over the allowed moves."""
    group = batch.get(GROUP)
    action = group.get("action")
    heuristic = group.get(("observation", "heuristic"))
    c = heuristic.shape[-1] // 2
    away = heuristic[..., c, c].to(torch.bool).any(-1)
    stay = ((action == 0) & away).sum() / away.sum().clamp_min(1)
    collided = batch.get(("next", GROUP, "info", "collided")).to(torch.bool)
    log_prob = group.get("action_log_prob", None)
    out = {
        "lower/stay_share": float(stay),
        "lower/conflict_rate": float(collided.float().mean()),
    }
    if log_prob is not None:
        out["lower/neg_log_prob"] = float(-log_prob.mean())  # a sample estimate of the entropy
    return out


# ----------------------------------------------------------------------- upper phase: IQL
def upper_phase(run: Run, iteration: int, epsilon: float) -> None:
    """Options-env episodes with the current actor below, IQL on the decisions (one update per row)."""
    cfg, up, counters = run.cfg, run.cfg.algorithm.upper, run.counters
    run.upper.egreedy.set_epsilon(epsilon)
    run.upper.env.set_seed(iteration_seed(int(cfg.seed), iteration, 1))
    upper_losses: list[float] = []
    margin_losses: list[float] = []
    b = int(up.num_envs)
    for _ in range(int(up.episodes_per_iteration) // b):  # b episodes per rollout
        tick = time.perf_counter()
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            traj = run.upper.env.rollout(
                int(cfg.env.max_episode_steps),
                run.upper.policy,
                auto_reset=True,
                break_when_any_done=False,
                break_when_all_done=True,  # [B, T]: each sub-env's first episode, then it rests
            )
        rows = decision_transitions(traj)
        reward, steps = (
            traj.get(("next", GROUP, "reward")),
            traj.get(("next", GROUP, "info", "metrics_steps")),
        )
        first = first_episode(traj)  # [B, T]: each sub-env's first episode
        reward = reward * first[..., None, None]
        run.stats.scalars["upper/episode_return"] = float(reward.sum(-3).mean())
        counters["upper_episodes"] += b
        counters["upper_frames"] += int(steps[..., -1, 0].sum())  # the last row holds each episode's end
        counters["decisions"] += rows.numel()
        run.stats.scalars.update(
            {
                f"upper/episode_{k}": v
                for k, v in episode_metrics(traj, first=first).items()
                if k != "episodes"
            }
        )
        run.upper.rb.extend(rows)
        run.stats.timing["upper_rollout_s"] += time.perf_counter() - tick
        if len(run.upper.rb) < max(int(up.learning_starts), int(up.batch_size)):
            continue
        tick = time.perf_counter()
        for _ in range(rows.numel()):  # Algorithm 1: one update per stored decision
            run.upper.loss.margin_coef = margin_coef_at(counters["decisions"], up)
            sample = run.upper.rb.sample()
            out_iql = run.upper.loss(sample)
            margin = out_iql.get("loss_margin", None)
            loss = out_iql["loss"] if margin is None else out_iql["loss"] + margin
            _grad_step(loss, [run.upper.opt], [run.models.qnet], up.max_grad_norm)
            run.upper.rb.update_tensordict_priority(sample)
            run.upper.target.step()
            counters["upper_updates"] += 1
            upper_losses.append(float(out_iql["loss"].detach()))
            if margin is not None:
                margin_losses.append(float(margin.detach()))
        run.stats.timing["upper_update_s"] += time.perf_counter() - tick
    if upper_losses:
        run.stats.scalars["upper/loss"] = float(np.mean(upper_losses))
    if margin_losses:
        run.stats.scalars["upper/loss_margin"] = float(np.mean(margin_losses))
        run.stats.scalars["upper/margin_coef"] = run.upper.loss.margin_coef
    run.stats.scalars["upper/epsilon"] = epsilon
    run.stats.scalars["upper/buffer"] = float(len(run.upper.rb))


def margin_coef_at(decisions: int, up: Any) -> float:
    """The weight of the IQL loss's route-margin term after `decisions` upper-level decisions:
    ``algorithm.upper.margin_coef``, falling linearly to 0 over ``margin_decay_decisions`` (0: kept)."""
    decay = int(up.margin_decay_decisions)
    keep = 1.0 if decay == 0 else max(0.0, 1.0 - decisions / decay)
    return float(up.margin_coef) * keep


def upper_only_phase(run: Run, started: float, progress: bool = True) -> None:
    """`upper_phase` iterations over the frozen controller of ``lower_checkpoint`` (no COMA, no
    primitive collection) until ``algorithm.upper.total_episodes`` or ``max_train_time_s``; logs and
    checkpoints count the options env's primitive steps (``upper_frames``) as frames."""
    cfg, up, counters = run.cfg, run.cfg.algorithm.upper, run.counters
    total = int(up.total_episodes)
    bar = tqdm(total=total or None, initial=counters["upper_episodes"], disable=not progress, unit="episode")
    bar.set_description(f"{cfg.name} (upper level)")
    while not total or counters["upper_episodes"] < total:
        epsilon = epsilon_at(counters["decisions"], up.eps_start, up.eps_end, up.eps_anneal_steps)
        before, frames_before = counters["upper_episodes"], counters["upper_frames"]
        upper_phase(run, counters["iterations"], epsilon)
        counters["iterations"] += 1
        elapsed = time.perf_counter() - started
        run.stats.scalars["upper_frames"] = float(counters["upper_frames"])
        bar.update(counters["upper_episodes"] - before)
        s = run.stats.scalars
        bar.set_postfix(
            SR=f"{s.get('upper/episode_success', float('nan')):.2f}",
            ret=f"{s.get('upper/episode_return', float('nan')):.2f}",
            loss=f"{s.get('upper/loss', float('nan')):.4f}",
            eps=f"{epsilon:.2f}",
        )
        if end_of_iteration(run, frames_before, counters["upper_frames"], elapsed):
            break
    bar.close()


def end_of_iteration(run: Run, before: int, now: int, elapsed: float) -> bool:
    """Record the training time; log and checkpoint when the step count went from `before` to `now`
    across a multiple of ``log_interval`` / ``checkpoint_interval``; True at ``max_train_time_s``."""
    cfg = run.cfg
    run.counters["train_ms"] = int(elapsed * 1000)
    if now // cfg.log_interval > before // cfg.log_interval:
        run.log(now)
    interval = int(cfg.checkpoint_interval)
    if interval and now // interval > before // interval:
        run.save(run.out / CHECKPOINT_NAME)
    if cfg.max_train_time_s is not None and elapsed >= cfg.max_train_time_s:
        print(f"\nstopping at the wall-clock cap max_train_time_s={cfg.max_train_time_s}", file=sys.stderr)
        return True
    return False


def _set_meta_epsilon(run: Run, epsilon: float) -> None:
    """The learned meta controller's epsilon (and, in worker processes, its weights)."""
    if run.lower.meta is None:
        return
    if int(run.cfg.num_workers) > 1:  # the workers hold copies of the meta controller
        run.lower.env.core.meta_controller.load_state_dict(run.models.qnet.state_dict())
        run.lower.env.core.meta_controller.set_epsilon(epsilon)
    else:
        run.lower.meta.set_epsilon(epsilon)


# --------------------------------------------------------------------------------------------- train
def train(cfg: DictConfig, out_dir: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Train HELSA as `cfg` says; returns the counters, the last logged scalars, the checkpoint and policy
    file paths, the seconds spent per phase (``timing``) and (with ``eval_after_train``) the evaluation
    rows and table. Raises `ValueError` for a bad config before any work (nothing written)."""
    validate(cfg)
    run = build_run(cfg, out_dir)
    counters, up = run.counters, cfg.algorithm.upper
    started = time.perf_counter() - counters["train_ms"] / 1000.0
    if int(cfg.algorithm.imitation.episodes) > 0 and not counters["imitation_done"]:
        cap = cfg.max_train_time_s
        imitation_phase(run, progress, None if cap is None else started + float(cap))
        counters["train_ms"] = int((time.perf_counter() - started) * 1000)
    # no bar where no frame is left to collect (imitation or an upper-only run alone: total_frames 0)
    idle = counters["frames"] >= int(cfg.total_frames)
    bar = tqdm(
        total=int(cfg.total_frames), initial=counters["frames"], disable=not progress or idle, unit="frame"
    )
    bar.set_description(str(cfg.name))

    while counters["frames"] < cfg.total_frames:
        iteration, frames_before = counters["iterations"], counters["frames"]
        epsilon = epsilon_at(counters["decisions"], up.eps_start, up.eps_end, up.eps_anneal_steps)
        _set_meta_epsilon(run, epsilon)  # before reseeding: the collector's reset already draws subgoals
        batch = lower_phase(run, iteration)  # (a) COMA on the primitive env
        if run.learn_upper:
            upper_phase(run, iteration, epsilon)  # (b) IQL on the options env

        counters["iterations"] += 1
        elapsed = time.perf_counter() - started
        m = batch.get((GROUP, "action")).shape[-1]
        run.stats.scalars["frames"] = float(counters["frames"])
        run.stats.scalars["agent_steps_per_s"] = counters["frames"] * m / max(elapsed, 1e-9)
        bar.update(batch.numel())
        bar.set_postfix(
            SR=f"{run.stats.success_ema:.2f}" if run.stats.success_ema is not None else "-",
            stay=f"{run.stats.scalars['lower/stay_share']:.2f}",
            conflicts=f"{run.stats.scalars['lower/conflict_rate']:.3f}",
            eps=f"{epsilon:.2f}",
        )
        if end_of_iteration(run, frames_before, counters["frames"], elapsed):
            break

    bar.close()
    if cfg.lower_checkpoint:  # a frozen trained controller: the upper level alone
        upper_only_phase(run, started, progress)
    run.close()
    checkpoint_path = run.save(run.out / CHECKPOINT_NAME)
    policy_path = export_policy(checkpoint_path, run.out / POLICY_NAME)
    result: dict[str, Any] = {
        "counters": dict(counters),
        "scalars": dict(run.stats.scalars),
        "imitation": dict(run.stats.imitation),
        "checkpoint": checkpoint_path,
        "policy": policy_path,
        "timing": run.stats.timing,  # seconds of this call (not of a resumed run's earlier part), per phase
    }
    if cfg.eval_after_train:
        from .evaluate import evaluate_checkpoint

        rows, table = evaluate_checkpoint(
            checkpoint_path,
            list(cfg.eval_scales),
            int(cfg.eval_cases),
            seed=int(cfg.eval_seed),
            workers=int(cfg.eval_workers),
            out_dir=run.out / "eval",
            progress=progress,
            rule=DecisionRule.of(cfg.decision),
        )
        print(table)
        result.update(rows=rows, table=table)
    return result


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
@cli.exits_on_bad_input("helsa_torchrl.train")
def _hydra_main(cfg: DictConfig) -> None:
    """Train (the config checked before any work), name the files written (bad input: one line, `cli`)."""
    result = train(cfg)
    print(f"checkpoint: {result['checkpoint']}, policy: {result['policy']}", file=sys.stderr)


def main() -> None:
    """``python -m helsa_torchrl.train +experiment=NAME [overrides]``; bad input exits with one line."""
    cli.run(_hydra_main, "helsa_torchrl.train")


if __name__ == "__main__":
    main()
