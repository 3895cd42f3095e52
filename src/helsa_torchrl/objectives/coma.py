"""COMA: counterfactual multi-agent policy gradients (paper III-B.3, eq. 8), written as a TorchRL loss.

TorchRL 0.14.1 ships no COMA loss; :class:`COMALoss` follows the layout of TorchRL's own ``DQNLoss`` /
``QMixerLoss`` (``_AcceptedKeys`` dataclass, ``set_keys``, ``convert_to_functional`` with target
parameters, ``make_value_estimator`` and a ``@dispatch`` forward returning ``loss_*`` entries).

Data layout (group ``"agents"``, ``n`` agents, ``A`` actions, a batch of trajectories ``[*B, T]``; the
time dimension is the tensordict dimension named ``"time"`` if any, else the last one, as in TorchRL's
value estimators; for independent one-step transitions use ``td.unsqueeze(-1)``)::

    ("agents", "action")                 [*B, T, n] long  (also [*B, T, n, 1] long, or one-hot [*B, T, n, A])
    ("agents", "mask")          optional [*B, T, n] bool   True = live agent; False = finished/absent
    ("agents", "action_mask")   optional [*B, T, n, A] bool  actions allowed to the actor's softmax
    ("next", "agents", "reward")         [*B, T, n, 1]    team reward, broadcast to every agent
    ("next", "agents", "done")           [*B, T, n, 1]    end of trajectory (terminated or truncated)
    ("next", "agents", "terminated")     [*B, T, n, 1]    end of episode: no bootstrap
    ("next", "agents", "action")  optional [*B, T, n]     the joint action taken at the next state
    + the in_keys of the actor and of the critic, at the root and under "next".

Networks (any ``TensorDictModule``; plain ``nn.Module`` s are not accepted because the keys matter):

* ``actor_network`` reads the agents' observations and writes ``("agents", "logits")`` ``[..., n, A]``.
  The loss runs it itself (the gradient of ``loss_actor`` flows through ``log pi``) and applies the
  optional action mask before the softmax. A recurrent actor (``tau_i``) must carry its hidden state as
  tensordict entries.
* ``critic_network`` is COMA's centralised critic. It reads the state/observations and the joint action
  ``("agents", "action")`` and writes ``("agents", "state_action_value")`` ``[..., n, A]``: entry
  ``[i, a']`` is ``Q(s, (a_-i, a'))``, the joint value when agent ``i`` swaps its action for ``a'`` while
  the others keep theirs. The critic decides how it hides agent ``i``'s own action from row ``i``.

What the loss computes (per live agent ``i``, ``m`` = number of live (agent, step) entries):

* ``Q_i = Q(s, a)``, gathered from the critic's row ``i`` at the taken action ``a_i``;
* ``pi_i`` = (masked) softmax of the actor logits;
* counterfactual baseline ``b_i = sum_a' pi_i(a') Q(s, (a_-i, a'))`` and advantage ``A_i = Q_i - b_i``
  (eq. 8), both computed without gradient (critic values and ``pi`` detached);
* ``loss_actor = -sum_i A_i log pi_i(a_i) / m`` (``actor_loss="sampled"``, COMA's and the paper's);
  ``actor_loss="expected"`` (opt-in, not in the paper) uses every action's counterfactual advantage,
  ``-sum_i sum_a' pi_i(a') A_i(a') / m`` with ``A_i(a') = Q(s, (a_-i, a')) - b_i`` detached: the same
  expected gradient without the sampling noise of the taken action (the "all-action" or mean
  actor-critic estimator, Allen et al. 2017);
* critic target ``y_i``: TD(lambda) return (TorchRL value estimator, default
  :class:`~torchrl.objectives.value.TDLambdaEstimator`) bootstrapped from the TARGET critic at the next
  state and next joint action: ``Q'(s_{t+1}, a_{t+1})``; ``loss_critic = sum_i d(Q_i, y_i) / m`` with
  ``d`` = squared error (``"l2"``, default), ``"smooth_l1"`` or ``"l1"``;
* ``loss_entropy = -entropy_coef * sum_i H(pi_i) / m`` (only written when ``entropy_coef != 0``).

The next joint action ``a_{t+1}`` is ``("next", "agents", "action")`` if the batch has it; otherwise it
is ``action[t + 1]`` inside the trajectory, and at the trajectory's last step and after a ``done`` (where
``action[t + 1]`` belongs to another episode or is missing) it is sampled from the current actor at the
next observation (without gradient). After ``terminated`` the bootstrap is multiplied by 0 anyway.

The target critic (``delay_critic=True``) is a copy of the critic made at construction; update it
outside the loss with ``SoftUpdate(loss, tau=...)`` or ``HardUpdate`` (see
:func:`helsa_torchrl.objectives.iql.make_target_updater` for ``HardUpdate``'s off-by-one).

Set gamma / lambda with ``loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.99, lmbda=0.8)``
(the TorchRL default is gamma 0.99, lambda 0.95). ``TD0`` and ``TD1`` are accepted too.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator, distance_loss
from torchrl.objectives.value import TD1Estimator, TDLambdaEstimator, ValueEstimatorBase

__all__ = ["COMALoss", "counterfactual_advantage", "masked_log_softmax"]

_LOSS_FUNCTIONS = ("l2", "smooth_l1", "l1")


def masked_log_softmax(logits: torch.Tensor, action_mask: torch.Tensor | None = None) -> torch.Tensor:
    """``log_softmax`` over the last dim with forbidden actions (``action_mask`` False) at probability 0.

    Rows whose mask forbids everything (finished agents) fall back to the unmasked softmax so that no
    NaN appears; such rows must be excluded by the agent mask anyway.
    """
    if action_mask is not None:
        action_mask = action_mask.to(torch.bool)
        action_mask = action_mask | ~action_mask.any(-1, keepdim=True)
        logits = logits.masked_fill(~action_mask, torch.finfo(logits.dtype).min)
    return torch.log_softmax(logits, dim=-1)


def counterfactual_advantage(
    state_action_value: torch.Tensor, probs: torch.Tensor, action: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """COMA eq. 8 on plain tensors.

    Args:
        state_action_value: ``[..., n, A]``, entry ``[i, a']`` = ``Q(s, (a_-i, a'))``.
        probs: ``[..., n, A]`` the policies ``pi_i``.
        action: ``[..., n]`` long, the taken actions.

    Returns:
        ``(advantage, q_taken, baseline)``, each ``[..., n, 1]``, with
        ``baseline = sum_a' pi_i(a') Q(s, (a_-i, a'))`` and ``advantage = q_taken - baseline``.
    """
    q_taken = state_action_value.gather(-1, action.unsqueeze(-1))
    baseline = (probs * state_action_value).sum(-1, keepdim=True)
    return q_taken - baseline, q_taken, baseline


class COMALoss(LossModule):
    """Counterfactual multi-agent actor-critic loss (see the module docstring for the data layout).

    Args:
        actor_network (TensorDictModule): writes ``tensor_keys.logits`` ``[..., n, A]``.
        critic_network (TensorDictModule): reads the joint action ``tensor_keys.action`` and writes
            ``tensor_keys.state_action_value`` ``[..., n, A]``.

    Keyword Args:
        loss_critic_type (str): ``"l2"`` (default, squared error), ``"smooth_l1"`` or ``"l1"``.
        entropy_coef (float): weight of the entropy bonus; ``0`` (default) disables ``loss_entropy``.
        delay_critic (bool): keep a target critic (``target_critic_network_params``) for the TD targets.
            Defaults to ``True``. With ``False`` the targets use the (detached) online critic.
        time_dim (int, optional): time dimension of the input tensordict; defaults to the dimension
            named ``"time"``, else the last one.
        actor_loss (str): ``"sampled"`` (default: ``-A_i log pi_i(a_i)`` at the taken action) or
            ``"expected"`` (``-sum_a' pi_i(a') A_i(a')`` over every action; see the module docstring).
        reduction (str): ``"mean"`` (default: sums divided by the number of live agent-steps) or
            ``"sum"``.

    Returns (forward): a TensorDict with ``loss_actor``, ``loss_critic``, ``loss_entropy`` (if
    ``entropy_coef != 0``) and detached diagnostics ``advantage_mean``, ``advantage_std``,
    ``baseline_mean``, ``q_taken_mean``, ``value_target_mean``, ``td_error_abs_mean``, ``entropy``,
    ``live_agents``. The detached advantage and TD target are also written into the input tensordict
    at ``tensor_keys.advantage`` / ``tensor_keys.value_target`` (``[..., n, 1]``).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set them with ``loss.set_keys(name=key)``).

        Attributes:
            action: taken joint action, read at the root. ``("agents", "action")``.
            next_action: joint action at the next state, used for the bootstrap if present.
                ``("next", "agents", "action")`` (a full key, already under ``"next"``).
            logits: actor output. ``("agents", "logits")``.
            action_mask: optional allowed-action mask for the actor softmax. ``("agents", "action_mask")``.
            mask: optional live-agent mask ``[..., n]``. ``("agents", "mask")``.
            state_action_value: critic output ``[..., n, A]``. ``("agents", "state_action_value")``.
            value: where ``Q(s, a)`` ``[..., n, 1]`` is written for the value estimator.
                ``("agents", "chosen_action_value")``.
            advantage: written, detached. ``("agents", "advantage")``.
            value_target: written, detached. ``("agents", "value_target")``.
            reward / done / terminated: read under ``"next"``. ``("agents", "reward")`` etc.
        """

        action: NestedKey = ("agents", "action")
        next_action: NestedKey = ("next", "agents", "action")
        logits: NestedKey = ("agents", "logits")
        action_mask: NestedKey = ("agents", "action_mask")
        mask: NestedKey = ("agents", "mask")
        state_action_value: NestedKey = ("agents", "state_action_value")
        value: NestedKey = ("agents", "chosen_action_value")
        advantage: NestedKey = ("agents", "advantage")
        value_target: NestedKey = ("agents", "value_target")
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = ("agents", "done")
        terminated: NestedKey = ("agents", "terminated")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TDLambda
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)
    out_keys = ["loss_actor", "loss_critic", "loss_entropy"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    critic_network: TensorDictModule
    critic_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        critic_network: TensorDictModule,
        *,
        loss_critic_type: str = "l2",
        entropy_coef: float = 0.0,
        delay_critic: bool = True,
        time_dim: int | None = None,
        reduction: str = "mean",
        actor_loss: str = "sampled",
    ) -> None:
        super().__init__()
        if actor_loss not in ("sampled", "expected"):
            raise ValueError(f"actor_loss must be 'sampled' or 'expected', got {actor_loss!r}")
        self.actor_loss = actor_loss
        if loss_critic_type not in _LOSS_FUNCTIONS:
            raise ValueError(f"loss_critic_type must be one of {_LOSS_FUNCTIONS}, got {loss_critic_type!r}")
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
        for name, net in (("actor_network", actor_network), ("critic_network", critic_network)):
            if not isinstance(net, TensorDictModule):
                raise TypeError(f"{name} must be a TensorDictModule (its keys matter), got {type(net)}")
        self._in_keys = None
        self.loss_critic_type = loss_critic_type
        self.entropy_coef = float(entropy_coef)
        self.delay_critic = delay_critic
        self.time_dim = time_dim
        self.reduction = reduction
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(critic_network, "critic_network", create_target_params=delay_critic)

    # ------------------------------------------------------------------ keys and value estimator
    def _estimator_keys(self) -> dict[str, NestedKey]:
        keys = self.tensor_keys
        return {
            "advantage": keys.advantage,
            "value_target": keys.value_target,
            "value": keys.value,
            "reward": keys.reward,
            "done": keys.done,
            "terminated": keys.terminated,
        }

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(**self._estimator_keys())
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        nets = (self.actor_network, self.critic_network)
        in_keys = [
            keys.action,
            ("next", keys.reward),
            ("next", keys.done),
            ("next", keys.terminated),
            *[key for net in nets for key in net.in_keys],
            *[("next", key) for net in nets for key in net.in_keys if key != keys.action],
        ]
        self._in_keys = list(dict.fromkeys(unravel_key(key) for key in in_keys))

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds the TD-target estimator (``TDLambda`` by default; ``TD0``/``TD1`` accepted).

        ``gamma`` / ``lmbda`` go in ``hyperparams``. The estimator gets no value network: the loss feeds
        it the target critic's ``Q'(s_{t+1}, a_{t+1})`` as ``next_value``.
        """
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            LossModule.make_value_estimator(self, value_type, **hyperparams)
            self._value_estimator.set_keys(**self._estimator_keys())
        else:
            hyperparams.setdefault("value_network", None)
            dispatch_value_estimator(
                self,
                value_type,
                supported=self.SUPPORTED_VALUE_ESTIMATORS,
                tensor_keys=self._estimator_keys(),
                **hyperparams,
            )
        estimator = self._value_estimator
        if isinstance(estimator, TDLambdaEstimator) and float(estimator.gamma * estimator.lmbda) < 1e-6:
            # torchrl 0.14.1: the vectorised TD(lambda) crashes (IndexError in _custom_conv1d) when
            # gamma * lambda is below its 1e-7 filter threshold, e.g. lambda = 0; the loop version works.
            estimator.vectorized = False
        return self

    # ------------------------------------------------------------------ helpers
    def _time_dim(self, tensordict: TensorDictBase) -> int:
        if self.time_dim is not None:
            return self.time_dim % tensordict.ndim
        if tensordict._has_names():
            for i, name in enumerate(tensordict.names):
                if name == "time":
                    return i
        return tensordict.ndim - 1

    def _action_index(self, action: torch.Tensor, n_actions: int, logits_ndim: int) -> torch.Tensor:
        if action.ndim == logits_ndim:
            if action.shape[-1] == n_actions and n_actions > 1:
                return action.argmax(-1)  # one-hot
            return action.squeeze(-1).long()
        return action.long()

    def _run_actor(self, tensordict: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        with params.to_module(self.actor_network, preserve_module_state=False):
            out = self.actor_network(tensordict)
        logits = out.get(self.tensor_keys.logits)
        action_mask = tensordict.get(self.tensor_keys.action_mask, None)
        return masked_log_softmax(logits, action_mask)

    def _next_joint_action(
        self, td: TensorDictBase, action: torch.Tensor, n_actions: int, logits_ndim: int, time_dim: int
    ) -> torch.Tensor:
        """``a_{t+1}`` in the format of ``action``: shifted inside trajectories, sampled at boundaries."""
        keys = self.tensor_keys
        given = td.get(keys.next_action, None)
        if given is not None:
            return given
        done = td.get(("next", keys.done))  # [..., n, 1]
        T = td.shape[time_dim]
        shifted = torch.cat([action.narrow(time_dim, 1, T - 1), action.narrow(time_dim, T - 1, 1)], time_dim)
        boundary = done.squeeze(-1).clone()  # [..., n]
        last = [slice(None)] * boundary.ndim
        last[time_dim] = T - 1
        boundary[tuple(last)] = True
        with torch.no_grad():  # the actor runs only at the steps where some agent needs a sample
            rows = boundary.any(-1)  # [*B, T]
            next_td = td.get("next")[rows]
            log_probs = self._run_actor(next_td, self.actor_network_params.data)
            sampled = torch.zeros_like(boundary, dtype=torch.long)
            sampled[rows] = torch.distributions.Categorical(logits=log_probs).sample()  # [..., n]
        if action.ndim == logits_ndim and action.shape[-1] == n_actions and n_actions > 1:
            sampled = torch.nn.functional.one_hot(sampled, n_actions).to(action.dtype)
            cond = boundary.unsqueeze(-1)
        elif action.ndim == logits_ndim:
            sampled = sampled.unsqueeze(-1).to(action.dtype)
            cond = boundary.unsqueeze(-1)
        else:
            sampled = sampled.to(action.dtype)
            cond = boundary
        return torch.where(cond, sampled, shifted)

    def _reduce(self, value: torch.Tensor, mask: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        total = torch.where(mask, value, torch.zeros_like(value)).sum()
        return total / count if self.reduction == "mean" else total

    # ------------------------------------------------------------------ forward
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if tensordict.ndim < 1:
            raise ValueError("COMALoss expects a [*B, T] batch of trajectories (use td.unsqueeze(-1)).")
        time_dim = self._time_dim(tensordict)
        td = tensordict.clone(False)

        # actor: pi_i(.|tau_i), with gradient
        log_probs = self._run_actor(td, self.actor_network_params)  # [..., n, A]
        n_actions = log_probs.shape[-1]
        action = td.get(keys.action)
        a_idx = self._action_index(action, n_actions, log_probs.ndim)  # [..., n]

        # online critic: Q(s, (a_-i, a')) for every a'
        with self.critic_network_params.to_module(self.critic_network, preserve_module_state=False):
            self.critic_network(td)
        q_all = td.get(keys.state_action_value)  # [..., n, A]
        q_taken = q_all.gather(-1, a_idx.unsqueeze(-1))  # [..., n, 1]
        td.set(keys.value, q_taken)

        # target critic at (s_{t+1}, a_{t+1}) -> TD(lambda) targets
        with torch.no_grad():
            next_action = self._next_joint_action(td, action, n_actions, log_probs.ndim, time_dim)
            next_td = td.get("next").clone(False)
            next_td.set(keys.action, next_action)
            with self.target_critic_network_params.to_module(
                self.critic_network, preserve_module_state=False
            ):
                self.critic_network(next_td)
            next_q_all = next_td.get(keys.state_action_value)
            next_idx = self._action_index(next_action, n_actions, log_probs.ndim)
            next_value = next_q_all.gather(-1, next_idx.unsqueeze(-1))  # [..., n, 1]
            estimator = self.value_estimator
            if isinstance(estimator, (TDLambdaEstimator, TD1Estimator)):
                target = estimator.value_estimate(td, next_value=next_value, time_dim=time_dim)
            else:
                target = estimator.value_estimate(td, next_value=next_value)

        # live-agent mask [..., n, 1]
        mask = td.get(keys.mask, None)
        if mask is None:
            mask = torch.ones(a_idx.shape, dtype=torch.bool, device=a_idx.device)
        mask = mask.to(torch.bool).reshape(a_idx.shape).unsqueeze(-1)
        count = mask.sum().clamp_min(1).to(q_taken.dtype)

        # critic loss (only the critic gets this gradient)
        critic_err = distance_loss(q_taken, target, self.loss_critic_type)
        loss_critic = self._reduce(critic_err, mask, count)

        # counterfactual advantage, eq. 8 (no gradient)
        probs = log_probs.exp()
        advantage, _, baseline = counterfactual_advantage(q_all.detach(), probs.detach(), a_idx)
        if self.actor_loss == "expected":  # every action's advantage, weighted by pi (with gradient)
            every = q_all.detach() - baseline
            loss_actor = self._reduce(-(probs * every).sum(-1, keepdim=True), mask, count)
        else:
            log_pi_taken = log_probs.gather(-1, a_idx.unsqueeze(-1))  # [..., n, 1]
            loss_actor = self._reduce(-(advantage * log_pi_taken), mask, count)
        entropy = -(probs * log_probs).sum(-1, keepdim=True)  # [..., n, 1]

        out = TensorDict({"loss_actor": loss_actor, "loss_critic": loss_critic}, [])
        if self.entropy_coef != 0.0:
            out.set("loss_entropy", -self.entropy_coef * self._reduce(entropy, mask, count))

        with torch.no_grad():
            live = mask.to(q_taken.dtype)
            live_count = live.sum().clamp_min(1)
            adv_mean = (advantage * live).sum() / live_count
            adv_var = (((advantage - adv_mean) ** 2) * live).sum() / live_count
            zeros = torch.zeros_like(advantage)
            out.update(
                {
                    "advantage_mean": adv_mean,
                    "advantage_std": adv_var.sqrt(),
                    "baseline_mean": (torch.where(mask, baseline, zeros)).sum() / live_count,
                    "q_taken_mean": (torch.where(mask, q_taken.detach(), zeros)).sum() / live_count,
                    "value_target_mean": (torch.where(mask, target, zeros)).sum() / live_count,
                    "td_error_abs_mean": torch.where(mask, (q_taken.detach() - target).abs(), zeros).sum()
                    / live_count,
                    "entropy": torch.where(mask, entropy.detach(), zeros).sum() / live_count,
                    "live_agents": mask.sum().to(q_taken.dtype),
                }
            )
        tensordict.set(keys.advantage, advantage.detach())
        tensordict.set(keys.value_target, target.detach())
        self._clear_weakrefs(
            tensordict, out, "actor_network_params", "critic_network_params", "target_critic_network_params"
        )
        return out
