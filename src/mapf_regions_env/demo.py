"""`python -m mapf_regions_env.demo`: one episode at the paper's smallest scale with the built-in
greedy controller; prints the metrics and writes the first and last frames as one PNG."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .animation import save_png
from .controllers import GreedyController
from .envs.joint import PrimitiveJointEnv


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--map-size", type=int, default=40)
    parser.add_argument("--num-agents", type=int, default=None, help="default: the paper's Table I count")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="folder for episode.png")
    args = parser.parse_args(argv)

    env = PrimitiveJointEnv(map_size=args.map_size, num_agents=args.num_agents, render_mode="rgb_array")
    obs, _ = env.reset(seed=args.seed)
    controller = GreedyController(seed=args.seed)
    first = env.render()
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(controller(obs))
        done = terminated or truncated
    last = env.render()
    metrics = env.metrics()
    gap = np.full((first.shape[0], 8, 3), 255, dtype=np.uint8)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "episode.png"
    save_png(np.concatenate([first, gap, last], axis=1), path)
    print(json.dumps({k: round(v, 3) for k, v in metrics.items()}, indent=2))
    print(f"first and last frame: {path}")
    return metrics


if __name__ == "__main__":
    main()
