"""`lower_checkpoint=PATH`: the upper level trains alone on top of a trained, frozen controller.

The controller's actor weights load into the run (values equal to the file's, not the run's own
initialisation), stay unchanged through an upper-only run that does update the Q network, and a bad
path, a controller that does not fit the model, or a setting that would train the lower level fail
with a ValueError naming the field before anything is written.
"""

from __future__ import annotations

import time

import pytest
import torch

from helsa_torchrl.checkpoints import save_checkpoint
from helsa_torchrl.config import load_config
from helsa_torchrl.models import build_models
from helsa_torchrl.train import build_run, train, upper_only_phase

SMOKE = ["+experiment=smoke", "total_frames=0", "eval_after_train=false", "checkpoint_interval=0"]
SMOKE += ["log_interval=1"]  # every episode logs
UPPER = ["algorithm.upper.total_episodes=1", "max_train_time_s=null", "env.max_episode_steps=32"]
UPPER += ["algorithm.upper.learning_starts=4", "algorithm.upper.batch_size=4"]


@pytest.fixture(scope="module")
def controller(tmp_path_factory):
    """A smoke-sized controller whose weights differ from any seed-0 initialisation."""
    cfg = load_config(["+experiment=smoke"])
    torch.manual_seed(123)
    models = build_models(cfg)
    with torch.no_grad():
        for p in models.actor.parameters():
            p.add_(0.01)
    path = tmp_path_factory.mktemp("controller") / "controller.pt"
    save_checkpoint(path, modules=models.modules(), optimizers={}, counters={}, config=cfg)
    return path, {k: v.clone() for k, v in models.actor.state_dict().items()}


def test_the_controller_loads_frozen_and_only_the_upper_level_learns(controller, tmp_path, one_torch_thread):
    path, weights = controller
    cfg = load_config([*SMOKE, *UPPER, f"lower_checkpoint={path}"])
    run = build_run(cfg, tmp_path)  # what `train` builds, then its upper-only loop
    for key, value in run.models.actor.state_dict().items():
        assert torch.equal(value, weights[key]), key
    assert not any(p.requires_grad for p in run.models.actor.parameters())
    qnet_before = {k: v.clone() for k, v in run.models.qnet.state_dict().items()}
    upper_only_phase(run, time.perf_counter(), progress=False)
    run.close()

    counters, scalars = run.counters, run.stats.scalars
    assert counters["frames"] == 0 and counters["lower_updates"] == 0  # no COMA, no collection
    assert counters["upper_episodes"] == 1 and counters["upper_updates"] > 0
    assert {"upper/loss", "upper/epsilon", "upper/episode_return"} <= set(scalars)
    for key, value in run.models.actor.state_dict().items():
        assert torch.equal(value, weights[key]), key  # unchanged after the upper phase
    assert any(not torch.equal(run.models.qnet.state_dict()[k], v) for k, v in qnet_before.items())
    assert (tmp_path / "logs" / "scalars" / "upper" / "episode_return.csv").is_file()


def test_upper_phase_plays_num_envs_episodes_at_once(controller, tmp_path, one_torch_thread):
    """`algorithm.upper.num_envs=2`: one `BatchedOptionsEnv` plays both episodes of an iteration (the
    frozen actor moving both instances' agents in one batch); every decision of both is stored and
    learned from, and the logged episode metrics are those of the two episodes."""
    from helsa_torchrl.envs import BatchedOptionsEnv

    path, _ = controller
    two = ["algorithm.upper.num_envs=2", "algorithm.upper.episodes_per_iteration=2"]
    cfg = load_config([*SMOKE, *UPPER, f"lower_checkpoint={path}", *two])
    run = build_run(cfg, tmp_path)
    assert isinstance(run.upper.env, BatchedOptionsEnv) and run.upper.env.batch_size == (2,)
    upper_only_phase(run, time.perf_counter(), progress=False)
    run.close()
    counters, scalars = run.counters, run.stats.scalars
    assert counters["upper_episodes"] == 2 and counters["upper_updates"] > 0
    assert (
        counters["decisions"] == len(run.upper.rb) >= 2 * cfg.env.num_agents
    )  # each agent decides at least once
    assert 2 <= counters["upper_frames"] <= 2 * cfg.env.max_episode_steps
    assert 0.0 <= scalars["upper/episode_success"] <= 1.0 and torch.isfinite(
        torch.tensor(scalars["upper/loss"])
    )
    three = [*SMOKE, *UPPER, f"lower_checkpoint={path}", "algorithm.upper.num_envs=3", two[1]]
    with pytest.raises(ValueError, match="algorithm.upper.num_envs = 3.*must divide"):
        train(load_config(three), out_dir=tmp_path / "bad", progress=False)
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["lower_checkpoint=/nonexistent/controller.pt"], ["lower_checkpoint", "/nonexistent/controller.pt"]),
        (["meta_controller=goal"], ["lower_checkpoint", "needs meta_controller=learned"]),
        (["total_frames=64"], ["total_frames = 64", "must be 0 with lower_checkpoint"]),
        (["algorithm.upper.total_episodes=0", "max_train_time_s=null"], ["algorithm.upper.total_episodes"]),
        (["model.encoder_channels=4"], ["lower_checkpoint", "does not fit", "actor"]),
    ],
)
def test_bad_lower_checkpoint_settings_fail_before_any_work(controller, tmp_path, overrides, words):
    path, _ = controller
    out = tmp_path / "run"
    with pytest.raises(ValueError) as info:
        cfg = load_config([*SMOKE, *UPPER, f"lower_checkpoint={path}", *overrides])
        train(cfg, out_dir=out, progress=False)
    for word in words:
        assert word in str(info.value), str(info.value)
    assert not out.exists()


def test_total_frames_0_without_a_controller_or_imitation_says_why():
    with pytest.raises(ValueError, match="total_frames = 0 .*lower_checkpoint=PATH"):
        train(load_config(["+experiment=upper"]), progress=False)


def test_route_margin_labels_every_decision_with_the_routes_choices(controller, tmp_path, one_torch_thread):
    """With algorithm.upper.margin_coef > 0 every stored decision carries the shortest route's choices
    (those `ShortestRoutePolicy` draws from, recomputed here from the stored observation) and the
    run logs the margin term."""
    from mapf_regions_env.controllers import route_option_mask

    path, _ = controller
    margin = ["algorithm.upper.margin_coef=1.0", "algorithm.upper.margin_decay_decisions=1000000"]
    cfg = load_config([*SMOKE, *UPPER, f"lower_checkpoint={path}", *margin])
    run = build_run(cfg, tmp_path)
    upper_only_phase(run, time.perf_counter(), progress=False)
    run.close()
    data = run.upper.rb[: len(run.upper.rb)]
    heuristic = data["agents", "observation", "heuristic"].flatten(0, 1).numpy()
    mask = data["agents", "action_mask"].flatten(0, 1).numpy()
    stored = data["agents", "route_choices"].flatten(0, 1).numpy()
    assert stored.shape == mask.shape and stored.any(axis=1).all()
    assert (stored == route_option_mask(heuristic, mask)).all() and not (stored & ~mask.astype(bool)).any()
    assert (
        run.stats.scalars["upper/loss_margin"] >= 0 and 0.99 < run.stats.scalars["upper/margin_coef"] <= 1.0
    )
