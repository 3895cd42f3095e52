"""HELSA objectives: COMA for the lower level (paper III-B.3), dueling IQL for the upper level (III-A), and
behaviour cloning for the lower level's imitation warm start (not in the paper)."""

from .bc import BCLoss, policy_kl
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
    "BCLoss",
    "COMALoss",
    "IQLLoss",
    "SMDPMultiStepTransform",
    "ScheduledEGreedy",
    "counterfactual_advantage",
    "make_egreedy",
    "make_replay_buffer",
    "make_target_updater",
    "masked_log_softmax",
    "policy_kl",
    "smdp_nstep_return",
]
