"""The policies that run HELSA's networks on the torch-free env's stacked numpy arrays.

:class:`HELSAPolicy` has ``meta(options_obs)`` and ``low_level(primitive_obs + position)`` (the
`mapf_regions_env.evaluate.Policy` protocol, and the options env's ``low_level``), deciding by its
`DecisionRule`; :class:`BatchedLowLevel` is its low level over B instances at once.
:func:`load_helsa_policy` rebuilds one from a checkpoint, whose stored config gives the network
sizes; :class:`CheckpointPolicyFactory` is the picklable factory the evaluation harness takes.

Policies run without gradients, on the CPU by default, in whatever thread budget
`models.set_torch_threads` gave this process (2 cores here: one thread per process when several
processes share them).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

from mapf_regions_env.controllers import ShortestRoutePolicy
from mapf_regions_env.planners import (
    PIBTShield,
    PriorityTracker,
    distance_preferences,
    priority_marks,
    rank_moves,
)

from .checkpoints import checkpoint_info, load_checkpoint
from .config import check_meta_controller, config_from_dict
from .decision import DecisionRule, stored_rule
from .meta_controller import masked_argmax, q_values
from .models import N_ACTIONS, build_models, set_torch_threads
from .modules.factories import (
    GROUP,
    PRIMITIVE_OBS,
    occupied_move_logits,
)

__all__ = [
    "BatchedLowLevel",
    "CheckpointPolicyFactory",
    "HELSAPolicy",
    "decoding_logits",
    "load_helsa_policy",
]

# from this many agents `HELSAPolicy` keeps embeddings between steps (below, the bookkeeping costs more)
_KEEP_MIN_AGENTS = 64


def decoding_logits(
    logits: torch.Tensor, agents: torch.Tensor, temperature: float = 1.0, occupied_penalty: float = 0.0
) -> torch.Tensor:
    """The logits (..., 5) the moves are drawn from: `occupied_move_logits` (when `occupied_penalty` >
    0), then divided by `temperature`. Masked moves stay -inf."""
    if occupied_penalty > 0:
        logits = occupied_move_logits(logits, agents, occupied_penalty)
    return logits / temperature


class HELSAPolicy:
    """A trained HELSA policy on stacked numpy observations (`mapf_regions_env.evaluate.Policy`).

    ``meta(obs)``: options-level observations (M, ...) -> (M,) directions: the masked argmax of the
    upper Q network (``meta_mode="learned"``), the env's shortest region route (``"shortest_route"``)
    or 0 = the goal vertex (``"goal"``, the flat ablation, where every agent is in its goal region).
    With ``needs_subgoal`` (M,) in `obs` (the harness adds it) the Q network runs only on those agents
    and the other entries are 0 (the env ignores them). `rule` (a `DecisionRule`, the plain argmax by
    default) decides: with ``no_return`` a learned choice straight back into the region the agent came
    from (``came_from``) becomes the shortest region route's choice, so two regions whose Q values
    point at each other cannot keep an agent shuttling between them.
    ``low_level(obs)``: primitive observations plus ``position`` (M, 2) -> (M,) moves from the COMA
    actor: the masked argmax (``rule.greedy``, with the communication's hard gates deterministic) or a
    sample (as during training; draws from torch's global generator) from the logits divided by
    ``rule.temperature``. ``rule.shield = "pibt"`` hands the actor's move probabilities to
    `mapf_regions_env.planners.PIBTShield` (seeded with `seed`), which turns them into moves without
    vertex or swap conflicts; a sampled move is ranked first, then the others by probability.
    ``rule.occupied_penalty`` > 0 first lowers the logit of every move into a cell the agent sees
    occupied by that much (`occupied_move_logits`: the agent's own observation only, not a shield);
    with the marks, also into a cell a higher-priority neighbour claims (occupied now or claimed next).
    ``priority_marks`` (a checkpoint's ``model.priority_marks``) marks the agents channel with PIBT's
    priorities (`mapf_regions_env.planners.priority_marks`): ``obs["priority"]`` (M,) where given
    (imitation passes the expert's), else the policy's own `PriorityTracker` (seeded with `seed`).
    ``intent_marks`` also draws higher-priority neighbours at their intended cells: ``obs["intent"]``
    where given, else each agent's first choice by its own heuristic (`rank_moves`, as PIBT ranks).

    The networks are used in place (no copy): a policy over the training modules follows training.
    """

    def __init__(
        self,
        actor: ProbabilisticActor,
        qnet: TensorDictModule | None = None,
        meta_mode: str = "learned",
        rule: DecisionRule | None = None,
        seed: int | None = 0,
        device: str | torch.device = "cpu",
        priority_marks: bool = False,
        intent_marks: bool = False,
    ):
        self.rule = rule = rule or DecisionRule()
        if not isinstance(rule, DecisionRule):
            raise ValueError(f"rule must be a DecisionRule, got {rule!r}")
        check_meta_controller(meta_mode, key="meta_mode")
        if meta_mode == "learned" and qnet is None:
            raise ValueError("meta_mode='learned' needs the upper-level qnet")
        self.actor = actor
        self.qnet = qnet
        self.meta_mode = meta_mode
        self.device = torch.device(device)
        self._route = ShortestRoutePolicy(seed)
        self._shield = PIBTShield(seed) if rule.shield == "pibt" else None
        if intent_marks and not priority_marks:
            raise ValueError("intent_marks needs priority_marks")
        self.priority_marks, self.intent_marks = priority_marks, intent_marks
        self._marks_rng = np.random.default_rng(seed)
        self._priorities = PriorityTracker(self._marks_rng) if priority_marks else None
        self._kept: dict[str, Any] | None = None  # the last step's observations and embeddings

    def meta(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        mask = np.asarray(obs["action_mask"]).astype(bool)
        if self.meta_mode == "shortest_route":
            return np.asarray(self._route(obs), dtype=np.int64)
        if self.meta_mode == "goal":
            return masked_argmax(torch.zeros(mask.shape), torch.from_numpy(mask)).numpy()
        given = obs.get("needs_subgoal")  # the harness says who decides: the Q network runs on those only
        rows = np.arange(mask.shape[0]) if given is None else np.flatnonzero(given)
        out = np.zeros(mask.shape[0], dtype=np.int64)
        if rows.size:
            q = q_values(self.qnet, obs, None if given is None else rows).cpu()
            out[rows] = masked_argmax(q, torch.from_numpy(mask[rows])).numpy()
            if self.rule.no_return:
                self._no_return(obs, rows, out)
        return out

    def _no_return(self, obs: dict[str, np.ndarray], rows: np.ndarray, out: np.ndarray) -> None:
        """Where the learned choice of `rows` leads straight back into the region the agent came from,
        take the shortest region route's choice instead (in place)."""
        came = np.asarray(obs["came_from"])
        back = rows[came[rows, out[rows]] > 0]
        if back.size:
            out[back] = np.asarray(self._route(obs), dtype=np.int64)[back]

    @torch.no_grad()
    def low_level(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action, logits = self.moves(self._marked(obs) if self.priority_marks else obs, obs)
        if self._shield is None:
            return action.numpy().astype(np.int64)
        probs = torch.softmax(logits.double(), dim=-1)  # masked moves: 0
        if not self.rule.greedy:  # the sampled move first, the others by probability
            probs = probs + torch.nn.functional.one_hot(action, N_ACTIONS)
        return self._shield(probs.numpy(), obs)

    @torch.no_grad()
    def moves(
        self, marked: dict[str, np.ndarray], obs: dict[str, np.ndarray]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(moves, the logits they were drawn from) for the (already marked) observations `marked` of
        M agents, or of (A, M) agents of A instances at once (`BatchedLowLevel`); `obs` unmarked."""
        td, tensors = self._primitive_td(marked)
        greedy = self.rule.greedy
        mode = ExplorationType.DETERMINISTIC if greedy else ExplorationType.RANDOM
        was_training = self.actor.training
        if greedy and was_training:
            self.actor.eval()
        try:
            with set_exploration_type(mode):
                out = self._run_actor(td, tensors)
        finally:
            if greedy and was_training:
                self.actor.train()
        action = out.get((GROUP, "action")).cpu()
        logits = out.get((GROUP, "logits")).cpu()
        temperature, penalty = 1.0 if greedy else self.rule.temperature, self.rule.occupied_penalty
        if penalty > 0 or temperature != 1:
            seen = tensors["agents"] > 0
            if self.priority_marks:  # the marks draw higher-priority neighbours where they intend to go
                seen |= torch.as_tensor(np.asarray(obs["agents"])) > 0  # so add where they stand now
            logits = decoding_logits(logits, seen, temperature, penalty)
            action = logits.argmax(-1) if greedy else torch.distributions.Categorical(logits=logits).sample()
        return action, logits

    def _marked(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`obs` with its agents channel marked by priority (and intent): the given ones or our own."""
        priority = obs.get("priority")
        intent = obs.get("intent") if self.intent_marks else None
        if priority is None:
            priority = self._priorities(np.asarray(obs["position"]), np.asarray(obs["heuristic"]))
        if self.intent_marks and intent is None:
            prefs = distance_preferences(np.asarray(obs["heuristic"]), np.asarray(obs["agents"]))
            intent = rank_moves(prefs, np.asarray(obs["action_mask"]), self._marks_rng)[:, 0]
        return {**obs, "agents": priority_marks(obs["agents"], obs["position"], priority, intent)}

    def _primitive_td(self, obs: dict[str, np.ndarray]) -> tuple[TensorDict, dict[str, torch.Tensor]]:
        """(the actor's input tensordict on `device`, the observation tensors on the CPU)."""
        tensors = {key: torch.as_tensor(np.ascontiguousarray(obs[key])) for key in PRIMITIVE_OBS}
        lead = tensors["agents"].shape[:-2]  # (M,) or (A, M)
        group = TensorDict(
            {
                "observation": TensorDict(tensors, lead),
                "action_mask": torch.as_tensor(np.asarray(obs["action_mask"])).to(torch.bool),
                "position": torch.as_tensor(np.asarray(obs["position"])).to(torch.int64),
            },
            lead,
        )
        return TensorDict({GROUP: group}, lead[:-1]).to(self.device), tensors

    def _run_actor(self, td: TensorDict, tensors: dict[str, torch.Tensor]) -> TensorDict:
        """The actor on `td`, with the encoder run only on the agents whose observation changed since
        the previous call (the others keep their embedding: the encoder reads nothing else, and most
        agents stand still once on their goal). Falls back to the plain actor call where the actor is
        not encoder -> rest -> distribution, or its encoder's weights or mode changed, or for few agents."""
        logits = self.actor.module[0]
        stage = logits.module[0] if isinstance(logits, TensorDictSequential) else None
        m = tensors["agents"].shape[0]
        plain = stage is None or list(stage.out_keys) != [(GROUP, "embedding")] or torch.is_grad_enabled()
        if plain or m < _KEEP_MIN_AGENTS or tensors["agents"].dim() != 3:  # (A, M, ...): no kept rows
            return self.actor(td)
        version = (id(stage), stage.training, *(p._version for p in stage.parameters()))
        kept = self._kept
        if kept is None or kept["version"] != version or kept["embedding"].shape[0] != m:
            embedding = stage(td.select(*stage.in_keys)).get((GROUP, "embedding"))  # everyone
        else:
            rows = torch.from_numpy(_changed_rows(tensors, kept, m)).to(self.device)
            embedding = kept["embedding"]
            if rows.numel():
                sub = _take_rows(td, stage.in_keys, rows)
                fresh = stage(TensorDict({GROUP: sub}, [])).get((GROUP, "embedding"))
                embedding = embedding.index_copy(0, rows, fresh)  # a new tensor: the kept one stays
        self._kept = {
            "version": version,
            "embedding": embedding,
            **{k: tensors[k].clone() for k in PRIMITIVE_OBS},
        }
        td.set((GROUP, "embedding"), embedding.clone())
        for module in logits.module[1:]:
            td = module(td)
        return self.actor.module[-1](td)


class BatchedLowLevel:
    """A `HELSAPolicy`'s low level for B instances at once (the low level of
    `mapf_regions_env.envs.batched_options.BatchedOptionsCore`): (B, M, ...) primitive observations,
    ``position`` (B, M, 2) and ``active`` (B,) -> (B, M) moves, 0 for resting instances. The agents of
    the active instances go through the actor as one (A, M) batch (communication stays within an
    instance); each instance keeps its own observation marks (PIBT priorities belong to one episode),
    seeded ``seed + i``. No shield (a training-time low level)."""

    def __init__(self, policy: HELSAPolicy, num_envs: int, seed: int = 0):
        if policy.rule.shield is not None:
            raise ValueError(f"BatchedLowLevel runs without a shield, got shield={policy.rule.shield!r}")
        self.policy = policy
        self.marks = [
            HELSAPolicy(
                policy.actor,
                meta_mode="goal",
                seed=seed + i,
                priority_marks=policy.priority_marks,
                intent_marks=policy.intent_marks,
            )
            for i in range(num_envs)
        ]

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        active = np.flatnonzero(obs["active"])
        moves = np.zeros(np.shape(obs["action_mask"])[:2], dtype=np.int64)
        if not active.size:
            return moves
        keys = (*PRIMITIVE_OBS, "action_mask", "position")
        raw = {key: np.asarray(obs[key])[active] for key in keys}
        marked = raw
        if self.policy.priority_marks:
            rows = [self.marks[i]._marked({key: raw[key][k] for key in keys}) for k, i in enumerate(active)]
            marked = {**raw, "agents": np.stack([row["agents"] for row in rows])}
        moves[active] = self.policy.moves(marked, raw)[0].numpy()
        return moves


def _changed_rows(tensors: dict[str, torch.Tensor], kept: dict[str, Any], m: int) -> np.ndarray:
    """Indices of the agents whose primitive observation differs from the kept one (numpy compares
    these small integer maps several times faster than torch)."""
    changed = np.zeros(m, dtype=bool)
    for key in PRIMITIVE_OBS:
        changed |= (tensors[key].numpy() != kept[key].numpy()).reshape(m, -1).any(axis=1)
    return np.flatnonzero(changed)


def _take_rows(td: TensorDict, keys: list, rows: torch.Tensor) -> TensorDict:
    """The group tensordict of `td`'s leaves `keys` ((GROUP, ...) nested keys) at agent `rows`
    (``index_select``: much cheaper than a tensordict's fancy indexing)."""
    sub = TensorDict({}, [rows.numel()], device=td.device)
    for key in keys:
        sub.set(key[1:], td.get(key).index_select(0, rows))
    return sub


def load_helsa_policy(
    checkpoint_path: str | os.PathLike,
    seed: int = 0,
    device: str = "cpu",
    rule: DecisionRule | None = None,
    meta_controller: str | None = None,
) -> HELSAPolicy:
    """Rebuild the networks from the config stored in a training checkpoint (a path, or a shipped
    one's name: ``load_helsa_policy("pretrained")``) and load their weights. `rule` decides (None: the
    checkpoint's own, the `DecisionRule` it was evaluated with after training); `meta_controller`
    (``learned`` / ``shortest_route`` / ``goal``) replaces the checkpoint's upper level (a flat
    checkpoint then runs under regions; ``goal``: flat), and a ``no_return`` rule applies under a
    learned upper level only."""
    info = checkpoint_info(checkpoint_path)
    if info["config"] is None:
        raise ValueError(f"checkpoint {checkpoint_path} stores no config: cannot rebuild its networks")
    cfg = config_from_dict(info["config"])
    models = build_models(cfg)
    load_checkpoint(
        checkpoint_path,
        {"actor": models.actor, "qnet": models.qnet},
        {},
        restore_rng=False,
        map_location=device,
    )
    models.to(device)
    for module in models.modules().values():
        module.eval()
    if meta_controller is not None:
        cfg.meta_controller = check_meta_controller(meta_controller)
    rule = stored_rule(info["config"]) if rule is None else rule
    mode = cfg.meta_controller
    if mode != "learned":  # a rule for the Q network's choices only
        rule = rule.replace(no_return=False)
    return HELSAPolicy(
        models.actor,
        models.qnet,
        meta_mode=mode,
        rule=rule,
        seed=seed,
        device=device,
        priority_marks=bool(cfg.model.priority_marks),
        intent_marks=bool(cfg.model.intent_marks),
    )


@dataclass(frozen=True)
class CheckpointPolicyFactory:
    """Picklable policy factory for `mapf_regions_env.evaluate.evaluate`: ``factory(seed=s)`` loads the
    checkpoint's `HELSAPolicy` (in the worker process that runs the case). `name` fills the CSV's
    ``policy`` column; with `processes` > 1 (evaluation workers sharing the cores) each process gets
    its share of torch threads; `rule` decides (`load_helsa_policy`)."""

    path: str
    name: str = "helsa"
    rule: DecisionRule = field(default_factory=DecisionRule)
    processes: int = 1
    meta_controller: str | None = None  # None: the checkpoint's own upper level

    def __call__(self, seed: int = 0) -> HELSAPolicy:
        if self.processes > 1:
            set_torch_threads(self.processes)
        if not self.rule.greedy:  # sampled moves draw from torch's global generator: one stream per case
            torch.manual_seed(seed)
        return load_helsa_policy(
            Path(self.path), seed=seed, rule=self.rule, meta_controller=self.meta_controller
        )
