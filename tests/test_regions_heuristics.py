"""Regions and heuristic maps, checked against an independent plain-Python BFS."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import grid, plain_bfs, plain_channels
from mapf_regions_env.heuristics import HeuristicCache
from mapf_regions_env.instances import connected_components, generate_instance
from mapf_regions_env.regions import UNREACHABLE, RegionRoutes, Regions

DETOUR_MAP = """
......
@@@...
...@..
......
......
......
"""


def test_partition_with_uneven_last_row_and_column():
    obstacles = np.zeros((7, 10), dtype=bool)
    reg = Regions(obstacles, (3, 4), connected_components(obstacles))
    assert reg.grid_shape == (3, 3) and reg.num_regions == 9
    assert reg.extent.tolist() == [[3, 4], [3, 4], [3, 2], [3, 4], [3, 4], [3, 2], [1, 4], [1, 4], [1, 2]]
    assert reg.cell_region[6, 9] == 8 and reg.cell_region[2, 3] == 0 and reg.cell_region[3, 4] == 4
    assert reg.neighbor[4].tolist() == [4, 1, 7, 3, 5]
    assert reg.neighbor[0].tolist() == [0, -1, 3, -1, 1]


def test_edges_only_where_an_agent_can_cross():
    obstacles = grid(DETOUR_MAP)
    reg = Regions(obstacles, 3, connected_components(obstacles))
    # region 0 -> 1 (right): only row 0 crosses, onto cell (0, 3)
    assert reg.edges[0, 4] and reg.edges[1, 3]
    assert reg.crossing_cells(0, 4).tolist() == [3]
    assert sorted(reg.crossing_cells(1, 3).tolist()) == [2]
    # a border blocked on one side has no edge in either direction
    blocked = np.zeros((4, 4), dtype=bool)
    blocked[1, :] = True  # bottom row of the top regions
    reg2 = Regions(blocked, 2, connected_components(blocked))
    assert not reg2.edges[0, 2] and not reg2.edges[2, 1]
    assert reg2.edges[0, 4] and reg2.edges[2, 4]


def test_region_routes_use_only_the_goal_component():
    # Two components: the left column pocket and the rest; routes never mix them.
    obstacles = grid(
        """
        .@....
        .@....
        .@....
        .@....
        """
    )
    comps = connected_components(obstacles)
    reg = Regions(obstacles, 2, comps)
    goals = np.array([3 * 6 + 0, 3 * 6 + 5])  # (3,0) pocket, (3,5) main
    routes = RegionRoutes(reg, goals)
    pocket = reg.cell_part[0]
    assert reg.part_edges[pocket].tolist() == [False, False, True, False, False]  # only down
    assert routes.distance(np.array([0]), np.array([pocket])).tolist() == [1]
    # regions: 0 1 2 / 3 4 5; the main goal (3, 5) is in region 5
    assert routes.region_distance(np.array([1, 1, 1]), np.array([1, 2, 5])).tolist() == [2, 1, 0]
    assert routes.region_distance(np.array([1]), np.array([3])).tolist() == [UNREACHABLE]  # pocket only
    assert routes.distance(np.array([1]), np.array([pocket])).tolist() == [UNREACHABLE]


def test_region_routes_reuse_rows_and_answer_as_fresh_routes_after_goal_changes():
    # lifelong goal changes: rows of goal parts no agent heads for are reused, the answers stay those
    # of routes built for the new goals, and the store stays bounded
    inst = generate_instance(24, 3, 0.2, seed=3)
    reg = Regions(inst.obstacles, 4, inst.components)
    width = inst.shape[1]
    routes = RegionRoutes(reg, inst.goals[:, 0] * width + inst.goals[:, 1])
    rng = np.random.default_rng(0)
    free = np.flatnonzero(inst.components.ravel() == inst.components.ravel()[routes.goal_cell[0]])
    agents, parts = np.arange(3), np.arange(reg.num_parts)
    for _ in range(40):
        who = rng.choice(3, size=rng.integers(1, 4), replace=False)
        routes.set_goals(who, rng.choice(free, size=who.size, replace=False))
        fresh = RegionRoutes(reg, routes.goal_cell)
        # live rows <= 3 after reuse, up to 3 new ones: the store grows to at most twice that
        assert routes.num_rows <= routes._dist_ext.shape[0] <= min(12, reg.num_parts)
        np.testing.assert_array_equal(
            routes.distance(agents[:, None], parts), fresh.distance(agents[:, None], parts)
        )
        regions = np.arange(reg.num_regions)
        for method in ("region_distance", "representative"):
            np.testing.assert_array_equal(
                getattr(routes, method)(agents[:, None], regions),
                getattr(fresh, method)(agents[:, None], regions),
            )
        grid_parts = np.broadcast_to(parts, (3, parts.size))  # next_edges: parts per agent
        for got, want in zip(
            routes.next_edges(agents[:, None], grid_parts), fresh.next_edges(agents[:, None], grid_parts)
        ):
            np.testing.assert_array_equal(got, want)
    assert reg.num_parts > 12  # so the bound above means that rows were reused


def test_a_wall_splits_a_region_into_parts_and_maps_stay_inside_the_part():
    obstacles = grid(DETOUR_MAP)
    comps = connected_components(obstacles)
    reg = Regions(obstacles, 3, comps)
    top, bottom = reg.cell_part[0], reg.cell_part[2 * 6]
    assert top != bottom and reg.part_region[[top, bottom]].tolist() == [0, 0]
    assert reg.edges[0, 4] and reg.part_edges[top, 4] and not reg.part_edges[bottom, 4]
    assert reg.part_edges[bottom].tolist() == [False, False, True, False, False]
    assert reg.crossing_cells(0, 4).tolist() == [3]
    cache = HeuristicCache(obstacles, comps, reg, fov=3)
    (edge,) = np.flatnonzero((reg.edge_src == top) & (reg.edge_dir == 4))
    assert reg.edge_cells(edge).tolist() == [3]
    slot = cache.slots(np.array([edge]))[0]
    view = cache.window_view(3)
    dist = plain_bfs(obstacles | ~cache.domain(edge), [(0, 3)])
    assert dist[0, 0] == 3 and np.isinf(dist[2, 2])  # measured inside the top part only
    for r, c in [(0, 0), (0, 1), (0, 2), (2, 2)]:
        assert np.array_equal(view[slot, r, c], plain_channels(dist, (r, c), 3)), (r, c)


@pytest.mark.parametrize(
    "shape, density, region, fov, reach",
    [
        ((40, 40), 0.2, 10, 11, True),
        ((33, 47), 0.3, (6, 9), 7, False),
        ((25, 25), 0.35, 5, 9, True),
        ((30, 20), 0.1, 7, 5, True),
        ((30, 30), 0.2, 30, 7, False),  # one region: scipy's BFS over the whole map
        ((41, 26), 0.35, (41, 26), 5, False),  # flat, odd sides, several components
        ((12, 80), 0.2, (6, 70), 5, True),  # regions wider than a word: scipy's BFS per domain
    ],
)
@pytest.mark.parametrize("fence", [False, True])
def test_every_subgoal_matches_plain_bfs(shape, density, region, fov, reach, fence):
    inst = generate_instance(shape, num_agents=5, obstacle_density=density, seed=sum(shape))
    reg = Regions(inst.obstacles, region, inst.components)
    reach = max(reg.region_shape) if reach else 0
    cache = HeuristicCache(inst.obstacles, inst.components, reg, fov=fov, reach=reach, fence=fence)
    free = np.flatnonzero(~inst.obstacles.ravel())
    keys = np.concatenate([np.arange(reg.num_edges), cache.goal_key(free[::37])])
    slots = cache.slots(keys)
    view = cache.window_view(fov)
    rng = np.random.default_rng(0)
    h, w = shape
    for key, slot in zip(keys, slots):
        _, cells = cache.goal_sets(np.array([key]))
        domain = cache.domain(key)
        dist = plain_bfs(inst.obstacles | ~domain, [divmod(int(c), w) for c in cells])
        sources = domain.copy()
        if key < cache.goal_key_base:  # a part edge's border cells are no fence source
            sources.ravel()[cells] = False
        walls = (~inst.obstacles, sources) if fence else None
        origin_region = cache.origin_region(np.array([key]))[0]
        r0, c0 = reg.origin[origin_region]
        eh, ew = reg.extent[origin_region]
        for _ in range(3):  # a few agent cells in the origin region
            r, c = r0 + rng.integers(eh), c0 + rng.integers(ew)
            block = view[slot, r - r0 + reach, c - c0 + reach]
            assert np.array_equal(block, plain_channels(dist, (r, c), fov, walls)), (key, r, c)
    assert cache.stats["computed"] == keys.size


def test_cache_eviction_keeps_maps_right():
    inst = generate_instance(30, num_agents=3, seed=3)
    reg = Regions(inst.obstacles, 10, inst.components)
    slot_bytes = 4 * 20 * 20
    cache = HeuristicCache(inst.obstacles, inst.components, reg, fov=11, max_bytes=3 * slot_bytes)
    keys = np.arange(reg.num_edges)
    reference = HeuristicCache(inst.obstacles, inst.components, reg, fov=11).compute(keys)
    for i in range(0, keys.size, 2):
        use = keys[i : i + 2]
        slots = cache.slots(use)
        assert cache.num_used <= 3
        assert np.array_equal(cache.store[slots], reference[i : i + 2])
    assert cache.stats["evictions"] > 0
