"""`BatchedMAPFEnv`, the direct TorchRL env over the batched core: specs, and leaf-for-leaf equality with
TorchRL's stock `PettingZooWrapper` (B = 1) and with B single `make_primitive_env` envs."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose, DTypeCastTransform, PettingZooWrapper, TransformedEnv
from torchrl.envs.libs.pettingzoo import MarlGroupMapType
from torchrl.envs.utils import check_env_specs

import mapf_regions_env
from helsa_torchrl.batched_env import BatchedMAPFEnv
from helsa_torchrl.envs import (
    GROUP,
    MaskedRandomPolicy,
    PositionTransform,
    TorchRLInfoAdapter,
    make_primitive_env,
)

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


class Replay:
    """A policy that writes recorded actions, one row per call."""

    def __init__(self, actions: torch.Tensor):
        self.actions = iter(actions)

    def __call__(self, td):
        td.set((GROUP, "action"), next(self.actions))
        return td
