"""Instance generation (Table I recipe) and validation."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import grid, plain_bfs
from mapf_regions_env.instances import TABLE_I, Instance, generate_instance, plant_dead_end_swaps


@pytest.mark.parametrize("shape, agents", [((40, 40), 8), ((31, 57), 20), ((80, 80), 32)])
def test_generated_instance_follows_the_recipe(shape, agents):
    inst = generate_instance(shape, num_agents=agents, obstacle_density=0.2, seed=7)
    h, w = shape
    assert inst.obstacles.shape == shape
    assert inst.obstacles.sum() == round(0.2 * h * w)
    assert inst.starts.shape == inst.goals.shape == (agents, 2)
    for cells in (inst.starts, inst.goals):
        assert len({tuple(c) for c in cells.tolist()}) == agents
        assert not inst.obstacles[cells[:, 0], cells[:, 1]].any()
    for s, g in zip(inst.starts.tolist(), inst.goals.tolist()):
        assert np.isfinite(plain_bfs(inst.obstacles, [tuple(g)])[tuple(s)])


def test_table_i_obstacle_counts():
    for side, (agents, obstacles, _) in TABLE_I.items():
        if side <= 160:
            assert generate_instance(side, agents, 0.2, seed=0).obstacles.sum() == obstacles


def test_seeded_and_reproducible():
    a, b = generate_instance(40, 8, seed=3), generate_instance(40, 8, seed=3)
    assert a == b
    assert a != generate_instance(40, 8, seed=4)
    assert generate_instance(40, seed=0).num_agents == 8  # robot density 0.005


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(map_size=0), "map_size"),
        (dict(map_size=(10, -1)), "map_size"),
        (dict(obstacle_density=1.0), "obstacle_density"),
        (dict(obstacle_density=-0.1), "obstacle_density"),
        (dict(map_size=4, num_agents=14, obstacle_density=0.2), "num_agents = 14 exceeds the 13 free cells"),
        (dict(num_agents=0), "num_agents"),
    ],
)
def test_generate_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        generate_instance(**kwargs)


MAP = grid(
    """
    ..@.
    ..@.
    ..@.
    """
)


@pytest.mark.parametrize(
    "starts, goals, match",
    [
        ([(0, 2)], [(0, 0)], r"starts\[0\] = \(0, 2\) is on an obstacle"),
        ([(0, 0)], [(3, 0)], r"goals\[0\] = \(3, 0\) is off the 3x4 map"),
        ([(0, -1)], [(0, 0)], r"starts\[0\] = \(0, -1\) is off"),
        ([(0, 0), (0, 0)], [(1, 0), (1, 1)], "duplicate starts: agents \\[0, 1\\]"),
        ([(0, 0), (0, 1)], [(1, 1), (1, 1)], "duplicate goals"),
        ([(0, 0)], [(0, 3)], r"goals\[0\] = \(0, 3\) is unreachable from starts\[0\] = \(0, 0\)"),
        ([(0, 0)], [(1, 1), (2, 1)], "same length"),
        (np.zeros((1, 3)), [(0, 0)], r"starts must have shape \(M, 2\)"),
    ],
)
def test_instance_validation(starts, goals, match):
    with pytest.raises(ValueError, match=match):
        Instance(MAP, np.array(starts), np.array(goals))


def test_instance_is_read_only():
    inst = Instance(MAP, np.array([(0, 0)]), np.array([(2, 1)]))
    with pytest.raises(ValueError):
        inst.starts[0, 0] = 1
    with pytest.raises(ValueError):
        inst.obstacles[0, 0] = True


DEAD_END_MAP = """
@@@@@@@
@.@@@@@
@.@@@@@
@.....@
@@@.@.@
@@@...@
@@@@@@@
"""  # one dead-end corridor, (1,1) (2,1) (3,1) (3,2), opening on the junction (3,3) of a loop
CORRIDOR = {(2, 1), (3, 1), (3, 2), (3, 3)}


def test_plant_dead_end_swaps_on_a_known_corridor():
    """A starts at the closed end, B's goal is the closed end, and both A's goal and B's start lie
    further out in the corridor (up to the junction); a kept agent on those cells moves off them."""
    base = Instance(grid(DEAD_END_MAP), starts=[(1, 1), (5, 3), (5, 5)], goals=[(2, 1), (3, 5), (4, 3)])
    seen = set()
    for seed in range(20):
        out = plant_dead_end_swaps(base, 1, seed=seed)
        a, b = 1, 2
        assert out.num_agents == 3 and out.name.endswith("+1swaps")
        assert tuple(out.starts[a]) == (1, 1) and tuple(out.goals[b]) == (1, 1)
        assert tuple(out.goals[a]) in CORRIDOR and tuple(out.starts[b]) in CORRIDOR
        assert tuple(out.starts[0]) not in CORRIDOR | {(1, 1)}
        assert tuple(out.goals[0]) not in CORRIDOR | {(1, 1)}
        seen.add((tuple(out.goals[a]), tuple(out.starts[b])))
    assert len(seen) > 3  # the corridor positions are drawn


def test_plant_dead_end_swaps_on_random_maps_keeps_a_valid_instance():
    for seed in range(30):
        base = generate_instance(40, 16, seed=seed)
        out = plant_dead_end_swaps(base, 2, seed=seed)  # Instance() re-checks uniqueness and reachability
        assert out.num_agents == 16 and np.array_equal(out.obstacles, base.obstacles)
        np.testing.assert_array_equal(out.starts[-4::2], out.goals[-3::2])  # A starts where B ends
        assert plant_dead_end_swaps(base, 0) is base


@pytest.mark.parametrize(
    "pairs, match",
    [
        (-1, "pairs must be an int >= 0"),
        (2, "pairs = 2 needs 4 agents, the instance has 3"),
        (1.5, "pairs must"),
    ],
)
def test_plant_dead_end_swaps_errors(pairs, match):
    base = Instance(grid(DEAD_END_MAP), starts=[(1, 1), (5, 3), (5, 5)], goals=[(2, 1), (3, 5), (4, 3)])
    with pytest.raises(ValueError, match=match):
        plant_dead_end_swaps(base, pairs)


def test_plant_dead_end_swaps_without_enough_corridors():
    starts, goals = [(1, 1), (5, 3), (5, 5), (3, 4)], [(2, 1), (3, 5), (4, 3), (5, 4)]
    base = Instance(grid(DEAD_END_MAP), starts=starts, goals=goals)
    with pytest.raises(ValueError, match="the map has 1 disjoint dead-end corridors, pairs = 2"):
        plant_dead_end_swaps(base, 2)
