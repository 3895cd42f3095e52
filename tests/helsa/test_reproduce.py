"""`helsa_torchrl.reproduce`: each table on a tiny setting (2 cases, one scale), resume, early errors.

The checkpoint is an untrained smoke model saved in the test (the rows' values do not matter here,
their number, labels and the paper's rows beside them do).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

from helsa_torchrl.config import load_config  # noqa: E402
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.reproduce import plan, reproduce, table3_markdown  # noqa: E402
from mapf_regions_env.instances import generate_instance  # noqa: E402
from mapf_regions_env.movingai import save_movingai  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ONLY_COMA = ("checkpoints.coma_comm=null", "checkpoints.coma_comm_attention=null")  # not the shipped ones


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """Two 8x8 MovingAI cases of 3 agents: short episodes where the paper's scales are not needed."""
    folder = tmp_path_factory.mktemp("tiny")
    for k in range(2):
        save_movingai(generate_instance(8, 3, seed=k), folder / f"tiny{k}.map", folder / f"tiny{k}.scen")
    return folder


@pytest.fixture(scope="module")
def flat_checkpoint(tmp_path_factory):
    """An untrained smoke checkpoint trained flat (meta_controller=goal), like the shipped ones."""
    import torch

    from helsa_torchrl.checkpoints import save_checkpoint
    from helsa_torchrl.models import build_models

    smoke = load_config(["+experiment=smoke", "meta_controller=goal", "name=smoke_flat", "env.region_size=4"])
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("flat") / "untrained_flat.pt"
    return save_checkpoint(
        path, modules=build_models(smoke).modules(), optimizers={}, counters={}, config=smoke
    )


def config(table: str, out: Path, *overrides: str):
    """The reproduce config of a tiny run; no `compare` checkpoints (the shipped flat one by default)
    unless given."""
    compare = [] if any(o.startswith("compare=") for o in overrides) else ["compare=[]"]
    return load_config(
        [f"table={table}", f"out_dir={out}", "scales=[40]", "progress=false", *compare, *overrides],
        config_name="reproduce",
    )


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width >= 400 and height >= 300


def test_table2_writes_rows_the_paper_beside_ours_and_resumes(tmp_path, checkpoint, flat_checkpoint):
    out = tmp_path / "t2"
    args = (f"checkpoint={checkpoint}", f"compare=[{flat_checkpoint}]", "baselines=[greedy]")
    first = reproduce(config("table2", out, *args, "cases=1"))
    assert first["evaluated"] == 3  # the checkpoint, the compared one and greedy, one case each
    result = reproduce(config("table2", out, *args, "cases=2"))
    assert result["evaluated"] == 3  # resumed: only the second case of each model ran
    rows = result["rows"]
    assert sorted((r["policy"], r["seed"]) for r in rows) == [
        ("greedy", "1000000"),
        ("greedy", "1000001"),
        ("helsa:smoke", "1000000"),
        ("helsa:smoke", "1000001"),
        ("helsa:smoke_flat", "1000000"),
        ("helsa:smoke_flat", "1000001"),
    ]
    assert {r["scale"] for r in rows} == {"40x40/8"} and "average_steps_ratio" in rows[0]
    jobs = {job.label: job for job in plan(config("table2", out, *args))}
    # each checkpoint in its own settings: the compared one flat (one region), the baselines the main one's
    assert [opts["region_size"] for _, opts in jobs["helsa:smoke_flat"].groups] == [40]
    assert [opts["region_size"] for _, opts in jobs["greedy"].groups] == [8]  # the smoke regions
    md = (out / "table2.md").read_text()
    assert "| 40x40/8 | helsa:smoke (ours) | 2 |" in md and "| 40x40/8 | greedy (ours) | 2 |" in md
    assert "| 40x40/8 | helsa:smoke_flat (ours) | 2 |" in md
    assert "| 40x40/8 | HELSA (paper) | 100 | 1.0 | 29.71 | 52.29 | 0.21 | 0.0 |" in md
    assert "| 40x40/8 | DHC (paper) | 100 |" in md
    assert_png(out / "table2.png")
    assert (
        reproduce(config("table2", out, f"checkpoint={checkpoint}", "cases=2", "baselines=[greedy]"))[
            "evaluated"
        ]
        == 0
    )


def test_table3_runs_each_variant_with_and_without_the_hierarchy(tmp_path, checkpoint, tiny):
    out = tmp_path / "t3"
    result = reproduce(
        config(
            "table3", out, f"checkpoints.coma={checkpoint}", *ONLY_COMA, f"instances={tiny}", "baselines=[]"
        )
    )
    assert result["evaluated"] == 4
    labels = sorted({r["policy"] for r in result["rows"]})
    assert labels == ["COMA:flat", "COMA:hierarchy"]
    md = result["markdown"]
    assert (
        "| COMA | yes | 8x8/3 | COMA:hierarchy | 2 |" in md and "| COMA | no | 8x8/3 | COMA:flat | 2 |" in md
    )
    assert "Not run (no checkpoint given): COMA+Comm, COMA+Comm+Attention." in md
    assert_png(out / "table3.png")
    # the paper's Table III values join our rows of the same map size (from 80x80 on)
    bigger = dict(scale="80x80/32", map_height="80", map_width="80", num_agents="32")
    at_80 = [{**r, **bigger} for r in result["rows"]]
    jobs = plan(config("table3", out, f"checkpoints.coma={checkpoint}", *ONLY_COMA, "baselines=[]"))
    md80 = table3_markdown(jobs, at_80)
    assert "| COMA | yes | 80x80/32 | COMA:hierarchy | 2 |" in md80 and md80.count("| 0.95 | 96.30 |") == 1
    assert "| 0.90 | 139.13 |" in md80  # COMA without the hierarchy at 80


def test_a_flat_checkpoint_runs_its_hierarchy_rows_under_the_shortest_route(tmp_path, flat_checkpoint, tiny):
    """Table III and Fig. 5 on a flat-trained checkpoint: the hierarchy rows replace the upper level by
    the env's shortest region route (regions of env.region_size), the flat rows keep one region."""
    out = tmp_path / "t3flat"
    args = ("table3", out, f"checkpoints.coma={flat_checkpoint}", *ONLY_COMA, f"instances={tiny}")
    jobs = {job.label: job for job in plan(config(*args))}
    hier, flat = jobs["COMA:hierarchy"], jobs["COMA:flat"]
    assert (hier.meta_controller, flat.meta_controller) == ("shortest_route", None)
    assert hier.policy.meta_controller == "shortest_route" and flat.policy.meta_controller == "goal"
    assert [opts["region_size"] for _, opts in hier.groups] == [4]  # the checkpoint's regions
    assert [opts["region_size"] for _, opts in flat.groups] == [8]  # the whole 8x8 map
    assert jobs["greedy:hierarchy"].meta_controller is None  # baselines follow the env's route anyway
    result = reproduce(config(*args, "baselines=[]"))
    assert result["evaluated"] == 4
    note = "Run here under an upper level other than the one trained with (`meta_controller`): "
    note += "COMA:hierarchy (shortest_route)."
    assert note in result["markdown"]
    fig5 = plan(
        config("fig5", out, f"checkpoint={flat_checkpoint}", f"instances={tiny}", "region_sizes=[2,8]")
    )
    learned = [job for job in fig5 if job.learned]
    assert [(j.label, j.meta_controller) for j in learned] == [
        ("helsa:smoke_flat:region2", "shortest_route"),
        ("helsa:smoke_flat:region8", "shortest_route"),
    ]
    assert [j.groups[0][1]["region_size"] for j in learned] == [2, 8]


def test_table3_runs_every_variant_under_one_upper_level_unless_null(tmp_path, checkpoint, tiny):
    """A variant trained with its learned upper level runs its hierarchy rows under the shortest route
    by default (``table3_meta_controller``), under its own with null; the flat rows keep one region."""
    args = ("table3", tmp_path / "t", f"checkpoints.coma={checkpoint}", *ONLY_COMA, f"instances={tiny}")
    jobs = {job.label: job for job in plan(config(*args, "baselines=[]"))}
    assert (jobs["COMA:hierarchy"].meta_controller, jobs["COMA:flat"].meta_controller) == (
        "shortest_route",
        None,
    )
    assert jobs["COMA:flat"].policy.meta_controller == "goal"
    assert [opts["region_size"] for _, opts in jobs["COMA:flat"].groups] == [8]  # the whole 8x8 map
    jobs = {job.label: job for job in plan(config(*args, "baselines=[]", "table3_meta_controller=null"))}
    assert (jobs["COMA:hierarchy"].meta_controller, jobs["COMA:flat"].meta_controller) == (None, None)


def test_fig5_evaluates_each_region_size(tmp_path, checkpoint, tiny):
    out = tmp_path / "f5"
    result = reproduce(
        config(
            "fig5", out, f"checkpoint={checkpoint}", f"instances={tiny}", "region_sizes=[4,8]", "baselines=[]"
        )
    )
    assert result["evaluated"] == 4
    assert sorted({r["policy"] for r in result["rows"]}) == ["helsa:smoke:region4", "helsa:smoke:region8"]
    assert (
        "| 8 | helsa:smoke:region8 |" in result["markdown"] and "plot without numbers" in result["markdown"]
    )
    assert_png(out / "fig5.png")


def test_shield_adds_shielded_rows_and_unshielded_false_keeps_only_those(tmp_path, checkpoint):
    args = ("fig5", tmp_path / "s", f"checkpoint={checkpoint}", "region_sizes=[4]", "baselines=[greedy]")
    both = [job.label for job in plan(config(*args, "shield=pibt"))]
    assert both == ["helsa:smoke:region4", "helsa:smoke:region4:pibt-shielded", "greedy:region4"]
    only = plan(config(*args, "shield=pibt", "unshielded=false"))
    assert [job.label for job in only] == ["helsa:smoke:region4:pibt-shielded", "greedy:region4"]
    assert only[0].policy.rule.shield == "pibt"


def test_each_checkpoint_is_decided_by_its_own_rule_unless_given(tmp_path):
    """A checkpoint evaluated after training with sampled moves at T 1.5 and occupied penalty 6 runs
    its rows so (and says so in the label); decision.* fields on the command line win."""
    import torch

    from helsa_torchrl.checkpoints import save_checkpoint
    from helsa_torchrl.models import build_models

    rule = ["decision.greedy=false", "decision.temperature=1.5", "decision.occupied_penalty=6"]
    smoke = load_config(["+experiment=smoke", *rule])
    torch.manual_seed(0)
    modules = build_models(smoke).modules()
    path = save_checkpoint(tmp_path / "sampled.pt", modules=modules, optimizers={}, counters={}, config=smoke)
    (job,) = plan(config("table2", tmp_path / "a", f"checkpoint={path}", "baselines=[]"))
    assert job.label == "helsa:smoke:sampled-T1.5:occupied-6" == job.policy.name
    assert job.policy.rule == DecisionRule(greedy=False, temperature=1.5, occupied_penalty=6.0)
    given = ("decision.greedy=true", "decision.occupied_penalty=0")
    (job,) = plan(config("table2", tmp_path / "b", f"checkpoint={path}", "baselines=[]", *given))
    assert job.label == "helsa:smoke" and job.policy.rule == DecisionRule(temperature=1.5)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["checkpoint=/no/such.pt"], "checkpoint = '/no/such.pt': no such checkpoint file"),
        (["checkpoint=null"], "table2 needs checkpoint=PATH"),
        (["checkpoint=nosuch"], "checkpoint = 'nosuch' is not a shipped checkpoint"),
        (["compare=[nosuch]"], r"compare\[0\] = 'nosuch' is not a shipped checkpoint"),
        (["baselines=[nosuch]"], "unknown policy 'nosuch'"),
        (["shield=cbs"], "shield must be null or one of \\['pibt'\\], got 'cbs'"),
        (["unshielded=false"], "unshielded=false drops the unshielded rows: it needs shield=pibt"),
        (["decision.temperature=0"], r"decision.temperature = 0.0 \(must be a finite number > 0\)"),
        (
            ["decision.occupied_penalty=-1"],
            r"decision.occupied_penalty = -1.0 \(must be a finite number >= 0\)",
        ),
        (["scales=[41]"], r"scales = \[41\] must be a non-empty list of Table I scales \(e.g. scales=\[40,"),
        (["table3_meta_controller=rule"], "table3_meta_controller must be one of .*got 'rule'"),
    ],
)
def test_bad_settings_fail_before_any_work(tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        reproduce(config("table2", tmp_path / "x", *overrides))
    assert not (tmp_path / "x").exists()


def test_table3_needs_a_variant_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="table3 needs at least one of checkpoints"):
        reproduce(config("table3", tmp_path / "x", "checkpoints.coma=null", *ONLY_COMA))


def test_cli_rejects_a_wrong_table_name_and_unknown_keys(tmp_path):
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}

    def run(*args):
        cmd = [sys.executable, "-m", "helsa_torchrl.reproduce", *args]
        return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)

    proc = run("table4", f"out_dir={tmp_path}")
    assert (
        proc.returncode == 2
        and "unknown table 'table4'; use one of ['table2', 'table3', 'fig5']" in proc.stderr
    )
    proc = run("table2", "checkpoint=/no/such.pt", f"hydra.run.dir={tmp_path / 'h'}")
    assert proc.returncode == 2 and "no such checkpoint file" in proc.stderr
    assert not any(tmp_path.iterdir()) or not (tmp_path / "results.csv").exists()
