"""HELSA objectives (COMA, SMDP dueling IQL, PER) against hand-computed numbers.

The networks are tiny stand-ins written here (lookup tables of parameters), not the project's
`helsa_torchrl.modules`, so every number below can be worked out on paper.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

torchrl = pytest.importorskip("torchrl")

from torchrl.data import Categorical, Composite, TensorDictPrioritizedReplayBuffer  # noqa: E402
from torchrl.modules import QValueModule  # noqa: E402
from torchrl.objectives import SoftUpdate, ValueEstimators  # noqa: E402

from helsa_torchrl.objectives import (  # noqa: E402
    COMALoss,
    IQLLoss,
    SMDPMultiStepTransform,
    make_egreedy,
    make_replay_buffer,
    make_target_updater,
    smdp_nstep_return,
)

LN2 = math.log(2.0)


@pytest.fixture(autouse=True)
def _quiet_target_warning():
    # TorchRL warns when a loss with target params runs without an updater attached; the tests attach
    # the updater only where they test it.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No target network updater")
        yield


# ---------------------------------------------------------------------------------------------------
# stand-in networks
# ---------------------------------------------------------------------------------------------------
class TableActor(nn.Module):
    """Per-agent logits that ignore the observation (only its shape [..., n, 1] is used)."""

    def __init__(self, logits):
        super().__init__()
        self.logits = nn.Parameter(torch.as_tensor(logits, dtype=torch.float32))

    def forward(self, obs):
        return self.logits.expand(*obs.shape[:-1], self.logits.shape[-1])


class PairCritic(nn.Module):
    """COMA critic for 2 agents: row i = table[state, i, a_other, :] = Q(s, (a_-i, a'))."""

    def __init__(self, table):
        super().__init__()
        self.table = nn.Parameter(torch.as_tensor(table, dtype=torch.float32))

    def forward(self, state, action):
        other = action.flip(-1)
        agent = torch.arange(action.shape[-1]).expand_as(action)
        return self.table[state.unsqueeze(-1).expand_as(action), agent, other]


class StateCritic(nn.Module):
    """Q(s, a') = table[s, a'] for every agent (the joint action is read but does not matter)."""

    def __init__(self, table, n_agents):
        super().__init__()
        self.table = nn.Parameter(torch.as_tensor(table, dtype=torch.float32))
        self.n_agents = n_agents

    def forward(self, state, action):
        q = self.table[state]  # [..., A]
        return q.unsqueeze(-2).expand(*q.shape[:-1], self.n_agents, q.shape[-1])


class DuelingTable(nn.Module):
    """Dueling head on a state id: Q(s, a) = V(s) + Adv(s, a) - mean_a Adv(s, a)."""

    def __init__(self, n_states, n_actions):
        super().__init__()
        self.value = nn.Parameter(torch.zeros(n_states))
        self.adv = nn.Parameter(torch.zeros(n_states, n_actions))

    def forward(self, state):
        adv = self.adv[state]
        return self.value[state].unsqueeze(-1) + adv - adv.mean(-1, keepdim=True)


# ---------------------------------------------------------------------------------------------------
# COMA
# ---------------------------------------------------------------------------------------------------
# Two agents, three actions, one state s = 0, joint action a = (a_0, a_1) = (0, 2).
#   agent 0 row, Q(s, (a_1 = 2, a')) = [1, 2, 3]; pi_0 = [1/2, 1/4, 1/4]
#     Q(s, a) = 1; baseline = 1/2*1 + 1/4*2 + 1/4*3 = 1.75; A_0 = 1 - 1.75 = -0.75
#   agent 1 row, Q(s, (a_0 = 0, a')) = [4, 0, 1]; pi_1 = [1/4, 1/4, 1/2]
#     Q(s, a) = 1; baseline = 1/4*4 + 0 + 1/2*1 = 1.5;  A_1 = 1 - 1.5 = -0.5
#   log pi_0(0) = log pi_1(2) = -ln 2
#   loss_actor = -(A_0 log pi_0(a_0) + A_1 log pi_1(a_1)) / 2 = -(0.75 ln2 + 0.5 ln2) / 2 = -0.625 ln2
# One step that terminates with team reward 0.5: y_i = 0.5; loss_critic = ((1-.5)^2 + (1-.5)^2)/2 = 0.25
PROBS = torch.tensor([[0.5, 0.25, 0.25], [0.25, 0.25, 0.5]])


def coma_pair(**kwargs):
    actor = TensorDictModule(
        TableActor(PROBS.log()), in_keys=[("agents", "obs")], out_keys=[("agents", "logits")]
    )
    table = torch.zeros(2, 2, 3, 3)  # [state, agent, a_other, a']
    table[0, 0, 2] = torch.tensor([1.0, 2.0, 3.0])
    table[0, 1, 0] = torch.tensor([4.0, 0.0, 1.0])
    critic = TensorDictModule(
        PairCritic(table),
        in_keys=["state", ("agents", "action")],
        out_keys=[("agents", "state_action_value")],
    )
    loss = COMALoss(actor, critic, **kwargs)
    loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.5, lmbda=0.8)
    return loss


def coma_pair_batch(mask=None):
    B, T, n = 1, 1, 2
    agents = {"obs": torch.zeros(B, T, n, 1), "action": torch.tensor([[[0, 2]]])}
    if mask is not None:
        agents["mask"] = torch.tensor(mask).view(B, T, n)
    ones = torch.ones(B, T, n, 1, dtype=torch.bool)
    nxt = {
        "obs": torch.zeros(B, T, n, 1),
        "reward": torch.full((B, T, n, 1), 0.5),
        "done": ones,
        "terminated": ones.clone(),
    }
    return TensorDict(
        {
            "state": torch.zeros(B, T, dtype=torch.long),
            "agents": TensorDict(agents, [B, T, n]),
            "next": {"state": torch.ones(B, T, dtype=torch.long), "agents": TensorDict(nxt, [B, T, n])},
        },
        [B, T],
    )


def test_coma_counterfactual_advantage_and_losses():
    loss = coma_pair()
    td = coma_pair_batch()
    out = loss(td)
    assert torch.allclose(td["agents", "advantage"].flatten(), torch.tensor([-0.75, -0.5]))
    assert torch.allclose(td["agents", "value_target"].flatten(), torch.tensor([0.5, 0.5]))
    assert out["loss_actor"].item() == pytest.approx(-0.625 * LN2, abs=1e-6)
    assert out["loss_critic"].item() == pytest.approx(0.25, abs=1e-6)
    assert out["advantage_mean"].item() == pytest.approx(-0.625)  # (-0.75 - 0.5) / 2
    assert out["baseline_mean"].item() == pytest.approx(1.625)  # (1.75 + 1.5) / 2
    assert "loss_entropy" not in out.keys()  # entropy_coef = 0
    assert not out["advantage_mean"].requires_grad


def test_coma_expected_actor_loss_gradient_by_hand():
    """actor_loss="expected": -sum_i sum_a' pi_i(a') A_i(a') / n. Its value is 0 (the baseline is the
    pi-weighted mean of Q) but its gradient on agent i's logits is -pi_i * A_i / n, the expectation of
    the sampled estimator. Agent 0: pi (.5, .25, .25), Q (1, 2, 3), b 1.75, A (-.75, .25, 1.25);
    agent 1: pi (.25, .25, .5), Q (4, 0, 1), b 1.5, A (2.5, -1.5, -.5)."""
    loss = coma_pair(actor_loss="expected")
    out = loss(coma_pair_batch())
    assert out["loss_actor"].item() == pytest.approx(0.0, abs=1e-6)
    out["loss_actor"].backward()
    grad = loss.actor_network_params["module", "logits"].grad
    advantage = torch.tensor([[-0.75, 0.25, 1.25], [2.5, -1.5, -0.5]])
    expected = -PROBS * advantage / 2
    assert torch.allclose(grad, expected, atol=1e-6)
    with pytest.raises(ValueError, match="actor_loss must be 'sampled' or 'expected'"):
        coma_pair(actor_loss="mean")


def test_coma_entropy_bonus():
    # H(pi_0) = H(pi_1) = 1/2 ln2 + 2 * 1/4 ln4 = 1.5 ln2; loss_entropy = -0.1 * 1.5 ln2
    out = coma_pair(entropy_coef=0.1)(coma_pair_batch())
    assert out["entropy"].item() == pytest.approx(1.5 * LN2, abs=1e-6)
    assert out["loss_entropy"].item() == pytest.approx(-0.15 * LN2, abs=1e-6)


def test_coma_masked_agent_contributes_nothing():
    # agent 1 finished: only agent 0 counts, normalised by 1 live agent
    #   loss_actor = -(-0.75 * -ln2) / 1 = -0.75 ln2; loss_critic = (1 - 0.5)^2 / 1 = 0.25
    loss = coma_pair()
    out = loss(coma_pair_batch(mask=[True, False]))
    assert out["loss_actor"].item() == pytest.approx(-0.75 * LN2, abs=1e-6)
    assert out["loss_critic"].item() == pytest.approx(0.25, abs=1e-6)
    assert out["live_agents"].item() == 1
    (out["loss_actor"] + out["loss_critic"]).backward()
    logits_grad = loss.actor_network_params["module", "logits"].grad
    table_grad = loss.critic_network_params["module", "table"].grad
    assert torch.count_nonzero(logits_grad[1]) == 0
    assert torch.count_nonzero(table_grad[:, 1]) == 0


def test_coma_gradients_are_separated():
    # actor: d loss_actor / d logits_i = -(1/2) A_i (onehot(a_i) - pi_i)   (baseline and Q detached)
    #   agent 0: 0.375 * ([1,0,0] - [.5,.25,.25]) = [0.1875, -0.09375, -0.09375]
    #   agent 1: 0.25  * ([0,0,1] - [.25,.25,.5]) = [-0.0625, -0.0625, 0.125]
    loss = coma_pair()
    out = loss(coma_pair_batch())
    out["loss_actor"].backward()
    logits_grad = loss.actor_network_params["module", "logits"].grad
    expected = torch.tensor([[0.1875, -0.09375, -0.09375], [-0.0625, -0.0625, 0.125]])
    assert torch.allclose(logits_grad, expected, atol=1e-6)
    assert loss.critic_network_params["module", "table"].grad is None  # no path from loss_actor

    loss = coma_pair()
    out = loss(coma_pair_batch())
    out["loss_critic"].backward()
    assert loss.actor_network_params["module", "logits"].grad is None  # no path from loss_critic
    # d/dQ_i = 2 (Q_i - y_i) / 2 = 0.5, only at the taken entries table[0, 0, a_1=2, a_0=0], table[0, 1, 0, 2]
    table_grad = loss.critic_network_params["module", "table"].grad
    assert table_grad[0, 0, 2, 0].item() == pytest.approx(0.5)
    assert table_grad[0, 1, 0, 2].item() == pytest.approx(0.5)
    assert table_grad.abs().sum().item() == pytest.approx(1.0)
    target = loss.target_critic_network_params["module", "table"]
    assert not target.requires_grad and target.grad is None


# TD(lambda) over one agent's 3-step trajectory, gamma = 0.5, Q'(s, .) from the TARGET critic:
#   t   s   a   r   done/terminated   next s   a_{t+1}
#   0   0   0   1   no                1        a[1] = 1 (shifted)      Q'(1, 1) = 20
#   1   1   1   2   yes (terminal)    2        (masked out)            Q'(2, .) = 99 must not count
#   2   3   0   3   no (last step)    4        sampled, only 0 allowed  Q'(4, 0) = 40
# lambda = 0 (TD(0)):  y = [1 + .5*20, 2, 3 + .5*40] = [11, 2, 23]
# lambda = 1 (MC, bootstrap at the end): y0 = 1 + .5*y1 = 2 (no bootstrap across the terminal), y = [2, 2, 23]
# lambda = .5: y0 = 1 + .5*(.5*20 + .5*y1) = 1 + .5*11 = 6.5 -> [6.5, 2, 23]
def td_trajectory():
    T = 3
    done = torch.tensor([False, True, False]).view(1, T, 1, 1)
    agents = {"obs": torch.zeros(1, T, 1, 1), "action": torch.tensor([0, 1, 0]).view(1, T, 1)}
    nxt = {
        "obs": torch.zeros(1, T, 1, 1),
        "reward": torch.tensor([1.0, 2.0, 3.0]).view(1, T, 1, 1),
        "done": done,
        "terminated": done.clone(),
        "action_mask": torch.tensor([True, False]).expand(1, T, 1, 2),
    }
    return TensorDict(
        {
            "state": torch.tensor([[0, 1, 3]]),
            "agents": TensorDict(agents, [1, T, 1]),
            "next": {"state": torch.tensor([[1, 2, 4]]), "agents": TensorDict(nxt, [1, T, 1])},
        },
        [1, T],
    )


def td_loss(value_type=ValueEstimators.TDLambda, **hyper):
    table = torch.zeros(5, 2)
    table[1] = torch.tensor([10.0, 20.0])
    table[2] = torch.tensor([99.0, 99.0])
    table[4] = torch.tensor([40.0, 50.0])
    actor = TensorDictModule(
        TableActor(torch.zeros(1, 2)), in_keys=[("agents", "obs")], out_keys=[("agents", "logits")]
    )
    critic = TensorDictModule(
        StateCritic(table, 1),
        in_keys=["state", ("agents", "action")],
        out_keys=[("agents", "state_action_value")],
    )
    loss = COMALoss(actor, critic)
    loss.make_value_estimator(value_type, gamma=0.5, **hyper)
    return loss


@pytest.mark.parametrize(
    "lmbda, expected", [(0.0, [11.0, 2.0, 23.0]), (0.5, [6.5, 2.0, 23.0]), (1.0, [2.0, 2.0, 23.0])]
)
def test_coma_td_lambda_targets(lmbda, expected):
    loss = td_loss(lmbda=lmbda)
    # the online critic drifts away from the target copy: targets must still use the target (copy) values
    with torch.no_grad():
        loss.critic_network_params["module", "table"].add_(1000.0)
    td = td_trajectory()
    loss(td)
    assert torch.allclose(td["agents", "value_target"].flatten(), torch.tensor(expected))


def test_coma_td0_estimator_equals_lambda_zero():
    td = td_trajectory()
    td_loss(ValueEstimators.TD0)(td)
    assert torch.allclose(td["agents", "value_target"].flatten(), torch.tensor([11.0, 2.0, 23.0]))


def test_coma_set_keys_and_one_hot_actions():
    loss = coma_pair()
    loss.set_keys(reward=("agents", "team_reward"), mask=("agents", "alive"))
    td = coma_pair_batch()
    td.rename_key_(("next", "agents", "reward"), ("next", "agents", "team_reward"))
    td["agents", "alive"] = torch.tensor([[[True, False]]])
    assert loss.value_estimator.tensor_keys.reward == ("agents", "team_reward")
    out = loss(td)
    assert out["loss_actor"].item() == pytest.approx(-0.75 * LN2, abs=1e-6)

    # one-hot actions give the same numbers (the critic stand-in then reads the index itself)
    class OneHotPair(PairCritic):
        def forward(self, state, action):
            return super().forward(state, action.argmax(-1))

    table = coma_pair().critic_network_params["module", "table"].data.clone()
    critic = TensorDictModule(
        OneHotPair(table),
        in_keys=["state", ("agents", "action")],
        out_keys=[("agents", "state_action_value")],
    )
    actor = TensorDictModule(
        TableActor(PROBS.log()), in_keys=[("agents", "obs")], out_keys=[("agents", "logits")]
    )
    loss = COMALoss(actor, critic)
    td = coma_pair_batch()
    td["agents", "action"] = torch.nn.functional.one_hot(td["agents", "action"], 3)
    out = loss(td)
    assert out["loss_actor"].item() == pytest.approx(-0.625 * LN2, abs=1e-6)


def test_coma_target_critic_isolation_and_soft_update():
    loss = coma_pair()
    updater = SoftUpdate(loss, tau=0.5)  # target <- 0.5 * target + 0.5 * online
    online = loss.critic_network_params["module", "table"]
    target = loss.target_critic_network_params["module", "table"]
    assert not target.requires_grad
    before = target.detach().clone()
    opt = torch.optim.SGD(loss.parameters(), lr=1.0)
    out = loss(coma_pair_batch())
    (out["loss_actor"] + out["loss_critic"]).backward()
    opt.step()
    # SGD on the critic: table[0,0,2,0] = 1 - 0.5 = 0.5 and table[0,1,0,2] = 1 - 0.5 = 0.5
    assert online[0, 0, 2, 0].item() == pytest.approx(0.5)
    assert online[0, 1, 0, 2].item() == pytest.approx(0.5)
    assert torch.equal(target, before)  # untouched by the optimiser
    assert all(not p.requires_grad for p in loss.target_critic_network_params.values(True, True))
    updater.step()
    assert target[0, 0, 2, 0].item() == pytest.approx(0.75)  # 0.5 * 1 + 0.5 * 0.5
    assert not target.requires_grad


# ---------------------------------------------------------------------------------------------------
# SMDP n-step return (options with durations)
# ---------------------------------------------------------------------------------------------------
# f = [1, 2, 3, 4], N = [1, 2, 3, 1], done (terminal) after row 1, gamma = 0.5, n = 2:
#   row 0: f0 + .5**1 f1 = 2, window cut by the terminal in row 1: duration 1 + 2 = 3, terminated
#   row 1: f1 = 2, duration 2, terminated
#   row 2: f2 + .5**3 f3 = 3 + 4/8 = 3.5, duration 3 + 1 = 4 (bootstrap gamma**4), not terminated
#   row 3: needs row 4, which is not there yet -> incomplete
def test_smdp_nstep_return_by_hand():
    res = smdp_nstep_return(
        torch.tensor([1.0, 2.0, 3.0, 4.0]),
        torch.tensor([1, 2, 3, 1]),
        torch.tensor([False, True, False, False]),
        n_steps=2,
        gamma=0.5,
    )
    assert torch.allclose(res["reward"][:3], torch.tensor([2.0, 2.0, 3.5]))
    assert res["duration"][:3].tolist() == [3, 2, 4]
    assert torch.allclose(res["discount"][:3], torch.tensor([0.125, 0.25, 0.0625]))
    assert res["last"][:3].tolist() == [1, 1, 3]
    assert res["terminated"][:3].tolist() == [True, True, False]
    assert res["complete"].tolist() == [True, True, True, False]
    # an invalid row stops the window before it (bootstrap at row 0's next observation)
    valid = torch.tensor([True, False])
    res = smdp_nstep_return(
        torch.tensor([1.0, 2.0]), None, torch.tensor([False, False]), n_steps=2, gamma=0.5, valid=valid
    )
    assert res["reward"][0].item() == 1.0 and res["n_options"].tolist() == [1, 0]


# ---------------------------------------------------------------------------------------------------
# IQL: 2-step SMDP targets through the replay buffer transform and the loss
# ---------------------------------------------------------------------------------------------------
S, A, N_AG = 8, 3, 2
SPEC = Composite({"agents": Composite({"action": Categorical(A, shape=(N_AG,))}, shape=(N_AG,))})


def q_policy():
    net = TensorDictModule(
        DuelingTable(S, A), in_keys=[("agents", "obs")], out_keys=[("agents", "action_value")]
    )
    with torch.no_grad():
        net.module.adv.copy_(torch.tensor([0.0, 3.0, -3.0]).expand(S, A))  # mean 0: Q(s) = V(s) + [0, 3, -3]
        net.module.value[4] = 1.0  # max_g Q(4, g) = 4; Q(s, 0) = V(s) = 0 elsewhere
    qv = QValueModule(
        action_value_key=("agents", "action_value"),
        out_keys=[("agents", "action"), ("agents", "action_value"), ("agents", "chosen_action_value")],
        spec=SPEC,  # the composite spec (pitfall 2)
    )
    return TensorDictSequential(net, qv)


def options_trajectory(T=4, start=0):
    # both agents see state id t (next: t + 1), take subgoal 0, get the team reward t + 1;
    # durations: agent 0 [1, 2, 3, 1, ...], agent 1 [2, 1, 1, 1, ...]; the episode terminates after row 1.
    t = torch.arange(start, start + T)
    dur = torch.tensor([[1, 2], [2, 1], [3, 1], [1, 1], [1, 1]])[t]
    done = (t == 1).view(1, T, 1, 1).expand(1, T, N_AG, 1).clone()
    obs = t.view(1, T, 1).expand(1, T, N_AG).clone()
    agents = {"obs": obs, "action": torch.zeros(1, T, N_AG, dtype=torch.long)}
    nxt = {
        "obs": obs + 1,
        "reward": (t + 1.0).view(1, T, 1, 1).expand(1, T, N_AG, 1).clone(),
        "duration": dur.view(1, T, N_AG, 1),
        "done": done,
        "terminated": done.clone(),
    }
    return TensorDict(
        {"agents": TensorDict(agents, [1, T, N_AG]), "next": {"agents": TensorDict(nxt, [1, T, N_AG])}},
        [1, T],
    )


# gamma = 0.5, n = 2, Q'(s, 0) = 0 for s != 4 and max_g Q'(4, g) = 4; predictions Q(t, 0) = 0.
#   agent 0: row 0: 1 + .5**1 * 2 = 2 (terminal inside the window: no bootstrap)
#            row 1: 2 (terminal)
#            row 2: 3 + .5**3 * 4 + .5**(3+1) * max Q'(4) = 3 + .5 + .25 = 3.75
#   agent 1: row 0: 1 + .5**2 * 2 = 1.5; row 1: 2; row 2: 3 + .5**1 * 4 + .5**(1+1) * 4 = 6
#   |delta| = target (predictions are 0); Huber(d) = |d| - 1/2 for |d| > 1:
#     agent 0 [1.5, 1.5, 3.25], agent 1 [1.0, 1.5, 5.5]; mean over 6 = 14.25 / 6 = 2.375
#   priority (max over agents of |delta|) = [2, 2, 6]
# A root MultiStepTransform with the default done_keys would bootstrap row 0 from the terminal state
# (pitfall 5): row 0 would read 2 + .25 * max Q'(2) instead of 2.
TARGETS = torch.tensor([[2.0, 1.5], [2.0, 2.0], [3.75, 6.0]])


def filled_buffer(**kwargs):
    rb = make_replay_buffer(16, batch_size=4, alpha=0.6, beta=0.4, n_steps=2, gamma=0.5, **kwargs)
    rb.extend(options_trajectory())
    return rb


def test_smdp_transform_rows_by_hand():
    rb = filled_buffer()
    assert len(rb) == 3  # row 3 waits for row 4
    data = rb[:]
    assert torch.allclose(
        data["next", "agents", "reward"].squeeze(-1), torch.tensor([[2, 1.5], [2, 2], [3.5, 5]])
    )
    assert data["agents", "steps_to_next_obs"].squeeze(-1).tolist() == [[3, 3], [2, 1], [4, 2]]
    assert data["next", "agents", "terminated"].squeeze(-1).tolist() == [[True] * 2, [True] * 2, [False] * 2]
    assert data["next", "agents", "obs"].tolist() == [[2, 2], [2, 2], [4, 4]]  # gathered at the window end
    # the next extend completes row 3: 4 + .5**1 * 5 (agent 0, N3 = 1) and durations 1 + 1
    rb.extend(options_trajectory(T=1, start=4))
    row3 = rb[3]
    assert torch.allclose(row3["next", "agents", "reward"].flatten(), torch.tensor([6.5, 6.5]))
    assert row3["agents", "steps_to_next_obs"].flatten().tolist() == [2, 2]


def test_iql_two_step_smdp_target_huber_and_priority():
    loss = IQLLoss(q_policy(), gamma=0.5)  # Huber (smooth_l1), target net, gamma**N discounts
    batch = filled_buffer()[:]
    out = loss(batch)
    assert out["loss"].item() == pytest.approx(14.25 / 6, abs=1e-6)
    assert torch.allclose(batch["td_error"], TARGETS.amax(-1))  # [2, 2, 6]

    # PER importance weights w = [1, .5, .25] broadcast over the agents; DQNLoss's weighted mean:
    # (1*(1.5+1.0) + .5*(1.5+1.5) + .25*(3.25+5.5)) / ((1+.5+.25) * 2) = 6.1875 / 3.5
    batch["priority_weight"] = torch.tensor([1.0, 0.5, 0.25])
    assert loss(batch)["loss"].item() == pytest.approx(6.1875 / 3.5, abs=1e-6)

    # agent 1 absent in row 2: (1.5 + 1.5 + 3.25 + 1.0 + 1.5) / 5 live entries; its |delta| is ignored
    batch = filled_buffer()[:]
    batch["agents", "mask"] = torch.tensor([[True, True], [True, True], [True, False]])
    out = loss(batch)
    assert out["loss"].item() == pytest.approx(8.75 / 5, abs=1e-6)
    assert torch.allclose(batch["td_error"], torch.tensor([2.0, 2.0, 3.75]))
    # mask and weights: (1*(1.5+1.0) + .5*(1.5+1.5) + .25*3.25) / (1*2 + .5*2 + .25*1) = 4.8125/3.25
    batch["priority_weight"] = torch.tensor([1.0, 0.5, 0.25])
    assert loss(batch)["loss"].item() == pytest.approx(4.8125 / 3.25, abs=1e-6)


def test_iql_route_margin_term_by_hand():
    """DQfD's large margin towards the route's choices, Q(s) = [0, 3, -3] in rows 0-2, margin 0.8:
    agent 0's only choice is action 2: max(0 + .8, 3 + .8, -3) - (-3) = 6.8; agent 1's is action 1,
    the argmax already: max(.8, 3, -3 + .8) - 3 = 0."""
    loss = IQLLoss(q_policy(), gamma=0.5)
    batch = filled_buffer()[:]
    choices = torch.zeros(3, N_AG, A, dtype=torch.bool)
    choices[:, 0, 2] = choices[:, 1, 1] = True
    batch["agents", "route_choices"] = choices
    assert "loss_margin" not in loss(batch).keys()  # margin_coef 0: off
    loss.margin_coef = 0.5
    out = loss(batch)
    assert out["loss_margin"].item() == pytest.approx(0.5 * 6.8 * 3 / 6, abs=1e-5)
    assert out["loss"].item() == pytest.approx(14.25 / 6, abs=1e-6)  # the TD term is unchanged
    out["loss_margin"].backward()  # pushes agent 0's choice up and the argmax down, in rows 0-2
    grad = loss.value_network_params["module", "0", "module", "adv"].grad
    assert grad[:3, 2].lt(0).all() and grad[:3, 1].gt(0).all() and not grad[3:].any()
    batch["agents", "mask"] = torch.tensor([[True, True], [True, True], [True, False]])
    assert loss(batch)["loss_margin"].item() == pytest.approx(0.5 * 6.8 * 3 / 5, abs=1e-5)
    del batch["agents", "mask"]
    valid = torch.ones(3, N_AG, A, dtype=torch.bool)
    valid[:, 0, 1] = False  # action 1 invalid for agent 0: max(0 + .8, -3) - (-3) = 3.8
    batch["agents", "action_mask"] = valid
    assert loss(batch)["loss_margin"].item() == pytest.approx(0.5 * 3.8 * 3 / 6, abs=1e-5)
    with pytest.raises(ValueError, match="margin must be a finite number >= 0, got -1"):
        IQLLoss(q_policy(), margin=-1)


def test_iql_double_dqn_uses_online_argmax():
    # online Adv(4) += [0, -10, 10]: Q(4) = 1 + [0, -7, 7] -> argmax 2 (plain max would pick 1);
    # the target copy evaluates action 2: Q'(4, 2) = 1 - 3 = -2.
    # row 2: agent 0: 3.5 + .5**4 * (-2) = 3.375; agent 1: 5 + .5**2 * (-2) = 4.5 (plain DQN: 3.75 and 6)
    loss = IQLLoss(q_policy(), gamma=0.5, double_dqn=True)
    with torch.no_grad():
        loss.value_network_params["module", "0", "module", "adv"][4] += torch.tensor([0.0, -10.0, 10.0])
    batch = filled_buffer()[:]
    loss(batch)
    # predictions Q(2, 0) = 0 still, so |delta| = target; priority row 2 = max(3.375, 4.5)
    assert batch["td_error"][2].item() == pytest.approx(4.5)
    assert torch.allclose(batch["td_error"][:2], torch.tensor([2.0, 2.0]))


def test_prioritized_buffer_extension_loads_and_samples():
    # fails loudly ("SumSegmentTreeFp32 is not available") when torchrl's C++ extension does not match torch
    rb = TensorDictPrioritizedReplayBuffer(alpha=0.6, beta=0.4, storage=torchrl.data.LazyTensorStorage(8))
    rb.extend(TensorDict({"x": torch.arange(4.0)}, [4]))
    sample = rb.sample(2)
    assert sample["x"].shape == (2,) and "priority_weight" in sample.keys()


def test_per_weights_and_sampling_follow_alpha_beta():
    rb = make_replay_buffer(16, batch_size=4, alpha=0.5, beta=0.5, n_steps=1, gamma=0.5, eps=1e-8)
    rb.extend(options_trajectory(T=3, start=2))  # 3 transitions, no terminal inside
    rb.set_rng(torch.Generator().manual_seed(0))
    first = rb.sample()
    assert {"index", "priority_weight"} <= set(first.keys())
    assert torch.allclose(first["priority_weight"], torch.ones(4))  # new data: all at the max priority
    # priorities p = [1, 4, 9] -> P(i) = p**.5 / sum = [1, 2, 3] / 6
    # w_i = (N P(i))**-beta / max_j (N P(j))**-beta = (P(i) / P_min)**-.5 = [1, 2**-.5, 3**-.5]
    rb.update_tensordict_priority(
        TensorDict({"index": torch.arange(3), "td_error": torch.tensor([1.0, 4, 9])}, [3])
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sample(n) differs from the constructor's batch_size
        big = rb.sample(6000)
    freq = np.bincount(big["index"].numpy(), minlength=3) / 6000
    assert np.allclose(freq, [1 / 6, 2 / 6, 3 / 6], atol=0.03)
    expected_w = torch.tensor([1.0, 2**-0.5, 3**-0.5])
    assert torch.allclose(big["priority_weight"], expected_w[big["index"]], atol=1e-5)


def test_iql_training_step_target_isolation_and_hard_update():
    loss = IQLLoss(q_policy(), gamma=0.5)
    updater = make_target_updater(loss, period=3)  # HardUpdate(value_network_update_interval=2)
    rb = filled_buffer()
    rb.set_rng(torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(loss.parameters(), lr=0.1)
    online = loss.value_network_params["module", "0", "module", "value"]
    target = loss.target_value_network_params["module", "0", "module", "value"]
    assert not target.requires_grad
    initial = target.detach().clone()
    for step in range(1, 4):
        batch = rb.sample()
        out = loss(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        rb.update_tensordict_priority(batch)  # after every optimisation step
        if step < 3:
            assert not torch.equal(online.detach(), initial)
            assert torch.equal(target, initial)  # the optimiser never touches the target
        updater.step()
        if step < 3:
            assert torch.equal(target, initial)  # steps 1 and 2: no copy yet
    assert torch.equal(target, online.detach())  # copied on the 3rd step
    assert not target.requires_grad
    # the priorities moved away from the initial (uniform) max priority
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sample(n) differs from the constructor's batch_size
        assert not torch.allclose(rb.sample(256)["priority_weight"], torch.ones(256))


def test_egreedy_explores_per_agent_at_the_epsilon_it_is_set_to():
    egreedy = make_egreedy(SPEC, epsilon=1.0)
    policy = TensorDictSequential(q_policy(), egreedy)
    td = TensorDict({"agents": TensorDict({"obs": torch.full((64, N_AG), 4)}, [64, N_AG])}, [64])
    actions = policy(td)["agents", "action"]
    assert actions.shape == (64, N_AG) and actions.min() >= 0 and actions.max() < A
    assert (actions != 1).any()  # eps = 1: random, the greedy action is 1
    assert egreedy.set_epsilon(0.0) == 0.0 and egreedy.eps.item() == 0.0
    assert (policy(td)["agents", "action"] == 1).all()  # eps = 0: greedy everywhere
    egreedy.set_epsilon(0.25)
    assert egreedy.eps.item() == 0.25
    with pytest.raises(RuntimeError, match="set_epsilon"):  # no annealing of its own
        egreedy.step()
    with pytest.raises(ValueError, match="epsilon must be a number in \\[0, 1\\], got 1.5"):
        egreedy.set_epsilon(1.5)
    with pytest.raises(ValueError, match="epsilon"):
        make_egreedy(SPEC, epsilon=-0.1)


def test_transform_rejects_env_use_and_keeps_short_data():
    t = SMDPMultiStepTransform(2, 0.5)
    assert t.inv(options_trajectory(T=1, start=3)) is None  # row 3 alone cannot be completed yet
    assert t._buffer is not None and t._buffer.shape == (1, 1)
    t.clear_buffer()
    assert t._buffer is None
