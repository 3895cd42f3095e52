"""`python -m helsa_torchrl.reproduce table2|table3|fig5`: the paper's tables regenerated beside ours.

    python -m helsa_torchrl.reproduce table2 cases=20 "scales=[40,80,160]" workers=2
    python -m helsa_torchrl.reproduce table3 checkpoints.coma=A checkpoints.coma_comm=B \\
        checkpoints.coma_comm_attention=C
    python -m helsa_torchrl.reproduce fig5 checkpoint=PATH "region_sizes=[6,8,10,12,14]"

* ``table2``: the checkpoint (``checkpoint=``, default the shipped ``pretrained``: both levels
  learned, as the paper's HELSA), the checkpoints of ``compare=`` (default the flat
  ``pretrained_flat``), each in its own settings, and the baselines (``baselines=``: harness policy
  names, default greedy, congestion-aware and PIBT, in the main checkpoint's settings) at Table I's
  scales, with the paper's Table II rows.
* ``table3``: each lower-level variant's checkpoint (``checkpoints.coma`` / ``coma_comm`` /
  ``coma_comm_attention``, default the shipped ``variant_coma`` / ``variant_coma_comm`` /
  ``pretrained``, imitated under the hierarchy; a variant set to null is not run) with the hierarchy
  and without it (the same controller, the whole map as one region), with the paper's rows. The rows
  with the hierarchy run every variant under one upper level, ``table3_meta_controller`` (default
  the env's shortest region route, which the variants were imitated under; ``pretrained``'s
  controller runs there without its learned upper level); null keeps each checkpoint's own. A
  checkpoint trained flat runs its rows with the hierarchy under the shortest route in any case.
* ``fig5``: the checkpoint (default ``pretrained``, under its learned upper level) at test-time
  region sizes (``region_sizes=``), success rate per scale; a flat-trained checkpoint under the
  shortest-route upper level.

A shipped checkpoint's rows are labelled with its name (``helsa:pretrained``), a file's with its
run's name.

Each checkpoint's moves are decided by its own `DecisionRule` (what it was evaluated with after
training), each field of it unless given as ``decision.<field>=`` (``greedy``, ``temperature``,
``occupied_penalty``, ``no_return``). ``shield=pibt`` adds the learned
policies' rows with the PIBT collision shield beside the unshielded ones (``unshielded=false``: the
shielded ones only); ``instances=DIR`` replaces
Table I's generated cases by a MovingAI folder (``instances_agents``). Every row of ``results.csv`` in
``out_dir`` (default ``runs/reproduce/<table>``) is one case with the harness's columns (``policy``
names the model and its setting); a stopped run started again with the same ``out_dir`` skips the cases
already there. Writes ``<table>.md`` (ours beside the paper) and, with matplotlib (the ``[plots]``
extra) and ``plots=true``, ``<table>.png``. A wrong table name, an unknown key, a missing checkpoint or
an unknown baseline fails before any work.
"""

from __future__ import annotations

import csv
import io
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig
from tqdm import tqdm

from mapf_regions_env import evaluate as harness

from . import cli
from .checkpoints import resolve_checkpoint
from .config import HIERARCHICAL, check_meta_controller, conf_dir
from .decision import SHIELDS, DecisionRule
from .evaluate import check_scales, checkpoint_policy, checkpoint_rule, model_name, option_groups

__all__ = ["TABLES", "VARIANTS", "ReproduceConfig", "main", "reproduce"]

TABLES = ("table2", "table3", "fig5")
# Table III's lower-level variants: config key -> the paper's method name
VARIANTS = {"coma": "COMA", "coma_comm": "COMA+Comm", "coma_comm_attention": "COMA+Comm+Attention"}


@dataclass
class VariantCheckpoints:
    """Table III's checkpoints, one per lower-level variant (null: that variant is not run)."""

    coma: str | None = "variant_coma"
    coma_comm: str | None = "variant_coma_comm"
    coma_comm_attention: str | None = "pretrained"  # its controller, under table3_meta_controller


@dataclass
class RuleOverrides:
    """`DecisionRule` fields that replace each checkpoint's own (null: its own); the shield of the
    shielded rows is the root's ``shield``."""

    greedy: bool | None = None  # argmax moves (false: sampled, seeded per case)
    temperature: float | None = None  # sampled moves: logits / temperature
    occupied_penalty: float | None = None  # >0: moves into seen-occupied or claimed cells lowered
    no_return: bool | None = None  # a learned upper level's choice back into the region left -> the route's


@dataclass
class ReproduceConfig:
    """`conf/reproduce.yaml`'s schema: unknown keys and wrong types fail while composing."""

    table: str = "table2"
    checkpoint: str | None = "pretrained"  # the main checkpoint (table2, fig5)
    # table2: the checkpoints run beside the main one
    compare: list[str] = field(default_factory=lambda: ["pretrained_flat"])
    checkpoints: VariantCheckpoints = field(default_factory=VariantCheckpoints)  # table3
    # table3: the upper level of every variant's rows with the hierarchy (null: each checkpoint's own)
    table3_meta_controller: str | None = "shortest_route"
    cases: int = 20  # per scale (the paper: 100)
    scales: list[int] = field(default_factory=lambda: [40, 80, 160, 240, 320, 400])
    seed: int = 1_000_000  # case k of a scale uses seed + k
    workers: int = 1
    shield: str | None = None  # "pibt": shielded rows beside the unshielded ones
    unshielded: bool = True  # false (with a shield): the shielded rows only, e.g. added to a finished run
    decision: RuleOverrides = field(default_factory=RuleOverrides)  # null fields: each checkpoint's own
    baselines: list[str] = field(default_factory=lambda: ["greedy", "congestion", "pibt"])
    region_sizes: list[int] = field(default_factory=lambda: [6, 8, 10, 12, 14])  # fig5
    instances: str | None = None  # a MovingAI .map/.scen folder instead of Table I
    instances_agents: int | None = None
    out_dir: str | None = None  # None: runs/reproduce/<table>
    plots: bool = True
    progress: bool = True


ConfigStore.instance().store(name="base_reproduce", node=ReproduceConfig)


@dataclass
class Job:
    """One model in one setting: `label` fills the CSV's policy column; `group` / `setting` place it in
    the markdown (Table III: variant and hierarchy; Fig. 5: region size)."""

    label: str
    policy: Any  # a harness policy name or a picklable factory
    groups: list[tuple[list[harness.Case], dict[str, Any]]]
    group: str = ""
    setting: str = ""
    learned: bool = False
    meta_controller: str | None = None  # an upper level replacing the checkpoint's own (None: its own)


# ------------------------------------------------------------------------------------------ planning
def _cases(cfg: DictConfig) -> list[harness.Case]:
    if cfg.instances is not None:
        return harness.movingai_cases(cfg.instances, cfg.instances_agents, int(cfg.seed))
    return harness.table_i_cases([int(s) for s in cfg.scales], int(cfg.cases), int(cfg.seed))


def _check(cfg: DictConfig) -> None:
    """Everything that can be checked without running a case; ValueError naming the field."""
    if cfg.table not in TABLES:
        raise ValueError(f"table must be one of {list(TABLES)}, got {cfg.table!r}")
    for key in ("cases", "workers"):
        if int(cfg[key]) < 1:
            raise ValueError(f"{key} must be >= 1, got {cfg[key]!r}")
    try:
        DecisionRule().replace(**cfg.decision)
    except ValueError as err:
        raise ValueError(f"decision.{err}") from None
    if cfg.table3_meta_controller is not None:
        check_meta_controller(cfg.table3_meta_controller, HIERARCHICAL, "table3_meta_controller")
    if cfg.instances is None:
        check_scales(list(cfg.scales), "scales")
    if cfg.shield is not None and cfg.shield not in SHIELDS:
        raise ValueError(f"shield must be null or one of {list(SHIELDS)}, got {cfg.shield!r}")
    if not cfg.unshielded and cfg.shield is None:
        raise ValueError("unshielded=false drops the unshielded rows: it needs shield=pibt, got shield=null")
    for name in cfg.baselines:
        harness.load_policy(str(name))  # ValueError for an unknown policy
    paths = {"checkpoint": cfg.checkpoint} if cfg.table != "table3" else {}
    if cfg.table == "table2":
        paths.update({f"compare[{i}]": path for i, path in enumerate(cfg.compare)})
    if cfg.table == "table3":
        paths = {f"checkpoints.{k}": v for k, v in cfg.checkpoints.items() if v is not None}
        if not paths:
            raise ValueError(f"table3 needs at least one of checkpoints.{{{','.join(VARIANTS)}}}=PATH")
    for key, path in paths.items():
        if path is None:
            raise ValueError(f"{cfg.table} needs {key}=PATH (a training checkpoint)")
        if not resolve_checkpoint(str(path), key).is_file():  # a path, or a shipped checkpoint's name
            raise ValueError(f"{key} = {str(path)!r}: no such checkpoint file")
    if cfg.table == "fig5" and (not cfg.region_sizes or min(int(r) for r in cfg.region_sizes) < 1):
        raise ValueError(f"region_sizes must be a non-empty list of sizes >= 1, got {list(cfg.region_sizes)}")


def _learned_jobs(
    cfg: DictConfig, path: str, label: str, *, overrides=None, meta=None, **place
) -> tuple[DictConfig, list[Job]]:
    """The checkpoint's job, and its shielded twin with ``shield=pibt``; `meta` runs it under that
    upper level (``goal``: flat; a flat checkpoint over regions)."""
    jobs = []
    model_cfg = None
    rule = checkpoint_rule(path, **cfg.decision)  # the checkpoint's own, where the config leaves it null
    shields = [None] if cfg.unshielded else []
    for shield in shields + ([cfg.shield] if cfg.shield else []):
        model_cfg, factory = checkpoint_policy(
            path, env_overrides=overrides, rule=rule.replace(shield=shield) if shield else rule,
            workers=int(cfg.workers), meta_controller=meta,
        )  # fmt: skip
        name = label + factory.rule.label()
        factory = replace(factory, name=name)
        groups = option_groups(model_cfg, _cases(cfg))
        other = None if meta == "goal" else meta  # the rows' note names upper levels not their own
        jobs.append(Job(name, factory, groups, learned=True, meta_controller=other, **place))
    return model_cfg, jobs


def _baseline_jobs(cfg: DictConfig, model_cfg: DictConfig, suffix: str = "", **place) -> list[Job]:
    """The harness's built-in policies in the checkpoint's environment settings."""
    groups = option_groups(model_cfg, _cases(cfg))
    return [Job(f"{name}{suffix}", str(name), groups, **place) for name in cfg.baselines]


def plan(cfg: DictConfig) -> list[Job]:
    """The jobs of `cfg.table` (checked first, see `_check`)."""
    _check(cfg)
    jobs: list[Job] = []
    if cfg.table == "table2":
        model_cfg, learned = _learned_jobs(cfg, cfg.checkpoint, f"helsa:{_run_name(cfg.checkpoint)}")
        jobs += learned
        for path in cfg.compare:
            jobs += _learned_jobs(cfg, path, f"helsa:{_run_name(path)}")[1]
        jobs += _baseline_jobs(cfg, model_cfg)
    elif cfg.table == "table3":
        model_cfg = None
        for key, path in cfg.checkpoints.items():
            if path is None:
                continue
            meta = _upper_level(path, cfg.table3_meta_controller)
            for flat in (False, True):
                setting = "no" if flat else "yes"
                label = f"{VARIANTS[key]}:{'flat' if flat else 'hierarchy'}"
                model_cfg, learned = _learned_jobs(
                    cfg, path, label, meta="goal" if flat else meta, group=VARIANTS[key], setting=setting
                )
                jobs += learned
        for flat in (False, True):
            base = model_cfg.copy()
            base.meta_controller = "goal" if flat else "shortest_route"  # the baselines' env
            jobs += _baseline_jobs(
                cfg,
                base,
                ":flat" if flat else ":hierarchy",
                group="baseline",
                setting="no" if flat else "yes",
            )
    else:  # fig5
        name, meta = _run_name(cfg.checkpoint), _upper_level(cfg.checkpoint)
        for size in cfg.region_sizes:
            overrides = {"region_size": int(size)}
            model_cfg, learned = _learned_jobs(
                cfg, cfg.checkpoint, f"helsa:{name}:region{size}", overrides=overrides, meta=meta,
                setting=str(size),
            )  # fmt: skip
            jobs += learned + _baseline_jobs(cfg, model_cfg, f":region{size}", setting=str(size))
    return jobs


def _stored_config(path: str) -> dict[str, Any]:
    """The checkpoint's stored training config (ValueError without one: no networks to rebuild)."""
    from .checkpoints import checkpoint_info

    info = checkpoint_info(path)
    if info["config"] is None:
        raise ValueError(f"checkpoint {path} stores no config: cannot rebuild its networks")
    return info["config"]


def _run_name(path: str) -> str:
    return model_name(path, _stored_config(path))


def _upper_level(path: str, wanted: str | None = None) -> str | None:
    """The upper level replacing the checkpoint's own in its rows with the hierarchy (None: its own):
    `wanted` where that differs from the one it was trained with, else the env's shortest region
    route for a checkpoint trained flat (a flat controller needs one to follow regions)."""
    stored = _stored_config(path)
    own = stored.get("meta_controller", "learned")
    own = None if own == "goal" else own
    if wanted is not None and wanted != own:
        return wanted
    return None if own is not None else "shortest_route"


def _upper_level_note(jobs: Sequence[Job]) -> list[str]:
    """The markdown's note naming the models run under an upper level other than their own."""
    replaced = list(dict.fromkeys(f"{j.label} ({j.meta_controller})" for j in jobs if j.meta_controller))
    if not replaced:
        return []
    return [
        "\nRun here under an upper level other than the one trained with (`meta_controller`): "
        + ", ".join(replaced)
        + "."
    ]


# ------------------------------------------------------------------------------------------ running
def _key(row: dict[str, Any]) -> tuple[str, str, str, str]:
    return (str(row["policy"]), str(row["scale"]), str(row["case"]), str(row["seed"]))


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _append_rows(rows: Sequence[dict[str, Any]], path: Path) -> None:
    new = not path.is_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        if new:
            writer.writeheader()
        writer.writerows(rows)


def reproduce(cfg: DictConfig) -> dict[str, Any]:
    """Run `cfg.table`'s pending cases (those not in ``results.csv`` yet), then write the markdown table
    and the figure; returns ``{"rows", "evaluated", "markdown", "png"}``."""
    jobs = plan(cfg)  # every check before any work
    out = Path(cfg.out_dir) if cfg.out_dir else Path("runs") / "reproduce" / str(cfg.table)
    csv_path = out / "results.csv"
    done = {_key(r) for r in _read_rows(csv_path)}
    pending = []
    for job in jobs:
        for cases, options in job.groups:
            todo = [c for c in cases if (job.label, c.scale, c.name, str(c.seed)) not in done]
            if todo:
                pending.append((job, todo, options))
    workers = int(cfg.workers)
    total = sum(len(todo) for _, todo, _ in pending)
    bar = tqdm(total=total, desc=f"reproduce {cfg.table}", unit="case", disable=not cfg.progress or not total)
    evaluated = 0
    for job, todo, options in pending:
        for start in range(0, len(todo), workers):  # a chunk per round of workers, saved as it ends
            chunk = todo[start : start + workers]
            rows = harness.evaluate(
                chunk, job.policy, options, workers=min(workers, len(chunk)), progress=False
            )
            for row in rows:
                row["policy"] = job.label
            _append_rows(rows, csv_path)
            evaluated += len(rows)
            bar.update(len(rows))
            bar.set_postfix(model=job.label)
    bar.close()
    labels = {job.label for job in jobs}
    rows = [r for r in _read_rows(csv_path) if r["policy"] in labels]
    markdown = MARKDOWN[cfg.table](jobs, rows)
    (out / f"{cfg.table}.md").write_text(markdown)
    png = None
    if cfg.plots:
        png = out / f"{cfg.table}.png"
        PLOTS[cfg.table](jobs, rows, png)
    return {"rows": rows, "evaluated": evaluated, "markdown": markdown, "png": png}


# ------------------------------------------------------------------------------------------ tables
def _means(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    keys = ("success", "average_steps", "makespan", "collisions_agents", "collisions_obstacles")
    out = {k: float(np.nanmean([float(r[k]) for r in rows])) for k in keys}
    out.update(
        as_lb=float(np.nanmean([float(r["average_steps_ratio"]) for r in rows])),
        ms_lb=float(np.nanmean([float(r["makespan_ratio"]) for r in rows])),
        cases=len(rows),
    )
    return out


def _by(rows: Sequence[dict[str, Any]], *keys: str) -> dict[tuple, list[dict[str, Any]]]:
    out: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        out.setdefault(tuple(row[k] for k in keys), []).append(row)
    return out


def _scales(rows: Sequence[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(r["scale"] for r in rows))


def _paper(name: str) -> list[dict[str, str]]:
    text = resources.files("mapf_regions_env").joinpath(f"data/{name}").read_text()
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    return list(csv.DictReader(io.StringIO("\n".join(lines))))


def _side(rows: Sequence[dict[str, Any]]) -> tuple[int, int]:
    h, w, m = rows[0]["map_height"], rows[0]["map_width"], rows[0]["num_agents"]
    return (int(h) if int(h) == int(w) else -1), int(m)


def table2_markdown(jobs: Sequence[Job], rows: Sequence[dict[str, Any]]) -> str:
    """Per scale: each of our models, then the paper's Table II rows for that map size and agents."""
    out = [
        "| scale | model | cases | SR | AS | MS | CA | CO | AS/LB | MS/LB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups = _by(rows, "scale", "policy")
    paper = _paper("paper_table2.csv")
    for scale in _scales(rows):
        for job in jobs:
            group = groups.get((scale, job.label))
            if group:
                m = _means(group)
                out.append(
                    f"| {scale} | {job.label} (ours) | {m['cases']} | {m['success']:.2f} | "
                    f"{m['average_steps']:.2f} | {m['makespan']:.2f} | {m['collisions_agents']:.2f} | "
                    f"{m['collisions_obstacles']:.2f} | {m['as_lb']:.2f} | {m['ms_lb']:.2f} |"
                )
        side, agents = _side([r for r in rows if r["scale"] == scale])
        for p in paper:
            if int(p["map_size"]) == side and int(p["n_agents"]) == agents:
                out.append(
                    f"| {scale} | {p['model']} (paper) | 100 | {p['SR']} | {p['AS']} | {p['MS']} | "
                    f"{p['CA']} | {p['CO']} | | |"
                )
    return "\n".join(out) + "\n"


def table3_markdown(jobs: Sequence[Job], rows: Sequence[dict[str, Any]]) -> str:
    """Per variant and hierarchy (yes / no) and scale: our SR and AS beside the paper's Table III."""
    paper = {(p["method"], p["hierarchy"], int(p["map_size"])): p for p in _paper("paper_table3.csv")}
    out = [
        "| method | hierarchy | scale | model | cases | SR | AS | CA | SR (paper) | AS (paper) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups = _by(rows, "scale", "policy")
    for job in jobs:
        for scale in _scales(rows):
            group = groups.get((scale, job.label))
            if not group:
                continue
            m = _means(group)
            side, _ = _side(group)
            p = paper.get((job.group, job.setting, side), {})
            out.append(
                f"| {job.group} | {job.setting} | {scale} | {job.label} | {m['cases']} | "
                f"{m['success']:.2f} | {m['average_steps']:.2f} | {m['collisions_agents']:.2f} | "
                f"{p.get('SR', '')} | {p.get('AS', '')} |"
            )
    ran = {job.group for job in jobs}
    missing = [name for name in VARIANTS.values() if name not in ran]
    if missing:
        out.append(f"\nNot run (no checkpoint given): {', '.join(missing)}.")
    out += _upper_level_note(jobs)
    return "\n".join(out) + "\n"


def fig5_markdown(jobs: Sequence[Job], rows: Sequence[dict[str, Any]]) -> str:
    """Success rate per region size (rows) and scale (columns); the paper gives Fig. 5 as a plot only."""
    scales = _scales(rows)
    groups = _by(rows, "scale", "policy")
    out = [
        "| region size | model | " + " | ".join(f"SR {s}" for s in scales) + " |",
        "|---|---|" + "---|" * len(scales),
    ]
    for job in jobs:
        cells = []
        for scale in scales:
            group = groups.get((scale, job.label))
            cells.append(f"{_means(group)['success']:.2f}" if group else "")
        out.append(f"| {job.setting} | {job.label} | " + " | ".join(cells) + " |")
    out.append(
        "\nThe paper gives Fig. 5 as a plot without numbers; its finding: the success rate is highest "
        "at the training region size (10) and falls for finer or coarser partitions."
    )
    out += _upper_level_note(jobs)
    return "\n".join(out) + "\n"


MARKDOWN = {"table2": table2_markdown, "table3": table3_markdown, "fig5": fig5_markdown}


# ------------------------------------------------------------------------------------------ figures
def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ValueError(
            "plots=true needs matplotlib: pip install 'helsa-mapf[plots]' (or plots=false)"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def table2_plot(jobs: Sequence[Job], rows: Sequence[dict[str, Any]], path: Path) -> None:
    """SR, AS and CA against the scale for every model, ours solid, the paper's dashed."""
    plt = _pyplot()
    scales = _scales(rows)
    groups = _by(rows, "scale", "policy")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    sides = {s: _side([r for r in rows if r["scale"] == s])[0] for s in scales}
    paper = _paper("paper_table2.csv")
    for ax, (key, title, col) in zip(
        axes, [("success", "SR", "SR"), ("average_steps", "AS", "AS"), ("collisions_agents", "CA", "CA")]
    ):
        for job in jobs:
            ys = [_means(groups[(s, job.label)])[key] if (s, job.label) in groups else np.nan for s in scales]
            ax.plot(range(len(scales)), ys, marker="o", label=f"{job.label} (ours)")
        for model in dict.fromkeys(p["model"] for p in paper):
            by_side = {int(p["map_size"]): float(p[col]) for p in paper if p["model"] == model}
            ys = [by_side.get(sides[s], np.nan) for s in scales]
            if not all(np.isnan(ys)):
                ax.plot(range(len(scales)), ys, linestyle="--", marker="x", label=f"{model} (paper)")
        ax.set_xticks(range(len(scales)), scales, rotation=30)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def table3_plot(jobs: Sequence[Job], rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Grouped bars per scale: SR of each variant with and without the hierarchy (paper hatched)."""
    plt = _pyplot()
    scales = _scales(rows)
    groups = _by(rows, "scale", "policy")
    paper = {(p["method"], p["hierarchy"], int(p["map_size"])): p for p in _paper("paper_table3.csv")}
    fig, axes = plt.subplots(1, len(scales), figsize=(5 * len(scales), 4.5), squeeze=False)
    for ax, scale in zip(axes[0], scales):
        side = _side([r for r in rows if r["scale"] == scale])[0]
        shown = [job for job in jobs if (scale, job.label) in groups]
        x = np.arange(len(shown))
        ours = [_means(groups[(scale, job.label)])["success"] for job in shown]
        theirs = [float(paper.get((j.group, j.setting, side), {}).get("SR", "nan")) for j in shown]
        ax.bar(x - 0.2, ours, 0.4, label="ours")
        ax.bar(x + 0.2, theirs, 0.4, hatch="//", alpha=0.6, label="paper")
        ax.set_xticks(x, [job.label for job in shown], rotation=60, ha="right", fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"SR at {scale}")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig5_plot(jobs: Sequence[Job], rows: Sequence[dict[str, Any]], path: Path) -> None:
    """SR against the region size, one line per scale and model family."""
    plt = _pyplot()
    groups = _by(rows, "scale", "policy")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    families: dict[str, list[Job]] = {}
    for job in jobs:
        families.setdefault(job.label.replace(f":region{job.setting}", ""), []).append(job)
    for scale in _scales(rows):
        for family, members in families.items():
            xs = [int(j.setting) for j in members if (scale, j.label) in groups]
            ys = [_means(groups[(scale, j.label)])["success"] for j in members if (scale, j.label) in groups]
            if xs:
                ax.plot(xs, ys, marker="o", label=f"{family} {scale}")
    ax.set_xlabel("region size")
    ax.set_ylabel("SR")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


PLOTS = {"table2": table2_plot, "table3": table3_plot, "fig5": fig5_plot}


# ------------------------------------------------------------------------------------------ CLI
@hydra.main(config_path=str(conf_dir()), config_name="reproduce", version_base="1.3")
@cli.exits_on_bad_input("helsa_torchrl.reproduce")
def _hydra_main(cfg: DictConfig) -> None:
    plan(cfg)  # checked before any work (reproduce plans again: cheap, reads configs only)
    if cfg.plots:
        _pyplot()
    from .models import set_torch_threads

    set_torch_threads(int(cfg.workers))
    result = reproduce(cfg)
    print(result["markdown"])
    out = Path(cfg.out_dir) if cfg.out_dir else Path("runs") / "reproduce" / str(cfg.table)
    print(f"rows: {out / 'results.csv'} ({result['evaluated']} cases run now)", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> None:
    """``reproduce TABLE [overrides]``: the table name first (checked here), then Hydra overrides."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or "=" in args[0] or args[0].startswith("-"):
        print(f"helsa_torchrl.reproduce: give the table first, one of {list(TABLES)}", file=sys.stderr)
        sys.exit(2)
    table = args.pop(0)
    if table not in TABLES:
        print(f"helsa_torchrl.reproduce: unknown table {table!r}; use one of {list(TABLES)}", file=sys.stderr)
        sys.exit(2)
    sys.argv = [sys.argv[0], f"table={table}", *args]
    cli.run(_hydra_main, "helsa_torchrl.reproduce")


if __name__ == "__main__":
    main()
