"""The shipped checkpoint ``pretrained`` (``src/helsa_torchrl/checkpoints/pretrained.pt``): found by name,
made by ``python -m helsa_torchrl.train +experiment=pretrained`` with that experiment's settings, a small
policy file, and it solves fixed 40x40/8 cases. Its Table III variants ``pretrained_coma`` and
``pretrained_coma_comm`` likewise, and ``pretrained_route`` with its variants ``pretrained_route_coma``
and ``pretrained_route_coma_comm`` (imitated under the region route): each made by its
``+experiment=`` command with its lower-level modules; the latter three are the default checkpoints of
``helsa_torchrl.reproduce``. A missing file fails these tests (it does not skip them).
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from omegaconf import OmegaConf

from helsa_torchrl.checkpoint import checkpoint_info
from helsa_torchrl.checkpoints import DIR, resolve_checkpoint, shipped_checkpoints
from helsa_torchrl.config import config_to_dict, load_config, validate
from helsa_torchrl.evaluate import decoding_suffix, stored_decoding
from helsa_torchrl.models import HELSAPolicy, build_models, load_helsa_policy, meta_mode

REPO = Path(__file__).resolve().parents[2]
EXPERIMENT = REPO / "conf" / "experiment" / "{}.yaml"
COMMAND = "python -m helsa_torchrl.train +experiment={}"
# the shipped Table III variants: name -> (model.comm, model.attention)
VARIANTS = {
    "pretrained_coma": (False, False),
    "pretrained_coma_comm": (True, False),
    "pretrained": (True, True),
}
# the same variants imitated under the hierarchy (Table III's defaults)
ROUTE_VARIANTS = {
    "pretrained_route_coma": (False, False),
    "pretrained_route_coma_comm": (True, False),
    "pretrained_route": (True, True),
}
MAX_BYTES = 10 * 2**20  # 10 MiB
CASES_SEED = 1_000_000  # Table I cases 0..2 at 40x40/8 (the evaluation seeds, not training episodes)


@pytest.fixture(scope="module")
def info() -> dict[str, Any]:
    return checkpoint_info("pretrained")  # ValueError naming the shipped names while the file is missing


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


def shipped_policy_info(name: str) -> dict[str, Any]:
    """`checkpoint_info(name)` of a shipped file, after asserting its provenance: found by name, made by
    its recorded command, a small policy file (no replay buffer, no optimizer state)."""
    info = checkpoint_info(name)
    assert name in shipped_checkpoints() and resolve_checkpoint(name) == DIR / f"{name}.pt"
    assert info["command"] == COMMAND.format(name)
    assert info["size_bytes"] <= MAX_BYTES, info["size_bytes"]
    assert info["replay_buffers"] == [] and info["optimizers"] == []
    return info


def assert_solves_fixed_cases(name: str, rule: dict[str, Any], label: str) -> None:
    """Three seeded Table I cases at 40x40/8, decided by `rule`: rows labelled `label`, all solved."""
    from helsa_torchrl.evaluate import evaluate_checkpoint

    rows, _ = evaluate_checkpoint(name, [40], 3, seed=CASES_SEED, progress=False, **rule)
    assert {row["policy"] for row in rows} == {label}
    assert [float(row["success"]) for row in rows] == [1.0] * 3, rows


def test_found_by_name_and_a_small_policy_file(info):
    assert shipped_policy_info("pretrained") == info
    assert {"actor", "qnet"} <= set(info["modules"])
    policy = load_helsa_policy("pretrained")
    assert isinstance(policy, HELSAPolicy)
    assert policy.meta_mode == meta_mode(load_config(["+experiment=pretrained"]))
    validate(load_config(["checkpoint=pretrained"]))  # the entry points' config check takes the name


def experiment_keys(name: str) -> set[str]:
    """The dotted keys conf/experiment/<name>.yaml sets, and those of the experiments it inherits."""
    tree = OmegaConf.to_container(OmegaConf.load(str(EXPERIMENT).format(name)), resolve=False)
    keys = {key for key in leaves(tree) if key.split(".")[0] not in ("defaults", "hydra")}
    for parent in tree.get("defaults", []):
        if isinstance(parent, str) and parent != "_self_":
            keys |= experiment_keys(parent)
    return keys


@pytest.mark.parametrize("name", [*VARIANTS, *ROUTE_VARIANTS, "pretrained_helsa"])
def test_config_is_the_composed_experiment(name):
    """Every key conf/experiment/<name>.yaml (or its parent) sets has its composed value in the stored
    config."""
    stored = checkpoint_info(name)["config"]
    composed = config_to_dict(load_config([f"+experiment={name}"]))
    keys = experiment_keys(name)
    assert "name" in keys and stored["name"] == name
    wrong = {key: (at(stored, key), at(composed, key)) for key in keys}
    wrong = {key: pair for key, pair in wrong.items() if pair[0] != pair[1]}
    assert not wrong, f"stored != composed: {wrong}"


@pytest.mark.parametrize(("name", "modules"), [*VARIANTS.items(), *ROUTE_VARIANTS.items()])
def test_each_table3_variant_is_a_small_policy_file_of_its_modules(name, modules):
    """Shipped by name, made by its recorded command, comm / attention as its experiment sets them, the
    actor's parameters exactly those the composed config builds, and it loads as a policy."""
    info = shipped_policy_info(name)
    composed = load_config([f"+experiment={name}"])
    assert (composed.model.comm, composed.model.attention) == modules
    assert (info["config"]["model"]["comm"], info["config"]["model"]["attention"]) == modules
    # trained flat (a departure from the paper's Table III), or imitated under the region route
    assert info["config"]["hierarchy"] is (name in ROUTE_VARIANTS)
    stored = torch.load(resolve_checkpoint(name), map_location="cpu", weights_only=False)["modules"]["actor"]
    built = build_models(composed).modules()["actor"].state_dict()
    assert {k: tuple(v.shape) for k, v in stored.items()} == {k: tuple(v.shape) for k, v in built.items()}
    assert isinstance(load_helsa_policy(name), HELSAPolicy)


def test_reproduce_defaults_to_the_shipped_checkpoints():
    """`reproduce table3` runs the three shipped variants imitated under the hierarchy (each under its
    own route; the flat-trained ones, given, under the shortest route), `table2` / `fig5` the main
    checkpoint (`pretrained_route`, and `table2` the flat `pretrained` and `pretrained_helsa` beside
    it), with no checkpoint on the command line."""
    from helsa_torchrl.reproduce import VARIANTS as KEYS
    from helsa_torchrl.reproduce import plan

    cfg = load_config(["table=table3", "scales=[40]", "cases=1", "baselines=[]"], config_name="reproduce")
    assert dict(cfg.checkpoints) == dict(zip(KEYS, ROUTE_VARIANTS))
    jobs = plan(cfg)
    rule = {key: decoding_suffix(**stored_decoding(name)) for key, name in cfg.checkpoints.items()}
    assert [(job.label, job.meta_controller) for job in jobs] == [
        (f"{method}:{setting}{rule[key]}", None)  # each decided by its own rule, under its own route
        for key, method in KEYS.items()
        for setting in ("hierarchy", "flat")
    ]
    flat = [f"checkpoints.{key}={name}" for key, name in zip(KEYS, VARIANTS)]  # the flat-trained ones
    cfg = load_config(
        ["table=table3", "scales=[40]", "cases=1", "baselines=[]", *flat], config_name="reproduce"
    )
    assert [job.meta_controller for job in plan(cfg)] == ["shortest_route", None] * 3
    assert set(rule.values()) == {":sampled:occupied-6"}  # the pretrained recipe's
    route = "helsa:pretrained_route" + decoding_suffix(**stored_decoding("pretrained_route"))
    for table in ("table2", "fig5"):
        cfg = load_config([f"table={table}", "scales=[40]", "baselines=[]"], config_name="reproduce")
        assert cfg.checkpoint == "pretrained_route"
        assert plan(cfg)[0].label.startswith("helsa:pretrained_route")
    # table2: the main checkpoint under the hierarchy, then the flat one and the one with both levels
    # learned beside it (`compare`)
    cfg = load_config(["table=table2", "scales=[40]", "baselines=[]"], config_name="reproduce")
    assert list(cfg.compare) == ["pretrained", "pretrained_helsa"]
    flat = "helsa:pretrained" + decoding_suffix(**stored_decoding("pretrained"))
    helsa = "helsa:pretrained_helsa" + decoding_suffix(**stored_decoding("pretrained_helsa"))
    assert [job.label for job in plan(cfg)] == [route, flat, helsa]
    assert helsa.endswith(":no-return")


def test_solves_fixed_40x40_cases(info, tmp_path):
    """The README's command on three seeded Table I cases at 40x40/8: the moves are decided by the rule
    the stored config documents (eval_greedy, eval_temperature, eval_occupied_penalty), and every case
    is solved."""
    proc = subprocess.run(
        [sys.executable, "-m", "helsa_torchrl.evaluate", "checkpoint=pretrained", "eval_scales=[40]"]
        + ["eval_cases=3", f"eval_seed={CASES_SEED}", "eval_workers=1", f"out_dir={tmp_path / 'eval'}"]
        + [f"hydra.run.dir={tmp_path / 'hydra'}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},  # 8 agents: one thread, however loaded the machine
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(tmp_path / "eval" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    composed = load_config(["+experiment=pretrained"])  # the decision rule the experiment documents
    rule = {
        "greedy": composed.eval_greedy,
        "temperature": composed.eval_temperature,
        "occupied_penalty": composed.eval_occupied_penalty,
        "no_return": composed.eval_no_return,
    }
    assert stored_decoding("pretrained") == rule
    label = "helsa:pretrained" + decoding_suffix(**rule)
    assert [(row["scale"], row["policy"]) for row in rows] == [("40x40/8", label)] * 3
    assert [float(row["success"]) for row in rows] == [1.0] * 3, rows


def test_route_checkpoint_is_imitated_and_run_under_the_region_route():
    """``pretrained_route``: made by its recorded command, a small policy file of the main model trained
    with the hierarchy (the shortest region route sets the subgoals; no learned upper level) whose DAgger
    rounds the actor drove with its evaluation rule, that runs
    under that route and solves fixed 40x40/8 cases there with its own decision rule."""
    name = "pretrained_route"
    cfg = shipped_policy_info(name)["config"]
    assert (cfg["hierarchy"], cfg["meta_controller"]) == (True, "shortest_route")
    assert cfg["algorithm"]["imitation"]["dagger_driver"] == "eval"  # DAgger drove as evaluated
    model = cfg["model"]
    assert (model["comm"], model["attention"], model["intent_marks"]) == (True, True, True)
    rule = stored_decoding(name)
    assert load_helsa_policy(name, **rule).meta_mode == "shortest_route"
    assert_solves_fixed_cases(name, rule, "helsa:pretrained_route" + decoding_suffix(**rule))


def test_helsa_checkpoint_learns_the_upper_level_above_the_frozen_route_controller():
    """``pretrained_helsa`` (both levels learned, as the paper's HELSA): made by its recorded command, a
    small policy file whose actor is `pretrained_route`'s, weight for weight (frozen while the upper
    level trained), whose IQL upper level decides the subgoals with the no-return rule stored as its
    decision rule, and which solves fixed 40x40/8 cases so."""
    name = "pretrained_helsa"
    info = shipped_policy_info(name)
    cfg = info["config"]
    assert (cfg["hierarchy"], cfg["meta_controller"], cfg["lower_checkpoint"]) == (
        True,
        "learned",
        "pretrained_route",
    )
    assert info["counters"]["upper_updates"] > 0 and info["counters"]["lower_updates"] == 0
    actor, lower = (
        torch.load(resolve_checkpoint(n), map_location="cpu", weights_only=False)["modules"]["actor"]
        for n in (name, cfg["lower_checkpoint"])
    )
    assert actor.keys() == lower.keys() and all(torch.equal(actor[k], lower[k]) for k in actor)
    rule = stored_decoding(name)
    assert rule == {"greedy": False, "temperature": 1.0, "occupied_penalty": 6.0, "no_return": True}
    policy = load_helsa_policy(name, **rule)
    assert policy.meta_mode == "learned" and policy.no_return
    assert_solves_fixed_cases(name, rule, "helsa:pretrained_helsa:sampled:occupied-6:no-return")
