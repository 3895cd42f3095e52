"""Two in-process probes of COMA's learning dynamics at 40x40 / 8 agents (docs/experiments.md).

Run from the repository root with the project's venv::

    .venv/bin/python benchmarks/coma_dynamics_probe.py critic   # the critic alone, on random moves
    .venv/bin/python benchmarks/coma_dynamics_probe.py actor    # actor + critic, printing the collapse

Both use the quickstart's networks (``+experiment=quickstart``, ``model.own_cell_skip=true``) on the
primitive env with shortest-route subgoals, ``env.reward_mode=individual`` and
``env.progress_reward=0.25`` (so the true immediate reward of a move along a heuristic channel is
+0.225, of staying -0.025, of another move -0.275, of a collision -5), 256-frame rollouts cut into
32-step `COMALoss` minibatches, Adam, torch seeded with 0, 2 threads.

* ``critic``: 40 rollouts of uniformly random allowed moves (`MaskedRandomPolicy`), critic-only
  updates with gamma 0 (TD(0) targets = immediate rewards, lr 3e-4). Before each rollout's updates it
  prints, on that fresh rollout, the critic's mean Q(H) - Q(stay) and Q(other) - Q(stay) over the
  allowed moves, and how often the best allowed heuristic move outranks the best other allowed move.
* ``actor``: 45 rollouts of the current actor (sampling); the critic learns from the start (gamma
  ``--gamma``, default 0, TD(lambda 0.8)), the actor from rollout 5 on (``--actor-loss``, default
  ``expected``; lr ``--lr``, default 3e-4; entropy 0.01). Every third rollout it prints the fraction of
  agent-steps that moved along a heuristic channel, stayed, or collided, the policy entropy and the
  critic loss.
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ValueEstimators

from helsa_torchrl.config import env_kwargs, load_config
from helsa_torchrl.envs import GROUP, MaskedRandomPolicy, make_primitive_env
from helsa_torchrl.models import build_models, set_torch_threads
from helsa_torchrl.objectives import COMALoss

OVERRIDES = [
    "+experiment=quickstart",
    "meta_controller=shortest_route",
    "model.own_cell_skip=true",
    "env.progress_reward=0.25",
    "env.reward_mode=individual",
    "model.priority_marks=false",  # imitation-only inputs
    "model.intent_marks=false",
]


def own_heuristic(batch) -> torch.Tensor:
    """(T, n, 4) bool: the heuristic channels at each agent's own cell."""
    h = batch[GROUP, "observation", "heuristic"]
    c = h.shape[-1] // 2
    return h[..., :, c, c].bool()


def probe_critic(rollouts: int = 40) -> None:
    cfg = load_config(OVERRIDES)
    models = build_models(cfg)
    env = make_primitive_env(env_kwargs(cfg), seed=0)
    loss = COMALoss(models.actor_logits, models.critic, delay_critic=False)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.0)
    optimizer = torch.optim.Adam(models.critic.parameters(), 3e-4)
    policy = MaskedRandomPolicy(seed=0)
    for k in range(rollouts):
        batch = env.rollout(256, policy, break_when_any_done=False)
        with torch.no_grad():
            td = batch.clone()
            models.critic(td)
            q = td[GROUP, "state_action_value"]  # (T, n, 5)
            allowed = batch[GROUP, "action_mask"][..., 1:]
            closer = own_heuristic(batch)
            good, other = closer & allowed, ~closer & allowed
            moves = q[..., 1:] - q[..., :1]
            both = good.any(-1) & other.any(-1)
            best_good = q[..., 1:].masked_fill(~good, -1e9).amax(-1)
            best_other = q[..., 1:].masked_fill(~other, -1e9).amax(-1)
            rank = (best_good > best_other)[both].float().mean()
        print(
            f"rollout {k:2d}, {k * 8:3d} updates: Q(H)-Q(stay) {moves[good].mean():+.3f} (true +0.25), "
            f"Q(other)-Q(stay) {moves[other].mean():+.3f} (true -0.25), best H > best other {rank:.2f}",
            flush=True,
        )
        for start in range(0, 256, 32):
            out = loss(batch[start : start + 32])
            optimizer.zero_grad()
            out["loss_critic"].backward()
            optimizer.step()


def probe_actor(gamma: float, lr: float, actor_loss: str, rollouts: int = 45) -> None:
    cfg = load_config(OVERRIDES)
    models = build_models(cfg)
    env = make_primitive_env(env_kwargs(cfg), seed=0)
    loss = COMALoss(
        models.actor_logits, models.critic, delay_critic=False, entropy_coef=0.01, actor_loss=actor_loss
    )
    loss.make_value_estimator(ValueEstimators.TDLambda, gamma=gamma, lmbda=0.8)
    critic_opt = torch.optim.Adam(models.critic.parameters(), 3e-4)
    actor_opt = torch.optim.Adam(models.actor.parameters(), lr)
    started = time.perf_counter()
    for k in range(rollouts):
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            batch = env.rollout(256, models.actor, break_when_any_done=False)
        a = batch[GROUP, "action"]
        closer = own_heuristic(batch).gather(-1, (a - 1).clamp(min=0).unsqueeze(-1)).squeeze(-1)
        along = ((a > 0) & closer).float().mean()
        stay = (a == 0).float().mean()
        collided = batch["next", GROUP, "info", "collided"].float().mean()
        for start in range(0, 256, 32):
            out = loss(batch[start : start + 32])
            critic_opt.zero_grad()
            actor_opt.zero_grad()
            total = out["loss_critic"]
            if k >= 5:
                total = total + out["loss_actor"] + out["loss_entropy"]
            total.backward()
            critic_opt.step()
            if k >= 5:
                actor_opt.step()
        if k % 3 == 0 or k == rollouts - 1:
            print(
                f"rollout {k:2d}: along H {along:.2f}, stay {stay:.2f}, collided {collided:.3f}, "
                f"entropy {out['entropy']:.3f}, critic loss {out['loss_critic']:.3f}, "
                f"{time.perf_counter() - started:.0f} s",
                flush=True,
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("probe", choices=["critic", "actor"])
    parser.add_argument("--gamma", type=float, default=0.0)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--actor-loss", default="expected", choices=["sampled", "expected"])
    args = parser.parse_args()
    set_torch_threads(2)
    torch.manual_seed(0)
    if args.probe == "critic":
        probe_critic()
    else:
        probe_actor(args.gamma, args.lr, args.actor_loss)


if __name__ == "__main__":
    main()
