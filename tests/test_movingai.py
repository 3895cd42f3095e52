"""MovingAI `.map`/`.scen` reading and writing, checked against real benchmark files and by round trip."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest

from mapf_regions_env.graph import bfs_lengths, grid_graph
from mapf_regions_env.instances import Instance, generate_instance
from mapf_regions_env.movingai import load_movingai, read_map, read_scen, save_movingai

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "movingai"
needs_data = pytest.mark.skipif(
    not DATA.is_dir(), reason=f"MovingAI benchmark files not found at {DATA} (shared/ next to the repo)"
)

# name -> (height, width, first scen line's (start_x, start_y, goal_x, goal_y), read by hand)
REAL = {
    "random-32-32-20": (32, 32, (5, 16, 31, 24)),
    "random-64-64-20": (64, 64, (63, 44, 39, 18)),
    "warehouse-10-20-10-2-1": (63, 161, (143, 57, 10, 16)),
    "den520d": (257, 256, (228, 115, 123, 167)),
}


def raw_blocked_count(path: Path) -> int:
    """Count blocked characters straight from the file text: everything but '.' and 'G' after 'map'."""
    rows = path.read_text().splitlines()[4:]
    return sum(len(row) - row.count(".") - row.count("G") for row in rows)


def plain_bfs(obstacles: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> int:
    """An independent 4-connected BFS in plain Python; -1 if unreachable."""
    h, w = obstacles.shape
    dist = {start: 0}
    queue = collections.deque([start])
    while queue:
        r, c = queue.popleft()
        if (r, c) == goal:
            return dist[(r, c)]
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nr < h and 0 <= nc < w and not obstacles[nr, nc] and (nr, nc) not in dist:
                dist[(nr, nc)] = dist[(r, c)] + 1
                queue.append((nr, nc))
    return -1


# ---------------------------------------------------------------- real benchmark files


@needs_data
@pytest.mark.parametrize("name", sorted(REAL))
def test_real_map_and_scen(name: str) -> None:
    h, w, (sx, sy, gx, gy) = REAL[name]
    map_path, scen_path = DATA / f"{name}.map", DATA / f"{name}-random-1.scen"
    obstacles = read_map(map_path)
    assert obstacles.shape == (h, w)
    assert obstacles.dtype == bool
    assert int(obstacles.sum()) == raw_blocked_count(map_path)

    scen = read_scen(scen_path)
    raw_lines = scen_path.read_text().splitlines()[1:]
    assert len(scen) == len(raw_lines)
    assert set(scen.map_names) == {f"{name}.map"}
    assert (scen.widths == w).all() and (scen.heights == h).all()
    assert scen.starts[0].tolist() == [sy, sx]  # (row, col) = (y, x)
    assert scen.goals[0].tolist() == [gy, gx]
    assert scen.optimal_lengths[0] == pytest.approx(float(raw_lines[0].split("\t")[8]))

    inst = load_movingai(map_path, scen_path)
    assert inst.num_agents == len(raw_lines)
    assert inst.name == f"{name}-random-1-k{len(raw_lines)}"
    assert inst.starts[0].tolist() == [sy, sx]
    assert inst.goals[0].tolist() == [gy, gx]
    assert np.array_equal(inst.obstacles, obstacles)


@needs_data
def test_den312d_map_only() -> None:
    obstacles = read_map(DATA / "den312d.map")
    assert obstacles.shape == (81, 65)
    assert int(obstacles.sum()) == raw_blocked_count(DATA / "den312d.map")


@needs_data
@pytest.mark.parametrize("k", [1, 7, 100])
def test_k_agents_take_the_first_k_lines(k: int) -> None:
    scen_path = DATA / "random-32-32-20-random-1.scen"
    inst = load_movingai(DATA / "random-32-32-20.map", scen_path, num_agents=k)
    assert inst.num_agents == k
    assert inst.name == f"random-32-32-20-random-1-k{k}"
    fields = [line.split("\t") for line in scen_path.read_text().splitlines()[1 : k + 1]]
    starts = [[int(f[5]), int(f[4])] for f in fields]
    goals = [[int(f[7]), int(f[6])] for f in fields]
    assert inst.starts.tolist() == starts
    assert inst.goals.tolist() == goals


@needs_data
@pytest.mark.parametrize("name", sorted(REAL))
def test_bfs_length_brackets_octile_optimum(name: str) -> None:
    """Octile length <= 4-connected length <= sqrt(2) * octile length (each diagonal step -> 2 moves)."""
    k = 50 if name == "random-32-32-20" else 20
    inst = load_movingai(DATA / f"{name}.map", DATA / f"{name}-random-1.scen", num_agents=k)
    octile = read_scen(DATA / f"{name}-random-1.scen").optimal_lengths[:k]
    ours = bfs_lengths(inst.obstacles, inst.starts, inst.goals)
    assert (ours >= np.floor(octile)).all()
    assert (ours >= octile - 1e-6).all()
    assert (ours <= np.sqrt(2) * octile + 1e-6).all()


@needs_data
def test_real_instance_round_trip(tmp_path: Path) -> None:
    inst = load_movingai(
        DATA / "warehouse-10-20-10-2-1.map", DATA / "warehouse-10-20-10-2-1-random-1.scen", 30
    )
    save_movingai(inst, tmp_path / "w.map", tmp_path / "w.scen")
    back = load_movingai(tmp_path / "w.map", tmp_path / "w.scen")
    assert back == inst
    octile = read_scen(DATA / "warehouse-10-20-10-2-1-random-1.scen").optimal_lengths[:30]
    assert (read_scen(tmp_path / "w.scen").optimal_lengths >= octile - 1e-6).all()


# ---------------------------------------------------------------- round trip


def test_round_trip_generated(tmp_path: Path) -> None:
    inst = generate_instance(map_size=(20, 30), num_agents=10, seed=0)
    map_path, scen_path = tmp_path / "gen.map", tmp_path / "gen-random-1.scen"
    save_movingai(inst, map_path, scen_path)
    back = load_movingai(map_path, scen_path)
    assert back == inst
    assert back.shape == (20, 30)
    assert back.name == "gen-random-1-k10"

    lines = map_path.read_text().splitlines()
    assert lines[:4] == ["type octile", "height 20", "width 30", "map"]
    assert len(lines) == 24 and set("".join(lines[4:])) <= {"@", "."}
    assert sum(row.count("@") for row in lines[4:]) == int(inst.obstacles.sum())

    scen_lines = scen_path.read_text().splitlines()
    assert scen_lines[0] == "version 1"
    for i, line in enumerate(scen_lines[1:]):
        f = line.split("\t")
        assert len(f) == 9
        assert f[:4] == ["0", "gen.map", "30", "20"]
        (sr, sc), (gr, gc) = inst.starts[i].tolist(), inst.goals[i].tolist()
        assert [int(v) for v in f[4:8]] == [sc, sr, gc, gr]
        assert int(f[8]) == plain_bfs(inst.obstacles, (sr, sc), (gr, gc))


def test_round_trip_is_byte_stable_and_atomic(tmp_path: Path) -> None:
    inst = generate_instance(map_size=(12, 9), num_agents=25, seed=3)
    save_movingai(inst, tmp_path / "a.map", tmp_path / "a.scen", map_name="custom.map")
    scen = read_scen(tmp_path / "a.scen")
    assert scen.buckets.tolist() == [i // 10 for i in range(25)]
    assert set(scen.map_names) == {"custom.map"}
    first = (tmp_path / "a.map").read_bytes(), (tmp_path / "a.scen").read_bytes()
    # Overwrite in place from the loaded copy: same bytes, and no temp files left behind.
    save_movingai(
        load_movingai(tmp_path / "a.map", tmp_path / "a.scen"),
        tmp_path / "a.map",
        tmp_path / "a.scen",
        map_name="custom.map",
    )
    assert ((tmp_path / "a.map").read_bytes(), (tmp_path / "a.scen").read_bytes()) == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.map", "a.scen"]


def test_free_and_blocked_characters(tmp_path: Path) -> None:
    (tmp_path / "m.map").write_text("type octile\nheight 2\nwidth 4\nmap\n.G@O\nTWS.\n\n")
    assert read_map(tmp_path / "m.map").tolist() == [[False, False, True, True], [True, True, True, False]]


def test_crlf_and_version_1_0_and_spaces(tmp_path: Path) -> None:
    (tmp_path / "m.map").write_bytes(b"type octile\r\nheight 1\r\nwidth 3\r\nmap\r\n...\r\n")
    (tmp_path / "m.scen").write_text("version 1.0\n0 m.map 3 1 0 0 2 0 2\n")
    inst = load_movingai(tmp_path / "m.map", tmp_path / "m.scen")
    assert inst.starts.tolist() == [[0, 0]] and inst.goals.tolist() == [[0, 2]]


def test_graph_helpers() -> None:
    obstacles = np.array([[0, 0, 1], [0, 1, 0], [0, 0, 0]], dtype=bool)
    g = grid_graph(obstacles)
    assert g.shape == (9, 9)
    assert (g != g.T).nnz == 0
    # free cells 0,1,3,5,6,7,8: edges 0-1, 0-3, 3-6, 6-7, 7-8, 5-8
    assert g.nnz == 2 * 6
    assert bfs_lengths(obstacles, [[0, 1], [0, 0]], [[1, 2], [0, 0]]).tolist() == [6, 0]
    with pytest.raises(ValueError, match="unreachable"):
        bfs_lengths(np.array([[0, 1, 0]], dtype=bool), [[0, 0]], [[0, 2]])
    with pytest.raises(ValueError, match="on an obstacle"):
        bfs_lengths(obstacles, [[0, 2]], [[0, 0]])


def test_bfs_lengths_match_plain_bfs_on_random_maps() -> None:
    for seed in range(5):
        inst = generate_instance(map_size=(15, 17), num_agents=12, obstacle_density=0.3, seed=seed)
        expected = [
            plain_bfs(inst.obstacles, tuple(s), tuple(g))
            for s, g in zip(inst.starts.tolist(), inst.goals.tolist())
        ]
        assert bfs_lengths(inst.obstacles, inst.starts, inst.goals).tolist() == expected


# ---------------------------------------------------------------- malformed input

GOOD_HEADER = "type octile\nheight 2\nwidth 3\nmap\n"
GOOD_MAP = GOOD_HEADER + "...\n.@.\n"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r"line 1: missing 'type'"),
        ("height 2\nwidth 3\nmap\n...\n...\n", r"line 1: expected the 'type' header"),
        ("type tile\nheight 2\nwidth 3\nmap\n...\n...\n", r"line 1: type must be 'octile'"),
        ("type octile\n", r"line 2: missing 'height'"),
        ("type octile\nwidth 3\nheight 2\nmap\n...\n...\n", r"line 2: expected the 'height' header"),
        ("type octile\nheight two\nwidth 3\nmap\n", r"line 2: height must be a positive integer, got 'two'"),
        ("type octile\nheight 2.5\nwidth 3\nmap\n", r"height must be a positive integer, got '2.5'"),
        ("type octile\nheight 0\nwidth 3\nmap\n", r"line 2: height must be a positive integer, got 0"),
        ("type octile\nheight\nwidth 3\nmap\n", r"line 2: expected 'height <H>'"),
        ("type octile\nheight 2\nwidth -3\nmap\n", r"line 3: width must be a positive integer, got -3"),
        ("type octile\nheight 2\nwidth x\nmap\n", r"line 3: width must be a positive integer"),
        ("type octile\nheight 2\n", r"line 3: missing 'width'"),
        ("type octile\nheight 2\nwidth 3\n", r"line 4: missing 'map'"),
        ("type octile\nheight 2\nwidth 3\ngrid\n...\n...\n", r"line 4: expected the 'map' header"),
        (GOOD_HEADER + "...\n..\n", r"line 6: map row 1 has 2 chars, expected width 3"),
        (GOOD_HEADER + "....\n...\n", r"map row 0 has 4 chars, expected width 3"),
        (GOOD_HEADER + "...\n", r"expected 2 map rows \(height 2\), found 1"),
        (GOOD_HEADER + "...\n...\n...\n", r"line 7: more map rows than height 2"),
    ],
)
def test_malformed_map(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.map"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_map(path)
    assert "bad.map" in str(info.value)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r"line 1: missing version line"),
        ("version 2\n0\tm.map\t3\t2\t0\t0\t2\t0\t2\n", r"line 1: bad version line"),
        ("0\tm.map\t3\t2\t0\t0\t2\t0\t2\n", r"line 1: bad version line"),
        ("version 1\n", r"no agent lines"),
        ("version 1\n0\tm.map\t3\t2\t0\t0\t2\t0\n", r"line 2: expected 9 tab-separated fields .* got 8"),
        ("version 1\n0\tm.map\t3\t2\t0\t0\t2\t0\t2\t7\n", r"line 2: expected 9 .* got 10"),
        (
            "version 1\n0\tm.map\t3\t2\t0\t0\t2\t0\t2\n0\tm.map\t3\t2\t0.5\t0\t2\t1\t2\n",
            r"line 3: field start_x must be an integer, got '0.5'",
        ),
        ("version 1\n0\tm.map\t3\t2\t0\t0\t2\tq\t2\n", r"line 2: field goal_y must be an integer"),
        ("version 1\nb\tm.map\t3\t2\t0\t0\t2\t0\t2\n", r"field bucket must be an integer"),
        ("version 1\n0\tm.map\tw\t2\t0\t0\t2\t0\t2\n", r"field width must be an integer"),
        ("version 1\n0\tm.map\t3\t2\t0\t0\t2\t0\tlong\n", r"field optimal_length must be a number"),
    ],
)
def test_malformed_scen(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.scen"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_scen(path)
    assert "bad.scen" in str(info.value)


def scen_line(sx: int, sy: int, gx: int, gy: int, width: int = 3, height: int = 2) -> str:
    return f"0\tm.map\t{width}\t{height}\t{sx}\t{sy}\t{gx}\t{gy}\t2\n"


@pytest.mark.parametrize(
    ("lines", "match"),
    [
        (
            [scen_line(0, 0, 2, 0), scen_line(3, 0, 2, 1)],
            r"line 3 \(agent 1\): start \(x=3, y=0\) is outside",
        ),
        ([scen_line(0, 0, 2, 0), scen_line(0, 1, 2, 2)], r"line 3 \(agent 1\): goal \(x=2, y=2\) is outside"),
        ([scen_line(-1, 0, 2, 0)], r"line 2 \(agent 0\): start \(x=-1, y=0\) is outside"),
        ([scen_line(0, 0, 2, 0, width=4)], r"line 2 \(agent 0\): width 4 / height 2 do not match the map"),
        ([scen_line(0, 0, 2, 0, height=3)], r"width 3 / height 3 do not match .*width 3, height 2"),
        ([scen_line(1, 1, 2, 0)], r"starts\[0\] = .*1.*1.* is on an obstacle"),  # from Instance
        ([scen_line(0, 0, 2, 0), scen_line(0, 1, 2, 0)], r"duplicate goals"),  # from Instance
    ],
)
def test_scen_does_not_fit_map(tmp_path: Path, lines: list[str], match: str) -> None:
    (tmp_path / "m.map").write_text(GOOD_MAP)
    (tmp_path / "m.scen").write_text("version 1\n" + "".join(lines))
    with pytest.raises(ValueError, match=match):
        load_movingai(tmp_path / "m.map", tmp_path / "m.scen")


def test_unreachable_goal_from_instance(tmp_path: Path) -> None:
    (tmp_path / "m.map").write_text("type octile\nheight 1\nwidth 3\nmap\n.@.\n")
    (tmp_path / "m.scen").write_text("version 1\n" + scen_line(0, 0, 2, 0, width=3, height=1))
    with pytest.raises(ValueError, match="unreachable"):
        load_movingai(tmp_path / "m.map", tmp_path / "m.scen")


@pytest.mark.parametrize("k", [0, -1, 3, True, 1.5])
def test_bad_num_agents(tmp_path: Path, k: object) -> None:
    (tmp_path / "m.map").write_text(GOOD_MAP)
    (tmp_path / "m.scen").write_text("version 1\n" + scen_line(0, 0, 2, 0) + scen_line(0, 1, 2, 1))
    with pytest.raises(ValueError, match="num_agents"):
        load_movingai(tmp_path / "m.map", tmp_path / "m.scen", num_agents=k)  # type: ignore[arg-type]
    assert load_movingai(tmp_path / "m.map", tmp_path / "m.scen", num_agents=2).num_agents == 2


def test_missing_files(tmp_path: Path) -> None:
    (tmp_path / "m.map").write_text(GOOD_MAP)
    with pytest.raises(FileNotFoundError):
        read_map(tmp_path / "nope.map")
    with pytest.raises(FileNotFoundError):
        load_movingai(tmp_path / "m.map", tmp_path / "nope.scen")


def test_save_rejects_bad_map_name(tmp_path: Path) -> None:
    inst = Instance(obstacles=np.zeros((2, 2), bool), starts=[[0, 0]], goals=[[1, 1]])
    with pytest.raises(ValueError, match="map_name"):
        save_movingai(inst, tmp_path / "a.map", tmp_path / "a.scen", map_name="a\tb.map")
    assert list(tmp_path.iterdir()) == []
