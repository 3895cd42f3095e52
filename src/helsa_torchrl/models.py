"""HELSA's networks built from a config, and the policies that run them on the torch-free env.

* :func:`build_models` turns ``cfg.model`` / ``cfg.env`` into the three trainable networks
  (:class:`Models`): the COMA actor (a ``ProbabilisticActor`` over masked primitive moves, with the
  communication Table III asks for), the centralised COMA critic and the dueling upper-level Q network.
* :class:`LearnedMetaController` is a ``meta_controller`` for ``parallel_env(level="primitive")``: the
  env calls it with ``(core, agents)`` whenever agents enter a region outside their goal region; it
  builds their options-level observation from ``core`` with the options level's own builder
  (`mapf_regions_env.envs.options.options_observation`: the triad <N, T, H~>, ``action_mask`` and
  ``came_from``) and picks an epsilon-greedy subgoal over the masked Q values (epsilon from
  `helsa_torchrl.schedules`, set with ``set_epsilon``). It can record the decisions.
* :class:`HELSAPolicy` has ``meta(options_obs)`` and ``low_level(primitive_obs + position)`` on stacked
  numpy dicts (the `mapf_regions_env.evaluate.Policy` protocol, and the options env's ``low_level``).
  :func:`load_helsa_policy` rebuilds one from a checkpoint, whose stored config gives the network
  sizes; :class:`CheckpointPolicyFactory` is the picklable factory the evaluation harness takes.

Policies run without gradients, on the CPU by default, in whatever thread budget `set_torch_threads`
gave this process (2 cores here: one thread per process when several processes share them).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

from mapf_regions_env.controllers import ShortestRoutePolicy
from mapf_regions_env.envs.options import options_observation
from mapf_regions_env.observations import RegionObserver
from mapf_regions_env.planners import (
    PIBTShield,
    PriorityTracker,
    distance_preferences,
    priority_marks,
    rank_moves,
)

from .checkpoint import checkpoint_info, load_checkpoint
from .config import check_meta_controller, config_from_dict
from .decision import DecisionRule, stored_rule
from .modules.policy import (
    GROUP,
    PRIMITIVE_OBS,
    UPPER_QNET_OBS,
    lower_actor,
    lower_actor_module,
    lower_critic_module,
    occupied_move_logits,
    upper_qnet_module,
)
from .schedules import check_epsilon

__all__ = [
    "BatchedLowLevel",
    "CheckpointPolicyFactory",
    "Decision",
    "HELSAPolicy",
    "LearnedMetaController",
    "Models",
    "build_models",
    "decoding_logits",
    "load_helsa_policy",
    "masked_argmax",
    "q_values",
    "set_torch_threads",
]

N_ACTIONS = 5
# from this many agents `HELSAPolicy` keeps embeddings between steps (below, the bookkeeping costs more)
_KEEP_MIN_AGENTS = 64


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
    region_view: int = 5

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
    return Models(lower_actor(logits), logits, critic, qnet, region_view=int(env.region_view))


def masked_argmax(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Argmax over the last dim among the allowed entries (mask True); rows with none allowed give 0."""
    mask = mask.to(torch.bool)
    masked = values.masked_fill(~mask, -torch.inf)
    best = masked.argmax(-1)
    return torch.where(mask.any(-1), best, torch.zeros_like(best))


def _options_td(obs: dict[str, np.ndarray], rows: np.ndarray | None = None) -> TensorDict:
    """Stacked options observations (M, ...) -> a tensordict with group batch (M,) for the Q network."""
    pick = (lambda x: x) if rows is None else (lambda x: x[rows])
    tensors = {key: torch.as_tensor(np.ascontiguousarray(pick(obs[key]))) for key in UPPER_QNET_OBS}
    m = next(iter(tensors.values())).shape[0]
    return TensorDict({GROUP: TensorDict({"observation": TensorDict(tensors, [m])}, [m])}, [])


@torch.no_grad()
def q_values(
    qnet: TensorDictModule, obs: dict[str, np.ndarray], rows: np.ndarray | None = None
) -> torch.Tensor:
    """The upper level's Q (k, 5) for the options observations of `rows` (all agents by default)."""
    return qnet(_options_td(obs, rows)).get((GROUP, "action_value"))


@dataclass
class Decision:
    """Upper-level decisions the `LearnedMetaController` took in one call: at primitive step `t`,
    agents `agents` saw `obs` (their options triad and `action_mask`) and took `actions`."""

    t: int
    agents: np.ndarray
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    greedy: np.ndarray = field(repr=False)


class LearnedMetaController:
    """The learned upper level as the primitive env's ``meta_controller`` (``f(core, agents)``).

    For the agents the env passes (those entering a region outside their goal region), it builds the
    options-level observation from ``core`` with the builder ``OptionsCore.observe`` uses
    (`options_observation`: triad, ``action_mask``, ``came_from``), so the Q network sees what it sees
    in the options env, and takes ``argmax`` of the masked Q values, or with probability `epsilon` (the
    value of `helsa_torchrl.schedules.LinearEpsilon` the trainer sets) a uniformly random allowed
    direction, drawn from `rng` (a Generator or a seed); ``rng=None`` draws from the env's own seeded
    generator ``core.np_random`` (over a `BatchedCore`, each instance's own), as the built-in
    ``shortest_route`` does, so that seeding the env (per worker, per episode) seeds the exploration
    too. Picklable (it is built into env factories); in
    worker processes update it with `load_state_dict` / `set_epsilon` / `seed` (through TorchRL's
    dispatch, e.g. ``parallel_env.core.meta_controller.load_state_dict(sd)``).

    With ``record=True`` every call appends a `Decision` to `records` (call `clear_records`); the
    trainer itself learns from the options env, see `helsa_torchrl.train`.
    """

    def __init__(
        self,
        qnet: TensorDictModule,
        epsilon: float = 0.0,
        rng: np.random.Generator | int | None = None,
        view: int = 5,
        record: bool = False,
    ):
        self.qnet = qnet
        self.epsilon = check_epsilon("epsilon", epsilon)
        self.rng = rng if rng is None or isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.view = view
        self.record = record
        self.records: list[Decision] = []
        self._observers: dict[int, RegionObserver] = {}  # per instance of a batch (-1: a single core)

    def __call__(self, core: Any, agents: np.ndarray) -> np.ndarray:
        agents = np.asarray(agents, dtype=np.int64)
        obs = self.observe(core, agents)
        mask = obs["action_mask"].astype(bool)
        greedy = masked_argmax(q_values(self.qnet, obs), torch.from_numpy(mask)).numpy()
        actions = greedy.copy()
        for rows, rng in self._generators(core, agents):
            explore = rows[rng.random(rows.size) < self.epsilon]
            if explore.size:
                scores = np.where(mask[explore], rng.random((explore.size, mask.shape[1])), -1.0)
                actions[explore] = scores.argmax(axis=1)
        bad = ~mask[np.arange(agents.size), actions]
        if bad.any():  # no allowed direction at all (cannot happen on a connected map): the env's route
            from mapf_regions_env.routing import shortest_route

            batch = hasattr(core, "instance_core")
            actions[bad] = (
                core.next_route_step(agents[bad])[0] if batch else shortest_route(core, agents[bad])
            )
        if self.record:
            t = int(core.sim.t) if hasattr(core, "sim") else -1  # a batch has a clock per instance
            self.records.append(Decision(t, agents.copy(), obs, actions.copy(), greedy))
        return actions.astype(np.int64)

    def _generators(self, core: Any, agents: np.ndarray) -> list[tuple[np.ndarray, np.random.Generator]]:
        """(rows of `agents`, the generator they explore with): all rows with `rng`; else each
        instance's rows with that instance's own generator (one instance for a `MAPFCore`)."""
        rows = np.arange(agents.size)
        if self.rng is not None:
            return [(rows, self.rng)]
        if not hasattr(core, "instance_core"):
            return [(rows, core.np_random)]
        inst = agents // core.num_agents
        return [(rows[inst == i], core.cores[int(i)].np_random) for i in np.unique(inst)]

    def observe(self, core: Any, agents: np.ndarray) -> dict[str, np.ndarray]:
        """The options-level observation of `agents` (rows of `options_observation` of ``core``): a
        `MAPFCore` and its agents, or a `BatchedCore` and ascending global agents (the rows of each
        instance from its `instance_core`)."""
        if not hasattr(core, "instance_core"):
            return self._rows(core, -1, agents)
        m = core.num_agents
        inst = agents // m
        parts = [
            self._rows(core.instance_core(i), int(i), agents[inst == i] - i * m) for i in np.unique(inst)
        ]
        return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}

    def _rows(self, core: Any, key: int, agents: np.ndarray) -> dict[str, np.ndarray]:
        observer = self._observers.get(key)
        if observer is None or observer.regions is not core.regions:
            observer = self._observers[key] = RegionObserver(core.regions, self.view)
        full = options_observation(core, observer)
        return {name: value[agents] for name, value in full.items()}

    # -- updates (local, or in worker processes through TorchRL's batched-env dispatch) --
    def set_epsilon(self, epsilon: float) -> float:
        """Explore with probability `epsilon` (in [0, 1]) from the next decision on; returns it."""
        self.epsilon = check_epsilon("epsilon", epsilon)
        return self.epsilon

    def seed(self, seed: int) -> int:
        self.rng = np.random.default_rng(seed)
        return seed

    def load_state_dict(self, state_dict: dict[str, torch.Tensor]) -> bool:
        self.qnet.load_state_dict(state_dict)
        return True

    def clear_records(self) -> list[Decision]:
        records, self.records = self.records, []
        return records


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
        if meta_mode not in ("learned", "shortest_route", "goal"):
            raise ValueError(f"meta_mode must be 'learned', 'shortest_route' or 'goal', got {meta_mode!r}")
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
