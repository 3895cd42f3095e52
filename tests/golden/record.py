"""Golden traces of whole episodes: `python tests/golden/record.py [case ...]` writes tests/golden/<case>.npz.

Each case runs fixed seeds through one env view (primitive or options level, single env or vector env
with B instances) with a fixed controller, and keeps every step's actions, positions, rewards and flags,
a CRC32 per step of the observations and per-agent infos, and the metrics of every finished episode.
`tests/test_golden.py` reruns each case and compares it with its file entry by entry.
"""

from __future__ import annotations

import hashlib
import sys
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mapf_regions_env.controllers import GreedyController, ShortestRoutePolicy
from mapf_regions_env.envs import OptionsJointEnv, PrimitiveJointEnv, PrimitiveParallelEnv
from mapf_regions_env.envs.batched import PrimitiveVectorEnv
from mapf_regions_env.envs.batched_options import OptionsVectorEnv
from mapf_regions_env.instances import family_instance
from mapf_regions_env.planners import PIBTController
from mapf_regions_env.routing import shortest_route
from mapf_regions_env.simulator import METRIC_NAMES

HERE = Path(__file__).resolve().parent
CHECKPOINTS = HERE.parents[1] / "src" / "helsa_torchrl" / "checkpoints"
# The learned case's checkpoint, found by content (its file name may change); too large to copy here.
CHECKPOINT_SHA256 = "73483b3a342cee14cf44ba3b94360bab1169bec76c665f640ee571ebc0c919cf"
CHECKPOINT_NAME = "pretrained_helsa.pt"  # its name when the trace was recorded


def crc(arrays: dict[str, np.ndarray]) -> int:
    """CRC32 of the arrays' bytes in key order (dtype and shape included)."""
    value = 0
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        value = zlib.crc32(f"{key}{a.dtype}{a.shape}".encode(), value)
        value = zlib.crc32(a.tobytes(), value)
    return value


class Trace:
    """Per-step rows, stacked into compact arrays by `arrays`."""

    def __init__(self):
        self.rows: dict[str, list] = {}
        self.metrics: list[np.ndarray] = []

    def add(self, **values) -> None:
        for key, value in values.items():
            self.rows.setdefault(key, []).append(np.asarray(value))

    def add_metrics(self, metrics: dict, which: np.ndarray | None = None) -> None:
        """One row per finished episode (`which`: the vector env's ended sub-envs)."""
        table = np.array([np.asarray(metrics[k], dtype=np.float64) for k in METRIC_NAMES])
        if which is None:
            self.metrics.append(table)
        else:
            self.metrics.extend(table.T[np.flatnonzero(which)])

    def arrays(self) -> dict[str, np.ndarray]:
        out = {key: np.stack(rows) for key, rows in self.rows.items()}
        out["metrics"] = np.array(self.metrics, dtype=np.float64).reshape(-1, len(METRIC_NAMES))
        return out


def _positions(p: np.ndarray) -> np.ndarray:
    return np.asarray(p).astype(np.uint8)  # every traced map side is below 256


def _info_crc(info: dict) -> int:
    return crc({k: v for k, v in info.items() if isinstance(v, np.ndarray) and not k.startswith("_")})


# ------------------------------------------------------------------ primitive level, single env
def primitive_joint(controller: str, seed: int, meta=None, **options) -> dict[str, np.ndarray]:
    """One episode of `PrimitiveJointEnv` under a greedy or PIBT controller."""
    env = PrimitiveJointEnv(meta_controller=meta, **options)
    low = GreedyController(seed=seed) if controller == "greedy" else PIBTController(seed=seed)
    obs, info = env.reset(seed=seed)
    trace = Trace()
    trace.add(obs_crc=crc(obs), info_crc=_info_crc(info), positions=_positions(env.positions()))
    done = False
    while not done:
        actions = np.asarray(low({**obs, "position": env.positions()}), dtype=np.int64)
        obs, reward, term, trunc, info = env.step(actions)
        done = term or trunc
        trace.add(
            actions=actions.astype(np.uint8),
            positions=_positions(env.positions()),
            rewards=info["rewards"],
            reward=reward,
            terminated=term,
            truncated=trunc,
            obs_crc=crc(obs),
            info_crc=_info_crc(info),
        )
    trace.add_metrics(env.metrics())
    return trace.arrays()


def primitive_parallel(seed: int, steps: int, **options) -> dict[str, np.ndarray]:
    """`PrimitiveParallelEnv` (the PettingZoo dicts) with seeded random actions, some agents left out."""
    env = PrimitiveParallelEnv(**options)
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    trace = Trace()
    names = env.possible_agents
    for _ in range(steps):
        if not env.agents:
            break
        joint = rng.integers(0, 5, len(names))
        given = rng.random(len(names)) < 0.8
        actions = {a: int(joint[i]) for i, a in enumerate(names) if given[i]}
        obs, rewards, terms, truncs, infos = env.step(actions)
        stacked = {f"{a}/{k}": v for a in sorted(obs) for k, v in obs[a].items()}
        trace.add(
            actions=np.where(given, joint, 255).astype(np.uint8),
            positions=_positions(env.positions()),
            rewards=np.array([rewards[a] for a in names]),
            terminated=np.array([terms[a] for a in names]),
            truncated=np.array([truncs[a] for a in names]),
            obs_crc=crc(stacked),
            info_crc=crc({f"{a}/{k}": np.asarray(v) for a in sorted(infos) for k, v in infos[a].items()}),
        )
    trace.add_metrics(env.metrics())
    return trace.arrays()


# ------------------------------------------------------------------ primitive level, vector env
class PerInstance:
    """One controller per sub-env, called on that sub-env's (M, ...) rows (with ``position``)."""

    def __init__(self, make: Callable[[int], Callable], num_envs: int, seed: int):
        self.controllers = [make(seed + i) for i in range(num_envs)]

    def __call__(self, obs: dict, positions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        moves = np.zeros(positions.shape[:2], dtype=np.int64)
        for i, controller in enumerate(self.controllers):
            if active is None or active[i]:
                rows = {k: v[i] for k, v in obs.items() if k != "active"}
                moves[i] = controller({**rows, "position": positions[i]})
        return moves


def _controller(name: str) -> Callable[[int], Callable]:
    return (lambda s: GreedyController(seed=s)) if name == "greedy" else (lambda s: PIBTController(seed=s))


def primitive_vector(
    controller: str, num_envs: int, seed: int, steps: int, **options
) -> dict[str, np.ndarray]:
    """`steps` steps of `PrimitiveVectorEnv` (NEXT_STEP autoreset included), one controller per sub-env."""
    env = PrimitiveVectorEnv(num_envs=num_envs, **options)
    low = PerInstance(_controller(controller), num_envs, seed)
    obs, info = env.reset(seed=seed)
    trace = Trace()
    for _ in range(steps):
        positions = env.core.positions()
        actions = low(obs, positions)
        obs, reward, term, trunc, info = env.step(actions)
        if "metrics" in info:
            trace.add_metrics(info["metrics"], info["_metrics"])
        trace.add(
            actions=actions.astype(np.uint8),
            positions=_positions(env.core.positions()),
            rewards=info["rewards"],
            reward=reward,
            terminated=term,
            truncated=trunc,
            obs_crc=crc(obs),
            info_crc=_info_crc(info),
        )
    return trace.arrays()


# ------------------------------------------------------------------ options level, single env
def options_joint(
    low_level: str | None,
    seed: int,
    meta: str = "route",
    instance=None,
    checkpoint: Path | None = None,
    **options,
) -> dict[str, np.ndarray]:
    """One episode of `OptionsJointEnv`: `meta` "route" (`ShortestRoutePolicy`), "random" (seeded random
    directions, invalid ones included) or a learned checkpoint's policy; every primitive step's
    positions come from the options loop's hook."""
    policy = None
    if checkpoint is not None:
        from helsa_torchrl.decision import DecisionRule
        from helsa_torchrl.policies import load_helsa_policy

        policy = load_helsa_policy(checkpoint, seed=seed, rule=DecisionRule())  # the argmax, as recorded
        low = policy.low_level
    elif low_level == "pibt":
        low = PIBTController(seed=seed)
    else:
        low = None  # the env's own seeded greedy controller
    env = OptionsJointEnv(instance=instance, low_level=low, **options)
    route = ShortestRoutePolicy(seed=seed)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    trace = Trace()
    primitive: list[np.ndarray] = [_positions(env.positions())]
    env.options.on_primitive_step = lambda _core: primitive.append(_positions(env.positions()))
    done = False
    while not done:
        if policy is not None:
            actions = np.asarray(policy.meta({**obs, "needs_subgoal": info["needs_subgoal"]}))
        elif meta == "random":
            actions = rng.integers(0, 5, env.core.num_agents)
        else:
            actions = route(obs)
        actions = np.asarray(actions, dtype=np.int64)
        obs, reward, term, trunc, info = env.step(actions)
        done = term or trunc
        trace.add(
            actions=actions.astype(np.uint8),
            positions=_positions(env.positions()),
            rewards=info["rewards"],
            reward=reward,
            durations=info["duration"].astype(np.int32),
            terminated=term,
            truncated=trunc,
            obs_crc=crc(obs),
            info_crc=_info_crc(info),
        )
    trace.add_metrics(env.metrics())
    out = trace.arrays()
    out["primitive_positions"] = np.stack(primitive)
    return out


# ------------------------------------------------------------------ options level, vector env
class BatchedLow:
    """A batched low level for `OptionsVectorEnv`: one controller per sub-env, active ones only."""

    def __init__(self, name: str, num_envs: int, seed: int):
        self.per = PerInstance(_controller(name), num_envs, seed)

    def __call__(self, obs: dict) -> np.ndarray:
        return self.per({k: v for k, v in obs.items() if k != "position"}, obs["position"], obs["active"])


def options_vector(
    low_level: str | None, num_envs: int, seed: int, steps: int, **options
) -> dict[str, np.ndarray]:
    """`steps` options steps of `OptionsVectorEnv` with `ShortestRoutePolicy` over all B x M agents."""
    low = None if low_level is None else BatchedLow(low_level, num_envs, seed)
    env = OptionsVectorEnv(num_envs=num_envs, low_level=low, **options)
    route = ShortestRoutePolicy(seed=seed)
    obs, info = env.reset(seed=seed)
    trace = Trace()
    b, m = num_envs, env.core.num_agents
    for _ in range(steps):
        flat = {k: v.reshape(b * m, *v.shape[2:]) for k, v in obs.items()}
        actions = np.asarray(route(flat), dtype=np.int64).reshape(b, m)
        obs, reward, term, trunc, info = env.step(actions)
        if "metrics" in info:
            trace.add_metrics(info["metrics"], info["_metrics"])
        trace.add(
            actions=actions.astype(np.uint8),
            positions=_positions(env.core.core.positions()),
            rewards=info["rewards"],
            reward=reward,
            durations=info["duration"].astype(np.int32),
            terminated=term,
            truncated=trunc,
            obs_crc=crc(obs),
            info_crc=_info_crc(info),
        )
    return trace.arrays()


def find_checkpoint() -> Path | None:
    """The learned case's checkpoint: any shipped `.pt` file with the recorded sha256."""
    named = CHECKPOINTS / CHECKPOINT_NAME
    candidates = [named, *sorted(CHECKPOINTS.glob("*.pt"))] if CHECKPOINTS.is_dir() else []
    for path in candidates:
        if path.is_file() and sha256(path) == CHECKPOINT_SHA256:
            return path
    return None


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def learned(seed: int) -> dict[str, np.ndarray]:
    path = find_checkpoint()
    if path is None:
        raise FileNotFoundError(f"no checkpoint with sha256 {CHECKPOINT_SHA256} in {CHECKPOINTS}")
    return options_joint(None, seed, checkpoint=path, map_size=40, num_agents=8, max_episode_steps=48)


T40 = {"map_size": 40, "num_agents": 8}
T80 = {"map_size": 80, "num_agents": 32}
SHAPED = {"reward_mode": "individual", "progress_reward": 0.1, "subgoal_reward_once": False}

CASES: dict[str, Callable[[], dict[str, np.ndarray]]] = {
    "primitive_40_greedy": lambda: primitive_joint("greedy", 3, **T40),
    "primitive_40_pibt_meta": lambda: primitive_joint("pibt", 4, meta=shortest_route, **T40),
    "primitive_40_shaped": lambda: primitive_joint("greedy", 5, max_episode_steps=120, **SHAPED, **T40),
    "primitive_80_pibt": lambda: primitive_joint("pibt", 6, max_episode_steps=200, **T80),
    "primitive_80_greedy_literal": lambda: primitive_joint(
        "greedy", 7, max_episode_steps=120, goal_approach=False, leave_part_farther=True, **T80
    ),
    "parallel_40_random": lambda: primitive_parallel(8, 60, **T40),
    "vector1_40_greedy": lambda: primitive_vector("greedy", 1, 9, 150, max_episode_steps=60, **T40),
    "vector3_40_greedy": lambda: primitive_vector("greedy", 3, 10, 150, max_episode_steps=60, **T40),
    "vector3_40_pibt_shaped": lambda: primitive_vector(
        "pibt", 3, 11, 100, max_episode_steps=50, **SHAPED, **T40
    ),
    "vector2_80_pibt": lambda: primitive_vector("pibt", 2, 12, 80, max_episode_steps=60, **T80),
    "options_40_greedy": lambda: options_joint(None, 13, **T40),
    "options_40_random_shaped": lambda: options_joint(
        None, 14, meta="random", region_progress_reward=0.5, max_episode_steps=150, **T40
    ),
    "options_80_pibt": lambda: options_joint("pibt", 15, max_episode_steps=200, **T80),
    "options_dense_random_pibt": lambda: options_joint(
        "pibt", 16, instance=family_instance("random", (20, 20), 64, seed=16), max_episode_steps=128
    ),
    "options_vector1_40_greedy": lambda: options_vector(None, 1, 17, 40, max_episode_steps=60, **T40),
    "options_vector3_40_greedy": lambda: options_vector(None, 3, 18, 40, max_episode_steps=60, **T40),
    "options_vector2_80_pibt": lambda: options_vector(
        "pibt", 2, 19, 90, max_episode_steps=40, region_progress_reward=0.5, **T80
    ),
    "learned_40": lambda: learned(20),
}


def main(names: list[str]) -> None:
    for name in names or list(CASES):
        arrays = CASES[name]()
        path = HERE / f"{name}.npz"
        np.savez_compressed(path, **arrays)
        steps = len(arrays["obs_crc"])
        print(f"{path.name}: {steps} steps, {path.stat().st_size / 1024:.1f} KiB")


if __name__ == "__main__":
    main(sys.argv[1:])
