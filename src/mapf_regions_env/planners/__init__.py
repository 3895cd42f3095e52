"""Classical planners (torch-free): PIBT over the environment's observations, and LaCAM, a complete
centralised planner, with its plan replayed through the env by `LaCAMController`."""

from .central import LaCAMController
from .lacam import LaCAMPlanner, LaCAMResult, check_plan, lacam, plan_actions
from .pibt import (
    PIBTController,
    PIBTShield,
    PriorityTracker,
    distance_preferences,
    pibt_moves,
    priority_marks,
    rank_moves,
)

__all__ = [
    "LaCAMController",
    "LaCAMPlanner",
    "LaCAMResult",
    "PIBTController",
    "PIBTShield",
    "PriorityTracker",
    "check_plan",
    "distance_preferences",
    "lacam",
    "pibt_moves",
    "plan_actions",
    "priority_marks",
    "rank_moves",
]
