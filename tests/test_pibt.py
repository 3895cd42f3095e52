"""PIBT: exact one-step moves on hand-built cases, never a conflict on random instances, the
controller as a low level (options env, harness) and the one-step shield."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import make_instance
from mapf_regions_env.config import EnvConfig
from mapf_regions_env.controllers import ShortestRoutePolicy
from mapf_regions_env.envs.core import MAPFCore
from mapf_regions_env.envs.joint import PrimitiveJointEnv
from mapf_regions_env.envs.options import OptionsJointEnv
from mapf_regions_env.envs.primitive import make_core
from mapf_regions_env.evaluate import BUILTIN_POLICIES, WHOLE_MAP, evaluate, main, table_i_cases
from mapf_regions_env.instances import generate_instance
from mapf_regions_env.planners import (
    PIBTController,
    PIBTShield,
    distance_preferences,
    pibt_moves,
    priority_marks,
)
from mapf_regions_env.regions import DELTAS
from mapf_regions_env.simulator import Simulator

CORRIDOR = """
@@@@@@@@@
@.......@
@@@@.@@@@
@@@@@@@@@
"""
NOTCH = (2, 4)


def one_hot(actions, low=0.0) -> np.ndarray:
    prefs = np.full((len(actions), 5), low)
    prefs[np.arange(len(actions)), actions] = 1.0
    return prefs


def mask_of(sim: Simulator) -> np.ndarray:
    return (~sim.blocked.reshape(-1, 5)[sim.pos]).astype(np.int8)


def step_checked(sim: Simulator, actions: np.ndarray) -> None:
    """Step and assert that no conflict happened and every chosen move was executed."""
    expected = sim.positions() + DELTAS[actions]
    ev = sim.step(actions)
    assert ev.collisions_agents == 0 and ev.collisions_obstacles == 0
    np.testing.assert_array_equal(sim.positions(), expected)


def run_episode(
    instance, seed: int, steps: int = 60, region_size=None, swap: bool = True
) -> tuple[MAPFCore, list[np.ndarray]]:
    """An episode driven by PIBTController (flat unless `region_size` is given: then the env's
    region route), each step checked; returns the core and positions."""
    regions = instance.shape if region_size is None else region_size
    core = MAPFCore(EnvConfig(region_size=regions, max_episode_steps=steps), instance)
    obs = core.reset(seed)
    ctl = PIBTController(seed, swap=swap)
    seen = [core.positions()]
    while not (core.terminated or core.truncated):
        actions = ctl({**obs, "position": core.positions()})
        expected = core.positions() + DELTAS[actions]
        obs, _ = core.step(actions)
        assert core.last_events.collisions_agents == 0 and core.last_events.collisions_obstacles == 0
        np.testing.assert_array_equal(core.positions(), expected)
        seen.append(core.positions())
    return core, seen


def test_push_into_the_detour_cell_exact():
    """The higher agent takes the lower one's cell; the lower one may neither swap nor stay, and
    goes into the side cell (its third choice)."""
    pos = np.array([[1, 3], [1, 4]])  # A left of B, B above the notch
    prefs = np.array([[0, 0, 0, 0, 1.0], [0.5, 0, 0.2, 1.0, 0]])  # A: right; B: left > stay > down
    inst = make_instance(CORRIDOR, pos, [(1, 7), (1, 1)])
    sim = Simulator(inst)
    actions = pibt_moves(prefs, pos, mask_of(sim), np.array([2.0, 1.0]), np.random.default_rng(0))
    np.testing.assert_array_equal(actions, [4, 2])
    step_checked(sim, actions)
    # with the priorities the other way round, B moves left and pushes A back
    actions = pibt_moves(prefs, pos, mask_of(Simulator(inst)), np.array([1.0, 2.0]), np.random.default_rng(0))
    np.testing.assert_array_equal(actions, [3, 3])


@pytest.mark.parametrize("seed", range(4))
def test_corridor_swap_needs_the_detour_cell(seed):
    inst = make_instance(CORRIDOR, [(1, 2), (1, 6)], [(1, 6), (1, 2)])
    core, seen = run_episode(inst, seed)
    assert core.terminated and core.metrics()["makespan"] <= 30
    assert any((p == NOTCH).all(axis=1).any() for p in seen)  # one of them waited in the side cell


@pytest.mark.parametrize("seed", range(4))
def test_agent_parked_on_its_goal_lets_another_pass(seed):
    """B sits on its goal in a corridor that A must pass: A pushes it ahead into the room, A reaches
    its goal along a shortest path and B goes back."""
    room = """
    @@@@@@@@@@
    @........@
    @@@@@@...@
    @@@@@@...@
    @@@@@@@@@@
    """
    inst = make_instance(room, [(1, 1), (1, 3)], [(3, 8), (1, 3)])
    core, seen = run_episode(inst, seed)
    assert core.terminated
    assert core.sim.arrival[0] == core.sim.lower_bounds()[0] == 9  # A never waited
    assert any(p[1].tolist() != [1, 3] for p in seen)  # B was pushed off its goal


@pytest.mark.parametrize("agents", [3, 4])
def test_rotation_around_a_block(agents):
    """Clockwise around a 2x2 block: 3 agents follow into the free cell, 4 rotate; all move."""
    text = """
    @@@@
    @..@
    @..@
    @@@@
    """
    cycle = [(1, 1), (1, 2), (2, 2), (2, 1)]
    moves = [4, 2, 3, 1]  # right, down, left, up: each to the next cell of the cycle
    starts = cycle[:agents]
    inst = make_instance(text, starts, starts)
    sim = Simulator(inst)
    prefs = one_hot(moves[:agents])
    for prio in (np.arange(agents, dtype=float), np.arange(agents, dtype=float)[::-1]):
        actions = pibt_moves(prefs, np.array(starts), mask_of(sim), prio, np.random.default_rng(1))
        np.testing.assert_array_equal(actions, moves[:agents])
    step_checked(sim, actions)
    assert sim.positions().tolist() == [list(c) for c in (cycle + cycle)[1 : agents + 1]]


def test_random_instances_never_conflict():
    """Random preferences and priorities on dense small maps: every move executes, uncontested
    first choices are always kept."""
    rng = np.random.default_rng(0)
    for k in range(40):
        side = int(rng.integers(5, 13))
        m = int(rng.integers(2, side * side // 4 + 3))
        inst = generate_instance((side, side), m, obstacle_density=0.2, seed=k)
        sim = Simulator(inst)
        for _ in range(15):
            prefs = rng.normal(size=(m, 5))
            prefs[rng.random((m, 5)) < 0.1] = prefs.max()  # some exact ties
            mask = mask_of(sim)
            actions = pibt_moves(prefs, sim.positions(), mask, rng.random(m), rng)
            allowed = mask.astype(bool)
            allowed[:, 0] = True
            assert actions.dtype == np.int64 and allowed[np.arange(m), actions].all()
            keys = np.where(allowed, prefs, -np.inf)
            top = keys.argmax(axis=1)
            strict = (keys == keys.max(axis=1, keepdims=True)).sum(axis=1) == 1
            counts = np.bincount(sim.next_cell[(sim.pos[:, None] * 5 + np.arange(5))[allowed]])
            uncontested = strict & (counts[sim.next_cell[sim.pos * 5 + top]] == 1)
            np.testing.assert_array_equal(actions[uncontested], top[uncontested])
            step_checked(sim, actions)


def test_controller_as_options_low_level_reaches_the_goals():
    inst = generate_instance((30, 30), 12, seed=3)
    env = OptionsJointEnv(instance=inst, low_level=PIBTController(0), region_size=10, max_episode_steps=200)
    obs, _ = env.reset(seed=0)
    meta = ShortestRoutePolicy(0)
    done = False
    while not done:
        obs, _, term, trunc, _ = env.step(meta(obs))
        done = term or trunc
    m = env.metrics()
    assert term and m["collisions_agents"] == 0 and m["collisions_obstacles"] == 0


def test_controller_in_the_primitive_env_with_another_meta_controller():
    """A random region route (any valid direction): PIBT's moves still all execute, conflict-free."""

    def random_route(core, agents):
        valid = core.valid_directions(agents)[:, 1:]
        return np.argmax(np.where(valid, core.np_random.random(valid.shape), -1.0), axis=1) + 1

    env = PrimitiveJointEnv(map_size=40, num_agents=24, region_size=10, meta_controller=random_route)
    obs, _ = env.reset(seed=4)
    ctl = PIBTController(4)
    for _ in range(60):
        actions = ctl({**obs, "position": env.positions()})
        expected = env.positions() + DELTAS[actions]
        obs, _, _, _, info = env.step(actions)
        np.testing.assert_array_equal(env.positions(), expected)
        assert not info["collided"].any()
    assert env.metrics()["collisions_agents"] == 0


def test_harness_pibt_policy_flat_and_hierarchy(tmp_path):
    assert "pibt" in BUILTIN_POLICIES
    cases = table_i_cases([40], 3, seed=0)
    for region_size in (WHOLE_MAP, 10):
        rows = evaluate(cases, "pibt", {"region_size": region_size}, progress=False)
        assert [r["success"] for r in rows] == [1.0] * 3
        assert all(r["collisions_agents"] == 0 and r["collisions_obstacles"] == 0 for r in rows)
        if region_size == WHOLE_MAP:
            assert max(r["makespan_ratio"] for r in rows) <= 1.05
    rows = main(["--policy", "pibt", "--scales", "40", "--cases", "1", "--region-size", "map",
                 "--out", str(tmp_path), "--no-progress"])  # fmt: skip
    assert rows[0]["success"] == 1.0


@pytest.mark.parametrize("bad", ["0", "-3", "flat"])
def test_harness_rejects_a_bad_region_size(bad, capsys):
    with pytest.raises(SystemExit):
        main(["--policy", "pibt", "--region-size", bad, "--no-progress"])
    assert f"expected an int >= 1 or 'map', got {bad!r}" in capsys.readouterr().err


def test_controller_detects_a_new_episode():
    inst = generate_instance((20, 20), 6, seed=1)
    core = MAPFCore(EnvConfig(region_size=20, max_episode_steps=100), inst)
    ctl = PIBTController(0)
    obs = core.reset(0)
    for _ in range(3):
        obs, _ = core.step(ctl({**obs, "position": core.positions()}))
    elapsed = ctl._priorities.elapsed.copy()
    assert elapsed.max() == 2  # 3 calls, same subgoals: 2 steps since the first
    other = MAPFCore(EnvConfig(map_size=20, num_agents=6, region_size=20), None)
    obs = other.reset(5)  # another episode: agents jump
    ctl({**obs, "position": other.positions()})
    assert ctl._priorities.elapsed.max() == 0


def test_priority_persists_across_new_subgoals():
    """Under the hierarchy, an agent's elapsed time goes on through its subgoal changes (region
    entries); it restarts on the goal vertex, or after the agent stood still for the stall limit."""
    inst = generate_instance((40, 40), 16, seed=2)
    core = MAPFCore(EnvConfig(region_size=10, max_episode_steps=60), inst)
    ctl = PIBTController(0)
    obs = core.reset(0)
    crossings = 0
    keys = before = None
    for _ in range(40):
        actions = ctl({**obs, "position": core.positions()})
        prio = ctl._priorities
        after = prio.elapsed.copy()
        if keys is not None:
            off = ~core.sim.on_goal
            grew = after == before + 1
            stall_restart = (after == 0) & (prio.stalled == 0)
            assert (grew | stall_restart)[off].all() and (after[~off] == 0).all()
            crossings += (off & grew & (core.keys != keys)).sum()
        keys, before = core.keys.copy(), after
        obs, _ = core.step(actions)
    assert crossings > 5


def test_crossing_onto_a_parked_goal_does_not_shuttle():
    """A must cross from the right region into the middle one onto B's goal, the border's only
    crossing; B, pushed off, can only step down. With priorities restarted at every new subgoal B
    pushed A back across the border forever; now A keeps its priority, pushes B on and passes."""
    text = """
    .........@@....
    ........@......
    ..........@....
    ..........@....
    ..........@....
    """
    inst = make_instance(text, [(1, 13), (1, 9)], [(2, 1), (1, 9)])
    for seed in range(3):
        core, seen = run_episode(inst, seed, region_size=5)
        assert core.terminated and core.sim.arrival[0] == core.sim.lower_bounds()[0] == 13
        regions = [core.regions.cell_region[tuple(p[0])] for p in seen]
        assert sum(a != b for a, b in zip(regions, regions[1:])) == 2  # right -> middle -> left


def test_agents_stalled_in_a_dead_end_get_out():
    """Without the swap operation, A heads for a dead end and pushes B, parked on the corridor, ahead
    of it into the dead end for most seeds: PIBT alone holds them there for good (B has no cell left,
    A no other way). The one of them stalled longer yields its priority: B leads out, and both reach
    their goals. With the swap operation, B is never pushed in."""
    text = """
    @@@.@@@
    .......
    @@@.@@@
    """
    inst = make_instance(text, [(1, 6), (1, 3)], [(1, 0), (1, 3)])
    trapped = {True: 0, False: 0}
    for swap in trapped:
        for seed in range(12):
            core, seen = run_episode(inst, seed, steps=200, swap=swap)
            assert core.terminated
            trapped[swap] += any(p[1].tolist() == [1, 0] for p in seen)
    assert trapped[False] >= 6 and trapped[True] == 0


AISLE = """
@@@@@@@@@@
@@@@@@@@@@
@@@@@@@@@@
@@@@@@@@@@
@@@.@@@@@@
..........
@@@@.@@@@@
..........
"""


def test_a_blocked_agent_waits_instead_of_stepping_into_a_pocket_off_its_route():
    """A warehouse aisle along a region border (5x5 regions) with a one-cell alcove of the region
    above. A heads right along the aisle, and B, coming up from the row below, wants the same next
    cell (its goal). When B has the higher priority A must not take that cell. Stepping up into the
    alcove leaves A's part for a region off its route: without the fence it showed no channel either
    way, so PIBT ranked it like waiting and A stepped in at random (9 of 20 seeds); with the fence
    (`leave_part_farther=True`) it is one step away, as on the flat map, and A waits."""
    inst = make_instance(AISLE, [(5, 3), (6, 4)], [(5, 8), (5, 4)])
    into_alcove, solved = {}, {}
    for name, region, fence in (("before", 5, False), ("fence", 5, True), ("flat", inst.shape, True)):
        into_alcove[name] = solved[name] = 0
        for seed in range(20):
            config = EnvConfig(region_size=region, max_episode_steps=30, leave_part_farther=fence)
            core = MAPFCore(config, inst)
            obs = core.reset(seed)
            prefs = distance_preferences(obs["heuristic"])[0]  # stay, up (the alcove), down, left, right
            assert prefs.tolist() == ([0, 0, 0, -1, 1] if name == "before" else [0, -1, 0, -1, 1])
            ctl = PIBTController(seed)
            into_alcove[name] += ctl({**obs, "position": core.positions()})[0] == 1
            while not (core.terminated or core.truncated):
                obs, _ = core.step(ctl({**obs, "position": core.positions()}))
            solved[name] += core.terminated
    assert into_alcove == {"before": 9, "fence": 0, "flat": 0}
    assert solved == {"before": 20, "fence": 20, "flat": 20}


DEAD_END = """
@@@@@@@
@@@.@@@
@@@.@@@
@@@.@@@
@.....@
@.....@
@@@@@@@
"""


@pytest.mark.parametrize("seed", range(4))
def test_swap_out_of_a_dead_end_corridor(seed):
    """B stands at the end of a dead-end corridor, A just outside it, and each one's goal is the
    other's cell (a Table I case at 240x240 had this). Plain PIBT pushes them back and forth for
    good; with the swap operation A backs out of the corridor pulling B after it, steps aside, and
    both go back in in the right order: the optimal makespan 7, every move conflict-free."""
    inst = make_instance(DEAD_END, [(2, 3), (1, 3)], [(1, 3), (2, 3)])
    core, seen = run_episode(inst, seed, steps=100)
    assert core.terminated and core.metrics()["makespan"] == 7
    assert [p[1].tolist() for p in seen[:4]] == [[1, 3], [2, 3], [3, 3], [4, 3]]  # B pulled out
    plain, _ = run_episode(inst, seed, steps=100, swap=False)
    assert not plain.terminated


def test_swap_views_are_checked():
    inst = make_instance(DEAD_END, [(2, 3), (1, 3)], [(1, 3), (2, 3)])
    core = MAPFCore(EnvConfig(region_size=inst.shape, fov=3), inst)
    obs = core.reset(0)
    args = (np.zeros((2, 5)), core.positions(), obs["action_mask"], np.ones(2), np.random.default_rng(0))
    with pytest.raises(ValueError, match="odd field of view of at least 5"):
        pibt_moves(*args, swap_views=(obs["heuristic"], obs["obstacles"]))
    bad = r"swap_views obstacles must have shape \(2, 5, 5\), got \(2, 3, 3\)"
    with pytest.raises(ValueError, match=bad):
        pibt_moves(*args, swap_views=(np.zeros((2, 4, 5, 5)), np.zeros((2, 3, 3))))
    view = {**obs, "position": core.positions()}  # FoV 3 is too small for the swap: plain PIBT
    np.testing.assert_array_equal(PIBTController(0)(view), PIBTController(0, swap=False)(view))


def test_shield_resolves_conflicting_argmax_and_keeps_uncontested_choices():
    text = """
    @@@@@@@@@@
    @........@
    @........@
    @@@@@@@@@@
    """
    # 0 and 1 want to swap; 2 (down) and 3 (left) both want (2, 4); 4's cell below is uncontested
    starts = [(1, 1), (1, 2), (1, 4), (2, 5), (1, 8)]
    argmax = [4, 3, 2, 3, 2]
    inst = make_instance(text, starts, [(1, 6), (1, 1), (1, 3), (2, 1), (2, 8)])
    core = MAPFCore(EnvConfig(region_size=inst.shape), inst)
    obs = core.reset(0)
    shield = PIBTShield(0)
    actions = shield(one_hot(argmax, low=0.1), {**obs, "position": core.positions()})
    expected = core.positions() + DELTAS[actions]
    core.step(actions)
    assert core.last_events.collisions_agents == 0
    np.testing.assert_array_equal(core.positions(), expected)
    assert actions[4] == 2  # uncontested top preference kept
    assert not (actions[0] == 4 and actions[1] == 3)  # no swap
    assert not (actions[2] == 2 and actions[3] == 3)  # not both onto (2, 4)
    assert (actions[[0, 1]] == [4, 3]).sum() == 1 and (actions[[2, 3]] == [2, 3]).sum() == 1
    core.reset(0)  # unshielded, the same argmax collides twice
    core.step(np.array(argmax))
    assert core.last_events.collisions_agents == 2


@pytest.mark.parametrize("seed", range(3))
def test_shield_swaps_a_policy_out_of_a_dead_end(seed):
    """A policy that heads straight for the goals (its preferences: the distance changes) in the
    dead-end corridor of `test_swap_out_of_a_dead_end_corridor`: shielded with the swap operation both
    agents arrive at the optimal makespan; without it the shield holds them there for good."""
    inst = make_instance(DEAD_END, [(2, 3), (1, 3)], [(1, 3), (2, 3)])
    for swap, arrives in ((True, True), (False, False)):
        core = MAPFCore(EnvConfig(region_size=inst.shape, max_episode_steps=60), inst)
        obs = core.reset(seed)
        shield = PIBTShield(seed, swap=swap)
        while not (core.terminated or core.truncated):
            actions = shield(distance_preferences(obs["heuristic"]), {**obs, "position": core.positions()})
            obs, _ = core.step(actions)
            assert core.last_events.collisions_agents == 0
        assert core.terminated == arrives
        assert not arrives or core.metrics()["makespan"] == 7


def test_masked_actions_are_never_taken_whatever_their_preference():
    pos = np.array([[0, 0], [2, 2]])
    mask = np.array([[1, 0, 1, 0, 1], [1, 1, 0, 0, 0]], np.int8)  # 0: down or right; 1: up
    prefs = np.array([[-np.inf, np.inf, 0.0, np.inf, -np.inf], [-np.inf] * 5])
    for seed in range(10):
        actions = pibt_moves(prefs, pos, mask, np.zeros(2), np.random.default_rng(seed))
        assert actions[0] == 2 and actions[1] in (0, 1)


def test_bad_shapes_raise():
    rng = np.random.default_rng(0)
    pos, mask, prio = np.array([[0, 0], [0, 1]]), np.ones((2, 5), np.int8), np.zeros(2)
    with pytest.raises(ValueError, match=r"preferences must have shape \(2, 5\), got \(2, 4\)"):
        pibt_moves(np.zeros((2, 4)), pos, mask, prio, rng)
    with pytest.raises(ValueError, match="positions must be an \\(M, 2\\) integer array"):
        pibt_moves(np.zeros((2, 5)), pos.astype(float), mask, prio, rng)
    with pytest.raises(ValueError, match=r"priority must have shape \(2,\), got \(3,\)"):
        pibt_moves(np.zeros((2, 5)), pos, mask, np.zeros(3), rng)
    with pytest.raises(ValueError, match="action_mask must have shape"):
        pibt_moves(np.zeros((2, 5)), pos, mask[:1], prio, rng)
    with pytest.raises(ValueError, match="NaN"):
        pibt_moves(np.full((2, 5), np.nan), pos, mask, prio, rng)
    with pytest.raises(ValueError, match="distinct"):
        pibt_moves(np.zeros((2, 5)), np.array([[0, 0], [0, 0]]), mask, prio, rng)
    core = MAPFCore(EnvConfig(map_size=20, num_agents=4, region_size=20), None)
    obs = core.reset(0)
    with pytest.raises(ValueError, match="'position'"):
        PIBTController(0)(obs)
    with pytest.raises(ValueError, match=r"preferences must have shape \(4, 5\), got \(5, 5\)"):
        PIBTShield(0)(np.zeros((5, 5)), {**obs, "position": core.positions()})
    with pytest.raises(ValueError, match="obs\\['heuristic'\\] must have shape"):
        PIBTController(0)({**obs, "heuristic": obs["heuristic"][:2], "position": core.positions()})


# ---------------------------------------------------------------------------------- priority marks
def _windows_by_loop(positions: np.ndarray, fov: int) -> np.ndarray:
    """Each agent's FoV map of the other agents, one cell at a time (the reference)."""
    r = fov // 2
    out = np.zeros((len(positions), fov, fov), dtype=np.uint8)
    for i, (pr, pc) in enumerate(positions):
        for j, (qr, qc) in enumerate(positions):
            if i != j and abs(qr - pr) <= r and abs(qc - pc) <= r:
                out[i, qr - pr + r, qc - pc + r] = 1
    return out


def test_priority_marks_hand_case():
    pos = np.array([[2, 2], [2, 3], [4, 4], [9, 9]])
    prio = np.array([3.5, 1.2, 3.5, 7.0])
    marks = priority_marks(_windows_by_loop(pos, 5), pos, prio)
    assert marks.dtype == np.uint8 and marks.shape == (4, 5, 5)
    # agent 0 sees 1 (lower: 1) right of it and 2 (equal: 1) at +2, +2; agent 3 is out of view
    assert marks[0, 2, 3] == 1 and marks[0, 4, 4] == 1 and marks.sum(axis=(1, 2))[0] == 2
    # agent 1 sees 0 (higher: 2) left of it and 2 (higher: 2) at +2, +1
    assert marks[1, 2, 1] == 2 and marks[1, 4, 3] == 2 and marks[1].sum() == 4
    assert marks[3].sum() == 0  # alone


def test_priority_marks_match_a_loop_on_random_instances():
    rng = np.random.default_rng(5)
    for _ in range(20):
        cells = rng.choice(15 * 15, size=rng.integers(1, 30), replace=False)
        pos = np.stack(np.divmod(cells, 15), axis=1)
        prio = rng.integers(0, 4, len(pos)) + rng.random(len(pos)).round(1)
        agents = _windows_by_loop(pos, 7)
        expected = agents.copy()
        for i, (pr, pc) in enumerate(pos):
            for j, (qr, qc) in enumerate(pos):
                if i != j and abs(qr - pr) <= 3 and abs(qc - pc) <= 3 and prio[j] > prio[i]:
                    expected[i, qr - pr + 3, qc - pc + 3] = 2
        np.testing.assert_array_equal(priority_marks(agents, pos, prio), expected)
        np.testing.assert_array_equal(priority_marks(expected, pos, prio), expected)  # idempotent


def test_intent_marks_draw_higher_priority_agents_where_they_intend_to_go():
    pos = np.array([[2, 2], [2, 3], [4, 4]])
    prio = np.array([3.5, 1.2, 5.0])
    intent = np.array([4, 3, 1])  # 0 right (onto 1's cell), 1 left (onto 0's cell), 2 up
    marks = priority_marks(_windows_by_loop(pos, 5), pos, prio, intent)
    # agent 1 (lowest): 0 will be on its own cell (the centre), 2 one row up from where it stands
    assert marks[1, 2, 2] == 2 and marks[1, 3, 3] == 2 and marks[1].sum() == 4
    # agent 0: 1 (lower) where it stands; 2 (higher) one up from (4, 4)
    assert marks[0, 2, 3] == 1 and marks[0, 3, 4] == 2 and marks[0].sum() == 3
    # agent 2 (highest): the others where they stand
    assert marks[2, 0, 0] == 1 and marks[2, 0, 1] == 1 and marks[2].sum() == 2
    rng = np.random.default_rng(6)
    for _ in range(20):
        cells = rng.choice(12 * 12, size=rng.integers(1, 25), replace=False)
        pos = np.stack(np.divmod(cells, 12), axis=1)
        prio = rng.random(len(pos)) * 3
        intent = rng.integers(0, 5, len(pos))
        expected = np.zeros((len(pos), 7, 7), dtype=np.uint8)
        for i, (pr, pc) in enumerate(pos):
            for j in range(len(pos)):
                if j == i:
                    continue
                qr, qc = pos[j] + DELTAS[intent[j]] if prio[j] > prio[i] else pos[j]
                if abs(qr - pr) <= 3 and abs(qc - pc) <= 3:
                    expected[i, qr - pr + 3, qc - pc + 3] = max(
                        expected[i, qr - pr + 3, qc - pc + 3], 1 + (prio[j] > prio[i])
                    )
        np.testing.assert_array_equal(priority_marks(_windows_by_loop(pos, 7), pos, prio, intent), expected)
    with pytest.raises(ValueError, match="intent must hold actions"):
        priority_marks(_windows_by_loop(pos, 7), pos, prio, intent + 5)


def test_controller_intents_are_the_first_choices_it_planned_with():
    core = make_core(None, None, None, {"map_size": 16, "num_agents": 6, "region_size": 16})
    obs = {**core.reset(seed=3), "position": core.positions()}
    moves = PIBTController(0)(obs)
    ctl = PIBTController(0)
    assert np.array_equal(ctl(obs), moves)  # exposing the ranking leaves the moves as they were
    prefs = distance_preferences(obs["heuristic"], obs["agents"])
    best = prefs[np.arange(6), ctl.intent]
    allowed = obs["action_mask"].astype(bool)
    allowed[:, 0] = True
    assert np.all(best == np.where(allowed, prefs, -np.inf).max(axis=1))  # a best allowed move each


def test_priority_marks_reject_bad_shapes():
    pos = np.array([[0, 0], [0, 1]])
    with pytest.raises(ValueError, match="agents must have shape"):
        priority_marks(np.zeros((3, 5, 5)), pos, np.zeros(2))
    with pytest.raises(ValueError, match="priority must have shape"):
        priority_marks(np.zeros((2, 5, 5)), pos, np.zeros(3))


def test_controller_exposes_the_priorities_it_planned_with():
    core = make_core(None, None, None, {"map_size": 16, "num_agents": 6, "region_size": 16})
    obs = core.reset(seed=3)
    ctl = PIBTController(0)
    ctl({**obs, "position": core.positions()})
    first = ctl.priority.copy()
    assert first.shape == (6,) and np.all((first >= 1) & (first < 2))  # 1 + fraction, none on its goal
    again = PIBTController(0)
    again({**obs, "position": core.positions()})
    np.testing.assert_array_equal(again.priority, first)  # seeded
