"""LaCAM: hand-built cases PIBT alone cannot solve, completeness against an exhaustive search on tiny
maps, LaCAM*'s refinement against the optimum, conflict-free plans on random instances, replanning
with one planner, the plan replayed in the simulator, and the input checks."""

from __future__ import annotations

import heapq
from collections import deque

import numpy as np
import pytest

from conftest import grid, make_instance, plain_bfs
from mapf_regions_env.instances import Instance, generate_instance
from mapf_regions_env.planners import (
    LaCAMController,
    LaCAMPlanner,
    LaCAMResult,
    check_plan,
    lacam,
    pibt_moves,
    plan_actions,
)
from mapf_regions_env.regions import DELTAS
from mapf_regions_env.simulator import Simulator


def assert_solution(inst: Instance, result: LaCAMResult, timed_out: bool = False) -> np.ndarray:
    """The result solves `inst`: a conflict-free plan from the starts to the goals."""
    assert result.solved and result.timed_out == timed_out
    paths = result.paths
    assert paths.dtype == np.int64 and paths.shape[1:] == (inst.num_agents, 2)
    np.testing.assert_array_equal(paths[0], inst.starts)
    np.testing.assert_array_equal(paths[-1], inst.goals)
    check_plan(inst.obstacles, paths)
    assert result.nodes >= 1 and result.seconds > 0
    return paths


def sum_of_loss(paths: np.ndarray, goals: np.ndarray) -> int:
    """Per step, the agents not resting on their goals (LaCAM*'s cost)."""
    on_goal = (paths == goals[None]).all(axis=-1)
    return int((~(on_goal[1:] & on_goal[:-1])).sum())


def plain_pibt_reaches_goals(inst: Instance, seed: int, steps: int = 200) -> bool:
    """Classic PIBT on its own (no swap operation, no search): every step, `pibt_moves` with exact
    distances as preferences and PIBT's priorities (+1 per step off the goal, reset on it)."""
    h, w = inst.shape
    dist = np.stack([plain_bfs(inst.obstacles, [tuple(g)]) for g in inst.goals.tolist()])
    sim = Simulator(inst)
    rng = np.random.default_rng(seed)
    priority = rng.random(inst.num_agents)
    agents = np.arange(inst.num_agents)[:, None]
    for _ in range(steps):
        if sim.all_on_goal:
            return True
        pos = sim.positions()
        target = pos[:, None, :] + DELTAS[None]
        r, c = np.clip(target[..., 0], 0, h - 1), np.clip(target[..., 1], 0, w - 1)
        mask = (target[..., 0] == r) & (target[..., 1] == c) & ~inst.obstacles[r, c]
        sim.step(pibt_moves(np.where(mask, -dist[agents, r, c], -1e9), pos, mask, priority, rng))
        priority = np.where(sim.on_goal, priority - np.floor(priority), priority + 1)
    return sim.all_on_goal


# ---------------------------------------------------------------------------- hand-built cases

DEAD_END = """
@@@@@@@
@@@.@@@
@@@.@@@
@@@.@@@
@@@.@@@
@.....@
@.....@
@@@@@@@
"""

CORRIDOR = """
@@@@@@@@@@@@
@...@@@@...@
@..........@
@..........@
@...@@@@...@
@@@@@@@@@@@@
"""

SHELVES = """
@@@@@@@@@@@
@.........@
@.@.@.@.@.@
@.@.@.@.@.@
@.@.@.@.@.@
@@@@@@@@@@@
"""


def test_dead_end_swap():
    """B at the closed end of a 1-wide dead end, A next to it, each heading for the other's cell:
    classic PIBT pushes them back and forth for good; LaCAM has them back out, A steps aside and
    they go back in in the right order."""
    inst = make_instance(DEAD_END, [(2, 3), (1, 3)], [(1, 3), (2, 3)])
    assert not any(plain_pibt_reaches_goals(inst, seed) for seed in range(3))
    for seed in range(3):
        paths = assert_solution(
            inst, lacam(inst.obstacles, inst.starts, inst.goals, time_limit=10, seed=seed)
        )
        assert (paths[:, 0, 0] >= 5).any()  # A left the corridor


@pytest.mark.parametrize("seed", range(3))
def test_two_wide_corridor_crossing(seed):
    """Three agents each way through a 2-wide passage between two rooms, to the mirrored cells."""
    left = [(1, 1), (2, 1), (3, 1)]
    right = [(1, 10), (2, 10), (3, 10)]
    inst = make_instance(CORRIDOR, left + right, right[::-1] + left[::-1])
    paths = assert_solution(inst, lacam(inst.obstacles, inst.starts, inst.goals, time_limit=10, seed=seed))
    assert len(paths) - 1 <= 40


def test_warehouse_dead_ends():
    """Shelf aisles closed at the bottom: in one aisle the deep agent must get out past the one at the
    mouth that wants its cell; an agent parked on its goal at another aisle's mouth must make way
    for one going deep into that aisle; two more swap ends of the 1-wide top corridor. Classic PIBT
    never gets everyone home; LaCAM does."""
    starts = [(4, 3), (2, 3), (2, 5), (1, 1), (1, 9), (1, 2)]
    goals = [(1, 8), (4, 3), (2, 5), (4, 5), (1, 2), (1, 9)]
    inst = make_instance(SHELVES, starts, goals)
    assert not any(plain_pibt_reaches_goals(inst, seed) for seed in range(3))
    for seed in range(3):
        paths = assert_solution(
            inst, lacam(inst.obstacles, inst.starts, inst.goals, time_limit=10, seed=seed)
        )
        assert not (paths[:, 2] == [2, 5]).all(axis=1).all()  # the parked agent made way


def test_unsolvable_swap_is_exhausted():
    """Two agents in a closed 1-wide corridor cannot swap: the search empties, no time out."""
    inst = make_instance("@@@@@@\n@....@\n@@@@@@", [(1, 1), (1, 3)], [(1, 3), (1, 1)])
    result = lacam(inst.obstacles, inst.starts, inst.goals, time_limit=10)
    assert not result.solved and not result.timed_out and result.paths is None
    assert result.nodes == 6  # every configuration with the first agent left of the other


def test_starts_on_goals_is_a_zero_step_plan():
    inst = generate_instance(12, num_agents=5, seed=3)
    result = lacam(inst.obstacles, inst.goals, inst.goals)
    assert result.solved and result.paths.shape == (1, 5, 2)
    assert plan_actions(result.paths).shape == (0, 5)


def test_a_chain_of_pushes_longer_than_the_recursion_limit():
    """1100 agents in a row along a corridor, each going one cell right: PIBT's first agent pushes
    all the others (a recursion 1100 deep) and everyone moves at once (following is allowed)."""
    m = 1100
    starts = np.stack([np.zeros(m, dtype=np.int64), np.arange(m)], axis=1)
    result = lacam(np.zeros((1, 2 * m), dtype=bool), starts, starts + [0, 1])
    assert result.solved and len(result.paths) == 2


def test_distances_beyond_uint16_promote_the_tables():
    planner = LaCAMPlanner(np.zeros((1, 70_000), dtype=bool), np.array([(0, 0)]), seed=None)
    assert planner.distances.dtype == np.int32 and planner.distances.max() == 69_999
    result = planner.plan(np.array([(0, 300)]))
    assert result.solved and len(result.paths) == 301


# ---------------------------------------------------------------------------- completeness


def joint_successors(obstacles: np.ndarray, config: tuple) -> list[tuple]:
    """Every next configuration under the env's rules (no shared cell, no swap; following and
    rotations allowed), by plain enumeration."""
    h, w = obstacles.shape
    options = []
    for r, c in config:
        cells = [(r, c)] + [(r + dr, c + dc) for dr, dc in DELTAS[1:].tolist()]
        options.append([(a, b) for a, b in cells if 0 <= a < h and 0 <= b < w and not obstacles[a, b]])
    out: list[tuple] = []

    def extend(i: int, chosen: list) -> None:
        if i == len(config):
            out.append(tuple(chosen))
            return
        for u in options[i]:
            if u in chosen or (u in config[:i] and chosen[config.index(u)] == config[i]):
                continue
            extend(i + 1, chosen + [u])

    extend(0, [])
    return out


def exhaustively_solvable(inst: Instance) -> bool:
    """BFS over joint configurations from the starts."""
    start, goal = tuple(map(tuple, inst.starts.tolist())), tuple(map(tuple, inst.goals.tolist()))
    seen, queue = {start}, deque([start])
    while queue:
        config = queue.popleft()
        if config == goal:
            return True
        for nxt in joint_successors(inst.obstacles, config):
            if nxt not in seen:
                seen.add(nxt)
                queue.append(nxt)
    return False


def optimal_sum_of_loss(inst: Instance) -> int:
    """Uniform-cost search over joint configurations, each step costing the agents not resting on
    their goals."""
    start, goal = tuple(map(tuple, inst.starts.tolist())), tuple(map(tuple, inst.goals.tolist()))
    best, heap = {start: 0}, [(0, start)]
    while heap:
        cost, config = heapq.heappop(heap)
        if config == goal:
            return cost
        if cost > best[config]:
            continue
        for nxt in joint_successors(inst.obstacles, config):
            c = cost + sum(1 for a, b, g in zip(config, nxt, goal) if not a == b == g)
            if c < best.get(nxt, c + 1):
                best[nxt] = c
                heapq.heappush(heap, (c, nxt))
    raise AssertionError("unsolvable")


def tiny_instance(rng: np.random.Generator, max_agents: int = 4) -> Instance:
    """A random instance on a 3x3, 2x4, 3x4 or 2x3 map with up to 3 obstacles and 2..max_agents."""
    h, w = [(3, 3), (2, 4), (3, 4), (2, 3)][rng.integers(4)]
    while True:
        obstacles = np.zeros(h * w, dtype=bool)
        obstacles[rng.choice(h * w, rng.integers(0, 4), replace=False)] = True
        free = np.argwhere(~obstacles.reshape(h, w))
        m = int(rng.integers(2, max_agents + 1))
        if m > len(free):
            continue
        starts = free[rng.choice(len(free), m, replace=False)]
        goals = free[rng.choice(len(free), m, replace=False)]
        try:
            return Instance(obstacles.reshape(h, w), starts, goals)
        except ValueError:  # a goal in another component
            continue


def test_solves_exactly_the_solvable_tiny_instances():
    """LaCAM solves every solvable tiny instance (its plan proves solvability) and exhausts the
    search on exactly the others (confirmed by BFS over joint configurations)."""
    rng = np.random.default_rng(0)
    unsolvable = 0
    for k in range(250):
        inst = tiny_instance(rng)
        result = lacam(inst.obstacles, inst.starts, inst.goals, time_limit=20, seed=k)
        assert not result.timed_out
        if result.solved:
            assert_solution(inst, result)
        else:
            assert result.paths is None
            assert not exhaustively_solvable(inst), k
            unsolvable += 1
    assert 20 <= unsolvable <= 80  # both kinds are well represented


def test_exhaustive_check_agrees_on_solvable_ones():
    """The reference BFS itself finds the solvable ones solvable (so the check above is not vacuous)."""
    rng = np.random.default_rng(1)
    for k in range(30):
        inst = tiny_instance(rng, max_agents=3)
        assert lacam(inst.obstacles, inst.starts, inst.goals, seed=k).solved == exhaustively_solvable(inst)


def test_refinement_reaches_the_optimum_when_the_search_empties():
    """LaCAM* on tiny instances: the search empties before the time limit, the refined plan has the
    optimal sum of loss and never costs more than the first solution."""
    rng = np.random.default_rng(2)
    improved = checked = 0
    while checked < 25:
        inst = tiny_instance(rng, max_agents=3)
        first = lacam(inst.obstacles, inst.starts, inst.goals, seed=checked)
        if not first.solved:
            continue
        refined = lacam(inst.obstacles, inst.starts, inst.goals, seed=checked, refine=True, time_limit=20)
        paths = assert_solution(inst, refined)
        cost = sum_of_loss(paths, inst.goals)
        assert cost == optimal_sum_of_loss(inst) <= sum_of_loss(first.paths, inst.goals)
        improved += cost < sum_of_loss(first.paths, inst.goals)
        checked += 1
    assert improved >= 3


def test_refinement_stops_at_the_time_limit_with_a_solution():
    inst = generate_instance(20, num_agents=40, seed=4)
    refined = lacam(inst.obstacles, inst.starts, inst.goals, time_limit=1.0, refine=True)
    paths = assert_solution(inst, refined, timed_out=True)
    first = lacam(inst.obstacles, inst.starts, inst.goals)
    assert sum_of_loss(paths, inst.goals) <= sum_of_loss(first.paths, inst.goals)


def test_refinement_for_a_bounded_time_after_the_first_solution():
    """`refine_time` caps the refinement after the first solution, well before the time limit."""
    inst = generate_instance(20, num_agents=40, seed=4)
    planner = LaCAMPlanner(inst.obstacles, inst.goals)
    first = planner.plan(inst.starts)
    capped = planner.plan(inst.starts, time_limit=30.0, refine=True, refine_time=0.3)
    paths = assert_solution(inst, capped, timed_out=True)
    assert capped.seconds < 5.0
    assert sum_of_loss(paths, inst.goals) <= sum_of_loss(first.paths, inst.goals)
    with pytest.raises(ValueError, match="refine_time must be None or a number >= 0, got -1"):
        planner.plan(inst.starts, refine=True, refine_time=-1)


# ---------------------------------------------------------------------------- random instances


def test_random_plans_never_conflict():
    """100 random instances, sparse to dense (up to a fifth of the cells): every plan is legal, from
    the starts to the goals, one cell per step at most."""
    rng = np.random.default_rng(5)
    for k in range(100):
        side = int(rng.integers(8, 17))
        density = float(rng.choice([0.1, 0.2, 0.3]))
        agents = int(rng.integers(2, side * side // 5))
        inst = generate_instance(side, num_agents=agents, obstacle_density=density, seed=k)
        paths = assert_solution(inst, lacam(inst.obstacles, inst.starts, inst.goals, time_limit=10, seed=k))
        assert (np.abs(np.diff(paths, axis=0)).sum(axis=-1) <= 1).all()


def test_same_seed_same_plan():
    inst = generate_instance(16, num_agents=30, seed=6)
    a, b = (lacam(inst.obstacles, inst.starts, inst.goals, seed=7) for _ in range(2))
    np.testing.assert_array_equal(a.paths, b.paths)


def test_replanning_from_mid_episode_configurations():
    """One planner, many starts: a configuration from the middle of an earlier plan, and random
    distinct free cells of the goals' component; the distance tables are kept."""
    inst = generate_instance(24, num_agents=40, seed=8)
    planner = LaCAMPlanner(inst.obstacles, inst.goals, seed=1)
    tables = planner.distances
    paths = assert_solution(inst, planner.plan(inst.starts))
    mid = paths[len(paths) // 2]
    again = assert_solution(Instance(inst.obstacles, mid, inst.goals), planner.plan(mid))
    assert len(again) <= len(paths)
    rng = np.random.default_rng(9)
    for _ in range(5):  # each agent on a random free cell of its goal's component, all distinct
        starts: list[tuple[int, int]] = []
        for g in inst.goals:
            cells = np.argwhere(inst.components == inst.components[tuple(g)]).tolist()
            cells = [tuple(c) for c in cells if tuple(c) not in starts]
            starts.append(cells[int(rng.integers(len(cells)))])
        result = planner.plan(np.array(starts))
        assert_solution(Instance(inst.obstacles, np.array(starts), inst.goals), result)
    assert planner.distances is tables


def test_plan_replayed_in_the_simulator():
    """The plan's actions, stepped through the env's simulator: every move executes, no collision,
    everyone on the goal at the end."""
    inst = generate_instance(20, num_agents=50, seed=10)
    paths = assert_solution(inst, lacam(inst.obstacles, inst.starts, inst.goals))
    actions = plan_actions(paths)
    assert actions.shape == (len(paths) - 1, inst.num_agents) and actions.dtype == np.int64
    sim = Simulator(inst)
    for t, a in enumerate(actions):
        events = sim.step(a)
        assert events.collisions_agents == 0 and events.collisions_obstacles == 0
        np.testing.assert_array_equal(sim.positions(), paths[t + 1])
    assert sim.all_on_goal and sim.collisions_agents == 0


def test_plan_actions_codes():
    paths = np.array([[[2, 2]], [[1, 2]], [[2, 2]], [[2, 1]], [[2, 2]], [[2, 2]]])
    np.testing.assert_array_equal(plan_actions(paths)[:, 0], [1, 2, 3, 4, 0])
    np.testing.assert_array_equal(paths[1:, 0], paths[:-1, 0] + DELTAS[plan_actions(paths)[:, 0]])


# ---------------------------------------------------------------------------- input checks

OPEN = grid("""
.....
.....
..@..
""")


@pytest.mark.parametrize(
    ("obstacles", "goals", "match"),
    [
        (np.zeros((2, 2, 2), dtype=bool), [(0, 0)], "obstacles must be a non-empty 2-D array"),
        (np.full((3, 3), 2), [(0, 0)], "obstacles must be boolean"),
        (OPEN, np.zeros((2, 3)), r"goals must have shape \(M, 2\)"),
        (OPEN, np.zeros((0, 2)), r"goals must have shape \(M, 2\)"),
        (OPEN, [(0.5, 1.0)], "goals must hold integer"),
        (OPEN, [(3, 0)], r"goals\[0\] = \(3, 0\) is off the 3x5 map"),
        (OPEN, [(0, 0), (2, 2)], r"goals\[1\] = \(2, 2\) is on an obstacle"),
        (OPEN, [(0, 0), (1, 1), (0, 0)], r"duplicate goals: agents \[0, 2\] share cell \(0, 0\)"),
    ],
)
def test_bad_planner_inputs(obstacles, goals, match):
    with pytest.raises(ValueError, match=match):
        LaCAMPlanner(obstacles, np.asarray(goals))


def test_bad_plan_inputs():
    obstacles = grid("""
    ..@..
    ..@..
    """)
    planner = LaCAMPlanner(obstacles, np.array([(0, 0), (0, 1)]))
    with pytest.raises(ValueError, match=r"starts must have shape \(2, 2\)"):
        planner.plan(np.array([(1, 0)]))
    with pytest.raises(ValueError, match=r"starts\[1\] = \(0, 2\) is on an obstacle"):
        planner.plan(np.array([(1, 0), (0, 2)]))
    with pytest.raises(ValueError, match=r"duplicate starts: agents \[0, 1\]"):
        planner.plan(np.array([(1, 0), (1, 0)]))
    with pytest.raises(ValueError, match=r"goals\[1\] = \(0, 1\) is unreachable from starts\[1\] = \(0, 4\)"):
        planner.plan(np.array([(1, 0), (0, 4)]))
    with pytest.raises(ValueError, match="time_limit must be a number > 0"):
        planner.plan(np.array([(1, 0), (1, 1)]), time_limit=0)
    with pytest.raises(ValueError, match="time_limit must be a number > 0"):
        lacam(obstacles, np.array([(1, 0)]), np.array([(0, 0)]), time_limit=-1.0)


def test_check_plan_names_the_step_and_agents():
    obstacles = grid("""
    ....
    .@..
    """)
    ok = np.array([[[0, 0], [0, 1]], [[1, 0], [0, 0]]])  # agent 1 follows agent 0
    check_plan(obstacles, ok)
    cases = [
        (np.array([[[0, 0], [0, 2]], [[0, 1], [0, 1]]]), r"paths\[1\]: agents 0 and 1 share cell \(0, 1\)"),
        (np.array([[[0, 0], [0, 1]], [[0, 1], [0, 0]]]), r"paths\[0\] -> paths\[1\]: agents 0 and 1 swap"),
        (np.array([[[0, 0]], [[0, 2]]]), r"agent 0 moves from \(0, 0\) to \(0, 2\) between paths\[0\]"),
        (np.array([[[0, 1]], [[1, 1]]]), r"paths\[1\]: agent 0 at \(1, 1\) is on an obstacle"),
        (np.array([[[0, 0]], [[-1, 0]]]), r"paths\[1\]: agent 0 at \(-1, 0\) is off the 2x4 map"),
        (np.zeros((2, 2)), r"paths must have shape \(T\+1, M, 2\)"),
        (np.zeros((1, 1, 2)), "paths must hold integer"),
    ]
    for paths, match in cases:
        with pytest.raises(ValueError, match=match):
            check_plan(obstacles, paths)
    with pytest.raises(ValueError, match="not one 4-connected step"):
        plan_actions(np.array([[[0, 0]], [[1, 1]]]))


# ---------------------------------------------------------------------------- LaCAMController


def test_controller_replays_the_plan_and_replans_off_it():
    """The controller's moves are the plan's; once the agents stand where the plan does not have
    them (here: back at the plan's first step), the next moves are those of a fresh plan from there."""
    inst = generate_instance(16, num_agents=24, seed=3)
    controller = LaCAMController(seed=0, time_limit=10)
    with pytest.raises(RuntimeError, match="call bind"):
        controller({"position": inst.starts})
    controller.bind(inst)
    planner = LaCAMPlanner(inst.obstacles, inst.goals, seed=0)
    paths = planner.plan(inst.starts).paths
    want = plan_actions(paths)
    sim = Simulator(inst)
    got = []
    for _ in range(3):
        got.append(controller({"position": sim.positions()}))
        sim.step(got[-1])
    np.testing.assert_array_equal(np.stack(got), want[:3])
    assert controller.plans == 1
    here = paths[1]
    assert not np.array_equal(here, paths[3])
    moves = controller({"position": here})
    np.testing.assert_array_equal(moves, plan_actions(planner.plan(here).paths)[0])
    assert controller.plans == 2 and controller.failed == 0
    sim = Simulator(Instance(inst.obstacles, here, inst.goals))
    sim.step(moves)
    while not sim.all_on_goal:
        sim.step(controller({"position": sim.positions()}))
    assert sim.collisions_agents == 0 and controller.plans == 2
    np.testing.assert_array_equal(controller({"position": sim.positions()}), 0)  # done: everyone stays
    with pytest.raises(ValueError, match="time_limit must be > 0"):
        LaCAMController(time_limit=0)
