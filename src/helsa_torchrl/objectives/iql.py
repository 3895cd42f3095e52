"""Upper level (paper III-A): independent dueling DQN per agent on options, SMDP multi-step TD, PER.

Pieces, all TorchRL 0.14.1:

* :func:`smdp_nstep_return` — the SMDP n-step return over consecutive options, vectorised over time;
* :class:`SMDPMultiStepTransform` — a replay-buffer transform (used like ``torchrl.envs.MultiStepTransform``,
  on ``extend``) that turns trajectories of options into n-step SMDP transitions;
* :class:`IQLLoss` — ``torchrl.objectives.DQNLoss`` for ``n`` agents sharing one Q network: Huber
  (``smooth_l1``) TD error, target network (``delay_value=True``), optional double DQN, per-agent
  SMDP discount, live-agent mask, PER importance weights and per-sample priorities;
* :func:`make_replay_buffer`, :func:`make_target_updater`, :func:`make_egreedy` — the buffer
  (``TensorDictPrioritizedReplayBuffer``), the periodic target copy (``HardUpdate``) and the
  epsilon-greedy exploration (``EGreedyModule``, its epsilon set from `helsa_torchrl.schedules`).

SMDP target (eq. 2-4 with option durations). Agent ``i``'s k-th option lasts ``N_k`` primitive steps and
pays ``f_k`` (the extrinsic reward summed inside the option, as in eq. 2). The n-step target is::

    y = f_1 + gamma**N_1 f_2 + ... + gamma**(N_1+...+N_{n-1}) f_n + gamma**(N_1+...+N_n) max_g Q'(r', g)

so for n = 2: ``f_1 + gamma**N_1 f_2 + gamma**(N_1+N_2) max Q'``. With all ``N = 1`` (no duration
entry) it is eq. 4 with ``m = n``. The window stops early at ``done`` (``terminated``: no bootstrap;
truncated: bootstrap from that step's next observation) and before a row where the agent is masked.

Why not ``MultiStepTransform``: it discounts the k-th reward of the window by a fixed ``gamma**k`` and
writes one root ``steps_to_next_obs`` ``[B]`` (counted in env steps), so it cannot discount by the
per-agent, per-transition ``gamma**N``. It also does not gather the root ``terminated`` over the
window (pitfall 5 in the notes). :class:`SMDPMultiStepTransform` writes the discounted reward sum at
``("next", "agents", "reward")`` and the total duration ``N_1 + ... + N_k`` at
``("agents", "steps_to_next_obs")``; TorchRL's ``TD0Estimator`` then bootstraps with
``gamma ** steps_to_next_obs``, so the stock ``DQNLoss`` machinery computes the SMDP target.

Data layout of the trajectories given to ``rb.extend`` (``[*B, T]``, time last, group ``"agents"``).
Every row is one step of the options env in which each live agent took one subgoal decision whose
option ended at the end of that row (one SMDP transition per live agent and row)::

    ("agents", "observation")            [*B, T, n, ...]   r_i(t) (any per-agent keys the Q net reads)
    ("agents", "action")                 [*B, T, n]        g_i(t), long
    ("next", "agents", "observation")    [*B, T, n, ...]   r_i(t+1)
    ("next", "agents", "reward")         [*B, T, n, 1]     f_i(t), summed over the option
    ("next", "agents", "duration")       [*B, T, n, 1]     N_i(t) primitive steps (or ("agents", "duration");
                                                           missing: every option counts 1)
    ("next", "agents", "done" / "terminated")  [*B, T, n, 1]
    ("agents", "mask")          optional [*B, T, n] bool   False: no transition for this agent in this row

An asynchronous options env (agents' options ending at different primitive times, the other agents'
actions being ignored) has to be compacted per agent into this one-row-per-option form before
``extend``. The transform flattens its output to 1-D transitions ``[M]`` (the storage is 1-D). Under
``"next"`` only the group's entries are kept (gathered per agent at the window's last row); other root
``"next"`` entries are dropped, since they cannot be gathered per agent.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer
from torchrl.data.tensor_specs import TensorSpec
from torchrl.envs.transforms import Transform
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate, ValueEstimators
from torchrl.objectives.value import ValueEstimatorBase

from ..schedules import check_epsilon

__all__ = [
    "IQLLoss",
    "SMDPMultiStepTransform",
    "ScheduledEGreedy",
    "make_egreedy",
    "make_replay_buffer",
    "make_target_updater",
    "smdp_nstep_return",
]


def smdp_nstep_return(
    reward: torch.Tensor,
    duration: torch.Tensor | None,
    done: torch.Tensor,
    terminated: torch.Tensor | None = None,
    *,
    n_steps: int,
    gamma: float,
    valid: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """SMDP n-step return over consecutive options; every tensor is ``[..., T]`` with time LAST.

    For the window starting at row ``t`` (``k <= n_steps`` rows ``t .. t+k-1``; it stops after a row
    with ``done``, before a row with ``valid`` False, and at the end of the data)::

        reward[t]   = sum_{j<k} gamma**(N_t + ... + N_{t+j-1}) * f_{t+j}
        duration[t] = N_t + ... + N_{t+k-1}      (bootstrap discount gamma ** duration)

    Args:
        reward: ``f`` per row (float).
        duration: ``N`` per row (int or float); ``None`` means 1 for every row (plain n-step).
        done / terminated: end of trajectory / of episode, per row (bool). ``terminated`` defaults to
            ``done``.
        n_steps: window length in options (>= 1).
        gamma: discount per primitive step.
        valid: rows that hold a transition (bool); ``None``: all of them. Invalid rows get ``k = 0``.

    Returns:
        dict with ``reward``, ``duration``, ``discount`` (``gamma ** duration``), ``n_options`` (``k``),
        ``last`` (index ``t + k - 1`` of the row whose next observation bootstraps), ``done`` and
        ``terminated`` (taken at ``last``) and ``complete`` (False where the window wanted rows beyond
        the end of the data: such rows must wait for more data).
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    shape = reward.shape
    T = shape[-1]
    device = reward.device
    done = done.to(torch.bool)
    terminated = done if terminated is None else terminated.to(torch.bool)
    if duration is None:
        duration = torch.ones(shape, dtype=torch.long, device=device)
    valid = torch.ones(shape, dtype=torch.bool, device=device) if valid is None else valid.to(torch.bool)
    t = torch.arange(T, device=device)
    zero_f = torch.zeros_like(reward)
    zero_n = torch.zeros_like(duration)

    active = valid.clone()
    complete = torch.ones(shape, dtype=torch.bool, device=device)
    ret = zero_f.clone()
    disc = torch.ones_like(reward)
    total = zero_n.clone()
    k = torch.zeros(shape, dtype=torch.long, device=device)
    last = t.expand(shape).clone()
    for j in range(n_steps):
        pos = (t + j).clamp_max(T - 1).expand(shape)
        if j > 0:
            prev = (t + j - 1).clamp_max(T - 1).expand(shape)
            wants_more = active & ~done.gather(-1, prev)
            in_data = (t + j < T).expand(shape)
            complete = complete & ~(wants_more & ~in_data)
            active = wants_more & in_data & valid.gather(-1, pos)
        f = reward.gather(-1, pos)
        n = duration.gather(-1, pos)
        ret = ret + torch.where(active, disc * f, zero_f)
        disc = torch.where(active, disc * torch.pow(gamma, n.to(reward.dtype)), disc)
        total = total + torch.where(active, n, zero_n)
        last = torch.where(active, pos, last)
        k = k + active.long()
    return {
        "reward": ret,
        "duration": total,
        "discount": disc,
        "n_options": k,
        "last": last,
        "done": done.gather(-1, last),
        "terminated": terminated.gather(-1, last),
        "complete": complete,
    }


class SMDPMultiStepTransform(Transform):
    """Replay-buffer transform: trajectories of options -> SMDP n-step transitions (see module doc).

    Like ``MultiStepTransform`` it keeps the rows whose window is not complete yet (at most
    ``n_steps - 1`` per call, fewer after a ``done``) and emits them with the next ``extend``; the
    batch shape ``[*B]`` must stay the same between calls. Call :meth:`clear_buffer` when the
    collection restarts.

    Args:
        n_steps (int): options per window (the paper: 2).
        gamma (float): discount per primitive step (the paper: 0.99).

    Keyword Args:
        group: the agents' group key. Leaf names below live under it.
        reward, done, terminated: leaves read under ``("next", group)``.
        duration: leaf read under ``("next", group)``, else ``group``; missing -> 1 per option.
        mask: optional leaf under ``group`` (rows without a transition for that agent).
        steps_to_next_obs: output leaf under ``group``: the total duration ``N_1 + ... + N_k``.

    Outputs (besides the gathered ``("next", group, ...)`` entries): the n-step reward at
    ``("next", group, reward)`` (the one-option reward is kept at ``("next", group, "original_reward")``),
    ``done`` / ``terminated`` at the window's last row, ``(group, steps_to_next_obs)`` and
    ``(group, "n_options")``, all ``[M, n, 1]``.
    """

    ENV_ERR = "SMDPMultiStepTransform is an inverse (replay-buffer) transform only."

    def __init__(
        self,
        n_steps: int,
        gamma: float,
        *,
        group: str = "agents",
        reward: str = "reward",
        done: str = "done",
        terminated: str = "terminated",
        duration: str = "duration",
        mask: str = "mask",
        steps_to_next_obs: str = "steps_to_next_obs",
    ):
        super().__init__()
        if not isinstance(n_steps, int) or n_steps < 1:
            raise ValueError(f"n_steps must be a positive int, got {n_steps!r}")
        self.n_steps = n_steps
        self.gamma = float(gamma)
        self.group = group
        self.reward = reward
        self.done = done
        self.terminated = terminated
        self.duration = duration
        self.mask = mask
        self.steps_to_next_obs = steps_to_next_obs
        self._buffer: TensorDictBase | None = None

    def clear_buffer(self) -> None:
        """Forget the rows kept back from the previous ``extend``."""
        self._buffer = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # sampling: identity
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is not None:
            raise ValueError(self.ENV_ERR)
        return next_tensordict

    def _agent_tensor(self, data: TensorDictBase, key: NestedKey, n: int) -> torch.Tensor:
        """``[*B, T, n(, 1)]`` -> ``[*B, n, T]``."""
        x = data.get(key)
        return x.reshape(*data.shape, n).movedim(data.ndim - 1, -1)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase | None:
        if self.parent is not None:
            raise ValueError(self.ENV_ERR)
        if tensordict.ndim < 1:
            raise ValueError("SMDPMultiStepTransform needs trajectories with a time dimension (the last).")
        data = tensordict if self._buffer is None else torch.cat([self._buffer, tensordict], -1)
        g = self.group
        n = data.get(g).batch_size[data.ndim]
        T = data.shape[-1]

        reward = self._agent_tensor(data, ("next", g, self.reward), n)
        done = self._agent_tensor(data, ("next", g, self.done), n).to(torch.bool)
        term_key = ("next", g, self.terminated)
        terminated = self._agent_tensor(data, term_key, n) if term_key in data.keys(True) else None
        duration = None
        for key in (("next", g, self.duration), (g, self.duration)):
            if key in data.keys(True):
                duration = self._agent_tensor(data, key, n)
                break
        valid = self._agent_tensor(data, (g, self.mask), n) if (g, self.mask) in data.keys(True) else None

        res = smdp_nstep_return(
            reward, duration, done, terminated, n_steps=self.n_steps, gamma=self.gamma, valid=valid
        )
        # emit the prefix of rows whose windows are complete for every env and agent
        row_complete = res["complete"].reshape(-1, T).all(0)
        incomplete = (~row_complete).nonzero()
        t0 = int(incomplete[0]) if incomplete.numel() else T
        self._buffer = data[..., t0:].clone() if t0 < T else None
        if t0 == 0:
            return None

        def back(x: torch.Tensor) -> torch.Tensor:  # [*B, n, T] -> [Bf, t0, n, 1]
            return x.movedim(-1, data.ndim - 1).reshape(-1, T, n)[:, :t0].unsqueeze(-1)

        flat = data.reshape(-1, T)
        bf = flat.shape[0]
        last = res["last"].movedim(-1, data.ndim - 1).reshape(bf, T, n)[:, :t0]
        b_idx = torch.arange(bf, device=last.device).view(bf, 1, 1).expand_as(last)
        a_idx = torch.arange(n, device=last.device).view(1, 1, n).expand_as(last)
        replaced = [self.reward, self.done, self.terminated, self.duration]
        next_group = flat.get(("next", g)).exclude(*replaced)[b_idx, last, a_idx]  # [bf, t0, n]
        orig_reward = flat.get(("next", g, self.reward))[:, :t0]
        next_group.set(self.reward, back(res["reward"]))
        next_group.set("original_reward", orig_reward.reshape(bf, t0, n, -1))
        next_group.set(self.done, back(res["done"]))
        next_group.set(self.terminated, back(res["terminated"]))

        out = flat[:, :t0].exclude("next")
        out.set("next", TensorDict({g: next_group}, batch_size=out.shape, device=out.device))
        out.set((g, self.steps_to_next_obs), back(res["duration"]))
        out.set((g, "n_options"), back(res["n_options"]))
        return out.reshape(-1)


class IQLLoss(DQNLoss):
    """Independent (parameter-shared) dueling DQN for the agents of one group, SMDP-aware.

    A ``DQNLoss`` with multi-agent default keys and three additions:

    * the root PER weight ``priority_weight`` ``[B]`` is broadcast to the agents ``[B, n]`` (a nested
      weight key is not looked up by ``DQNLoss``), so the loss is
      ``sum_{b,i} w_b m_bi Huber(y_bi - Q_bi) / sum_{b,i} w_b m_bi`` (``DQNLoss``'s weighted mean);
    * ``("agents", "mask")`` ``[B, n]`` (optional) masks absent agents (``loss_mask_key``);
    * the per-sample priority written at ``tensor_keys.priority`` (root ``"td_error"``, ``[B]``) is
      ``max_i |y_bi - Q_bi|`` over live agents (``priority_type="abs"``, PER's ``|delta|``) or the
      squared error (``"squared"``, ``DQNLoss``'s own choice); pass the batch to
      ``rb.update_tensordict_priority`` after every optimisation step.

    The bootstrap discount per agent is ``gamma ** ("agents", "steps_to_next_obs")`` when that entry
    exists (written by :class:`SMDPMultiStepTransform`) and ``gamma`` otherwise (TD0 estimator).

    With ``margin_coef`` > 0 (an attribute, set per step by the trainer) and ``("agents",
    "route_choices")`` [B, n, A] bool in the batch (a demonstrator's acceptable actions: the shortest
    region route's), the output also holds ``loss_margin``: ``margin_coef`` times DQfD's large-margin
    term ``max_a [Q(s, a) + margin * (a not a choice)] - max_{a choice} Q(s, a)`` over valid actions,
    averaged over live agents (not in the paper: it starts the Q network at the route's decisions so
    that TD can improve on them; the trainer adds it to ``loss``).

    Args:
        value_network: a ``QValueActor`` / ``TensorDictSequential(q_net, QValueModule)`` writing
            ``("agents", "action_value")`` ``[B, n, A]``, ``("agents", "action")`` and
            ``("agents", "chosen_action_value")``. Give the ``QValueModule`` an ``action_mask_key`` to
            restrict the max in the target to valid subgoals.

    Keyword Args:
        gamma (float): discount per primitive step; must equal the buffer transform's. 0.99.
        loss_function (str): ``"smooth_l1"`` (Huber, default, eq. 3), ``"l2"`` or ``"l1"``.
        delay_value (bool): target network. ``True``.
        double_dqn (bool): double DQN targets. ``False``.
        action_space: passed to ``DQNLoss`` (default ``"categorical"``).
        priority_type (str): ``"abs"`` (default) or ``"squared"``.
        margin (float): the large-margin term's margin. 0.8 (DQfD's).
    """

    @dataclass
    class _AcceptedKeys(DQNLoss._AcceptedKeys):
        """``DQNLoss``'s keys with multi-agent defaults, plus ``mask`` and ``steps_to_next_obs``."""

        value: NestedKey = ("agents", "chosen_action_value")
        action_value: NestedKey = ("agents", "action_value")
        action: NestedKey = ("agents", "action")
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = ("agents", "done")
        terminated: NestedKey = ("agents", "terminated")
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"
        mask: NestedKey = ("agents", "mask")
        steps_to_next_obs: NestedKey = ("agents", "steps_to_next_obs")
        route_choices: NestedKey = ("agents", "route_choices")
        action_mask: NestedKey = ("agents", "action_mask")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)

    def __init__(
        self,
        value_network,
        *,
        gamma: float = 0.99,
        loss_function: str = "smooth_l1",
        delay_value: bool = True,
        double_dqn: bool = False,
        action_space: str | TensorSpec = "categorical",
        priority_type: str = "abs",
        margin: float = 0.8,
    ) -> None:
        if priority_type not in ("abs", "squared"):
            raise ValueError(f"priority_type must be 'abs' or 'squared', got {priority_type!r}")
        if not (isinstance(margin, (int, float)) and 0 <= margin < float("inf")):
            raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
        super().__init__(
            value_network,
            loss_function=loss_function,
            delay_value=delay_value,
            double_dqn=double_dqn,
            action_space=action_space,
        )
        self.priority_type = priority_type
        self.margin = float(margin)
        self.margin_coef = 0.0
        self.loss_mask_key = self.tensor_keys.mask
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        super()._forward_value_estimator_keys(**kwargs)
        if self._value_estimator is not None:
            self._value_estimator.set_keys(steps_to_next_obs=self.tensor_keys.steps_to_next_obs)
        if "mask" in kwargs:
            self.loss_mask_key = self.tensor_keys.mask

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """TD0 only: the n-step SMDP aggregation already happened in the replay buffer."""
        if value_type is None:
            value_type = ValueEstimators.TD0
        if not (
            isinstance(value_type, ValueEstimatorBase)
            or (isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase))
            or value_type in self.SUPPORTED_VALUE_ESTIMATORS
        ):
            raise NotImplementedError(f"IQLLoss supports {self.SUPPORTED_VALUE_ESTIMATORS}, got {value_type}")
        super().make_value_estimator(value_type, **hyperparams)
        self._value_estimator.set_keys(steps_to_next_obs=self.tensor_keys.steps_to_next_obs)
        return self

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        # DQNLoss writes its [B, n, 1] priority in place: drop a reduced [B] one left by a previous call
        td = tensordict.clone(False).exclude(keys.priority)
        action = td.get(keys.action)
        agent_shape = action.shape[: td.ndim + 1]  # [B, n]
        weight = td.get(keys.priority_weight, None)
        if weight is not None and weight.shape != agent_shape:
            weight = weight.reshape(*weight.shape, *([1] * (len(agent_shape) - weight.ndim)))
            td.set(keys.priority_weight, weight.expand(agent_shape))
        out = super().forward(td)
        with torch.no_grad():
            err = td.get(keys.priority).reshape(agent_shape)  # DQNLoss: squared TD error
            if self.priority_type == "abs":
                err = err.sqrt()
            mask = td.get(keys.mask, None)
            if mask is not None:
                err = torch.where(mask.reshape(agent_shape).to(torch.bool), err, torch.zeros_like(err))
            priority = err.flatten(td.ndim).amax(-1)  # [B]
        tensordict.set(keys.priority, priority)
        out.set("td_error_mean", priority.mean())
        if self.margin_coef > 0 and keys.route_choices in tensordict.keys(True):
            out.set("loss_margin", self.margin_coef * self._margin_term(tensordict, agent_shape))
        return out

    def _margin_term(self, tensordict: TensorDictBase, agent_shape: torch.Size) -> torch.Tensor:
        keys = self.tensor_keys
        td = tensordict.select(*self.value_network.in_keys, strict=False).clone(False)
        with self.value_network_params.to_module(self.value_network):
            self.value_network(td)
        q = td.get(keys.action_value)  # [B, n, A]
        choices = tensordict.get(keys.route_choices).to(torch.bool)
        valid = tensordict.get(keys.action_mask, None)
        valid = choices | (torch.ones_like(choices) if valid is None else valid.to(torch.bool))
        low = torch.finfo(q.dtype).min
        best = torch.where(valid, q + self.margin * (~choices).to(q.dtype), low).amax(-1)
        term = best - torch.where(choices, q, low).amax(-1)  # [B, n], >= 0
        mask = tensordict.get(keys.mask, None)
        if mask is None:
            return term.mean()
        live = mask.reshape(agent_shape).to(term.dtype)
        return (term * live).sum() / live.sum().clamp_min(1.0)


def make_replay_buffer(
    capacity: int,
    batch_size: int = 32,
    alpha: float = 0.6,
    beta: float = 0.4,
    n_steps: int = 2,
    gamma: float = 0.99,
    *,
    eps: float = 1e-6,
    priority_key: NestedKey = "td_error",
    group: str = "agents",
    storage=None,
    **transform_kwargs,
) -> TensorDictPrioritizedReplayBuffer:
    """``TensorDictPrioritizedReplayBuffer`` with the SMDP n-step transform (paper: batch 32, n 2, 0.99).

    ``rb.extend(trajectories)`` (``[*B, T]``, time last) stores 1-D n-step transitions, new ones at the
    current max priority; ``rb.sample()`` returns ``batch_size`` transitions with ``"index"`` and
    ``"priority_weight"`` ``= (N P(i))**-beta / max_j (N P(j))**-beta``, ``P(i) ∝ (p_i + eps)**alpha``;
    after the optimisation step call ``rb.update_tensordict_priority(batch)`` (reads ``priority_key``,
    written by :class:`IQLLoss`). Anneal ``beta`` with ``rb.sampler.beta = ...``.
    """
    transform = SMDPMultiStepTransform(n_steps, gamma, group=group, **transform_kwargs)
    return TensorDictPrioritizedReplayBuffer(
        alpha=alpha,
        beta=beta,
        eps=eps,
        priority_key=priority_key,
        storage=LazyTensorStorage(capacity) if storage is None else storage,
        batch_size=batch_size,
        transform=transform,
    )


def make_target_updater(loss: DQNLoss, period: int) -> HardUpdate:
    """``HardUpdate`` that copies the online parameters into the target every ``period`` calls to ``step()``.

    torchrl 0.14.1's ``HardUpdate(value_network_update_interval=N)`` copies on every (N+1)-th call, so
    this passes ``period - 1``.
    """
    if period < 1:
        raise ValueError(f"period must be >= 1, got {period}")
    return HardUpdate(loss, value_network_update_interval=period - 1)


class ScheduledEGreedy(EGreedyModule):
    """TorchRL's ``EGreedyModule`` whose epsilon is set from outside (`set_epsilon`) with the value of the
    one schedule, `helsa_torchrl.schedules.LinearEpsilon`; its own per-frame annealing is off (`step`)."""

    def set_epsilon(self, epsilon: float) -> float:
        """Explore with probability `epsilon` (in [0, 1]) from now on; returns it."""
        value = check_epsilon("epsilon", epsilon)
        self.eps.fill_(value)
        return value

    def step(self, frames: int = 1) -> None:
        raise RuntimeError(
            "ScheduledEGreedy does not anneal by itself: call set_epsilon(schedule(decisions)) with "
            "helsa_torchrl.schedules.LinearEpsilon"
        )


def make_egreedy(
    spec: TensorSpec,
    *,
    epsilon: float = 1.0,
    action_key: NestedKey = ("agents", "action"),
    action_mask_key: NestedKey | None = None,
) -> ScheduledEGreedy:
    """Epsilon-greedy exploration at `epsilon` (Alg. 1 starts at 1), moved on with ``set_epsilon``.

    Append it to the greedy Q policy (``TensorDictSequential(q_actor, egreedy)``). Each agent explores
    independently (one coin per ``[..., n]`` entry). ``spec`` is the env's ``full_action_spec``
    (composite) or the action leaf.
    """
    value = check_epsilon("epsilon", epsilon)
    return ScheduledEGreedy(
        spec,
        eps_init=value,
        eps_end=value,
        annealing_num_steps=1,
        action_key=action_key,
        action_mask_key=action_mask_key,
    )
