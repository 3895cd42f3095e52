"""Benchmark map families (mapf_regions_env.maps) and their instances (family_instance)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy import ndimage

from conftest import plain_bfs
from mapf_regions_env import maps
from mapf_regions_env.instances import (
    FAMILIES,
    Instance,
    _goals_in_components,
    connected_components,
    family_instance,
    generate_instance,
)
from mapf_regions_env.movingai import load_movingai, read_map, save_movingai

# POGEMA's wfi_warehouse: '!' free, '@' start cells, '$' goal cells, '#' shelves.
_WFI_AISLE = "!" * 46
_WFI_BESIDE = "!@@!@@!" + "$$$$$$$$$$!" * 3 + "@@!@@!"
_WFI_SHELF = "!@@!@@!" + "##########!" * 3 + "@@!@@!"
WFI_WAREHOUSE = [_WFI_AISLE] + [_WFI_BESIDE, _WFI_SHELF, _WFI_BESIDE, _WFI_AISLE] * 8

# sha256 (first 16 hex) of obstacles + starts + goals bytes, recorded before family_instance existed.
GENERATE_INSTANCE_HASHES = {
    (40, 0): "afe6544bc4c6912b",
    (40, 1): "1f22ddfeb346eba2",
    (40, 2): "ffda15cffe751101",
    (40, 3): "8ef13e5601829d4d",
    (40, 4): "40ee5132fbd36dd1",
    (80, 0): "c3052ac20d18eef3",
    (80, 1): "2349ae4c437024b8",
    (80, 2): "b1dca4018a01baa8",
    (80, 3): "f1dde80613052e43",
    (80, 4): "028ad726ffe5e5e4",
}


def _digest(inst) -> str:
    h = hashlib.sha256()
    for arr in (inst.obstacles, inst.starts, inst.goals):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:16]


def _connected(obstacles: np.ndarray) -> bool:
    return connected_components(obstacles).max() == 1


def _on_lattice(shape: tuple[int, int], pitch: int, lines: tuple[int, int] | None = None) -> np.ndarray:
    """Cells on the wall lines of a lattice with `pitch` (rows and columns one short of a multiple of
    it), keeping only the first `lines` (rows, columns) of them when given."""
    masks = []
    for size, keep in zip(shape, lines or shape):
        index = np.arange(size)
        masks.append(((index + 1) % pitch == 0) & (index < keep * pitch))
    return masks[0][:, None] | masks[1][None, :]


# ---------------------------------------------------------------------------- generate_instance


@pytest.mark.parametrize("size, seed", sorted(GENERATE_INSTANCE_HASHES))
def test_generate_instance_outputs_unchanged(size, seed):
    assert _digest(generate_instance(size, seed=seed)) == GENERATE_INSTANCE_HASHES[size, seed]


def test_generate_instance_unchanged_with_a_generator():
    inst = generate_instance((31, 57), 20, 0.3, np.random.default_rng(9))
    assert _digest(inst) == "f31f4c36b950e87c"


# ---------------------------------------------------------------------------- family instances


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_family_instance_is_seeded(family):
    a, b = family_instance(family, seed=3), family_instance(family, seed=3)
    assert a == b and a.name == b.name
    assert a != family_instance(family, seed=4)
    assert family_instance(family, seed=np.random.default_rng(3)) == a


@pytest.mark.parametrize("family", sorted(FAMILIES))
@pytest.mark.parametrize("seed", [0, 1])
def test_family_instance_starts_goals_unique_free_reachable(family, seed):
    inst = family_instance(family, seed=seed)
    spec = FAMILIES[family]
    assert inst.shape == spec.map_size and inst.num_agents == spec.num_agents
    assert inst.name == f"{family}-{spec.map_size[0]}x{spec.map_size[1]}-{spec.num_agents}"
    for cells in (inst.starts, inst.goals):
        assert len({tuple(c) for c in cells.tolist()}) == inst.num_agents
        assert not inst.obstacles[cells[:, 0], cells[:, 1]].any()
    for s, g in list(zip(inst.starts.tolist(), inst.goals.tolist()))[:8]:
        assert np.isfinite(plain_bfs(inst.obstacles, [tuple(g)])[tuple(s)])
    labels = connected_components(inst.obstacles)
    assert np.array_equal(labels[tuple(inst.starts.T)], labels[tuple(inst.goals.T)])


def test_map_size_num_agents_and_options_pass_through():
    inst = family_instance("maze", (17, 19), 8, seed=0, corridor_width=2, wall_density=0.5)
    assert inst.shape == (17, 19) and inst.num_agents == 8 and inst.name == "maze-17x19-8"
    assert not (inst.obstacles & ~_on_lattice((17, 19), 3)).any()
    dense = family_instance("random", 20, 8, seed=0, density=0.3)
    assert dense.obstacles.sum() == 120


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_movingai_round_trip(family, tmp_path):
    inst = family_instance(family, seed=5)
    save_movingai(inst, tmp_path / "m.map", tmp_path / "m.scen")
    assert load_movingai(tmp_path / "m.map", tmp_path / "m.scen") == inst


def test_agent_density_limit():
    # random 20x20 at density 0.2, every free cell usable: 320 free cells, a quarter of them is 80 agents
    assert family_instance("random", 20, 80, seed=0, largest_component=False).num_agents == 80
    with pytest.raises(ValueError, match=r"num_agents = 81 exceeds max_agent_density = 0.25 of the 320"):
        family_instance("random", 20, 81, seed=0, largest_component=False)
    kept = family_instance("random", 20, 160, seed=0, max_agent_density=0.5, largest_component=False)
    assert kept.num_agents == 160


def test_random_instances_keep_their_agents_in_the_largest_component():
    """Seed 1's map has 3- and 5-cell pockets; agents drawn into them could not pass each other."""
    inst = family_instance("random", 20, 64, seed=1)
    labels = connected_components(inst.obstacles)
    sizes = np.bincount(labels.ravel())[1:]
    assert sorted(sizes)[:2] == [3, 5]
    biggest = np.argmax(sizes) + 1
    assert (labels[tuple(inst.starts.T)] == biggest).all() and (labels[tuple(inst.goals.T)] == biggest).all()


def test_largest_component_limits_the_usable_cells():
    inst = family_instance("random", 20, 24, seed=0, density=0.4, largest_component=True)
    labels = connected_components(inst.obstacles)
    biggest = np.argmax(np.bincount(labels.ravel())[1:]) + 1
    assert (labels[tuple(inst.starts.T)] == biggest).all()
    area = int((labels == biggest).sum())
    with pytest.raises(ValueError, match=f"of the {area} usable free cells"):
        family_instance("random", 20, area // 4 + 1, seed=0, density=0.4, largest_component=True)


def test_goals_error_when_a_component_cannot_hold_its_agents():
    labels = np.array([0, 1, 1, 1, 2, 2])  # flat labels of a 1x6 map
    starts, goals_allowed = np.array([1, 2, 3]), np.array([1, 2, 4, 5])  # component 1: 2 goal cells
    with pytest.raises(ValueError, match=r"starts\[2\] = \(0, 3\) has 2 goal cells for its 3 agents"):
        _goals_in_components(labels, starts, goals_allowed, np.random.default_rng(0), 6)
    goals = _goals_in_components(labels, starts[:2], goals_allowed, np.random.default_rng(0), 6)
    assert sorted(goals.tolist()) == [1, 2]


# ---------------------------------------------------------------------------- random


def test_random_map_exact_count_and_same_draw_as_generate_instance():
    grid = maps.random_map((17, 21), 0.2, rng=0)
    assert grid.shape == (17, 21) and grid.dtype == bool and grid.sum() == round(0.2 * 17 * 21)
    assert np.array_equal(maps.random_map(40, 0.2, rng=5), generate_instance(40, seed=5).obstacles)


# ---------------------------------------------------------------------------- maze


@pytest.mark.parametrize("corridor_width", [1, 2, 3])
@pytest.mark.parametrize("shape", [(17, 17), (19, 21), (21, 21), (20, 33)])
def test_maze_walls_on_the_lattice_and_connected(corridor_width, shape):
    pitch = corridor_width + 1
    inner = tuple((s + 1) // pitch * pitch - 1 for s in shape)
    lattice = _on_lattice(shape, pitch)
    lattice[inner[0] :, :] = lattice[:, inner[1] :] = False  # the free margin past the lattice
    for seed in range(6):
        grid = maps.maze_map(shape, seed, corridor_width, wall_density=0.5 + 0.1 * seed)
        assert grid.shape == shape and grid.dtype == bool
        assert grid.any()
        assert not (grid & ~lattice).any()  # every corridor cell between wall lines is free
        assert _connected(grid)


def test_maze_dense_walls_stay_connected():
    for seed in range(20):
        assert _connected(maps.maze_map(21, seed, wall_density=1.0, wall_components=8))


def test_maze_is_seeded():
    assert np.array_equal(maps.maze_map(21, 7), maps.maze_map(21, 7))
    assert not np.array_equal(maps.maze_map(21, 7), maps.maze_map(21, 8))


# ---------------------------------------------------------------------------- rooms


@pytest.mark.parametrize(
    "shape, room_size, door_width", [((32, 32), 3, 1), ((20, 27), 5, 2), ((64, 64), 7, 3)]
)
def test_rooms_structure(shape, room_size, door_width):
    pitch = room_size + 1
    nr, nc = (shape[0] + 1) // pitch, (shape[1] + 1) // pitch
    lines = _on_lattice(shape, pitch, (nr - 1, nc - 1))  # the last rooms take any leftover cells
    rooms, walls = nr * nc, (nr - 1) * nc + nr * (nc - 1)
    for extra, doors in ((0.0, rooms - 1), (1.0, walls)):
        grid = maps.rooms_map(shape, 0, room_size, door_width, extra_doors=extra)
        assert not (grid & ~lines).any()  # room interiors are free
        assert (lines & ~grid).sum() == doors * door_width  # a spanning tree of doors, or every wall
        assert _connected(grid)
    for seed in range(5):
        assert _connected(maps.rooms_map(shape, seed, room_size, door_width))


# ---------------------------------------------------------------------------- warehouse


def test_warehouse_default_is_pogemas_wfi_layout():
    wm = maps.warehouse_map()
    text = np.where(wm.obstacles, "#", np.where(wm.start_cells, "@", np.where(wm.goal_cells, "$", "!")))
    assert ["".join(row) for row in text] == WFI_WAREHOUSE
    assert (
        not (wm.start_cells & wm.goal_cells).any()
        and not (wm.obstacles & (wm.start_cells | wm.goal_cells)).any()
    )
    assert wm.start_cells.sum() == 192 and wm.goal_cells.sum() == 480
    assert _connected(wm.obstacles)


def test_warehouse_fits_other_shapes():
    wm = maps.warehouse_map((23, 40), shelf_length=5, station_columns=1)
    bands, shelves = (23 - 1) // 4, (40 - 1 - 6) // 6
    assert wm.obstacles.shape == (23, 40)
    assert wm.obstacles.sum() == bands * shelves * 5
    labels, count = ndimage.label(wm.obstacles)
    assert count == bands * shelves and (np.bincount(labels.ravel())[1:] == 5).all()  # 1x5 shelf blocks
    # every goal cell sits right above or below a shelf cell
    above = np.zeros_like(wm.obstacles)
    above[:-1] |= wm.obstacles[1:]
    above[1:] |= wm.obstacles[:-1]
    assert (wm.goal_cells <= above).all() and wm.goal_cells.sum() == 2 * wm.obstacles.sum()
    assert not wm.obstacles[[0, -1, -2, -3]].any()  # aisle on top, leftover rows free at the bottom
    assert _connected(wm.obstacles)


def test_warehouse_instance_uses_the_marked_cells():
    wm = maps.warehouse_map()
    inst = family_instance("warehouse", num_agents=192, seed=1)
    assert wm.start_cells[tuple(inst.starts.T)].all() and wm.goal_cells[tuple(inst.goals.T)].all()
    anywhere = family_instance("warehouse", num_agents=128, seed=1, marked_cells=False)
    assert not wm.start_cells[tuple(anywhere.starts.T)].all()
    with pytest.raises(ValueError, match="num_agents = 193 exceeds the 192 start cells"):
        family_instance("warehouse", num_agents=193, seed=1)


# ---------------------------------------------------------------------------- city


def test_shipped_den520d():
    den = maps.shipped_map("den520d")
    assert den.shape == (257, 256) and den.dtype == bool and not den.flags.writeable
    assert 0.3 < (~den).mean() < 0.6


def test_city_crop_is_a_sub_array_with_a_big_component():
    den = maps.shipped_map()
    windows = np.lib.stride_tricks.sliding_window_view(den, (64, 64))
    for seed in range(3):
        crop = maps.city_crop(den, 64, seed)
        assert crop.shape == (64, 64) and crop.flags.writeable
        assert (windows == crop).all(axis=(2, 3)).any()
        assert maps.largest_component(crop).sum() >= 0.5 * 64 * 64
    assert np.array_equal(maps.city_crop(den, (30, 40), 1, min_component=0.7).shape, (30, 40))


def test_city_instance_stays_in_the_largest_component(tmp_path):
    inst = family_instance("city", seed=2)
    biggest = maps.largest_component(inst.obstacles)
    assert biggest[tuple(inst.starts.T)].all() and biggest[tuple(inst.goals.T)].all()
    src = maps.random_map(80, 0.1, rng=0)
    free = np.argwhere(~src)[:1]
    save_movingai(Instance(src, free, free), tmp_path / "s.map", tmp_path / "s.scen")
    assert np.array_equal(read_map(tmp_path / "s.map"), src)
    from_path = family_instance("city", 32, 16, seed=0, source=tmp_path / "s.map")
    assert from_path == family_instance("city", 32, 16, seed=0, source=src)


# ---------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: maps.random_map(0), "shape"),
        (lambda: maps.random_map((5, 5, 5)), "shape"),
        (lambda: maps.random_map(10, 1.0), "density"),
        (lambda: maps.random_map(10, 0.2, rng="a"), "rng"),
        (lambda: maps.maze_map(10, corridor_width=0), "corridor_width"),
        (lambda: maps.maze_map(1, corridor_width=2), "corridor_width"),
        (lambda: maps.maze_map(10, wall_density=1.5), "wall_density"),
        (lambda: maps.maze_map(10, wall_components=0), "wall_components"),
        (lambda: maps.maze_map(10, go_straight=-0.1), "go_straight"),
        (lambda: maps.rooms_map(10, room_size=0), "room_size"),
        (lambda: maps.rooms_map(10, room_size=3, door_width=4), "door_width 4 must not exceed room_size 3"),
        (lambda: maps.rooms_map(10, extra_doors=2), "extra_doors"),
        (lambda: maps.warehouse_map((4, 46)), "shape"),
        (lambda: maps.warehouse_map(shelf_length=0), "shelf_length"),
        (lambda: maps.warehouse_map(station_columns=0), "station_columns"),
        (lambda: maps.city_crop(np.zeros((3, 3, 3), bool), 2), "source"),
        (lambda: maps.city_crop(np.zeros((10, 10), bool), 11), "size"),
        (lambda: maps.city_crop(np.zeros((10, 10), bool), 5, min_component=1.5), "min_component"),
        (lambda: maps.city_crop(np.zeros((10, 10), bool), 5, max_tries=0), "max_tries"),
        (lambda: maps.city_crop(np.ones((10, 10), bool), 5, 0, max_tries=3), "max_tries = 3"),
        (lambda: maps.shipped_map("no-such-map"), "name"),
        (lambda: family_instance("forest"), "family"),
        (lambda: family_instance("maze", corridor=2), r"unknown options \['corridor'\] for family 'maze'"),
        (lambda: family_instance("random", map_size=0), "map_size"),
        (lambda: family_instance("random", num_agents=0), "num_agents"),
        (lambda: family_instance("random", max_agent_density=0.0), "max_agent_density"),
        (lambda: family_instance("random", seed="x"), "seed must be an int seed"),
    ],
)
def test_bad_arguments_name_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()
