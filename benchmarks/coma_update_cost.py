"""What a COMA update costs per agent-step, against what these CPUs can compute: the ceiling on training
throughput that no restructuring of the loop can lift.

Run from the repository root with the project's venv::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/coma_update_cost.py \
        --json benchmarks/results/coma_update_cost.json

Builds the real training run of ``+experiment=paper`` (``num_workers=0``, ``num_envs`` = ``--num-envs``)
with `helsa_torchrl.train.build_run`, collects one batch with its collector, then on that batch:

* counts the floating-point operations of one COMA update exactly as `helsa_torchrl.train.lower_phase`
  runs it (`COMALoss` forward, the backward pass of actor and critic losses; optimiser steps excluded)
  with the formulas of ``torch.utils.flop_counter`` (`CountFlops`), and of the actor's forward pass
  alone (what collection costs per agent-step);
* times ``--repeats`` such updates (forward, backward, both optimiser steps), giving the achieved
  GFLOP/s of learning;
* times a float32 matrix product (``--gemm`` square, the best case for these cores) for the practical
  peak GFLOP/s of this process's threads.

The ceiling: peak GFLOP/s / (update FLOPs + actor-forward FLOPs per agent-step) = agent-steps per
second collected and learned if every FLOP ran at the matrix-product rate and nothing else cost time.
Output: a markdown table and ``--json`` (``date``, ``machine``, ``git``, settings, figures).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import tempfile
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from machine import git_state, machine_facts


class CountFlops(TorchDispatchMode):
    """FLOPs of every op torch's own counter has a formula for (matmuls, convolutions, their
    backward passes); torch's ``FlopCounterMode`` is not used because its module tracker cannot
    walk TensorDict modules."""

    def __init__(self):
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += formula(*args, **kwargs, out_val=out)
        return out


def gemm_gflops(n: int, repeats: int = 5) -> float:
    """Best-of GFLOP/s of an n x n float32 matrix product (2 n^3 FLOPs)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        tick = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - tick)
    return 2 * n**3 / best / 1e9


def measure(num_envs: int, repeats: int, gemm: int) -> dict:
    from helsa_torchrl.config import load_config
    from helsa_torchrl.train import _grad_step, build_run

    cfg = load_config(
        [
            "+experiment=paper",
            "num_workers=0",
            f"num_envs={num_envs}",
            f"algorithm.lower.frames_per_batch={256 * num_envs}",
            "eval_after_train=false",
            "checkpoint_interval=0",
        ]
    )
    agents = int(cfg.env.num_agents)
    with tempfile.TemporaryDirectory() as tmp:
        run = build_run(cfg, tmp)
        batch = next(run.lower.batches)
        low = cfg.algorithm.lower
        chunk = max(1, int(low.minibatch_size) // max(1, batch.numel() // batch.shape[-1]))
        minibatch = batch[..., :chunk]
        agent_steps = minibatch.numel() * agents
        models = run.models

        def update() -> None:
            loss = run.lower.loss(minibatch)
            total = loss["loss_actor"] + loss["loss_critic"] + loss.get("loss_entropy", 0.0)
            nets = [models.actor, models.critic]
            _grad_step(total, [run.lower.actor_opt, run.lower.critic_opt], nets, low.max_grad_norm)

        # counted with oneDNN off: the encoder's fused inference ops have no FLOP formula (same FLOPs)
        with torch.backends.mkldnn.flags(enabled=False), CountFlops() as counter:
            loss = run.lower.loss(minibatch)
            (loss["loss_actor"] + loss["loss_critic"] + loss.get("loss_entropy", 0.0)).backward()
        update_flops = counter.total
        with torch.backends.mkldnn.flags(enabled=False), torch.no_grad(), CountFlops() as counter:
            models.actor(minibatch.select(*models.actor.in_keys, strict=False).clone(False))
        actor_flops = counter.total
        update()  # warm-up
        times = []
        for _ in range(repeats):
            tick = time.perf_counter()
            update()
            times.append(time.perf_counter() - tick)
        run.lower.collector.shutdown()
    best = min(times)
    peak = gemm_gflops(gemm)
    per_step = (update_flops + actor_flops) / agent_steps
    return {
        "num_envs": num_envs,
        "agents": agents,
        "minibatch_agent_steps": agent_steps,
        "update_mflop_per_agent_step": update_flops / agent_steps / 1e6,
        "actor_forward_mflop_per_agent_step": actor_flops / agent_steps / 1e6,
        "update_s_best": best,
        "update_s_all": times,
        "learned_agent_steps_per_s": agent_steps / best,
        "achieved_gflops": update_flops / best / 1e9,
        "gemm_n": gemm,
        "gemm_gflops": peak,
        "ceiling_agent_steps_per_s": peak * 1e9 / per_step,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=4, help="B of the collected batch")
    parser.add_argument("--repeats", type=int, default=3, help="timed updates (the fastest is kept)")
    parser.add_argument("--gemm", type=int, default=2048, help="side of the matrix product probe")
    parser.add_argument("--json", default="benchmarks/results/coma_update_cost.json")
    args = parser.parse_args()
    for name in ("num_envs", "repeats", "gemm"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    load_before = os.getloadavg()
    row = measure(args.num_envs, args.repeats, args.gemm)
    out = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {**machine_facts(), "load_before": load_before, "load_after": os.getloadavg()},
        "git": git_state(),
        "torch_threads": torch.get_num_threads(),
        "settings": vars(args),
        "row": row,
    }
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as fh:
        json.dump(out, fh, indent=2)
    print("| quantity | value |\n|---|---:|")
    for key, value in row.items():
        if not isinstance(value, list):
            print(f"| {key} | {value:,.2f} |" if isinstance(value, float) else f"| {key} | {value} |")
    print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
