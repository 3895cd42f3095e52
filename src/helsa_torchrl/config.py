"""Typed configuration of HELSA training and evaluation.

The dataclasses below are Hydra ConfigStore schemas: `conf/config.yaml` (shipped in the wheel as
`helsa_torchrl/conf`) starts from `base_config`, so an unknown key (`env.regon_size=3`) or a value of
the wrong type (`env.fov=eleven`) fails while composing. Ranges and cross-field rules are checked by
`validate(cfg)`, which the entry points call before any work; it raises one `ValueError` that names
every bad field and its value.

Units: a *frame* is one step of the primitive (lower-level) environment, all agents together, as in
TorchRL collectors. Upper-level counters (`algorithm.upper.*_steps`) count upper-level decisions.

`meta_controller` picks the upper level: `learned` (IQL, trained together with the lower level),
`shortest_route` (the env's built-in region-graph BFS route, nothing learned above the controller) or
`goal`, Table III's "w/o hierarchy": no upper level at all; the lower-level controller alone is
trained and evaluated with its **goal vertex as the subgoal everywhere**. `env_kwargs` builds that
environment by making the whole map one region (`region_size` = the map side), so the env's
heuristic channels and subgoal rewards point at the goal vertex; `env.region_size` is then ignored.

This module imports neither torch nor torchrl (config loading works in a torch-free install), and it
never imports `torchrl.trainers.algorithms.configs`, whose import registers its own `env`, `model`
and `loss` groups in Hydra's global ConfigStore.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, is_dataclass, make_dataclass
from pathlib import Path
from typing import Any, Optional, Union, get_args, get_origin, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from mapf_regions_env.config import EnvConfig, OptionsConfig
from mapf_regions_env.instances import TABLE_I

from .checkpoints import resolve_checkpoint
from .decision import DecisionRule
from .legacy import migrate_config

CONFIG_NAME = "config"
LOGGERS = ("csv", "tensorboard", "wandb")
OPTIMIZERS = ("rmsprop", "adam")
TARGET_UPDATES = ("soft", "hard")
CRITIC_LOSSES = ("l2", "smooth_l1", "l1")
ACTOR_LOSSES = ("sampled", "expected")
EXPERTS = ("pibt", "lacam", "greedy")
MARKING_EXPERTS = ("pibt", "lacam")  # teachers whose rows carry priority marks (PIBT's, or the policy's own)
DAGGER_DRIVERS = ("sampled", "eval")  # how the actor drives the DAgger rounds
COMM_MODES = ("none", "mean", "attention")  # Table III: COMA, COMA+Comm, COMA+Comm+Attention (HELSA)
COMM_MERGES = ("concat", "sum")
META_CONTROLLERS = ("learned", "shortest_route", "goal")  # "goal": no upper level (flat)
HIERARCHICAL = ("learned", "shortest_route")  # the upper levels above regions
COLLECTOR_BACKENDS = ("local", "multiprocess", "ray")  # where the lower level's collector runs
OPTIONS_ONLY_FIELDS = tuple(f.name for f in fields(OptionsConfig))
_DEVICE = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")


# ------------------------------------------------------------------------------------ field rules
# A rule takes a field's value and returns None (fine) or what the value must be; `checked` puts the
# rule beside the field's default (`among`: a rule on the value and its group, for what ties it to a
# sibling field), and `validate` applies every one.
Rule = Callable[[Any], Optional[str]]  # noqa: UP045 (a runtime type object)
GroupRule = Callable[[Any, Any], Optional[str]]  # noqa: UP045


def checked(default: Any, rule: Rule | None = None, among: GroupRule | None = None) -> Any:
    """A schema field with `default` that `validate` checks by `rule` and `among`."""
    return field(default=default, metadata={"rule": rule, "among": among})


def at_least(minimum: int) -> Rule:
    return lambda v: None if _is_int(v) and v >= minimum else f"must be an int >= {minimum}"


def positive(v: Any) -> str | None:
    return None if _is_number(v) and math.isfinite(v) and v > 0 else "must be > 0"


def non_negative(v: Any) -> str | None:
    return None if _is_number(v) and math.isfinite(v) and v >= 0 else "must be a finite number >= 0"


def within(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> Rule:
    text = f"must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"

    def rule(v: Any) -> str | None:
        ok = _is_number(v) and (lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)
        return None if ok else text

    return rule


def one_of(choices: Sequence[str]) -> Rule:
    return lambda v: None if v in choices else f"must be one of {list(choices)}"


def matches(pattern: re.Pattern, text: str) -> Rule:
    return lambda v: None if isinstance(v, str) and pattern.match(v) else text


def optional(rule: Rule) -> Rule:
    return lambda v: None if v is None else rule(v)


def _at_most(v: Any, group: Any, other: str) -> str | None:
    ok = not (_is_number(v) and _is_number(group[other])) or v <= group[other]
    return None if ok else f"must be <= {other} = {group[other]}"


def _at_least_field(v: Any, group: Any, other: str) -> str | None:
    ok = not (_is_number(v) and _is_number(group[other])) or v >= group[other]
    return None if ok else f"must be >= {other} = {group[other]}"


def _multiple_of(v: Any, group: Any, other: str) -> str | None:
    ok = not (_is_int(v) and _is_int(group[other]) and group[other] > 0) or v % group[other] == 0
    return None if ok else f"must be a multiple of {other} = {group[other]}"


def _divides(v: Any, group: Any, other: str) -> str | None:
    ok = not (_is_int(v) and _is_int(group[other]) and v > 0) or group[other] % v == 0
    return None if ok else f"must divide algorithm.upper.{other} = {group[other]}"


def _needs(v: Any, group: Any, other: str) -> str | None:
    return f"needs model.{other} = true" if v and not group[other] else None


def suite_name(v: Any) -> str | None:
    from mapf_regions_env.evaluate import SUITES

    return one_of(tuple(SUITES))(v)


def movingai_folder(v: Any) -> str | None:
    folder = Path(str(v))
    if not folder.is_dir():
        return "is not a folder"
    return None if any(folder.glob("*.scen")) else "holds no MovingAI .scen files"


# --------------------------------------------------------------------------------------------- schemas
def _schema_type(hint: Any) -> Any:
    """OmegaConf takes Optional but no other Union: `int | tuple[int, int] | None` -> Optional[int]
    (the schema holds square sizes)."""
    if get_origin(hint) not in (Union, types.UnionType):
        return hint
    args = get_args(hint)
    base = next(a for a in args if a is not type(None) and get_origin(a) is None)
    return Optional[base] if type(None) in args else base  # noqa: UP045 (a runtime type object)


def _derive_schema(name: str, doc: str, *sources: type) -> type:
    """A ConfigStore dataclass with the fields, types (mapped by `_schema_type`) and defaults of
    `sources`, so the env's own config dataclasses stay the one source of the env defaults."""
    specs = []
    for source in sources:
        hints = get_type_hints(source)
        specs += [(f.name, _schema_type(hints[f.name]), field(default=f.default)) for f in fields(source)]
    schema = make_dataclass(name, specs)
    schema.__module__, schema.__doc__ = __name__, doc
    return schema


# `mapf_regions_env.EnvConfig` plus `OptionsConfig` (the options level's): the env's fields, types and
# defaults (None = Table I's value for the map); conf/env/default.yaml holds the paper's values.
EnvSchema = _derive_schema(
    "EnvSchema",
    "The env options (`mapf_regions_env.EnvConfig` + `OptionsConfig`, docs/env.md), square maps.",
    EnvConfig,
    OptionsConfig,
)


DecisionSchema = _derive_schema(
    "DecisionSchema", "The decision rule (`helsa_torchrl.decision.DecisionRule`).", DecisionRule
)


@dataclass
class LowerLevelSchema:
    """COMA for the lower-level controller. Paper: actor and critic with RMSProp, lr 1e-3, alpha 0.99.

    target_update: "soft" (Polyak, `tau` per update) or "hard" (copy every `target_update_interval`
    critic updates; note TorchRL's `HardUpdate(value_network_update_interval=N)` copies every N + 1).
    frames_per_batch: frames collected per training iteration; `minibatch_size` (frames) slices it
    `num_epochs` times.
    """

    # paper: RMSProp for actor and critic (rmsprop | adam)
    optimizer: str = checked("rmsprop", one_of(OPTIMIZERS))
    lr: float = checked(1e-3, positive)  # paper
    critic_lr: float = checked(1e-3, positive)  # paper
    rmsprop_alpha: float = checked(0.99, within(0, 1, hi_open=True))  # paper ("decay rate")
    rmsprop_eps: float = checked(1e-5, positive)  # not in the paper
    gamma: float = checked(0.99, within(0, 1, lo_open=True))  # not in the paper for the lower level
    td_lambda: float = checked(0.8, within(0, 1))  # not in the paper
    entropy_coef: float = checked(0.01, non_negative)  # not in the paper
    # COMA's -A log pi(a); "expected": all-action estimator (not in the paper)
    actor_loss: str = checked("sampled", one_of(ACTOR_LOSSES))
    critic_loss: str = checked("l2", one_of(CRITIC_LOSSES))  # l2 | smooth_l1 | l1
    # hard: a copy every target_update_interval critic updates; soft: Polyak
    target_update: str = checked("hard", one_of(TARGET_UPDATES))
    tau: float = checked(0.005, within(0, 1, lo_open=True))
    target_update_interval: int = checked(200, at_least(1))
    frames_per_batch: int = checked(1024, at_least(1))  # 4 episodes of 256 steps
    minibatch_size: int = checked(1024, at_least(1), lambda v, g: _at_most(v, g, "frames_per_batch"))
    num_epochs: int = checked(1, at_least(1))
    max_grad_norm: float = checked(10.0, positive)
    # frames during which only the critic learns (not in the paper)
    critic_warmup_frames: int = checked(0, at_least(0))


@dataclass
class UpperLevelSchema:
    """Independent Q-learning (dueling, optionally double) for the meta controller, prioritized replay.

    Paper: batch 32, gamma 0.99, 2-step TD. Steps here are upper-level decisions (one per agent and
    option). `target_update_interval` counts gradient updates. Each training iteration plays
    `episodes_per_iteration` options-env episodes (`num_envs` at a time: one `BatchedOptionsEnv`, the
    actor below driving their agents in one batch) and, as Algorithm 1, takes one gradient step per
    stored decision once `learning_starts` decisions are in the buffer. `margin_coef` > 0 adds DQfD's
    large-margin term towards the shortest region route's choices (`IQLLoss`), a warm start that
    every decision is labelled for (the route is known at every state, as PIBT is for the lower level).
    """

    optimizer: str = checked("adam", one_of(OPTIMIZERS))  # not in the paper
    lr: float = checked(5e-4, positive)  # not in the paper
    rmsprop_alpha: float = checked(0.99, within(0, 1, hi_open=True))
    batch_size: int = checked(32, at_least(1))  # paper
    n_steps: int = checked(2, at_least(1))  # paper: 2-step TD (Eq. 4)
    gamma: float = checked(0.99, within(0, 1, lo_open=True))  # paper
    buffer_size: int = checked(100_000, at_least(1), lambda v, g: _at_least_field(v, g, "batch_size"))
    learning_starts: int = checked(1_000, at_least(0))
    per_alpha: float = checked(0.6, non_negative)
    per_beta: float = checked(0.4, within(0, 1))
    eps_start: float = checked(1.0, within(0, 1))
    eps_end: float = checked(0.05, within(0, 1), lambda v, g: _at_most(v, g, "eps_start"))
    eps_anneal_steps: int = checked(50_000, at_least(0))  # upper-level decisions
    target_update_interval: int = checked(200, at_least(1))
    double_dqn: bool = True
    max_grad_norm: float = checked(10.0, positive)
    # options-env episodes per training iteration (not in the paper)
    episodes_per_iteration: int = checked(1, at_least(1))
    # options-env instances played at once (one BatchedOptionsEnv); divides the above
    num_envs: int = checked(1, at_least(1), lambda v, g: _divides(v, g, "episodes_per_iteration"))
    # options-env episodes of an upper-only run (`lower_checkpoint`); 0: time cap
    total_episodes: int = checked(0, at_least(0))
    # >0: DQfD's large-margin term towards the shortest route (not in the paper)
    margin_coef: float = checked(0.0, non_negative)
    margin: float = checked(0.8, non_negative)  # that term's margin
    # margin_coef falls linearly to 0 over this many decisions (0: kept)
    margin_decay_decisions: int = checked(0, at_least(0))


@dataclass
class MixItemSchema:
    """One family of the imitation mix: `family` (a key of `mapf_regions_env.instances.FAMILIES`),
    `map_size` (a square side; None: the family's own size) and `num_agents` (required)."""

    family: str = "random"
    map_size: int | None = None
    num_agents: int | None = None  # required: validate rejects null


@dataclass
class ImitationSchema:
    """Imitation warm start of the lower level and the COMA fine-tuning that follows (not in the paper).

    `episodes` > 0 turns the phase on: that many episodes of the primitive env driven by the teacher,
    `expert` (the name checkpoints store): `pibt`, `lacam` (a LaCAM plan from the start state, and
    under DAgger a fresh plan from every state off the plan, each within `teacher_time_limit` seconds;
    states it finds no plan for are left out of BC and end their episode) or the `greedy` baseline,
    fill a replay buffer; the actor learns them by behaviour cloning (Adam, `lr`, `epochs` passes of
    `batch_size`-frame minibatches made of `slice_len`-step slices) while the COMA critic learns
    TD(lambda) targets on the same slices (every `critic_every`-th minibatch).
    `dagger_rounds` rounds then let the actor (sampling) drive `dagger_episodes` episodes each, the
    expert labelling every state it visits, followed by `dagger_epochs` more passes over the buffer;
    `dagger_driver` = `eval` samples the driver's moves with the run's evaluation rule
    (``decision.temperature``, ``decision.occupied_penalty``), so DAgger labels the states the
    evaluated policy visits, `sampled` from the plain logits. `dead_end_swaps` = k > 0 plants k agent
    pairs that must swap out of a dead-end corridor into every imitation episode's map (its last 2k agents;
    `mapf_regions_env.instances.plant_dead_end_swaps`), a situation random maps seldom produce.
    `mix` (items `{family, map_size, num_agents}`, `MixItemSchema`): imitation episode k draws its
    map from the k-th item, round robin (`family_instance`), under the run's other env options;
    empty: the env's own Table I-recipe maps. Rows of each agent count get their own replay buffer.
    Fine-tuning (the COMA loop): the actor's lr ramps from 0 over `actor_lr_ramp_frames` after
    `algorithm.lower.critic_warmup_frames`, and `kl_coef * KL(warm start || actor)` decays linearly
    to 0 over `kl_decay_frames` (0: no KL term).
    """

    episodes: int = checked(0, at_least(0))  # expert episodes; 0 = no imitation phase
    expert: str = checked("pibt", one_of(EXPERTS))  # the teacher: pibt | lacam | greedy
    teacher_time_limit: float = checked(5.0, positive)  # seconds per LaCAM plan (expert = lacam)
    epochs: float = checked(2.0, non_negative)
    # frames (all agents of one step) per minibatch, slices of slice_len steps
    batch_size: int = checked(256, at_least(1), lambda v, g: _multiple_of(v, g, "slice_len"))
    slice_len: int = checked(16, at_least(1))  # consecutive steps per slice (the critic's TD(lambda) horizon)
    lr: float = checked(1e-3, positive)
    critic: bool = True  # pretrain the COMA critic on the same slices
    # a critic update on every k-th minibatch (the critic costs ~2x BC)
    critic_every: int = checked(1, at_least(1))
    buffer_size: int = checked(100_000, at_least(1))  # frames, per agent count (one buffer each)
    dagger_rounds: int = checked(0, at_least(0))
    dagger_episodes: int = checked(50, at_least(1))
    dagger_epochs: float = checked(1.0, non_negative)
    # sampled | eval: the driver's moves with the evaluation rule
    dagger_driver: str = checked("sampled", one_of(DAGGER_DRIVERS))
    # pairs per imitation episode planted as dead-end swaps (plant_dead_end_swaps)
    dead_end_swaps: int = checked(0, at_least(0))
    mix: list[MixItemSchema] = field(default_factory=list)  # family items, round robin; empty: the env's maps
    kl_coef: float = checked(0.0, non_negative)
    kl_decay_frames: int = checked(0, at_least(0))
    actor_lr_ramp_frames: int = checked(0, at_least(0))


@dataclass
class AlgorithmSchema:
    name: str = "helsa"
    lower: LowerLevelSchema = field(default_factory=LowerLevelSchema)
    upper: UpperLevelSchema = field(default_factory=UpperLevelSchema)
    imitation: ImitationSchema = field(default_factory=ImitationSchema)


@dataclass
class ModelSchema:
    """Network sizes. The paper gives no channel counts; the defaults fit a 2-core CPU
    (16 channels x 2 blocks = 1.4 MMAC per agent).

    comm is Table III's lower level: ``none`` (COMA), ``mean`` (COMA+Comm: the neighbours' mean
    message) or ``attention`` (COMA+Comm+Attention, HELSA's two-stage attention). comm_radius: Chebyshev
    radius of the neighbourhood (None = fov // 2, the field of view); max_neighbors caps K.
    """

    encoder_channels: int = checked(16, at_least(1))
    encoder_blocks: int = checked(2, at_least(0))
    encoder_hidden: int = checked(128, at_least(1))
    comm: str = checked("attention", one_of(COMM_MODES))
    comm_radius: int | None = checked(None, optional(at_least(1)))
    max_neighbors: int = checked(8, at_least(1))
    gumbel_tau: float = checked(1.0, positive)
    comm_merge: str = checked("concat", one_of(COMM_MERGES))
    own_cell_skip: bool = False  # actor and critic: a skip from the agent's own cell (not in the paper)
    # the agents channel marks each neighbour 1 (lower PIBT priority) or 2 (higher; not in the paper)
    priority_marks: bool = False
    # with priority_marks: a higher-priority neighbour is drawn at the cell it intends (not in the paper)
    intent_marks: bool = checked(False, among=lambda v, g: _needs(v, g, "priority_marks"))
    critic_hidden: int = checked(128, at_least(1))
    upper_encoder_channels: int = checked(16, at_least(1))
    upper_encoder_blocks: int = checked(1, at_least(0))
    upper_encoder_hidden: int = checked(128, at_least(1))
    dueling_hidden: int = checked(128, at_least(1))


@dataclass
class CollectorSchema:
    """Where the lower level's TorchRL collector runs (`helsa_torchrl.collection`)."""

    # local (this process) | multiprocess (MultiSyncCollector) | ray (RayCollector)
    backend: str = checked("local", one_of(COLLECTOR_BACKENDS))
    ray_address: str | None = None  # backend=ray: null starts a local Ray instance; "auto" or host:port
    # the local Ray instance's CPUs (null: all); ignored with an address
    ray_num_cpus: int | None = checked(None, optional(at_least(1)))


@dataclass
class TrainConfig:
    """The root. `experiment/*.yaml` files only set these fields (they are `# @package _global_`)."""

    name: str = "default"  # names the run folder: runs/<name>/<time>
    seed: int = 0
    total_frames: int = checked(1_000_000, at_least(0))
    # the upper level: "learned" (IQL), "shortest_route" or "goal" (Table III "w/o hierarchy", flat)
    meta_controller: str = checked("learned", one_of(META_CONTROLLERS))
    num_workers: int = checked(0, at_least(0))  # collection processes; 0 collects in the training process
    # instances per collector env: > 1 steps them as one BatchedMAPFEnv
    num_envs: int = checked(1, at_least(1))
    # auto | cpu | cuda | cuda:N | mps
    device: str = checked("auto", matches(_DEVICE, "must be auto, cpu, cuda, cuda:N or mps"))
    logger: str = checked("csv", one_of(LOGGERS))  # csv | tensorboard | wandb
    log_interval: int = checked(1_000, at_least(1))  # frames
    checkpoint_interval: int = checked(50_000, at_least(0))  # frames; 0 = only at the end
    # wall-clock cap on training (then checkpoint, evaluate)
    max_train_time_s: float | None = checked(None, optional(positive))
    resume: str | None = None  # a checkpoint file to continue training from
    lower_checkpoint: str | None = None  # a trained controller, frozen: only the upper level trains
    checkpoint: str | None = None  # the checkpoint file `helsa_torchrl.evaluate` loads
    eval_after_train: bool = False
    eval_cases: int = checked(100, at_least(1))  # cases per scale (the paper: 100)
    eval_scales: list[int] = field(default_factory=lambda: [40, 80, 160, 240, 320, 400])
    eval_seed: int = 1_000_000  # case k of a scale uses eval_seed + k, away from training seeds
    eval_workers: int = checked(1, at_least(1))  # evaluation processes (mapf_regions_env.evaluate workers)
    decision: DecisionSchema = field(default_factory=DecisionSchema)  # how the learned policy decides
    # helsa_torchrl.evaluate: a harness benchmark suite (`dense`), not Table I
    suite: str | None = checked(None, optional(suite_name))
    # helsa_torchrl.evaluate: a MovingAI .map/.scen folder, not Table I
    instances: str | None = checked(None, optional(movingai_folder))
    # the first k agents of each .scen (None: all of them)
    instances_agents: int | None = checked(None, optional(at_least(1)))
    out_dir: str | None = None  # None = Hydra's run folder (see `resolve_out_dir`)
    collector: CollectorSchema = field(default_factory=CollectorSchema)
    env: EnvSchema = field(default_factory=EnvSchema)
    algorithm: AlgorithmSchema = field(default_factory=AlgorithmSchema)
    model: ModelSchema = field(default_factory=ModelSchema)


def register_configs(cs: ConfigStore | None = None) -> None:
    """Store the schemas (idempotent): `base_config` at the root, `base_<group>` in each group."""
    cs = cs or ConfigStore.instance()
    cs.store(name="base_config", node=TrainConfig)
    cs.store(group="env", name="base_env", node=EnvSchema)
    cs.store(group="algorithm", name="base_algorithm", node=AlgorithmSchema)
    cs.store(group="model", name="base_model", node=ModelSchema)


register_configs()


# ----------------------------------------------------------------------------------------- loading
def conf_dir() -> Path:
    """The config tree: `helsa_torchrl/conf` inside an installed wheel, else `<repo>/conf` (editable
    install or a source checkout with `src/` on the path)."""
    here = Path(__file__).resolve().parent
    candidates = (here / "conf", here.parents[1] / "conf")
    for path in candidates:
        if (path / f"{CONFIG_NAME}.yaml").is_file():
            return path
    raise FileNotFoundError(
        f"no {CONFIG_NAME}.yaml in {' or '.join(str(p) for p in candidates)}: the HELSA config tree is "
        "missing (a wheel built without conf/ mapped to helsa_torchrl/conf?)"
    )


def load_config(
    overrides: Sequence[str] | None = None,
    config_name: str = CONFIG_NAME,
    config_dir: str | Path | None = None,
) -> DictConfig:
    """Compose the packaged config (or `config_dir`'s) with Hydra's compose API, e.g.
    `load_config(["+experiment=smoke", "env.fov=9"])`.

    Composition errors (unknown key, wrong type, unknown experiment, a bad YAML file) raise `ValueError`
    with Hydra's message and its cause (which names the key, the value and the schema). Ranges are not
    checked here: call `validate`. Works inside a running `@hydra.main` app too (its global Hydra state
    is set aside and restored).
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.singleton import Singleton
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    if isinstance(overrides, str):
        raise TypeError("overrides must be a list of strings, e.g. ['+experiment=smoke']")
    register_configs()
    directory = Path(config_dir).resolve() if config_dir is not None else conf_dir()
    running = Singleton._instances.pop(GlobalHydra, None)  # an app's Hydra (compose needs a fresh one)
    try:
        with initialize_config_dir(config_dir=str(directory), version_base="1.3", job_name="helsa"):
            return compose(config_name=config_name, overrides=list(overrides or []))
    except (HydraException, OmegaConfBaseException) as err:
        causes, cause = [], err.__cause__
        while cause is not None and len(causes) < 3:
            causes.append(str(cause))
            cause = cause.__cause__
        message = "\n".join([f"cannot compose the HELSA config ({directory}): {err}", *causes])
        raise ValueError(message) from err
    finally:
        if running is not None:
            Singleton._instances[GlobalHydra] = running


def config_to_dict(cfg: DictConfig | TrainConfig) -> dict[str, Any]:
    """A plain, resolved dict (for checkpoints and logs)."""
    node = cfg if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]


def config_from_dict(data: dict[str, Any] | DictConfig) -> DictConfig:
    """The inverse of `config_to_dict`, type-checked against `TrainConfig` (unknown keys raise); an
    older file's decision-rule keys move into ``decision`` (`legacy.migrate_config`)."""
    if isinstance(data, DictConfig):
        data = OmegaConf.to_container(data, resolve=True)  # type: ignore[assignment]
    return OmegaConf.merge(OmegaConf.structured(TrainConfig), migrate_config(data))  # type: ignore[return-value]


# -------------------------------------------------------------------------------------- validation
def validate(cfg: DictConfig | TrainConfig) -> None:
    """Raise `ValueError` listing every bad field as `path = value (rule)`; return None if all are fine.

    One pass: each field's own rules (`checked`, beside its default), the env's and the decision
    rule's own checks (`EnvConfig.resolve`, `OptionsConfig.check`, `DecisionRule`), then the rules
    that tie groups together.
    """
    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg) if is_dataclass(cfg) else OmegaConf.create(cfg)
    env, up, imi, m = cfg.env, cfg.algorithm.upper, cfg.algorithm.imitation, cfg.model
    errors = [f"{key} (unknown key)" for key in _unknown_keys(cfg, TrainConfig)]
    errors += _field_errors(cfg, TrainConfig)
    env_fields = _env_config_fields(env)
    env_errors = _errors("env", lambda: EnvConfig(**env_fields).resolve(None), env_fields)
    env_errors += _errors("env", lambda: OptionsConfig(**{k: env[k] for k in OPTIONS_ONLY_FIELDS}).check())
    errors += env_errors + _errors("decision", lambda: DecisionRule.of(cfg.decision))
    for i, scale in enumerate([] if env_errors else cfg.eval_scales):  # the scale-dependent env rules
        scaled = dict(env_fields, map_size=scale, num_agents=None, max_episode_steps=None)
        errors += _errors(f"eval_scales[{i}]", lambda f=scaled: EnvConfig(**f).resolve(None), scaled)
    for i, item in enumerate(imi.mix):
        errors += _mix_item_errors(item, f"algorithm.imitation.mix[{i}]", imi.dead_end_swaps)

    def bad(path: str, value: Any, rule: str) -> None:
        errors.append(f"{path} = {value!r} ({rule})")

    upper_only = cfg.lower_checkpoint is not None
    if cfg.total_frames == 0 and not (_is_int(imi.episodes) and imi.episodes > 0 or upper_only):
        bad(
            "total_frames",
            0,
            "nothing would train: needs algorithm.imitation.episodes > 0 or lower_checkpoint=PATH",
        )
    several = _is_int(cfg.num_envs) and _is_int(cfg.num_workers) and cfg.num_envs > 1 < cfg.num_workers
    if cfg.collector.backend == "local" and several:
        bad("num_workers", cfg.num_workers, "with num_envs > 1 use collector.backend=multiprocess or ray")
    for key in ("resume", "checkpoint", "lower_checkpoint"):  # a path, or a shipped checkpoint's name
        if cfg[key] is not None and not resolve_checkpoint(str(cfg[key]), key).is_file():
            bad(key, cfg[key], "no such checkpoint file")
    if upper_only:  # a frozen trained controller under the learned upper level
        if cfg.meta_controller != "learned":
            rule = "needs meta_controller=learned (only the upper level trains)"
            bad("lower_checkpoint", cfg.lower_checkpoint, rule)
        if cfg.total_frames != 0:
            bad("total_frames", cfg.total_frames, "must be 0 with lower_checkpoint (a frozen controller)")
        if imi.episodes != 0:
            bad("algorithm.imitation.episodes", imi.episodes, "must be 0 with lower_checkpoint")
        if up.total_episodes == 0 and cfg.max_train_time_s is None:
            bad("algorithm.upper.total_episodes", 0, "0 needs max_train_time_s with lower_checkpoint")
    if cfg.suite is not None and cfg.instances is not None:
        bad("suite", cfg.suite, "goes without instances (each replaces Table I)")
    if cfg.eval_after_train and not (cfg.eval_scales and set(cfg.eval_scales) <= set(TABLE_I)):
        rule = (
            f"must be Table I scales with eval_after_train, e.g. eval_scales=[{','.join(map(str, TABLE_I))}]"
        )
        bad("eval_scales", list(cfg.eval_scales), rule)
    regions = cfg.meta_controller != "goal" and _is_int(env.region_size) and _is_int(env.map_size)
    if regions and env.region_size >= env.map_size:
        rule = f"must be < env.map_size = {env.map_size} under an upper level (meta_controller=goal: flat)"
        bad("env.region_size", env.region_size, rule)
    if _is_int(imi.dead_end_swaps) and _is_int(env.num_agents) and 2 * imi.dead_end_swaps > env.num_agents:
        rule = f"needs 2 agents a pair, env.num_agents = {env.num_agents}"
        bad("algorithm.imitation.dead_end_swaps", imi.dead_end_swaps, rule)
    if m.priority_marks and cfg.total_frames > 0:  # PIBT's priorities or the policy's own: imitation only
        bad("model.priority_marks", m.priority_marks, "needs total_frames = 0 (imitation only)")
    if m.priority_marks and imi.episodes > 0 and imi.expert not in MARKING_EXPERTS:
        bad("model.priority_marks", True, f"needs algorithm.imitation.expert in {list(MARKING_EXPERTS)}")
    if errors:
        raise ValueError("invalid HELSA config:\n  " + "\n  ".join(errors))


def _field_errors(node: DictConfig, schema: type, prefix: str = "") -> list[str]:
    """`path = value (rule)` for every field of `schema` in `node` whose own rule (`checked`) fails."""
    hints, out = get_type_hints(schema), []
    for f in fields(schema):
        if f.name not in node:
            continue
        value, rule, among = node[f.name], f.metadata.get("rule"), f.metadata.get("among")
        why = rule(value) if rule is not None else None
        if not why and among is not None:
            why = among(value, node)
        if why:
            out.append(f"{prefix}{f.name} = {value!r} ({why})")
        if is_dataclass(hints[f.name]) and isinstance(value, DictConfig):
            out += _field_errors(value, hints[f.name], f"{prefix}{f.name}.")
    return out


def _errors(prefix: str, check: Callable[[], Any], names: Any = ()) -> list[str]:
    """What `check()` raises, as one entry under `prefix` (``prefix.field ...`` when its message starts
    with a field of `names`)."""
    try:
        check()
    except ValueError as err:
        message = str(err)
        return [
            f"{prefix}.{message}"
            if message.split(" ", 1)[0] in names or not names
            else f"{prefix}: {message}"
        ]
    return []


def _mix_item_errors(item: Any, path: str, dead_end_swaps: Any) -> list[str]:
    """What is wrong with one `algorithm.imitation.mix` item, as `path.key = value (rule)` entries; a
    valid-looking item is drawn once, so that a map too small for its agents fails here."""
    from mapf_regions_env.instances import FAMILIES, family_instance

    if not isinstance(item, (dict, DictConfig)):
        return [f"{path} = {item!r} (must be a mapping {{family, map_size, num_agents}})"]
    keys = {f.name for f in fields(MixItemSchema)}
    errors = [f"{path}.{key} (unknown key; an item has {sorted(keys)})" for key in item if key not in keys]
    family, size, agents = item.get("family"), item.get("map_size"), item.get("num_agents")
    if family not in FAMILIES:
        errors.append(f"{path}.family = {family!r} (must be one of {list(FAMILIES)})")
    if size is not None and not (_is_int(size) and size >= 1):
        errors.append(f"{path}.map_size = {size!r} (must be null or an int >= 1)")
    if not (_is_int(agents) and agents >= 1):
        errors.append(f"{path}.num_agents = {agents!r} (must be an int >= 1)")
    elif _is_int(dead_end_swaps) and 2 * dead_end_swaps > agents:
        rule = f"needs 2 agents a pair, {path}.num_agents = {agents}"
        errors.append(f"algorithm.imitation.dead_end_swaps = {dead_end_swaps!r} ({rule})")
    if not errors:
        try:
            family_instance(family, size, agents, seed=0)
        except ValueError as err:
            errors.append(f"{path} = {dict(item)!r} ({err})")
    return errors


def _unknown_keys(node: DictConfig, schema: type, prefix: str = "") -> list[str]:
    """Keys the schema does not define (Hydra's `+key=value` adds them even to a structured config)."""
    hints = get_type_hints(schema)
    out = []
    for key in node.keys():
        if key == "hydra" and not prefix:
            continue
        if key not in hints:
            out.append(f"{prefix}{key}")
        elif is_dataclass(hints[key]) and isinstance(node[key], DictConfig):
            out += _unknown_keys(node[key], hints[key], f"{prefix}{key}.")
    return out


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _env_config_fields(env: DictConfig) -> dict[str, Any]:
    """The `mapf_regions_env.EnvConfig` keyword arguments held in the `env` group."""
    return {f.name: env[f.name] for f in fields(EnvConfig)}


# ------------------------------------------------------------------------------------------ helpers
def env_kwargs(cfg: DictConfig, level: str = "primitive", map_size: int | None = None) -> dict[str, Any]:
    """Keyword arguments for `mapf_regions_env.parallel_env(level=level, **kwargs)` (or gymnasium.make).

    `map_size` given (an evaluation scale): Table I's agent count and episode limit for that side.
    ``meta_controller=goal``: the whole map is one region, so every subgoal is the goal vertex.
    """
    if level not in ("primitive", "options"):
        raise ValueError(f"level must be 'primitive' or 'options', got {level!r}")
    kwargs = _env_config_fields(cfg.env)
    if map_size is not None:
        kwargs.update(map_size=int(map_size), num_agents=None, max_episode_steps=None)
    if cfg.meta_controller == "goal":
        kwargs["region_size"] = max(EnvConfig(**kwargs).resolve(None).map_size)
    if level == "options":
        kwargs.update({key: cfg.env[key] for key in OPTIONS_ONLY_FIELDS})
    return kwargs


def check_meta_controller(
    value: Any, choices: Sequence[str] = META_CONTROLLERS, key: str = "meta_controller"
) -> str:
    """`value` if it is one of `choices`, else a ValueError naming `key` and the choices."""
    problem = one_of(choices)(value)
    if problem:
        raise ValueError(f"{key} {problem}, got {value!r}")
    return str(value)


def resolve_device(device: str) -> str:
    """`auto` -> `cuda` when torch sees a GPU, else `cpu`; other names pass through (imports torch)."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_out_dir(cfg: DictConfig) -> Path:
    """Where a run writes: `cfg.out_dir`, else Hydra's run folder (`HydraConfig.get().runtime.output_dir`,
    since `version_base="1.3"` leaves the working directory alone), else `runs/<name>/<time>` outside a
    Hydra app (e.g. after `load_config`)."""
    if cfg.out_dir:
        return Path(cfg.out_dir)
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    return Path("runs") / str(cfg.name) / _dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
