"""`helsa_torchrl.models`, `policies` and `meta_controller`, and the compaction of options rollouts
into IQL decision rows."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

import mapf_regions_env
from helsa_torchrl.checkpoints import save_checkpoint
from helsa_torchrl.config import env_kwargs, load_config
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.envs import GROUP, BatchedOptionsEnv, MaskedRandomPolicy
from helsa_torchrl.meta_controller import LearnedMetaController, masked_argmax, q_values
from helsa_torchrl.models import build_models
from helsa_torchrl.modules import MeanComm, TwoStageAttention, upper_qvalue_actor
from helsa_torchrl.modules.factories import PRIMITIVE_OBS
from helsa_torchrl.objectives import IQLLoss, make_replay_buffer
from helsa_torchrl.policies import CheckpointPolicyFactory, HELSAPolicy, decoding_logits, load_helsa_policy
from helsa_torchrl.train import decision_spec, decision_transitions, epsilon_at
from mapf_regions_env.envs.options import OptionsJointEnv
from mapf_regions_env.instances import generate_instance


@pytest.fixture(scope="module")
def smoke():
    return load_config(["+experiment=smoke"])


@pytest.fixture(scope="module")
def models(smoke):
    torch.manual_seed(0)
    return build_models(smoke)


def _names(module):
    return {type(m).__name__ for m in module.modules()}


def test_build_models_honours_the_table_iii_modes(smoke):
    for mode in ("none", "mean", "attention"):
        cfg = smoke.copy()
        OmegaConf.update(cfg, "model.comm", mode)
        names = _names(build_models(cfg).actor)
        assert (TwoStageAttention.__name__ in names) == (mode == "attention")
        assert (MeanComm.__name__ in names) == (mode == "mean")
    m = build_models(smoke)
    assert m.qnet.module.net.encoder.view == smoke.env.region_view
    assert m.actor.module[0] is m.actor_logits  # the loss trains the actor's own parameters
    assert m.qnet.module.net.value[0].out_features == smoke.model.dueling_hidden


def test_masked_argmax():
    values = torch.tensor([[1.0, 5.0, 3.0], [9.0, 1.0, 2.0], [1.0, 2.0, 3.0]])
    mask = torch.tensor([[True, False, True], [False, True, True], [False, False, False]])
    assert masked_argmax(values, mask).tolist() == [2, 2, 0]


def test_meta_controller_sees_the_options_observation(smoke, models):
    """Its triad and mask equal what the options env shows for the same core state."""
    env = mapf_regions_env.parallel_env(level="options", **env_kwargs(smoke, "options"))
    env.reset(seed=3)
    core = env.core
    seen_previous = False
    for _ in range(12):
        full = env.options.observe()
        agents = np.array([0, 2, 3])
        meta = LearnedMetaController(models.qnet, view=smoke.env.region_view)
        got = meta.observe(core, agents)
        assert set(got) == set(full)
        for key in full:  # the triad, action_mask and came_from
            assert np.array_equal(got[key], full[key][agents]), key
        seen_previous |= bool(got["came_from"][:, 1:].any())
        env.step(
            {a: int(np.flatnonzero(full["action_mask"][i])[0]) for i, a in enumerate(env.possible_agents)}
        )
    assert seen_previous  # some of them had a previous region, one-hot in came_from


def test_the_upper_q_values_depend_on_came_from(smoke, models):
    env = mapf_regions_env.parallel_env(level="options", **env_kwargs(smoke, "options"))
    env.reset(seed=3)
    obs = env.options.observe()
    q = q_values(models.qnet, obs)
    for previous in range(5):
        moved = {**obs, "came_from": np.eye(5, dtype=np.int8)[np.full(len(q), previous)]}
        changed = (q_values(models.qnet, moved) - q).abs().amax(-1)
        same_row = obs["came_from"].argmax(1) == previous
        assert (changed[~torch.from_numpy(same_row)] > 1e-6).all()  # another came_from, other Q values
        assert (changed[torch.from_numpy(same_row)] == 0).all()
    with pytest.raises(KeyError, match="came_from"):
        q_values(models.qnet, {k: v for k, v in obs.items() if k != "came_from"})


def test_meta_controller_epsilon_is_checked(models):
    meta = LearnedMetaController(models.qnet, epsilon=0.3)
    assert meta.set_epsilon(0.1) == 0.1 and meta.epsilon == 0.1
    with pytest.raises(ValueError, match="epsilon must be a number in \\[0, 1\\], got 2"):
        meta.set_epsilon(2)
    with pytest.raises(ValueError, match="epsilon must be a number in \\[0, 1\\], got -1.0"):
        LearnedMetaController(models.qnet, epsilon=-1.0)


def test_meta_controller_in_the_primitive_env_greedy_records_and_explores(smoke, models):
    meta = LearnedMetaController(models.qnet, epsilon=0.0, rng=0, view=smoke.env.region_view, record=True)
    env = mapf_regions_env.parallel_env(level="primitive", meta_controller=meta, **env_kwargs(smoke))
    env.reset(seed=0)
    for _ in range(60):
        env.step({a: int(np.random.randint(5)) for a in env.possible_agents})
    records = meta.clear_records()
    assert records and not meta.records
    for d in records:
        mask = d.obs["action_mask"].astype(bool)
        q = q_values(models.qnet, d.obs)
        assert np.array_equal(d.actions, masked_argmax(q, torch.from_numpy(mask)).numpy())  # greedy
        assert mask[np.arange(d.agents.size), d.actions].all()
        assert not mask[:, 0].any()  # it is only asked outside the goal regions
    # epsilon = 1: uniformly random allowed directions (from its own rng, or the env's with rng=None)
    for rng in (1, None):
        meta = LearnedMetaController(
            models.qnet, epsilon=1.0, rng=rng, view=smoke.env.region_view, record=True
        )
        env = mapf_regions_env.parallel_env(level="primitive", meta_controller=meta, **env_kwargs(smoke))
        env.reset(seed=0)
        for _ in range(200):
            env.step({a: int(np.random.randint(5)) for a in env.possible_agents})
            if not env.agents:
                env.reset()
        taken = np.concatenate([d.actions for d in meta.records])
        greedy = np.concatenate([d.greedy for d in meta.records])
        assert len(set(taken.tolist())) >= 3 and (taken != greedy).any()
        assert all(d.obs["action_mask"][np.arange(d.agents.size), d.actions].all() for d in meta.records)
    # in the env: the decision becomes the agent's subgoal direction
    meta = LearnedMetaController(models.qnet, epsilon=0.5, rng=2, view=smoke.env.region_view, record=True)
    env = mapf_regions_env.parallel_env(level="primitive", meta_controller=meta, **env_kwargs(smoke))
    env.reset(seed=5)
    last = meta.records[-1]
    assert np.array_equal(env.core.sub_dir[last.agents], last.actions)


def test_helsa_policy_greedy_is_the_masked_argmax_and_runs_an_episode(smoke, models):
    policy = HELSAPolicy(models.actor, models.qnet)
    env = OptionsJointEnv(
        instance=generate_instance(16, 4, seed=1), low_level=policy.low_level, region_size=8
    )
    obs, _ = env.reset(seed=1)
    meta = policy.meta(obs)
    q = q_values(models.qnet, obs)
    assert np.array_equal(meta, masked_argmax(q, torch.from_numpy(obs["action_mask"].astype(bool))).numpy())
    prim = {**env.options.primitive_obs, "position": env.core.positions()}
    moves = policy.low_level(prim)
    assert moves.shape == (4,) and moves.dtype == np.int64
    assert prim["action_mask"][np.arange(4), moves].all()
    assert np.array_equal(moves, policy.low_level(prim))  # greedy: deterministic
    assert models.actor.training  # switched to eval for the greedy pass only, then back
    done, steps = False, 0
    while not done:
        obs, _, term, trunc, _ = env.step(policy.meta(obs))
        done, steps = term or trunc, steps + 1
    assert env.metrics()["steps"] >= 1
    flat = HELSAPolicy(models.actor, meta_mode="goal")
    mask = np.zeros((3, 5), dtype=np.int8)
    mask[:, 0] = 1
    assert flat.meta({"action_mask": mask}).tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="qnet"):
        HELSAPolicy(models.actor, None, meta_mode="learned")


def test_helsa_policy_meta_runs_the_q_network_on_the_deciding_agents_only(models):
    """With ``needs_subgoal`` (what the harness adds) the deciding rows equal the full pass's and
    the others are 0; with nobody deciding the network is not run at all."""
    policy = HELSAPolicy(models.actor, models.qnet)
    env = OptionsJointEnv(map_size=40, num_agents=24, region_size=8)
    obs, _ = env.reset(seed=2)
    full = policy.meta(obs)
    deciding = np.zeros(24, dtype=bool)
    deciding[[1, 5, 6, 17]] = True
    part = policy.meta({**obs, "needs_subgoal": deciding})
    assert part.dtype == np.int64 and part.shape == (24,)
    assert np.array_equal(part[deciding], full[deciding]) and not part[~deciding].any()
    q_rows = q_values(models.qnet, obs, np.flatnonzero(deciding))
    # the same values up to float rounding (a GEMM's blocking depends on its row count)
    torch.testing.assert_close(
        q_rows, q_values(models.qnet, obs)[torch.from_numpy(deciding)], atol=1e-6, rtol=0
    )
    calls = []
    handle = models.qnet.register_forward_hook(lambda *args: calls.append(1))
    try:
        assert not policy.meta({**obs, "needs_subgoal": np.zeros(24, dtype=bool)}).any()
    finally:
        handle.remove()
    assert not calls


def test_no_return_replaces_a_choice_back_by_the_route(models):
    """``no_return``: where the learned choice is the direction ``came_from`` marks, the shortest
    route's choice is taken; every other row keeps the learned one."""
    from mapf_regions_env.controllers import ShortestRoutePolicy

    env = OptionsJointEnv(map_size=40, num_agents=24, region_size=8)
    obs, _ = env.reset(seed=2)
    learned = HELSAPolicy(models.actor, models.qnet).meta(obs)
    came = np.zeros_like(obs["came_from"])
    came[:, 0] = 1
    back = np.arange(24) % 3 == 0  # pretend these came from where the Q network sends them
    back &= learned > 0
    came[back, 0], came[back, learned[back]] = 0, 1
    obs = {**obs, "came_from": came}
    out = HELSAPolicy(models.actor, models.qnet, seed=4, rule=DecisionRule(no_return=True)).meta(obs)
    route = np.asarray(ShortestRoutePolicy(4)(obs))
    assert back.sum() >= 3 and (route[back] != learned[back]).any()  # the test can tell them apart
    np.testing.assert_array_equal(out[back], route[back])
    np.testing.assert_array_equal(out[~back], learned[~back])
    assert np.array_equal(HELSAPolicy(models.actor, models.qnet).meta(obs), learned)  # off: unchanged


def test_helsa_policy_low_level_reencodes_only_changed_observations(models, one_torch_thread):
    """The kept embeddings of agents whose observation did not change give the plain actor's logits
    (up to float rounding) and, with the same torch seed, the same sampled moves; new weights (an
    in-place update, as training does) are picked up at once."""
    policy = HELSAPolicy(models.actor, models.qnet, rule=DecisionRule(greedy=False))
    env = mapf_regions_env.PrimitiveJointEnv(map_size=40, num_agents=64, region_size=10)
    obs, _ = env.reset(seed=3)
    kept = 0
    weight = next(models.actor.parameters())
    saved = weight.detach().clone()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for t in range(10):
            if t == 6:  # an in-place weight change must not reuse the old embeddings
                weight.add_(0.01)
            td, tensors = policy._primitive_td({**obs, "position": env.positions()})
            before = policy._kept
            if before is not None and t != 6:
                same = [(tensors[k] == before[k]).flatten(1).all(1) for k in PRIMITIVE_OBS]
                kept += int(torch.stack(same).all(0).sum())
            torch.manual_seed(t)
            got = policy._run_actor(td.clone(), tensors)
            torch.manual_seed(t)
            want = models.actor(td.clone())
            for key in ("logits", "embedding"):
                torch.testing.assert_close(got.get((GROUP, key)), want.get((GROUP, key)), atol=1e-6, rtol=0)
            assert torch.equal(got.get((GROUP, "action")), want.get((GROUP, "action")))
            obs, *_ = env.step(got.get((GROUP, "action")).numpy())
        weight.copy_(saved)  # (the module fixture is shared)
    assert kept > 0  # some agents' embeddings were reused


def test_the_shield_keeps_uncontested_moves_and_checks_its_name(smoke, models):
    """Agents far apart: PIBT has nothing to resolve, the shielded moves are the actor's (greedy, or
    the same sample with the same torch seed)."""
    instance = generate_instance(40, 3, seed=1)
    far = np.array([[2, 2], [2, 37], [37, 2]])
    free = np.argwhere(~instance.obstacles)
    starts = np.array([free[np.abs(free - p).sum(1).argmin()] for p in far])
    fixed = type(instance)(instance.obstacles, starts, instance.goals)
    options = {**env_kwargs(smoke), "map_size": None, "num_agents": None}
    env = mapf_regions_env.parallel_env(level="primitive", instance=fixed, **options)
    env.reset(seed=0)
    obs = {**env.core.observe(), "position": env.core.positions()}
    for greedy in (True, False):
        plain = HELSAPolicy(models.actor, models.qnet, rule=DecisionRule(greedy=greedy))
        shielded = HELSAPolicy(models.actor, models.qnet, rule=DecisionRule(greedy=greedy, shield="pibt"))
        torch.manual_seed(5)
        want = plain.low_level(obs)
        torch.manual_seed(5)
        assert np.array_equal(shielded.low_level(obs), want)
    with pytest.raises(ValueError, match="shield = 'cbs' \\(must be null or one of \\['pibt'\\]\\)"):
        HELSAPolicy(models.actor, models.qnet, rule=DecisionRule(shield="cbs"))


def test_occupied_penalty_lowers_exactly_the_moves_into_seen_agents(models):
    """Agent 0 sees agents above and to its right: those two logits drop by the penalty, so the move
    probabilities are the softmax of the lowered logits; agent 1 sees nobody and keeps its own."""
    from helsa_torchrl.modules.factories import occupied_move_logits

    agents = torch.zeros(2, 11, 11, dtype=torch.uint8)
    agents[0, 4, 5] = agents[0, 5, 6] = 1  # up and right of the centre (5, 5)
    agents[1, 0, 0] = 1  # in view but not a neighbour
    logits = torch.tensor([[0.5, 2.0, 1.0, -1.0, float("-inf")], [0.0, 1.0, 1.0, 1.0, 1.0]])
    out = occupied_move_logits(logits, agents, 2.0)
    assert torch.equal(out[0], torch.tensor([0.5, 0.0, 1.0, -1.0, float("-inf")]))
    assert torch.equal(out[1], logits[1])
    probs = torch.softmax(out[0], -1)
    assert probs[4] == 0 and torch.isclose(probs[1] / probs[0], torch.exp(torch.tensor(-0.5)))
    hot = torch.softmax(decoding_logits(logits, agents, temperature=2.0, occupied_penalty=2.0), -1)
    assert torch.allclose(hot, torch.softmax(out / 2, -1)) and hot[0, 4] == 0
    assert torch.isclose(hot[1, 1] / hot[1, 0], torch.exp(torch.tensor(0.5)))  # exp((1 - 0) / 2)
    obs = {
        "agents": agents.numpy(),
        "obstacles": np.zeros((2, 11, 11), np.uint8),
        "heuristic": np.ones((2, 4, 11, 11), np.uint8),
        "action_mask": np.ones((2, 5), np.int8),
        "position": np.array([[5, 5], [20, 20]]),
    }
    blocked = HELSAPolicy(models.actor, models.qnet, rule=DecisionRule(greedy=False, occupied_penalty=1e6))
    torch.manual_seed(0)
    moves = np.stack([blocked.low_level(obs) for _ in range(30)])
    assert not np.isin(moves[:, 0], [1, 4]).any()  # never up or right into the seen agents
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match=r"occupied_penalty = .* \(must be a finite number >= 0\)"):
            HELSAPolicy(models.actor, models.qnet, rule=DecisionRule(occupied_penalty=bad))
    with pytest.raises(ValueError, match=r"temperature = 0 \(must be a finite number > 0\)"):
        HELSAPolicy(models.actor, models.qnet, rule=DecisionRule(temperature=0))


def test_occupied_penalty_with_intent_marks_covers_where_neighbours_stand_and_go(models):
    """Agent 1 stands above agent 0 with a higher priority and intends to move up: the intent marks draw
    it one cell further up, so the cell above agent 0 looks free in the marked map. The decoding still
    lowers agent 0's move up (occupied now) and to the claimed cell; agent 1 only its move into agent 0."""
    from mapf_regions_env.planners import priority_marks

    pos = np.array([[10, 10], [9, 10]])
    agents = np.zeros((2, 11, 11), np.uint8)
    agents[0, 4, 5] = 1  # agent 0 sees agent 1 above it
    agents[1, 6, 5] = 1  # agent 1 sees agent 0 below it
    obs = {
        "agents": agents,
        "obstacles": np.zeros((2, 11, 11), np.uint8),
        "heuristic": np.ones((2, 4, 11, 11), np.uint8),
        "action_mask": np.ones((2, 5), np.int8),
        "position": pos,
        "priority": np.array([1.0, 5.0]),
        "intent": np.array([0, 1]),
    }
    marked = priority_marks(agents, pos, obs["priority"], obs["intent"])
    assert marked[0, 4, 5] == 0 and marked[0, 3, 5] == 2  # drawn where it goes, not where it stands
    marks = {"priority_marks": True, "intent_marks": True}
    policy = HELSAPolicy(
        models.actor, meta_mode="goal", **marks, rule=DecisionRule(greedy=False, occupied_penalty=1e6)
    )
    torch.manual_seed(0)
    moves = np.stack([policy.low_level(obs) for _ in range(40)])
    assert not (moves[:, 0] == 1).any()  # agent 0 never moves up into agent 1
    assert not (moves[:, 1] == 2).any()  # agent 1 never moves down into agent 0
    assert (moves[:, 1] == 1).any()  # its own intended move stays open


def test_load_helsa_policy_rebuilds_from_the_checkpoint_config(tmp_path, smoke):
    torch.manual_seed(3)
    trained = build_models(smoke)
    path = save_checkpoint(
        tmp_path / "c.pt", modules=trained.modules(), optimizers={}, counters={}, config=smoke
    )
    policy = load_helsa_policy(path)
    assert policy.meta_mode == "learned" and not policy.actor.training
    for a, b in zip(policy.actor.parameters(), trained.actor.parameters()):
        assert torch.equal(a, b)
    factory = CheckpointPolicyFactory(str(path))
    again = factory(seed=4)
    obs = {
        "agents": np.zeros((2, 11, 11), np.uint8),
        "obstacles": np.zeros((2, 11, 11), np.uint8),
        "heuristic": np.ones((2, 4, 11, 11), np.uint8),
        "action_mask": np.ones((2, 5), np.int8),
        "position": np.array([[0, 0], [5, 5]]),
    }
    assert np.array_equal(again.low_level(obs), policy.low_level(obs))
    import pickle

    assert pickle.loads(pickle.dumps(factory)) == factory


def test_epsilon_schedule():
    assert epsilon_at(0, 1.0, 0.05, 100) == 1.0
    assert epsilon_at(50, 1.0, 0.0, 100) == 0.5
    assert epsilon_at(500, 1.0, 0.05, 100) == 0.05
    assert epsilon_at(3, 1.0, 0.05, 0) == 0.05


def test_decision_transitions_from_an_options_rollout(smoke, models):
    env = BatchedOptionsEnv(1, env_kwargs(smoke, "options"), seed=0)
    traj = env.rollout(200, MaskedRandomPolicy(seed=0), break_when_any_done=True)[0]
    assert traj["next", "done"][-1].all()
    rows = decision_transitions(traj)
    m = smoke.env.num_agents
    decide = traj[GROUP, "info", "needs_subgoal"]
    assert rows.numel() == int(decide.sum())  # every decision ended (the episode did)
    assert rows[GROUP].batch_size == (rows.numel(), 1)
    # the options of each agent tile its episode: durations add up to the episode's primitive steps
    steps = int(traj["next", GROUP, "info", "metrics_steps"][-1, 0])
    agent_of_row = decide.T.nonzero()[:, 0]
    duration = rows["next", GROUP, "duration"].flatten()
    for i in range(m):
        assert int(duration[agent_of_row == i].sum()) == steps
    # rows are one agent's consecutive options, each agent's run closed by done
    done = rows["next", GROUP, "done"].flatten()
    last = torch.ones_like(done)
    last[:-1] = agent_of_row[1:] != agent_of_row[:-1]
    assert torch.equal(done, last | done) and done[last].all()
    # the extrinsic reward F is carried over exactly; actions are the decisions the env applied
    assert torch.isclose(rows["next", GROUP, "reward"].sum(), traj["next", GROUP, "reward"].sum())
    i0 = decide[:, 0].nonzero().flatten()
    assert torch.equal(rows[GROUP, "action"][: i0.numel(), 0], traj[GROUP, "action"][i0, 0])
    # next observation of an option = the observation at its agent's next decision
    assert torch.equal(
        rows["next", GROUP, "observation", "agents"][0, 0], traj[GROUP, "observation", "agents"][i0[1], 0]
    )
    # and the rows feed the prioritized SMDP buffer and the IQL loss
    rb = make_replay_buffer(1000, batch_size=8, n_steps=2, gamma=0.99)
    rb.extend(rows)
    assert len(rb) == rows.numel()
    loss = IQLLoss(upper_qvalue_actor(decision_spec(), models.qnet))
    batch = rb.sample()
    out = loss(batch)
    assert torch.isfinite(out["loss"]) and batch["td_error"].shape == (8,)
    assert (batch[GROUP, "steps_to_next_obs"] >= 1).all()
    rb.update_tensordict_priority(batch)
