"""The options level: PettingZoo/gymnasium checks, option bookkeeping, region observations."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, parallel_api_test

import mapf_regions_env
from conftest import make_instance
from mapf_regions_env import OptionsJointEnv, OptionsParallelEnv
from mapf_regions_env.controllers import CongestionAwarePolicy, GreedyController, ShortestRoutePolicy
from mapf_regions_env.regions import UNREACHABLE

SMALL = dict(map_size=20, num_agents=5, max_episode_steps=60)


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Observation is not a NumPy array")
        warnings.filterwarnings("ignore", message="Observation space for each agent probably")
        yield


def test_pettingzoo_checks():
    env = mapf_regions_env.parallel_env(level="options", **SMALL)
    assert isinstance(env, OptionsParallelEnv) and isinstance(env, pettingzoo.ParallelEnv)
    parallel_api_test(env, num_cycles=100)
    api_test(mapf_regions_env.options_env(**SMALL), num_cycles=60)


def test_gymnasium_check_env_and_registries():
    env = gymnasium.make("mapf_regions_env/MAPFOptions-v0", invalid_subgoal="shortest_route", **SMALL)
    check_env(env.unwrapped)
    assert env.action_space == gymnasium.spaces.MultiDiscrete([5] * 5)
    par = pettingzoo.make("parallel", "mapf_regions_env/MAPFOptions-v0", **SMALL)
    assert isinstance(par, OptionsParallelEnv)


def _run(env, policy, seed):
    obs, infos = env.reset(seed=seed)
    assert all(infos[a]["needs_subgoal"] for a in env.agents)  # everyone decides first
    total_duration = dict.fromkeys(env.possible_agents, 0)
    rewards = dict.fromkeys(env.possible_agents, 0.0)
    trace = []
    while env.agents:
        stacked = {k: np.stack([obs[a][k] for a in env.possible_agents]) for k in obs["agent_0"]}
        needing = [a for a in env.agents if infos[a]["needs_subgoal"]]
        t0 = env.core.sim.t
        obs, rew, term, trunc, infos = env.step(dict(zip(env.possible_agents, policy(stacked).tolist())))
        trace.append(env.positions().copy())
        ran = env.core.sim.t - t0
        assert ran >= 1
        for a in env.possible_agents:
            rewards[a] += rew[a]
            ended = infos[a]["needs_subgoal"] or term[a] or trunc[a]
            if ended:
                total_duration[a] += infos[a]["duration"]
            else:
                assert rew[a] == 0.0  # F is paid when the option ends
        # the loop stops only when some option ends (or the episode does), and only the deciding
        # agents' durations restart
        ended_now = [a for a in env.possible_agents if infos[a]["needs_subgoal"]]
        if not (any(term.values()) or any(trunc.values())):
            assert ended_now
        for a in env.possible_agents:
            if a not in needing:
                assert infos[a]["duration"] > ran or infos[a]["duration"] == ran
    return total_duration, rewards, np.array(trace), infos


@pytest.mark.parametrize("seed, size", [(3, 40), (5, 30)])
def test_option_bookkeeping_is_exact(seed, size):
    env = mapf_regions_env.parallel_env(level="options", map_size=size, num_agents=10)
    arrivals = np.zeros(10)

    def count(core):
        nonlocal arrivals
        arrivals += core.last_events.arrived

    env.options.on_primitive_step = count
    durations, rewards, trace, infos = _run(env, ShortestRoutePolicy(seed), seed=seed)
    length = env.core.sim.t
    assert all(d == length for d in durations.values())  # durations sum to the episode length
    assert env.metrics()["steps"] == length and "metrics" not in infos["agent_0"]
    assert [rewards[a] for a in env.possible_agents] == arrivals.tolist()  # F once per arrival
    assert arrivals.sum() >= 1


def test_needs_subgoal_exactly_when_an_option_ends_and_f_once_per_arrival():
    # corridor of two 3-cell regions; agent 0 walks right to its goal in the second region
    inst = make_instance("......", [(0, 0), (0, 5)], [(0, 4), (0, 5)])
    env = OptionsParallelEnv(
        instance=inst,
        region_size=3,
        low_level=GreedyController(0, yield_prob=0, sidestep_prob=0, goal_yield_prob=0),
    )
    obs, infos = env.reset()
    assert obs["agent_0"]["action_mask"].tolist() == [0, 0, 0, 0, 1]  # only "right" is a region edge
    assert obs["agent_1"]["action_mask"].tolist() == [1, 0, 0, 1, 0]  # in its goal region
    obs, rew, term, trunc, infos = env.step({"agent_0": 4, "agent_1": 0})
    # agent 0 needs 3 primitive steps to enter region 1: its option ends, agent 1's (sitting on its
    # goal) does not
    assert env.core.sim.t == 3 and infos["agent_0"]["needs_subgoal"] and not infos["agent_1"]["needs_subgoal"]
    assert infos["agent_0"]["duration"] == 3 and rew == {"agent_0": 0.0, "agent_1": 0.0}
    obs, rew, term, trunc, infos = env.step({"agent_0": 0, "agent_1": 3})  # agent 1's action is ignored
    assert env.core.sim.t == 4 and all(term.values())
    assert rew["agent_0"] == 1.0 and infos["agent_0"]["duration"] == 1  # F paid once, on arrival
    assert rew["agent_1"] == 0.0 and infos["agent_1"]["duration"] == 4
    assert env.core.sub_dir[1] == 0


def test_the_low_level_sees_the_observation_of_the_subgoals_just_set():
    """After a decision the low level's first primitive observation carries the new subgoals'
    heuristic channels (not those of the route subgoal set when the agent entered its region)."""
    seen = []

    def low_level(obs):
        now = env.options.core.observe()
        seen.append(all(np.array_equal(obs[key], now[key]) for key in now))
        return np.zeros(len(obs["action_mask"]), dtype=np.int64)

    env = OptionsJointEnv(low_level=low_level, **SMALL)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):  # random allowed directions: most differ from the route's
        mask = obs["action_mask"].astype(bool)
        obs, *_ = env.step(np.where(mask, rng.random(mask.shape), -1.0).argmax(-1))
    assert len(seen) >= 5 and all(seen)


def test_region_progress_reward_by_hand():
    # a corridor of three 3-cell regions; agent 0 starts in the middle one, its goal in the right one
    inst = make_instance(".........", [(0, 4), (0, 8)], [(0, 7), (0, 8)])
    greedy = GreedyController(0, yield_prob=0, sidestep_prob=0, goal_yield_prob=0)
    env = OptionsParallelEnv(instance=inst, region_size=3, low_level=greedy, region_progress_reward=0.5)
    env.reset()
    rewards = []
    for direction in (3, 4, 4, 0):  # away (left), back, into the goal region, onto the goal vertex
        while True:
            _, rew, term, _, infos = env.step({"agent_0": direction, "agent_1": 0})
            if infos["agent_0"]["needs_subgoal"] or term["agent_0"]:
                break
        rewards.append(rew["agent_0"])
    assert rewards == [-0.5, 0.5, 0.5, 1.0]  # F alone on the goal vertex; agent 1 never moved
    with pytest.raises(ValueError, match="region_progress_reward must be a finite number"):
        OptionsParallelEnv(instance=inst, region_size=3, region_progress_reward=float("inf"))


def test_invalid_subgoals_raise_or_fall_back():
    inst = make_instance("......", [(0, 0), (0, 5)], [(0, 4), (0, 5)])
    env = OptionsParallelEnv(instance=inst, region_size=3, invalid_subgoal="raise")
    env.reset()
    with pytest.raises(ValueError, match="subgoal direction 3 for agent 0 in region 0 is not allowed"):
        env.step({"agent_0": 3, "agent_1": 0})
    with pytest.raises(ValueError, match="need a subgoal but got no action"):
        env.step({"agent_1": 0})
    with pytest.raises(ValueError, match="outside the action space"):
        env.step({"agent_0": 7, "agent_1": 0})
    env = OptionsParallelEnv(instance=inst, region_size=3)  # the default: the shortest-route fallback
    assert env.options.config.invalid_subgoal == "shortest_route"
    _, infos = env.reset()
    assert not infos["agent_0"]["invalid_subgoal"]  # the flag is there from the reset on
    _, _, _, _, infos = env.step({"agent_0": 3, "agent_1": 0})
    assert infos["agent_0"]["invalid_subgoal"] and not infos["agent_1"]["invalid_subgoal"]
    # the fallback (right, the only edge of region 0) ran: the option ended on entering region 1
    assert infos["agent_0"]["region"] == 1 and infos["agent_0"]["needs_subgoal"]
    for kwargs, match in [
        (dict(region_view=4), "region_view"),
        (dict(invalid_subgoal="ignore"), "invalid_subgoal"),
        (dict(low_level=3), "low_level"),
    ]:
        with pytest.raises(ValueError, match=match):
            OptionsParallelEnv(instance=inst, region_size=3, **kwargs)


def test_region_observation_against_brute_force():
    env = OptionsJointEnv(map_size=60, num_agents=40)
    obs, _ = env.reset(seed=4)
    for _ in range(5):
        obs, *_ = env.step(ShortestRoutePolicy(0)(obs))
    core = env.core
    regions, routes = core.regions, core.routes
    nr, nc = regions.grid_shape
    in_region = np.bincount(core.region, minlength=regions.num_regions)
    heading = core.sub_target != core.region
    incoming = np.bincount(core.sub_target[heading], minlength=regions.num_regions)
    for i in range(core.num_agents):
        gr, gc = divmod(int(core.region[i]), nc)
        for a in range(5):
            for b in range(5):
                r, c = gr - 2 + a, gc - 2 + b
                off = not (0 <= r < nr and 0 <= c < nc)
                assert obs["off_map"][i, a, b] == off
                if off:
                    assert obs["agents"][i, a, b] == 0 and not obs["heuristic"][i, :, a, b].any()
                    continue
                reg = r * nc + c
                assert obs["agents"][i, a, b] == in_region[reg]
                assert obs["targets"][i, a, b] == incoming[reg]
                # the agent's own part at the centre, elsewhere the region's part closest to the goal
                parts = np.unique(regions.cell_part[regions.cell_region_flat == reg])
                parts = parts[parts >= 0]
                dist = {int(p): int(routes.distance(np.array([i]), np.array([p]))[0]) for p in parts}
                part = int(core.part[i]) if (a, b) == (2, 2) else min(dist, key=lambda p: (dist[p], p))
                here = int(routes.distance(np.array([i]), np.array([part]))[0])
                # the env rule's choice: a hop closer, then crossings nearest the goal in a straight line
                goal_r, goal_c = divmod(int(core.sim.goal[i]), core.sim.width)
                cost = []
                for d in range(4):
                    out = np.flatnonzero((regions.edge_src == part) & (regions.edge_dir == d + 1))
                    best = (UNREACHABLE, 0)
                    for e in out:
                        rows, cols = np.divmod(regions.edge_cells(e), core.sim.width)
                        dr = max(rows.min() - goal_r, goal_r - rows.max(), 0)
                        dc = max(cols.min() - goal_c, goal_c - cols.max(), 0)
                        hops = int(routes.distance(np.array([i]), regions.edge_dst[e : e + 1])[0])
                        best = min(best, (hops, dr * dr + dc * dc))
                    cost.append(best)
                for d in range(4):
                    lower = here < UNREACHABLE and cost[d][0] < here and cost[d] == min(cost)
                    assert obs["heuristic"][i, d, a, b] == lower, (i, reg, d)
        mask = core.valid_directions(np.array([i]))[0]
        assert obs["action_mask"][i].tolist() == mask.astype(int).tolist()
        came = [
            core.came_from[i] >= 0 and regions.neighbor[core.region[i], d] == core.came_from[i]
            for d in range(1, 5)
        ]
        assert obs["came_from"][i].tolist() == [int(not any(came)), *map(int, came)]


def test_region_observer_keeps_unchanged_rows_exactly():
    """The options env's observer rebuilds only the rows of agents that changed region or part; every
    step (and after a reset onto another instance) it must equal a fresh observer's full build."""
    from mapf_regions_env.envs.options import options_observation
    from mapf_regions_env.observations import RegionObserver

    env = OptionsJointEnv(map_size=60, num_agents=40, region_size=6)
    policy = ShortestRoutePolicy(0)
    rebuilt = 0
    for seed in (3, 4):
        obs, _ = env.reset(seed=seed)
        for _ in range(25):
            core = env.core
            fresh = options_observation(core, RegionObserver(core.regions, 5))
            assert obs.keys() == fresh.keys()
            for key in fresh:
                np.testing.assert_array_equal(obs[key], fresh[key], err_msg=key)
            before = env.options._observer._kept["region"].copy()
            obs, _, term, trunc, _ = env.step(policy(obs))
            rebuilt += int((before != env.core.region).sum())
            if term or trunc:
                break
    assert rebuilt > 0  # some rows were rebuilt incrementally


def test_options_determinism_and_builtin_policies_finish_small_cases():
    def episode(seed, policy_cls):
        env = OptionsJointEnv(map_size=40, num_agents=8)
        obs, _ = env.reset(seed=seed)
        policy = policy_cls(seed)
        done, trace = False, []
        while not done:
            obs, _, term, trunc, info = env.step(policy(obs))
            trace.append(env.positions().copy())
            done = term or trunc
        return np.array(trace), env.metrics()

    for cls in (ShortestRoutePolicy, CongestionAwarePolicy):
        a, ma = episode(1, cls)
        b, mb = episode(1, cls)
        np.testing.assert_array_equal(a, b)
        assert ma == mb
        assert ma["success"] == 1.0 and ma["average_steps"] <= 2 * ma["average_steps_lb"]


def test_both_joint_views_report_the_mean_team_reward():
    """`rewards.team_reward` is each joint view's scalar: the mean of the per-agent rewards that the
    PettingZoo env of the same level pays (F with region-progress shaping at the options level)."""
    from mapf_regions_env import PrimitiveJointEnv
    from mapf_regions_env.rewards import team_reward

    options = dict(SMALL, region_progress_reward=0.5)
    for level, joint in (("primitive", PrimitiveJointEnv(**SMALL)), ("options", OptionsJointEnv(**options))):
        par = mapf_regions_env.parallel_env(level=level, **(options if level == "options" else SMALL))
        obs, _ = joint.reset(seed=2)
        par.reset(seed=2)
        rng = np.random.default_rng(0)
        paid = []
        for _ in range(30):
            act = np.argmax(obs["action_mask"] * rng.random((5, 5)), axis=1)
            obs, reward, term, trunc, info = joint.step(act)
            _, rewards, *_ = par.step(dict(zip(par.possible_agents, act.tolist())))
            assert reward == team_reward(info["rewards"]) == pytest.approx(np.mean(list(rewards.values())))
            paid.append(reward)
            if term or trunc:
                break
        assert np.count_nonzero(paid) >= 3, level
