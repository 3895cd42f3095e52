"""Typed configuration of HELSA training and evaluation.

The dataclasses below are Hydra ConfigStore schemas: `conf/config.yaml` (shipped in the wheel as
`helsa_torchrl/conf`) starts from `base_config`, so an unknown key (`env.regon_size=3`) or a value of
the wrong type (`env.fov=eleven`) fails while composing. Ranges and cross-field rules are checked by
`validate(cfg)`, which the entry points call before any work; it raises one `ValueError` that names
every bad field and its value.

Units: a *frame* is one step of the primitive (lower-level) environment, all agents together, as in
TorchRL collectors. Upper-level counters (`algorithm.upper.*_steps`) count upper-level decisions.

`hierarchy: false` is Table III's "w/o hierarchy": no upper level at all; the lower-level controller
alone is trained and evaluated with its **goal vertex as the subgoal everywhere**. `env_kwargs` builds
that environment by making the whole map one region (`region_size` = the map side), so the env's
heuristic channels and subgoal rewards point at the goal vertex; `env.region_size` is then ignored.
With `hierarchy: true`, `meta_controller` picks the upper level: `learned` (IQL, trained together with
the lower level) or `shortest_route` (the env's built-in region-graph BFS route, nothing learned
above the controller).

This module imports neither torch nor torchrl (config loading works in a torch-free install), and it
never imports `torchrl.trainers.algorithms.configs`, whose import registers its own `env`, `model`
and `loss` groups in Hydra's global ConfigStore.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
import types
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, is_dataclass, make_dataclass
from pathlib import Path
from typing import Any, Optional, Union, get_args, get_origin, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from mapf_regions_env.config import INVALID_SUBGOAL, EnvConfig, OptionsConfig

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
COMM_MERGES = ("concat", "sum")
META_CONTROLLERS = ("learned", "shortest_route")
COLLECTOR_BACKENDS = ("local", "multiprocess", "ray")  # where the lower level's collector runs
OPTIONS_ONLY_FIELDS = tuple(f.name for f in fields(OptionsConfig))
_DEVICE = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")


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

    optimizer: str = "rmsprop"  # paper: RMSProp for actor and critic (rmsprop | adam)
    lr: float = 1e-3  # paper
    critic_lr: float = 1e-3  # paper
    rmsprop_alpha: float = 0.99  # paper ("decay rate")
    rmsprop_eps: float = 1e-5  # not in the paper
    gamma: float = 0.99  # not in the paper for the lower level
    td_lambda: float = 0.8  # not in the paper
    entropy_coef: float = 0.01  # not in the paper
    actor_loss: str = "sampled"  # COMA's -A log pi(a); "expected": all-action estimator (not in the paper)
    critic_loss: str = "l2"  # l2 | smooth_l1 | l1
    target_update: str = "hard"  # hard: a copy every target_update_interval critic updates; soft: Polyak
    tau: float = 0.005
    target_update_interval: int = 200
    frames_per_batch: int = 1024  # 4 episodes of 256 steps
    minibatch_size: int = 1024
    num_epochs: int = 1
    max_grad_norm: float = 10.0
    critic_warmup_frames: int = 0  # frames during which only the critic learns (not in the paper)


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

    optimizer: str = "adam"  # not in the paper
    lr: float = 5e-4  # not in the paper
    rmsprop_alpha: float = 0.99
    batch_size: int = 32  # paper
    n_steps: int = 2  # paper: 2-step TD (Eq. 4)
    gamma: float = 0.99  # paper
    buffer_size: int = 100_000
    learning_starts: int = 1_000
    per_alpha: float = 0.6
    per_beta: float = 0.4
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_anneal_steps: int = 50_000  # upper-level decisions
    target_update_interval: int = 200
    double_dqn: bool = True
    max_grad_norm: float = 10.0
    episodes_per_iteration: int = 1  # options-env episodes per training iteration (not in the paper)
    num_envs: int = 1  # options-env instances played at once (one BatchedOptionsEnv); divides the above
    total_episodes: int = 0  # options-env episodes of an upper-only run (`lower_checkpoint`); 0: time cap
    margin_coef: float = 0.0  # >0: DQfD's large-margin term towards the shortest route (not in the paper)
    margin: float = 0.8  # that term's margin
    margin_decay_decisions: int = 0  # margin_coef falls linearly to 0 over this many decisions (0: kept)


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

    episodes: int = 0  # expert episodes; 0 = no imitation phase
    expert: str = "pibt"  # the teacher: pibt | lacam | greedy
    teacher_time_limit: float = 5.0  # seconds per LaCAM plan (expert = lacam)
    epochs: float = 2.0
    batch_size: int = 256  # frames (all agents of one step) per minibatch
    slice_len: int = 16  # consecutive steps per slice (the critic's TD(lambda) horizon)
    lr: float = 1e-3
    critic: bool = True  # pretrain the COMA critic on the same slices
    critic_every: int = 1  # a critic update on every k-th minibatch (the critic costs ~2x BC)
    buffer_size: int = 100_000  # frames, per agent count (one buffer each)
    dagger_rounds: int = 0
    dagger_episodes: int = 50
    dagger_epochs: float = 1.0
    dagger_driver: str = "sampled"  # sampled | eval: the driver's moves with the evaluation rule
    dead_end_swaps: int = 0  # pairs per imitation episode planted as dead-end swaps (plant_dead_end_swaps)
    mix: list[MixItemSchema] = field(default_factory=list)  # family items, round robin; empty: the env's maps
    kl_coef: float = 0.0
    kl_decay_frames: int = 0
    actor_lr_ramp_frames: int = 0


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

    comm / attention are Table III's ablations: COMA (both off), COMA+Comm (comm), COMA+Comm+Attention
    (both; HELSA). attention needs comm. comm_radius: Chebyshev radius of the neighbourhood (None =
    fov // 2, the field of view); max_neighbors caps K.
    """

    encoder_channels: int = 16
    encoder_blocks: int = 2
    encoder_hidden: int = 128
    comm: bool = True
    attention: bool = True
    comm_radius: int | None = None
    max_neighbors: int = 8
    gumbel_tau: float = 1.0
    comm_merge: str = "concat"
    own_cell_skip: bool = False  # actor and critic: a skip from the agent's own cell (not in the paper)
    # the agents channel marks each neighbour 1 (lower PIBT priority) or 2 (higher; not in the paper)
    priority_marks: bool = False
    # with priority_marks: a higher-priority neighbour is drawn at the cell it intends (not in the paper)
    intent_marks: bool = False
    critic_hidden: int = 128
    upper_encoder_channels: int = 16
    upper_encoder_blocks: int = 1
    upper_encoder_hidden: int = 128
    dueling_hidden: int = 128


@dataclass
class CollectorSchema:
    """Where the lower level's TorchRL collector runs (`helsa_torchrl.collection`)."""

    backend: str = "local"  # local (this process) | multiprocess (MultiSyncCollector) | ray (RayCollector)
    ray_address: str | None = None  # backend=ray: null starts a local Ray instance; "auto" or host:port
    ray_num_cpus: int | None = None  # the local Ray instance's CPUs (null: all); ignored with an address


@dataclass
class TrainConfig:
    """The root. `experiment/*.yaml` files only set these fields (they are `# @package _global_`)."""

    name: str = "default"  # names the run folder: runs/<name>/<time>
    seed: int = 0
    total_frames: int = 1_000_000
    hierarchy: bool = True  # False: Table III "w/o hierarchy" (see the module docstring)
    meta_controller: str = "learned"  # with hierarchy: "learned" (IQL) or "shortest_route"
    num_workers: int = 0  # collection processes; 0 collects in the training process
    num_envs: int = 1  # instances per collector env: > 1 steps them as one BatchedMAPFEnv
    device: str = "auto"  # auto | cpu | cuda | cuda:N | mps
    logger: str = "csv"  # csv | tensorboard | wandb
    log_interval: int = 1_000  # frames
    checkpoint_interval: int = 50_000  # frames; 0 = only at the end
    max_train_time_s: float | None = None  # wall-clock cap on training (then checkpoint, evaluate)
    resume: str | None = None  # a checkpoint file to continue training from
    lower_checkpoint: str | None = None  # a trained controller, frozen: only the upper level trains
    checkpoint: str | None = None  # the checkpoint file `helsa_torchrl.evaluate` loads
    eval_after_train: bool = False
    eval_cases: int = 100  # cases per scale (the paper: 100)
    eval_scales: list[int] = field(default_factory=lambda: [40, 80, 160, 240, 320, 400])
    eval_seed: int = 1_000_000  # case k of a scale uses eval_seed + k, away from training seeds
    eval_workers: int = 1  # evaluation processes (mapf_regions_env.evaluate workers)
    decision: DecisionSchema = field(default_factory=DecisionSchema)  # how the learned policy decides
    suite: str | None = None  # helsa_torchrl.evaluate: a harness benchmark suite (`dense`), not Table I
    instances: str | None = None  # helsa_torchrl.evaluate: a MovingAI .map/.scen folder, not Table I
    instances_agents: int | None = None  # the first k agents of each .scen (None: all of them)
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
    older file's decision-rule keys move into ``decision`` (`decision.migrate_config`)."""
    if isinstance(data, DictConfig):
        data = OmegaConf.to_container(data, resolve=True)  # type: ignore[assignment]
    return OmegaConf.merge(OmegaConf.structured(TrainConfig), migrate_config(data))  # type: ignore[return-value]


# -------------------------------------------------------------------------------------- validation
def validate(cfg: DictConfig | TrainConfig) -> None:
    """Raise `ValueError` listing every bad field as `path = value (rule)`; return None if all are fine.

    Env fields are checked by `mapf_regions_env.EnvConfig(...).resolve(None)` (fov odd and >= 1,
    region_size >= 1, obstacle_density in [0, 1), agents fit the free cells, ...).
    """
    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg) if is_dataclass(cfg) else OmegaConf.create(cfg)
    errors: list[str] = [f"{key} (unknown key)" for key in _unknown_keys(cfg, TrainConfig)]

    def bad(path: str, value: Any, rule: str) -> None:
        errors.append(f"{path} = {value!r} ({rule})")

    def positive(path: str, value: Any) -> None:
        if not (_is_number(value) and math.isfinite(value) and value > 0):
            bad(path, value, "must be > 0")

    def at_least(path: str, value: Any, minimum: int) -> None:
        if not (_is_int(value) and value >= minimum):
            bad(path, value, f"must be an int >= {minimum}")

    def within(path: str, value: Any, lo: float, hi: float, lo_open: bool, hi_open: bool) -> None:
        ok = _is_number(value) and (lo < value if lo_open else lo <= value)
        ok = ok and (value < hi if hi_open else value <= hi)
        if not ok:
            bad(path, value, f"must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}")

    def one_of(path: str, value: Any, choices: Sequence[str]) -> None:
        if value not in choices:
            bad(path, value, f"must be one of {list(choices)}")

    # root
    imitation_only = _is_int(cfg.algorithm.imitation.episodes) and cfg.algorithm.imitation.episodes > 0
    upper_only = cfg.lower_checkpoint is not None
    if cfg.total_frames == 0 and not (imitation_only or upper_only):
        rule = "nothing would train: needs algorithm.imitation.episodes > 0 or lower_checkpoint=PATH"
        bad("total_frames", 0, rule)
    else:
        at_least("total_frames", cfg.total_frames, 0)
    at_least("num_workers", cfg.num_workers, 0)
    at_least("num_envs", cfg.num_envs, 1)
    one_of("collector.backend", cfg.collector.backend, COLLECTOR_BACKENDS)
    if cfg.collector.ray_num_cpus is not None:
        at_least("collector.ray_num_cpus", cfg.collector.ray_num_cpus, 1)
    batched = _is_int(cfg.num_envs) and cfg.num_envs > 1
    if cfg.collector.backend == "local" and batched and _is_int(cfg.num_workers) and cfg.num_workers > 1:
        bad("num_workers", cfg.num_workers, "with num_envs > 1 use collector.backend=multiprocess or ray")
    at_least("log_interval", cfg.log_interval, 1)
    at_least("checkpoint_interval", cfg.checkpoint_interval, 0)
    at_least("eval_cases", cfg.eval_cases, 1)
    at_least("eval_workers", cfg.eval_workers, 1)
    try:
        DecisionRule.of(cfg.decision)
    except ValueError as err:
        errors.append(f"decision.{err}")
    one_of("logger", cfg.logger, LOGGERS)
    one_of("meta_controller", cfg.meta_controller, META_CONTROLLERS)
    if not (isinstance(cfg.device, str) and _DEVICE.match(cfg.device)):
        bad("device", cfg.device, "must be auto, cpu, cuda, cuda:N or mps")
    if cfg.max_train_time_s is not None:
        positive("max_train_time_s", cfg.max_train_time_s)
    for key in ("resume", "checkpoint", "lower_checkpoint"):  # a path, or a shipped checkpoint's name
        value = cfg[key]
        if value is not None and not resolve_checkpoint(str(value), key).is_file():
            bad(key, value, "no such checkpoint file")
    if upper_only:  # a frozen trained controller under the learned upper level
        rule = "needs hierarchy=true and meta_controller=learned (only the upper level trains)"
        if not cfg.hierarchy or cfg.meta_controller != "learned":
            bad("lower_checkpoint", cfg.lower_checkpoint, rule)
        if cfg.total_frames != 0:
            bad("total_frames", cfg.total_frames, "must be 0 with lower_checkpoint (a frozen controller)")
        episodes = cfg.algorithm.imitation.episodes
        if episodes != 0:
            bad("algorithm.imitation.episodes", episodes, "must be 0 with lower_checkpoint")
        if cfg.algorithm.upper.total_episodes == 0 and cfg.max_train_time_s is None:
            bad("algorithm.upper.total_episodes", 0, "0 needs max_train_time_s with lower_checkpoint")
    if cfg.instances is not None:
        folder = Path(str(cfg.instances))
        if not folder.is_dir():
            bad("instances", cfg.instances, "is not a folder")
        elif not any(folder.glob("*.scen")):
            bad("instances", cfg.instances, "holds no MovingAI .scen files")
    if cfg.instances_agents is not None:
        at_least("instances_agents", cfg.instances_agents, 1)
    if cfg.suite is not None:
        from mapf_regions_env.evaluate import SUITES

        one_of("suite", cfg.suite, tuple(SUITES))
        if cfg.instances is not None:
            bad("suite", cfg.suite, "goes without instances (each replaces Table I)")
    if cfg.eval_after_train:
        from mapf_regions_env.instances import TABLE_I

        if not cfg.eval_scales or not set(cfg.eval_scales) <= set(TABLE_I):
            example = ",".join(str(side) for side in sorted(TABLE_I))
            rule = f"must be Table I scales with eval_after_train, e.g. eval_scales=[{example}]"
            bad("eval_scales", list(cfg.eval_scales), rule)

    # env (reusing the env's own checks)
    env = cfg.env
    env_errors = _env_errors(_env_config_fields(env), "env")
    errors += env_errors
    if env.region_view < 1 or env.region_view % 2 == 0:
        bad("env.region_view", env.region_view, "must be a positive odd int")
    one_of("env.invalid_subgoal", env.invalid_subgoal, INVALID_SUBGOAL)
    for key in ("extrinsic_reward", "region_progress_reward"):
        if not (_is_number(env[key]) and math.isfinite(env[key])):
            bad(f"env.{key}", env[key], "must be a finite number")
    if (
        cfg.hierarchy
        and _is_int(env.region_size)
        and _is_int(env.map_size)
        and env.region_size >= env.map_size
    ):
        bad(
            "env.region_size", env.region_size, f"must be < env.map_size = {env.map_size} with hierarchy=true"
        )
    for i, scale in enumerate([] if env_errors else cfg.eval_scales):  # the scale-dependent env rules
        fields_ = dict(_env_config_fields(env), map_size=scale, num_agents=None, max_episode_steps=None)
        errors += _env_errors(fields_, f"eval_scales[{i}]")

    # algorithm
    low = cfg.algorithm.lower
    one_of("algorithm.lower.optimizer", low.optimizer, OPTIMIZERS)
    positive("algorithm.lower.lr", low.lr)
    positive("algorithm.lower.critic_lr", low.critic_lr)
    within("algorithm.lower.rmsprop_alpha", low.rmsprop_alpha, 0, 1, lo_open=False, hi_open=True)
    positive("algorithm.lower.rmsprop_eps", low.rmsprop_eps)
    within("algorithm.lower.gamma", low.gamma, 0, 1, lo_open=True, hi_open=False)
    within("algorithm.lower.td_lambda", low.td_lambda, 0, 1, lo_open=False, hi_open=False)
    if not (_is_number(low.entropy_coef) and low.entropy_coef >= 0):
        bad("algorithm.lower.entropy_coef", low.entropy_coef, "must be >= 0")
    one_of("algorithm.lower.actor_loss", low.actor_loss, ACTOR_LOSSES)
    one_of("algorithm.lower.critic_loss", low.critic_loss, CRITIC_LOSSES)
    one_of("algorithm.lower.target_update", low.target_update, TARGET_UPDATES)
    within("algorithm.lower.tau", low.tau, 0, 1, lo_open=True, hi_open=False)
    at_least("algorithm.lower.target_update_interval", low.target_update_interval, 1)
    at_least("algorithm.lower.frames_per_batch", low.frames_per_batch, 1)
    at_least("algorithm.lower.minibatch_size", low.minibatch_size, 1)
    if (
        _is_int(low.minibatch_size)
        and _is_int(low.frames_per_batch)
        and low.minibatch_size > low.frames_per_batch
    ):
        bad(
            "algorithm.lower.minibatch_size",
            low.minibatch_size,
            f"must be <= frames_per_batch = {low.frames_per_batch}",
        )
    at_least("algorithm.lower.num_epochs", low.num_epochs, 1)
    positive("algorithm.lower.max_grad_norm", low.max_grad_norm)
    at_least("algorithm.lower.critic_warmup_frames", low.critic_warmup_frames, 0)

    imi = cfg.algorithm.imitation
    at_least("algorithm.imitation.episodes", imi.episodes, 0)
    one_of("algorithm.imitation.expert", imi.expert, EXPERTS)
    for key in ("epochs", "dagger_epochs"):
        if not (_is_number(imi[key]) and math.isfinite(imi[key]) and imi[key] >= 0):
            bad(f"algorithm.imitation.{key}", imi[key], "must be >= 0")
    at_least("algorithm.imitation.slice_len", imi.slice_len, 1)
    at_least("algorithm.imitation.batch_size", imi.batch_size, 1)
    if _is_int(imi.batch_size) and _is_int(imi.slice_len) and imi.batch_size % max(imi.slice_len, 1):
        bad(
            "algorithm.imitation.batch_size",
            imi.batch_size,
            f"must be a multiple of slice_len = {imi.slice_len}",
        )
    positive("algorithm.imitation.lr", imi.lr)
    at_least("algorithm.imitation.buffer_size", imi.buffer_size, 1)
    at_least("algorithm.imitation.critic_every", imi.critic_every, 1)
    at_least("algorithm.imitation.dead_end_swaps", imi.dead_end_swaps, 0)
    agents = cfg.env.num_agents
    if _is_int(imi.dead_end_swaps) and _is_int(agents) and 2 * imi.dead_end_swaps > agents:
        bad(
            "algorithm.imitation.dead_end_swaps",
            imi.dead_end_swaps,
            f"needs 2 agents a pair, env.num_agents = {agents}",
        )
    positive("algorithm.imitation.teacher_time_limit", imi.teacher_time_limit)
    for i, item in enumerate(imi.mix):
        errors += _mix_item_errors(item, f"algorithm.imitation.mix[{i}]", imi.dead_end_swaps)
    at_least("algorithm.imitation.dagger_rounds", imi.dagger_rounds, 0)
    at_least("algorithm.imitation.dagger_episodes", imi.dagger_episodes, 1)
    one_of("algorithm.imitation.dagger_driver", imi.dagger_driver, DAGGER_DRIVERS)
    if not (_is_number(imi.kl_coef) and math.isfinite(imi.kl_coef) and imi.kl_coef >= 0):
        bad("algorithm.imitation.kl_coef", imi.kl_coef, "must be >= 0")
    at_least("algorithm.imitation.kl_decay_frames", imi.kl_decay_frames, 0)
    at_least("algorithm.imitation.actor_lr_ramp_frames", imi.actor_lr_ramp_frames, 0)

    up = cfg.algorithm.upper
    one_of("algorithm.upper.optimizer", up.optimizer, OPTIMIZERS)
    for key in ("margin_coef", "margin"):
        if not (_is_number(up[key]) and math.isfinite(up[key]) and up[key] >= 0):
            bad(f"algorithm.upper.{key}", up[key], "must be a finite number >= 0")
    at_least("algorithm.upper.margin_decay_decisions", up.margin_decay_decisions, 0)
    positive("algorithm.upper.lr", up.lr)
    within("algorithm.upper.rmsprop_alpha", up.rmsprop_alpha, 0, 1, lo_open=False, hi_open=True)
    at_least("algorithm.upper.batch_size", up.batch_size, 1)
    at_least("algorithm.upper.n_steps", up.n_steps, 1)
    within("algorithm.upper.gamma", up.gamma, 0, 1, lo_open=True, hi_open=False)
    at_least("algorithm.upper.buffer_size", up.buffer_size, 1)
    if _is_int(up.buffer_size) and _is_int(up.batch_size) and up.buffer_size < up.batch_size:
        bad("algorithm.upper.buffer_size", up.buffer_size, f"must be >= batch_size = {up.batch_size}")
    at_least("algorithm.upper.learning_starts", up.learning_starts, 0)
    if not (_is_number(up.per_alpha) and up.per_alpha >= 0):
        bad("algorithm.upper.per_alpha", up.per_alpha, "must be >= 0")
    within("algorithm.upper.per_beta", up.per_beta, 0, 1, lo_open=False, hi_open=False)
    within("algorithm.upper.eps_start", up.eps_start, 0, 1, lo_open=False, hi_open=False)
    within("algorithm.upper.eps_end", up.eps_end, 0, 1, lo_open=False, hi_open=False)
    if _is_number(up.eps_start) and _is_number(up.eps_end) and up.eps_end > up.eps_start:
        bad("algorithm.upper.eps_end", up.eps_end, f"must be <= eps_start = {up.eps_start}")
    at_least("algorithm.upper.eps_anneal_steps", up.eps_anneal_steps, 0)
    at_least("algorithm.upper.target_update_interval", up.target_update_interval, 1)
    positive("algorithm.upper.max_grad_norm", up.max_grad_norm)
    at_least("algorithm.upper.episodes_per_iteration", up.episodes_per_iteration, 1)
    at_least("algorithm.upper.num_envs", up.num_envs, 1)
    if (
        _is_int(up.num_envs)
        and _is_int(up.episodes_per_iteration)
        and up.episodes_per_iteration % up.num_envs
    ):
        bad(
            "algorithm.upper.num_envs",
            up.num_envs,
            f"must divide algorithm.upper.episodes_per_iteration = {up.episodes_per_iteration}",
        )
    at_least("algorithm.upper.total_episodes", up.total_episodes, 0)

    # model
    m = cfg.model
    for key in ("encoder_channels", "encoder_hidden", "critic_hidden", "max_neighbors"):
        at_least(f"model.{key}", m[key], 1)
    for key in ("upper_encoder_channels", "upper_encoder_hidden", "dueling_hidden"):
        at_least(f"model.{key}", m[key], 1)
    at_least("model.encoder_blocks", m.encoder_blocks, 0)
    at_least("model.upper_encoder_blocks", m.upper_encoder_blocks, 0)
    if m.comm_radius is not None:
        at_least("model.comm_radius", m.comm_radius, 1)
    positive("model.gumbel_tau", m.gumbel_tau)
    one_of("model.comm_merge", m.comm_merge, COMM_MERGES)
    if m.attention and not m.comm:
        bad("model.attention", m.attention, "needs model.comm = true (Table III has no COMA+Attention)")
    if m.intent_marks and not m.priority_marks:
        bad("model.intent_marks", m.intent_marks, "needs model.priority_marks = true")
    if m.priority_marks:  # PIBT's priorities or the policy's own; the TorchRL collector's env has none
        if cfg.total_frames > 0:
            bad("model.priority_marks", m.priority_marks, "needs total_frames = 0 (imitation only)")
        if cfg.algorithm.imitation.episodes > 0 and cfg.algorithm.imitation.expert not in MARKING_EXPERTS:
            rule = f"needs algorithm.imitation.expert in {list(MARKING_EXPERTS)}"
            bad("model.priority_marks", m.priority_marks, rule)

    if errors:
        raise ValueError("invalid HELSA config:\n  " + "\n  ".join(errors))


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


def _env_errors(kwargs: dict[str, Any], prefix: str) -> list[str]:
    try:
        EnvConfig(**kwargs).resolve(None)
    except ValueError as err:
        message = str(err)
        first = message.split(" ", 1)[0]
        return [f"{prefix}.{message}" if first in kwargs else f"{prefix}: {message}"]
    return []


# ------------------------------------------------------------------------------------------ helpers
def env_kwargs(cfg: DictConfig, level: str = "primitive", map_size: int | None = None) -> dict[str, Any]:
    """Keyword arguments for `mapf_regions_env.parallel_env(level=level, **kwargs)` (or gymnasium.make).

    `map_size` given (an evaluation scale): Table I's agent count and episode limit for that side.
    `cfg.hierarchy = False`: the whole map is one region, so every subgoal is the goal vertex.
    """
    if level not in ("primitive", "options"):
        raise ValueError(f"level must be 'primitive' or 'options', got {level!r}")
    kwargs = _env_config_fields(cfg.env)
    if map_size is not None:
        kwargs.update(map_size=int(map_size), num_agents=None, max_episode_steps=None)
    if not cfg.hierarchy:
        kwargs["region_size"] = max(EnvConfig(**kwargs).resolve(None).map_size)
    if level == "options":
        kwargs.update({key: cfg.env[key] for key in OPTIONS_ONLY_FIELDS})
    return kwargs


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
