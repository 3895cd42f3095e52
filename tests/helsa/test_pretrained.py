"""The shipped checkpoint ``pretrained`` (``src/helsa_torchrl/checkpoints/pretrained.pt``): found by name,
made by ``python -m helsa_torchrl.train +experiment=pretrained`` with that experiment's settings, a small
policy file, and it solves fixed 40x40/8 cases. A missing file fails these tests (it does not skip them).
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from omegaconf import OmegaConf

from helsa_torchrl.checkpoint import checkpoint_info
from helsa_torchrl.checkpoints import DIR, resolve_checkpoint, shipped_checkpoints
from helsa_torchrl.config import config_to_dict, load_config, validate
from helsa_torchrl.models import HELSAPolicy, load_helsa_policy, meta_mode

REPO = Path(__file__).resolve().parents[2]
EXPERIMENT = REPO / "conf" / "experiment" / "pretrained.yaml"
COMMAND = "python -m helsa_torchrl.train +experiment=pretrained"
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


def test_found_by_name_and_a_small_policy_file(info):
    assert "pretrained" in shipped_checkpoints()
    assert resolve_checkpoint("pretrained") == DIR / "pretrained.pt"
    assert info["command"] == COMMAND
    assert info["size_bytes"] <= MAX_BYTES, info["size_bytes"]
    assert info["replay_buffers"] == [] and info["optimizers"] == []
    assert {"actor", "qnet"} <= set(info["modules"])
    policy = load_helsa_policy("pretrained")
    assert isinstance(policy, HELSAPolicy)
    assert policy.meta_mode == meta_mode(load_config(["+experiment=pretrained"]))
    validate(load_config(["checkpoint=pretrained"]))  # the entry points' config check takes the name


def test_config_is_the_composed_experiment(info):
    """Every key conf/experiment/pretrained.yaml sets has its composed value in the stored config."""
    composed = config_to_dict(load_config(["+experiment=pretrained"]))
    keys = leaves(OmegaConf.to_container(OmegaConf.load(EXPERIMENT), resolve=False))
    keys = {key: value for key, value in keys.items() if key.split(".")[0] not in ("defaults", "hydra")}
    assert "name" in keys and info["config"]["name"] == "pretrained"
    wrong = {key: (at(info["config"], key), at(composed, key)) for key in keys}
    wrong = {key: pair for key, pair in wrong.items() if pair[0] != pair[1]}
    assert not wrong, f"stored != composed: {wrong}"


def test_solves_fixed_40x40_cases(info, tmp_path):
    """The README's command on three seeded Table I cases at 40x40/8: the moves are greedy or sampled as
    the stored config documents (eval_greedy), and every case is solved."""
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
    label = "helsa:pretrained" + ("" if info["config"]["eval_greedy"] else ":sampled")
    assert [(row["scale"], row["policy"]) for row in rows] == [("40x40/8", label)] * 3
    assert [float(row["success"]) for row in rows] == [1.0] * 3, rows
