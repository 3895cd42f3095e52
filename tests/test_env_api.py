"""The primitive-level env through PettingZoo's and gymnasium's own checks, plus determinism."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
)
from pettingzoo.utils.conversions import parallel_to_aec

import mapf_regions_env
from mapf_regions_env import PrimitiveJointEnv, PrimitiveParallelEnv

SMALL = dict(map_size=20, num_agents=6, max_episode_steps=60)


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Observation is not a NumPy array")
        yield


def test_is_a_real_parallel_env():
    env = mapf_regions_env.parallel_env(**SMALL)
    assert isinstance(env, pettingzoo.ParallelEnv)
    assert env.possible_agents == [f"agent_{i}" for i in range(6)]
    assert env.metadata["name"] == "mapf_regions_env_v0"


def test_pettingzoo_parallel_api_test():
    parallel_api_test(mapf_regions_env.parallel_env(**SMALL), num_cycles=100)


def test_pettingzoo_api_test_on_the_aec_conversion():
    api_test(parallel_to_aec(mapf_regions_env.parallel_env(**SMALL)), num_cycles=100)
    api_test(mapf_regions_env.env(**SMALL), num_cycles=50)


def test_pettingzoo_render_test():
    render_test(lambda render_mode=None: mapf_regions_env.env(render_mode=render_mode, **SMALL))


def test_pettingzoo_max_cycles_test():
    max_cycles_test(mapf_regions_env)  # parallel_env(max_cycles=4) and env(max_cycles=4)


def test_gymnasium_check_env():
    env = gymnasium.make("mapf_regions_env/MAPF-v0", **SMALL)
    check_env(env.unwrapped)
    assert env.action_space == gymnasium.spaces.MultiDiscrete([5] * 6)
    obs, _ = env.reset(seed=0)
    assert obs["heuristic"].shape == (6, 4, 11, 11) and obs["agents"].dtype == np.uint8


def test_gymnasium_make_without_an_import_and_pettingzoo_registry():
    code = (
        "import gymnasium; e = gymnasium.make('mapf_regions_env:mapf_regions_env/MAPF-v0', map_size=20, "
        "num_agents=3, fov=7); o, _ = e.reset(seed=1); print(o['agents'].shape, e.unwrapped.core.config.fov)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "(3, 7, 7) 7"
    par = pettingzoo.make("parallel", "mapf_regions_env/MAPF-v0", map_size=20, num_agents=3)
    assert isinstance(par, PrimitiveParallelEnv) and par.config.num_agents == 3
    aec = pettingzoo.make("aec", "mapf_regions_env/MAPF-v0", map_size=20, num_agents=3)
    assert isinstance(aec, pettingzoo.AECEnv)


def _episode(env, seed):
    obs, infos = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [env.positions().copy()]
    rewards = []
    while env.agents:
        actions = {a: int(rng.integers(5)) for a in env.agents}
        obs, rew, term, trunc, infos = env.step(actions)
        trace.append(env.positions().copy())
        rewards.append([rew[a] for a in sorted(rew)])
        last = (obs, infos)
    return np.array(trace), np.array(rewards), last


def test_pettingzoo_seed_tests():
    parallel_seed_test(lambda: mapf_regions_env.parallel_env(**SMALL), num_cycles=50)
    seed_test(lambda: mapf_regions_env.env(**SMALL), num_cycles=50)


def test_whole_episode_determinism():
    a = _episode(mapf_regions_env.parallel_env(**SMALL), seed=5)
    b = _episode(mapf_regions_env.parallel_env(**SMALL), seed=5)
    c = _episode(mapf_regions_env.parallel_env(**SMALL), seed=6)
    assert len(a[0]) == SMALL["max_episode_steps"] + 1
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    for agent, o in a[2][0].items():
        for key in o:
            np.testing.assert_array_equal(o[key], b[2][0][agent][key])
    assert a[2][1] == b[2][1]
    assert not np.array_equal(a[0][0], c[0][0])


def test_reset_seed_draws_the_instance_and_a_fixed_instance_is_kept():
    env = mapf_regions_env.parallel_env(**SMALL)
    env.reset(seed=1)
    first = env.instance
    env.reset(seed=1)
    assert env.instance == first
    env.reset(seed=2)
    assert env.instance != first
    fixed = mapf_regions_env.generate_instance(20, 6, seed=9)
    env = mapf_regions_env.parallel_env(instance=fixed)
    env.reset(seed=1)
    env.reset(seed=2)
    assert env.instance is fixed and env.config.max_episode_steps == 128


def test_infos_keep_their_keys_metrics_come_from_the_env_and_the_final_step_clears_agents():
    env = mapf_regions_env.parallel_env(map_size=20, num_agents=3, max_episode_steps=5)
    _, infos = env.reset(seed=0)
    keys = set(infos["agent_0"])
    for _ in range(5):
        obs, rew, term, trunc, infos = env.step({a: 0 for a in env.agents})
        assert all(set(info) == keys for info in infos.values())  # no key appears at the episode end
    assert all(trunc.values()) and not any(term.values())
    assert env.agents == []
    m = env.metrics()
    assert set(m) >= {
        "success",
        "average_steps",
        "makespan",
        "collisions_agents",
        "collisions_obstacles",
        "average_steps_lb",
        "makespan_lb",
    }
    assert m["success"] == 0.0 and m["steps"] == 5.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_terminates_when_all_agents_are_on_their_goals():
    from conftest import make_instance

    inst = make_instance("....", [(0, 0), (0, 3)], [(0, 1), (0, 3)])
    env = mapf_regions_env.parallel_env(instance=inst, region_size=2)
    env.reset()
    _, _, term, trunc, infos = env.step({"agent_0": 4})
    assert all(term.values()) and not any(trunc.values())
    assert env.metrics()["success"] == 1.0
    assert env.metrics()["makespan"] == 1.0


def test_joint_view_matches_the_parallel_env():
    par = mapf_regions_env.parallel_env(**SMALL)
    joint = PrimitiveJointEnv(**SMALL)
    po, _ = par.reset(seed=3)
    jo, _ = joint.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        for i, a in enumerate(par.possible_agents):
            for key in jo:
                np.testing.assert_array_equal(po[a][key], jo[key][i])
        act = rng.integers(0, 5, 6)
        po, pr, *_ = par.step(dict(zip(par.possible_agents, act.tolist())))
        jo, jr, _, _, info = joint.step(act)
        assert jr == pytest.approx(np.mean(list(pr.values())))
        np.testing.assert_array_equal(info["rewards"], [pr[a] for a in par.possible_agents])


@pytest.mark.parametrize("level", ["primitive", "options"])
def test_array_twins_of_reset_and_step_give_the_same_episode(level):
    dicts = mapf_regions_env.parallel_env(level=level, **SMALL)
    arrays = mapf_regions_env.parallel_env(level=level, **SMALL)
    names = dicts.possible_agents
    do, di = dicts.reset(seed=7)
    ao, ai = arrays.reset_arrays(seed=7)
    rng = np.random.default_rng(1)
    for t in range(200):
        for i, a in enumerate(names):
            for key in ao:
                np.testing.assert_array_equal(do[a][key], ao[key][i])
            for key in ai:
                assert di[a][key] == ai[key][i], (t, key)
        # a random allowed action per agent (the options level rejects forbidden subgoals)
        act = np.argmax(ao["action_mask"] * rng.random((len(names), 5)), axis=1)
        do, dr, dterm, dtrunc, di = dicts.step(dict(zip(names, act.tolist())))
        ao, ar, term, trunc, ai = arrays.step_arrays(act)
        np.testing.assert_array_equal(ar, [dr[a] for a in names])
        assert (term, trunc) == (dterm[names[0]], dtrunc[names[0]])
        if term or trunc:
            assert arrays.agents == [] and dicts.metrics() == arrays.metrics()
            break
    assert term or trunc
    with pytest.raises(RuntimeError, match="call reset"):
        arrays.step_arrays(act)
    arrays.reset_arrays(seed=0)
    with pytest.raises(ValueError, match="outside the action space"):
        arrays.step_arrays(np.full(len(names), 7))


def test_state_and_positions():
    env = mapf_regions_env.parallel_env(**SMALL)
    env.reset(seed=0)
    state = env.state()
    assert state.shape == (3, 20, 20) and env.state_space.contains(state)
    pos = env.positions()
    assert pos.shape == (6, 2)
    assert state[1].sum() == 6 and state[1][pos[:, 0], pos[:, 1]].all()
    assert np.array_equal(state[0].astype(bool), env.instance.obstacles)
    assert state[2][env.instance.goals[:, 0], env.instance.goals[:, 1]].all()


def test_rgb_and_ansi_frames():
    env = mapf_regions_env.parallel_env(render_mode="rgb_array", **SMALL)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    px = frame.shape[0] // 20
    assert frame.shape[:2] == (20 * px, 20 * px)
    r, c = env.positions()[0]
    centre = frame[r * px + px // 2 - 2, c * px + px // 2 - 2]  # inside the agent's filled square
    assert tuple(centre) not in {(250, 250, 250), (64, 64, 72)}
    text = mapf_regions_env.parallel_env(render_mode="ansi", **SMALL)
    text.reset(seed=0)
    lines = text.render().splitlines()
    assert lines[0].startswith("step 0/60") and len(lines) == 21
    assert sum(row.count("A") + row.count("*") for row in lines[1:]) == 6
