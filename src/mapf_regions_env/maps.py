"""Obstacle maps of the MAPF benchmark families, as (H, W) bool arrays with True = blocked.

The families mirror POGEMA's benchmark protocol, the sets MAPF-GPT, MAPF-GPT-DDG, SCRIMP and DCC are
published on:

- `random_map`: obstacles at uniformly random cells, an exact count (POGEMA's "random" set: 17-21 cells
  square, density about 0.2; the paper's Table I maps at larger sizes).
- `maze_map`: wall segments grown on a post lattice by random walks that prefer to go straight, the
  PRIMAL2-style generator POGEMA's "mazes" set is drawn with; a walk only extends onto a free post, so
  the walls form a forest and the free space stays connected. `corridor_width` widens the corridors.
- `rooms_map`: a grid of square rooms behind one-cell walls, joined by doors along a random spanning
  tree plus random extra doors (MovingAI's room-32-32-4 and room-64-64-8 style).
- `warehouse_map`: POGEMA's `wfi_warehouse` layout by default (33x46): bands of shelves with the cells
  beside them marked as goal cells and station blocks at both ends marked as start cells.
- `city_crop`: a random square crop of a MovingAI map whose largest connected component is big enough
  (POGEMA's "cities" set: 64x64 crops of MovingAI city maps).

Every generator that draws takes `rng`: an int seed, a `np.random.Generator` (consumed in place), or
None for fresh entropy.

The shipped `data/den520d.map` (read by `shipped_map`) is den520d from the MovingAI MAPF benchmark
(Nathan Sturtevant's Moving AI Lab, movingai.com; originally a Dragon Age: Origins map), the source of
the "city" crops until a real city map is shipped.
"""

from __future__ import annotations

import functools
from importlib import resources
from typing import NamedTuple

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

Seed = int | np.random.Generator | None

_FOUR_CONNECTED = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)
_STEPS = ((-1, 0), (1, 0), (0, -1), (0, 1))


def as_rng(rng: Seed, name: str = "rng") -> np.random.Generator:
    """`rng` itself when it is a Generator, else a Generator seeded with it (`name` for the error)."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is not None and (isinstance(rng, bool) or not isinstance(rng, (int, np.integer))):
        raise ValueError(f"{name} must be an int seed, a numpy Generator or None, got {rng!r}")
    return np.random.default_rng(rng)


def as_shape(value: int | tuple[int, int] | list[int], name: str) -> tuple[int, int]:
    """Read `value` as a (height, width) pair of positive ints; an int means a square."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        pair = (int(value), int(value))
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        pair = (int(value[0]), int(value[1]))
        if pair != tuple(value):
            raise ValueError(f"{name} must hold integers, got {value!r}")
    else:
        raise ValueError(f"{name} must be an int or a (height, width) pair, got {value!r}")
    if min(pair) < 1:
        raise ValueError(f"{name} must be at least 1, got {value!r}")
    return pair


def _int_at_least(value: int, low: int, name: str) -> int:
    """`value` as an int, checked to be at least `low`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return int(value)


def _fraction(value: float, name: str, *, upper_open: bool = False) -> float:
    """`value` as a float, checked to be in [0, 1] (or [0, 1) with `upper_open`)."""
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)
    if not ok or not (0.0 <= value < 1.0 if upper_open else 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be in [0, {'1)' if upper_open else '1]'}, got {value!r}")
    return float(value)


def largest_component(obstacles: np.ndarray) -> np.ndarray:
    """Mask of the largest 4-connected component of free cells (all False on a fully blocked map)."""
    labels, count = ndimage.label(~np.asarray(obstacles, dtype=bool), structure=_FOUR_CONNECTED)
    if count == 0:
        return np.zeros(labels.shape, dtype=bool)
    return labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))


def random_map(shape: int | tuple[int, int], density: float = 0.2, rng: Seed = None) -> np.ndarray:
    """Exactly round(density * H * W) obstacles at uniformly random cells (not necessarily connected).

    Draws the cells as `generate_instance` does, so the same generator state gives the same map.
    """
    h, w = as_shape(shape, "shape")
    density = _fraction(density, "density", upper_open=True)
    rng = as_rng(rng)
    obstacles = np.zeros(h * w, dtype=bool)
    obstacles[rng.choice(h * w, size=int(round(density * h * w)), replace=False)] = True
    return obstacles.reshape(h, w)


def _lattice_extent(size: int, pitch: int) -> int:
    """The largest extent <= `size` whose lines one past each end fall on the post lattice."""
    return (size + 1) // pitch * pitch - 1


def _walk_probabilities(options: list[tuple[int, int]], direction: tuple[int, int], go_straight: float):
    """Step probabilities: `go_straight` for keeping `direction`, 1 - `go_straight` per turn, normalised."""
    weights = np.array([go_straight if d == direction else 1.0 - go_straight for d in options])
    total = weights.sum()
    return weights / total if total > 0 else np.full(len(options), 1.0 / len(options))


def _grow_walls(
    posts: tuple[int, int], walks: int, steps: int, go_straight: float, rng: np.random.Generator
) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """Random wall walks on a post lattice whose border posts are walls: which posts are walls, and
    the segments (post, post) laid. A step only goes onto a free post, which keeps the walls a forest."""
    rows, cols = posts
    wall = np.zeros(posts, dtype=bool)
    wall[[0, -1], :] = wall[:, [0, -1]] = True
    segments = []
    for _ in range(walks):
        i, j = int(rng.integers(rows)), int(rng.integers(cols))
        wall[i, j] = True
        direction = (0, 0)
        for _ in range(steps):
            options = [(di, dj) for di, dj in _STEPS if 0 <= i + di < rows and 0 <= j + dj < cols]
            direction = options[
                rng.choice(len(options), p=_walk_probabilities(options, direction, go_straight))
            ]
            ni, nj = i + direction[0], j + direction[1]
            if not wall[ni, nj]:
                wall[ni, nj] = True
                segments.append((i, j, ni, nj))
                i, j = ni, nj
    return wall, segments


def maze_map(
    shape: int | tuple[int, int],
    rng: Seed = None,
    corridor_width: int = 1,
    wall_density: float | None = None,
    wall_components: int | None = None,
    go_straight: float = 0.8,
) -> np.ndarray:
    """A maze: one-cell walls on a lattice of posts `corridor_width + 1` apart, grown by random walks.

    `wall_density` scales the number of walks and `wall_components` is the steps per walk (POGEMA's
    obstacle_density and wall_components; drawn from [0, 1) and 1..8 when None); a step keeps its
    direction with weight `go_straight`. The free space is connected. Rows and columns beyond the
    largest lattice-fitting extent are left free along the bottom and right edges.
    """
    h, w = as_shape(shape, "shape")
    pitch = _int_at_least(corridor_width, 1, "corridor_width") + 1
    if min(h, w) < corridor_width:
        raise ValueError(f"shape {shape!r} is smaller than corridor_width {corridor_width}")
    go_straight = _fraction(go_straight, "go_straight")
    rng = as_rng(rng)
    if wall_density is None:
        wall_density = float(rng.uniform(0.0, 1.0))
    wall_density = _fraction(wall_density, "wall_density")
    steps = int(rng.integers(1, 9)) if wall_components is None else wall_components
    steps = _int_at_least(steps, 1, "wall_components")
    inner = (_lattice_extent(h, pitch), _lattice_extent(w, pitch))
    posts = ((inner[0] + 1) // pitch + 1, (inner[1] + 1) // pitch + 1)
    walks = int((2 * posts[0] - 1) * (2 * posts[1] - 1) * wall_density // steps)
    wall, segments = _grow_walls(posts, walks, steps, go_straight, rng)
    full = np.zeros((inner[0] + 2, inner[1] + 2), dtype=bool)
    full[::pitch, ::pitch] = wall
    for i, j, ni, nj in segments:
        (r0, r1), (c0, c1) = sorted((i * pitch, ni * pitch)), sorted((j * pitch, nj * pitch))
        full[r0 : r1 + 1, c0 : c1 + 1] = True
    return np.pad(full[1:-1, 1:-1], ((0, h - inner[0]), (0, w - inner[1])))


def _room_bounds(size: int, pitch: int) -> np.ndarray:
    """(n + 1,) first cell of each room along one axis plus `size + 1` (the last room takes the rest)."""
    n = max(1, (size + 1) // pitch)
    return np.append(np.arange(n) * pitch, size + 1)


def rooms_map(
    shape: int | tuple[int, int],
    rng: Seed = None,
    room_size: int = 3,
    door_width: int = 1,
    extra_doors: float = 0.5,
) -> np.ndarray:
    """Square rooms of `room_size` cells behind one-cell walls, joined by doors `door_width` wide.

    Doors lie on a random spanning tree of the rooms (so the free space is connected) and on each other
    shared wall with probability `extra_doors`. The last row and column of rooms take any leftover cells.
    """
    h, w = as_shape(shape, "shape")
    room_size = _int_at_least(room_size, 1, "room_size")
    door_width = _int_at_least(door_width, 1, "door_width")
    if door_width > room_size:
        raise ValueError(f"door_width {door_width} must not exceed room_size {room_size}")
    extra_doors = _fraction(extra_doors, "extra_doors")
    rng = as_rng(rng)
    pitch = room_size + 1
    rb, cb = _room_bounds(h, pitch), _room_bounds(w, pitch)
    obstacles = np.zeros((h, w), dtype=bool)
    obstacles[rb[1:-1] - 1, :] = True
    obstacles[:, cb[1:-1] - 1] = True
    nr, nc = len(rb) - 1, len(cb) - 1
    ids = np.arange(nr * nc).reshape(nr, nc)
    edges = np.concatenate(
        [
            np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], 1),
            np.stack([ids[:-1].ravel(), ids[1:].ravel()], 1),
        ]
    )
    if len(edges) == 0:
        return obstacles
    weights = 1.0 - rng.random(len(edges))  # in (0, 1]: the spanning tree ignores zero weights
    tree = minimum_spanning_tree(coo_matrix((weights, (edges[:, 0], edges[:, 1])), shape=(nr * nc,) * 2))
    tree = (tree + tree.T).tocsr()
    in_tree = np.asarray(tree[edges[:, 0], edges[:, 1]]).ravel() > 0
    open_door = in_tree | (rng.random(len(edges)) < extra_doors)
    offsets = rng.random(len(edges))
    for (a, b), is_open, offset in zip(edges.tolist(), open_door, offsets):
        if is_open:
            _cut_door(obstacles, divmod(a, nc), divmod(b, nc), rb, cb, door_width, offset)
    return obstacles


def _cut_door(obstacles, room_a, room_b, row_bounds, col_bounds, door_width, offset) -> None:
    """Open `door_width` cells of the wall between adjacent rooms, at `offset` (in [0, 1)) along it."""
    (row_a, col_a), (row_b, col_b) = room_a, room_b
    if row_a == row_b:  # side by side: the wall is the column left of room b
        lo, hi = row_bounds[row_a], row_bounds[row_a + 1] - 1
        start = lo + int(offset * (hi - lo - door_width + 1))
        obstacles[start : start + door_width, col_bounds[col_b] - 1] = False
    else:  # one above the other: the wall is the row above room b
        lo, hi = col_bounds[col_a], col_bounds[col_a + 1] - 1
        start = lo + int(offset * (hi - lo - door_width + 1))
        obstacles[row_bounds[row_b] - 1, start : start + door_width] = False


class WarehouseMap(NamedTuple):
    """A warehouse's obstacles and the (H, W) bool masks of the cells starts and goals may use."""

    obstacles: np.ndarray
    start_cells: np.ndarray
    goal_cells: np.ndarray


# Cell kinds along each axis of the warehouse layout.
_AISLE, _STATION, _SHELF, _BESIDE = 0, 1, 2, 3


def warehouse_map(
    shape: int | tuple[int, int] = (33, 46), shelf_length: int = 10, station_columns: int = 2
) -> WarehouseMap:
    """POGEMA's `wfi_warehouse` layout (33x46 by default), fitted to `shape`.

    Rows: an aisle, then bands of (goal row, shelf row, goal row, aisle). Columns: an aisle, then at
    each end `station_columns` blocks of two station columns and an aisle, and between them shelves
    `shelf_length` long with an aisle after each. Shelves are blocked; the cells above and below them
    are goal cells; station cells in the band rows are start cells. As many bands and shelves as fit;
    rows and columns left over are free, unmarked, along the bottom and right edges.
    """
    h, w = as_shape(shape, "shape")
    shelf_length = _int_at_least(shelf_length, 1, "shelf_length")
    station_columns = _int_at_least(station_columns, 1, "station_columns")
    bands = (h - 1) // 4
    stations = [_STATION, _STATION, _AISLE] * station_columns
    shelves = (w - 1 - len(stations) * 2) // (shelf_length + 1)
    if bands < 1 or shelves < 1:
        need = (5, 1 + 2 * len(stations) + shelf_length + 1)
        raise ValueError(f"shape {shape!r} is too small for one shelf band: it needs at least {need}")
    rows = np.array([_AISLE] + [_BESIDE, _SHELF, _BESIDE, _AISLE] * bands + [_AISLE] * ((h - 1) % 4))
    cols = [_AISLE] + stations + ([_SHELF] * shelf_length + [_AISLE]) * shelves + stations
    cols = np.array(cols + [_AISLE] * (w - len(cols)))
    in_band = (rows != _AISLE)[:, None]
    obstacles = (rows == _SHELF)[:, None] & (cols == _SHELF)[None, :]
    start_cells = in_band & (cols == _STATION)[None, :]
    goal_cells = (rows == _BESIDE)[:, None] & (cols == _SHELF)[None, :]
    return WarehouseMap(obstacles, start_cells, goal_cells)


def city_crop(
    source: np.ndarray,
    size: int | tuple[int, int] = 64,
    rng: Seed = None,
    min_component: float = 0.5,
    max_tries: int = 100,
) -> np.ndarray:
    """A random `size` crop of the obstacle map `source` (a copy) whose largest 4-connected free
    component covers at least `min_component` of the crop's cells; tries up to `max_tries` origins."""
    source = np.asarray(source)
    if source.ndim != 2 or not (source.dtype == bool or np.isin(source, (0, 1)).all()):
        raise ValueError(f"source must be a 2-D bool (or 0/1) array, got {source.dtype} {source.shape}")
    source = source.astype(bool, copy=False)
    h, w = as_shape(size, "size")
    if h > source.shape[0] or w > source.shape[1]:
        raise ValueError(f"size {size!r} exceeds the {source.shape[0]}x{source.shape[1]} source map")
    min_component = _fraction(min_component, "min_component")
    max_tries = _int_at_least(max_tries, 1, "max_tries")
    rng = as_rng(rng)
    for _ in range(max_tries):
        r, c = int(rng.integers(source.shape[0] - h + 1)), int(rng.integers(source.shape[1] - w + 1))
        crop = source[r : r + h, c : c + w]
        if largest_component(crop).sum() >= min_component * h * w:
            return crop.copy()
    raise ValueError(
        f"no {h}x{w} crop of the {source.shape[0]}x{source.shape[1]} source found in max_tries = "
        f"{max_tries} has a connected component of min_component = {min_component} of its cells"
    )


@functools.lru_cache(maxsize=4)
def shipped_map(name: str = "den520d") -> np.ndarray:
    """The obstacles of a MovingAI map shipped in the package's data folder (read-only)."""
    from .movingai import read_map  # movingai imports instances, which imports this module

    path = resources.files("mapf_regions_env").joinpath(f"data/{name}.map")
    if not path.is_file():
        raise ValueError(f"name must be a map shipped in mapf_regions_env/data, got {name!r}")
    with resources.as_file(path) as file:
        obstacles = read_map(file)
    obstacles.setflags(write=False)
    return obstacles
