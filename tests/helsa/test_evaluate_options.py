"""`helsa_torchrl.evaluate`'s `instances=DIR` (MovingAI folders) and `decision.shield=pibt` options.

The checkpoint is an untrained smoke model saved in the test: its moves collide often, which is what
the shield has to remove.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from helsa_torchrl.config import load_config, validate
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.evaluate import evaluate_checkpoint
from mapf_regions_env.instances import generate_instance
from mapf_regions_env.movingai import save_movingai

REPO = Path(__file__).resolve().parents[2]
# shared/ beside the checkout (as tests/test_movingai.py looks), or beside the folder of worktrees
_CANDIDATES = [base / "shared" / "data" / "movingai" for base in (REPO.parent, REPO.parent.parent)]
DATA = next((path for path in _CANDIDATES if path.is_dir()), _CANDIDATES[0])


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def instances(tmp_path_factory) -> Path:
    if not DATA.is_dir():
        pytest.skip(f"MovingAI benchmark files not found at {DATA}")
    folder = tmp_path_factory.mktemp("movingai")
    for name in ("random-32-32-20.map", "random-32-32-20-random-1.scen"):
        shutil.copy(DATA / name, folder / name)
    return folder


def run_evaluate(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}
    cmd = [sys.executable, "-m", "helsa_torchrl.evaluate", *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)


def test_instances_run_one_case_per_scen(checkpoint, instances):
    rows, table = evaluate_checkpoint(
        checkpoint, [40], 5, seed=7, instances=instances, instances_agents=4, progress=False
    )
    assert len(rows) == 1  # one .scen in the folder; eval_scales / cases unused
    row = rows[0]
    assert (row["scale"], row["case"], row["seed"]) == ("random-32-32-20/4", "random-32-32-20-random-1", 7)
    assert (row["map_height"], row["map_width"], row["num_agents"]) == (32, 32, 4)
    assert row["policy"] == "helsa:smoke" and row["steps"] <= 205  # 6.4 x 32: the env's limit
    assert "| random-32-32-20/4 | helsa:smoke (ours) | 1 |" in table


def test_suite_runs_the_dense_rows_with_the_suite_summary(checkpoint):
    rows, table = evaluate_checkpoint(checkpoint, [40], 1, seed=3, suite="dense", progress=False)
    assert [r["scale"] for r in rows][:3] == ["random-20x20/32", "random-20x20/64", "maze-21x21/32"]
    assert len(rows) == 8 and all(r["seed"] == 3 and r["policy"] == "helsa:smoke" for r in rows)
    assert table.startswith("| row | model | cases | CSR | ISR |")
    assert "| warehouse-33x46/192 | helsa:smoke | 1 |" in table
    with pytest.raises(ValueError, match="give suite or instances, not both"):
        evaluate_checkpoint(checkpoint, [40], 1, suite="dense", instances="x", progress=False)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda tmp: tmp / "missing", "is not a folder"),
        (lambda tmp: tmp, "holds no .scen files"),
    ],
)
def test_bad_instances_fail_before_any_work(tmp_path, make, message):
    # the checkpoint does not exist either: the folder is checked first
    with pytest.raises(ValueError, match=message):
        evaluate_checkpoint(tmp_path / "none.pt", [40], 1, instances=make(tmp_path), progress=False)


def test_config_checks_shield_and_instances(tmp_path):
    cases = [
        (["decision.shield=cbs"], "decision.shield = 'cbs' \\(must be null or one of \\['pibt'\\]\\)"),
        (["decision.temperature=0"], "decision.temperature = 0.0 \\(must be a finite number > 0\\)"),
        ([f"instances={tmp_path / 'missing'}"], "instances = .*missing' \\(is not a folder\\)"),
        ([f"instances={tmp_path}"], "instances = .* \\(holds no MovingAI .scen files\\)"),
        (["instances_agents=0"], "instances_agents = 0 \\(must be an int >= 1\\)"),
        (["suite=sparse"], "suite = 'sparse' \\(must be one of \\['dense'\\]\\)"),
    ]
    for overrides, message in cases:
        with pytest.raises(ValueError, match=message):
            validate(load_config(["+experiment=smoke", *overrides]))
    with pytest.raises(ValueError, match="shield = 'cbs' \\(must be null or one of \\['pibt'\\]\\)"):
        DecisionRule(shield="cbs")
    with pytest.raises(ValueError, match="rule must be a DecisionRule, got 'pibt'"):
        evaluate_checkpoint(tmp_path / "none.pt", [40], 1, rule="pibt", progress=False)


@pytest.fixture(scope="module")
def crowded(tmp_path_factory) -> Path:
    """An 8x8 map with 6 agents as a MovingAI pair: the untrained actor's moves collide there."""
    folder = tmp_path_factory.mktemp("crowded")
    instance = generate_instance(8, 6, obstacle_density=0.1, seed=3)
    save_movingai(instance, folder / "crowded.map", folder / "crowded.scen")
    return folder


def test_the_pibt_shield_removes_agent_collisions(checkpoint, crowded):
    plain, _ = evaluate_checkpoint(checkpoint, [], 1, instances=crowded, progress=False)
    pibt = DecisionRule(shield="pibt")
    shielded, table = evaluate_checkpoint(checkpoint, [], 1, instances=crowded, rule=pibt, progress=False)
    assert plain[0]["collisions_agents"] > 0  # unshielded, these moves collide
    assert shielded[0]["collisions_agents"] == 0 and shielded[0]["collisions_obstacles"] == 0
    assert shielded[0]["policy"] == "helsa:smoke:pibt-shielded"
    assert "| 8x8/6 | helsa:smoke:pibt-shielded (ours) | 1 |" in table


def test_cli_takes_instances_and_shield(tmp_path, checkpoint):
    save_movingai(generate_instance(8, 2, seed=0), tmp_path / "tiny.map", tmp_path / "tiny.scen")
    proc = run_evaluate(
        f"checkpoint={checkpoint}",
        f"instances={tmp_path}",
        "decision.shield=pibt",
        f"out_dir={tmp_path / 'eval'}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| 8x8/2 | helsa:smoke:pibt-shielded (ours) | 1 |" in proc.stdout
    rows = (tmp_path / "eval" / "results.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("helsa:smoke:pibt-shielded,8x8/2,tiny,")


def test_meta_controller_runs_a_flat_checkpoint_under_the_hierarchy(tmp_path):
    """A flat checkpoint is evaluated flat (the map is one region), or with `meta_controller` under
    the region route, its regions of the checkpoint's region size; a bad name fails with it."""
    import torch

    from helsa_torchrl.checkpoints import save_checkpoint
    from helsa_torchrl.evaluate import checkpoint_policy, option_groups
    from helsa_torchrl.models import build_models
    from mapf_regions_env.evaluate import table_i_cases

    flat = load_config(["+experiment=smoke", "meta_controller=goal"])
    torch.manual_seed(0)
    path = save_checkpoint(
        tmp_path / "flat.pt", modules=build_models(flat).modules(), optimizers={}, counters={}, config=flat
    )
    cases = table_i_cases([40], 1, 1_000_000)
    cfg, factory = checkpoint_policy(path)
    assert factory(seed=0).meta_mode == "goal" and option_groups(cfg, cases)[0][1]["region_size"] == 40
    cfg, factory = checkpoint_policy(path, meta_controller="shortest_route")
    assert factory(seed=0).meta_mode == "shortest_route" and factory.name.endswith(":shortest_route")
    assert option_groups(cfg, cases)[0][1]["region_size"] == flat.env.region_size < 40
    with pytest.raises(ValueError, match="meta_controller must be one of .*got 'oracle'"):
        checkpoint_policy(path, meta_controller="oracle")


def test_the_checkpoints_own_decision_rule_unless_the_command_line_sets_one(tmp_path, monkeypatch):
    """A checkpoint evaluated after training with sampled moves at T 1.5, occupied penalty 6 and the
    no-return rule is evaluated so again; each field given on the command line replaces its stored
    value, and the rule names the policy's rows."""
    import torch

    from helsa_torchrl import evaluate as ev
    from helsa_torchrl.checkpoints import save_checkpoint
    from helsa_torchrl.models import build_models

    rule = ["decision.greedy=false", "decision.temperature=1.5", "decision.occupied_penalty=6"]
    smoke = load_config(["+experiment=smoke", *rule, "decision.no_return=true"])
    torch.manual_seed(0)
    modules = build_models(smoke).modules()
    path = save_checkpoint(tmp_path / "rule.pt", modules=modules, optimizers={}, counters={}, config=smoke)
    stored = DecisionRule(greedy=False, temperature=1.5, occupied_penalty=6.0, no_return=True)
    assert ev.checkpoint_rule(path) == stored == ev.checkpoint_rule(path, temperature=None)
    assert ev.checkpoint_rule(path, occupied_penalty=0) == DecisionRule(False, 1.5, 0.0, True)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['temp'\]"):
        ev.checkpoint_rule(path, temp=2.0)
    monkeypatch.setattr(ev, "_command_line_keys", lambda: {"checkpoint": str(path)})
    assert ev._rule(load_config([f"checkpoint={path}"])) == stored
    _, factory = ev.checkpoint_policy(path, rule=stored)
    assert factory.name == "helsa:smoke:sampled-T1.5:occupied-6:no-return" and factory.rule == stored
    assert factory(seed=0).rule == stored
    keys = {"decision.occupied_penalty": "0", "decision.greedy": "true", "decision.no_return": "false"}
    monkeypatch.setattr(ev, "_command_line_keys", lambda: keys)
    given = load_config([f"checkpoint={path}", *(f"{key}={value}" for key, value in keys.items())])
    assert ev._rule(given) == DecisionRule(
        greedy=True, temperature=1.5, occupied_penalty=0.0, no_return=False
    )
    # a file written before the decision group keeps its rule (the root eval_* keys move into it)
    legacy = {k: v for k, v in OmegaConf.to_container(smoke).items() if k != "decision"}
    legacy.update(eval_greedy=False, eval_temperature=1.5, eval_occupied_penalty=6.0, eval_no_return=True)
    legacy["shield"] = None
    old = save_checkpoint(tmp_path / "old.pt", modules=modules, optimizers={}, counters={}, config=legacy)
    assert ev.checkpoint_rule(old) == stored
    assert ev.config_from_dict(legacy).decision == OmegaConf.create(stored.as_dict())
