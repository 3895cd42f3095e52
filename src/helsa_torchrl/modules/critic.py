"""Centralised COMA critic (paper III-B.3): one row of Q over agent i's actions per agent.

The output is (..., n, n_actions), linear in agents x actions, instead of n_actions^n joint values: row
i holds Q(s, (a_-i, a_i')) for every a_i' with the other agents' actions fixed, which is exactly what the
counterfactual baseline sum_a' pi_i(a'|tau_i) Q(s, (a_-i, a')) of eq. 8 needs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .comm import gather_neighbors


class CentralCritic(nn.Module):
    """Q_i(s, a_-i, .) from agent i's encoding, the others' actions and pooled global features.

    Input row of agent i (all independent of agent i's own action):
      1. `features[..., i, :]` (D): agent i's own encoding (e.g. the residual encoder of its FoV);
      2. mean of `features` over the active agents (D), a permutation-invariant global state (pool=True);
      3. mean one-hot action of the other active agents (n_actions): the global action context;
      4. one-hot action of each of the K neighbour slots of `neighbors[..., i, :]` (K x n_actions), nearest
         first, zeros for empty (-1), masked or self slots: the actions that can collide with agent i;
      5. `state` (state_dim), an optional extra global vector broadcast to all agents.
    The width does not depend on n, so one critic serves every Table I scale.
    """

    def __init__(
        self,
        feature_dim: int,
        n_actions: int = 5,
        hidden: int = 128,
        max_neighbors: int = 8,
        pool: bool = True,
        state_dim: int = 0,
    ):
        super().__init__()
        self.n_actions = n_actions
        self.max_neighbors = max_neighbors
        self.pool = pool
        self.state_dim = state_dim
        width = feature_dim * (2 if pool else 1) + n_actions * (1 + max_neighbors) + state_dim
        self.net = nn.Sequential(
            nn.Linear(width, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, n_actions),
        )

    def forward(self, *inputs: torch.Tensor | None) -> torch.Tensor:
        """`critic_inputs`' arguments (features (..., n, D), actions (..., n) / (..., n, 1) indices or
        float one-hot, then neighbours, agent mask, state) -> Q (..., n, A)."""
        return self.net(self.critic_inputs(*inputs))

    def critic_inputs(
        self,
        features: torch.Tensor,
        actions: torch.Tensor,
        neighbors: torch.Tensor | None = None,
        agent_mask: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The (..., n, width) input rows described in the class docstring."""
        n = features.shape[-2]
        one_hot = self._one_hot(actions, features)  # (..., n, A)
        active = (
            torch.ones(features.shape[:-1], dtype=features.dtype, device=features.device)
            if agent_mask is None
            else agent_mask.to(features.dtype)
        ).unsqueeze(-1)  # (..., n, 1)
        one_hot = one_hot * active
        count = active.sum(-2, keepdim=True)  # (..., 1, 1)
        others = (one_hot.sum(-2, keepdim=True) - one_hot) / (count - active).clamp(min=1.0)
        parts = [features]
        if self.pool:
            pooled = (features * active).sum(-2, keepdim=True) / count.clamp(min=1.0)
            parts.append(pooled.expand_as(features))
        parts.append(others)
        if neighbors is None:
            neighbors = features.new_full((*features.shape[:-1], self.max_neighbors), -1, dtype=torch.long)
        if neighbors.shape[-1] != self.max_neighbors:
            raise ValueError(f"expected {self.max_neighbors} neighbour slots, got {neighbors.shape[-1]}")
        self_index = torch.arange(n, device=neighbors.device).unsqueeze(-1)
        filled = ((neighbors >= 0) & (neighbors != self_index)).unsqueeze(-1).to(features.dtype)
        parts.append((gather_neighbors(one_hot, neighbors) * filled).flatten(-2))
        if self.state_dim:
            if state is None:
                raise ValueError(f"this critic expects a global state of width {self.state_dim}")
            parts.append(state.unsqueeze(-2).expand(*features.shape[:-1], self.state_dim).to(features.dtype))
        return torch.cat(parts, dim=-1)

    def _one_hot(self, actions: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Actions as a float one-hot (..., n, A) from indices (..., n) / (..., n, 1) or a one-hot."""
        if actions.dtype.is_floating_point or actions.dtype == torch.bool:
            return actions.to(features.dtype)
        if actions.dim() == features.dim():  # (..., n, 1) indices, as TorchRL sometimes stores them
            actions = actions.squeeze(-1)
        return F.one_hot(actions.long(), self.n_actions).to(features.dtype)
