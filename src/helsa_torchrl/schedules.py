"""The upper level's one exploration schedule: epsilon linear in upper-level decisions.

Algorithm 1 starts epsilon at 1 and anneals it. Here it falls linearly from ``start`` to ``end`` over
``anneal_steps`` upper-level decisions (one per agent and option), then stays at ``end``
(``algorithm.upper.eps_start`` / ``eps_end`` / ``eps_anneal_steps``). The trainer evaluates it from
its decision counter and hands the value to both explorers through ``set_epsilon``: the options env's
epsilon-greedy module (`helsa_torchrl.objectives.make_egreedy`, whose own annealing is off) and the
primitive env's `helsa_torchrl.meta_controller.LearnedMetaController` (also in worker processes), so both
explore with the same epsilon and a resumed run continues the schedule from its counter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["LinearEpsilon", "check_epsilon", "epsilon_at"]


def check_epsilon(name: str, value: Any) -> float:
    """`value` as a float in [0, 1], or a ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    return float(value)


@dataclass(frozen=True)
class LinearEpsilon:
    """epsilon(d) = end + (start - end) * max(0, 1 - d / anneal_steps) after d upper-level decisions
    (``anneal_steps`` = 0: ``end`` from the start)."""

    start: float = 1.0
    end: float = 0.05
    anneal_steps: int = 50_000

    def __post_init__(self) -> None:
        check_epsilon("start", self.start)
        check_epsilon("end", self.end)
        if self.end > self.start:
            raise ValueError(f"end must be <= start = {self.start}, got {self.end!r}")
        if (
            isinstance(self.anneal_steps, bool)
            or not isinstance(self.anneal_steps, int)
            or self.anneal_steps < 0
        ):
            raise ValueError(f"anneal_steps must be an int >= 0, got {self.anneal_steps!r}")

    @classmethod
    def from_config(cls, upper: Any) -> LinearEpsilon:
        """The schedule of ``cfg.algorithm.upper`` (``eps_start``, ``eps_end``, ``eps_anneal_steps``)."""
        return cls(float(upper.eps_start), float(upper.eps_end), int(upper.eps_anneal_steps))

    def __call__(self, decisions: int) -> float:
        if decisions < 0:
            raise ValueError(f"decisions must be >= 0, got {decisions!r}")
        if self.anneal_steps == 0:
            return float(self.end)
        return float(self.end + (self.start - self.end) * max(0.0, 1.0 - decisions / self.anneal_steps))


def epsilon_at(decisions: int, start: float, end: float, anneal_steps: int) -> float:
    """`LinearEpsilon` (start, end, anneal_steps) after `decisions` upper-level decisions."""
    return LinearEpsilon(float(start), float(end), int(anneal_steps))(decisions)
