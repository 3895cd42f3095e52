"""Behaviour of the TorchRL environments of both levels (`helsa_torchrl.envs`).

Everything is checked against the torch-free PettingZoo env it wraps: same seed + same actions must
give the same observations, rewards, dones, infos and state. One slow test starts worker processes.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType, check_env_specs

import mapf_regions_env
from helsa_torchrl.envs import (
    GROUP,
    MaskedRandomPolicy,
    StackedPettingZooWrapper,
    TorchRLInfoAdapter,
    make_batched_env,
    make_options_env,
    make_primitive_env,
)

SMALL = {"map_size": 20, "num_agents": 4, "fov": 7, "max_episode_steps": 12}
FACTORIES = {"primitive": make_primitive_env, "options": make_options_env}


def rollout_from_seed(env, steps: int, seed: int, policy_seed: int = 0, **kwargs) -> TensorDictBase:
    td = env.reset(seed=seed)
    return env.rollout(
        steps,
        MaskedRandomPolicy(seed=policy_seed),
        auto_reset=False,
        tensordict=td,
        break_when_any_done=False,
        **kwargs,
    )


def assert_same_leaves(a: TensorDictBase, b: TensorDictBase) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True, msg=f"{key} differs")


def stack(per_agent: dict, key: str) -> np.ndarray:
    return np.stack([np.asarray(per_agent[agent][key]) for agent in sorted(per_agent, key=_agent_index)])


def _agent_index(name: str) -> int:
    return int(name.rsplit("_", 1)[1])


# ------------------------------------------------------------------------------------------ specs
@pytest.mark.parametrize("level", ["primitive", "options"])
def test_check_env_specs(level):
    env = FACTORIES[level](SMALL, seed=0)
    check_env_specs(env)
    # the action spec follows the env's mask, so random actions are allowed subgoals at the options level
    td = env.reset(seed=1)
    for _ in range(30):
        td = env.rand_action(td)
        action, mask = td[GROUP, "action"], td[GROUP, "action_mask"]
        assert mask.gather(-1, action.unsqueeze(-1)).all()
        _, td = env.step_and_maybe_reset(td)


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_check_env_specs_batched_serial(level):
    env = make_batched_env(functools.partial(FACTORIES[level], SMALL), 3, serial=True, seed=0)
    check_env_specs(env)
    # many partial resets (episodes of different lengths): rand_action must keep to every worker's mask
    td = env.reset()
    resets = 0
    for _ in range(60):
        td = env.rand_action(td)
        assert td[GROUP, "action_mask"].gather(-1, td[GROUP, "action"].unsqueeze(-1)).all()
        out, td = env.step_and_maybe_reset(td)
        resets += int(out["next", "done"].sum())
    assert resets >= 3
    env.close()


# ------------------------------------------------------------------------------------------ shapes
def test_primitive_rollout_shapes_and_dtypes():
    env = make_primitive_env(SMALL, seed=0)
    td = rollout_from_seed(env, 20, seed=3)
    t, n, fov = 20, SMALL["num_agents"], SMALL["fov"]
    assert td.batch_size == (t,)
    obs = td[GROUP, "observation"]
    assert obs["heuristic"].shape == (t, n, 4, fov, fov) and obs["heuristic"].dtype == torch.uint8
    assert obs["agents"].shape == obs["obstacles"].shape == (t, n, fov, fov)
    assert "action_mask" not in obs.keys()  # lifted to the group
    assert td[GROUP, "action_mask"].shape == (t, n, 5) and td[GROUP, "action_mask"].dtype == torch.bool
    assert td[GROUP, "action"].shape == (t, n) and td[GROUP, "action"].dtype == torch.int64
    assert td["next", GROUP, "reward"].shape == (t, n, 1)
    for key in ("done", "terminated", "truncated"):
        assert td["next", GROUP, key].shape == (t, n, 1) and td["next", GROUP, key].dtype == torch.bool
        assert td["next", key].shape == (t, 1)
    assert td["state"].shape == (t, 3, 20, 20) and td["state"].dtype == torch.uint8
    info = td["next", GROUP, "info"]
    assert info["region"].dtype == info["subgoal_direction"].dtype == torch.int64
    assert info["collided"].dtype == torch.bool and info["region"].shape == (t, n)
    assert info["metrics_success"].dtype == torch.float32
    # the policy's actions are allowed ones
    assert td[GROUP, "action_mask"].gather(-1, td[GROUP, "action"].unsqueeze(-1)).all()
    # the step limit (12) truncates every agent at once, root done = all agents done, then a new episode
    done = td["next", GROUP, "done"].squeeze(-1)
    assert (done.all(-1) == done.any(-1)).all()
    assert done.all(-1).nonzero().flatten().tolist() == [11]
    assert td["next", "truncated"][11].item() and not td["next", "terminated"][11].item()
    assert (td["next", "done"].squeeze(-1) == done.all(-1)).all()
    steps = td["next", GROUP, "info", "metrics_steps"][:, 0]
    assert steps[11] == 12 and steps[12] == 1


def test_options_rollout_shapes_and_dtypes():
    env = make_options_env(SMALL, seed=0)
    td = rollout_from_seed(env, 10, seed=3)
    n = SMALL["num_agents"]
    obs = td[GROUP, "observation"]
    assert obs["agents"].shape == obs["targets"].shape == (10, n, 5, 5) and obs["agents"].dtype == torch.int32
    assert obs["heuristic"].shape == (10, n, 4, 5, 5) and obs["off_map"].dtype == torch.uint8
    assert obs["came_from"].shape == (10, n, 5)
    info = td[GROUP, "info"]
    assert info["needs_subgoal"].dtype == info["invalid_subgoal"].dtype == torch.bool
    assert info["duration"].dtype == torch.int64 and info["duration"].shape == (10, n)
    assert info["needs_subgoal"][0].all() and (info["duration"][0] == 0).all()  # the reset: all decide


def test_use_mask_keeps_agents_alive_on_the_terminal_step():
    env = make_primitive_env(SMALL, use_mask=True)
    td = rollout_from_seed(env, 14, seed=2)
    assert td["next", "done"][11].item()
    assert td[GROUP, "mask"].all() and td["next", GROUP, "mask"].all()


def test_metrics_can_be_left_out():
    env = make_primitive_env(SMALL, metrics=False)
    td = rollout_from_seed(env, 13, seed=2)
    assert not [k for k in td["next", GROUP, "info"].keys() if k.startswith("metrics_")]
    assert env.last_metrics["steps"] == 12  # the adapter keeps the last episode's final metrics


# ---------------------------------------------------------------------- equal to the PettingZoo env
def replay_pettingzoo(level: str, seed: int, actions: torch.Tensor) -> list[dict]:
    """Step the plain PettingZoo env with the same actions (resetting without a seed after an episode
    ends, like TorchRL does) and record what each step saw."""
    env = mapf_regions_env.parallel_env(level=level, **SMALL)
    obs, infos = env.reset(seed=seed)
    records = []
    for joint in actions.tolist():
        state, metrics = env.state(), env.metrics()
        nxt, rewards, terms, truncs, next_infos = env.step(dict(zip(env.possible_agents, joint)))
        records.append(
            {
                "obs": obs,
                "info": infos,
                "metrics": metrics,
                "state": state,
                "next_obs": nxt,
                "next_info": next_infos,
                "next_metrics": env.metrics(),
                "next_state": env.state(),
                "reward": rewards,
                "terminated": terms,
                "truncated": truncs,
            }
        )
        obs, infos = env.reset() if not env.agents else (nxt, next_infos)
    return records


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_tensordict_equals_pettingzoo(level):
    env = FACTORIES[level](SMALL)
    steps = 20 if level == "primitive" else 12
    td = rollout_from_seed(env, steps, seed=5)
    records = replay_pettingzoo(level, 5, td[GROUP, "action"])
    assert td["next", "done"].any()  # the comparison crosses an episode boundary
    final = None
    for t, rec in enumerate(records):
        for prefix, obs, info, metrics, state in (
            ((), rec["obs"], rec["info"], rec["metrics"], rec["state"]),
            (("next",), rec["next_obs"], rec["next_info"], rec["next_metrics"], rec["next_state"]),
        ):
            sub = td[t][(*prefix, GROUP)]
            for key in sub["observation"].keys():
                assert np.array_equal(sub["observation", key].numpy(), stack(obs, key)), (t, prefix, key)
            # also on the terminal step, where PettingZoo has emptied env.agents
            assert np.array_equal(sub["action_mask"].numpy(), stack(obs, "action_mask").astype(bool)), (
                t,
                prefix,
            )
            for key in next(iter(info.values())):
                assert np.array_equal(sub["info", key].numpy(), stack(info, key)), (t, prefix, key)
            for name, metric in metrics.items():  # the adapter's running metrics, on every step
                got = sub["info", f"metrics_{name}"].numpy()
                np.testing.assert_allclose(got, np.full(got.shape, metric), rtol=1e-6, equal_nan=True)
            assert np.array_equal(td[t][(*prefix, "state")].numpy(), state)
        nxt = td[t]["next", GROUP]
        np.testing.assert_allclose(nxt["reward"].squeeze(-1).numpy(), stack_scalar(rec["reward"]), rtol=1e-6)
        assert np.array_equal(nxt["terminated"].squeeze(-1).numpy(), stack_scalar(rec["terminated"]))
        assert np.array_equal(nxt["truncated"].squeeze(-1).numpy(), stack_scalar(rec["truncated"]))
        done = rec["terminated"]["agent_0"] or rec["truncated"]["agent_0"]
        assert td[t]["next", "done"].item() == done
        final = rec["next_metrics"] if done else final
    assert final is not None
    np.testing.assert_equal(env.last_metrics, final)  # the adapter keeps the last final metrics


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_stacked_wrapper_equals_the_stock_pettingzoo_wrapper(level):
    """The array fast path writes exactly what TorchRL's per-agent `PettingZooWrapper` writes: same
    specs, and leaf for leaf the same values and dtypes over episodes (crossing episode ends)."""
    kwargs = {
        "group_map": MarlGroupMapType.ALL_IN_ONE_GROUP,
        "use_mask": False,
        "done_on_any": False,
        "categorical_actions": True,
        "return_state": True,
    }
    envs = [
        cls(TorchRLInfoAdapter(mapf_regions_env.parallel_env(level=level, **SMALL)), **kwargs)
        for cls in (PettingZooWrapper, StackedPettingZooWrapper)
    ]
    assert envs[1]._stacked and envs[0].full_observation_spec == envs[1].full_observation_spec
    trajectories = []
    for env in envs:
        env.set_seed(11)
        trajectories.append(env.rollout(40, MaskedRandomPolicy(seed=2), break_when_any_done=False))
    stock, stacked = trajectories
    assert int(stock["next", "done"].sum()) >= 2  # several episodes, auto-reset in between
    assert set(stock.keys(True, True)) == set(stacked.keys(True, True))
    for key in stock.keys(True, True):
        a, b = stock.get(key), stacked.get(key)
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert torch.equal(a, b), key
    group_action = envs[1].full_action_spec[GROUP, "action"]
    assert torch.equal(group_action.mask, envs[0].full_action_spec[GROUP, "action"].mask)


def test_stacked_wrapper_falls_back_to_per_agent_code_with_use_mask():
    env = make_primitive_env(SMALL, use_mask=True)
    assert not env.base_env._stacked
    td = env.rollout(3, MaskedRandomPolicy(seed=0))
    assert td[GROUP, "mask"].all()


def stack_scalar(per_agent: dict) -> np.ndarray:
    return np.array([per_agent[a] for a in sorted(per_agent, key=_agent_index)])


# ------------------------------------------------------------------------------------ options level
def test_options_durations_are_consistent_and_sum_to_the_episode_length():
    options = {**SMALL, "max_episode_steps": 25}
    env = make_options_env(options)
    td = env.rollout(200, MaskedRandomPolicy(seed=1), auto_reset=False, tensordict=env.reset(seed=4))
    done = td["next", "done"].squeeze(-1)
    assert done[-1] and not done[:-1].any()  # rollout stops at the episode's end
    info, next_info = td[GROUP, "info"], td["next", GROUP, "info"]
    elapsed = next_info["metrics_steps"][:, 0] - info["metrics_steps"][:, 0]  # primitive steps per decision
    assert (elapsed >= 1).all()
    length = int(next_info["metrics_steps"][-1, 0])
    assert int(elapsed.sum()) == length
    assert length == 25 or td["next", "terminated"][-1].item()
    # an agent that decided restarts its clock; the others' keep running
    expected = torch.where(info["needs_subgoal"], 0, info["duration"]) + elapsed[:, None]
    assert torch.equal(next_info["duration"], expected)
    # an option ends where the next needs_subgoal is set (or at the end): those durations tile the episode
    ended = next_info["needs_subgoal"] | done[:, None]
    assert (torch.where(ended, next_info["duration"], 0).sum(0) == length).all()
    # the reward F is paid only when an option ends
    assert (td["next", GROUP, "reward"].squeeze(-1)[~ended] == 0).all()


def test_options_ignore_actions_of_agents_with_a_running_option():
    base = MaskedRandomPolicy(seed=2)

    def scrambled(td: TensorDictBase) -> TensorDictBase:
        td = base(td)
        action, needs = td[GROUP, "action"], td[GROUP, "info", "needs_subgoal"]
        td[GROUP, "action"] = torch.where(needs, action, (action + 1 + td["agents", "info", "region"]) % 5)
        return td

    env = make_options_env(SMALL)
    ref = rollout_from_seed(env, 15, seed=6, policy_seed=2)
    td = env.rollout(15, scrambled, auto_reset=False, tensordict=env.reset(seed=6), break_when_any_done=False)
    assert not torch.equal(ref[GROUP, "action"], td[GROUP, "action"])  # the scrambling did something
    assert_same_leaves(ref.exclude((GROUP, "action")), td.exclude((GROUP, "action")))


# ------------------------------------------------------------------------------------------ seeding
def test_batched_seeding_reproducible_and_distinct_per_worker():
    factory = functools.partial(make_primitive_env, SMALL)
    runs = []
    for seed in (7, 7, 8):
        env = make_batched_env(factory, 3, serial=True, seed=seed)
        runs.append(env.rollout(15, MaskedRandomPolicy(seed=0), break_when_any_done=False))
        env.close()
    assert runs[0].batch_size == (3, 15)
    assert_same_leaves(runs[0], runs[1])
    obstacles = runs[0]["state"][:, 0, 0]  # (worker, H, W) at t = 0
    for i in range(3):
        for j in range(i):
            assert not torch.equal(obstacles[i], obstacles[j]), (i, j)
    assert not torch.equal(runs[2]["state"][:, 0], runs[0]["state"][:, 0])
    # a single env seeded like worker 0 draws worker 0's instances
    single = make_primitive_env(SMALL, seed=7)
    assert torch.equal(single.reset()["state"], runs[0]["state"][0, 0])


def test_reset_with_per_worker_seeds_starts_the_pettingzoo_instances():
    env = make_batched_env(functools.partial(make_primitive_env, SMALL), 2, serial=True)
    td = env.reset(list_of_kwargs=[{"seed": 21}, {"seed": 22}])
    for i, seed in enumerate((21, 22)):
        plain = mapf_regions_env.parallel_env(**SMALL)
        plain.reset(seed=seed)
        assert np.array_equal(td["state"][i].numpy(), plain.state())
    env.close()


@pytest.mark.slow
def test_parallel_env_workers_match_serial_env():
    factory = functools.partial(make_options_env, SMALL)
    parallel = make_batched_env(factory, 2, serial=False, seed=3)
    try:
        check_env_specs(parallel)
        parallel.set_seed(3)  # check_env_specs used up instances
        got = parallel.rollout(12, MaskedRandomPolicy(seed=0), break_when_any_done=False)
    finally:
        parallel.close()
    serial = make_batched_env(factory, 2, serial=True, seed=3)
    want = serial.rollout(12, MaskedRandomPolicy(seed=0), break_when_any_done=False)
    serial.close()
    assert_same_leaves(got, want)


# ------------------------------------------------------------------------------------- positions
@pytest.mark.parametrize("level", ["primitive", "options"])
def test_position_transform_writes_the_agents_cells_at_reset_and_step(level):
    env = FACTORIES[level](SMALL)
    plain = mapf_regions_env.parallel_env(level=level, **SMALL)
    td = rollout_from_seed(env, 14, seed=4)
    _, infos = plain.reset(seed=4)
    assert td[GROUP, "position"].shape == (14, SMALL["num_agents"], 2)
    assert td[GROUP, "position"].dtype == torch.int64
    assert np.array_equal(td[GROUP, "position"][0].numpy(), plain.positions())  # the reset step
    for t, joint in enumerate(td[GROUP, "action"].tolist()):
        plain.step(dict(zip(plain.possible_agents, joint)))
        assert np.array_equal(td["next", GROUP, "position"][t].numpy(), plain.positions()), t
        if not plain.agents:  # the episode ended: TorchRL reset the env without a seed
            break
    # it is the (row, col) info pair, also after a reset inside the rollout
    info = td["next", GROUP, "info"]
    assert torch.equal(td["next", GROUP, "position"], torch.stack([info["row"], info["col"]], -1))
    assert (GROUP, "position") in env.observation_spec.keys(True, True)


def test_position_can_be_left_out_and_batched_envs_carry_it():
    env = make_primitive_env(SMALL, position=False)
    assert (GROUP, "position") not in env.reset(seed=0).keys(True, True)
    batched = make_batched_env(functools.partial(make_primitive_env, SMALL), 2, serial=True, seed=1)
    td = batched.rollout(3, MaskedRandomPolicy(seed=0))
    assert td["next", GROUP, "position"].shape == (2, 3, SMALL["num_agents"], 2)
    check_env_specs(batched)
    batched.close()
