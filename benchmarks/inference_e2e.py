"""Per-primitive-step time of a HELSA checkpoint on the evaluation path, end to end, before and after.

Run from the repository root with the project's venv, on a checkpoint trained with ``meta_controller=goal``
(e.g. ``python -m helsa_torchrl.train +experiment=quickstart``'s)::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/inference_e2e.py --checkpoint PATH \
        --json benchmarks/results/inference_e2e.json

What runs: `helsa_torchrl.evaluate.checkpoint_policy` (the checkpoint's `CheckpointPolicyFactory`, which
loads its `HELSAPolicy`) driven by `mapf_regions_env.evaluate.run_case` on Table I case 0 of each scale
(seed ``--seed``), with the env options `helsa_torchrl.evaluate.option_groups` gives, exactly as
``python -m helsa_torchrl.evaluate`` runs a case (``retain_freed_memory``, ``set_torch_threads(1)``:
2 torch threads on 2 cores, sampled moves with torch seeded per case, no shield). Two policies:

* **flat**: ``--checkpoint`` as trained (``meta_controller=goal``: the whole map is one region, meta = goal);
* **hier**: the same checkpoint's networks, ``meta_controller=learned`` (10x10 regions; the upper level's Q
  network picks the subgoals of the deciding agents every options step; written to a temporary
  checkpoint first, so it loads through the same factory).

The episode is cut at ``--warmup + --steps`` primitive steps (``max_episode_steps`` in the env options);
the timed quantity is the wall time between consecutive calls of the policy's ``low_level`` (which the
options env calls once per primitive step), so one gap holds the lower actor, the env step, the options
bookkeeping, the options observation and the upper decision where one happens. Mean / median / p90 over
the steps after ``--warmup``; ``cpu_mean_ms`` is the process's CPU time per step (all its threads),
which other load on a shared machine disturbs much less than the wall time (with
``OMP_NUM_THREADS=1`` in the environment, the worker runs one torch thread and this is the work done).

**Before/after in the same run**: ``--baseline REV`` (default: the commit before the inference work)
is exported with ``git archive`` into a temporary folder and runs the same measurement from there, in
its own process, interleaved with the working tree's per (scale, policy, repeat). Each process also
hashes the agents' positions after every step: ``same_trajectory`` says whether the two codes moved
the agents identically (the speed-ups must not change the moves). Per row, of ``--repeats`` runs the
fastest mean is reported (the least disturbed on a shared machine); all repeats stay in the JSON.

Output: a markdown table and ``--json`` with ``date``, ``machine`` (CPU, load averages, versions, git
commit and dirty files), ``settings`` and ``rows``.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DEFAULT_JSON = os.path.join("benchmarks", "results", "inference_e2e.json")
BASELINE = "8e40e52"  # the branch point before the inference speed-ups
TARGET_MS = 25.0  # per primitive step at 400x400 / 800 agents, end to end


class _Stamped:
    """A policy whose ``low_level`` records a timestamp and a hash of the agents' moves per call."""

    def __init__(self, policy, stamps: list, digest):
        self.meta = policy.meta
        self._low = policy.low_level
        self.stamps = stamps
        self.digest = digest

    def low_level(self, obs):
        self.stamps.append((time.perf_counter(), time.process_time()))
        self.digest.update(obs["position"].tobytes())
        return self._low(obs)


def measure(args) -> dict:
    """One (scale, policy) run in this process; returns its row."""
    import numpy as np

    from helsa_torchrl.decision import DecisionRule
    from helsa_torchrl.evaluate import checkpoint_policy, option_groups
    from helsa_torchrl.malloc import retain_freed_memory
    from helsa_torchrl.models import set_torch_threads
    from mapf_regions_env import evaluate as harness

    retain_freed_memory()
    threads = set_torch_threads(1)
    cfg, factory = checkpoint_policy(args.checkpoint, rule=DecisionRule(greedy=False))
    case = harness.table_i_cases([args.scale], 1, args.seed)[0]
    options = dict(option_groups(cfg, [case])[0][1])
    options["max_episode_steps"] = args.warmup + args.steps + 1
    stamps: list[float] = []
    digest = hashlib.sha256()

    def timed_factory(seed: int = 0):
        return _Stamped(factory(seed=seed), stamps, digest)

    start = time.perf_counter()
    row = harness.run_case(case, timed_factory, options)
    wall = time.perf_counter() - start
    gaps, cpu = (np.diff(np.asarray(stamps), axis=0)[args.warmup :] * 1e3).T.reshape(2, -1)
    return {
        "scale": args.scale,
        "num_agents": case.num_agents,
        "policy": args.policy,
        "code": args.code,
        "threads": threads,
        "steps_timed": int(gaps.size),
        "mean_ms": float(gaps.mean()) if gaps.size else None,
        "median_ms": float(np.median(gaps)) if gaps.size else None,
        "p90_ms": float(np.percentile(gaps, 90)) if gaps.size else None,
        "cpu_mean_ms": float(cpu.mean()) if cpu.size else None,
        "case_wall_s": wall,
        "on_goal": row["success"],
        "trajectory_sha256": digest.hexdigest(),
    }


def hierarchical_checkpoint(checkpoint: str, folder: str) -> str:
    """`checkpoint`'s networks under ``meta_controller=learned``, saved into `folder`."""
    sys.path.insert(0, os.path.join(ROOT, "src"))
    from helsa_torchrl.checkpoints import checkpoint_info, load_checkpoint, save_checkpoint
    from helsa_torchrl.config import config_from_dict
    from helsa_torchrl.models import build_models

    stored = dict(checkpoint_info(checkpoint)["config"], meta_controller="learned")
    models = build_models(config_from_dict(stored))
    # the policy's networks only: a policy file (the shipped one) holds no critic
    modules = {"actor": models.actor, "qnet": models.qnet}
    load_checkpoint(checkpoint, modules, {}, restore_rng=False)
    path = os.path.join(folder, "hierarchical.pt")
    # the stored keys only, so that the baseline revision's config schema reads the file too
    save_checkpoint(path, modules=modules, optimizers={}, counters={}, config=stored)
    return path


def export(rev: str, folder: str) -> str:
    """`rev`'s ``src`` and ``conf`` trees (git archive) in `folder`; returns the one for PYTHONPATH."""
    archive = subprocess.run(
        ["git", "-C", ROOT, "archive", rev, "src", "conf"], capture_output=True, check=True
    )
    subprocess.run(["tar", "-x", "-C", folder], input=archive.stdout, check=True)
    return os.path.join(folder, "src")


def git(*cmd: str) -> str | None:
    proc = subprocess.run(["git", "-C", ROOT, *cmd], capture_output=True, text=True)
    return proc.stdout.strip() if proc.returncode == 0 else None


def machine_facts() -> dict:
    import torch

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    status = git("status", "--porcelain")
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "commit": git("rev-parse", "HEAD"),
        "dirty": status.splitlines() if status else [],
    }


def run_worker(src: str, code: str, scale: int, policy: str, checkpoint: str, args) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tmp:
        out = tmp.name
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--json", out, "--code", code]
    cmd += ["--scale", str(scale), "--policy", policy, "--checkpoint", checkpoint]
    cmd += ["--steps", str(args.steps), "--warmup", str(args.warmup), "--seed", str(args.seed)]
    env = {**os.environ, "PYTHONPATH": src}
    load = os.getloadavg()
    subprocess.run(cmd, check=True, cwd=ROOT, env=env)
    with open(out) as f:
        row = json.load(f)
    os.unlink(out)
    row["loadavg_before"], row["loadavg_after"] = load, os.getloadavg()
    return row


def fmt(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def markdown(rows: list[dict]) -> str:
    lines = [
        "| scale | agents | policy | before mean / median / p90 ms | after mean / median / p90 ms "
        "| speed-up (mean) | CPU ms per step before / after | same moves |",
        "|---|---:|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        b, a = r["before"], r["after"]
        ratio = b["mean_ms"] / a["mean_ms"] if b["mean_ms"] and a["mean_ms"] else None
        lines.append(
            f"| {r['scale']}x{r['scale']} | {r['num_agents']} | {r['policy']} "
            f"| {fmt(b['mean_ms'])} / {fmt(b['median_ms'])} / {fmt(b['p90_ms'])} "
            f"| {fmt(a['mean_ms'])} / {fmt(a['median_ms'])} / {fmt(a['p90_ms'])} "
            f"| {fmt(ratio, 2)}x | {fmt(b.get('cpu_mean_ms'))} / {fmt(a['cpu_mean_ms'])} "
            f"| {'yes' if r['same_trajectory'] else 'NO'} |"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--checkpoint", required=True, help="a flat (meta_controller=goal) checkpoint, e.g. the quickstart's"
    )
    p.add_argument("--scales", default="40,160,400", help="comma-separated Table I map sides")
    p.add_argument("--policies", default="flat,hier", help="subset of flat,hier")
    p.add_argument("--steps", type=int, default=100, help="timed primitive steps")
    p.add_argument("--warmup", type=int, default=10, help="untimed primitive steps first")
    p.add_argument("--repeats", type=int, default=1, help="runs per (scale, policy, code); the fastest kept")
    p.add_argument("--seed", type=int, default=1_000_000, help="the case's seed (evaluate's eval_seed)")
    p.add_argument("--baseline", default=BASELINE, help="git revision measured as 'before' ('' skips it)")
    p.add_argument("--json", default=DEFAULT_JSON, help=f"output file (default {DEFAULT_JSON})")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--scale", type=int, help=argparse.SUPPRESS)
    p.add_argument("--policy", help=argparse.SUPPRESS)
    p.add_argument("--code", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.scales = [int(s) for s in args.scales.split(",") if s]
    args.policies = [s for s in args.policies.split(",") if s]
    bad = [s for s in args.policies if s not in ("flat", "hier")]
    if bad:
        p.error(f"--policies: unknown {bad}; choose from flat,hier")
    if not args.worker and not os.path.exists(args.checkpoint):
        p.error(f"--checkpoint {args.checkpoint!r} does not exist")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        with open(args.json, "w") as f:
            json.dump(measure(args), f)
        return 0
    started = datetime.datetime.now(datetime.timezone.utc)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        checkpoints = {"flat": os.path.abspath(args.checkpoint)}
        if "hier" in args.policies:
            checkpoints["hier"] = hierarchical_checkpoint(checkpoints["flat"], tmp)
        codes = {"after": os.path.join(ROOT, "src")}
        if args.baseline:
            os.makedirs(os.path.join(tmp, "baseline"))
            codes = {"before": export(args.baseline, os.path.join(tmp, "baseline")), **codes}
        rows = []
        for scale in args.scales:
            for policy in args.policies:
                runs: dict[str, list[dict]] = {code: [] for code in codes}
                for _ in range(args.repeats):
                    for code, src in codes.items():  # interleaved, so load drift hits both alike
                        run = run_worker(src, code, scale, policy, checkpoints[policy], args)
                        runs[code].append(run)
                        print(
                            f"{scale}/{policy}/{code}: {fmt(run['mean_ms'])} ms per step (mean), "
                            f"load {run['loadavg_after'][0]:.1f}",
                            file=sys.stderr,
                            flush=True,
                        )
                best = {code: min(rs, key=lambda r: r["mean_ms"] or 0.0) for code, rs in runs.items()}
                after = best["after"]
                before = best.get("before", {"mean_ms": None, "median_ms": None, "p90_ms": None})
                digests = {r["trajectory_sha256"] for rs in runs.values() for r in rs}
                rows.append(
                    {
                        "scale": scale,
                        "num_agents": after["num_agents"],
                        "policy": policy,
                        "before": before,
                        "after": after,
                        "speedup_mean": before["mean_ms"] / after["mean_ms"] if before["mean_ms"] else None,
                        "same_trajectory": len(digests) == 1,
                        "repeats": runs,
                    }
                )
    payload = {
        "date": started.isoformat(timespec="seconds"),
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {**machine_facts(), "loadavg_before": load_before, "loadavg_after": os.getloadavg()},
        "settings": {
            "checkpoint": args.checkpoint,
            "scales": args.scales,
            "policies": args.policies,
            "steps": args.steps,
            "warmup": args.warmup,
            "repeats": args.repeats,
            "seed": args.seed,
            "baseline": args.baseline,
            "baseline_commit": git("rev-parse", args.baseline) if args.baseline else None,
            "target_ms_per_step_at_400": TARGET_MS,
        },
        "rows": rows,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(payload, f, indent=1)
    print(markdown(rows))
    print(f"\nload average before {load_before}, after {os.getloadavg()}; wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
