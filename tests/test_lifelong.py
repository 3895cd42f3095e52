"""Lifelong episodes (``on_goal="restart"``): seeded goal streams, goal-sequence files, goals reached
and throughput, the options level across goal changes, the batched core, and one-shot unchanged."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import mapf_regions_env
from mapf_regions_env.config import EnvConfig
from mapf_regions_env.controllers import GreedyController, HeuristicFollower, ShortestRoutePolicy
from mapf_regions_env.envs import OptionsJointEnv, PrimitiveJointEnv
from mapf_regions_env.envs.batched import PrimitiveVectorEnv
from mapf_regions_env.envs.batched_options import OptionsVectorEnv
from mapf_regions_env.envs.options import options_observation
from mapf_regions_env.evaluate import main as evaluate_main
from mapf_regions_env.goal_files import GoalSequences, read_goal_file, write_goal_file
from mapf_regions_env.goal_streams import SeededGoals
from mapf_regions_env.instances import Instance, generate_instance
from mapf_regions_env.movingai import save_movingai
from mapf_regions_env.observations import RegionObserver

GOLDEN = Path(__file__).parent / "golden"
RIGHT, LEFT, STAY = 4, 3, 0


def corridor(length: int = 5) -> np.ndarray:
    return np.zeros((1, length), dtype=bool)


def shuttle(goals: int, length: int = 5) -> GoalSequences:
    """One agent at x = 0 whose goals alternate between the corridor's two ends."""
    ends = [[0, length - 1], [0, 0]]
    return GoalSequences(1, length, np.array([[0, 0]]), (np.array([ends[k % 2] for k in range(goals)]),))


def goal_trace(env, steps: int, actions) -> list[list[int]]:
    """Each agent's goals in the order it was given them (its first goal included)."""
    sim = env.core.sim
    seen = [[int(g)] for g in sim.goal]
    obs = env.core.observe()
    for _ in range(steps):
        env.step(actions(obs))
        obs = env.core.observe()
        for a, g in enumerate(sim.goal.tolist()):
            if seen[a][-1] != g:
                seen[a].append(g)
    return seen


# ------------------------------------------------------------------ options
def test_on_goal_is_checked_and_passes_through_the_facades():
    with pytest.raises(ValueError, match="on_goal must be one of \\('stay', 'restart'\\), got 'forever'"):
        EnvConfig(on_goal="forever").resolve(None)
    with pytest.raises(ValueError, match="goal_sequences needs on_goal='restart'"):
        PrimitiveJointEnv(instance=shuttle(2).instance(corridor()), goal_sequences=shuttle(2))
    with pytest.raises(ValueError, match="goal_sequences needs a fixed instance"):
        PrimitiveJointEnv(map_size=20, num_agents=2, on_goal="restart", goal_sequences=shuttle(2))
    env = mapf_regions_env.parallel_env(map_size=20, num_agents=4, on_goal="restart", max_cycles=30)
    assert env.core.config.on_goal == "restart" and env.core.lifelong
    env.reset(seed=0)
    for _ in range(30):
        _, _, term, trunc, _ = env.step({a: 0 for a in env.agents})
    assert not any(term.values()) and all(trunc.values())  # truncation at the limit, never success
    options = mapf_regions_env.parallel_env(level="options", map_size=20, num_agents=4, on_goal="restart")
    assert options.core.lifelong


# ------------------------------------------------------------------ seeded streams
def test_seeded_stream_is_reproducible_and_each_agents_own():
    inst = generate_instance(20, 4, seed=1)
    here = np.array([inst.starts[0, 0] * 20 + inst.starts[0, 1]])
    alone, mixed = SeededGoals(inst, seed=9), SeededGoals(inst, seed=9)
    draws_alone, draws_mixed = [], []
    for _ in range(30):
        draws_alone.append(int(alone.arrive(np.array([0]), here)[1][0]))
        mixed.arrive(np.array([1, 2]), here)  # other agents' progress in between
        draws_mixed.append(int(mixed.arrive(np.array([0]), here)[1][0]))
    assert draws_alone == draws_mixed
    assert draws_alone != [
        int(SeededGoals(inst, seed=10).arrive(np.array([0]), here)[1][0]) for _ in range(30)
    ]
    free = np.flatnonzero(~inst.obstacles.ravel())
    labels = inst.components.ravel()
    assert np.isin(draws_alone, free).all() and here[0] not in draws_alone
    assert (labels[draws_alone] == labels[here[0]]).all()


def test_agent_zeros_goals_do_not_depend_on_the_others_moving():
    inst = Instance(np.zeros((12, 12), dtype=bool), np.array([[0, 0], [11, 11]]), np.array([[5, 5], [0, 11]]))
    follow = HeuristicFollower()

    def moving(obs):
        return follow(obs)

    def others_stay(obs):
        a = follow(obs)
        a[1] = STAY
        return a

    runs = []
    for actions in (moving, others_stay, moving):
        env = PrimitiveJointEnv(instance=inst, on_goal="restart", region_size=4, max_episode_steps=200)
        env.reset(seed=3)
        runs.append(goal_trace(env, 150, actions))
    assert runs[0] == runs[2]  # reproducible per seed
    assert len(runs[0][0]) >= 4 and len(runs[1][1]) == 1  # agent 1 never arrives when it stays
    n = min(len(runs[0][0]), len(runs[1][0]))
    assert runs[0][0][:n] == runs[1][0][:n]


# ------------------------------------------------------------------ goal files
def test_goal_file_round_trip(tmp_path):
    inst = generate_instance(20, 3, seed=2)
    rng = np.random.default_rng(0)
    free = np.argwhere(~inst.obstacles)
    goals = tuple(np.concatenate([g[None], free[rng.choice(len(free), 4)]]) for g in inst.goals)
    goals = tuple(np.array([c for k, c in enumerate(g) if k == 0 or (c != g[k - 1]).any()]) for g in goals)
    seq = GoalSequences(20, 20, inst.starts.copy(), goals)
    write_goal_file(tmp_path / "tasks.txt", seq)
    text = (tmp_path / "tasks.txt").read_text().splitlines()
    assert text[:4] == ["type goal-sequences", "height 20", "width 20", "agents 3"]
    sx, sy = inst.starts[0, 1], inst.starts[0, 0]
    assert text[4].startswith(f"{sx} {sy} : {inst.goals[0, 1]} {inst.goals[0, 0]}")  # x = column first
    back = read_goal_file(tmp_path / "tasks.txt", inst.obstacles, num_agents=3)
    assert np.array_equal(back.starts, seq.starts)
    assert all(np.array_equal(a, b) for a, b in zip(back.goals, seq.goals))
    assert back.instance(inst.obstacles) == inst


@pytest.mark.parametrize(
    "body, message",
    [
        ("agents 1\n0 0 : 9 0\n", "agent 0 goal 1 \\(x=9, y=0\\) is off the 1x5 map"),
        ("agents 1\n0 0 : 2 0\n", "agent 0 goal 1 \\(x=2, y=0\\) is blocked"),
        ("agents 1\n0 0 : 1 0 1 0\n", "agent 0 goal 2 \\(x=1, y=0\\) repeats the cell before it"),
        ("agents 2\n0 0 : 4 0\n", "agents 2 in the header, but 1 agent lines"),
        ("agents 1\n0 0 :\n", "an agent needs at least one goal"),
        ("agents 1\n0 0 : 4\n", "cells must be integer x y pairs"),
    ],
)
def test_bad_goal_files_are_refused(tmp_path, body, message):
    blocked = corridor()
    blocked[0, 2] = True
    path = tmp_path / "bad.txt"
    path.write_text("# a comment\ntype goal-sequences\nheight 1\nwidth 5\n" + body)
    with pytest.raises(ValueError, match=message):
        read_goal_file(path, blocked)


def test_wrong_agent_count_and_mismatched_instance_are_refused(tmp_path):
    path = tmp_path / "one.txt"
    write_goal_file(path, shuttle(3))
    with pytest.raises(ValueError, match="holds 1 agents, expected 2"):
        read_goal_file(path, corridor(), num_agents=2)
    two = Instance(corridor(), np.array([[0, 0], [0, 2]]), np.array([[0, 4], [0, 3]]))
    with pytest.raises(ValueError, match="goal sequences hold 1 agents, the instance has 2"):
        PrimitiveJointEnv(instance=two, on_goal="restart", goal_sequences=str(path))
    other = Instance(corridor(), np.array([[0, 1]]), np.array([[0, 4]]))
    with pytest.raises(ValueError, match="agent 0's start \\(0, 0\\) differs from the instance's \\(0, 1\\)"):
        PrimitiveJointEnv(instance=other, on_goal="restart", goal_sequences=str(path))


# ------------------------------------------------------------------ throughput
def run_shuttle(goals: int, steps: int, from_file: Path | None = None, limit: int | None = None):
    seq = shuttle(goals)
    env = PrimitiveJointEnv(
        instance=seq.instance(corridor()),
        on_goal="restart",
        goal_sequences=str(from_file) if from_file else seq,
        max_episode_steps=limit or steps,
    )
    env.reset(seed=0)
    flags = []
    for t in range(steps):
        x = int(env.positions()[0, 1])
        goal = int(env.core.sim.goal[0])
        action = STAY if x == goal else (RIGHT if goal > x else LEFT)
        _, _, term, trunc, _ = env.step(np.array([action if t % 5 != 4 else STAY]))  # every 5th step: wait
        flags.append((term, trunc))
    return env, flags


def test_throughput_is_counted_exactly_on_a_shuttle(tmp_path):
    # 4 moves + 1 wait per leg: the goals are reached at steps 5, 9 (4 moves then wait at 10), ...
    env, flags = run_shuttle(goals=100, steps=40)
    assert flags[-1] == (False, True) and not any(term or trunc for term, trunc in flags[:-1])
    m = env.metrics()
    arrivals = [t for t in range(1, 41) if (t - (t - 1) // 5) % 4 == 0 and t % 5 != 0]
    assert m["goals_reached"] == len(arrivals) == 8
    assert m["throughput"] == 8 / 40 and m["throughput_per_agent"] == 8 / 40 and m["goals_per_agent"] == 8
    assert m["success"] == 0.0 and m["steps"] == 40
    # an exhausted file: its last goal counts once, the agent stays there
    write_goal_file(tmp_path / "three.txt", shuttle(3))
    env, _ = run_shuttle(goals=3, steps=30, from_file=tmp_path / "three.txt", limit=40)
    assert env.metrics()["goals_reached"] == 3 and env.core.sim.on_goal[0]
    assert int(env.positions()[0, 1]) == 4  # its third goal, the right end
    env.step(np.array([LEFT]))
    env.step(np.array([RIGHT]))  # off and back onto the last goal: no new goal reached
    assert env.metrics()["goals_reached"] == 3


def test_one_shot_metrics_keep_their_values_and_add_the_lifelong_ones():
    env = PrimitiveJointEnv(map_size=20, num_agents=4, max_episode_steps=60)
    obs, _ = env.reset(seed=4)
    ctl = GreedyController(seed=0)
    done = False
    while not done:
        obs, _, term, trunc, _ = env.step(ctl(obs))
        done = term or trunc
    m = env.metrics()
    on_goal = m["agents_on_goal"] * 4
    assert m["goals_reached"] == on_goal and m["throughput"] == on_goal / m["steps"]


# ------------------------------------------------------------------ options level
def test_options_decisions_and_durations_across_goal_changes():
    env = OptionsJointEnv(map_size=30, num_agents=12, on_goal="restart", max_episode_steps=150)
    obs, info = env.reset(seed=5)
    core = env.core
    clock = {"t": 0}
    env.options.on_primitive_step = lambda c: clock.__setitem__("t", clock["t"] + 1)
    decided_at = np.zeros(12, dtype=np.int64)
    meta = ShortestRoutePolicy(seed=0)
    changes = 0
    done = False
    while not done:
        deciding = info["needs_subgoal"].copy()
        decided_at[deciding] = clock["t"]
        goals = core.sim.goal.copy()
        obs, reward, term, trunc, info = env.step(meta(obs))
        done = term or trunc
        moved = core.sim.goal != goals
        changes += int(moved.sum())
        # a new goal ends the option at once, paid F for the arrival, with a fresh route
        assert info["needs_subgoal"][moved].all()
        assert (np.asarray(info["rewards"])[moved] == 1.0).all()
        ended = info["needs_subgoal"] | done
        assert (info["duration"][ended] == clock["t"] - decided_at[ended]).all()
        routes = core.routes
        assert (routes.goal_part == core.regions.cell_part[core.sim.goal]).all()
        assert (obs["action_mask"][:, 0] == (core.part == routes.goal_part)).all()
    assert changes >= 12 and not term and trunc


def test_options_observation_follows_a_new_goal_at_once():
    # an agent given a new goal stays in its region and part: its kept H~ must still be rebuilt
    env = OptionsJointEnv(map_size=30, num_agents=12, on_goal="restart", max_episode_steps=150)
    obs, info = env.reset(seed=5)
    core, meta = env.core, ShortestRoutePolicy(seed=0)
    changes, done = 0, False
    while not done:
        goals = core.sim.goal.copy()
        obs, _, term, trunc, info = env.step(meta(obs))
        done = term or trunc
        fresh = options_observation(core, RegionObserver(core.regions, 5))
        changes += int((core.sim.goal != goals).sum())
        for key in ("heuristic", "off_map", "action_mask"):
            np.testing.assert_array_equal(obs[key], fresh[key])
    assert changes >= 12


# ------------------------------------------------------------------ batched core
@pytest.mark.parametrize("cache_mb", [64.0, 0.8])  # 0.8: the caches evict old goals' maps
def test_batched_core_matches_single_envs(cache_mb):
    opts = dict(
        map_size=40, num_agents=24, on_goal="restart", max_episode_steps=120, heuristic_cache_mb=cache_mb
    )
    vec = PrimitiveVectorEnv(num_envs=2, **opts)
    singles = [PrimitiveJointEnv(**opts) for _ in range(2)]
    vobs, _ = vec.reset(seed=5)
    sobs = [env.reset(seed=5 + i)[0] for i, env in enumerate(singles)]
    controllers = [GreedyController(seed=i) for i in range(2)]
    for _ in range(120):
        actions = np.stack([c(o) for c, o in zip(controllers, sobs)])
        vobs, vreward, vterm, vtrunc, vinfo = vec.step(actions)
        for i, env in enumerate(singles):
            sobs[i], reward, term, trunc, _ = env.step(actions[i])
            assert all(np.array_equal(sobs[i][k], vobs[k][i]) for k in sobs[i])
            assert reward == vreward[i] and (term, trunc) == (vterm[i], vtrunc[i])
    assert vtrunc.all()
    for key in ("goals_reached", "throughput", "collisions_agents"):
        assert list(vinfo["metrics"][key]) == [env.metrics()[key] for env in singles]
    assert min(env.metrics()["goals_reached"] for env in singles) >= 48
    if cache_mb < 1:
        assert sum(c.cache.stats["evictions"] for c in vec.core.cores) > 0


def test_batched_options_level_matches_single_envs():
    opts = dict(map_size=40, num_agents=16, on_goal="restart", max_episode_steps=80)
    vec = OptionsVectorEnv(num_envs=2, **opts)
    singles = [OptionsJointEnv(**opts) for _ in range(2)]
    vobs, _ = vec.reset(seed=7)
    sobs = [env.reset(seed=7 + i)[0] for i, env in enumerate(singles)]
    metas = [ShortestRoutePolicy(seed=i) for i in range(2)]
    for _ in range(100):
        actions = np.stack([m(o) for m, o in zip(metas, sobs)])
        vobs, _, vterm, vtrunc, vinfo = vec.step(actions)
        for i, env in enumerate(singles):
            sobs[i], _, term, trunc, info = env.step(actions[i])
            assert all(np.array_equal(sobs[i][k], vobs[k][i]) for k in sobs[i])
            assert np.array_equal(info["duration"], vinfo["duration"][i])
            assert (term, trunc) == (vterm[i], vtrunc[i])
        if vterm.any() or vtrunc.any():
            break
    assert vtrunc.any() and not vterm.any()
    for i in np.flatnonzero(vtrunc):
        assert vinfo["metrics"]["goals_reached"][i] == singles[i].metrics()["goals_reached"] > 0


# ------------------------------------------------------------------ one-shot unchanged, harness
def test_stay_replays_the_golden_traces():
    spec = importlib.util.spec_from_file_location("golden_record", GOLDEN / "record.py")
    record = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(record)
    cases = {
        "primitive_40_greedy": lambda: record.primitive_joint("greedy", 3, on_goal="stay", **record.T40),
        "options_40_greedy": lambda: record.options_joint(None, 13, on_goal="stay", **record.T40),
    }
    for name, run in cases.items():
        stored, now = np.load(GOLDEN / f"{name}.npz"), run()
        for key in stored.files:
            assert np.array_equal(stored[key], now[key], equal_nan=True), (name, key)


def test_harness_writes_lifelong_rows_and_a_throughput_summary(tmp_path):
    args = ["--policy", "pibt", "--map-size", "20", "--num-agents", "6", "--cases", "2"]
    args += ["--on-goal", "restart", "--max-episode-steps", "40", "--out", str(tmp_path), "--no-progress"]
    rows = evaluate_main(args)
    assert [r["steps"] for r in rows] == [40.0, 40.0]
    assert all(r["throughput"] == r["goals_reached"] / 40 and r["goals_reached"] > 0 for r in rows)
    summary = (tmp_path / "summary.md").read_text()
    assert summary.startswith("| scale | model | cases | steps | throughput |")
    mean = np.mean([r["throughput"] for r in rows])
    assert f"| 20x20/6 | pibt | 2 | 40 | {mean:.3f} |" in summary
    header = (tmp_path / "results.csv").read_text().splitlines()[0]
    assert "throughput_per_agent" in header and "goals_per_agent" in header


def test_harness_replays_a_goal_file_on_its_map(tmp_path, capsys):
    """``--goal-file F --map M``: one lifelong case whose agents start where F says and get F's goals
    in turn; two agents on an open 8x8 map with three goals each reach all six, then stay. A goal on a
    blocked cell, or a file without its map, fails before any episode with a one-line error."""
    free = np.zeros((8, 8), dtype=bool)
    seq = GoalSequences(
        8,
        8,
        np.array([[0, 0], [7, 0]]),
        (np.array([[0, 7], [0, 0], [3, 3]]), np.array([[7, 7], [7, 0], [4, 4]])),
    )
    save_movingai(seq.instance(free), tmp_path / "open.map", tmp_path / "unused.scen")
    write_goal_file(tmp_path / "tasks.txt", seq)
    args = [
        "--policy",
        "pibt",
        "--map",
        str(tmp_path / "open.map"),
        "--goal-file",
        str(tmp_path / "tasks.txt"),
    ]
    rows = evaluate_main(
        [*args, "--max-episode-steps", "60", "--out", str(tmp_path / "run"), "--no-progress"]
    )
    assert len(rows) == 1 and rows[0]["scale"] == "open/2" and rows[0]["steps"] == 60.0
    assert rows[0]["goals_reached"] == 6 and rows[0]["throughput"] == 6 / 60
    assert (
        (tmp_path / "run" / "summary.md")
        .read_text()
        .startswith("| scale | model | cases | steps | throughput |")
    )
    blocked = free.copy()
    blocked[3, 3] = True
    save_movingai(
        Instance(blocked, seq.starts, np.array([[0, 7], [7, 7]])), tmp_path / "wall.map", tmp_path / "w.scen"
    )
    for argv, message in (
        (
            ["--map", str(tmp_path / "wall.map"), "--goal-file", str(tmp_path / "tasks.txt")],
            "agent 0 goal 3 (x=3, y=3) is blocked",
        ),
        (["--goal-file", str(tmp_path / "tasks.txt")], "--goal-file and --map go together"),
        (["--map", str(tmp_path / "open.map"), "--goal-file", str(tmp_path / "nope.txt")], "is not a file"),
    ):
        with pytest.raises(SystemExit) as exc:
            evaluate_main([*argv, "--out", str(tmp_path / "bad")])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
