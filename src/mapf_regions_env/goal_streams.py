"""Where lifelong agents' next goals come from (``EnvConfig.on_goal="restart"``).

A stream answers `arrive(agents, cells)` for agents that just stepped onto their goals (`cells`,
flat): which arrivals count as a goal reached, and each agent's next goal (-1: none, it stays on
this one). Both kinds are per agent, so an agent's goals never depend on the other agents' progress.
"""

from __future__ import annotations

import numpy as np

from .instances import Instance

STREAM_TAG = 0x60A15  # mixed into every agent's seed, so goal streams never share the instance's draws


class SeededGoals:
    """Each agent's own `np.random.Generator`, seeded from (episode seed, agent index), drawing its
    next goal uniformly among the free cells of its component other than the cell it stands on."""

    def __init__(self, instance: Instance, seed: int):
        labels = instance.components.ravel()
        free = np.flatnonzero(labels > 0)
        order = np.argsort(labels[free], kind="stable")
        self.cells = free[order]  # free cells grouped by component, ascending within each
        self.start = np.searchsorted(labels[self.cells], np.arange(labels.max() + 2))
        self.labels = labels
        self.seed = int(seed)
        self.rngs: dict[int, np.random.Generator] = {}  # made when an agent first needs one

    def rng(self, agent: int) -> np.random.Generator:
        if agent not in self.rngs:
            self.rngs[agent] = np.random.default_rng([self.seed, agent, STREAM_TAG])
        return self.rngs[agent]

    def arrive(self, agents: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every arrival counts; the next goal of each agent from its own generator."""
        new = np.empty(agents.size, dtype=np.int64)
        for k, (agent, cell) in enumerate(zip(agents.tolist(), cells.tolist())):
            lab = self.labels[cell]
            lo, hi = self.start[lab], self.start[lab + 1]
            if hi - lo < 2:  # a one-cell component: nowhere else to go
                new[k] = -1
                continue
            i = lo + int(self.rng(agent).integers(hi - lo - 1))
            own = lo + int(np.searchsorted(self.cells[lo:hi], cell))
            new[k] = self.cells[i + (i >= own)]  # skip the agent's own cell
        return np.ones(agents.size, dtype=bool), new


class SequenceGoals:
    """Each agent's goals in the order a `goal_files.GoalSequences` lists them; after its last one it
    stays there (that arrival counts once)."""

    def __init__(self, sequences, width: int):
        self.goals = [g[:, 0] * width + g[:, 1] for g in sequences.goals]
        self.index = np.zeros(len(self.goals), dtype=np.int64)  # each agent's current goal
        self.finished = np.zeros(len(self.goals), dtype=bool)  # its last goal reached and counted

    def arrive(self, agents: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        counted = ~self.finished[agents]
        new = np.full(agents.size, -1, dtype=np.int64)
        for k, agent in enumerate(agents.tolist()):
            nxt = self.index[agent] + 1
            if nxt < self.goals[agent].size:
                self.index[agent] = nxt
                new[k] = self.goals[agent][nxt]
            else:
                self.finished[agent] = True
        return counted, new


def goal_stream(instance: Instance, seed: int, sequences=None) -> SeededGoals | SequenceGoals:
    """The stream of a lifelong episode: the file's sequences when given, else seeded per agent."""
    if sequences is not None:
        return SequenceGoals(sequences, instance.shape[1])
    return SeededGoals(instance, seed)
