"""Goal-sequence files: every agent's start and the ordered goals of a lifelong episode, so that
others can replay exactly the same tasks.

Plain text, MovingAI coordinates (x = column, y = row, 0-based). Blank lines and lines starting with
``#`` are ignored; a header, then one line per agent, in agent order::

    type goal-sequences
    height 8
    width 12
    agents 2
    1 0 : 5 0 1 3 7 7
    2 4 : 9 4

An agent line is ``x y : x1 y1 x2 y2 ...``: its start, then at least one goal. An agent whose
sequence is exhausted stays on its last goal.
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np

from .instances import Instance, connected_components
from .movingai import _positive_int, _read_lines, _write_atomic

HEADER = ("type", "height", "width", "agents")


@dataclass(frozen=True)
class GoalSequences:
    """`starts` (M, 2) and per agent its goals (k_i, 2), all (row, col), on a `height` x `width` map."""

    height: int
    width: int
    starts: np.ndarray
    goals: tuple[np.ndarray, ...]

    @property
    def num_agents(self) -> int:
        return len(self.starts)

    def check_map(self, obstacles: np.ndarray) -> None:
        """A ValueError naming the first agent and cell that is off the map, blocked or out of the
        agent's reach, or a goal equal to the cell before it (its start or previous goal)."""
        obstacles = np.asarray(obstacles, dtype=bool)
        if obstacles.shape != (self.height, self.width):
            raise ValueError(
                f"goal sequences are for a {self.height}x{self.width} map, got a "
                f"{obstacles.shape[0]}x{obstacles.shape[1]} one"
            )
        h, w = obstacles.shape
        cells = [np.concatenate([s[None], g]) for s, g in zip(self.starts, self.goals)]
        agent = np.repeat(np.arange(self.num_agents), [len(c) for c in cells])
        index = np.concatenate([np.arange(len(c)) for c in cells])  # 0: the start, k: goal k
        r, c = np.concatenate(cells).T
        off = (r < 0) | (r >= h) | (c < 0) | (c >= w)
        rs, cs = np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)
        blocked = ~off & obstacles[rs, cs]
        labels = connected_components(obstacles)[rs, cs]
        first = np.flatnonzero(index == 0)[agent]
        unreachable = ~off & ~blocked & (labels != labels[first])
        repeat = np.zeros(agent.size, dtype=bool)
        repeat[1:] = (index[1:] > 0) & (r[1:] == r[:-1]) & (c[1:] == c[:-1])
        problems = (off, f"is off the {h}x{w} map"), (blocked, "is blocked")
        problems += (unreachable, "cannot be reached from its start"), (repeat, "repeats the cell before it")
        bad = [(int(np.flatnonzero(mask)[0]), text) for mask, text in problems if mask.any()]
        if bad:
            i, text = min(bad)
            what = "start" if index[i] == 0 else f"goal {index[i]}"
            raise ValueError(f"agent {agent[i]} {what} (x={c[i]}, y={r[i]}) {text}")

    def check_instance(self, instance: Instance) -> None:
        """A ValueError unless `instance` has this map's cells, agent count, starts and first goals."""
        if instance.num_agents != self.num_agents:
            raise ValueError(
                f"goal sequences hold {self.num_agents} agents, the instance has {instance.num_agents}"
            )
        self.check_map(instance.obstacles)
        first = np.stack([g[0] for g in self.goals])
        for name, mine, theirs in (
            ("start", self.starts, instance.starts),
            ("first goal", first, instance.goals),
        ):
            bad = np.flatnonzero((mine != theirs).any(axis=1))
            if bad.size:
                i = int(bad[0])
                raise ValueError(
                    f"goal sequences: agent {i}'s {name} {tuple(mine[i].tolist())} differs from the "
                    f"instance's {tuple(theirs[i].tolist())} (build it with GoalSequences.instance)"
                )

    def instance(self, obstacles: np.ndarray, name: str = "") -> Instance:
        """The instance these sequences start from: their starts and first goals on `obstacles`."""
        self.check_map(obstacles)
        return Instance(obstacles, self.starts, np.stack([g[0] for g in self.goals]), name=name)


def read_goal_file(
    path: str | PathLike, obstacles: np.ndarray | None = None, num_agents: int | None = None
) -> GoalSequences:
    """Parse a goal-sequence file; with `obstacles` / `num_agents`, also check it against that map
    and agent count. A ValueError names the line (or agent and cell); nothing is returned half-read."""
    rows = [
        (n, line.split()) for n, line in enumerate(_read_lines(path), 1) if line.strip() and line[0] != "#"
    ]
    if len(rows) < len(HEADER):
        raise ValueError(f"{path}: expected the header lines {', '.join(HEADER)}")
    values = {}
    for key, (n, tokens) in zip(HEADER, rows):
        if len(tokens) != 2 or tokens[0] != key:
            raise ValueError(f"{path}: line {n}: expected '{key} <value>', got {' '.join(tokens)!r}")
        values[key] = tokens[1]
    if values["type"] != "goal-sequences":
        raise ValueError(f"{path}: line {rows[0][0]}: type must be goal-sequences, got {values['type']!r}")
    h, w, m = (_positive_int(path, rows[i][0], k, values[k]) for i, k in enumerate(HEADER) if i)
    body = rows[len(HEADER) :]
    if len(body) != m:
        raise ValueError(f"{path}: agents {m} in the header, but {len(body)} agent lines")
    starts, goals = [], []
    for n, tokens in body:
        if tokens.count(":") != 1 or tokens.index(":") != 2:
            raise ValueError(f"{path}: line {n}: expected 'x y : x1 y1 ...', got {' '.join(tokens)!r}")
        numbers = tokens[:2] + tokens[3:]
        try:
            xy = np.array([int(t) for t in numbers], dtype=np.int64).reshape(-1, 2)
        except ValueError:
            raise ValueError(
                f"{path}: line {n}: cells must be integer x y pairs, got {' '.join(tokens)!r}"
            ) from None
        if len(xy) < 2:
            raise ValueError(f"{path}: line {n}: an agent needs at least one goal")
        rc = xy[:, ::-1].copy()
        starts.append(rc[0])
        goals.append(rc[1:])
    sequences = GoalSequences(h, w, np.stack(starts), tuple(goals))
    if num_agents is not None and num_agents != m:
        raise ValueError(f"{path}: holds {m} agents, expected {num_agents}")
    sequences.check_map(np.zeros((h, w), dtype=bool) if obstacles is None else obstacles)
    return sequences


def write_goal_file(path: str | PathLike, sequences: GoalSequences) -> None:
    """Write `sequences` in the format `read_goal_file` reads (atomically)."""
    lines = [
        "type goal-sequences",
        f"height {sequences.height}",
        f"width {sequences.width}",
        f"agents {sequences.num_agents}",
    ]
    for (sr, sc), goals in zip(sequences.starts.tolist(), sequences.goals):
        cells = " ".join(f"{c} {r}" for r, c in goals.tolist())
        lines.append(f"{sc} {sr} : {cells}")
    _write_atomic(Path(path), "\n".join(lines) + "\n")
