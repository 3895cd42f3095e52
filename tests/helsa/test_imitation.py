"""Imitation warm start: the behaviour-cloning loss by hand, expert rollouts in the collector's layout,
a short imitation run that must lift the success rate clearly above the untrained actor's, and a
resumed run after the imitation phase that equals an unbroken one."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from helsa_torchrl.config import env_kwargs, load_config, validate
from helsa_torchrl.imitation import collect_rollouts, make_buffer, make_expert, swap_instance
from helsa_torchrl.models import HELSAPolicy, build_models, load_helsa_policy
from helsa_torchrl.objectives import BCLoss, policy_kl
from helsa_torchrl.train import sampling_low_level, train
from mapf_regions_env.config import EnvConfig
from mapf_regions_env.planners import (
    PIBTController,
    PriorityTracker,
    distance_preferences,
    priority_marks,
    rank_moves,
)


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
    with pytest.raises(ValueError, match="algorithm.imitation.expert = 'lacam'"):
        validate(load_config(["+experiment=smoke", "algorithm.imitation.expert=lacam"]))
    with pytest.raises(ValueError, match="algorithm.imitation.dagger_driver = 'greedy'"):
        validate(load_config(["+experiment=smoke", "algorithm.imitation.dagger_driver=greedy"]))
    with pytest.raises(ValueError, match="algorithm.imitation.dead_end_swaps = -1"):
        validate(load_config(["+experiment=smoke", "algorithm.imitation.dead_end_swaps=-1"]))
    with pytest.raises(ValueError, match=r"dead_end_swaps = 5 \(needs 2 agents a pair, env.num_agents = 8"):
        validate(
            load_config(["+experiment=smoke", "env.num_agents=8", "algorithm.imitation.dead_end_swaps=5"])
        )


def test_rollouts_with_planted_dead_end_swaps():
    """Each episode's map is its seed's own, with the last 2k agents planted as dead-end swaps (A starts
    where B's goal is), and PIBT's swap operation still solves them."""
    cfg = load_config(SMALL)
    options = env_kwargs(cfg)
    expert = functools.partial(make_expert, "pibt")
    rows, stats = collect_rollouts(options, expert, [3, 4], dead_end_swaps=1)
    plain, _ = collect_rollouts(options, expert, [3, 4])
    pos = rows.get(("agents", "position"))
    first = rows.get("episode") == 0
    instance = swap_instance(EnvConfig(**options).resolve(None), 1, 3)
    np.testing.assert_array_equal(pos[first][0].numpy(), instance.starts)
    np.testing.assert_array_equal(instance.starts[-2], instance.goals[-1])
    assert not torch.equal(pos[first][0], plain.get(("agents", "position"))[plain.get("episode") == 0][0])
    assert stats["success"] == 1.0


def test_dagger_driver_samples_with_the_evaluation_rule_when_asked():
    cfg = load_config([*SMALL, "eval_occupied_penalty=6", "eval_temperature=1.5"])
    models = build_models(cfg)
    plain = sampling_low_level(cfg, models, torch.device("cpu")).__self__
    rule = sampling_low_level(cfg, models, torch.device("cpu"), eval_rule=True).__self__
    assert (plain.occupied_penalty, plain.temperature, plain.greedy) == (0.0, 1.0, False)
    assert (rule.occupied_penalty, rule.temperature, rule.greedy) == (6.0, 1.5, False)
    assert rule.actor is models.actor  # the training networks, not a copy


def test_expert_rollouts_have_the_collectors_layout():
    cfg = load_config(SMALL)
    rows, stats = collect_rollouts(env_kwargs(cfg), functools.partial(make_expert, "pibt"), [3, 4])
    m = cfg.env.num_agents
    assert rows.get(("agents", "observation", "heuristic")).shape[1:] == (m, 4, cfg.env.fov, cfg.env.fov)
    assert rows.get(("agents", "position")).shape[1:] == (m, 2)
    assert torch.equal(rows.get(("agents", "action")), rows.get(("agents", "expert_action")))  # expert drove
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
    untrained = HELSAPolicy(build_models(cfg).actor, meta_mode="shortest_route", greedy=False)
    before = _success(untrained.low_level, cfg, seeds)
    train(cfg, out_dir=tmp_path, progress=False)
    torch.manual_seed(0)
    imitated = load_helsa_policy(tmp_path / "imitation.pt", greedy=False)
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
    plain, _ = collect_rollouts(env_kwargs(cfg), expert, [3])
    marked, _ = collect_rollouts(env_kwargs(cfg), expert, [3], priority_marks=(True, False))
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
    plain, _ = collect_rollouts(env_kwargs(cfg), functools.partial(make_expert, "pibt"), [4])
    obs = _numpy_obs(plain, 0)
    prio = np.array([1.5, 3.25, 1.75, 2.0])
    marked = HELSAPolicy(actor, meta_mode="goal", greedy=True, priority_marks=True)
    reference = HELSAPolicy(actor, meta_mode="goal", greedy=True)
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], prio)}
    actions = marked.low_level({**obs, "priority": prio})
    np.testing.assert_array_equal(actions, reference.low_level(seen))
    # without obs["priority"]: the policy's own tracker, seeded like PIBT's
    own = PriorityTracker(np.random.default_rng(0))(obs["position"], obs["heuristic"])
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], own)}
    np.testing.assert_array_equal(
        HELSAPolicy(actor, meta_mode="goal", greedy=True, priority_marks=True, seed=0).low_level(obs),
        reference.low_level(seen),
    )
    # intents: given, or each agent's first choice by its own heuristic (PIBT's ranking, own draws)
    intent = np.array([1, 0, 4, 2])
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], prio, intent)}
    both = HELSAPolicy(actor, meta_mode="goal", greedy=True, priority_marks=True, intent_marks=True)
    np.testing.assert_array_equal(
        both.low_level({**obs, "priority": prio, "intent": intent}), reference.low_level(seen)
    )
    rng = np.random.default_rng(1)
    own = rank_moves(distance_preferences(obs["heuristic"], obs["agents"]), obs["action_mask"], rng)[:, 0]
    seen = {**obs, "agents": priority_marks(obs["agents"], obs["position"], prio, own)}
    both = HELSAPolicy(actor, meta_mode="goal", greedy=True, priority_marks=True, intent_marks=True, seed=1)
    np.testing.assert_array_equal(both.low_level({**obs, "priority": prio}), reference.low_level(seen))
    with pytest.raises(ValueError, match="intent_marks needs priority_marks"):
        HELSAPolicy(actor, meta_mode="goal", intent_marks=True)


def test_intent_marked_dagger_rows_show_the_experts_intents():
    cfg = load_config(SMALL)
    expert = functools.partial(make_expert, "pibt")
    torch.manual_seed(0)
    learner = HELSAPolicy(
        build_models(cfg).actor, meta_mode="goal", greedy=False, priority_marks=True, intent_marks=True
    ).low_level
    rows, _ = collect_rollouts(env_kwargs(cfg), expert, [5], learner=learner, priority_marks=(True, True))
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
