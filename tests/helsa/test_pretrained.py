"""The shipped checkpoints (``src/helsa_torchrl/checkpoints/``): ``pretrained`` (both levels learned,
the model to use), ``pretrained_flat`` (the controller trained and run flat) and Table III's variants
``variant_coma`` / ``variant_coma_comm``. Each is found by name, listed by ``python -m
helsa_torchrl.checkpoints`` with its role, a small policy file whose stored config is what its
registered recipe composes, and the learned ones solve fixed 40x40/8 cases; the names before 0.2.0
fail in one line naming the new one. A missing file fails these tests (it does not skip them).
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from omegaconf import OmegaConf

from helsa_torchrl.checkpoints import (
    DIR,
    RENAMED,
    SHIPPED,
    checkpoint_info,
    resolve_checkpoint,
    shipped_checkpoints,
)
from helsa_torchrl.config import config_to_dict, load_config, validate
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.evaluate import checkpoint_rule
from helsa_torchrl.models import build_models
from helsa_torchrl.policies import HELSAPolicy, load_helsa_policy

REPO = Path(__file__).resolve().parents[2]
EXPERIMENT = REPO / "conf" / "experiment" / "{}.yaml"
RECIPE = "python -m helsa_torchrl.train +experiment={}"
# name -> (model.comm, the upper level it was trained under)
SHIPPED_MODULES = {
    "pretrained": ("attention", "learned"),
    "pretrained_flat": ("attention", "goal"),
    "variant_coma": ("none", "shortest_route"),
    "variant_coma_comm": ("mean", "shortest_route"),
}
# the run name each file records (its command is history: the experiment's name when it was made)
RECORDED = {
    "pretrained": "pretrained_helsa",
    "pretrained_flat": "pretrained",
    "variant_coma": "pretrained_route_coma",
    "variant_coma_comm": "pretrained_route_coma_comm",
}
MAX_TOTAL_BYTES = 5 * 10**6  # the weights in the wheel, all files together
CASES_SEED = 1_000_000  # Table I cases 0..2 at 40x40/8 (the evaluation seeds, not training episodes)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}


def leaves(tree: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted key -> value of every leaf a YAML mapping sets (lists are leaves)."""
    if not isinstance(tree, dict):
        return {prefix[:-1]: tree}
    out: dict[str, Any] = {}
    for key, value in tree.items():
        out.update(leaves(value, f"{prefix}{key}."))
    return out


def at(tree: dict[str, Any], dotted: str) -> Any:
    for key in dotted.split("."):
        tree = tree[key]
    return tree


def experiment_keys(name: str) -> set[str]:
    """The dotted keys conf/experiment/<name>.yaml sets, and those of the experiments it inherits."""
    tree = OmegaConf.to_container(OmegaConf.load(str(EXPERIMENT).format(name)), resolve=False)
    keys = {key for key in leaves(tree) if key.split(".")[0] not in ("defaults", "hydra")}
    for parent in tree.get("defaults", []):
        if isinstance(parent, str) and parent != "_self_":
            keys |= experiment_keys(parent)
    return keys


def recipe_experiment(name: str) -> str:
    """The experiment of the registered recipe (``python -m helsa_torchrl.train +experiment=X``)."""
    match = re.fullmatch(re.escape(RECIPE.format("")) + r"(\w+)", SHIPPED[name].recipe)
    assert match, SHIPPED[name].recipe
    return match.group(1)


def assert_solves_fixed_cases(name: str, rule: DecisionRule, label: str, **kwargs: Any) -> None:
    """Three seeded Table I cases at 40x40/8, decided by `rule`: rows labelled `label`, all solved."""
    from helsa_torchrl.evaluate import evaluate_checkpoint

    rows, _ = evaluate_checkpoint(name, [40], 3, seed=CASES_SEED, progress=False, rule=rule, **kwargs)
    assert {row["policy"] for row in rows} == {label}
    assert [float(row["success"]) for row in rows] == [1.0] * 3, rows


def test_the_registry_names_every_shipped_file_and_they_fit_in_5_mb():
    assert shipped_checkpoints() == sorted(SHIPPED) == sorted(SHIPPED_MODULES)
    sizes = [checkpoint_info(name)["size_bytes"] for name in shipped_checkpoints()]
    assert sum(sizes) <= MAX_TOTAL_BYTES, sizes
    assert not set(RENAMED) & set(shipped_checkpoints())


def test_cli_prints_every_shipped_file_and_nothing_else():
    """``python -m helsa_torchrl.checkpoints``: a row per file with its role, recipe, the command and
    commit the file records, its size and its figures, as the registry and the file say."""
    proc = subprocess.run(
        [sys.executable, "-m", "helsa_torchrl.checkpoints"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr[-2000:]
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| ") and "---" not in line]
    header, rows = rows[0], rows[1:]
    assert header.split(" | ")[:3] == ["| name", "role", "recipe"]
    cells = {row.split(" | ")[0][2:]: row.strip("| ").split(" | ") for row in rows}
    assert sorted(cells) == shipped_checkpoints()
    for name, (_, role, recipe, made, size, figures) in cells.items():
        info = checkpoint_info(name)
        assert role == SHIPPED[name].role and figures == SHIPPED[name].figures
        assert recipe == f"`{SHIPPED[name].recipe}`"
        assert made == f"`{info['command']}` @ {info['git_commit'][:7]}"
        assert size == f"{info['size_bytes'] / 1e6:.2f} MB"
    assert f"{len(cells)} files, " in proc.stdout


@pytest.mark.parametrize("name", sorted(SHIPPED_MODULES))
def test_each_is_a_small_policy_file_made_as_recorded_and_its_recipe_composes_its_config(name):
    """Found by name, a policy file (no optimizer, no replay buffer) that records its command; its
    modules as the recipe builds them; every key the recipe's experiment (or a parent) sets has that
    value in the stored config, but the run name and, for ``pretrained``, the controller it was trained
    above, both recorded under their names of before 0.2.0."""
    info = checkpoint_info(name)
    assert resolve_checkpoint(name) == DIR / f"{name}.pt"
    assert info["command"] == RECIPE.format(RECORDED[name]) and info["config"]["name"] == RECORDED[name]
    assert re.fullmatch(r"[0-9a-f]{40}", info["git_commit"])
    assert info["replay_buffers"] == [] and info["optimizers"] == []
    experiment = recipe_experiment(name)
    assert experiment == name  # each recipe is named by what it makes
    composed = load_config([f"+experiment={experiment}"])
    assert (composed.model.comm, composed.meta_controller) == SHIPPED_MODULES[name]
    stored = info["config"]  # in today's keys (`legacy.migrate_config`)
    assert (stored["model"]["comm"], stored["meta_controller"]) == SHIPPED_MODULES[name]
    history = {"name"} | ({"lower_checkpoint"} if name == "pretrained" else set())
    wanted = config_to_dict(composed)
    wrong = {key: (at(stored, key), at(wanted, key)) for key in experiment_keys(experiment) - history}
    wrong = {key: pair for key, pair in wrong.items() if pair[0] != pair[1]}
    assert not wrong, f"stored != composed: {wrong}"
    actor = torch.load(resolve_checkpoint(name), map_location="cpu", weights_only=True)["modules"]["actor"]
    built = build_models(composed).modules()["actor"].state_dict()
    assert {k: tuple(v.shape) for k, v in actor.items()} == {k: tuple(v.shape) for k, v in built.items()}
    assert isinstance(load_helsa_policy(name), HELSAPolicy)


def test_checkpoint_pretrained_is_the_model_with_both_levels_learned():
    """``pretrained``: the IQL upper level trained above a frozen imitated controller (no lower-level
    update), decided by its Q network with the no-return rule stored as its decision rule; the name
    resolves in every entry point's config check, and it solves fixed 40x40/8 cases so."""
    info = checkpoint_info("pretrained")
    cfg = info["config"]
    assert cfg["meta_controller"] == "learned" and "hierarchy" not in cfg  # read in today's keys
    assert cfg["lower_checkpoint"] == "pretrained_route"  # recorded: its own controller, shipped before 0.2.0
    assert info["counters"]["upper_updates"] > 0 and info["counters"]["lower_updates"] == 0
    assert {"actor", "qnet"} <= set(info["modules"])
    rule = checkpoint_rule("pretrained")
    assert rule == DecisionRule(greedy=False, temperature=1.0, occupied_penalty=6.0, no_return=True)
    policy = load_helsa_policy("pretrained")  # its own rule
    assert policy.meta_mode == "learned" == load_config(["+experiment=pretrained"]).meta_controller
    assert policy.rule == rule
    for key in ("checkpoint", "lower_checkpoint"):
        validate(load_config([f"{key}=pretrained", "+experiment=pretrained"]))
    assert_solves_fixed_cases("pretrained", rule, "helsa:pretrained:sampled:occupied-6:no-return")


def test_pretrained_controller_runs_alone_under_the_shortest_route():
    """The controller of ``pretrained`` under the env's shortest region route (what ``pretrained_route``
    was before 0.2.0: the same weights), decided by its stored rule but the no-return one (a rule for
    the learned upper level), solves the fixed cases."""
    from helsa_torchrl.evaluate import checkpoint_policy

    rule = checkpoint_rule("pretrained")
    _, factory = checkpoint_policy("pretrained", meta_controller="shortest_route", rule=rule)
    label = "helsa:pretrained:sampled:occupied-6:shortest_route"  # no-return: for a learned upper level
    assert (factory.name, factory.rule.no_return, factory.meta_controller) == (label, False, "shortest_route")
    assert factory().meta_mode == "shortest_route"
    assert_solves_fixed_cases("pretrained", rule, label, meta_controller="shortest_route")


@pytest.mark.parametrize(("old", "new"), sorted(RENAMED.items()))
def test_a_name_of_before_0_2_0_fails_in_one_line_naming_what_it_became(old, new, tmp_path):
    """Every reader, the config check and reproduce's: ``FIELD = 'OLD' ...`` naming the new name."""
    target = re.search(r"'(\w+)'", new).group(1)
    assert target in shipped_checkpoints()
    checks = [
        ("checkpoint", lambda: resolve_checkpoint(old)),
        ("checkpoint", lambda: checkpoint_info(old)),
        ("checkpoint", lambda: load_helsa_policy(old)),
        ("checkpoint", lambda: validate(load_config([f"checkpoint={old}"]))),
        ("lower_checkpoint", lambda: validate(load_config([f"lower_checkpoint={old}"]))),
    ]
    for field, call in checks:
        with pytest.raises(ValueError) as info:
            call()
        message = str(info.value)
        assert message == f"{field} = {old!r} {new}" and "\n" not in message
        assert "0.2.0" in message and f"'{target}'" in message


def test_reproduce_defaults_to_the_shipped_checkpoints():
    """``table2`` / ``fig5`` run ``pretrained`` (``table2`` with ``pretrained_flat`` beside it), each by
    its own rule; ``table3`` the two variants under their own route and ``pretrained``'s controller
    under the same route (in place of its learned upper level), with no checkpoint on the command line."""
    from helsa_torchrl.reproduce import VARIANTS as KEYS
    from helsa_torchrl.reproduce import plan

    cfg = load_config(["table=table3", "scales=[40]", "cases=1", "baselines=[]"], config_name="reproduce")
    assert dict(cfg.checkpoints) == {
        "coma": "variant_coma",
        "coma_comm": "variant_coma_comm",
        "coma_comm_attention": "pretrained",
    }
    # each by its own rule (the no-return rule of `pretrained`'s learned upper level applies to none)
    assert {checkpoint_rule(name, no_return=False).label() for name in cfg.checkpoints.values()} == {
        ":sampled:occupied-6"
    }
    meta = {"coma": None, "coma_comm": None, "coma_comm_attention": "shortest_route"}
    assert [(job.label, job.meta_controller) for job in plan(cfg)] == [
        (f"{method}:{setting}:sampled:occupied-6", meta[key] if setting == "hierarchy" else None)
        for key, method in KEYS.items()
        for setting in ("hierarchy", "flat")
    ]
    helsa = "helsa:pretrained" + checkpoint_rule("pretrained").label()
    assert helsa == "helsa:pretrained:sampled:occupied-6:no-return"
    first = {"table2": helsa, "fig5": "helsa:pretrained:region6:sampled:occupied-6:no-return"}
    for table, label in first.items():  # under its own (learned) upper level
        cfg = load_config([f"table={table}", "scales=[40]", "baselines=[]"], config_name="reproduce")
        assert cfg.checkpoint == "pretrained"
        assert (plan(cfg)[0].label, plan(cfg)[0].meta_controller) == (label, None)
    cfg = load_config(["table=table2", "scales=[40]", "baselines=[]"], config_name="reproduce")
    assert list(cfg.compare) == ["pretrained_flat"]
    flat = "helsa:pretrained_flat" + checkpoint_rule("pretrained_flat").label()
    assert [job.label for job in plan(cfg)] == [helsa, flat]


def test_the_readme_command_solves_fixed_40x40_cases_with_clean_output(tmp_path):
    """``python -m helsa_torchrl.evaluate checkpoint=pretrained`` on three seeded Table I cases at
    40x40/8: the stored decision rule, every case solved, no warning and no empty progress bar."""
    proc = subprocess.run(
        [sys.executable, "-m", "helsa_torchrl.evaluate", "checkpoint=pretrained", "eval_scales=[40]"]
        + ["eval_cases=3", f"eval_seed={CASES_SEED}", "eval_workers=1", f"out_dir={tmp_path / 'eval'}"]
        + [f"hydra.run.dir={tmp_path / 'hydra'}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env=ENV,  # 8 agents: one thread, however loaded the machine
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    output = proc.stdout + proc.stderr
    assert not re.search(r"warning", output, re.IGNORECASE) and "0frame" not in output, output[-3000:]
    with open(tmp_path / "eval" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    label = "helsa:pretrained:sampled:occupied-6:no-return"
    assert [(row["scale"], row["policy"]) for row in rows] == [("40x40/8", label)] * 3
    assert [float(row["success"]) for row in rows] == [1.0] * 3, rows
