"""`BatchedMAPFEnv` and `BatchedOptionsEnv`, the direct TorchRL envs over the batched cores: specs, and
leaf-for-leaf equality with TorchRL's stock `PettingZooWrapper` (B = 1) and with B single envs; the
batched learned low level and the upper phase's decision rows of a batched rollout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import Compose, DTypeCastTransform, PettingZooWrapper, TransformedEnv
from torchrl.envs.libs.pettingzoo import MarlGroupMapType
from torchrl.envs.utils import check_env_specs

import mapf_regions_env
from helsa_torchrl.batched_env import BatchedMAPFEnv, BatchedOptionsEnv
from helsa_torchrl.config import env_kwargs, load_config
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.envs import (
    GROUP,
    MaskedRandomPolicy,
    PositionTransform,
    TorchRLInfoAdapter,
    make_options_env,
    make_primitive_env,
)
from helsa_torchrl.models import BatchedLowLevel, HELSAPolicy, LearnedMetaController, build_models
from helsa_torchrl.train import decision_transitions, first_episode
from mapf_regions_env.routing import shortest_route

SMALL = {"map_size": 16, "num_agents": 3, "max_cycles": 15}


def stock_env(options: dict) -> TransformedEnv:
    """TorchRL's own per-agent `PettingZooWrapper`, with the info casts and positions of our adapter."""
    adapter = TorchRLInfoAdapter(mapf_regions_env.parallel_env(**options))
    base = PettingZooWrapper(
        adapter,
        group_map=MarlGroupMapType.ALL_IN_ONE_GROUP,
        use_mask=False,
        done_on_any=False,
        categorical_actions=True,
        return_state=True,
    )
    casts = [
        DTypeCastTransform(
            torch.float32,
            dtype,
            in_keys=[(GROUP, "info", k) for k, v in adapter.info_kinds.items() if v == kind],
        )
        for kind, dtype in (("bool", torch.bool), ("int", torch.int64))
    ]
    return TransformedEnv(base, Compose(*casts, PositionTransform(GROUP)))


def assert_same_leaves(expected, got) -> None:
    assert set(expected.keys(True, True)) == set(got.keys(True, True))
    for key in expected.keys(True, True):
        a, b = expected.get(key), got.get(key)
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert torch.equal(a, b), key


def test_check_env_specs_and_masked_random_actions():
    env = BatchedMAPFEnv(3, SMALL, seed=0)
    check_env_specs(env)
    td = env.rollout(40, MaskedRandomPolicy(seed=1), break_when_any_done=False)
    assert td.batch_size == (3, 40)
    assert int(td["next", "done"].sum()) == 6  # 15-step episodes, partial resets in between
    chosen = td[GROUP, "action_mask"].gather(-1, td[GROUP, "action"][..., None])
    assert chosen.all()
    assert torch.equal(td[GROUP, "position"][..., 0], td[GROUP, "info", "row"])
    with pytest.raises(ValueError, match="instance"):
        BatchedMAPFEnv(2, {**SMALL, "instance": object()})


def test_single_batch_equals_the_stock_pettingzoo_wrapper_leaf_for_leaf():
    stock, batched = stock_env(SMALL), BatchedMAPFEnv(1, SMALL)
    stock.set_seed(11)
    batched.set_seed(11)
    a = stock.rollout(40, MaskedRandomPolicy(seed=2), break_when_any_done=False)
    b = batched.rollout(40, MaskedRandomPolicy(seed=2), break_when_any_done=False)
    assert int(a["next", "done"].sum()) == 2  # two episode ends, each followed by a reset
    assert_same_leaves(a, b[0])


def test_batched_env_equals_b_single_envs_leaf_for_leaf():
    b = 3
    batched = BatchedMAPFEnv(b, SMALL)
    batched.set_seed(4)
    td = batched.rollout(35, MaskedRandomPolicy(seed=0), break_when_any_done=False)
    for i in range(b):
        single = make_primitive_env(SMALL)
        single.set_seed(4 + i)
        replay = Replay(td[i][GROUP, "action"])
        assert_same_leaves(single.rollout(35, replay, break_when_any_done=False), td[i])


def test_batched_env_under_a_learned_meta_controller_equals_b_single_envs_under_it():
    """`BatchedMAPFEnv(meta_controller=...)`: the greedy learned upper level picks every subgoal of
    every sub-env (at the resets through each instance's core, then on the whole batch), and sub-env
    i plays, leaf for leaf and across partial resets, the episodes of the single env under the same
    controller seeded 4 + i. A controller without its own rng, or one that returns a forbidden
    direction, fails with a ValueError."""
    cfg = load_config(["+experiment=smoke"])
    torch.manual_seed(0)
    qnet = build_models(cfg).qnet
    options = {**SMALL, "region_size": 4}  # 16 regions: subgoal decisions at most steps

    def meta():
        return LearnedMetaController(qnet, epsilon=0.0, rng=0, view=cfg.env.region_view)

    b, batch_meta, calls = 3, meta(), []

    def counted(core, agents):  # the batch's controller, counting the decisions made on the batch
        calls.append(agents.size if hasattr(core, "instance_core") else 0)
        return batch_meta(core, agents)

    batched = BatchedMAPFEnv(b, options, meta_controller=counted)
    batched.set_seed(4)
    td = batched.rollout(35, MaskedRandomPolicy(seed=0), break_when_any_done=False)
    assert int(td["next", "done"].sum()) >= b and sum(calls) > 0
    for i in range(b):
        single = make_primitive_env({**options, "meta_controller": meta()})
        single.set_seed(4 + i)
        replay = Replay(td[i][GROUP, "action"])
        assert_same_leaves(single.rollout(35, replay, break_when_any_done=False), td[i])
    with pytest.raises(ValueError, match="meta_controller.rng"):
        BatchedMAPFEnv(b, options, meta_controller=LearnedMetaController(qnet, rng=None))

    def bad(core, agents):  # the route at the resets, then a direction that does not exist
        return np.full(agents.size, 9) if hasattr(core, "instance_core") else shortest_route(core, agents)

    env = BatchedMAPFEnv(1, options, meta_controller=bad, seed=0)
    with pytest.raises(ValueError, match="subgoal direction 9 for agent .* of env 0 in region"):
        env.rollout(35, MaskedRandomPolicy(seed=0), break_when_any_done=False)


class Replay:
    """A policy that writes recorded actions, one row per call."""

    def __init__(self, actions: torch.Tensor):
        self.actions = iter(actions)

    def __call__(self, td):
        td.set((GROUP, "action"), next(self.actions))
        return td


# ------------------------------------------------------------------------------ the options level
def test_options_env_specs_and_one_episode_per_sub_env():
    env = BatchedOptionsEnv(3, SMALL, seed=4)
    check_env_specs(env)
    td = env.rollout(40, MaskedRandomPolicy(seed=1), break_when_all_done=True)
    done = td["next", "done"].squeeze(-1)  # the rows after a sub-env's end repeat its last one
    first = done.int().argmax(1)
    assert len(set(first.tolist())) > 1  # the sub-envs end on different steps: partial steps happen
    assert done.any(1).all() and bool((done.int().cumsum(1) >= 1).eq(done).all())
    for i in range(3):
        rest = td[i, int(first[i]) :]
        assert bool(
            (
                rest["next", GROUP, "info", "metrics_steps"]
                == rest[0]["next", GROUP, "info", "metrics_steps"]
            ).all()
        )
    steps = td["next", GROUP, "info", "duration"]
    assert bool((steps >= 1).all()) and int(steps.max()) <= 15
    with pytest.raises(ValueError, match=r"low_level: pass it as BatchedOptionsEnv\(low_level=\.\.\.\)"):
        BatchedOptionsEnv(2, {**SMALL, "low_level": print})


def test_options_batched_env_equals_b_single_envs_leaf_for_leaf():
    b = 3
    batched = BatchedOptionsEnv(b, SMALL)
    batched.set_seed(7)
    td = batched.rollout(30, MaskedRandomPolicy(seed=0), break_when_any_done=False)
    assert int(td["next", "done"].sum()) >= b  # episodes end and the sub-envs restart in between
    for i in range(b):
        single = make_options_env(SMALL)
        single.set_seed(7 + i)
        replay = Replay(td[i][GROUP, "action"])
        assert_same_leaves(single.rollout(30, replay, break_when_any_done=False), td[i])


def _first_episode(td):
    """Sub-env rows of a ``break_when_all_done`` rollout up to and including its first done."""
    return td[: int(td["next", "done"].squeeze(-1).int().argmax()) + 1]


def test_batched_low_level_drives_each_instance_as_its_own_helsa_policy_would():
    """B instances under one `BatchedLowLevel` (one actor call over all agents, per-instance PIBT
    marks) play, leaf for leaf, the episodes B single options envs play under their own greedy
    `HELSAPolicy.low_level` with marks seeded seed + i."""
    cfg = load_config(["+experiment=smoke", "model.priority_marks=true", "model.intent_marks=true"])
    torch.manual_seed(0)
    actor = build_models(cfg).actor
    options = {**env_kwargs(cfg, "options"), "max_episode_steps": 40}

    def policy(seed):
        return HELSAPolicy(actor, meta_mode="goal", seed=seed, priority_marks=True, intent_marks=True)

    b = 2
    batched = BatchedOptionsEnv(b, options, low_level=BatchedLowLevel(policy(0), b, seed=5), seed=1)
    td = batched.rollout(60, MaskedRandomPolicy(seed=0), break_when_all_done=True)
    assert first_episode(td).sum(1).tolist() == [1, 2]  # sub-env 0 rests while sub-env 1 goes on
    for i in range(b):
        single = make_options_env(options, low_level=policy(5 + i).low_level, seed=1 + i)
        want = _first_episode(td[i])
        got = single.rollout(60, Replay(want[GROUP, "action"]), break_when_any_done=True)
        assert_same_leaves(got, want)
    with pytest.raises(ValueError, match="BatchedLowLevel runs without a shield"):
        BatchedLowLevel(HELSAPolicy(actor, meta_mode="goal", rule=DecisionRule(shield="pibt")), b)


def test_decision_rows_of_a_batched_rollout_are_each_sub_envs_first_episode_in_turn():
    """`decision_transitions` of a [B, T] rollout = the rows of each sub-env's first episode played
    alone, concatenated (sub-env b's agents are agents b * M + m); `first_episode` marks those rows."""
    b = 3
    td = BatchedOptionsEnv(b, SMALL, seed=11).rollout(
        40, MaskedRandomPolicy(seed=2), break_when_all_done=True
    )
    first = first_episode(td)
    assert first.sum(1).tolist() == [4, 9, 8]
    singles = []
    for i in range(b):
        want = _first_episode(td[i])
        assert int(first[i].sum()) == want.shape[0]
        single = make_options_env(SMALL, seed=11 + i)
        singles.append(
            decision_transitions(single.rollout(40, Replay(want[GROUP, "action"]), break_when_any_done=True))
        )
    assert_same_leaves(torch.cat(singles), decision_transitions(td))
