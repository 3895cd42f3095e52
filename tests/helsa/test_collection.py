"""`helsa_torchrl.collection`: the batched collector's batch layout, config errors, and the Ray backend
(a local Ray instance: frames collected, finite losses, the actor's new weights reach the worker)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from helsa_torchrl.collection import collector_frames, learned_subgoals
from helsa_torchrl.config import load_config, validate
from helsa_torchrl.envs import GROUP, BatchedMAPFEnv
from helsa_torchrl.train import build_run, lower_phase, train

QUIET = ["eval_after_train=false", "checkpoint_interval=0", "max_train_time_s=null"]


@pytest.mark.parametrize(
    "override, words",
    [
        ("collector.backend=slurm", ["collector.backend", "'slurm'", "local", "ray"]),
        ("num_envs=0", ["num_envs", "0", ">= 1"]),
        ("collector.ray_num_cpus=0", ["collector.ray_num_cpus", "0"]),
    ],
)
def test_bad_collector_settings_name_the_field_and_value(override, words):
    with pytest.raises(ValueError) as err:
        validate(load_config(["+experiment=smoke", override]))
    assert all(w in str(err.value) for w in words), str(err.value)


def test_batched_local_collection_needs_one_process():
    with pytest.raises(ValueError, match="num_workers = 2 .*multiprocess or ray"):
        validate(load_config(["+experiment=smoke", "num_envs=4", "num_workers=2"]))


def test_frames_per_batch_rounds_to_the_envs_stepped_together():
    cfg = load_config(["+experiment=smoke", "algorithm.lower.frames_per_batch=100", "num_envs=3"])
    assert collector_frames(cfg) == 102 and learned_subgoals(cfg)  # BatchedMAPFEnv under the Q network
    cfg = load_config(["+experiment=smoke", "algorithm.lower.frames_per_batch=100", "num_envs=3",
                       "collector.backend=ray", "num_workers=2"])  # fmt: skip
    assert collector_frames(cfg) == 102 and not learned_subgoals(cfg)  # the workers: the env's route
    assert learned_subgoals(load_config(["+experiment=smoke"]))


@pytest.mark.parametrize("experiment", ["paper", "coma", "coma_comm_flat"])
def test_paper_collects_whole_episodes_on_one_batched_env_in_process(experiment, tmp_path):
    """The fast path is the default: ``+experiment=paper`` (and the ablations built on it) step one
    `BatchedMAPFEnv` of B instances in the training process, every batch one whole episode of each."""
    cfg = load_config([f"+experiment={experiment}", *QUIET])
    validate(cfg)
    b, steps = int(cfg.num_envs), int(cfg.env.max_episode_steps)
    assert b > 1 and cfg.num_workers == 0 and cfg.collector.backend == "local"
    assert collector_frames(cfg) == cfg.algorithm.lower.frames_per_batch == b * steps
    assert learned_subgoals(cfg) == (cfg.meta_controller == "learned")
    run = build_run(cfg, tmp_path)
    try:
        assert isinstance(run.lower.env, BatchedMAPFEnv) and tuple(run.lower.env.batch_size) == (b,)
        assert (run.lower.env.core.meta_controller is run.lower.meta) and (
            (run.lower.meta is None) != (cfg.meta_controller == "learned")
        )
    finally:
        run.close()


def test_batched_collector_batch_is_envs_by_time_under_the_learned_upper_level(tmp_path):
    """`num_envs=4`: one `BatchedMAPFEnv` whose subgoals the learned meta controller sets (its own rng,
    reseeded per iteration): the same first batch with the env's route instead has other subgoals."""
    four = ["+experiment=smoke", *QUIET, "num_envs=4", "algorithm.lower.frames_per_batch=64"]
    batches = {}
    for rule in ("learned", "shortest_route"):
        torch.manual_seed(0)
        run = build_run(load_config([*four, f"meta_controller={rule}"]), tmp_path / rule)
        try:
            if rule == "learned":
                assert run.lower.env.core.meta_controller is run.lower.meta and run.lower.meta.rng is not None
            else:
                assert run.lower.meta is None and run.lower.env.core.meta_controller is None
            batches[rule] = batch = lower_phase(run, 0)
        finally:
            run.close()
    direction = (GROUP, "info", "subgoal_direction")
    assert not torch.equal(batches["learned"].get(direction), batches["shortest_route"].get(direction))
    assert batch.batch_size == torch.Size([4, 16])
    assert batch.get((GROUP, "action")).shape == (4, 16, 4)  # B x T x M agents
    assert run.counters["frames"] == 64 and run.counters["lower_updates"] == 1
    assert math.isfinite(run.stats.scalars["lower/loss_critic"]) and math.isfinite(
        run.stats.scalars["lower/loss_actor"]
    )


def test_ray_backend_collects_and_syncs_weights(tmp_path):
    pytest.importorskip("ray")
    cfg = load_config(
        ["+experiment=smoke", *QUIET, "collector.backend=ray", "collector.ray_num_cpus=1", "num_envs=2"]
    )
    run = build_run(cfg, tmp_path)
    try:
        batch = lower_phase(run, 0)
        assert batch.batch_size == torch.Size([1, 2, 32])  # 1 Ray actor x 2 instances x 32 steps
        assert run.counters["frames"] == 64 and math.isfinite(run.stats.scalars["lower/loss_critic"])
        head = [m for m in run.models.actor.modules() if isinstance(m, nn.Linear) and m.out_features == 5]
        with torch.no_grad():  # logits 0: once updated, the worker samples uniformly among allowed moves
            head[-1].weight.zero_()
            head[-1].bias.zero_()
        batch = lower_phase(run, 1)
    finally:
        run.close()
    allowed = batch.get((GROUP, "action_mask")).sum(-1).double()
    log_prob = batch.get((GROUP, "action_log_prob")).double()
    torch.testing.assert_close(log_prob, -allowed.log(), atol=1e-5, rtol=0)
    assert run.counters["frames"] == 128


@pytest.mark.slow
def test_multiprocess_backend_trains(tmp_path):
    cfg = load_config(
        ["+experiment=smoke", *QUIET, "collector.backend=multiprocess", "num_workers=1", "num_envs=2"]
        + ["total_frames=128"]
    )
    result = train(cfg, out_dir=tmp_path, progress=False)
    assert result["counters"]["frames"] == 128 and result["counters"]["lower_updates"] == 2
    assert math.isfinite(result["scalars"]["lower/loss_critic"]) and result["counters"]["upper_updates"] > 0
