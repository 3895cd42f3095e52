"""The batched levels (`BatchedCore` / `PrimitiveVectorEnv`, `BatchedOptionsCore` / `OptionsVectorEnv`):
sub-env i behaves exactly like the single joint env reset with seed s + i, over whole episodes and
across NEXT_STEP autoresets."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, VectorEnv

import mapf_regions_env  # noqa: F401  (registers the ids)
from mapf_regions_env.envs.batched import BatchedCore, PrimitiveVectorEnv
from mapf_regions_env.envs.batched_options import OptionsVectorEnv
from mapf_regions_env.envs.joint import PrimitiveJointEnv
from mapf_regions_env.envs.options import OptionsJointEnv

INFO_KEYS = ("row", "col", "region", "subgoal_region", "subgoal_direction", "collided", "rewards")


def heading_policy(obs: dict, rng: np.random.Generator) -> np.ndarray:
    """Mostly along a heuristic channel at the agent's cell (so episodes also end in success)."""
    h = obs["heuristic"]
    c = h.shape[-1] // 2
    here = h[..., c, c]
    greedy = np.where(here.any(-1), here.argmax(-1) + 1, 0)
    return np.where(rng.random(greedy.shape) < 0.25, rng.integers(0, 5, greedy.shape), greedy).astype(
        np.int64
    )


def side_by_side(vec, singles: list, policy, info_keys: tuple, seed: int, steps: int) -> dict[str, int]:
    """Step `vec` and `singles` (one single env per sub-env) with the actions `policy(obs, rng)`
    draws; assert every output is equal. Counts the episode ends and the invalid subgoals."""
    b = vec.num_envs
    obs, info = vec.reset(seed=seed)
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    rng = np.random.default_rng(seed)
    pending = np.zeros(b, dtype=bool)
    ends = {"terminated": 0, "truncated": 0, "invalid": 0}
    for t in range(steps):
        for i in range(b):
            for key, value in single_obs[i].items():
                assert np.array_equal(obs[key][i], value), (t, i, key)
        actions = policy(obs, rng)
        obs, reward, term, trunc, info = vec.step(actions)
        for i, env in enumerate(singles):
            if pending[i]:  # NEXT_STEP: this step reset sub-env i, ignoring its actions
                single_obs[i] = env.reset()[0]
                assert reward[i] == 0.0 and not term[i] and not trunc[i]
                continue
            single_obs[i], r, te, tr, single_info = env.step(actions[i])
            assert (r, te, tr) == (reward[i], term[i], trunc[i]), (t, i)
            for key in info_keys:
                assert np.array_equal(single_info[key], info[key][i]), (t, i, key)
            ends["invalid"] += int(single_info.get("invalid_subgoal", np.zeros(1)).sum())
            if te or tr:
                ends["terminated" if te else "truncated"] += 1
                assert info["_metrics"][i]
                for key, value in env.core.metrics().items():
                    np.testing.assert_equal(info["metrics"][key][i], value, err_msg=key)
        pending = term | trunc
    return ends


def run_side_by_side(vec: PrimitiveVectorEnv, options: dict, seed: int, steps: int) -> dict[str, int]:
    """`side_by_side` with single joint envs and `heading_policy`."""
    singles = [PrimitiveJointEnv(**options) for _ in range(vec.num_envs)]
    return side_by_side(vec, singles, heading_policy, INFO_KEYS, seed, steps)


@pytest.mark.parametrize(
    "options",
    [
        dict(map_size=16, num_agents=4, max_episode_steps=30),
        dict(map_size=20, num_agents=6, max_episode_steps=40, reward_mode="individual", progress_reward=0.1),
        dict(map_size=18, num_agents=5, max_episode_steps=30, goal_approach=False, subgoal_reward_once=False),
        dict(map_size=20, num_agents=6, max_episode_steps=40, region_size=5, leave_part_farther=True),
    ],
)
def test_sub_envs_equal_single_envs_over_whole_episodes(options):
    vec = PrimitiveVectorEnv(num_envs=4, **options)
    ends = run_side_by_side(vec, options, seed=7, steps=150)
    assert ends["terminated"] >= 2 and ends["truncated"] >= 2  # both kinds of ends, autoreset after each


def test_grown_tables_keep_the_single_envs_episodes():
    """Padded tables without headroom grow when a sub-env resets to a larger instance: the episodes
    stay the single env's (route tie-breaks included, each drawn from the sub-env's own generator)."""
    options = dict(map_size=20, num_agents=8, max_episode_steps=30)
    vec = PrimitiveVectorEnv(num_envs=3, **options)
    vec.core = BatchedCore(vec.config, 3, headroom=0.0)
    vec.reset(seed=3)
    first = dict(vec.core.cap)
    ends = run_side_by_side(vec, options, seed=3, steps=130)
    assert sum(ends.values()) >= 9
    assert all(vec.core.cap[k] > first[k] for k in first)  # parts, edges and slots all grew mid-run


def last_valid_direction(core, agents: np.ndarray) -> np.ndarray:
    """A deterministic meta controller (often not the route's choice): the highest allowed direction."""
    return np.where(core.valid_directions(agents)[:, 1:], np.arange(1, 5), 0).max(axis=1)


def test_a_meta_controller_sets_every_sub_envs_subgoals_as_in_the_single_env():
    """``make_vec(..., meta_controller=f)`` (`BatchedCore(meta_controller=f)`): f picks the subgoals at
    the resets (on each instance's core) and at every region change (on the batch, global agents),
    and sub-env i stays the single env under the same f over whole episodes; a controller that is not
    callable fails, and the options level takes none."""
    options = dict(map_size=20, num_agents=6, max_episode_steps=40, region_size=5)
    calls = []

    def meta(core, agents):
        calls.append(isinstance(core, BatchedCore))
        return last_valid_direction(core, agents)

    vec = gymnasium.make_vec(
        "mapf_regions_env/MAPF-v0", num_envs=3, vectorization_mode="vector_entry_point", meta_controller=meta,
        **options,
    )  # fmt: skip
    assert vec.core.meta_controller is meta
    ends = run_side_by_side(vec, {**options, "meta_controller": meta}, seed=5, steps=100)
    assert sum(ends.values()) >= 3 and any(calls) and not all(calls)  # both kinds of calls happened
    route = PrimitiveVectorEnv(num_envs=3, **options)
    a, _ = vec.reset(seed=5)
    b, _ = route.reset(seed=5)
    assert not np.array_equal(a["heuristic"], b["heuristic"])  # other subgoals than the route's
    with pytest.raises(ValueError, match="meta_controller must be a callable"):
        BatchedCore(vec.config, 2, meta_controller="route")
    with pytest.raises(ValueError, match="meta_controller: with auto_subgoals=False"):
        BatchedCore(vec.config, 2, auto_subgoals=False, meta_controller=meta)
    with pytest.raises(ValueError, match="meta_controller: the options level's subgoals are its actions"):
        OptionsVectorEnv(num_envs=2, meta_controller=meta, **options)

    def floats_on_the_batch(core, agents):  # valid at the resets, floats once the batch asks
        d = last_valid_direction(core, agents)
        return d.astype(np.float64) if isinstance(core, BatchedCore) else d

    bad = PrimitiveVectorEnv(num_envs=2, meta_controller=floats_on_the_batch, **options)
    bad.reset(seed=5)
    with pytest.raises(ValueError, match=r"meta_controller directions must be \(\d+,\) integers, got float"):
        for _ in range(40):
            bad.step(bad.action_space.sample())


def test_make_vec_and_seeding():
    vec = gymnasium.make_vec(
        "mapf_regions_env/MAPF-v0",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        map_size=16,
        num_agents=3,
    )
    assert isinstance(vec, VectorEnv) and isinstance(vec, PrimitiveVectorEnv)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, _ = vec.reset(seed=5)
    assert vec.observation_space.contains(obs)
    assert obs["heuristic"].shape == (3, 3, 4, 11, 11)
    for i in range(3):  # sub-env i is the single env reset with seed 5 + i
        single, _ = PrimitiveJointEnv(map_size=16, num_agents=3).reset(seed=5 + i)
        for key in single:
            assert np.array_equal(obs[key][i], single[key])
    again, _ = vec.reset(seed=[6, 7, None])
    for key in obs:
        assert np.array_equal(again[key][:2], obs[key][1:])
    _, reward, term, trunc, info = vec.step(vec.action_space.sample())
    assert reward.shape == term.shape == trunc.shape == (3,) and info["rewards"].shape == (3, 3)
    with pytest.raises(ValueError, match=r"actions must have shape \(3, 3\)"):
        vec.step(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match="action 7 for agent 1 of env 2"):
        vec.step(np.array([[0, 0, 0], [0, 0, 0], [0, 7, 0]]))
    with pytest.raises(ValueError, match="num_envs must be an int >= 1, got 0"):
        PrimitiveVectorEnv(num_envs=0)


OPTION_INFO_KEYS = (*INFO_KEYS, "needs_subgoal", "duration", "invalid_subgoal")


def route_subgoals(obs: dict, rng: np.random.Generator) -> np.ndarray:
    """Mostly the route's subgoals, a fifth random (some of those forbidden, so the shortest-route
    fallback runs)."""
    mask = obs["action_mask"].astype(bool)
    c = obs["heuristic"].shape[-1] // 2
    route = mask.copy()
    route[..., 1:] &= obs["heuristic"][..., c, c] == 1  # the env's route directions (and 0 at home)
    allowed = np.where(route, rng.random(mask.shape), -1.0).argmax(-1)
    return np.where(rng.random(allowed.shape) < 0.2, rng.integers(0, 5, allowed.shape), allowed)


def run_options_side_by_side(vec: OptionsVectorEnv, options: dict, seed: int, steps: int) -> dict[str, int]:
    """`side_by_side` with one `OptionsJointEnv` per sub-env and `route_subgoals`."""
    singles = [OptionsJointEnv(**options) for _ in range(vec.num_envs)]
    return side_by_side(vec, singles, route_subgoals, OPTION_INFO_KEYS, seed, steps)


@pytest.mark.parametrize(
    "options",
    [
        dict(map_size=20, num_agents=4, max_episode_steps=40, region_size=5),
        dict(map_size=24, num_agents=6, max_episode_steps=60, region_size=6, region_progress_reward=0.5),
        dict(map_size=20, num_agents=4, max_episode_steps=40, region_size=5, leave_part_farther=True),
    ],
)
def test_options_sub_envs_equal_single_envs_over_whole_episodes(options):
    vec = gymnasium.make_vec(
        "mapf_regions_env/MAPFOptions-v0", num_envs=3, vectorization_mode="vector_entry_point", **options
    )
    assert isinstance(vec, OptionsVectorEnv) and vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    ends = run_options_side_by_side(vec, options, seed=11, steps=120)
    assert ends["terminated"] >= 5 and ends["truncated"] >= 2 and ends["invalid"] >= 10


def test_options_vector_env_checks_its_input():
    vec = OptionsVectorEnv(num_envs=2, map_size=20, num_agents=3, region_size=5)
    obs, _ = vec.reset(seed=0)
    assert vec.observation_space.contains(obs) and obs["heuristic"].shape == (2, 3, 4, 5, 5)
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        vec.step(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match="action 9 for agent 2 of env 1 is outside"):
        vec.step(np.array([[0, 0, 0], [0, 0, 9]]))
    strict = OptionsVectorEnv(num_envs=2, map_size=20, num_agents=3, region_size=5, invalid_subgoal="raise")
    obs, _ = strict.reset(seed=0)
    forbidden = np.where(obs["action_mask"] == 0, np.arange(5), -1).max(-1)
    before = strict.core.core.pos.copy()
    with pytest.raises(ValueError, match=r"subgoal direction \d for agent 0 of env 0 in region \d+ is not"):
        strict.step(np.maximum(forbidden, 0))
    assert np.array_equal(strict.core.core.pos, before) and strict.core.core.t.tolist() == [0, 0]
    with pytest.raises(ValueError, match="low_level must be a callable"):
        OptionsVectorEnv(num_envs=2, low_level=3)


def test_every_view_of_both_levels_checks_its_actions_with_one_rule():
    """`core.check_actions` is the one check of the joint views and vector envs of both levels: the
    shape, an integer dtype, then the first move outside [0, 5) with its agent (and env)."""
    options = dict(map_size=20, num_agents=3, region_size=5)
    views = [
        (PrimitiveJointEnv(**options), "agent 2"),
        (OptionsJointEnv(**options), "agent 2"),
        (PrimitiveVectorEnv(num_envs=2, **options), "agent 2 of env 1"),
        (OptionsVectorEnv(num_envs=2, **options), "agent 2 of env 1"),
    ]
    for env, name in views:
        env.reset(seed=0)
        shape = env.action_space.shape
        with pytest.raises(ValueError, match=rf"actions must have shape \({shape[0]},"):
            env.step(np.zeros(shape + (1,), dtype=np.int64))
        with pytest.raises(ValueError, match=r"actions must be integers in \[0, 5\), got dtype float64"):
            env.step(np.zeros(shape))
        bad = np.zeros(shape, dtype=np.int64)
        bad.reshape(-1)[-1] = 5
        with pytest.raises(ValueError, match=rf"action 5 for {name} is outside the action space \[0, 5\)"):
            env.step(bad)
        clock = env.core.core.t if isinstance(env, OptionsVectorEnv) else getattr(env.core, "sim", env.core).t
        assert np.all(clock == 0)  # refused before any state changed
        obs, *_ = env.step(np.zeros(shape, dtype=np.int64))
        assert env.observation_space.contains(obs)
