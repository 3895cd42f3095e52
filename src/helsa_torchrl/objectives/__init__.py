"""HELSA objectives: COMA for the lower level (paper III-B.3) and dueling IQL for the upper level (III-A)."""

from .coma import COMALoss, counterfactual_advantage, masked_log_softmax
from .iql import (
    IQLLoss,
    ScheduledEGreedy,
    SMDPMultiStepTransform,
    make_egreedy,
    make_replay_buffer,
    make_target_updater,
    smdp_nstep_return,
)

__all__ = [
    "COMALoss",
    "IQLLoss",
    "SMDPMultiStepTransform",
    "ScheduledEGreedy",
    "counterfactual_advantage",
    "make_egreedy",
    "make_replay_buffer",
    "make_target_updater",
    "masked_log_softmax",
    "smdp_nstep_return",
]
