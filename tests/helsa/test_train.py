"""`helsa_torchrl.train` and `helsa_torchrl.evaluate`: end to end on the CPU.

The smoke experiment trains in-process and writes a checkpoint, CSV logs and the evaluation table; a
run stopped and resumed equals an unbroken one; bad configs fail before any work; the evaluation CLI
writes the harness's CSV; and a short lower-level training run must beat the untrained controller.
"""

from __future__ import annotations

import csv
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import mapf_regions_env
from helsa_torchrl.checkpoints import checkpoint_info, load_checkpoint, source_commit
from helsa_torchrl.config import env_kwargs, load_config
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.evaluate import evaluate_checkpoint, subgoal_success_rate
from helsa_torchrl.export import main as export_main
from helsa_torchrl.models import build_models
from helsa_torchrl.policies import HELSAPolicy, load_helsa_policy
from helsa_torchrl.train import train

REPO = Path(__file__).resolve().parents[2]
QUIET = ["eval_after_train=false", "checkpoint_interval=0"]


def run_module(module: str, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """The smoke experiment as CI runs it, in this process (eval included)."""
    out = tmp_path_factory.mktemp("smoke")
    start = time.perf_counter()
    result = train(load_config(["+experiment=smoke"]), out_dir=out, progress=False)
    return out, result, time.perf_counter() - start


# ------------------------------------------------------------------------------------------ smoke
def test_smoke_experiment_end_to_end(smoke_run):
    out, result, _ = smoke_run
    cfg = load_config(["+experiment=smoke"])
    counters = result["counters"]
    assert counters["frames"] == cfg.total_frames
    assert counters["iterations"] == cfg.total_frames // cfg.algorithm.lower.frames_per_batch
    assert counters["lower_updates"] == counters["iterations"]
    assert counters["decisions"] > 0 and counters["upper_updates"] > 0 and counters["upper_episodes"] == 6
    # checkpoint: every network, optimiser, the buffer, the counters and the config
    info = checkpoint_info(out / "last.pt")
    assert {"actor", "critic", "qnet", "coma_loss", "iql_loss"} <= set(info["modules"])
    assert info["optimizers"] == ["actor", "critic", "qnet"] and info["replay_buffers"] == ["upper"]
    assert info["counters"]["frames"] == cfg.total_frames and info["config"]["name"] == "smoke"
    # CSV logs, one row per logged iteration
    rows = read_csv_rows(out / "logs" / "scalars" / "lower" / "loss_critic.csv")
    assert len(rows) == cfg.total_frames // cfg.log_interval and rows[-1][0] == str(cfg.total_frames)
    for name in ("frames", "upper/epsilon", "upper/loss", "lower/episode_success", "lower/entropy"):
        assert (out / "logs" / "scalars" / f"{name}.csv").is_file(), name
    eps = [float(r[1]) for r in read_csv_rows(out / "logs" / "scalars" / "upper" / "epsilon.csv")]
    assert eps[0] == 1.0 and eps == sorted(eps, reverse=True) and eps[-1] < 1.0  # annealed
    # the evaluation after training: the harness's CSV and table in the run folder
    results = read_csv(out / "eval" / "results.csv")
    assert len(results) == cfg.eval_cases and results[0]["policy"] == "helsa:smoke"
    assert results[0]["scale"] == "40x40/8"
    assert "| 40x40/8 | helsa:smoke (ours) | 2 |" in (out / "eval" / "summary.md").read_text()
    assert result["table"] == (out / "eval" / "summary.md").read_text()


def read_csv_rows(path: Path) -> list[list[str]]:
    with open(path) as f:
        return [line.strip().split(",") for line in f if line.strip()]


# ------------------------------------------------------------------------------------------ resume
@pytest.mark.parametrize("num_envs, total, part", [(1, 320, 128), (2, 128, 64)])  # 2: BatchedMAPFEnv
def test_resumed_run_equals_an_unbroken_run(tmp_path, num_envs, total, part):
    # no wall-clock cap: the frame counts alone decide where each run stops, however loaded the machine
    base = ["+experiment=smoke", *QUIET, "max_train_time_s=null", f"num_envs={num_envs}"]
    whole = train(load_config([*base, f"total_frames={total}"]), out_dir=tmp_path / "whole", progress=False)
    first = train(load_config([*base, f"total_frames={part}"]), out_dir=tmp_path / "part", progress=False)
    assert first["counters"]["iterations"] == part // 64
    resumed = train(
        load_config([*base, f"total_frames={total}", f"resume={tmp_path / 'part' / 'last.pt'}"]),
        out_dir=tmp_path / "resumed",
        progress=False,
    )
    a, b = dict(whole["counters"]), dict(resumed["counters"])
    a.pop("train_ms"), b.pop("train_ms")
    assert a == b and a["iterations"] == total // 64 and a["upper_updates"] > 0
    # in-process runs are deterministic: the same parameters, targets and optimiser states
    full = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)
    cont = torch.load(tmp_path / "resumed" / "last.pt", weights_only=True)
    for name, state in full["modules"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, cont["modules"][name][key]), (name, key)
    for name, state in full["optimizers"].items():
        for pid, slots in state["state"].items():
            for key, value in slots.items():
                assert torch.equal(
                    torch.as_tensor(value), torch.as_tensor(cont["optimizers"][name]["state"][pid][key])
                )


# --------------------------------------------------------------------------------------- bad configs
@pytest.mark.parametrize(
    "override, words",
    [
        ("algorithm.lower.lr=-0.001", ["algorithm.lower.lr", "-0.001", "must be > 0"]),
        ("env.region_size=0", ["region_size", "0"]),
        ("env.num_agents=300", ["num_agents", "300", "free cells"]),
        ("env.progress_reward=nan", ["progress_reward", "nan", "finite number"]),
        ("env.region_progress_reward=inf", ["env.region_progress_reward", "inf", "finite number"]),
    ],
)
def test_bad_configs_fail_before_any_work(tmp_path, override, words):
    out = tmp_path / "run"
    with pytest.raises(ValueError) as info:
        train(load_config(["+experiment=smoke", override]), out_dir=out, progress=False)
    for word in words:
        assert word in str(info.value)
    assert not out.exists()


def test_unknown_experiment_fails_at_compose():
    with pytest.raises(ValueError, match="experiment/nope"):
        load_config(["+experiment=nope"])


def test_cli_bad_config_exits_with_the_message_and_writes_no_checkpoint(tmp_path):
    proc = run_module(
        "helsa_torchrl.train",
        "+experiment=smoke",
        "algorithm.lower.lr=-1",
        "env.region_size=0",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "algorithm.lower.lr = -1.0 (must be > 0)" in proc.stderr and "region_size" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not list(tmp_path.rglob("*.pt"))
    proc = run_module("helsa_torchrl.train", "+experiment=nope", f"hydra.run.dir={tmp_path / 'hydra2'}")
    assert proc.returncode != 0 and "experiment/nope" in proc.stderr and "smoke" in proc.stderr
    assert not list(tmp_path.rglob("*.pt"))


# ------------------------------------------------------------------------------------------ CLIs
def test_cli_train_and_evaluate(tmp_path, smoke_run):
    """The Hydra entry points: train writes into Hydra's run folder; evaluate writes the harness CSV."""
    proc = run_module(
        "helsa_torchrl.train",
        "+experiment=smoke",
        "total_frames=64",
        *QUIET,
        f"hydra.run.dir={tmp_path / 'train'}",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "train" / "last.pt").is_file() and (tmp_path / "train" / "logs").is_dir()
    # the checkpoint and the policy file record the command (Hydra's own overrides left out) and commit
    command = shlex.join(
        ["python", "-m", "helsa_torchrl.train", "+experiment=smoke", "total_frames=64", *QUIET]
    )
    for name in ("last.pt", "policy.pt"):
        info = checkpoint_info(tmp_path / "train" / name)
        assert info["command"] == command, name
        assert info["git_commit"] == source_commit()
    if (REPO / ".git").exists():
        assert re.fullmatch(r"[0-9a-f]{40}", info["git_commit"] or ""), info["git_commit"]
    # the evaluation CLI on the in-process run's policy file (checked against its last.pt below)
    checkpoint = smoke_run[0] / "policy.pt"
    proc = run_module(
        "helsa_torchrl.evaluate",
        f"checkpoint={checkpoint}",
        "eval_scales=[40]",
        "eval_cases=2",
        f"out_dir={tmp_path / 'eval'}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = read_csv(tmp_path / "eval" / "results.csv")
    assert [r["scale"] for r in rows] == ["40x40/8"] * 2 and rows[0]["policy"] == "helsa:smoke"
    assert "| 40x40/8 | helsa:smoke (ours) | 2 |" in proc.stdout
    # the same rows as the evaluation of last.pt after training (same seeds, greedy policy)
    after = read_csv(smoke_run[0] / "eval" / "results.csv")
    assert [r["success"] for r in rows] == [r["success"] for r in after]
    assert [r["collisions_agents"] for r in rows] == [r["collisions_agents"] for r in after]
    proc = run_module("helsa_torchrl.evaluate", f"hydra.run.dir={tmp_path / 'hydra3'}")
    assert proc.returncode == 2 and "checkpoint=PATH" in proc.stderr


def test_cli_unknown_checkpoint_name_fails_before_any_work(tmp_path):
    proc = run_module(
        "helsa_torchrl.evaluate",
        "checkpoint=nope",
        f"out_dir={tmp_path / 'eval'}",
        f"hydra.run.dir={tmp_path}",
    )
    assert (
        proc.returncode == 2 and "checkpoint = 'nope' is not a shipped checkpoint (shipped: [" in proc.stderr
    )
    assert not (tmp_path / "eval").exists()


def test_policy_file_is_the_networks_of_the_last_checkpoint(smoke_run, tmp_path, capsys):
    """policy.pt: the actor and the upper Q net, config, counters and command; no optimizers, replay
    buffers or RNG states; much smaller than last.pt, and the same moves. The export CLI writes it too."""
    out, result = smoke_run[0], smoke_run[1]
    assert result["policy"] == out / "policy.pt"
    full, policy = checkpoint_info(out / "last.pt"), checkpoint_info(out / "policy.pt")
    assert policy["modules"] == ["actor", "qnet"] and policy["optimizers"] == []
    assert full["replay_buffers"] == ["upper"] and policy["replay_buffers"] == []
    for key in ("config", "counters", "command", "git_commit", "created"):
        assert policy[key] == full[key], key
    assert policy["size_bytes"] * 4 < full["size_bytes"], (policy["size_bytes"], full["size_bytes"])
    with pytest.raises(ValueError, match="no RNG states"):
        load_checkpoint(out / "policy.pt", {}, {}, restore_rng=True)
    proc = run_module("helsa_torchrl.export", str(out / "last.pt"), str(tmp_path / "exported.pt"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert checkpoint_info(tmp_path / "exported.pt")["size_bytes"] == policy["size_bytes"]
    with pytest.raises(SystemExit) as exit_info:
        export_main([str(tmp_path / "nope.pt"), str(tmp_path / "x.pt")])
    assert exit_info.value.code == 2 and "nope.pt: no such file" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
    # the same moves, greedy and sampled, over an episode's first steps
    cfg = load_config(["+experiment=smoke"])
    for greedy in (True, False):
        a, b = (
            load_helsa_policy(out / "last.pt", rule=DecisionRule(greedy=greedy)),
            load_helsa_policy(out / "policy.pt", rule=DecisionRule(greedy=greedy)),
        )
        env = mapf_regions_env.parallel_env(level="primitive", **env_kwargs(cfg))
        env.reset(seed=3)
        obs = env.core.observe()
        for step in range(8):
            o = {**obs, "position": env.core.positions()}
            torch.manual_seed(step)
            moves = a.low_level(o)
            torch.manual_seed(step)
            np.testing.assert_array_equal(b.low_level(o), moves)
            obs, _ = env.core.step(env.core.check_actions(moves))


def test_sampled_evaluation_is_seeded_per_case(smoke_run, tmp_path):
    """decision.greedy=false samples the moves; each case seeds torch itself, so 1 or 2 workers and a
    rerun give the same rows, and they are labelled apart from the greedy ones."""
    checkpoint = smoke_run[0] / "last.pt"
    sampled = DecisionRule(greedy=False)
    one, _ = evaluate_checkpoint(checkpoint, [40], 2, progress=False, rule=sampled)
    two, _ = evaluate_checkpoint(checkpoint, [40], 2, workers=2, progress=False, rule=sampled)
    keys = ("success", "average_steps", "makespan", "collisions_agents")
    assert [[r[k] for k in keys] for r in one] == [[r[k] for k in keys] for r in two]
    assert one[0]["policy"] == "helsa:smoke:sampled"


def test_train_reports_its_time_per_phase(smoke_run):
    timing = smoke_run[1]["timing"]
    assert set(timing) == {"collect_s", "lower_update_s", "upper_rollout_s", "upper_update_s"}
    assert all(v > 0 for v in timing.values())
    assert sum(timing.values()) <= smoke_run[1]["counters"]["train_ms"] / 1000 + 1e-6


# --------------------------------------------------------------------------------- other settings
@pytest.mark.parametrize(
    "overrides",
    [
        ["meta_controller=goal"],  # Table III w/o hierarchy: one region, no upper level
        ["meta_controller=shortest_route", "model.comm=none"],  # COMA
        ["model.comm=mean"],  # COMA+Comm
    ],
)
def test_other_settings_train_and_evaluate(tmp_path, overrides):
    cfg = load_config(["+experiment=smoke", "total_frames=64", "checkpoint_interval=0", *overrides])
    result = train(cfg, out_dir=tmp_path, progress=False)
    learned = cfg.meta_controller == "learned"
    assert (result["counters"]["decisions"] > 0) == learned
    assert len(result["rows"]) == cfg.eval_cases
    if cfg.meta_controller == "goal":  # evaluated flat as well: every agent heads for its goal vertex
        rows, _ = evaluate_checkpoint(tmp_path / "last.pt", [40], 1, progress=False)
        assert rows[0]["policy"] == "helsa:smoke"


def test_critic_warmup_leaves_the_actor_untouched(tmp_path):
    cfg = load_config(
        ["+experiment=smoke", "total_frames=128", "algorithm.lower.critic_warmup_frames=128", *QUIET]
    )
    torch.manual_seed(cfg.seed)
    initial = build_models(cfg)  # train() seeds the same way before building its networks
    result = train(cfg, out_dir=tmp_path, progress=False)
    state = torch.load(result["checkpoint"], weights_only=True)["modules"]
    for key, value in initial.actor.state_dict().items():
        assert torch.equal(state["actor"][key], value), key
    assert any(not torch.equal(state["critic"][k], v) for k, v in initial.critic.state_dict().items())


@pytest.mark.slow
def test_multi_process_collection(tmp_path):
    cfg = load_config(["+experiment=smoke", "num_workers=2", "total_frames=256", *QUIET])
    result = train(cfg, out_dir=tmp_path, progress=False)
    assert result["counters"]["frames"] == 256 and result["counters"]["upper_updates"] > 0


# ------------------------------------------------------------------------------------------ learning
# A small task the lower level can learn in about a minute on 2 CPU cores: 12x12, 3 agents, 3x3 regions
# (every subgoal border is a few steps away), FoV 7. From scratch COMA needs ~1000 critic updates
# before its counterfactual advantages rank moves, so: many cheap updates (minibatches of 32 frames,
# 8 epochs per 128-frame batch), the critic alone for the first 1024 frames, Adam, gamma 0.8, and the
# own-cell skip (model.own_cell_skip). With the paper's RMSProp lr 1e-3 and no warm-up the actor
# collapses onto a deterministic policy within tens of updates (see helsa_torchrl.train).
LEARN = [
    "+experiment=smoke",
    "env.map_size=12",
    "env.num_agents=3",
    "env.region_size=3",
    "env.fov=7",
    "env.max_episode_steps=48",
    "meta_controller=shortest_route",  # the lower level alone learns
    "model.own_cell_skip=true",
    "algorithm.lower.optimizer=adam",
    "algorithm.lower.lr=0.0001",
    "algorithm.lower.gamma=0.8",
    "algorithm.lower.critic_warmup_frames=1024",
    "algorithm.lower.frames_per_batch=128",
    "algorithm.lower.minibatch_size=32",
    "algorithm.lower.num_epochs=8",
    "max_train_time_s=null",
    *QUIET,
]


def test_lower_level_training_raises_the_subgoal_success_rate(tmp_path, monkeypatch):
    """Fixed seeds; fails if training does not lift the controller clearly above the untrained one.

    Deterministic in-process for one CPU model (greedy policies, 120 agent-episodes, first subgoal
    within 6 steps, one torch thread); after 8192 frames: untrained 0.192, trained 0.283 on the
    2-core Intel VM and 0.367 on the 2-core AMD one (there 6144 frames gave only 0.208); 1-3 min.
    The imitation learning test (test_imitation.py) is the stronger check of learning."""
    # one torch thread: the run is bit-for-bit deterministic only for a fixed thread count
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    threads = torch.get_num_threads()
    cfg = load_config([*LEARN, "total_frames=8192"])
    seeds, window = range(10_000, 10_040), 6
    torch.manual_seed(0)
    untrained = HELSAPolicy(build_models(cfg).actor, meta_mode="shortest_route")
    before = subgoal_success_rate(untrained.low_level, env_kwargs(cfg), seeds, window)
    try:
        result = train(cfg, out_dir=tmp_path, progress=False)
        trained = load_helsa_policy(result["checkpoint"])
        after = subgoal_success_rate(trained.low_level, env_kwargs(cfg), seeds, window)
    finally:
        torch.set_num_threads(threads)
    print(f"subgoal success within {window} steps: untrained {before:.3f}, trained {after:.3f}")
    assert after >= before + 0.075
