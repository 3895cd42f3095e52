"""Imitation warm start: the behaviour-cloning loss by hand, expert rollouts in the collector's layout,
a short imitation run that must lift the success rate clearly above the untrained actor's, and a
resumed run after the imitation phase that equals an unbroken one."""

from __future__ import annotations

import functools
import math
from dataclasses import fields

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from helsa_torchrl import imitation
from helsa_torchrl.config import ImitationSchema, env_kwargs, load_config, validate
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.imitation import (
    AgentCountBuffers,
    collect_rollouts,
    make_buffer,
    make_expert,
    mix_instance,
    swap_instance,
)
from helsa_torchrl.models import build_models
from helsa_torchrl.objectives import BCLoss, policy_kl
from helsa_torchrl.policies import HELSAPolicy, load_helsa_policy
from helsa_torchrl.train import sampling_low_level, train
from mapf_regions_env.config import EnvConfig
from mapf_regions_env.controllers import GreedyController
from mapf_regions_env.envs.primitive import make_core
from mapf_regions_env.instances import Instance
from mapf_regions_env.planners import (
    PIBTController,
    PriorityTracker,
    distance_preferences,
    priority_marks,
    rank_moves,
)
from mapf_regions_env.planners.central import LaCAMController
from mapf_regions_env.planners.lacam import LaCAMPlanner, plan_actions


def _collect(*args, **kwargs) -> tuple[TensorDict, dict]:
    """`collect_rollouts` on episodes of one agent count: (their rows, the stats)."""
    rows, stats = collect_rollouts(*args, **kwargs)
    assert len(rows) == 1, sorted(rows)
    return next(iter(rows.values())), stats


class FixedLogits(nn.Module):
    """Logits given per agent (a parameter, so the loss has something to differentiate)."""

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.logits = nn.Parameter(logits.clone())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(*observation.shape[:-1], -1)


def _bc_batch(expert: list[int], mask: list[list[bool]], key=("agents", "expert_action")) -> TensorDict:
    n = len(expert)
    td = TensorDict(
        {"agents": TensorDict({"obs": torch.zeros(n, 1), "action_mask": torch.tensor(mask)}, [n])}, []
    )
    td.set(key, torch.tensor(expert))
    return td


def test_bc_loss_hand_checked():
    logits = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [math.log(3.0), 0.0, 0.0, 0.0, 0.0], [0.0] * 5])
    actor = TensorDictModule(FixedLogits(logits), [("agents", "obs")], [("agents", "logits")])
    loss = BCLoss(actor)
    mask = [[True] * 5, [True, True, False, False, False], [False, True, True, True, True]]
    out = loss(_bc_batch([2, 0, 0], mask))  # agent 2's expert move is masked: left out
    # agent 0: uniform over 5 -> log 5; agent 1: softmax over {0, 1} of (log 3, 0) -> p(0) = 3/4
    assert out["loss_bc"].item() == pytest.approx((math.log(5) - math.log(0.75)) / 2, abs=1e-6)
    assert out["labelled"].item() == 2
    assert out["accuracy"].item() == pytest.approx(0.5)  # agent 1 right (argmax 0), agent 0 a tie at 0
    entropy = math.log(5) + -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    assert out["entropy"].item() == pytest.approx(entropy / 2, abs=1e-6)
    out["loss_bc"].backward()
    grad = actor.module.logits.grad
    assert torch.all(grad[2] == 0) and torch.all(grad[1, 2:] == 0)  # dropped agent, masked moves
    # remapped keys
    loss.set_keys(expert_action=("agents", "label"))
    again = loss(_bc_batch([2, 0, 0], mask, key=("agents", "label")))
    assert again["loss_bc"].item() == pytest.approx(out["loss_bc"].item())
    with pytest.raises(KeyError):
        loss(_bc_batch([2, 0, 0], mask))


def test_policy_kl_hand_checked():
    ref = torch.tensor([[math.log(3.0), 0.0, -torch.inf, -torch.inf, -torch.inf]])
    cur = torch.zeros(1, 5, requires_grad=True)
    mask = torch.tensor([[True, True, False, False, False]])
    kl = policy_kl(ref, cur, mask)
    expected = 0.75 * math.log(0.75 / 0.5) + 0.25 * math.log(0.25 / 0.5)
    assert kl.item() == pytest.approx(expected, abs=1e-6)
    assert policy_kl(ref, ref.clone(), mask).item() == pytest.approx(0.0, abs=1e-7)
    kl.backward()
    assert cur.grad[0, 0] < 0 < cur.grad[0, 1]  # pulled toward the reference's preferred move


def test_bad_imitation_config_names_the_field():
    cfg = load_config(
        ["+experiment=smoke", "algorithm.imitation.batch_size=20", "algorithm.imitation.slice_len=8"]
    )
    with pytest.raises(
        ValueError, match=r"algorithm.imitation.batch_size = 20 \(must be a multiple of slice_len"
    ):
        validate(cfg)
    with pytest.raises(ValueError, match="algorithm.imitation.expert = 'astar'"):
        validate(load_config(["+experiment=smoke", "algorithm.imitation.expert=astar"]))
    validate(load_config(["+experiment=smoke", "algorithm.imitation.expert=lacam"]))
    with pytest.raises(ValueError, match=r"algorithm.imitation.teacher_time_limit = 0.0 \(must be > 0"):
        validate(load_config(["+experiment=smoke", "algorithm.imitation.teacher_time_limit=0"]))
    with pytest.raises(ValueError, match="algorithm.imitation.dagger_driver = 'greedy'"):
        validate(load_config(["+experiment=smoke", "algorithm.imitation.dagger_driver=greedy"]))
    with pytest.raises(ValueError, match="algorithm.imitation.dead_end_swaps = -1"):
        validate(load_config(["+experiment=smoke", "algorithm.imitation.dead_end_swaps=-1"]))
    with pytest.raises(ValueError, match=r"dead_end_swaps = 5 \(needs 2 agents a pair, env.num_agents = 8"):
        validate(
            load_config(["+experiment=smoke", "env.num_agents=8", "algorithm.imitation.dead_end_swaps=5"])
        )


@pytest.mark.parametrize(
    ("mix", "message"),
    [
        ("[{family:forest,num_agents:4}]", r"mix\[0\].family = 'forest' \(must be one of \['random'"),
        ("[{family:random,num_agents:4},{family:maze,num_agents:0}]", r"mix\[1\].num_agents = 0 \(must be"),
        ("[{family:maze}]", r"mix\[0\].num_agents = None \(must be an int >= 1"),
        ("[{family:random,num_agents:4,map_size:-3}]", r"mix\[0\].map_size = -3 \(must be null or"),
        ("[{family:random,num_agents:400}]", r"mix\[0\] = .*num_agents = 400 exceeds max_agent_density"),
        ("[{family:random,num_agents:2}]", r"dead_end_swaps = 2 \(needs 2 agents a pair, .*mix\[0\]"),
    ],
)
def test_bad_mix_items_name_the_field_and_value(mix, message):
    overrides = ["+experiment=smoke", f"algorithm.imitation.mix={mix}"]
    if "num_agents:2" in mix:
        overrides.append("algorithm.imitation.dead_end_swaps=2")
    with pytest.raises(ValueError, match=message):
        validate(load_config(overrides))


def test_a_mix_item_with_an_unknown_key_fails_to_compose():
    with pytest.raises(ValueError, match="Key 'agents' not in 'MixItemSchema'"):
        load_config(["+experiment=smoke", "algorithm.imitation.mix=[{family:random,agents:4}]"])


def test_rollouts_with_planted_dead_end_swaps():
    """Each episode's map is its seed's own, with the last 2k agents planted as dead-end swaps (A starts
    where B's goal is), and PIBT's swap operation still solves them."""
    cfg = load_config(SMALL)
    options = env_kwargs(cfg)
    expert = functools.partial(make_expert, "pibt")
    rows, stats = _collect(options, expert, [3, 4], dead_end_swaps=1)
    plain, _ = _collect(options, expert, [3, 4])
    pos = rows.get(("agents", "position"))
    first = rows.get("episode") == 0
    instance = swap_instance(EnvConfig(**options).resolve(None), 1, 3)
    np.testing.assert_array_equal(pos[first][0].numpy(), instance.starts)
    np.testing.assert_array_equal(instance.starts[-2], instance.goals[-1])
    assert not torch.equal(pos[first][0], plain.get(("agents", "position"))[plain.get("episode") == 0][0])
    assert stats["success"] == 1.0


def test_dagger_driver_samples_with_the_evaluation_rule_when_asked():
    cfg = load_config([*SMALL, "decision.occupied_penalty=6", "decision.temperature=1.5"])
    models = build_models(cfg)
    plain = sampling_low_level(cfg, models, torch.device("cpu")).__self__
    rule = sampling_low_level(cfg, models, torch.device("cpu"), eval_rule=True).__self__
    assert plain.rule == DecisionRule(greedy=False)
    assert rule.rule == DecisionRule(greedy=False, temperature=1.5, occupied_penalty=6.0)
    assert rule.actor is models.actor  # the training networks, not a copy


def test_expert_rollouts_have_the_collectors_layout():
    cfg = load_config(SMALL)
    rows, stats = _collect(env_kwargs(cfg), functools.partial(make_expert, "pibt"), [3, 4])
    m = cfg.env.num_agents
    assert rows.get(("agents", "observation", "heuristic")).shape[1:] == (m, 4, cfg.env.fov, cfg.env.fov)
    assert rows.get(("agents", "position")).shape[1:] == (m, 2)
    assert torch.equal(rows.get(("agents", "action")), rows.get(("agents", "expert_action")))  # expert drove
    assert rows.get(("agents", "expert_valid")).all() and stats["teacher_failed_share"] == 0.0  # PIBT: always
    episode = rows.get("episode")
    assert set(episode.tolist()) == {0, 1}
    done = rows.get(("next", "done")).squeeze(-1)
    assert done.sum() == 2 and done[-1]  # each episode ends once, on its last row
    first = episode == 0
    # next observation of step t is the observation of step t + 1 within an episode
    pos = rows.get(("agents", "position"))[first]
    assert torch.equal(rows.get(("next", "agents", "position"))[first][:-1], pos[1:])
    assert stats["success"] == 1.0  # PIBT solves these small cases
    collided = rows.get(("next", "agents", "info", "collided"))  # as the collector's rows
    assert collided.shape == (rows.shape[0], m) and not collided.any()  # PIBT's moves are conflict-free
    rb = make_buffer(1000, 16, 8)
    rb.extend(rows)
    sample = rb.sample().reshape(-1, 8)
    assert (sample.get("episode") == sample.get("episode")[:, :1]).all()  # slices stay inside episodes


# ------------------------------------------------------------------------------------------ learning
# A 16x16 map with 4 agents and 8x8 regions, the smoke experiment's tiny networks, the env's region route.
SMALL = [
    "+experiment=smoke",
    "env.map_size=16",
    "env.num_agents=4",
    "env.region_size=8",
    "env.max_episode_steps=48",
    "env.reward_mode=individual",
    "env.collision_penalty=-0.5",
    "meta_controller=shortest_route",
    "eval_after_train=false",
    "checkpoint_interval=0",
    "max_train_time_s=null",
]
IMITATE = [
    *SMALL,
    "algorithm.imitation.episodes=60",
    "algorithm.imitation.epochs=6",
    "algorithm.imitation.batch_size=64",
    "algorithm.imitation.slice_len=8",
    "algorithm.imitation.lr=0.003",
    "algorithm.imitation.critic=false",
    "model.own_cell_skip=true",
    "total_frames=64",
]


def _success(low_level, cfg, seeds) -> float:
    _, stats = collect_rollouts(env_kwargs(cfg), functools.partial(make_expert, "greedy"), seeds, low_level)
    return stats["success"]


def test_imitation_raises_the_success_rate(tmp_path):
    """Fixed seeds; fails unless a short PIBT imitation lifts the sampled actor's episode success rate
    clearly above the untrained one's. Measured on the 2-core dev machine (other jobs running, ~45 s):
    untrained 0.00, imitation 0.95."""
    cfg = load_config(IMITATE)
    seeds = list(range(50_000, 50_020))  # training episodes use other seeds (iteration_seed)
    torch.manual_seed(0)
    untrained = HELSAPolicy(
        build_models(cfg).actor, meta_mode="shortest_route", rule=DecisionRule(greedy=False)
    )
    before = _success(untrained.low_level, cfg, seeds)
    train(cfg, out_dir=tmp_path, progress=False)
    torch.manual_seed(0)
    imitated = load_helsa_policy(tmp_path / "imitation.pt", rule=DecisionRule(greedy=False))
    after = _success(imitated.low_level, cfg, seeds)
    print(f"episode success, 16x16 / 4 agents: untrained {before:.2f}, imitation {after:.2f}")
    assert after >= before + 0.4, (before, after)


def test_resume_after_the_imitation_phase_equals_an_unbroken_run(tmp_path):
    base = [*IMITATE, "algorithm.imitation.episodes=8", "algorithm.imitation.epochs=1"]
    base += ["algorithm.imitation.critic=true", "algorithm.imitation.dagger_rounds=1"]
    base += ["algorithm.imitation.dagger_episodes=2"]
    base += ["algorithm.imitation.kl_coef=1.0", "algorithm.imitation.kl_decay_frames=256"]
    whole = train(load_config([*base, "total_frames=192"]), out_dir=tmp_path / "whole", progress=False)
    train(load_config([*base, "total_frames=64"]), out_dir=tmp_path / "part", progress=False)
    resumed = train(
        load_config([*base, "total_frames=192", f"resume={tmp_path / 'part' / 'last.pt'}"]),
        out_dir=tmp_path / "resumed",
        progress=False,
    )
    a, b = dict(whole["counters"]), dict(resumed["counters"])
    a.pop("train_ms"), b.pop("train_ms")
    assert a == b and a["imitation_done"] == 1 and a["imitation_updates"] > 0
    assert "imitation_update_s" not in resumed["timing"]  # the resumed run did not imitate again
    full = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)
    cont = torch.load(tmp_path / "resumed" / "last.pt", weights_only=True)
    assert "reference_actor" in full["modules"]
    for name, state in full["modules"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, cont["modules"][name][key]), (name, key)


# ------------------------------------------------------------------------------------ priority marks
def _numpy_obs(rows: TensorDict, t: int) -> dict:
    group = rows[t].get("agents")
    obs = {key: group.get(("observation", key)).numpy() for key in ("agents", "obstacles", "heuristic")}
    return {**obs, "action_mask": group.get("action_mask").numpy(), "position": group.get("position").numpy()}


def test_priority_marked_rows_show_the_experts_priorities():
    cfg = load_config(SMALL)
    expert = functools.partial(make_expert, "pibt")
    plain, _ = _collect(env_kwargs(cfg), expert, [3])
    marked, _ = _collect(env_kwargs(cfg), expert, [3], priority_marks=(True, False))
    key = ("agents", "observation", "agents")
    # the marks change what the learner sees, not what the expert does
    assert torch.equal(plain.get(("agents", "expert_action")), marked.get(("agents", "expert_action")))
    assert torch.equal(plain.get(key) > 0, marked.get(key) > 0)
    assert set(marked.get(key).unique().tolist()) == {0, 1, 2}
    replay = PIBTController(seed=3)  # the expert of seed 3, replayed on the same states
    for t in range(plain.shape[0]):
        obs = _numpy_obs(plain, t)
        replay(obs)
        expected = priority_marks(obs["agents"], obs["position"], replay.priority)
        np.testing.assert_array_equal(marked.get(key)[t].numpy(), expected)


def test_policy_marks_given_priorities_or_tracks_its_own():
    cfg = load_config([*SMALL, "model.priority_marks=true"])
    torch.manual_seed(0)
    actor = build_models(cfg).actor
    plain, _ = _collect(env_kwargs(cfg), functools.partial(make_expert, "pibt"), [4])
    obs = _numpy_obs(plain, 0)
    prio = np.array([1.5, 3.25, 1.75, 2.0])
    marked = HELSAPolicy(actor, meta_mode="goal", priority_marks=True, rule=DecisionRule(greedy=True))
    reference = HELSAPolicy(actor, meta_mode="goal", rule=DecisionRule(greedy=True))
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], prio)}
    actions = marked.low_level({**obs, "priority": prio})
    np.testing.assert_array_equal(actions, reference.low_level(seen))
    # without obs["priority"]: the policy's own tracker, seeded like PIBT's
    own = PriorityTracker(np.random.default_rng(0))(obs["position"], obs["heuristic"])
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], own)}
    np.testing.assert_array_equal(
        HELSAPolicy(
            actor, meta_mode="goal", priority_marks=True, seed=0, rule=DecisionRule(greedy=True)
        ).low_level(obs),
        reference.low_level(seen),
    )
    # intents: given, or each agent's first choice by its own heuristic (PIBT's ranking, own draws)
    intent = np.array([1, 0, 4, 2])
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], prio, intent)}
    both = HELSAPolicy(
        actor, meta_mode="goal", priority_marks=True, intent_marks=True, rule=DecisionRule(greedy=True)
    )
    np.testing.assert_array_equal(
        both.low_level({**obs, "priority": prio, "intent": intent}), reference.low_level(seen)
    )
    rng = np.random.default_rng(1)
    own = rank_moves(distance_preferences(obs["heuristic"], obs["agents"]), obs["action_mask"], rng)[:, 0]
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], prio, own)}
    both = HELSAPolicy(
        actor,
        meta_mode="goal",
        priority_marks=True,
        intent_marks=True,
        seed=1,
        rule=DecisionRule(greedy=True),
    )
    np.testing.assert_array_equal(both.low_level({**obs, "priority": prio}), reference.low_level(seen))
    with pytest.raises(ValueError, match="intent_marks needs priority_marks"):
        HELSAPolicy(actor, meta_mode="goal", intent_marks=True)


def test_intent_marked_dagger_rows_show_the_experts_intents():
    cfg = load_config(SMALL)
    expert = functools.partial(make_expert, "pibt")
    torch.manual_seed(0)
    learner = HELSAPolicy(
        build_models(cfg).actor,
        meta_mode="goal",
        priority_marks=True,
        intent_marks=True,
        rule=DecisionRule(greedy=False),
    ).low_level
    rows, _ = _collect(env_kwargs(cfg), expert, [5], learner=learner, priority_marks=(True, True))
    replay = PIBTController(seed=5)  # labels the learner's states as the expert did
    for t in range(rows.shape[0]):
        obs = _numpy_obs(rows, t)
        pos = obs["position"]
        presence = _presence(pos, obs["agents"].shape[-1])  # the env's map, before the marks
        label = replay({**obs, "agents": presence})
        assert np.array_equal(label, rows.get(("agents", "expert_action"))[t].numpy())
        expected = priority_marks(presence, pos, replay.priority, replay.intent)
        np.testing.assert_array_equal(obs["agents"], expected)


def _presence(pos: np.ndarray, fov: int) -> np.ndarray:
    """Each agent's FoV map of the others from positions (the env's agents channel)."""
    r = fov // 2
    rel = pos[None, :, :] - pos[:, None, :] + r
    inside = (np.abs(pos[None] - pos[:, None]) <= r).all(-1) & ~np.eye(len(pos), dtype=bool)
    out = np.zeros((len(pos), fov, fov), dtype=np.uint8)
    i, j = np.nonzero(inside)
    out[i, rel[i, j, 0], rel[i, j, 1]] = 1
    return out


def test_priority_marks_are_imitation_only():
    with pytest.raises(ValueError, match=r"model.priority_marks = True \(needs total_frames = 0"):
        validate(load_config(["+experiment=smoke", "model.priority_marks=true"]))
    with pytest.raises(ValueError, match=r"model.priority_marks = True \(needs algorithm.imitation.expert"):
        validate(
            load_config(
                [
                    "+experiment=quickstart",
                    "model.priority_marks=true",
                    "algorithm.imitation.expert=greedy",
                ]
            )
        )
    validate(load_config(["+experiment=quickstart", "model.priority_marks=true"]))


# ------------------------------------------------------------------------------ LaCAM as the teacher
LACAM = functools.partial(make_expert, "lacam", time_limit=10.0)
DENSE = [{"family": "random", "num_agents": 32}]  # 20x20: a plan of ~35 steps fits 48


def _core(instance, options):
    return make_core(instance, None, None, {**options, "map_size": None, "num_agents": None})


def test_lacam_labels_are_the_plan_from_the_start_state():
    """The teacher drives: its labels are LaCAM's plan from the start (a `LaCAMPlanner` of the same
    instance and seed), and replayed through the env they bring every agent home with no conflict."""
    options = env_kwargs(load_config(SMALL))
    rows, stats = _collect(options, LACAM, [7], mix=DENSE)
    instance = mix_instance(DENSE[0], 7)
    plan = LaCAMPlanner(instance.obstacles, instance.goals, seed=7).plan(instance.starts, time_limit=10.0)
    labels = rows.get(("agents", "expert_action")).numpy()
    np.testing.assert_array_equal(labels, plan_actions(plan.paths))
    assert torch.equal(rows.get(("agents", "action")), rows.get(("agents", "expert_action")))
    assert rows.get(("agents", "expert_valid")).all() and stats["teacher_failed_share"] == 0.0
    core = _core(instance, options)
    core.reset(seed=7)
    np.testing.assert_array_equal(core.positions(), rows.get(("agents", "position"))[0].numpy())
    for label in labels:
        core.step(label)
        assert not core.last_events.collided.any()
    assert core.terminated and core.metrics()["success"] == 1.0 and stats["success"] == 1.0


def test_dagger_relabels_the_learners_own_states_with_fresh_plans():
    """The learner (a greedy controller) drives: the rows are its trajectory, and each label is the
    teacher's move there, the first move of a fresh LaCAM plan from that configuration wherever the
    learner has left the teacher's plan (nearly every state)."""
    options = env_kwargs(load_config(SMALL))
    rows, _ = _collect(options, LACAM, [8], learner=GreedyController(0), mix=DENSE)
    instance = mix_instance(DENSE[0], 8)
    pos = rows.get(("agents", "position")).numpy()
    actions = rows.get(("agents", "action")).numpy()
    labels = rows.get(("agents", "expert_action")).numpy()
    # the learner's trajectory: its own moves on the rows' observations, replayed through the env
    learner, core = GreedyController(0), _core(instance, options)
    core.reset(seed=8)
    for t in range(len(rows)):
        np.testing.assert_array_equal(core.positions(), pos[t])
        np.testing.assert_array_equal(actions[t], learner(_numpy_obs(rows, t)))
        core.step(actions[t])
    assert (actions != labels).any()  # the learner did not follow the teacher
    # the labels: the teacher on the same states, planning afresh whenever they are off its plan
    planner = LaCAMPlanner(instance.obstacles, instance.goals, seed=8)
    teacher = LaCAMController(seed=8, time_limit=10.0)
    teacher.bind(instance)
    replanned = 0
    for t in range(len(rows)):
        plans = teacher.plans
        np.testing.assert_array_equal(teacher({"position": pos[t]}), labels[t])
        if teacher.plans > plans:
            replanned += 1
            fresh = planner.plan(pos[t], time_limit=10.0).paths
            np.testing.assert_array_equal(labels[t], plan_actions(fresh[:2])[0])
    assert replanned >= 0.8 * len(rows), (replanned, len(rows))


def test_mix_draws_the_families_round_robin_into_one_buffer_per_agent_count():
    options = env_kwargs(load_config(SMALL))
    mix = [
        {"family": "random", "num_agents": 8},
        {"family": "maze", "num_agents": 6},
        {"family": "warehouse", "num_agents": 10},
    ]
    seeds = [11, 12, 13, 14]
    rows, stats = collect_rollouts(options, LACAM, seeds, first_episode=1, mix=mix)
    assert sorted(rows) == [6, 8, 10] and stats["frames"] == sum(part.numel() for part in rows.values())
    for k, seed in enumerate(seeds):  # episode e is drawn from item e % 3 with its own seed
        item = mix[(1 + k) % 3]
        part = rows[item["num_agents"]]
        first = part.get(("agents", "position"))[part.get("episode") == 1 + k][0].numpy()
        np.testing.assert_array_equal(first, mix_instance(item, seed).starts)
    assert set(rows[6].get("episode").tolist()) == {1, 4}  # the maze came up twice
    rb = AgentCountBuffers(1000, 16, 8)
    for part in rows.values():
        rb.extend(part)
    assert len(rb) == stats["frames"] and sorted(rb.buffers) == [6, 8, 10]
    torch.manual_seed(0)
    drawn = {m: 0 for m in rb.buffers}
    for _ in range(150):
        sample = rb.sample()
        m = sample.get("agents").shape[1]
        assert sample.shape == (16,) and sample.get(("agents", "observation", "agents")).shape[1] == m
        slices = sample.reshape(-1, 8)
        assert (slices.get("episode") == slices.get("episode")[:, :1]).all()
        drawn[m] += 1
    for m, buffer in rb.buffers.items():  # each buffer in proportion to the frames it holds
        assert drawn[m] / 150 == pytest.approx(len(buffer) / len(rb), abs=0.12), (m, drawn)


def test_states_without_a_teacher_plan_are_masked_out_of_bc(monkeypatch):
    """A maze item is replaced by a corridor where two agents must swap (no plan exists): that episode
    ends on its first state, kept with expert_valid False, which BC then leaves out."""
    corridor = Instance(
        obstacles=np.ones((6, 6), dtype=bool) & ~np.isin(np.arange(36), [0, 1, 2, 3]).reshape(6, 6),
        starts=np.array([[0, 0], [0, 1]]),
        goals=np.array([[0, 1], [0, 0]]),
    )
    family = imitation.family_instance
    monkeypatch.setattr(
        imitation,
        "family_instance",
        lambda name, *args, **kwargs: corridor if name == "maze" else family(name, *args, **kwargs),
    )
    options = env_kwargs(load_config(SMALL))
    mix = [{"family": "random", "num_agents": 2}, {"family": "maze", "num_agents": 2}]
    rows, stats = _collect(options, LACAM, [3, 4], mix=mix)
    valid = rows.get(("agents", "expert_valid"))
    stuck = rows.get("episode") == 1
    assert stuck.sum() == 1 and not valid[stuck].any() and valid[~stuck].all()
    assert rows.get(("next", "done"))[stuck].all() and not rows.get(("next", "terminated"))[stuck].any()
    assert stats["teacher_failed_share"] == pytest.approx(1 / len(rows))
    assert stats["teacher_failed_episodes"] == 0.5
    logits = TensorDictModule(
        FixedLogits(torch.zeros(2, 5)), [("agents", "position")], [("agents", "logits")]
    )
    bc = BCLoss(logits)
    bc.set_keys(mask=("agents", "expert_valid"))
    assert bc(rows[stuck])["labelled"].item() == 0
    assert bc(rows)["labelled"].item() == bc(rows[~stuck])["labelled"].item() > 0


def test_lacam_rows_carry_the_marks_the_policy_computes_itself():
    """With LaCAM (no priorities of its own) the rows' marks are a `PriorityTracker`'s and the agents'
    own first choices, as `HELSAPolicy` marks observations that carry no priorities."""
    cfg = load_config([*SMALL, "model.priority_marks=true", "model.intent_marks=true"])
    rows, _ = _collect(env_kwargs(cfg), LACAM, [5], priority_marks=(True, True))
    policy = HELSAPolicy(
        build_models(cfg).actor, meta_mode="goal", priority_marks=True, intent_marks=True, seed=5
    )
    for t in range(len(rows)):
        obs = _numpy_obs(rows, t)
        presence = _presence(obs["position"], obs["agents"].shape[-1])  # the env's map, before the marks
        np.testing.assert_array_equal(obs["agents"], policy._marked({**obs, "agents": presence})["agents"])
    assert set(rows.get(("agents", "observation", "agents")).unique().tolist()) >= {1, 2}
    validate(
        load_config(
            ["+experiment=quickstart", "model.priority_marks=true", "algorithm.imitation.expert=lacam"]
        )
    )


def test_the_composed_imitation_group_is_the_schemas():
    composed = OmegaConf.to_container(load_config([]).algorithm.imitation)
    schema = {f.name: f.default for f in fields(ImitationSchema) if f.name != "mix"}
    assert composed == {**schema, "mix": []} and composed["teacher_time_limit"] == 5.0


def test_lacam_imitation_on_a_family_mix_trains_and_writes_its_checkpoint(tmp_path):
    """LaCAM labels on a two-family mix with a DAgger round, BC and the critic on per-agent-count
    buffers (the smoke model: communication and attention on), end to end."""
    mix = "[{family:random,num_agents:8},{family:maze,num_agents:6}]"
    cfg = load_config(
        [
            *SMALL,
            "total_frames=0",
            "algorithm.imitation.expert=lacam",
            f"algorithm.imitation.mix={mix}",
            "algorithm.imitation.episodes=2",
            "algorithm.imitation.dagger_rounds=1",
            "algorithm.imitation.dagger_episodes=2",
            "algorithm.imitation.epochs=0.2",
            "algorithm.imitation.dagger_epochs=0.2",
            "algorithm.imitation.batch_size=16",
            "algorithm.imitation.slice_len=8",
        ]
    )
    validate(cfg)
    result = train(cfg, out_dir=tmp_path, progress=False)
    assert result["counters"]["imitation_done"] == 1 and result["counters"]["imitation_updates"] >= 2
    assert result["imitation"]["imitation/round"] == 1.0
    assert 0.0 <= result["imitation"]["imitation/teacher_failed_share"] < 1.0
    assert (tmp_path / "imitation.pt").is_file()
    policy = load_helsa_policy(tmp_path / "imitation.pt")
    assert policy.low_level is not None
