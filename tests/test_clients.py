"""Real clients that nobody here wrote, on both levels at 20x20 / 4 agents with 40-step episodes:
gymnasium vector envs and wrappers, SuperSuit, stable-baselines3 (checker and a short PPO run) and
TorchRL's stock `PettingZooWrapper`. Each runs several episodes with the actions it draws from the
declared action spaces, so an action the space contains must not raise and no info key may appear
mid-run."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
import supersuit
import torch
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from gymnasium.wrappers import RecordEpisodeStatistics
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

import mapf_regions_env

STEPS = 40  # the env's own limit, `max_cycles` (gymnasium.make's max_episode_steps is its TimeLimit)
SMALL = dict(map_size=20, num_agents=4)
JOINT = {"primitive": "mapf_regions_env/MAPF-v0", "options": "mapf_regions_env/MAPFOptions-v0"}


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(unconventional shape|image|PettingZoo in TorchRL).*")
        yield


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_gymnasium_vector_envs_sync_and_async_give_the_same_episodes(level):
    def run(mode: str):
        envs = gymnasium.make_vec(
            JOINT[level], num_envs=2, vectorization_mode=mode, max_cycles=STEPS, **SMALL
        )
        obs, info = envs.reset(seed=3)
        keys = {k for k in info if not k.startswith("_")}
        envs.action_space.seed(0)
        trace, ends = [], 0
        for _ in range(120):
            obs, rew, term, trunc, info = envs.step(envs.action_space.sample())
            assert envs.observation_space.contains(obs) and rew.shape == (2,)
            # every info key, in every sub-env, at every step (gymnasium masks the missing ones)
            assert {k for k in info if not k.startswith("_")} == keys
            assert all(info[f"_{k}"].all() for k in keys)
            trace.append((obs["agents"].copy(), rew.copy()))
            ends += int((term | trunc).sum())
            if trunc.any():  # the episode's metrics, read before the next step's auto-reset
                metrics = envs.call("metrics")
                assert all(metrics[i]["steps"] == STEPS for i in np.flatnonzero(trunc))
        envs.close()
        return trace, ends, keys

    sync, ends, keys = run("sync")
    asynchronous, _, _ = run("async")
    assert ends >= 4  # at least two episodes per sub-env, auto-reset in between
    assert "rewards" in keys and ("invalid_subgoal" in keys) == (level == "options")
    for (a, ra), (b, rb) in zip(sync, asynchronous):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ra, rb)


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_record_episode_statistics_counts_the_episode(level):
    env = RecordEpisodeStatistics(gymnasium.make(JOINT[level], max_cycles=STEPS, **SMALL))
    env.reset(seed=0)
    env.action_space.seed(0)
    total, steps = 0.0, 0
    while True:
        _, rew, term, trunc, info = env.step(env.action_space.sample())
        total, steps = total + rew, steps + 1
        if term or trunc:
            break
    assert info["episode"]["l"] == steps and info["episode"]["r"] == pytest.approx(total)
    metrics = env.unwrapped.metrics()
    assert metrics["steps"] <= STEPS and (metrics["steps"] == steps if level == "primitive" else steps >= 1)
    # an episode ends before the step limit only by success
    assert (metrics["steps"] < STEPS) == bool(term) == (metrics["success"] == 1.0)


def test_gymnasium_check_env_on_the_options_level_with_its_defaults():
    env = gymnasium.make(JOINT["options"], max_cycles=STEPS, **SMALL)
    gymnasium_check_env(env.unwrapped)
    assert env.unwrapped.options.config.invalid_subgoal == "shortest_route"


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_supersuit_vector_env_over_several_episodes(level):
    par = mapf_regions_env.parallel_env(level=level, max_cycles=STEPS, **SMALL)
    venv = supersuit.pettingzoo_env_to_vec_env_v1(par)
    assert venv.num_envs == 4  # one sub-env per agent
    obs, infos = venv.reset(seed=1)
    keys = set(infos[0])
    venv.action_space.seed(1)
    batched = gymnasium.vector.utils.batch_space(venv.observation_space, 4)
    ends = 0
    for _ in range(100):
        actions = np.array([venv.action_space.sample() for _ in range(venv.num_envs)])
        obs, rew, term, trunc, infos = venv.step(actions)
        assert batched.contains(obs) and rew.shape == (4,)
        end = bool(term[0] or trunc[0])
        np.testing.assert_array_equal(term | trunc, np.full(4, end))  # all agents end together
        # SuperSuit itself adds the terminal observation at an episode's end (then resets)
        assert all(set(info) == keys | ({"terminal_observation"} if end else set()) for info in infos)
        ends += end
    assert ends >= 2


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_stable_baselines3_check_env_and_a_short_ppo_run(level):
    env = gymnasium.make(JOINT[level], max_cycles=STEPS, **SMALL)
    sb3_check_env(env.unwrapped)
    torch.manual_seed(0)
    model = PPO(
        "MultiInputPolicy",
        env,
        n_steps=128,
        batch_size=64,
        n_epochs=1,
        policy_kwargs=dict(net_arch=[16]),
        seed=0,
        device="cpu",
    )
    model.learn(256)
    assert model.num_timesteps == 256
    episodes = list(model.ep_info_buffer)  # SB3's Monitor: one entry per finished episode
    assert len(episodes) >= (6 if level == "primitive" else 1)
    assert all(e["l"] <= STEPS for e in episodes)
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_torchrl_stock_wrapper_rolls_out_several_episodes(level):
    par = mapf_regions_env.parallel_env(level=level, max_cycles=STEPS, **SMALL)
    env = PettingZooWrapper(par, use_mask=True, done_on_any=False)
    env.set_seed(0)
    td = env.rollout(100, break_when_any_done=False)
    assert td.batch_size == (100,)
    done = td["next", "done"].squeeze(-1)
    ends = torch.nonzero(done).squeeze(-1)
    assert ends.numel() >= 2
    group = next(iter(env.group_map))
    info, next_info = td[group, "info"], td["next", group, "info"]
    assert set(info.keys()) == set(next_info.keys()) >= {"region", "collided"}
    if level == "primitive":
        assert ends.tolist()[:2] == [STEPS - 1, 2 * STEPS - 1]  # truncated after 40 moves each
        reward = td["next", group, "reward"]
        assert torch.equal(reward, reward[:, :1].expand_as(reward))  # team mode: one value for all
    else:
        # an option's length is `duration` where it ended; per agent they add up to 40 per episode
        ended = next_info["needs_subgoal"].bool() | done[:, None]
        last = int(ends[-1]) + 1
        total = torch.where(ended, next_info["duration"], 0)[:last].sum(0)
        assert (total == STEPS * ends.numel()).all()
