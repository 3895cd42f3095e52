"""The factories that wrap the networks as TensorDict modules of both levels, keyed as the TorchRL
bridge (`helsa_torchrl.envs`) names the "agents" group.

Read keys: (group, "observation", <obs key>), (group, "action_mask") (bool), (group, "mask") (active
agents; optional) and (group, "position") (int (n, 2) cells; the bridge writes it). Written keys:
(group, "embedding"), (group, "neighbors"), (group, "comm_embedding"), (group, "logits"), the COMA
critic's (group, "state_action_value") and the upper level's (group, "action_value").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MaskedCategorical, ProbabilisticActor, QValueModule

from ..config import COMM_MODES
from ..envs import GROUP
from .comm import MeanComm, TwoStageAttention, neighbors_within
from .critic import CentralCritic
from .dueling import DuelingQNet
from .encoder import PRIMITIVE_CHANNELS, ResidualEncoder, stack_options_obs, stack_primitive_obs

PRIMITIVE_OBS = ("agents", "obstacles", "heuristic")
OPTIONS_OBS = ("agents", "targets", "heuristic", "off_map")  # the image <N, T, H~> (+ off_map)
UPPER_QNET_OBS = (*OPTIONS_OBS, "came_from")  # what the upper Q network reads


def obs_keys(names: Sequence[str], group: str = GROUP) -> list[tuple[str, str, str]]:
    """Nested observation keys (group, "observation", name) for each name."""
    return [(group, "observation", name) for name in names]


class StackedObsNet(nn.Module):
    """Runs `net` on the image that `stack` builds from the observation tensors given positionally."""

    def __init__(self, net: nn.Module, names: Sequence[str], stack: Callable[[dict], torch.Tensor]):
        super().__init__()
        self.net = net
        self.names = tuple(names)
        self.stack = stack

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.net(self.stack(dict(zip(self.names, tensors))))


CAME_FROM_WIDTH = 5  # one-hot: 0 = no previous region, 1..4 = it lies up/down/left/right


class OptionsQNet(nn.Module):
    """`DuelingQNet` on the options image (`stack_options_obs`) with ``came_from`` as flat features."""

    def __init__(self, net: DuelingQNet):
        super().__init__()
        self.net = net

    def forward(
        self,
        agents: torch.Tensor,
        targets: torch.Tensor,
        heuristic: torch.Tensor,
        off_map: torch.Tensor,
        came_from: torch.Tensor,
    ) -> torch.Tensor:
        obs = {"agents": agents, "targets": targets, "heuristic": heuristic, "off_map": off_map}
        return self.net(stack_options_obs(obs), came_from)


class NeighborComm(nn.Module):
    """Neighbours within `radius` (Chebyshev, K nearest) of every agent, then `comm` over them
    (`TwoStageAttention`, or `MeanComm` for the ablation without attention)."""

    def __init__(self, comm: TwoStageAttention | MeanComm, radius: float):
        super().__init__()
        self.comm = comm
        self.radius = radius

    def forward(
        self, embedding: torch.Tensor, position: torch.Tensor, agent_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(comm_embedding (..., n, out_dim), neighbors (..., n, K))."""
        if agent_mask is not None:
            agent_mask = agent_mask.bool()
        neighbors = neighbors_within(position, self.radius, self.comm.max_neighbors, agent_mask)
        return self.comm(embedding, neighbors, agent_mask), neighbors


class MaskedLogitsHead(nn.Module):
    """MLP to action logits, with invalid actions (action_mask False) set to `neg_inf` (-inf).

    -inf gives them probability 0 exactly; an unmasked entropy sum(p log p) is then NaN (0 * -inf), so
    entropy code must mask again or use `MaskedCategorical.entropy`, or pass a finite `neg_inf`.
    """

    def __init__(self, in_dim: int, n_actions: int = 5, hidden: int = 128, neg_inf: float = float("-inf")):
        super().__init__()
        self.neg_inf = neg_inf
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, n_actions))

    def forward(self, features: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        return self.net(features).masked_fill(~action_mask.bool(), self.neg_inf)


OWN_CELL_FEATURES = 12  # the 4 heuristic bits of the agent's cell, agents and obstacles on its 4 neighbours


def neighbour_cells(grid: torch.Tensor) -> torch.Tensor:
    """(..., 4): a FoV map (..., l, l) at the centre's up / down / left / right neighbours (moves 1-4)."""
    c = grid.shape[-1] // 2
    return torch.stack([grid[..., r, q] for r, q in ((c - 1, c), (c + 1, c), (c, c - 1), (c, c + 1))], -1)


def own_cell_features(agents: torch.Tensor, obstacles: torch.Tensor, heuristic: torch.Tensor) -> torch.Tensor:
    """(..., 12) float: heuristic channels 0-3 at the FoV centre (the agent's cell), then the agent and
    obstacle maps at its up / down / left / right neighbours."""
    c = agents.shape[-1] // 2
    near = [neighbour_cells(agents), neighbour_cells(obstacles)]
    return torch.cat([heuristic[..., :, c, c], *near], -1).float()


def occupied_move_logits(logits: torch.Tensor, agents: torch.Tensor, penalty: float) -> torch.Tensor:
    """`logits` (..., 5) with `penalty` subtracted from each move into a neighbour cell the agent sees
    occupied in its own FoV agents map (..., l, l); "stay" and masked (-inf) moves are unchanged.

    A decoding rule on the agent's own observation (not a shield: other agents' choices are unknown);
    it makes bumping into an agent that does not move away less likely."""
    occupied = neighbour_cells(agents) > 0
    return torch.cat([logits[..., :1], logits[..., 1:] - penalty * occupied.to(logits.dtype)], -1)


class OwnCellSkip(nn.Module):
    """embedding' = relu(embedding + W [own-cell features]): a skip from the agent's own cell (its
    heuristic bits: which moves get closer to the subgoal; which neighbours are taken) past the CNN.

    The CNN sees the same bits but has to find the FoV centre among l x l positions first; from scratch
    that costs the lower level hundreds of updates before any advantage is informative (see
    `helsa_torchrl.train`). Opt-in (``model.own_cell_skip``); not in the paper.
    """

    def __init__(self, hidden: int):
        super().__init__()
        self.proj = nn.Linear(OWN_CELL_FEATURES, hidden)

    def forward(
        self, embedding: torch.Tensor, agents: torch.Tensor, obstacles: torch.Tensor, heuristic: torch.Tensor
    ) -> torch.Tensor:
        return torch.relu(embedding + self.proj(own_cell_features(agents, obstacles, heuristic)))


def _own_cell_module(hidden: int, group: str, key: str) -> TensorDictModule:
    """`OwnCellSkip` rewriting (group, key) from the observation keys."""
    return TensorDictModule(
        OwnCellSkip(hidden), in_keys=[(group, key), *obs_keys(PRIMITIVE_OBS, group)], out_keys=[(group, key)]
    )


def primitive_encoder_module(
    fov: int = 11,
    channels: int = 16,
    blocks: int = 2,
    hidden: int = 128,
    group: str = GROUP,
    out: str = "embedding",
) -> TensorDictModule:
    """<A, O, H> observation keys -> (group, out) embedding (..., n, hidden)."""
    net = StackedObsNet(
        ResidualEncoder(PRIMITIVE_CHANNELS, channels, blocks, hidden, fov), PRIMITIVE_OBS, stack_primitive_obs
    )
    return TensorDictModule(net, in_keys=obs_keys(PRIMITIVE_OBS, group), out_keys=[(group, out)])


def lower_actor_module(
    fov: int = 11,
    channels: int = 16,
    blocks: int = 2,
    hidden: int = 128,
    n_actions: int = 5,
    max_neighbors: int = 8,
    radius: float | None = None,
    tau: float = 1.0,
    group: str = GROUP,
    position_key: NestedKey | None = None,
    mask_key: NestedKey | None = None,
    comm: str = "attention",
    merge: str = "concat",
    own_cell_skip: bool = False,
) -> TensorDictSequential:
    """Encoder -> neighbour communication -> masked logits, writing (group, "logits").

    `radius` defaults to the FoV half-width (the paper's communication range is the FoV). The agent
    mask key defaults to (group, "mask"); when absent from the input every agent is active.
    `comm` picks Table III's lower level: ``"attention"`` (two-stage attention, HELSA), ``"mean"``
    (`MeanComm`: the neighbours' mean message, COMA+Comm) or ``"none"`` (no communication, COMA: the
    head reads the agent's own embedding and positions are not needed). `merge` ("concat" / "sum")
    joins a message to the agent's embedding. `own_cell_skip` adds `OwnCellSkip` after the encoder.
    """
    if comm not in COMM_MODES:
        raise ValueError(f"comm must be one of {COMM_MODES}, got {comm!r}")
    radius = fov // 2 if radius is None else radius
    position_key = (group, "position") if position_key is None else position_key
    mask_key = (group, "mask") if mask_key is None else mask_key
    encoder = primitive_encoder_module(fov, channels, blocks, hidden, group)
    if own_cell_skip:
        encoder = TensorDictSequential(encoder, _own_cell_module(hidden, group, "embedding"))
    if comm == "none":
        return TensorDictSequential(
            encoder,
            TensorDictModule(
                MaskedLogitsHead(hidden, n_actions, hidden),
                in_keys=[(group, "embedding"), (group, "action_mask")],
                out_keys=[(group, "logits")],
            ),
        )
    exchange = (
        TwoStageAttention(hidden, max_neighbors, tau, merge=merge)
        if comm == "attention"
        else MeanComm(hidden, max_neighbors, merge=merge)
    )
    return TensorDictSequential(
        encoder,
        TensorDictModule(
            NeighborComm(exchange, radius),
            in_keys=[(group, "embedding"), position_key, mask_key],
            out_keys=[(group, "comm_embedding"), (group, "neighbors")],
        ),
        TensorDictModule(
            MaskedLogitsHead(exchange.out_dim, n_actions, hidden),
            in_keys=[(group, "comm_embedding"), (group, "action_mask")],
            out_keys=[(group, "logits")],
        ),
    )


def lower_actor(module: TensorDictModule | None = None, group: str = GROUP, **kwargs) -> ProbabilisticActor:
    """ProbabilisticActor sampling (group, "action") from `MaskedCategorical` over the masked logits.

    Writes (group, "action_log_prob") too. `kwargs` go to `lower_actor_module` when no module is given.
    """
    module = lower_actor_module(group=group, **kwargs) if module is None else module
    return ProbabilisticActor(
        module,
        in_keys={"logits": (group, "logits"), "mask": (group, "action_mask")},
        out_keys=[(group, "action")],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
    )


def lower_critic_module(
    fov: int = 11,
    channels: int = 16,
    blocks: int = 2,
    hidden: int = 128,
    n_actions: int = 5,
    max_neighbors: int = 8,
    radius: float | None = None,
    group: str = GROUP,
    position_key: NestedKey | None = None,
    mask_key: NestedKey | None = None,
    out: str = "state_action_value",
    own_cell_skip: bool = False,
) -> TensorDictSequential:
    """COMA critic with its own encoder: observations, (group, "action") and positions -> Q (..., n, A).

    Writes (group, "critic_embedding"), (group, "neighbors") and the Q rows at (group, out).
    `own_cell_skip` adds `OwnCellSkip` after the encoder, as in `lower_actor_module`.
    """
    radius = fov // 2 if radius is None else radius
    position_key = (group, "position") if position_key is None else position_key
    mask_key = (group, "mask") if mask_key is None else mask_key
    encoder = primitive_encoder_module(fov, channels, blocks, hidden, group, out="critic_embedding")
    if own_cell_skip:
        encoder = TensorDictSequential(encoder, _own_cell_module(hidden, group, "critic_embedding"))
    return TensorDictSequential(
        encoder,
        TensorDictModule(
            _Neighbors(radius, max_neighbors),
            in_keys=[position_key, mask_key],
            out_keys=[(group, "neighbors")],
        ),
        TensorDictModule(
            CentralCritic(hidden, n_actions, hidden, max_neighbors),
            in_keys=[(group, "critic_embedding"), (group, "action"), (group, "neighbors"), mask_key],
            out_keys=[(group, out)],
        ),
    )


class _Neighbors(nn.Module):
    """`neighbors_within` as a module, for TensorDictModule."""

    def __init__(self, radius: float, max_neighbors: int):
        super().__init__()
        self.radius = radius
        self.max_neighbors = max_neighbors

    def forward(self, position: torch.Tensor, agent_mask: torch.Tensor | None = None) -> torch.Tensor:
        return neighbors_within(
            position, self.radius, self.max_neighbors, None if agent_mask is None else agent_mask.bool()
        )


def upper_qnet_module(
    view: int = 5,
    n_actions: int = 5,
    hidden: int = 128,
    channels: int = 16,
    blocks: int = 2,
    group: str = GROUP,
    stream_hidden: int | None = None,
) -> TensorDictModule:
    """<N, T, H~> observation keys -> dueling Q (group, "action_value") of shape (..., n, n_actions).

    The options image goes through the residual encoder; ``came_from`` (..., n, 5) joins its output
    before the dueling streams. `hidden` is the encoder's width, `stream_hidden` (default `hidden`) the
    value/advantage streams'."""
    net = OptionsQNet(
        DuelingQNet(
            view=view,
            n_actions=n_actions,
            hidden=hidden,
            channels=channels,
            blocks=blocks,
            stream_hidden=stream_hidden,
            extra=CAME_FROM_WIDTH,
        )
    )
    return TensorDictModule(net, in_keys=obs_keys(UPPER_QNET_OBS, group), out_keys=[(group, "action_value")])


def upper_qvalue_actor(
    spec, qnet: TensorDictModule | None = None, group: str = GROUP, **kwargs
) -> TensorDictSequential:
    """Greedy subgoal actor: dueling Q then `QValueModule` over the valid subgoals (action_mask).

    `spec` must be the env's composite `full_action_spec` (a leaf spec fails a shape check in 0.14).
    """
    qnet = upper_qnet_module(group=group, **kwargs) if qnet is None else qnet
    qvalue = QValueModule(
        spec=spec,
        action_value_key=(group, "action_value"),
        action_mask_key=(group, "action_mask"),
        out_keys=[(group, "action"), (group, "action_value"), (group, "chosen_action_value")],
    )
    return TensorDictSequential(qnet, qvalue)
