"""Classical planners over the environment's observations (torch-free)."""

from .pibt import PIBTController, PIBTShield, distance_preferences, pibt_moves

__all__ = ["PIBTController", "PIBTShield", "distance_preferences", "pibt_moves"]
