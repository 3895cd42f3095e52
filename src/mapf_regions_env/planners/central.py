"""A centralised planner as the environment's low-level controller: plan the whole instance, then
replay the plan one move per env step, replanning from wherever the agents actually stand when that
is not where the plan has them (another controller drove them, or a move was undone)."""

from __future__ import annotations

import numpy as np

from ..instances import Instance
from .lacam import LaCAMPlanner, plan_actions


class LaCAMController:
    """LaCAM (`LaCAMPlanner`) as a low-level controller on the stacked observations plus `position`.

    `bind(instance)` before each episode. Each call returns the plan's next moves; a configuration
    off the plan is planned from again, so the moves at any state are the first moves of a LaCAM
    plan from that state (the teacher's labels under DAgger). When a plan is not found within
    `time_limit` the agents stay, and `failed` counts such calls."""

    def __init__(self, seed: int | None = 0, time_limit: float = 60.0, refine: bool = False):
        if not time_limit > 0:
            raise ValueError(f"time_limit must be > 0, got {time_limit!r}")
        self.seed = seed
        self.time_limit = float(time_limit)
        self.refine = refine
        self.planner: LaCAMPlanner | None = None
        self.failed = 0
        self.plans = 0

    def bind(self, instance: Instance) -> None:
        """Plan on `instance`'s map towards its goals from now on (keeps no plan of an earlier one)."""
        self.planner = LaCAMPlanner(instance.obstacles, instance.goals, seed=self.seed)
        self.paths: np.ndarray | None = None
        self.k = 0

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.planner is None:
            raise RuntimeError("call bind(instance) before the first step")
        if "position" not in obs:
            raise ValueError(f"observations must hold 'position', got {sorted(obs)}")
        pos = np.asarray(obs["position"], dtype=np.int64)
        paths = self.paths
        if paths is None or self.k >= len(paths) or not np.array_equal(paths[self.k], pos):
            result = self.planner.plan(pos, time_limit=self.time_limit, refine=self.refine)
            self.plans += 1
            if not result.solved:
                self.failed += 1
            self.paths = paths = result.paths if result.solved else pos[None]
            self.k = 0
        if self.k + 1 >= len(paths):  # at the end of the plan: on the goals, or no plan
            return np.zeros(len(pos), dtype=np.int64)
        self.k += 1
        return plan_actions(paths[self.k - 1 : self.k + 1])[0]
