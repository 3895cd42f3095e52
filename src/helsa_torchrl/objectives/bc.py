"""Behaviour cloning for the COMA actor, written as a TorchRL loss (imitation warm start).

:class:`BCLoss` runs the actor (any ``TensorDictModule`` writing ``("agents", "logits")``) and scores its
masked softmax against an expert's action per agent: ``loss_bc`` is the mean cross-entropy
``-log pi_i(a*_i)`` over the live agents whose expert action the action mask allows, and the loss also
reports the actor's ``accuracy`` (masked argmax == expert action) and mean ``entropy`` on the same
entries. Keys follow TorchRL's ``_AcceptedKeys`` / ``set_keys`` convention, as `COMALoss` does.

:func:`policy_kl` is the divergence ``KL(reference || actor)`` the fine-tuning phase adds, decaying,
to keep the COMA actor near its warm-start policy.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from .coma import masked_log_softmax

__all__ = ["BCLoss", "policy_kl"]


class BCLoss(LossModule):
    """Masked cross-entropy of the actor's logits against expert actions (``[*B, n]`` long).

    Entries whose expert action the action mask forbids (or that the optional live-agent mask drops)
    are left out of the mean; ``labelled`` reports how many entries counted.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``set_keys``.

        Attributes:
            expert_action: the expert's action per agent ``[*B, n]`` long. ``("agents", "expert_action")``.
            logits: actor output ``[*B, n, A]``. ``("agents", "logits")``.
            action_mask: optional allowed-action mask ``[*B, n, A]``. ``("agents", "action_mask")``.
            mask: optional live-agent mask ``[*B, n]``. ``("agents", "mask")``.
        """

        expert_action: NestedKey = ("agents", "expert_action")
        logits: NestedKey = ("agents", "logits")
        action_mask: NestedKey = ("agents", "action_mask")
        mask: NestedKey = ("agents", "mask")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(self, actor_network: TensorDictModule, *, reduction: str = "mean") -> None:
        super().__init__()
        if not isinstance(actor_network, TensorDictModule):
            raise TypeError(f"actor_network must be a TensorDictModule, got {type(actor_network)}")
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
        self.reduction = reduction
        self.convert_to_functional(actor_network, "actor_network")

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return list(dict.fromkeys([keys.expert_action, *self.actor_network.in_keys]))

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        td = tensordict.clone(False)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            self.actor_network(td)
        action_mask = td.get(keys.action_mask, None)
        log_probs = masked_log_softmax(td.get(keys.logits), action_mask)  # [*B, n, A]
        expert = td.get(keys.expert_action, None)
        if expert is None:
            raise KeyError(
                f"BCLoss: no expert actions at {keys.expert_action} (see set_keys(expert_action=...))"
            )
        expert = expert.long()
        if expert.ndim == log_probs.ndim:
            expert = expert.squeeze(-1)
        n_actions = log_probs.shape[-1]
        valid = (expert >= 0) & (expert < n_actions)
        safe = expert.clamp(0, n_actions - 1)
        if action_mask is not None:
            valid &= action_mask.to(torch.bool).gather(-1, safe.unsqueeze(-1)).squeeze(-1)
        live = td.get(keys.mask, None)
        if live is not None:
            valid &= live.to(torch.bool).reshape(valid.shape)
        count = valid.sum()
        nll = -log_probs.gather(-1, safe.unsqueeze(-1)).squeeze(-1)
        total = torch.where(valid, nll, torch.zeros_like(nll)).sum()
        loss = total / count.clamp_min(1) if self.reduction == "mean" else total
        with torch.no_grad():
            denom = count.clamp_min(1).to(log_probs.dtype)
            correct = (log_probs.argmax(-1) == expert) & valid
            probs = log_probs.exp()
            entropy = -(probs * log_probs).sum(-1)
            out = TensorDict(
                {
                    "loss_bc": loss,
                    "accuracy": correct.sum().to(log_probs.dtype) / denom,
                    "entropy": torch.where(valid, entropy, torch.zeros_like(entropy)).sum() / denom,
                    "labelled": count.to(log_probs.dtype),
                },
                [],
            )
        out.set("loss_bc", loss)
        self._clear_weakrefs(tensordict, out, "actor_network_params")
        return out


def policy_kl(
    reference_logits: torch.Tensor,
    logits: torch.Tensor,
    action_mask: torch.Tensor | None = None,
    live: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean over agents of ``KL(pi_ref || pi)`` between two masked softmax policies ``[..., n, A]``
    (the gradient flows into `logits` only); `live` ``[..., n]`` drops finished agents."""
    ref = masked_log_softmax(reference_logits.detach(), action_mask)
    cur = masked_log_softmax(logits, action_mask)
    kl = (ref.exp() * (ref - cur)).sum(-1)
    if live is None:
        return kl.mean()
    live = live.to(torch.bool).reshape(kl.shape)
    return torch.where(live, kl, torch.zeros_like(kl)).sum() / live.sum().clamp_min(1)
