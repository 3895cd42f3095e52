"""The one TorchRL bridge (`helsa_torchrl.envs`): `BatchedMAPFEnv` and `BatchedOptionsEnv` for every B.

Every sub-env of a batch is checked against the torch-free PettingZoo env it stands for: the same
seed and the same actions give, step by step and across the resets inside a rollout, the same
observations, action masks, infos, running metrics, positions, state, rewards and dones. Then specs,
shapes and dtypes, seeding, the options level's clock, the learned meta controller and low level
over a batch, the upper phase's decision rows, and (slow) TorchRL worker processes.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

import mapf_regions_env
from helsa_torchrl.config import env_kwargs, load_config
from helsa_torchrl.decision import DecisionRule
from helsa_torchrl.envs import GROUP, BatchedMAPFEnv, BatchedOptionsEnv, MaskedRandomPolicy
from helsa_torchrl.meta_controller import LearnedMetaController
from helsa_torchrl.models import build_models
from helsa_torchrl.policies import BatchedLowLevel, HELSAPolicy
from helsa_torchrl.train import decision_transitions, first_episode
from mapf_regions_env.routing import shortest_route

SMALL = {"map_size": 20, "num_agents": 4, "fov": 7, "max_episode_steps": 12}
ENVS = {"primitive": BatchedMAPFEnv, "options": BatchedOptionsEnv}


def rollout(env, steps: int, seed: int, policy_seed: int = 0, **kwargs) -> TensorDictBase:
    """`steps` steps from ``reset(seed=seed)`` under masked random actions, resetting sub-envs that end."""
    td = env.reset(seed=seed)
    policy = MaskedRandomPolicy(seed=policy_seed)
    return env.rollout(steps, policy, auto_reset=False, tensordict=td, break_when_any_done=False, **kwargs)


def assert_same_leaves(a: TensorDictBase, b: TensorDictBase) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True, msg=f"{key} differs")


def _agent_index(name: str) -> int:
    return int(name.rsplit("_", 1)[1])


def stack(per_agent: dict, key: str | None = None) -> np.ndarray:
    agents = sorted(per_agent, key=_agent_index)
    if key is None:
        return np.array([per_agent[a] for a in agents])
    return np.stack([np.asarray(per_agent[a][key]) for a in agents])


def assert_plays_pettingzoo(td: TensorDictBase, level: str, options: dict, seed: int, last: bool = False):
    """Sub-env rows `td` [T] are what ``parallel_env(level, **options)`` reset with `seed` gives under
    the same actions (reset without a seed after an episode ends, as the batch's partial reset does);
    `last`: the rows end at the first episode's end."""
    env = mapf_regions_env.parallel_env(level=level, **options)
    obs, infos = env.reset(seed=seed)
    ends = 0
    for t, joint in enumerate(td[GROUP, "action"].tolist()):
        before = (obs, infos, env.metrics(), env.state(), env.positions())
        obs, rewards, terms, truncs, infos = env.step(dict(zip(env.possible_agents, joint)))
        after = (obs, infos, env.metrics(), env.state(), env.positions())
        for prefix, (o, info, metrics, state, positions) in (((), before), (("next",), after)):
            row = td[t]
            sub = row[(*prefix, GROUP)]
            for key in sub["observation"].keys():
                assert np.array_equal(sub["observation", key].numpy(), stack(o, key)), (t, prefix, key)
            mask = stack(o, "action_mask").astype(bool)  # also on the terminal step
            assert np.array_equal(sub["action_mask"].numpy(), mask), (t, prefix)
            kept = {k for k in sub["info"].keys() if not k.startswith("metrics_")}
            assert kept == set(next(iter(info.values()))), (t, prefix)
            for key in kept:
                assert np.array_equal(sub["info", key].numpy(), stack(info, key)), (t, prefix, key)
            for name, value in metrics.items():  # the running metrics, on every step
                got = sub["info", f"metrics_{name}"].numpy()
                np.testing.assert_allclose(got, np.full(got.shape, value), rtol=1e-6, equal_nan=True)
            assert np.array_equal(sub["position"].numpy(), positions), (t, prefix)
            assert np.array_equal(row[(*prefix, "state")].numpy(), state), (t, prefix)
        nxt = td[t]["next", GROUP]
        np.testing.assert_allclose(nxt["reward"].squeeze(-1).numpy(), stack(rewards), rtol=1e-6)
        assert np.array_equal(nxt["terminated"].squeeze(-1).numpy(), stack(terms))
        assert np.array_equal(nxt["truncated"].squeeze(-1).numpy(), stack(truncs))
        done = bool(terms["agent_0"] or truncs["agent_0"])
        assert td[t]["next", "done"].item() == done, t
        if done:
            ends += 1
            if last:
                assert t == td.shape[0] - 1
                return ends
            obs, infos = env.reset()
    return ends


# ---------------------------------------------------------------------- equal to the PettingZoo env
@pytest.mark.parametrize("b", [1, 3])
@pytest.mark.parametrize("level", ["primitive", "options"])
def test_each_sub_env_plays_the_pettingzoo_env(level, b):
    td = rollout(ENVS[level](b, SMALL), 30, seed=5)
    assert td.batch_size == (b, 30)
    ends = [assert_plays_pettingzoo(td[i], level, SMALL, seed=5 + i) for i in range(b)]
    assert min(ends) >= 1  # the comparison crosses episode ends, and partial resets for b > 1


@pytest.mark.parametrize("epsilon", [0.0, 0.5])
def test_a_learned_meta_controller_over_a_batch_plays_each_instance_as_alone(epsilon):
    """`BatchedMAPFEnv(meta_controller=...)`: the learned upper level picks every subgoal of every
    sub-env (at the resets through each instance's core, then on the whole batch); sub-env i plays
    the PettingZoo env under its own copy seeded 4 + i. Exploring without its own rng (``rng=None``),
    it draws from each instance's generator, as over one env; a direction that does not exist fails
    with a ValueError naming the agent."""
    cfg = load_config(["+experiment=smoke"])
    torch.manual_seed(0)
    qnet = build_models(cfg).qnet
    options = {**SMALL, "map_size": 16, "num_agents": 3, "region_size": 4, "max_episode_steps": 15}
    b, calls = 3, []
    rng = 0 if epsilon == 0 else None

    def meta():
        return LearnedMetaController(qnet, epsilon=epsilon, rng=rng, view=cfg.env.region_view)

    batch_meta = meta()

    def counted(core, agents):  # the batch's controller, counting the decisions made on the batch
        calls.append(agents.size if hasattr(core, "instance_core") else 0)
        return batch_meta(core, agents)

    td = rollout(BatchedMAPFEnv(b, options, meta_controller=counted), 35, seed=4)
    assert int(td["next", "done"].sum()) >= b and sum(calls) > 0
    for i in range(b):
        assert_plays_pettingzoo(td[i], "primitive", {**options, "meta_controller": meta()}, seed=4 + i)

    def bad(core, agents):  # the route at the resets, then a direction that does not exist
        return np.full(agents.size, 9) if hasattr(core, "instance_core") else shortest_route(core, agents)

    env = BatchedMAPFEnv(1, options, meta_controller=bad, seed=0)
    with pytest.raises(ValueError, match="subgoal direction 9 for agent .* of env 0 in region"):
        env.rollout(35, MaskedRandomPolicy(seed=0), break_when_any_done=False)


def _first_episode(td):
    """Sub-env rows of a ``break_when_all_done`` rollout up to and including its first done."""
    return td[: int(td["next", "done"].squeeze(-1).int().argmax()) + 1]


def test_batched_low_level_drives_each_instance_as_its_own_helsa_policy_would():
    """B instances under one `BatchedLowLevel` (one actor call over all agents, per-instance PIBT
    marks) play, step for step, the episodes of the PettingZoo options env under a greedy
    `HELSAPolicy.low_level` with marks seeded seed + i."""
    cfg = load_config(["+experiment=smoke", "model.priority_marks=true", "model.intent_marks=true"])
    torch.manual_seed(0)
    actor = build_models(cfg).actor
    options = {**env_kwargs(cfg, "options"), "max_episode_steps": 40}

    def policy(seed):
        return HELSAPolicy(actor, meta_mode="goal", seed=seed, priority_marks=True, intent_marks=True)

    b = 2
    batched = BatchedOptionsEnv(b, options, low_level=BatchedLowLevel(policy(0), b, seed=5))
    start = batched.reset(seed=1)
    td = batched.rollout(
        60, MaskedRandomPolicy(seed=0), auto_reset=False, tensordict=start, break_when_all_done=True
    )
    assert first_episode(td).sum(1).tolist() == [1, 2]  # sub-env 0 rests while sub-env 1 goes on
    for i in range(b):
        single = {**options, "low_level": policy(5 + i).low_level}
        assert assert_plays_pettingzoo(_first_episode(td[i]), "options", single, seed=1 + i, last=True) == 1
    with pytest.raises(ValueError, match="BatchedLowLevel runs without a shield"):
        BatchedLowLevel(HELSAPolicy(actor, meta_mode="goal", rule=DecisionRule(shield="pibt")), b)


def test_decision_rows_of_a_batched_rollout_are_each_sub_envs_first_episode_in_turn():
    """`decision_transitions` of a [B, T] rollout = the rows of each sub-env's first episode played
    alone (B = 1), concatenated (sub-env b's agents are agents b * M + m); `first_episode` marks them."""
    small = {**SMALL, "map_size": 16, "num_agents": 3, "max_episode_steps": 15}
    b = 3
    td = BatchedOptionsEnv(b, small, seed=11).rollout(
        40, MaskedRandomPolicy(seed=2), break_when_all_done=True
    )
    first = first_episode(td)
    assert first.sum(1).tolist() == [4, 9, 8]
    singles = []
    for i in range(b):
        want = _first_episode(td[i])
        assert int(first[i].sum()) == want.shape[0]
        alone = BatchedOptionsEnv(1, small, seed=11 + i).rollout(
            40, Replay(want[GROUP, "action"][:, None]), break_when_all_done=True
        )
        assert_same_leaves(alone[0], want)
        singles.append(decision_transitions(alone))
    assert_same_leaves(torch.cat(singles), decision_transitions(td))


class Replay:
    """A policy that writes recorded actions, one row per call."""

    def __init__(self, actions: torch.Tensor):
        self.actions = iter(actions)

    def __call__(self, td):
        td.set((GROUP, "action"), next(self.actions))
        return td


# ------------------------------------------------------------------------------------------ specs
@pytest.mark.parametrize("b", [1, 3])
@pytest.mark.parametrize("level", ["primitive", "options"])
def test_check_env_specs_and_rand_action_keeps_to_every_mask(level, b):
    env = ENVS[level](b, SMALL, seed=0)
    check_env_specs(env)
    # across partial resets (episodes of different lengths): random actions are allowed ones
    td, resets = env.reset(seed=1), 0
    for _ in range(40):
        td = env.rand_action(td)
        assert td[GROUP, "action_mask"].gather(-1, td[GROUP, "action"].unsqueeze(-1)).all()
        out, td = env.step_and_maybe_reset(td)
        resets += int(out["next", "done"].sum())
    assert resets >= b


def test_primitive_rollout_shapes_and_dtypes():
    td = rollout(BatchedMAPFEnv(1, SMALL), 20, seed=3)
    t, n, fov = 20, SMALL["num_agents"], SMALL["fov"]
    assert td.batch_size == (1, t)
    td = td[0]
    obs = td[GROUP, "observation"]
    assert obs["heuristic"].shape == (t, n, 4, fov, fov) and obs["heuristic"].dtype == torch.uint8
    assert obs["agents"].shape == obs["obstacles"].shape == (t, n, fov, fov)
    assert "action_mask" not in obs.keys()  # lifted to the group
    assert td[GROUP, "action_mask"].shape == (t, n, 5) and td[GROUP, "action_mask"].dtype == torch.bool
    assert td[GROUP, "action"].shape == (t, n) and td[GROUP, "action"].dtype == torch.int64
    assert td[GROUP, "position"].shape == (t, n, 2) and td[GROUP, "position"].dtype == torch.int64
    assert td["next", GROUP, "reward"].shape == (t, n, 1)
    for key in ("done", "terminated", "truncated"):
        assert td["next", GROUP, key].shape == (t, n, 1) and td["next", GROUP, key].dtype == torch.bool
        assert td["next", key].shape == (t, 1)
    assert td["state"].shape == (t, 3, 20, 20) and td["state"].dtype == torch.uint8
    info = td["next", GROUP, "info"]
    assert info["region"].dtype == info["subgoal_direction"].dtype == info["row"].dtype == torch.int64
    assert info["collided"].dtype == torch.bool and info["region"].shape == (t, n)
    assert info["metrics_success"].dtype == torch.float32
    assert torch.equal(
        td[GROUP, "position"], torch.stack([td[GROUP, "info", "row"], td[GROUP, "info", "col"]], -1)
    )
    # the step limit (12) truncates every agent at once, root done = all agents done, then a new episode
    done = td["next", GROUP, "done"].squeeze(-1)
    assert (done.all(-1) == done.any(-1)).all()
    assert done.all(-1).nonzero().flatten().tolist() == [11]
    assert td["next", "truncated"][11].item() and not td["next", "terminated"][11].item()
    assert (td["next", "done"].squeeze(-1) == done.all(-1)).all()
    steps = td["next", GROUP, "info", "metrics_steps"][:, 0]
    assert steps[11] == 12 and steps[12] == 1


def test_options_rollout_shapes_and_dtypes():
    td = rollout(BatchedOptionsEnv(1, SMALL), 10, seed=3)[0]
    n = SMALL["num_agents"]
    obs = td[GROUP, "observation"]
    assert obs["agents"].shape == obs["targets"].shape == (10, n, 5, 5) and obs["agents"].dtype == torch.int32
    assert obs["heuristic"].shape == (10, n, 4, 5, 5) and obs["off_map"].dtype == torch.uint8
    assert obs["came_from"].shape == (10, n, 5) and obs["came_from"].dtype == torch.int8
    info = td[GROUP, "info"]
    assert info["needs_subgoal"].dtype == info["invalid_subgoal"].dtype == torch.bool
    assert info["duration"].dtype == torch.int64 and info["duration"].shape == (10, n)
    assert info["needs_subgoal"][0].all() and (info["duration"][0] == 0).all()  # the reset: all decide


def test_metrics_and_positions_can_be_left_out():
    td = rollout(BatchedMAPFEnv(2, SMALL, metrics=False, position=False), 13, seed=2)
    assert not [k for k in td["next", GROUP, "info"].keys() if k.startswith("metrics_")]
    assert (GROUP, "position") not in td.keys(True, True)
    with pytest.raises(ValueError, match="instance"):
        BatchedMAPFEnv(2, {**SMALL, "instance": object()})
    with pytest.raises(ValueError, match=r"low_level: pass it as BatchedOptionsEnv\(low_level=\.\.\.\)"):
        BatchedOptionsEnv(2, {**SMALL, "low_level": print})


# ------------------------------------------------------------------------------------ options level
def test_options_durations_are_consistent_and_sum_to_the_episode_length():
    env = BatchedOptionsEnv(1, {**SMALL, "max_episode_steps": 25})
    td = env.rollout(200, MaskedRandomPolicy(seed=1), auto_reset=False, tensordict=env.reset(seed=4))[0]
    done = td["next", "done"].squeeze(-1)
    assert done[-1] and not done[:-1].any()  # rollout stops at the episode's end
    info, next_info = td[GROUP, "info"], td["next", GROUP, "info"]
    elapsed = next_info["metrics_steps"][:, 0] - info["metrics_steps"][:, 0]  # primitive steps per decision
    assert (elapsed >= 1).all()
    length = int(next_info["metrics_steps"][-1, 0])
    assert int(elapsed.sum()) == length
    assert length == 25 or td["next", "terminated"][-1].item()
    # an agent that decided restarts its clock; the others' keep running
    expected = torch.where(info["needs_subgoal"], 0, info["duration"]) + elapsed[:, None]
    assert torch.equal(next_info["duration"], expected)
    # an option ends where the next needs_subgoal is set (or at the end): those durations tile the episode
    ended = next_info["needs_subgoal"] | done[:, None]
    assert (torch.where(ended, next_info["duration"], 0).sum(0) == length).all()
    # the reward F is paid only when an option ends
    assert (td["next", GROUP, "reward"].squeeze(-1)[~ended] == 0).all()


def test_options_ignore_actions_of_agents_with_a_running_option():
    base = MaskedRandomPolicy(seed=2)

    def scrambled(td: TensorDictBase) -> TensorDictBase:
        td = base(td)
        action, needs = td[GROUP, "action"], td[GROUP, "info", "needs_subgoal"]
        td[GROUP, "action"] = torch.where(needs, action, (action + 1 + td[GROUP, "info", "region"]) % 5)
        return td

    env = BatchedOptionsEnv(2, SMALL)
    ref = rollout(env, 15, seed=6, policy_seed=2)
    td = env.rollout(15, scrambled, auto_reset=False, tensordict=env.reset(seed=6), break_when_any_done=False)
    assert not torch.equal(ref[GROUP, "action"], td[GROUP, "action"])  # the scrambling did something
    assert_same_leaves(ref.exclude((GROUP, "action")), td.exclude((GROUP, "action")))


# ------------------------------------------------------------------------------------------ seeding
def test_seeding_is_reproducible_and_distinct_per_sub_env():
    runs = [rollout(BatchedMAPFEnv(3, SMALL), 15, seed=seed) for seed in (7, 7, 8)]
    assert runs[0].batch_size == (3, 15)
    assert_same_leaves(runs[0], runs[1])
    obstacles = runs[0]["state"][:, 0, 0]  # (sub-env, H, W) at t = 0
    for i in range(3):
        for j in range(i):
            assert not torch.equal(obstacles[i], obstacles[j]), (i, j)
    assert not torch.equal(runs[2]["state"][:, 0], runs[0]["state"][:, 0])
    td = BatchedMAPFEnv(2, SMALL).reset(seed=21)  # sub-env i starts parallel_env's instance 21 + i
    for i in range(2):
        plain = mapf_regions_env.parallel_env(**SMALL)
        plain.reset(seed=21 + i)
        assert np.array_equal(td["state"][i].numpy(), plain.state())


@pytest.mark.slow
def test_worker_processes_match_one_process():
    """TorchRL's `ParallelEnv` of single-instance envs (the local collector with ``num_workers > 1``)
    runs what its `SerialEnv` runs: batch [W, 1]."""

    def make():
        return BatchedOptionsEnv(1, SMALL)

    parallel = ParallelEnv(2, make)
    try:
        check_env_specs(parallel)
        got = rollout(parallel, 12, seed=3)
    finally:
        parallel.close()
    serial = SerialEnv(2, make)
    want = rollout(serial, 12, seed=3)
    serial.close()
    assert got.batch_size == (2, 1, 12)
    assert_same_leaves(got, want)
