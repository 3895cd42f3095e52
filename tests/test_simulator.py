"""Collision rules pinned on hand-built cases: exact positions and counts."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import make_instance
from mapf_regions_env.simulator import Simulator

STAY, UP, DOWN, LEFT, RIGHT = range(5)


def run(text, starts, goals, actions):
    sim = Simulator(make_instance(text, starts, goals))
    ev = sim.step(np.array(actions))
    return sim, ev


def test_swap_in_corridor_is_undone_and_counted_once():
    sim, ev = run("....", [(0, 1), (0, 2)], [(0, 3), (0, 0)], [RIGHT, LEFT])
    assert sim.positions().tolist() == [[0, 1], [0, 2]]
    assert ev.collisions_agents == 1 and ev.collisions_obstacles == 0
    assert ev.hit_agent.tolist() == [True, True]
    assert not ev.moved.any()


def test_two_agents_into_one_cell_both_undone():
    sim, ev = run("...\n...\n...", [(1, 0), (1, 2)], [(0, 0), (0, 2)], [RIGHT, LEFT])
    assert sim.positions().tolist() == [[1, 0], [1, 2]]
    assert ev.collisions_agents == 1


def test_three_agents_into_one_cell_count_three_pairs():
    sim, ev = run("...\n...\n...", [(0, 1), (1, 0), (1, 2)], [(2, 0), (2, 1), (2, 2)], [DOWN, RIGHT, LEFT])
    assert sim.positions().tolist() == [[0, 1], [1, 0], [1, 2]]
    assert ev.collisions_agents == 3
    assert sim.collisions_agents == 3


def test_mover_into_a_staying_agent_is_undone():
    sim, ev = run("...", [(0, 0), (0, 1)], [(0, 2), (0, 1)], [RIGHT, STAY])
    assert sim.positions().tolist() == [[0, 0], [0, 1]]
    assert ev.collisions_agents == 1
    assert ev.hit_agent.tolist() == [True, False]  # the staying agent's move was not undone


def test_cascade_chain_undoes_every_follower():
    # a -> b -> c -> d(staying): c bumps d, then b bumps the returned c, then a bumps b.
    starts, goals = [(0, 0), (0, 1), (0, 2), (0, 3)], [(0, 4), (0, 2), (0, 1), (0, 0)]
    sim, ev = run(".....", starts, goals, [RIGHT, RIGHT, RIGHT, STAY])
    assert sim.positions().tolist() == [[0, 0], [0, 1], [0, 2], [0, 3]]
    assert ev.collisions_agents == 3
    assert ev.hit_agent.tolist() == [True, True, True, False]


def test_cascade_from_a_wall_counts_one_co_and_the_follower_ca():
    sim, ev = run("..@", [(0, 0), (0, 1)], [(0, 1), (0, 0)], [RIGHT, RIGHT])
    assert sim.positions().tolist() == [[0, 0], [0, 1]]
    assert ev.collisions_obstacles == 1 and ev.collisions_agents == 1
    assert ev.hit_obstacle.tolist() == [False, True]
    assert ev.hit_agent.tolist() == [True, False]


def test_following_into_a_vacated_cell_is_allowed():
    sim, ev = run("....", [(0, 0), (0, 1)], [(0, 3), (0, 2)], [RIGHT, RIGHT])
    assert sim.positions().tolist() == [[0, 1], [0, 2]]
    assert ev.collisions_agents == 0 and ev.moved.all()


def test_rotation_of_four_is_allowed():
    sim, ev = run(
        "..\n..", [(0, 0), (0, 1), (1, 1), (1, 0)], [(1, 1), (1, 0), (0, 0), (0, 1)], [RIGHT, DOWN, LEFT, UP]
    )
    assert sim.positions().tolist() == [[0, 1], [1, 1], [1, 0], [0, 0]]
    assert ev.collisions_agents == 0


def test_moves_into_walls_and_off_the_map_count_co():
    sim, ev = run(".@\n..", [(0, 0), (1, 1)], [(1, 0), (0, 0)], [RIGHT, DOWN])
    assert sim.positions().tolist() == [[0, 0], [1, 1]]
    assert ev.collisions_obstacles == 2 and ev.collisions_agents == 0
    sim2, ev2 = run("..", [(0, 0)], [(0, 1)], [UP])
    assert ev2.collisions_obstacles == 1 and sim2.positions().tolist() == [[0, 0]]


def test_swap_plus_a_third_agent_cascade():
    # i: (0,1)->(0,2), j: (0,2)->(0,1) swap; k: (1,1)->(0,1) then collides with the returned i.
    sim, ev = run("...\n...", [(0, 1), (0, 2), (1, 1)], [(0, 0), (1, 2), (1, 0)], [RIGHT, LEFT, UP])
    assert sim.positions().tolist() == [[0, 1], [0, 2], [1, 1]]
    assert ev.collisions_agents == 2  # the swap pair, then (i, k)


def test_positions_stay_unique_under_random_actions():
    rng = np.random.default_rng(0)
    from mapf_regions_env.instances import generate_instance

    inst = generate_instance(12, num_agents=40, obstacle_density=0.2, seed=1)
    sim = Simulator(inst)
    for _ in range(300):
        before = sim.positions()
        ev = sim.step(rng.integers(0, 5, inst.num_agents))
        pos = sim.positions()
        flat = pos[:, 0] * 12 + pos[:, 1]
        assert np.unique(flat).size == inst.num_agents
        assert not inst.obstacles[pos[:, 0], pos[:, 1]].any()
        assert (np.abs(pos - before).sum(axis=1) <= 1).all()
        # no swaps survive
        moved = np.flatnonzero(ev.moved)
        for i in moved:
            j = np.flatnonzero((pos == before[i]).all(axis=1))
            if j.size:
                assert not (before[j[0]] == pos[i]).all()
        assert (sim.occ[flat] == np.arange(inst.num_agents)).all()
        assert (sim.occ >= 0).sum() == inst.num_agents


def test_arrival_times_and_metrics():
    # agent 0 reaches its goal at step 2 and stays; agent 1 steps onto its goal, leaves, returns at 3.
    sim = Simulator(make_instance(".....\n.....", [(0, 0), (1, 0)], [(0, 2), (1, 1)]))
    for a in ([RIGHT, RIGHT], [RIGHT, RIGHT], [STAY, LEFT]):
        sim.step(np.array(a))
    assert sim.arrival_times().tolist() == [2, 3]
    m = sim.metrics()
    assert m["success"] == 1.0
    assert m["average_steps"] == 2.5 and m["makespan"] == 3.0
    assert m["average_steps_lb"] == 1.5 and m["makespan_lb"] == 2.0
    assert m["average_steps_ratio"] == pytest.approx(2.5 / 1.5)
    assert m["average_moves"] == 2.5  # agent 0: right, right; agent 1: right, right, left
    sim.step(np.array([RIGHT, STAY]))  # agent 0 leaves its goal: it counts the elapsed steps
    m = sim.metrics()
    assert m["success"] == 0.0 and sim.arrival_times().tolist() == [4, 3]
    assert m["makespan"] == 4.0 and m["steps"] == 4.0


def test_ratios_are_nan_when_every_agent_starts_on_its_goal():
    sim = Simulator(make_instance("..", [(0, 0)], [(0, 0)]))
    m = sim.metrics()
    assert m["success"] == 1.0 and m["average_steps"] == 0.0
    assert np.isnan(m["average_steps_ratio"]) and np.isnan(m["makespan_ratio"])
