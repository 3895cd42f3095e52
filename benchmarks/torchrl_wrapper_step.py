"""Time per TorchRL step of TorchRL's own `PettingZooWrapper` against `StackedPettingZooWrapper`.

Run from the repository root with the project's venv::

    .venv/bin/python benchmarks/torchrl_wrapper_step.py [--map-size 40] [--steps 200]

Both wrap the same `TorchRLInfoAdapter` over ``mapf_regions_env.parallel_env(level=...)`` with the
keyword arguments `helsa_torchrl.envs.wrap_parallel_env` uses (all agents in one group, categorical
actions, the global state), seeded alike; each does one ``env.rollout(steps, MaskedRandomPolicy)``
(episodes reset inside it), and the wall time is divided by the steps. Both levels, map side
``--map-size`` with Table I's agent count. That the two produce the same tensordicts is a test
(``tests/helsa/test_envs.py::test_stacked_wrapper_equals_the_stock_pettingzoo_wrapper``), not this.
"""

from __future__ import annotations

import argparse
import time
import warnings

from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType

import mapf_regions_env
from helsa_torchrl.envs import MaskedRandomPolicy, StackedPettingZooWrapper, TorchRLInfoAdapter

KWARGS = {
    "group_map": MarlGroupMapType.ALL_IN_ONE_GROUP,
    "use_mask": False,
    "done_on_any": False,
    "categorical_actions": True,
    "return_state": True,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map-size", type=int, default=40)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
    print("| level | wrapper | ms per TorchRL step |\n|---|---|---:|")
    for level in ("primitive", "options"):
        for cls in (PettingZooWrapper, StackedPettingZooWrapper):
            env = cls(
                TorchRLInfoAdapter(mapf_regions_env.parallel_env(level=level, map_size=args.map_size)),
                **KWARGS,
            )
            env.set_seed(3)
            started = time.perf_counter()
            td = env.rollout(args.steps, MaskedRandomPolicy(seed=1), break_when_any_done=False)
            ms = (time.perf_counter() - started) / td.shape[0] * 1e3
            print(f"| {level} | {cls.__name__} | {ms:.2f} |")


if __name__ == "__main__":
    main()
