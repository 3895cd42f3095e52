"""Read and write MovingAI MAPF benchmark files (`.map` grids and `.scen` agent lists).

`.map`: `type octile`, `height H`, `width W`, `map`, then H rows of W characters; `.` and `G` are free,
everything else is blocked. `.scen`: `version 1`, then tab-separated lines
`bucket map width height start_x start_y goal_x goal_y optimal_length`, x the column and y the row; a
run with k agents takes the first k lines. Every malformed input raises ValueError naming the file and
the line or field.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .graph import bfs_lengths
from .instances import Instance

PathLike = str | os.PathLike[str]

FREE_CHARS = frozenset(".G")
# The four header lines in order: key -> how the line should read.
_HEADER = {"type": "type octile", "height": "height <H>", "width": "width <W>", "map": "map"}
_SCEN_VERSIONS = ("1", "1.0")
_SCEN_FIELDS = (
    "bucket",
    "map",
    "width",
    "height",
    "start_x",
    "start_y",
    "goal_x",
    "goal_y",
    "optimal_length",
)
_INT_FIELDS = ("bucket", "width", "height", "start_x", "start_y", "goal_x", "goal_y")


@dataclass(frozen=True, eq=False)
class ScenEntries:
    """The agent lines of a `.scen` file as arrays, one row per line, in file order.

    `starts`/`goals` are (M, 2) (row, col), i.e. (y, x); `line_numbers` are 1-based file lines, kept so
    later checks can point at the offending line.
    """

    buckets: np.ndarray
    map_names: tuple[str, ...]
    widths: np.ndarray
    heights: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    optimal_lengths: np.ndarray
    line_numbers: np.ndarray

    def __len__(self) -> int:
        return len(self.buckets)


def _read_lines(path: PathLike) -> list[str]:
    """The file's lines without line endings (FileNotFoundError passes through)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return text.splitlines()


def _positive_int(path: PathLike, lineno: int, key: str, token: str) -> int:
    """Parse a header value that must be a positive integer."""
    try:
        value = int(token)
    except ValueError:
        raise ValueError(f"{path}: line {lineno}: {key} must be a positive integer, got {token!r}") from None
    if value < 1:
        raise ValueError(f"{path}: line {lineno}: {key} must be a positive integer, got {value}")
    return value


def read_map(path: PathLike) -> np.ndarray:
    """Read a MovingAI `.map` file as an (H, W) bool array, True = blocked (anything but `.`/`G`)."""
    lines = _read_lines(path)
    header: dict[str, int] = {}
    for lineno, (key, expected) in enumerate(_HEADER.items(), start=1):
        if lineno > len(lines):
            raise ValueError(f"{path}: line {lineno}: missing {key!r} header line (expected {expected!r})")
        tokens = lines[lineno - 1].split()
        if not tokens or tokens[0] != key:
            raise ValueError(
                f"{path}: line {lineno}: expected the {key!r} header line ({expected!r}), "
                f"got {lines[lineno - 1]!r}"
            )
        if key == "type":
            if tokens != ["type", "octile"]:
                raise ValueError(f"{path}: line {lineno}: type must be 'octile', got {lines[lineno - 1]!r}")
        elif key == "map":
            if len(tokens) != 1:
                raise ValueError(
                    f"{path}: line {lineno}: the map line must be just 'map', got {lines[lineno - 1]!r}"
                )
        else:
            if len(tokens) != 2:
                raise ValueError(f"{path}: line {lineno}: expected {expected!r}, got {lines[lineno - 1]!r}")
            header[key] = _positive_int(path, lineno, key, tokens[1])
    h, w = header["height"], header["width"]
    rows = lines[4 : 4 + h]
    if len(rows) < h:
        raise ValueError(f"{path}: expected {h} map rows (height {h}), found {len(rows)}")
    extra = [i for i, line in enumerate(lines[4 + h :], start=5 + h) if line.strip()]
    if extra:
        raise ValueError(f"{path}: line {extra[0]}: more map rows than height {h} (trailing non-blank line)")
    for i, row in enumerate(rows):
        if len(row) != w:
            raise ValueError(f"{path}: line {5 + i}: map row {i} has {len(row)} chars, expected width {w}")
    codes = np.frombuffer("".join(rows).encode("utf-32-le"), dtype="<u4").reshape(h, w)
    free = np.isin(codes, [ord(c) for c in FREE_CHARS])
    return ~free


def _scen_fields(path: PathLike, lineno: int, line: str) -> list[str]:
    """Split one agent line into its 9 fields (tabs; plain whitespace if the line has no tab)."""
    fields = [f.strip() for f in line.split("\t")] if "\t" in line else line.split()
    if len(fields) != len(_SCEN_FIELDS):
        raise ValueError(
            f"{path}: line {lineno}: expected {len(_SCEN_FIELDS)} tab-separated fields "
            f"({' '.join(_SCEN_FIELDS)}), got {len(fields)}"
        )
    return fields


def read_scen(path: PathLike) -> ScenEntries:
    """Read a MovingAI `.scen` file (`version 1`) into arrays, converting (x, y) to (row, col)."""
    lines = _read_lines(path)
    if not lines:
        raise ValueError(f"{path}: line 1: missing version line (expected 'version 1')")
    tokens = lines[0].split()
    if len(tokens) != 2 or tokens[0] != "version" or tokens[1] not in _SCEN_VERSIONS:
        raise ValueError(f"{path}: line 1: bad version line, expected 'version 1', got {lines[0]!r}")
    ints: list[list[int]] = []
    names: list[str] = []
    lengths: list[float] = []
    linenos: list[int] = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = dict(zip(_SCEN_FIELDS, _scen_fields(path, lineno, line)))
        row = []
        for key in _INT_FIELDS:
            try:
                row.append(int(fields[key]))
            except ValueError:
                raise ValueError(
                    f"{path}: line {lineno}: field {key} must be an integer, got {fields[key]!r}"
                ) from None
        try:
            length = float(fields["optimal_length"])
        except ValueError:
            bad = fields["optimal_length"]
            msg = f"{path}: line {lineno}: field optimal_length must be a number, got {bad!r}"
            raise ValueError(msg) from None
        ints.append(row)
        names.append(fields["map"])
        lengths.append(length)
        linenos.append(lineno)
    if not ints:
        raise ValueError(f"{path}: no agent lines after the version line")
    table = np.array(ints, dtype=np.int64)
    bucket, width, height, sx, sy, gx, gy = table.T
    arrays = {
        "buckets": bucket,
        "widths": width,
        "heights": height,
        "starts": np.stack([sy, sx], axis=1),
        "goals": np.stack([gy, gx], axis=1),
        "optimal_lengths": np.array(lengths, dtype=np.float64),
        "line_numbers": np.array(linenos, dtype=np.int64),
    }
    for arr in arrays.values():
        arr.setflags(write=False)
    return ScenEntries(map_names=tuple(names), **arrays)


def load_movingai(map_path: PathLike, scen_path: PathLike, num_agents: int | None = None) -> Instance:
    """Build an Instance from a `.map` and the first `num_agents` lines of a `.scen` (all if None).

    Checks every scen line's width/height against the map and its coordinates against the map's
    bounds; blocked, duplicate or unreachable cells are left to `Instance`'s own checks.
    """
    obstacles = read_map(map_path)
    scen = read_scen(scen_path)
    h, w = obstacles.shape
    if num_agents is None:
        k = len(scen)
    elif isinstance(num_agents, bool) or not isinstance(num_agents, (int, np.integer)):
        raise ValueError(f"num_agents must be a positive int or None, got {num_agents!r}")
    elif not 1 <= num_agents <= len(scen):
        raise ValueError(
            f"num_agents = {num_agents} must be in [1, {len(scen)}]: {scen_path} has {len(scen)} agent lines"
        )
    else:
        k = int(num_agents)
    bad = np.flatnonzero((scen.widths != w) | (scen.heights != h))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{scen_path}: line {scen.line_numbers[i]} (agent {i}): width {scen.widths[i]} / height "
            f"{scen.heights[i]} do not match the map {map_path} (width {w}, height {h})"
        )
    for name, cells in (("start", scen.starts), ("goal", scen.goals)):
        off = np.flatnonzero((cells[:, 0] < 0) | (cells[:, 0] >= h) | (cells[:, 1] < 0) | (cells[:, 1] >= w))
        if off.size:
            i = int(off[0])
            y, x = cells[i].tolist()
            raise ValueError(
                f"{scen_path}: line {scen.line_numbers[i]} (agent {i}): {name} (x={x}, y={y}) is outside "
                f"the map (x in [0, {w}), y in [0, {h}))"
            )
    map_stem, scen_stem = Path(map_path).stem, Path(scen_path).stem
    base = scen_stem if scen_stem.startswith(f"{map_stem}-") else f"{map_stem}-{scen_stem}"
    return Instance(obstacles=obstacles, starts=scen.starts[:k], goals=scen.goals[:k], name=f"{base}-k{k}")


def _write_atomic(path: Path, text: str) -> None:
    """Write `text` to a temp file in `path`'s folder, then os.replace it over `path`."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # 0o666 & ~umask, like open()
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_movingai(
    instance: Instance, map_path: PathLike, scen_path: PathLike, map_name: str | None = None
) -> None:
    """Write `instance` as a `.map` (`@` blocked, `.` free) and a `.scen` whose lengths are 4-connected BFS.

    Bucket is agent index // 10; the scen's map column is `map_name` (default: the map file's name).
    Both files are written atomically, and only after the lengths are computed.
    """
    map_path, scen_path = Path(map_path), Path(scen_path)
    if map_name is None:
        map_name = map_path.name
    if not map_name or any(c in map_name for c in "\t\r\n"):
        raise ValueError(f"map_name must be non-empty without tabs or newlines, got {map_name!r}")
    h, w = instance.shape
    lengths = bfs_lengths(instance.obstacles, instance.starts, instance.goals)
    grid = np.where(instance.obstacles, "@", ".")
    map_text = f"type octile\nheight {h}\nwidth {w}\nmap\n" + "".join("".join(row) + "\n" for row in grid)
    scen_lines = ["version 1\n"]
    for i, ((sy, sx), (gy, gx), length) in enumerate(
        zip(instance.starts.tolist(), instance.goals.tolist(), lengths.tolist())
    ):
        scen_lines.append(f"{i // 10}\t{map_name}\t{w}\t{h}\t{sx}\t{sy}\t{gx}\t{gy}\t{length}\n")
    _write_atomic(map_path, map_text)
    _write_atomic(scen_path, "".join(scen_lines))
