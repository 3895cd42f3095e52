"""Decision time of the HELSA policy per step at the paper's Table I scales, on the CPU.

Run from the repository root with the project's venv::

    .venv/bin/python benchmarks/policy_decision_time.py --json benchmarks/results/policy_decision_time.json

What is measured, at every Table I scale (map side / agents: 40/8, 80/32, 160/128, 240/288, 320/512,
400/800; density 0.2, FoV 11, 10x10 regions), with the network sizes of ``conf/model/default.yaml``
(read through ``helsa_torchrl.config.load_config([])``), randomly initialised (the cost does not depend
on the weights: every real edge is computed whatever the hard gate decides), ``eval()``,
``torch.no_grad()``, ``torch.set_num_threads(--threads)`` (default 2):

* **lower**: the lower-level actor of ``helsa_torchrl.modules.lower_actor`` (residual encoder ->
  K-nearest neighbour search -> two-stage attention -> masked logits -> ``MaskedCategorical``,
  deterministic action) on the real observations of ``mapf_regions_env.PrimitiveJointEnv(map_size=side)``,
  the numpy arrays wrapped as the TorchRL keys ``("agents", "observation", "agents" | "obstacles" |
  "heuristic")``, ``("agents", "action_mask")`` (bool) and ``("agents", "position")``
  (``env.positions()``). The env is stepped with the actions the actor picks (closed loop). The
  timed span includes building the TensorDict from the numpy arrays. Each component is timed again
  separately on the same input (``encoder``, ``neighbors``, ``comm``, ``head``).
* **upper**: the upper-level dueling Q network + ``QValueModule`` over the valid subgoals
  (``helsa_torchrl.modules.upper_qvalue_actor``) on the observations of
  ``mapf_regions_env.OptionsJointEnv(map_size=side)`` (built-in greedy low level), for all M agents
  (``upper``) and for only the agents whose ``needs_subgoal`` is set (``upper_deciding``, what a
  deployment has to evaluate). The options env is stepped with the chosen subgoals.
* **env**: ``PrimitiveJointEnv.step`` with the actor's actions (``env_step``) and
  ``OptionsJointEnv.step`` (``options_step``, which runs the greedy low level until an option ends;
  ``primitive_steps_per_option_step`` says how many primitive steps that was).
* **e2e** (on unless ``--no-e2e``): the whole hierarchy as deployed, ``OptionsJointEnv`` with the
  lower actor as its ``low_level`` (sampled moves: a random-weight argmax policy mostly stands still,
  so no option would end) and the upper Q choosing the subgoals of the deciding agents: the wall time
  between consecutive primitive steps (``on_primitive_step`` timestamps), env included.

Median and p90 over ``--steps`` (30) steps after ``--warmup`` (5). The episode estimate at each scale
is ``max_episode_steps x (lower + upper_deciding x f + env_step)`` (medians) with f the fraction of
primitive steps on which some agent needs a subgoal (measured on the options env; the upper level runs
at most once per primitive step); ``e2e_episode_s`` is ``max_episode_steps x`` the e2e mean. The
issue's target: decision time (lower + upper) < 50 ms per step at 400x400 / 800 agents, so a
2560-step episode stays under ~2 minutes.

Ablations (``--variants``), Table III's lower levels: ``helsa`` = COMA+Comm+Attention, ``coma_comm`` =
COMA+Comm (the neighbours' mean message, no attention), ``coma`` = COMA (no communication, the head on
the encoder's features), all built by the project's ``lower_actor_module`` through its ``comm``
switch (``"attention"`` / ``"mean"`` / ``"none"``; ``"variants_source": "modules"`` in the JSON).
``--size-sweep`` replays the largest scale's recorded observations through lower actors of other
sizes (channels x blocks x hidden x K) to show what fits the budget.

Allocator (``--allocator``): ``default`` (glibc as is), ``retain``
(``helsa_torchrl.modules.retain_freed_memory()`` first) or ``both`` (default): each setting runs in
its own subprocess (the setting is process-wide), and both land in the JSON. ``--repeats`` (2) runs
each setting that many times, interleaved; per scale the repeat with the lowest median decision time
is reported (the least disturbed by other processes on a shared machine), and every repeat is kept
in the JSON under ``repeats``.

Output: a markdown table on stdout and ``--json`` (default
``benchmarks/results/policy_decision_time.json``) with ``date``, ``machine`` (CPU, cores, load
average before/after, versions, git commit and dirty files), ``settings`` and ``results`` (one entry
per allocator setting: the env and model config used, per-scale ``rows`` with every timing's median /
p90 / mean / min, the size sweep, and all ``repeats``).
Absolute numbers drift on shared machines (other processes, frequency scaling); the load averages
are recorded so a noisy run can be recognised.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DEFAULT_JSON = os.path.join("benchmarks", "results", "policy_decision_time.json")
SCALES = (40, 80, 160, 240, 320, 400)
VARIANTS = ("helsa", "coma_comm", "coma")
TARGET_MS = 50.0
# (channels, blocks, hidden, K) of the lower actor for --size-sweep
SWEEP = (
    (8, 1, 64, 8),
    (8, 2, 128, 8),
    (16, 1, 128, 8),
    (16, 2, 64, 8),
    (16, 2, 128, 4),
    (16, 2, 128, 8),
    (24, 2, 128, 8),
    (32, 1, 128, 8),
    (32, 2, 128, 8),
)


# ----------------------------------------------------------------------------------------- stats
def summarise(samples: list[float]) -> dict:
    """Median / p90 / mean / min in milliseconds of samples given in seconds."""
    ms = sorted(1e3 * s for s in samples)
    if not ms:
        return {"median_ms": None, "p90_ms": None, "mean_ms": None, "min_ms": None, "n": 0}
    k = 0.9 * (len(ms) - 1)  # linear interpolation, like numpy's default percentile
    lo, hi = int(k), min(int(k) + 1, len(ms) - 1)
    p90 = ms[lo] + (ms[hi] - ms[lo]) * (k - lo)
    return {
        "median_ms": statistics.median(ms),
        "p90_ms": p90,
        "mean_ms": statistics.fmean(ms),
        "min_ms": ms[0],
        "n": len(ms),
    }


# -------------------------------------------------------------------------------- model building
def model_sizes(overrides: list[str]) -> tuple[dict, dict]:
    """The env and model fields of the composed default config (plus any Hydra overrides)."""
    from omegaconf import OmegaConf

    from helsa_torchrl.config import load_config, validate

    cfg = load_config(overrides)
    validate(cfg)
    return OmegaConf.to_container(cfg.env, resolve=True), OmegaConf.to_container(cfg.model, resolve=True)


COMM_OF = {"helsa": "attention", "coma_comm": "mean", "coma": "none"}


def build_lower_actor(variant: str, env: dict, model: dict, *, sizes: tuple | None = None):
    """The lower-level ProbabilisticActor of `variant` (see the module docstring)."""
    from helsa_torchrl.modules import lower_actor

    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}")
    fov = env["fov"]
    channels, blocks, hidden, k = sizes or (
        model["encoder_channels"],
        model["encoder_blocks"],
        model["encoder_hidden"],
        model["max_neighbors"],
    )
    return lower_actor(
        fov=fov,
        channels=channels,
        blocks=blocks,
        hidden=hidden,
        max_neighbors=k,
        radius=fov // 2 if model["comm_radius"] is None else model["comm_radius"],
        tau=model["gumbel_tau"],
        comm=COMM_OF[variant],
        merge=model["comm_merge"],
    )


def build_upper_actor(env: dict, model: dict, num_agents: int):
    """Dueling Q + QValueModule over the valid subgoals, with a composite action spec for M agents."""
    import torch
    from torchrl.data import Categorical, Composite

    from helsa_torchrl.modules import GROUP, upper_qnet_module, upper_qvalue_actor

    qnet = upper_qnet_module(
        view=env["region_view"],
        n_actions=5,
        hidden=model["upper_encoder_hidden"],
        channels=model["upper_encoder_channels"],
        blocks=model["upper_encoder_blocks"],
        stream_hidden=model["dueling_hidden"],
    )
    spec = Composite(
        {
            GROUP: Composite(
                {"action": Categorical(5, shape=(num_agents,), dtype=torch.int64)}, shape=(num_agents,)
            )
        }
    )
    return upper_qvalue_actor(spec, qnet=qnet)


# --------------------------------------------------------------------------- numpy -> tensordict
def primitive_td(obs: dict, position):
    """The TorchRL layout of one primitive step (root batch [], group "agents" batch [M])."""
    import torch
    from tensordict import TensorDict

    m = obs["action_mask"].shape[0]
    observation = TensorDict(
        {
            "agents": torch.from_numpy(obs["agents"]),
            "obstacles": torch.from_numpy(obs["obstacles"]),
            "heuristic": torch.from_numpy(obs["heuristic"]),
        },
        batch_size=[m],
    )
    group = TensorDict(
        {
            "observation": observation,
            "action_mask": torch.from_numpy(obs["action_mask"]).bool(),
            "position": torch.from_numpy(position),
        },
        batch_size=[m],
    )
    return TensorDict({"agents": group}, batch_size=[])


def options_td(obs: dict, rows=None):
    """The TorchRL layout of one options step, optionally only the agents `rows` (a numpy index)."""
    import torch
    from tensordict import TensorDict

    def take(key):
        x = obs[key] if rows is None else obs[key][rows]
        return torch.from_numpy(x)

    m = obs["action_mask"].shape[0] if rows is None else len(rows)
    observation = TensorDict(
        {k: take(k) for k in ("agents", "targets", "heuristic", "off_map", "came_from")}, batch_size=[m]
    )
    group = TensorDict(
        {"observation": observation, "action_mask": take("action_mask").bool()}, batch_size=[m]
    )
    return TensorDict({"agents": group}, batch_size=[])


# ------------------------------------------------------------------------------------- measuring
def timed(fn, *args, **kwargs):
    """(seconds, fn(*args, **kwargs))."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return time.perf_counter() - t0, out


def lower_decide(actor, obs: dict, position):
    """One lower-level decision from the numpy observations: TensorDict building + the actor."""
    return actor(primitive_td(obs, position))


def upper_decide(actor, obs: dict, rows=None):
    """One upper-level decision (all agents, or the agents `rows`) from the numpy observations."""
    return actor(options_td(obs, rows))


def lower_components(actor, td) -> dict[str, float]:
    """Time encoder / neighbour search / communication / head separately on `td` (helsa layout)."""
    from helsa_torchrl.modules import GROUP, NeighborComm, neighbors_within

    seq = actor.module[0]  # ProbabilisticActor -> its TensorDictSequential
    encoder, *rest = seq.module
    out = {}
    dt, _ = timed(encoder, td)
    out["encoder"] = dt
    head = rest[-1]
    if len(rest) == 2:
        comm_td = rest[0]
        comm = comm_td.module
        emb = td.get((GROUP, "embedding"))
        pos = td.get((GROUP, "position"))
        if isinstance(comm, NeighborComm):
            dt, nbrs = timed(neighbors_within, pos, comm.radius, comm.comm.max_neighbors, None)
            out["neighbors"] = dt
            dt, _ = timed(comm.comm, emb, nbrs, None)
            out["comm"] = dt
            out["edges"] = int((nbrs >= 0).sum())
        else:  # the proxy: search + mean in one module
            dt, _ = timed(comm, emb, pos)
            out["comm"] = dt
        comm_td(td)
    dt, _ = timed(head, td)
    out["head"] = dt
    return out


def measure_scale(side: int, env_cfg: dict, model: dict, args, record: bool) -> dict:
    import numpy as np
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    import mapf_regions_env
    from helsa_torchrl.modules import GROUP

    env_kwargs = {
        k: env_cfg[k]
        for k in (
            "obstacle_density",
            "fov",
            "region_size",
            "reward_mode",
            "step_penalty",
            "subgoal_reward",
            "collision_penalty",
            "subgoal_reward_once",
            "goal_approach",
            "heuristic_margin",
            "heuristic_cache_mb",
        )
    }
    n_total = args.warmup + args.steps
    row: dict = {"map_size": side}

    # ---------------------------------------------------------------- lower level, primitive env
    env = mapf_regions_env.PrimitiveJointEnv(map_size=side, **env_kwargs)
    m = env.core.num_agents
    row.update(num_agents=m, max_episode_steps=env.core.config.max_episode_steps)
    dt, (obs, _) = timed(env.reset, seed=args.seed)
    row["primitive_reset_s"] = dt
    actors = {v: build_lower_actor(v, env_cfg, model).eval() for v in args.variants}
    samples: dict[str, list[float]] = {}
    recorded = []
    edges = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(n_total):
            pos = env.positions()
            if record:
                recorded.append(({k: v.copy() for k, v in obs.items()}, pos.copy()))
            action = None
            for variant, actor in actors.items():
                dt, td = timed(lower_decide, actor, obs, pos)
                if i >= args.warmup:
                    samples.setdefault(f"lower[{variant}]", []).append(dt)
                if variant == args.variants[0]:
                    action = td.get((GROUP, "action"))
                if variant == "helsa" and i >= args.warmup:
                    parts = lower_components(actor, primitive_td(obs, pos))
                    edges.append(parts.pop("edges", 0))
                    for name, value in parts.items():
                        samples.setdefault(f"lower_part[{name}]", []).append(value)
            dt, (obs, _, term, trunc, _) = timed(env.step, action.numpy())
            if i >= args.warmup:
                samples.setdefault("env_step", []).append(dt)
            if term or trunc:
                obs, _ = env.reset(seed=args.seed + 1)
    row["edges_per_step_mean"] = statistics.fmean(edges) if edges else None

    # ------------------------------------------------------------------ upper level, options env
    oenv = mapf_regions_env.OptionsJointEnv(map_size=side, region_view=env_cfg["region_view"], **env_kwargs)
    dt, (oobs, info) = timed(oenv.reset, seed=args.seed)
    row["options_reset_s"] = dt
    upper = build_upper_actor(env_cfg, model, m).eval()
    deciding_counts, prim_steps = [], []
    with torch.no_grad():
        for i in range(n_total):
            deciding = np.flatnonzero(info["needs_subgoal"])
            dt, td = timed(upper_decide, upper, oobs)
            action = td.get((GROUP, "action")).numpy()
            if i >= args.warmup:
                samples.setdefault("upper", []).append(dt)
                if deciding.size:
                    dt, _ = timed(upper_decide, upper, oobs, deciding)
                    samples.setdefault("upper_deciding", []).append(dt)
                deciding_counts.append(int(deciding.size))
            t_before = oenv.core.sim.t
            dt, (oobs, _, term, trunc, info) = timed(oenv.step, action)
            if i >= args.warmup:
                samples.setdefault("options_step", []).append(dt)
                prim_steps.append(oenv.core.sim.t - t_before)
            if term or trunc:
                oobs, info = oenv.reset(seed=args.seed + 1)
    row["deciding_agents_mean"] = statistics.fmean(deciding_counts) if deciding_counts else 0.0
    row["primitive_steps_per_option_step"] = statistics.fmean(prim_steps) if prim_steps else None
    # every options step ends on a primitive step where some agent needs a subgoal: the upper level
    # runs on 1 / (primitive steps per options step) of the primitive steps
    row["upper_calls_per_primitive_step"] = (
        1.0 / row["primitive_steps_per_option_step"] if prim_steps else 1.0
    )

    # -------------------------------------------------------------- the whole hierarchy, deployed
    if args.e2e:
        lower = actors[args.variants[0]]

        def low_level(o: dict) -> np.ndarray:
            td = primitive_td(o, o["position"])
            return lower(td).get((GROUP, "action")).numpy()

        eenv = mapf_regions_env.OptionsJointEnv(
            map_size=side, region_view=env_cfg["region_view"], low_level=low_level, **env_kwargs
        )
        eobs, info = eenv.reset(seed=args.seed)
        stamps: list[float] = []

        class Enough(Exception):
            pass

        def on_primitive_step(core) -> None:  # one timestamp per primitive step
            stamps.append(time.perf_counter())
            if len(stamps) > n_total:
                raise Enough

        eenv.options.on_primitive_step = on_primitive_step
        upper_calls = 0
        # sampled moves (a random-weight argmax policy mostly stands still, so no option would end)
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            try:
                while True:
                    deciding = np.flatnonzero(info["needs_subgoal"])
                    action = np.zeros(m, dtype=np.int64)
                    if deciding.size:  # what a deployment evaluates: the deciding agents only
                        action[deciding] = upper(options_td(eobs, deciding)).get((GROUP, "action")).numpy()
                        upper_calls += 1
                    eobs, _, term, trunc, info = eenv.step(action)
                    if term or trunc:
                        break
            except Enough:
                pass
        gaps = [b - a for a, b in zip(stamps[args.warmup :], stamps[args.warmup + 1 :])]
        row["e2e"] = summarise(gaps)
        row["e2e_ms_per_primitive_step"] = row["e2e"]["mean_ms"]
        row["e2e_upper_calls"] = upper_calls
        row["e2e_episode_s"] = row["max_episode_steps"] * row["e2e"]["mean_ms"] / 1e3 if gaps else None

    row["timings"] = {name: summarise(values) for name, values in samples.items()}
    t = row["timings"]
    main = f"lower[{args.variants[0]}]"
    up = t["upper_deciding"]["median_ms"] if "upper_deciding" in t else t["upper"]["median_ms"]
    f = row["upper_calls_per_primitive_step"]
    row["decision_ms_median"] = t[main]["median_ms"] + t["upper"]["median_ms"]
    row["decision_ms_p90"] = t[main]["p90_ms"] + t["upper"]["p90_ms"]
    per_step_ms = t[main]["median_ms"] + f * up + t["env_step"]["median_ms"]
    row["episode_estimate_s"] = row["max_episode_steps"] * per_step_ms / 1e3
    row["episode_estimate_worst_s"] = (
        row["max_episode_steps"] * (t[main]["p90_ms"] + t["upper"]["p90_ms"] + t["env_step"]["p90_ms"]) / 1e3
    )
    if record:
        row["_recorded"] = recorded
    return row


def size_sweep(recorded: list, env_cfg: dict, model: dict, args) -> list[dict]:
    """Lower actors of other sizes on the recorded observations of the largest scale."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    out = []
    for sizes in SWEEP:
        actor = build_lower_actor("helsa", env_cfg, model, sizes=sizes).eval()
        times = []
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for i, (obs, pos) in enumerate(recorded):
                dt, _ = timed(lower_decide, actor, obs, pos)
                if i >= args.warmup:
                    times.append(dt)
        c, b, h, k = sizes
        enc_mmac = encoder_mmac(env_cfg["fov"], c, b, h)
        out.append(
            {
                "channels": c,
                "blocks": b,
                "hidden": h,
                "max_neighbors": k,
                "encoder_mmac": enc_mmac,
                **summarise(times),
            }
        )
    return out


def encoder_mmac(fov: int, channels: int, blocks: int, hidden: int, in_channels: int = 6) -> float:
    """Multiply-accumulates per agent of the residual encoder (convs + fc), in millions."""
    cells = fov * fov
    macs = cells * 9 * in_channels * channels  # stem
    macs += blocks * 2 * cells * 9 * channels * channels
    macs += cells * channels * 8  # 1x1 squeeze
    macs += 8 * cells * hidden  # fc
    return macs / 1e6


# -------------------------------------------------------------------------------- machine facts
def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def git_state() -> dict:
    def git(*cmd: str) -> str | None:
        proc = subprocess.run(["git", "-C", ROOT, *cmd], capture_output=True, text=True)
        return proc.stdout.strip() if proc.returncode == 0 else None

    status = git("status", "--porcelain")
    return {"commit": git("rev-parse", "HEAD"), "dirty": status.splitlines() if status else []}


def machine_facts() -> dict:
    import numpy
    import tensordict
    import torch
    import torchrl

    return {
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "numpy": numpy.__version__,
        "mkldnn": torch.backends.mkldnn.is_available(),
        "cuda_used": False,
        "git": git_state(),
    }


# ------------------------------------------------------------------------------------------ output
def fmt(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def markdown(results: list[dict], variants: tuple[str, ...]) -> str:
    lines = []
    for res in results:
        rows = res["rows"]
        lines.append(
            f"\nallocator: {res['allocator']}, threads: {res['threads']}, "
            f"variants from: {res.get('variants_source', '?')}\n"
        )
        lines.append(
            "| scale | agents | lower median / p90 ms | upper (all M) median / p90 ms | upper (deciding) ms "
            "| decision median / p90 ms | env step ms | options step ms | e2e median / mean ms "
            "| episode est. s | episode (e2e mean) s |"
        )
        lines.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        main = f"lower[{variants[0]}]"
        for r in rows:
            t = r["timings"]
            ud = t.get("upper_deciding", {}).get("median_ms")
            lines.append(
                f"| {r['map_size']}x{r['map_size']} | {r['num_agents']} "
                f"| {fmt(t[main]['median_ms'])} / {fmt(t[main]['p90_ms'])} "
                f"| {fmt(t['upper']['median_ms'])} / {fmt(t['upper']['p90_ms'])} | {fmt(ud)} "
                f"| {fmt(r['decision_ms_median'])} / {fmt(r['decision_ms_p90'])} "
                f"| {fmt(t['env_step']['median_ms'], 2)} | {fmt(t['options_step']['median_ms'])} "
                f"| {fmt(r.get('e2e', {}).get('median_ms'))} / {fmt(r.get('e2e_ms_per_primitive_step'))} "
                f"| {fmt(r['episode_estimate_s'])} | {fmt(r.get('e2e_episode_s'))} |"
            )
        lines.append("\nlower-actor components (median ms) and ablation variants (median / p90 ms):\n")
        parts = ("encoder", "neighbors", "comm", "head")
        head = " | ".join(parts)
        var = " | ".join(variants)
        lines.append(f"| scale | {head} | edges | {var} |")
        lines.append("|---|" + "---:|" * (len(parts) + 1 + len(variants)))
        for r in rows:
            t = r["timings"]
            p = " | ".join(fmt(t.get(f"lower_part[{n}]", {}).get("median_ms"), 2) for n in parts)
            v = " | ".join(
                f"{fmt(t[f'lower[{n}]']['median_ms'])} / {fmt(t[f'lower[{n}]']['p90_ms'])}" for n in variants
            )
            lines.append(f"| {r['map_size']} | {p} | {fmt(r['edges_per_step_mean'], 0)} | {v} |")
        if res.get("size_sweep"):
            side = rows[-1]["map_size"]
            lines.append(f"\nlower actor by size at {side}x{side} / {rows[-1]['num_agents']} agents:\n")
            lines.append("| channels | blocks | hidden | K | encoder MMAC/agent | median ms | p90 ms |")
            lines.append("|---:|---:|---:|---:|---:|---:|---:|")
            for s in res["size_sweep"]:
                lines.append(
                    f"| {s['channels']} | {s['blocks']} | {s['hidden']} | {s['max_neighbors']} "
                    f"| {s['encoder_mmac']:.2f} | {fmt(s['median_ms'])} | {fmt(s['p90_ms'])} |"
                )
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------- main
def worker(args) -> dict:
    import torch

    from helsa_torchrl.modules import retain_freed_memory

    retained = retain_freed_memory() if args.allocator == "retain" else False
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    env_cfg, model = model_sizes(args.override)
    rows = []
    recorded = None
    for side in args.scales:
        record = args.size_sweep and side == args.scales[-1]
        t0 = time.perf_counter()
        row = measure_scale(side, env_cfg, model, args, record)
        if record:
            recorded = row.pop("_recorded")
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print(
            f"[{args.allocator}] {side}: decision {row['decision_ms_median']:.1f} ms "
            f"(lower {row['timings'][f'lower[{args.variants[0]}]']['median_ms']:.1f}, "
            f"upper {row['timings']['upper']['median_ms']:.1f}), "
            f"env {row['timings']['env_step']['median_ms']:.2f} ms, "
            f"e2e {fmt(row.get('e2e_ms_per_primitive_step'))} ms/step, {row['wall_s']:.0f} s",
            file=sys.stderr,
            flush=True,
        )
    out = {
        "allocator": args.allocator,
        "retain_freed_memory_applied": retained,
        "threads": args.threads,
        "torch_threads": torch.get_num_threads(),
        "variants_source": "modules",
        "rows": rows,
        "env_config": env_cfg,
        "model_config": model,
    }
    if recorded is not None:
        out["size_sweep"] = size_sweep(recorded, env_cfg, model, args)
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scales", default=",".join(map(str, SCALES)), help="comma-separated Table I map sides")
    p.add_argument("--steps", type=int, default=30, help="timed steps per scale")
    p.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--variants", default=",".join(VARIANTS), help=f"subset of {','.join(VARIANTS)}; the first drives"
    )
    p.add_argument("--allocator", choices=("default", "retain", "both"), default="both")
    p.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="fresh worker processes per allocator setting; per scale the least disturbed one is reported",
    )
    p.add_argument("--no-e2e", dest="e2e", action="store_false", help="skip the end-to-end hierarchy run")
    p.add_argument(
        "--size-sweep",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="lower actors of other sizes at the largest scale (default on)",
    )
    p.add_argument(
        "--override",
        action="append",
        default=[],
        help="Hydra override for the config, e.g. --override model.max_neighbors=4 (repeatable)",
    )
    p.add_argument("--json", default=DEFAULT_JSON, help=f"output file (default {DEFAULT_JSON})")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.scales = [int(s) for s in args.scales.split(",") if s]
    args.variants = tuple(v for v in args.variants.split(",") if v)
    bad = [v for v in args.variants if v not in VARIANTS]
    if bad:
        p.error(f"unknown variants {bad}; choose from {VARIANTS}")
    if args.allocator == "both" and args.worker:
        p.error("--worker needs one allocator")
    return args


def merge_repeats(runs: list[dict]) -> dict:
    """Per scale the repeat with the lowest median decision time (the least disturbed by other load on a
    shared machine); per sweep entry the lowest median. Every repeat stays under `repeats`."""
    best = dict(runs[0])
    best["rows"] = [
        min((run["rows"][i] for run in runs), key=lambda r: r["decision_ms_median"])
        for i in range(len(runs[0]["rows"]))
    ]
    for row in best["rows"]:
        row["repeat"] = next(run["repeat"] for run in runs if row in run["rows"])
    if runs[0].get("size_sweep"):
        best["size_sweep"] = [
            min((run["size_sweep"][i] for run in runs), key=lambda r: r["median_ms"])
            for i in range(len(runs[0]["size_sweep"]))
        ]
    best["repeats"] = [
        {k: run[k] for k in ("repeat", "loadavg_before", "loadavg_after", "rows", "size_sweep") if k in run}
        for run in runs
    ]
    best["selection"] = "per scale the repeat with the lowest decision_ms_median"
    return best


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:  # one allocator setting in this process; the result as JSON to --json
        with open(args.json, "w") as f:
            json.dump(worker(args), f)
        return 0
    load_before = os.getloadavg()
    started = datetime.datetime.now(datetime.timezone.utc)
    settings = ("default", "retain") if args.allocator == "both" else (args.allocator,)
    runs: dict[str, list[dict]] = {setting: [] for setting in settings}
    for repeat in range(args.repeats):  # settings interleaved, so machine drift hits both alike
        for setting in settings:
            with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tmp:
                path = tmp.name
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--allocator", setting]
            cmd += ["--json", path, "--scales", ",".join(map(str, args.scales)), "--steps", str(args.steps)]
            cmd += ["--warmup", str(args.warmup), "--threads", str(args.threads), "--seed", str(args.seed)]
            cmd += ["--variants", ",".join(args.variants)]
            cmd += [] if args.e2e else ["--no-e2e"]
            cmd += ["--size-sweep"] if args.size_sweep else ["--no-size-sweep"]
            for o in args.override:
                cmd += ["--override", o]
            load = os.getloadavg()
            subprocess.run(cmd, check=True, cwd=ROOT)
            with open(path) as f:
                run = json.load(f)
            os.unlink(path)
            run.update(repeat=repeat, loadavg_before=load, loadavg_after=os.getloadavg())
            runs[setting].append(run)
    results = [merge_repeats(runs[setting]) for setting in settings]
    payload = {
        "date": started.isoformat(timespec="seconds"),
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {**machine_facts(), "loadavg_before": load_before, "loadavg_after": os.getloadavg()},
        "settings": {
            "scales": args.scales,
            "steps": args.steps,
            "warmup": args.warmup,
            "threads": args.threads,
            "seed": args.seed,
            "repeats": args.repeats,
            "variants": list(args.variants),
            "overrides": args.override,
            "target_ms_per_step_at_400": TARGET_MS,
        },
        "results": results,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(payload, f, indent=1)
    print(markdown(results, args.variants))
    after = payload["machine"]["loadavg_after"]
    print(f"\nload average before {load_before}, after {after}; wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
