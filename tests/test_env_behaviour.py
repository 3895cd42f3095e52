"""Observations against brute force, subgoal bookkeeping, rewards, meta controllers, bad input."""

from __future__ import annotations

import numpy as np
import pytest

import mapf_regions_env
from conftest import make_instance, plain_bfs, plain_channels
from mapf_regions_env import PrimitiveJointEnv

STAY, UP, DOWN, LEFT, RIGHT = range(5)


def brute_part(inst, regions, cell):
    """The cells reachable from `cell` without leaving its region (its part), by flood fill."""
    h, w = inst.shape
    region = regions.cell_region[cell]
    seen, todo = {tuple(cell)}, [tuple(cell)]
    while todo:
        r, c = todo.pop()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if (
                0 <= nr < h
                and 0 <= nc < w
                and (nr, nc) not in seen
                and not inst.obstacles[nr, nc]
                and regions.cell_region[nr, nc] == region
            ):
                seen.add((nr, nc))
                todo.append((nr, nc))
    return seen


def brute_domain(inst, regions, agent_cell, next_cell, goal, to_goal, goal_approach):
    """Independent subgoal domain and goal set: the goal vertex inside its part (and the parts next to
    it with goal_approach), or the agent's part plus the cells of the next part it steps onto."""
    h, w = inst.shape
    steps = ((-1, 0), (1, 0), (0, -1), (0, 1))
    if to_goal:
        home = brute_part(inst, regions, tuple(goal))
        domain = set(home)
        if goal_approach:
            for r, c in home:
                for dr, dc in steps:
                    nr, nc = r + dr, c + dc
                    if 0 <= nr < h and 0 <= nc < w and not inst.obstacles[nr, nc] and (nr, nc) not in home:
                        domain |= brute_part(inst, regions, (nr, nc))
        return domain, [tuple(goal)]
    mine, theirs = brute_part(inst, regions, agent_cell), brute_part(inst, regions, next_cell)
    cells = [(r, c) for r, c in theirs if any((r + dr, c + dc) in mine for dr, dc in steps)]
    return mine | set(cells), cells


@pytest.mark.parametrize(
    "fov, region, goal_approach, fence",
    [
        (11, 10, True, True),
        (5, 4, True, True),
        (7, (3, 8), True, True),
        (11, 10, False, True),
        (5, 4, False, True),
        (5, 4, True, False),
        (7, (3, 8), False, False),
    ],
)
def test_observations_match_brute_force_along_an_episode(fov, region, goal_approach, fence):
    env = mapf_regions_env.parallel_env(
        map_size=(24, 30),
        num_agents=10,
        fov=fov,
        region_size=region,
        goal_approach=goal_approach,
        leave_part_farther=fence,
    )
    obs, infos = env.reset(seed=11)
    core = env.core
    inst = env.instance
    rng = np.random.default_rng(1)
    h, w = inst.shape
    rad = fov // 2
    for _ in range(25):
        pos = env.positions()
        occupied = {tuple(p) for p in pos.tolist()}
        for i, name in enumerate(env.possible_agents):
            o, info = obs[name], infos[name]
            r, c = pos[i]
            exp_obst = np.ones((fov, fov), np.uint8)
            exp_agents = np.zeros((fov, fov), np.uint8)
            for a in range(fov):
                for b in range(fov):
                    rr, cc = r - rad + a, c - rad + b
                    if 0 <= rr < h and 0 <= cc < w:
                        exp_obst[a, b] = inst.obstacles[rr, cc]
                        exp_agents[a, b] = (rr, cc) in occupied and (rr, cc) != (r, c)
            np.testing.assert_array_equal(o["obstacles"], exp_obst)
            np.testing.assert_array_equal(o["agents"], exp_agents)
            assert info["region"] == core.regions.cell_region[r, c]
            goal_part = core.regions.cell_part[inst.goals[i, 0] * w + inst.goals[i, 1]]
            next_part = core.sub_part[i]
            to_goal = info["subgoal_direction"] == 0 or (goal_approach and next_part == goal_part)
            next_cell = divmod(int(np.flatnonzero(core.regions.cell_part == next_part)[0]), w)
            domain, cells = brute_domain(
                inst, core.regions, (r, c), next_cell, inst.goals[i], to_goal, goal_approach
            )
            assert cells, "every subgoal has a non-empty goal set"
            blocked = np.ones_like(inst.obstacles)
            for cell in domain:
                blocked[cell] = False
            dist = plain_bfs(blocked, cells)
            # the fence: free cells just outside the domain point at it, but not at a border crossed
            sources = ~blocked
            if not to_goal:
                for cell in cells:
                    sources[cell] = False
            walls = (~inst.obstacles, sources) if fence else None
            np.testing.assert_array_equal(o["heuristic"], plain_channels(dist, (r, c), fov, walls))
            mask = [1] + [
                int(0 <= r + dr < h and 0 <= c + dc < w and not inst.obstacles[r + dr, c + dc])
                for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
            ]
            assert o["action_mask"].tolist() == mask
            assert env.observation_space(name).contains(o)
        obs, _, _, _, infos = env.step({a: int(rng.integers(5)) for a in env.agents})


def test_the_fence_changes_only_cells_outside_the_domains():
    """`leave_part_farther` adds channels only on cells outside a map's domain: a flat map (one
    region, every domain a whole component) sees the same observations either way, and under regions
    the greedy controller (it reads the channels of its own cell, always inside its domain) and the
    shortest-route upper level play the same episode, step for step, with the fence on or off."""
    from mapf_regions_env.controllers import GreedyController, ShortestRoutePolicy
    from mapf_regions_env.envs.options import OptionsJointEnv

    inst = mapf_regions_env.generate_instance(24, 12, seed=4)
    flat = [PrimitiveJointEnv(instance=inst, region_size=24, leave_part_farther=f) for f in (False, True)]
    obs = [env.reset(seed=1)[0] for env in flat]
    rng = np.random.default_rng(0)
    for _ in range(30):
        for key in obs[0]:
            np.testing.assert_array_equal(obs[0][key], obs[1][key])
        actions = rng.integers(0, 5, inst.num_agents)
        obs = [env.step(actions)[0] for env in flat]

    inst = mapf_regions_env.generate_instance(40, 8, seed=5)
    played = []
    for fence in (False, True):
        env = OptionsJointEnv(instance=inst, low_level=GreedyController(3), leave_part_farther=fence)
        meta = ShortestRoutePolicy(3)
        obs, info = env.reset(seed=3)
        positions, done = [env.core.positions()], False
        while not done:
            obs, _, terminated, truncated, info = env.step(meta(obs))
            positions.append(env.core.positions())
            done = terminated or truncated
        played.append((np.stack(positions), env.metrics()))
    np.testing.assert_array_equal(played[0][0], played[1][0])
    assert played[0][1] == played[1][1] and played[1][1]["success"] == 1.0


def test_one_region_map_heads_straight_for_the_goals():
    env = mapf_regions_env.parallel_env(map_size=(12, 15), num_agents=4, region_size=(12, 15), fov=5)
    obs, infos = env.reset(seed=0)
    inst = env.instance
    assert env.core.regions.num_regions == 1
    for _ in range(10):
        for i, name in enumerate(env.possible_agents):
            assert infos[name]["subgoal_direction"] == 0
            dist = plain_bfs(inst.obstacles, [tuple(inst.goals[i])])
            np.testing.assert_array_equal(obs[name]["heuristic"], plain_channels(dist, env.positions()[i], 5))
        obs, _, _, _, infos = env.step({a: 1 for a in env.agents})


def test_subgoals_follow_the_shortest_region_route():
    env = mapf_regions_env.parallel_env(map_size=40, num_agents=8)
    obs, infos = env.reset(seed=2)
    core = env.core
    for i, name in enumerate(env.possible_agents):
        info = infos[name]
        if core.part[i] == core.routes.goal_part[i]:
            assert info["subgoal_direction"] == 0 and info["subgoal_region"] == core.routes.goal_region[i]
        else:
            here = core.routes.distance(np.array([i]), core.part[i : i + 1])[0]
            there = core.routes.distance(np.array([i]), core.sub_part[i : i + 1])[0]
            assert there == here - 1
            assert core.regions.part_region[core.sub_part[i]] == info["subgoal_region"]
            assert core.regions.neighbor[info["region"], info["subgoal_direction"]] == info["subgoal_region"]


# A 1 x 6 corridor cut into two regions of 3 cells: [0, 1, 2] [3, 4, 5].
CORRIDOR = "......"


def corridor_env(**kwargs):
    inst = make_instance(CORRIDOR, [(0, 1), (0, 5)], [(0, 4), (0, 5)])
    return mapf_regions_env.parallel_env(instance=inst, region_size=3, **kwargs)


def test_team_reward_step_penalty_subgoal_and_goal_bonus():
    env = corridor_env()
    _, infos = env.reset()
    assert infos["agent_0"]["subgoal_direction"] == RIGHT and infos["agent_1"]["subgoal_direction"] == 0
    _, rew, *_ = env.step({"agent_0": RIGHT})  # (0,2): only agent 0 off its goal
    assert rew == {"agent_0": pytest.approx(-0.0125), "agent_1": pytest.approx(-0.0125)}
    _, rew, _, _, infos = env.step({"agent_0": RIGHT})  # (0,3): enters its target region
    assert rew["agent_0"] == pytest.approx((5 - 0.025) / 2)
    assert infos["agent_0"]["region"] == 1 and infos["agent_0"]["subgoal_direction"] == 0
    _, rew, term, *_ = env.step({"agent_0": RIGHT})  # (0,4): its goal vertex
    assert rew["agent_0"] == pytest.approx(2.5) and all(term.values())


def test_team_collision_penalty_and_individual_mode():
    env = corridor_env()
    env.reset()
    env.step({"agent_0": RIGHT})
    env.step({"agent_0": RIGHT})  # agent 0 at (0,3), agent 1 at (0,5)
    _, rew, _, _, infos = env.step({"agent_0": RIGHT, "agent_1": LEFT})  # both into (0,4)
    assert rew == {"agent_0": -5.0, "agent_1": -5.0}
    assert infos["agent_0"]["collided"] and infos["agent_1"]["collided"]
    env = corridor_env(reward_mode="individual")
    env.reset()
    _, rew, _, _, infos = env.step({"agent_0": RIGHT, "agent_1": RIGHT})  # agent 1 walks off the map
    assert rew["agent_1"] == -5.0 and rew["agent_0"] == pytest.approx(-0.025)
    assert infos["agent_1"]["collided"] and not infos["agent_0"]["collided"]


@pytest.mark.parametrize("once, expected", [(True, [5, 0]), (False, [5, 5])])
def test_subgoal_reward_once_per_target(once, expected):
    env = corridor_env(reward_mode="individual", subgoal_reward_once=once)
    env.reset()
    bonuses = []
    for action in (RIGHT, RIGHT, LEFT, RIGHT):  # enter region 1, step back, enter again
        _, rew, *_ = env.step({"agent_0": action})
        if action == RIGHT and env.positions()[0, 1] == 3:
            bonuses.append(round(rew["agent_0"] + 0.025))
    assert bonuses == expected


def test_progress_reward_by_hand_in_the_corridor():
    env = corridor_env(reward_mode="individual", progress_reward=0.5)
    env.reset()
    _, rew, *_ = env.step({"agent_0": RIGHT})  # (0,1) -> (0,2): one step closer to region 1
    assert rew["agent_0"] == pytest.approx(-0.025 + 0.5) and rew["agent_1"] == 0.0
    _, rew, *_ = env.step({"agent_0": LEFT, "agent_1": LEFT})  # both step away; agent 1 leaves its goal
    assert rew["agent_0"] == pytest.approx(-0.025 - 0.5) and rew["agent_1"] == pytest.approx(-0.025 - 0.5)
    _, rew, *_ = env.step({})  # staying earns nothing either way
    assert rew == {"agent_0": pytest.approx(-0.025), "agent_1": pytest.approx(-0.025)}
    team = corridor_env(progress_reward=0.5)
    team.reset()
    _, rew, *_ = team.step({"agent_0": RIGHT})
    assert rew["agent_1"] == pytest.approx((-0.025 + 0.5) / 2)  # added before the team mean


def test_progress_reward_follows_the_observed_heuristic_along_an_episode():
    """The shaping term read from the cache equals +-c from the agent's own observed channels (0 when
    it did not move), step by step, with agents colliding and crossing regions."""
    kwargs = dict(map_size=20, num_agents=12, region_size=5, reward_mode="individual")
    plain, shaped = (mapf_regions_env.parallel_env(**kwargs, progress_reward=c) for c in (0.0, 0.25))
    obs, _ = plain.reset(seed=4)
    shaped.reset(seed=4)
    rng = np.random.default_rng(0)
    r = plain.config.fov // 2
    checked = 0
    for _ in range(60):
        actions = {a: int(rng.integers(5)) for a in plain.agents}
        before = plain.positions()
        nxt, rew0, *_ = plain.step(actions)
        _, rew1, *_ = shaped.step(actions)
        moved = (plain.positions() != before).any(axis=1)
        for i, agent in enumerate(plain.possible_agents):
            a = actions[agent]
            expected = 0.0 if not moved[i] else (0.25 if obs[agent]["heuristic"][a - 1, r, r] else -0.25)
            collided = plain.core.last_events.collided[i]
            if not collided:
                assert rew1[agent] - rew0[agent] == pytest.approx(expected), (agent, a)
                checked += moved[i]
        obs = nxt
        if not plain.agents:
            break
    assert checked > 100


def test_pluggable_meta_controller_is_called_and_checked():
    calls = []

    def always_first_valid(core, agents):
        calls.append(agents.copy())
        return np.argmax(core.valid_directions(agents)[:, 1:], axis=1) + 1

    env = mapf_regions_env.parallel_env(map_size=40, num_agents=8, meta_controller=always_first_valid)
    env.reset(seed=0)
    assert calls and all(np.isin(a, np.arange(8)).all() for a in calls)

    def bad(core, agents):
        return np.zeros(agents.size, dtype=int)  # "goal" outside the goal region

    env = mapf_regions_env.parallel_env(map_size=40, num_agents=8, meta_controller=bad)
    with pytest.raises(ValueError, match="subgoal direction 0 for agent"):
        env.reset(seed=0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fov=10), "fov must be odd"),
        (dict(fov=0), "fov must be an int >= 1"),
        (dict(fov=-3), "fov must be an int >= 1"),
        (dict(region_size=0), "region_size must be at least 1"),
        (dict(region_size=(3, 0)), "region_size"),
        (dict(obstacle_density=1.0), "obstacle_density"),
        (dict(map_size=10, num_agents=81), "num_agents = 81 exceeds the 80 free cells"),
        (dict(max_episode_steps=0), "max_episode_steps"),
        (dict(reward_mode="selfish"), "reward_mode"),
        (dict(progress_reward=float("nan")), "progress_reward must be a finite number, got nan"),
        (dict(step_penalty="-0.1"), "step_penalty must be a finite number"),
        (dict(region="10"), r"unknown option\(s\) \['region'\]"),
        (dict(level="macro"), "level must be one of"),
        (dict(render_mode="video"), "render_mode"),
        (dict(instance="map.txt"), "instance must be an Instance"),
        (dict(meta_controller="shortest"), "meta_controller must be a callable"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        mapf_regions_env.parallel_env(**kwargs)


def test_instance_mismatch_is_an_error():
    inst = mapf_regions_env.generate_instance(20, 4, seed=0)
    with pytest.raises(ValueError, match="num_agents 5 does not match"):
        mapf_regions_env.parallel_env(instance=inst, num_agents=5)
    with pytest.raises(ValueError, match="map_size 30 does not match"):
        mapf_regions_env.parallel_env(instance=inst, map_size=30)


@pytest.mark.parametrize(
    "actions, match",
    [
        ({"agent_0": 5}, r"action 5 for agent_0 is outside the action space \[0, 5\)"),
        ({"agent_1": -1}, "outside the action space"),
        ({"agent_0": 1.5}, "actions must be integers"),
        ({"agent_9": 0}, "unknown agent 'agent_9'"),
    ],
)
def test_bad_actions_parallel(actions, match):
    env = mapf_regions_env.parallel_env(map_size=20, num_agents=4)
    env.reset(seed=0)
    before = env.positions().copy()
    with pytest.raises(ValueError, match=match):
        env.step(actions)
    np.testing.assert_array_equal(env.positions(), before)  # nothing happened
    assert env.core.sim.t == 0


@pytest.mark.parametrize(
    "action, match",
    [
        (np.array([0, 1, 2]), r"shape \(4,\)"),
        (np.array([0, 1, 2, 7]), "action 7 for agent 3"),
        (np.array([0.0, 1, 2, 3]), "integers"),
    ],
)
def test_bad_actions_joint(action, match):
    env = PrimitiveJointEnv(map_size=20, num_agents=4)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert env.core.sim.t == 0
