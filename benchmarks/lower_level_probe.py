"""Does the COMA controller learn on this CPU in minutes? One short training run, then probes.

Run from the repository root with the project's venv, one configuration per call (Hydra overrides
after the name)::

    .venv/bin/python benchmarks/lower_level_probe.py NAME [override ...]  # appends to --jsonl

The run is `helsa_torchrl.train.train` on ``+experiment=quickstart`` (40x40, 8 agents) with
``meta_controller=shortest_route`` (the env's region route sets every subgoal, so only the lower level
learns), no evaluation, no intermediate checkpoints, plus the overrides (e.g.
``max_train_time_s=150 env.progress_reward=0.25 algorithm.lower.lr=0.0001``). The trained actor is then
probed on fixed seeds, the same for every configuration:

* ``agree_greedy`` / ``stay_greedy``: over 4 episodes x 40 steps (seeds 500-503) driven by the greedy
  actor, the fraction of agent-steps whose move follows one of the agent's heuristic channels (one step
  closer to its subgoal), and the fraction that stay;
* ``subgoal20_greedy`` / ``subgoal20_sample``: `helsa_torchrl.evaluate.subgoal_success_rate` over 30
  episodes (seeds 10000-10029), first subgoal within 20 steps, greedy and sampled actor;
* ``ep_greedy`` / ``ep_sample``: (success rate, mean fraction of agents on their goal at the end) over
  10 whole episodes (seeds 20000-20009, 256 steps) with the shortest-route subgoals;
* ``entropy``: the actor's mean policy entropy on the last training batch (ln 5 = 1.61 is uniform over
  5 moves; ~1.42 is uniform over the allowed ones; 0 is deterministic).

One JSON line per call is printed and appended to ``--jsonl``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Callable

import numpy as np
import torch

import mapf_regions_env
from helsa_torchrl.config import env_kwargs, load_config
from helsa_torchrl.evaluate import subgoal_success_rate
from helsa_torchrl.models import load_helsa_policy
from helsa_torchrl.train import train

LowLevel = Callable[[dict[str, np.ndarray]], np.ndarray]


def heuristic_agreement(low: LowLevel, options: dict, seeds=range(500, 504), steps: int = 40):
    """(fraction of moves along a heuristic channel, fraction of stays) of `low` driving every agent."""
    env = mapf_regions_env.parallel_env(level="primitive", **options)
    good = stay = total = 0
    for seed in seeds:
        env.reset(seed=seed)
        core = env.core
        obs = core.observe()
        for _ in range(steps):
            a = np.asarray(low({**obs, "position": core.positions()}))
            c = obs["heuristic"].shape[-1] // 2
            closer = obs["heuristic"][np.arange(a.size), np.maximum(a - 1, 0), c, c] > 0
            good += int(((a > 0) & closer).sum())
            stay += int((a == 0).sum())
            total += a.size
            obs, _ = core.step(core.check_actions(a))
    return good / total, stay / total


def whole_episodes(low: LowLevel, options: dict, seeds=range(20000, 20010)) -> tuple[float, float]:
    """(success rate, mean fraction of agents on their goal at the end) with shortest-route subgoals."""
    env = mapf_regions_env.parallel_env(level="primitive", **options)
    success, on_goal = [], []
    for seed in seeds:
        env.reset(seed=seed)
        core = env.core
        obs = core.observe()
        while not (core.terminated or core.truncated):
            a = np.asarray(low({**obs, "position": core.positions()}))
            obs, _ = core.step(core.check_actions(a))
        success.append(core.metrics()["success"])
        on_goal.append(core.sim.num_on_goal / core.num_agents)
    return float(np.mean(success)), float(np.mean(on_goal))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name")
    parser.add_argument("overrides", nargs="*")
    parser.add_argument("--jsonl", default="benchmarks/results/lower_level_probe.jsonl")
    args = parser.parse_args()
    base = ["+experiment=quickstart", "eval_after_train=false", "meta_controller=shortest_route"]
    base += ["model.priority_marks=false", "model.intent_marks=false"]  # imitation-only inputs
    base += ["algorithm.imitation.critic=true"]  # COMA fine-tuning reads the pretrained critic
    cfg = load_config([*base, "checkpoint_interval=0", *args.overrides])
    options = env_kwargs(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        result = train(cfg, out_dir=tmp, progress=False)
        greedy = load_helsa_policy(result["checkpoint"]).low_level
        sampled = load_helsa_policy(result["checkpoint"], greedy=False).low_level
        agree, stay = heuristic_agreement(greedy, options)
        sub_g = subgoal_success_rate(greedy, options, range(10000, 10030), 20)
        torch.manual_seed(0)
        sub_s = subgoal_success_rate(sampled, options, range(10000, 10030), 20)
        ep_g = whole_episodes(greedy, options)
        torch.manual_seed(0)
        ep_s = whole_episodes(sampled, options)
    row = {
        "name": args.name,
        "overrides": args.overrides,
        "frames": result["counters"]["frames"],
        "updates": result["counters"]["lower_updates"],
        "timing": {k: round(v, 1) for k, v in result["timing"].items()},
        "agree_greedy": round(agree, 3),
        "stay_greedy": round(stay, 3),
        "subgoal20_greedy": round(sub_g, 3),
        "subgoal20_sample": round(sub_s, 3),
        "ep_greedy": ep_g,
        "ep_sample": ep_s,
        "entropy": round(result["scalars"].get("lower/entropy", float("nan")), 3),
    }
    print(json.dumps(row))
    if args.jsonl:
        with open(args.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
