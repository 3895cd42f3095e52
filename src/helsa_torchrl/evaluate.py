"""`python -m helsa_torchrl.evaluate checkpoint=PATH`: a trained HELSA policy through the evaluation harness.

The checkpoint's stored config rebuilds the networks (sizes, FoV, region view) and gives the
environment the policy was trained in; the command line picks what to evaluate, with the fields of the
training config (`conf/config.yaml`)::

    python -m helsa_torchrl.evaluate checkpoint=runs/quickstart/.../last.pt
    python -m helsa_torchrl.evaluate checkpoint=pretrained                       # the shipped model
    python -m helsa_torchrl.evaluate checkpoint=PATH eval_scales=[40,80] eval_cases=5 eval_workers=2
    python -m helsa_torchrl.evaluate -m checkpoint=PATH env.region_size=6,8,10,12,14   # Fig. 5's study
    python -m helsa_torchrl.evaluate checkpoint=PATH decision.shield=pibt        # conflict-free moves
    python -m helsa_torchrl.evaluate checkpoint=PATH instances=DIR instances_agents=16   # MovingAI
    python -m helsa_torchrl.evaluate checkpoint=PATH suite=dense eval_cases=32   # the dense benchmark

`checkpoint=NAME` (no path separator or suffix) is a checkpoint shipped with the package
(`helsa_torchrl.checkpoints`; ``python -m helsa_torchrl.checkpoints`` lists them); its rows are
labelled with that name, a file's with its run's name. Moves are decided by the checkpoint's own
`DecisionRule` (what it was evaluated with after training), each ``decision.*`` field unless given on
the command line.

`env.*` overrides given on the command line replace the checkpoint's env settings (e.g. the region size
of the partition); all other env settings stay the checkpoint's. Cases are Table I's scales, case k of
a scale seeded with `eval_seed + k` (`mapf_regions_env.evaluate.table_i_cases`), so the rows equal those
of any other policy on the same seeds. Writes `results.csv` (one row per case, the harness's columns)
and `summary.md` (the harness's table beside the paper's Table II rows) into `out_dir` (default: the
Hydra run folder), and prints the table.

`instances=DIR` replaces Table I by a folder of MovingAI `.map`/`.scen` files, one case per `.scen`
(`mapf_regions_env.evaluate.movingai_cases`, as the harness's `--instances`), with its first
`instances_agents` agents (all by default); `eval_scales` / `eval_cases` are then not used.
`suite=dense` replaces Table I by the harness's dense suite (POGEMA's benchmark protocol,
`mapf_regions_env.evaluate.DENSE_SUITE`: `eval_cases` per row, seeded `eval_seed + k`) and writes
the suite's summary (CSR, ISR, the published figures beside each row).
`decision.shield=pibt` (off by default) runs the learned moves through the PIBT collision shield
(`HELSAPolicy`); the policy column then ends in `:pibt-shielded`, so shielded and unshielded rows
stand apart.

A checkpoint trained with `meta_controller=goal` is evaluated flat as well: the whole map is one region at
every scale, so its cases run scale by scale with `region_size` = the map side. `meta_controller=...`
on the command line runs any checkpoint under that upper level (`goal`: flat; a flat one with
`meta_controller=shortest_route`: its controller follows the region route's subgoals, regions of the
checkpoint's `env.region_size`; the policy column then ends in `:shortest_route`).
`decision.greedy=false decision.temperature=1.5` samples from the logits divided by 1.5;
`decision.greedy=false decision.occupied_penalty=2` samples moves with the logits of moves into cells
the agent sees occupied (or, with the priority marks, a higher-priority neighbour claims) lowered by 2
(its own observation, not a shield).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from mapf_regions_env import evaluate as harness

from . import cli
from .checkpoints import is_name, resolve_checkpoint
from .config import check_meta_controller, conf_dir, config_from_dict, env_kwargs, resolve_out_dir, validate
from .decision import DecisionRule, stored_rule

__all__ = [
    "checkpoint_policy",
    "checkpoint_rule",
    "eval_env_options",
    "evaluate_checkpoint",
    "main",
    "model_name",
    "option_groups",
    "policy_label",
    "subgoal_success_rate",
]

# fields a case (its generated instance and Table I's episode limit) fixes, not the environment options
_INSTANCE_FIELDS = ("map_size", "num_agents", "obstacle_density", "max_episode_steps")


def eval_env_options(cfg: DictConfig, map_size: int) -> dict[str, Any]:
    """`OptionsJointEnv` keyword options for one evaluation scale (the instance gives the rest)."""
    options = env_kwargs(cfg, level="options", map_size=map_size)
    for key in _INSTANCE_FIELDS:
        options.pop(key, None)
    return options


def evaluate_checkpoint(
    checkpoint: str | os.PathLike,
    scales: Sequence[int],
    cases: int,
    seed: int = 1_000_000,
    workers: int = 1,
    env_overrides: Mapping[str, Any] | None = None,
    out_dir: str | os.PathLike | None = None,
    progress: bool = True,
    rule: DecisionRule | None = None,
    instances: str | os.PathLike | None = None,
    instances_agents: int | None = None,
    meta_controller: str | None = None,
    suite: str | None = None,
) -> tuple[list[dict[str, Any]], str]:
    """Evaluate a checkpoint's `HELSAPolicy` on `cases` Table I cases per scale; returns (rows, table).

    `rule` decides (None: the checkpoint's own `DecisionRule`); sampled moves are seeded with each
    case's seed, so the rows do not depend on `workers`. `meta_controller`
    (``"shortest_route"`` / ``"learned"`` / ``"goal"``) runs the checkpoint under that upper level
    (``goal``: flat; a flat checkpoint under a route follows the region route's subgoals). `instances` (a
    MovingAI folder) replaces `scales` / `cases` by one case per ``.scen`` with its first
    `instances_agents` agents (all with None); case k is seeded `seed` + k. `suite` (``"dense"``)
    replaces them by `cases` cases per row of that harness suite.

    `env_overrides` replace entries of the checkpoint's env config (e.g. ``{"region_size": 8}``). With
    `out_dir`, writes ``results.csv`` and ``summary.md`` there.
    """
    case_list = None
    if suite is not None and instances is not None:
        raise ValueError("give suite or instances, not both")
    if suite is not None:
        case_list = harness.suite_cases(suite, cases, seed)
    if instances is not None:  # the folder is read (and checked) before any work
        case_list = harness.movingai_cases(instances, instances_agents, seed)
    cfg, factory = checkpoint_policy(
        checkpoint, env_overrides=env_overrides, rule=rule, workers=workers, meta_controller=meta_controller
    )
    if case_list is None:
        case_list = harness.table_i_cases([int(s) for s in scales], cases, seed)
    rows: list[dict[str, Any]] = []
    for group, options in option_groups(cfg, case_list):
        rows += harness.evaluate(group, factory, options, workers=workers, progress=progress)
    table = harness.suite_summary_markdown(rows) if suite else harness.summary_markdown(rows)
    if out_dir is not None:
        out = Path(out_dir)
        harness.write_csv(rows, out / "results.csv")
        (out / "summary.md").write_text(table)
    return rows, table


def checkpoint_policy(
    checkpoint: str | os.PathLike,
    env_overrides: Mapping[str, Any] | None = None,
    rule: DecisionRule | None = None,
    workers: int = 1,
    meta_controller: str | None = None,
) -> tuple[DictConfig, Any]:
    """(the checkpoint's config with `env_overrides` applied, its picklable policy factory); `rule`
    decides (None: the checkpoint's own), its ``no_return`` under a learned upper level only (off, and
    not in the label, under any other); `meta_controller` runs the checkpoint under that upper level
    (``goal``: flat, the whole map one region, Table III's w/o hierarchy; ``learned`` /
    ``shortest_route``: over regions, a flat checkpoint too). Reads only the checkpoint's config; the
    networks load in the factory."""
    from .checkpoints import checkpoint_info
    from .policies import CheckpointPolicyFactory

    if rule is not None and not isinstance(rule, DecisionRule):
        raise ValueError(f"rule must be a DecisionRule, got {rule!r}")
    info = checkpoint_info(checkpoint)
    if info["config"] is None:
        raise ValueError(f"checkpoint {checkpoint} stores no config: cannot rebuild its networks")
    cfg = config_from_dict(info["config"])
    if env_overrides:
        unknown = sorted(set(env_overrides) - set(cfg.env.keys()))
        if unknown:
            raise ValueError(f"unknown env option(s) {unknown}")
        for key, value in env_overrides.items():
            cfg.env[key] = value
    if meta_controller is not None:
        cfg.meta_controller = check_meta_controller(meta_controller)
    rule = stored_rule(info["config"]) if rule is None else rule
    if cfg.meta_controller != "learned":  # a rule for the Q network's choices only
        rule = rule.replace(no_return=False)
    factory = CheckpointPolicyFactory(
        str(resolve_checkpoint(checkpoint).resolve()),
        name=policy_label(model_name(checkpoint, cfg), rule)
        + (f":{meta_controller}" if meta_controller else ""),
        rule=rule,
        processes=workers,
        meta_controller=meta_controller,
    )
    return cfg, factory


def model_name(checkpoint: str | os.PathLike, cfg: DictConfig | dict[str, Any]) -> str:
    """The name a checkpoint's rows carry: a shipped one's own (``pretrained``), else its run's (the
    stored config's ``name``)."""
    return os.fspath(checkpoint) if is_name(checkpoint) else str(cfg.get("name", "helsa"))


def policy_label(name: str, rule: DecisionRule | None = None) -> str:
    """The CSV's ``policy`` value of a checkpoint: ``helsa:<name>`` (`model_name`), then the rule's
    `DecisionRule.label`."""
    return f"helsa:{name}" + (rule or DecisionRule()).label()


def checkpoint_rule(checkpoint: str | os.PathLike, **given: Any) -> DecisionRule:
    """The `DecisionRule` `checkpoint` was evaluated with after training, each field of `given` that
    is not None in its place."""
    from .checkpoints import checkpoint_info

    return stored_rule(checkpoint_info(checkpoint)["config"]).replace(**given)


def option_groups(cfg: DictConfig, cases: Sequence[harness.Case]) -> list[tuple[list, dict[str, Any]]]:
    """Runs of consecutive cases that share env options (the map side sets them: flat checkpoints
    make the whole map one region), in case order."""
    groups: list[tuple[list, dict[str, Any]]] = []
    for case in cases:
        options = eval_env_options(cfg, max(case.map_size))
        if groups and groups[-1][1] == options:
            groups[-1][0].append(case)
        else:
            groups.append(([case], options))
    return groups


def subgoal_success_rate(
    low_level: Callable[[dict[str, np.ndarray]], np.ndarray],
    env_options: Mapping[str, Any],
    seeds: Sequence[int],
    window: int,
) -> float:
    """Fraction of agents that accomplish their first subgoal within `window` primitive steps.

    One episode per seed of ``parallel_env(level="primitive", **env_options)`` with the env's
    shortest-route subgoals; `low_level` (stacked primitive observations plus ``position`` -> moves)
    drives every agent. An agent succeeds when the first region it enters is its subgoal region, or,
    when its first subgoal is its goal vertex (it starts in its goal region), when it arrives there.
    A lower-level measure (the paper's intrinsic objective), independent of the upper level.
    """
    import mapf_regions_env

    env = mapf_regions_env.parallel_env(level="primitive", **dict(env_options))
    hits = trials = 0
    for seed in seeds:
        env.reset(seed=int(seed))
        core = env.core
        obs = core.observe()
        target, to_goal = core.sub_target.copy(), core.sub_dir == 0
        start = core.region.copy()
        decided = np.zeros(core.num_agents, dtype=bool)
        success = np.zeros(core.num_agents, dtype=bool)
        for _ in range(window):
            actions = np.asarray(low_level({**obs, "position": core.positions()}))
            obs, _ = core.step(core.check_actions(actions))
            left = ~decided & ~to_goal & (core.region != start)  # entered its first other region
            success |= left & (core.region == target)
            arrived = ~decided & to_goal & core.last_events.arrived
            success |= arrived
            decided |= left | arrived
            if decided.all():
                break
        hits += int(success.sum())
        trials += core.num_agents
    return hits / max(trials, 1)


def _command_line_keys() -> dict[str, str]:
    """The keys set on this command line (Hydra's task overrides, ``+``/``~`` stripped) and their raw
    values; empty outside a Hydra run."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return {}
    pairs = (override.lstrip("+~").partition("=") for override in HydraConfig.get().overrides.task)
    return {key: value for key, _, value in pairs}


def _env_overrides_from_command_line(cfg: DictConfig) -> dict[str, Any]:
    """The `env.*` keys set on this command line, with their composed values."""
    env = OmegaConf.to_container(cfg.env, resolve=True)
    return {
        key.split(".", 1)[1]: env[key.split(".", 1)[1]]
        for key in _command_line_keys()
        if key.startswith("env.") and key.count(".") == 1
    }


def _rule(cfg: DictConfig) -> DecisionRule:
    """The checkpoint's own `DecisionRule` (what it was evaluated with after training, e.g. sampled
    moves for the imitation policies), with each ``decision.*`` field given on the command line."""
    given = {key.split(".", 1)[1] for key in _command_line_keys() if key.startswith("decision.")}
    if "decision" in _command_line_keys():
        given = set(cfg.decision.keys())
    stored = checkpoint_rule(cfg.checkpoint).as_dict()
    return DecisionRule.of({**stored, **{key: cfg.decision[key] for key in given}})


def _meta_controller_from_command_line() -> str | None:
    """`meta_controller=...` given on this command line (it then replaces the checkpoint's upper level,
    also of a flat checkpoint), else None."""
    return _command_line_keys().get("meta_controller")


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
@cli.exits_on_bad_input("helsa_torchrl.evaluate")
def _hydra_main(cfg: DictConfig) -> None:
    """Validate, evaluate `cfg.checkpoint`, print the summary table (bad input: one line, `cli`)."""
    if cfg.checkpoint is None:
        raise ValueError(
            "give the checkpoint to evaluate: checkpoint=PATH (e.g. runs/<name>/<time>/policy.pt) "
            "or a shipped one's name (e.g. checkpoint=pretrained)"
        )
    validate(cfg)
    if cfg.instances is None and cfg.suite is None:
        check_scales(list(cfg.eval_scales))
    from .malloc import retain_freed_memory
    from .models import set_torch_threads

    retain_freed_memory()
    set_torch_threads(cfg.eval_workers)
    out = resolve_out_dir(cfg)
    rows, table = evaluate_checkpoint(
        cfg.checkpoint,
        list(cfg.eval_scales),
        int(cfg.eval_cases),
        seed=int(cfg.eval_seed),
        workers=int(cfg.eval_workers),
        env_overrides=_env_overrides_from_command_line(cfg),
        out_dir=out,
        rule=_rule(cfg),
        instances=cfg.instances,
        instances_agents=cfg.instances_agents,
        suite=cfg.suite,
        meta_controller=_meta_controller_from_command_line(),
    )
    print(table)
    print(f"rows: {out / 'results.csv'} ({len(rows)} cases)", file=sys.stderr)


def check_scales(scales: Sequence[int], field: str = "eval_scales") -> None:
    """Table I's scales only (a map side each); `ValueError` naming `field` and its value otherwise."""
    from mapf_regions_env.instances import TABLE_I

    unknown = [int(s) for s in scales if int(s) not in TABLE_I]
    if unknown or not scales:
        raise ValueError(
            f"{field} = {list(scales)} must be a non-empty list of Table I scales "
            f"(e.g. {field}=[{','.join(str(s) for s in sorted(TABLE_I))}]); other maps: instances=DIR"
        )


def main() -> None:
    """``python -m helsa_torchrl.evaluate checkpoint=... [overrides]``; bad input exits with one line."""
    cli.run(_hydra_main, "helsa_torchrl.evaluate")


if __name__ == "__main__":
    main()
