"""A lone agent always reaches its goal under the hierarchy: hand-built traps and random maps."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import make_instance
from mapf_regions_env import Instance
from mapf_regions_env.config import EnvConfig
from mapf_regions_env.controllers import GreedyController, HeuristicFollower, ShortestRoutePolicy
from mapf_regions_env.envs.core import MAPFCore
from mapf_regions_env.envs.options import OptionsJointEnv
from mapf_regions_env.instances import generate_instance
from mapf_regions_env.planners import PIBTController
from mapf_regions_env.routing import shortest_route


def lone_run(inst: Instance, region, controller, agent: int = 0, **cfg):
    """Run agent `agent` of `inst` alone; returns (reached, steps, lower bound, the part-graph hop
    counts to the goal part of the parts it entered, in order)."""
    one = Instance(inst.obstacles, inst.starts[agent : agent + 1], inst.goals[agent : agent + 1])
    core = MAPFCore(EnvConfig(region_size=region, **cfg), instance=one)
    obs = core.reset(seed=agent)
    zero = np.zeros(1, dtype=np.int64)
    part = int(core.part[0])
    hops = [int(core.routes.distance(zero, core.part)[0])]
    while not (core.terminated or core.truncated):
        obs, _ = core.step(controller({**obs, "position": core.positions()}))
        if core.part[0] != part:
            part = int(core.part[0])
            hops.append(int(core.routes.distance(zero, core.part)[0]))
    return core.terminated, core.sim.t, core.metrics()["average_steps_lb"], hops


def descends(hops: list[int]) -> bool:
    """One hop closer at every part change, until next to the goal part (where the goal vertex's map,
    measured over the goal part and its neighbours, may step out and back in)."""
    first = hops.index(min(hops[0], 1))
    return all(b == a - 1 for a, b in zip(hops[:first], hops[1 : first + 1])) and max(hops[first:]) <= 1


# A pocket crossing: (2, 5)-(2, 6) of region 1 (rows 0-4, cols 5-9) open only back onto region 0, two
# cells deep. The old one-cell dead-end filter kept (2, 5) in the subgoal set: the agent stepped in,
# was led back out into region 0, and could not go straight back (19 steps instead of 15).
POCKET = """
...............
.....@@........
.......@.......
.....@@@.......
.....@.........
...............
...............
...............
...............
...............
"""
# A wall splits region 0 (rows 0-4, cols 0-4) in two; the goal sits in the lower part, reachable
# only through region 1.
SPLIT = """
..........
.....@....
@@@@@.....
..........
.....@....
"""
# A U-shaped corridor leaves region 0 (cols 0-3) into region 1 and comes back into region 0.
U_TURN = """
....@....
@@@.@.@@.
....@.@..
.@@@@.@..
......@..
"""


@pytest.mark.parametrize(
    "text, region, start, goal",
    [
        (POCKET, 5, (2, 1), (2, 12)),
        (POCKET, 5, (6, 1), (2, 6)),  # the goal inside the pocket
        (SPLIT, 5, (0, 0), (4, 0)),
        (U_TURN, (5, 4), (0, 0), (4, 0)),
    ],
)
def test_lone_agent_escapes_the_hand_built_traps(text, region, start, goal):
    inst = make_instance(text, [start], [goal])
    for controller in (HeuristicFollower(), GreedyController(seed=0), PIBTController(seed=0)):
        reached, steps, lb, hops = lone_run(inst, region, controller, max_episode_steps=200)
        assert reached and steps == lb, (controller, steps, lb, hops)  # shortest paths, here
        assert descends(hops), hops


def test_split_region_routes_through_the_neighbour():
    inst = make_instance(SPLIT, [(0, 0)], [(4, 0)])
    core = MAPFCore(EnvConfig(region_size=5), instance=inst)
    core.reset(seed=0)
    assert core.region[0] == core.routes.goal_region[0] and core.part[0] != core.routes.goal_part[0]
    assert core.valid_directions(np.array([0]))[0].tolist() == [False, False, False, False, True]
    assert core.sub_dir[0] == 4  # out to region 1: "goal" (0) is only valid in the goal's part


@pytest.mark.parametrize("size, region, density", [(20, 5, 0.3), (30, 10, 0.25), (30, 5, 0.2)])
def test_every_lone_agent_reaches_its_goal_on_random_maps(size, region, density):
    for seed in range(12):
        inst = generate_instance(size, 4, density, seed=seed)
        for agent in range(inst.num_agents):
            reached, steps, lb, hops = lone_run(inst, region, HeuristicFollower(), agent)
            assert reached and descends(hops), (seed, agent, hops)
    inst = generate_instance(size, 4, density, seed=99)
    assert lone_run(inst, region, GreedyController(seed=0), 0)[0]
    assert lone_run(inst, region, PIBTController(seed=0), 1)[0]


def test_options_route_policy_agrees_with_the_env_rule():
    env = OptionsJointEnv(map_size=40, num_agents=8)
    obs, _ = env.reset(seed=3)
    core = env.core
    away = np.flatnonzero(core.part != core.routes.goal_part)
    chosen = ShortestRoutePolicy(0)(obs)[away]
    _, hops, cost = core.routes.next_edges(away, core.part[away])
    best = cost.min(axis=1)
    rows = np.arange(away.size)
    # the policy reads the set the env rule draws from: its lowest-cost directions, one hop closer
    c = obs["heuristic"].shape[-1] // 2
    h = obs["heuristic"][away, :, c, c].astype(bool)
    assert np.array_equal(h, cost == best[:, None])
    assert (cost[rows, chosen - 1] == best).all()
    rule = shortest_route(core, away)
    assert (cost[rows, rule - 1] == best).all()
    assert (hops[rows, rule - 1] == core.routes.distance(away, core.part[away]) - 1).all()
    unique = (cost == best[:, None]).sum(axis=1) == 1
    assert unique.mean() > 0.5 and (chosen[unique] == rule[unique]).all()


def test_flat_mode_cache_is_bounded():
    cfg = EnvConfig(map_size=120, num_agents=72, region_size=120, heuristic_cache_mb=4)
    core = MAPFCore(cfg)
    core.reset(seed=0)
    cache = core.cache
    assert cache.reach == 0 and cache.interior_shape == (130, 130)  # the map plus the FoV radius
    assert cache.max_slots == 4 * 2**20 // cache.slot_bytes < 72
    # over budget the store holds exactly the maps in use, no more
    assert cache.num_used == 72 and len(cache.store) == 72
    assert cache.store.nbytes == 72 * 130 * 130 * 4


def test_route_prefers_the_crossings_nearest_the_goal_and_h_tilde_marks_it():
    # open 30x30 map, 10x10 regions: from region (2, 0) to region (0, 1) up and right both take 3 hops;
    # the up border's crossings (row 19, cols 0-9) lie nearer the goal (2, 14) than the right one's
    free = np.zeros((30, 30), dtype=bool)
    inst = Instance(free, np.array([[25, 5], [25, 25]]), np.array([[2, 14], [28, 2]]))
    env = OptionsJointEnv(instance=inst, region_size=10)
    obs, _ = env.reset(seed=0)
    core = env.core
    both = np.arange(2)
    _, hops, cost = core.routes.next_edges(both, core.part)
    assert hops[0, [0, 3]].tolist() == [2, 2] and cost[0, 0] < cost[0, 3]  # up: (19-2)^2 + (14-9)^2
    assert cost[0, 0] - 2 * core.routes.scale == 17**2 + 5**2
    for seed in range(5):  # not a random tie-break: always up, for the env rule and the options policy
        core.np_random = np.random.default_rng(seed)
        assert shortest_route(core, both)[0] == 1
        assert ShortestRoutePolicy(seed)(obs)[0] == 1
    assert obs["heuristic"][0, :, 2, 2].tolist() == [1, 0, 0, 0]
    # agent 1: goal two regions to the left in the same region row: only left is one hop closer
    assert obs["heuristic"][1, :, 2, 2].tolist() == [0, 0, 1, 0]
    assert lone_run(inst, 10, HeuristicFollower())[1] == 23 + 9  # a shortest path
