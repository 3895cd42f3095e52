"""Environment facades over `MAPFCore`: PettingZoo (primitive level) and the gymnasium joint view."""

from .core import MAPFCore
from .joint import PrimitiveJointEnv
from .options import OptionsJointEnv, OptionsParallelEnv
from .primitive import PrimitiveParallelEnv

__all__ = ["MAPFCore", "OptionsJointEnv", "OptionsParallelEnv", "PrimitiveJointEnv", "PrimitiveParallelEnv"]
