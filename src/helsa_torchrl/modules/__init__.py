"""Networks of both HELSA levels: residual encoder, two-stage communication, COMA critic, dueling Q."""

from .comm import MeanComm, PairBiLSTM, TwoStageAttention, gather_neighbors, neighbors_within
from .critic import CentralCritic
from .dueling import DuelingQNet
from .encoder import ResidualBlock, ResidualEncoder, stack_options_obs, stack_primitive_obs
from .factories import (
    COMM_MODES,
    GROUP,
    MaskedLogitsHead,
    NeighborComm,
    OptionsQNet,
    StackedObsNet,
    lower_actor,
    lower_actor_module,
    lower_critic_module,
    primitive_encoder_module,
    upper_qnet_module,
    upper_qvalue_actor,
)

__all__ = [
    "COMM_MODES",
    "GROUP",
    "CentralCritic",
    "DuelingQNet",
    "MaskedLogitsHead",
    "MeanComm",
    "NeighborComm",
    "OptionsQNet",
    "PairBiLSTM",
    "ResidualBlock",
    "ResidualEncoder",
    "StackedObsNet",
    "TwoStageAttention",
    "gather_neighbors",
    "lower_actor",
    "lower_actor_module",
    "lower_critic_module",
    "neighbors_within",
    "primitive_encoder_module",
    "stack_options_obs",
    "stack_primitive_obs",
    "upper_qnet_module",
    "upper_qvalue_actor",
]
