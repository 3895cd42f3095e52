"""The evaluation harness: CSV rows, summary, workers parity, MovingAI folders, recordings, errors."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mapf_regions_env import evaluate
from mapf_regions_env.controllers import GreedyController, ShortestRoutePolicy
from mapf_regions_env.evaluate import METRICS, main

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "movingai"


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_cli_writes_rows_and_summary_with_the_paper_beside(tmp_path):
    main(["--scales", "40,80", "--cases", "2,1", "--out", str(tmp_path), "--no-progress"])
    rows = read_rows(tmp_path / "results.csv")
    assert [r["scale"] for r in rows] == ["40x40/8", "40x40/8", "80x80/32"]
    assert [r["seed"] for r in rows] == ["0", "1", "0"]
    assert set(METRICS) <= set(rows[0]) and float(rows[0]["wall_s"]) > 0
    for r in rows:
        assert float(r["average_steps_lb"]) <= float(r["average_steps"]) <= float(r["steps"])
    summary = (tmp_path / "summary.md").read_text()
    assert "| 40x40/8 | greedy (ours) | 2 |" in summary
    assert "| 80x80/32 | HELSA (paper) | 100 | 1.0 | 65.85 | 136.17 | 0.54 | 0.0 |" in summary


def test_same_rows_with_one_or_two_workers():
    cases = evaluate.table_i_cases([40], 3, seed=7)
    one = evaluate.evaluate(cases, "congestion", workers=1, progress=False)
    two = evaluate.evaluate(cases, "congestion", workers=2, progress=False)
    for a, b in zip(one, two):
        a.pop("wall_s"), b.pop("wall_s")
        assert a == b


def test_generated_cases_match_the_environment_seeding():
    from mapf_regions_env import generate_instance

    row = evaluate.run_case(evaluate.table_i_cases([40], 1, seed=4)[0], "greedy", {})
    inst = generate_instance(40, 8, seed=4)
    from mapf_regions_env.simulator import Simulator

    lb = Simulator(inst).lower_bounds()
    assert row["average_steps_lb"] == pytest.approx(lb.mean()) and row["makespan_lb"] == lb.max()


@pytest.mark.skipif(not DATA.exists(), reason=f"MovingAI files not found at {DATA}")
def test_movingai_folder(tmp_path):
    folder = tmp_path / "maps"
    folder.mkdir()
    for name in ("random-32-32-20.map", "random-32-32-20-random-1.scen"):
        shutil.copy(DATA / name, folder / name)
    main(
        [
            "--instances",
            str(folder),
            "--num-agents",
            "12",
            "--region-size",
            "8",
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    (row,) = read_rows(tmp_path / "o" / "results.csv")
    assert (
        row["scale"] == "random-32-32-20/12"
        and row["num_agents"] == "12"
        and row["case"] == "random-32-32-20-random-1"
    )
    assert row["map_height"] == "32" and float(row["steps"]) <= 205  # 6.4 x 32
    (folder / "random-32-32-20.map").unlink()
    with pytest.raises(SystemExit):
        main(["--instances", str(folder), "--out", str(tmp_path / "o2")])


@pytest.mark.skipif(not DATA.exists(), reason=f"MovingAI files not found at {DATA}")
def test_instance_folder_summary_has_one_row_per_map_size_and_agents_or_benchmark_map(tmp_path):
    from mapf_regions_env import generate_instance, save_movingai

    folder = tmp_path / "maps"
    folder.mkdir()
    for k in range(3):  # our own files, one scale: one summary row, with the paper's rows beside it
        save_movingai(generate_instance(40, 8, seed=k), folder / f"inst{k}.map", folder / f"inst{k}.scen")
    shutil.copy(DATA / "random-32-32-20.map", folder)
    for k in (1, 2):  # a MovingAI benchmark map: grouped by its name
        shutil.copy(DATA / "random-32-32-20-random-1.scen", folder / f"random-32-32-20-random-{k}.scen")
    main(["--instances", str(folder), "--num-agents", "8", "--out", str(tmp_path / "o"), "--no-progress"])
    rows = read_rows(tmp_path / "o" / "results.csv")
    assert [(r["scale"], r["case"]) for r in rows] == [  # the per-case rows stay in the CSV
        ("40x40/8", "inst0"),
        ("40x40/8", "inst1"),
        ("40x40/8", "inst2"),
        ("random-32-32-20/8", "random-32-32-20-random-1"),
        ("random-32-32-20/8", "random-32-32-20-random-2"),
    ]
    lines = (tmp_path / "o" / "summary.md").read_text().splitlines()
    ours = [line for line in lines if "(ours)" in line]
    assert [line.split(" | ")[:3] for line in ours] == [
        ["| 40x40/8", "greedy (ours)", "3"],
        ["| random-32-32-20/8", "greedy (ours)", "2"],
    ]
    paper = [line for line in lines if "(paper)" in line]
    assert paper and all(line.startswith("| 40x40/8 |") for line in paper)  # once, for the size group
    sr = np.mean([float(r["success"]) for r in rows[:3]])
    assert ours[0].split(" | ")[3] == f"{sr:.2f}"


def test_recording_writes_an_animation_and_a_frame(tmp_path):
    evaluate.evaluate(
        evaluate.table_i_cases([40], 2, seed=0), "greedy", record=1, record_dir=tmp_path, progress=False
    )
    gif = tmp_path / "40x40_8_seed0.gif"
    assert gif.exists() and not (tmp_path / "40x40_8_seed1.gif").exists()
    with Image.open(gif) as im:
        assert im.n_frames > 5 and im.size == (640, 640)
    frame = np.asarray(Image.open(gif.with_suffix(".png")))
    assert frame.shape == (640, 640, 3)


def test_recording_as_mp4(tmp_path):
    import imageio.v3 as iio

    evaluate.evaluate(
        evaluate.table_i_cases([40], 1, seed=0),
        "greedy",
        record=1,
        record_dir=tmp_path,
        record_format="mp4",
        progress=False,
    )
    frames = iio.imread(tmp_path / "40x40_8_seed0.mp4")
    assert frames.ndim == 4 and frames.shape[1:] == (640, 640, 3) and len(frames) > 5


def test_user_policy_from_module(tmp_path, monkeypatch):
    (tmp_path / "my_policies.py").write_text(
        "from mapf_regions_env.controllers import GreedyController, ShortestRoutePolicy\n"
        "from mapf_regions_env.evaluate import Policy\n"
        "CALLS = []\n"
        "def make(seed):\n"
        "    CALLS.append(seed)\n"
        "    return Policy(ShortestRoutePolicy(seed), GreedyController(seed))\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    rows = evaluate.evaluate(evaluate.table_i_cases([40], 2, seed=3), "my_policies:make", progress=False)
    import my_policies

    assert my_policies.CALLS == [3, 4] and len(rows) == 2 and rows[0]["policy"] == "my_policies:make"


def _greedy_factory(seed, label="unused"):
    """A module-level (picklable) factory, as `functools.partial(load, path)` would be."""
    return evaluate.Policy(ShortestRoutePolicy(seed), GreedyController(seed))


class NamedFactory:
    name = "named"

    def __call__(self, seed):
        return _greedy_factory(seed)


def test_callable_policy_factory_with_workers():
    import functools

    cases = evaluate.table_i_cases([40], 2, seed=5)
    reference = evaluate.evaluate(cases, "greedy", progress=False)
    factory = functools.partial(_greedy_factory, label="x")
    for workers in (1, 2):
        rows = evaluate.evaluate(cases, factory, workers=workers, progress=False)
        assert [r["policy"] for r in rows] == ["_greedy_factory"] * 2
        for got, want in zip(rows, reference):
            assert {k: got[k] for k in METRICS} == {k: want[k] for k in METRICS}
    rows = evaluate.evaluate(cases[:1], NamedFactory(), progress=False)
    assert rows[0]["policy"] == "named"
    with pytest.raises(ValueError, match="callable factory"):
        evaluate.load_policy(42)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--policy", "nope"], "unknown policy 'nope'"),
        (["--policy", "no_such_module_xyz:make"], "cannot load policy 'no_such_module_xyz:make'"),
        (["--policy", "mapf_regions_env.controllers:nothing_here"], "cannot load policy"),
        (["--scales", "50"], "scale 50 is not in Table I"),
        (["--map-size", "50"], "--map-size needs --num-agents"),
        (["--instances", "/nonexistent/folder"], "is not a folder"),
        (["--scales", "40,80", "--cases", "1,2,3"], "3 counts for 2 scales"),
        (["--suite", "dense", "--instances", "/tmp"], "give one of --suite, --instances, not several"),
        (["--suite", "dense", "--cases", "0"], "cases must be a positive int, got 0"),
        (["--policy", "lacam", "--time-limit", "0"], "--time-limit must be > 0, got 0.0"),
        (["--reference", "/tmp/x.csv"], "--reference goes with --suite"),
        (["--suite", "dense", "--reference", "/nonexistent.csv"], "is not a file"),
        (["--families", "maze"], "--families goes with --suite"),
        (["--suite", "dense", "--families", "maze,rooms"], "suite 'dense' has no family 'rooms'"),
    ],
)
def test_bad_input(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "results.csv").exists()


def test_custom_scale(tmp_path):
    main(["--map-size", "30", "--num-agents", "6", "--cases", "2", "--out", str(tmp_path), "--no-progress"])
    rows = read_rows(tmp_path / "results.csv")
    assert [r["scale"] for r in rows] == ["30x30/6", "30x30/6"] and float(rows[0]["steps"]) <= 192


def test_dense_suite_cases_follow_the_protocol():
    cases = evaluate.suite_cases("dense", 3, seed=10)
    rows = [(c.scale, c.max_episode_steps) for c in cases[::3]]
    assert rows == [
        ("random-20x20/32", 128),
        ("random-20x20/64", 128),
        ("maze-21x21/32", 128),
        ("maze-21x21/64", 128),
        ("warehouse-33x46/128", 128),
        ("warehouse-33x46/192", 128),
        ("city-64x64/128", 256),
        ("city-64x64/256", 256),
    ]
    assert [c.seed for c in cases[:3]] == [10, 11, 12] and len(cases) == 24
    for case in cases[::3]:  # each case draws its family's instance, the same one every time
        inst = case.instance()
        assert inst.num_agents == case.num_agents and inst.shape == case.map_size
        assert inst == case.instance()
    with pytest.raises(ValueError, match="unknown suite 'sparse'"):
        evaluate.suite_cases("sparse")


def test_suite_rows_of_chosen_families():
    cases = evaluate.suite_cases("dense", 2, seed=5, families=["maze", "random"])
    assert [(c.scale, c.seed) for c in cases] == [
        ("random-20x20/32", 5),
        ("random-20x20/32", 6),
        ("random-20x20/64", 5),
        ("random-20x20/64", 6),
        ("maze-21x21/32", 5),
        ("maze-21x21/32", 6),
        ("maze-21x21/64", 5),
        ("maze-21x21/64", 6),
    ]
    full = evaluate.suite_cases("dense", 2, seed=5)
    assert [c for c in full if c.family == "maze"] == [c for c in cases if c.family == "maze"]


def test_suite_summary_cites_the_published_figures(tmp_path):
    rows = [
        {
            "policy": "pibt",
            "scale": "maze-20x20/64",
            "family": "maze",
            "num_agents": 64,
            "success": s,
            "agents_on_goal": g,
            "average_steps_ratio": 1.5,
            "makespan_ratio": 1.2,
            "collisions_agents": 0.0,
            "collisions_obstacles": 0.0,
            "wall_s": 0.5,
        }
        for s, g in ((1.0, 1.0), (0.0, 0.75))
    ]
    lines = evaluate.suite_summary_markdown(rows).splitlines()
    reference = [{**r, "seed": k, "success": 1.0, "average_steps": 10.0} for k, r in enumerate(rows)]
    for k, r in enumerate(rows):
        r.update(seed=k, average_steps=12.0)
    with_ref = evaluate.suite_summary_markdown(rows, reference).splitlines()
    assert "| wall s | SoC / ref | published CSR" in with_ref[0]
    assert "| 0.50 | 1.20 | 0.88 / 0.88" in with_ref[2]  # only case 0 is solved by both: 12 / 10
    assert "published CSR (LaCAM / MAPF-GPT-DDG-2M / MAPF-GPT-85M / SCRIMP / DCC)" in lines[0]
    assert lines[2] == (
        "| maze-20x20/64 | pibt | 2 | 0.50 | 0.88 | 1.50 | 1.20 | 0.0 | 0.0 | 0.50 | "
        "0.88 / 0.88 / 0.78 / 0.09 / 0.00 |"
    )


def test_lacam_through_the_harness_solves_what_pibt_does_not(tmp_path):
    """A dense maze row: the centralised plan replayed through the env, so the metrics are the env's."""
    cases = [c for c in evaluate.suite_cases("dense", 4, seed=0) if c.scale == "maze-21x21/64"]
    lacam = evaluate.evaluate(cases, "lacam", progress=False)
    pibt = evaluate.evaluate(cases, "pibt", {"region_size": "map"}, progress=False)
    assert all(r["success"] == 1.0 and r["agents_on_goal"] == 1.0 for r in lacam)
    assert all(r["collisions_agents"] == 0 and r["collisions_obstacles"] == 0 for r in lacam)
    assert all(r["family"] == "maze" for r in lacam)
    assert sum(r["success"] for r in lacam) > sum(r["success"] for r in pibt)
    for r in lacam:
        assert r["average_steps_lb"] <= r["average_steps"] and r["makespan"] <= 128


def test_suite_from_the_command_line(tmp_path):
    main(
        [
            "--suite",
            "dense",
            "--cases",
            "1",
            "--policy",
            "pibt",
            "--region-size",
            "map",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    rows = read_rows(tmp_path / "results.csv")
    assert [r["family"] for r in rows] == [
        "random",
        "random",
        "maze",
        "maze",
        "warehouse",
        "warehouse",
        "city",
        "city",
    ]
    summary = (tmp_path / "summary.md").read_text().splitlines()
    assert len(summary) == 2 + 8 and summary[2].startswith("| random-20x20/32 | pibt | 1 |")
    assert all(0.0 <= float(r["agents_on_goal"]) <= 1.0 for r in rows)


def test_leave_part_farther_from_the_command_line(tmp_path):
    """The flag reaches the env: the rows equal the harness's with the option set, and differ from
    the default's (on these cases the fence changes PIBT's moves)."""
    argv = ["--map-size", "20", "--num-agents", "40", "--cases", "2", "--policy", "pibt", "--no-progress"]
    main([*argv, "--out", str(tmp_path / "off")])
    main([*argv, "--leave-part-farther", "--out", str(tmp_path / "on")])
    cases = evaluate.table_i_cases([20], 2, seed=0, custom=(20, 40, None))
    want = evaluate.evaluate(cases, "pibt", {"leave_part_farther": True}, progress=False)
    got = read_rows(tmp_path / "on" / "results.csv")
    assert [float(r["average_steps"]) for r in got] == [r["average_steps"] for r in want]
    off = read_rows(tmp_path / "off" / "results.csv")
    assert [r["average_steps"] for r in off] != [r["average_steps"] for r in got]


def test_suite_families_from_the_command_line(tmp_path):
    argv = ["--suite", "dense", "--families", "random", "--cases", "1", "--seed", "7", "--policy", "pibt"]
    main([*argv, "--region-size", "map", "--out", str(tmp_path), "--no-progress"])
    rows = read_rows(tmp_path / "results.csv")
    assert [(r["scale"], r["seed"]) for r in rows] == [("random-20x20/32", "7"), ("random-20x20/64", "7")]
