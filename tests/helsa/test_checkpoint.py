"""`helsa_torchrl.checkpoints`: round trips, atomic writes, and refusing files that do not fit."""

from __future__ import annotations

import os
import random
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

pytest.importorskip("torchrl")

from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer  # noqa: E402
from torchrl.data import ReplayBuffer as PlainReplayBuffer  # noqa: E402

from helsa_torchrl.checkpoints import DIR as CHECKPOINTS_DIR  # noqa: E402
from helsa_torchrl.checkpoints import (  # noqa: E402  # noqa: E402
    checkpoint_info,
    export_policy,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
    shipped_checkpoints,
)
from helsa_torchrl.config import config_from_dict, load_config, validate  # noqa: E402
from helsa_torchrl.policies import load_helsa_policy  # noqa: E402


def make_net(hidden: int = 8, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, hidden), nn.ReLU(), nn.Linear(hidden, 2))


def make_opt(net: nn.Module) -> torch.optim.Optimizer:
    return torch.optim.RMSprop(net.parameters(), lr=1e-3, alpha=0.99, momentum=0.9)


def train(net: nn.Module, opt: torch.optim.Optimizer, steps: int = 3, seed: int = 1) -> None:
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(16, 4, generator=gen)
        loss = net(x).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def make_buffer(capacity: int = 64) -> TensorDictPrioritizedReplayBuffer:
    return TensorDictPrioritizedReplayBuffer(
        alpha=0.6, beta=0.4, storage=LazyTensorStorage(capacity), batch_size=8, priority_key="td_error"
    )


def filled_buffer() -> TensorDictPrioritizedReplayBuffer:
    rb = make_buffer()
    gen = torch.Generator().manual_seed(3)
    rb.extend(TensorDict({"obs": torch.randn(40, 3, generator=gen), "td_error": torch.ones(40)}, [40]))
    batch = rb.sample()
    batch["td_error"] = torch.arange(1, 9, dtype=torch.float32) * 2.5  # non-uniform priorities
    rb.update_tensordict_priority(batch)
    return rb


def priorities(rb) -> torch.Tensor:
    idx = torch.arange(len(rb))
    return torch.as_tensor(rb._sampler._sum_tree[idx])


def draws(gen: np.random.Generator) -> tuple:
    return random.random(), np.random.random(), torch.rand(3).tolist(), gen.random()


@pytest.fixture
def trained():
    net = make_net()
    opt = make_opt(net)
    train(net, opt)
    return net, opt


def test_round_trip_restores_everything(tmp_path, trained):
    net, opt = trained
    rb = filled_buffer()
    cfg = load_config(["+experiment=smoke"])
    gen = np.random.default_rng(5)
    gen.random(7)
    path = tmp_path / "ckpt" / "last.pt"  # the folder is created
    save_checkpoint(
        path,
        modules={"actor": net},
        optimizers={"actor": opt},
        counters={"frames": 1234, "updates": np.int64(56)},
        replay_buffers={"upper": rb},
        config=cfg,
        extra={"note": "x", "scheduler": {"last_epoch": 3}},
        np_generator=gen,
    )
    expected_draws = draws(gen)
    np.random.seed(11)
    expected_batch = rb.sample()
    train(net, opt, steps=2, seed=9)  # the reference continues training
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]

    net2 = make_net(seed=42)
    opt2 = make_opt(net2)
    rb2 = make_buffer()
    gen2 = np.random.default_rng(999)
    random.seed(123)  # scramble the global RNGs
    np.random.seed(123)
    torch.manual_seed(123)
    out = load_checkpoint(path, {"actor": net2}, {"actor": opt2}, {"upper": rb2}, np_generator=gen2)

    assert out["counters"] == {"frames": 1234, "updates": 56}
    assert out["extra"] == {"note": "x", "scheduler": {"last_epoch": 3}}
    assert config_from_dict(out["config"]) == cfg
    assert draws(gen2) == expected_draws  # python, numpy global, torch CPU and the Generator
    # the PER buffer: contents, priorities, and what it samples next
    assert len(rb2) == len(rb) == 40
    assert torch.equal(rb2[:]["obs"], rb[:]["obs"])
    assert torch.allclose(priorities(rb2), priorities(rb))
    assert len(set(priorities(rb2).tolist())) > 1
    np.random.seed(11)  # PrioritizedSampler draws from numpy's global generator
    batch = rb2.sample()
    assert torch.equal(batch["index"], expected_batch["index"])
    assert torch.allclose(batch["priority_weight"], expected_batch["priority_weight"])
    # parameters and RMSprop state (square_avg, momentum_buffer, step): training on gives the same net
    state = opt2.state_dict()["state"]
    assert state and all({"square_avg", "momentum_buffer", "step"} <= set(s) for s in state.values())
    train(net2, opt2, steps=2, seed=9)
    for a, b in zip(net.parameters(), net2.parameters()):
        assert torch.equal(a, b)


def test_optimizer_momentum_buffers_are_restored_exactly(tmp_path, trained):
    net, opt = trained
    path = save_checkpoint(tmp_path / "c.pt", modules={"net": net}, optimizers={"opt": opt}, counters={})
    net2 = make_net(seed=7)
    opt2 = make_opt(net2)
    load_checkpoint(path, {"net": net2}, {"opt": opt2})
    for pid, saved in opt.state_dict()["state"].items():
        got = opt2.state_dict()["state"][pid]
        for key in ("square_avg", "momentum_buffer", "step"):
            assert torch.equal(got[key], saved[key]), key


def test_evaluation_loads_the_policy_only_and_reads_the_info(tmp_path, trained):
    net, opt = trained
    path = save_checkpoint(
        tmp_path / "c.pt",
        modules={"actor": net, "critic": make_net(hidden=16)},
        optimizers={"actor": opt},
        counters={"frames": 5},
        replay_buffers={"upper": filled_buffer()},
        config={"name": "x"},
    )
    info = checkpoint_info(path)
    assert info["modules"] == ["actor", "critic"] and info["replay_buffers"] == ["upper"]
    assert info["counters"] == {"frames": 5} and info["config"] == {"name": "x"}
    policy = make_net(seed=3)
    load_checkpoint(path, {"actor": policy}, {}, restore_rng=False)
    assert torch.equal(policy[0].weight, net[0].weight)
    torch.load(path, weights_only=True)  # no pickled code outside the replay-buffer blobs


def test_provenance_and_policy_export(tmp_path, trained):
    """The command and commit are stored and exported; files written before they existed still load
    (None); the export keeps the named networks only and refuses a file without one."""
    net, opt = trained
    path = save_checkpoint(
        tmp_path / "c.pt",
        modules={"actor": net, "qnet": make_net(hidden=16), "critic": make_net(hidden=32)},
        optimizers={"actor": opt},
        counters={"frames": 5},
        replay_buffers={"upper": filled_buffer()},
        config={"name": "x"},
        command="python -m helsa_torchrl.train +experiment=x 'eval_scales=[40]'",
        git_commit="0" * 40,
    )
    out = export_policy(path, tmp_path / "p.pt")
    info = checkpoint_info(out)
    assert info["modules"] == ["actor", "qnet"] and info["optimizers"] == info["replay_buffers"] == []
    assert info["command"] == "python -m helsa_torchrl.train +experiment=x 'eval_scales=[40]'"
    assert (
        info["git_commit"] == "0" * 40
        and info["config"] == {"name": "x"}
        and info["counters"] == {"frames": 5}
    )
    policy = make_net(seed=3)
    assert load_checkpoint(out, {"actor": policy}, {}, restore_rng=False)["command"] == info["command"]
    assert torch.equal(policy[2].weight, net[2].weight)
    with pytest.raises(ValueError, match=r"has no module\(s\) \['qnet'\]"):
        export_policy(
            save_checkpoint(tmp_path / "a.pt", modules={"actor": net}, optimizers={}, counters={}),
            tmp_path / "q.pt",
        )
    assert not (tmp_path / "q.pt").exists()
    # a file from before provenance was recorded
    old = torch.load(path, weights_only=True)
    del old["command"], old["git_commit"]
    torch.save(old, tmp_path / "old.pt")
    assert checkpoint_info(tmp_path / "old.pt")["command"] is None
    assert (
        load_checkpoint(tmp_path / "old.pt", {"actor": policy}, {}, restore_rng=False)["git_commit"] is None
    )
    with pytest.raises(TypeError, match="command must be a str"):
        save_checkpoint(tmp_path / "b.pt", modules={}, optimizers={}, counters={}, command=["python"])


def test_export_reads_an_older_run_s_command_from_its_hydra_overrides(tmp_path, trained):
    """A checkpoint that records no command (written before commands were recorded) exports with the
    command Hydra wrote for its run (`.hydra/overrides.yaml` beside it), shell-quoted; none without it."""
    net, _ = trained
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    path = save_checkpoint(
        run / "imitation.pt", modules={"actor": net, "qnet": net}, optimizers={}, counters={}
    )
    assert checkpoint_info(export_policy(path, tmp_path / "none.pt"))["command"] is None
    (run / ".hydra" / "overrides.yaml").write_text("- +experiment=pretrained\n- eval_scales=[40]\n")
    command = checkpoint_info(export_policy(path, tmp_path / "p.pt"))["command"]
    assert command == "python -m helsa_torchrl.train +experiment=pretrained 'eval_scales=[40]'"


def test_a_name_is_a_shipped_checkpoint_and_an_unknown_one_fails_first(tmp_path):
    """A value without a path separator or suffix names a file in helsa_torchrl/checkpoints/; every
    reader, the config check and the policy loader refuse an unknown one, naming it and the shipped."""
    assert resolve_checkpoint("runs/x/last.pt") == Path("runs/x/last.pt")
    assert resolve_checkpoint(tmp_path / "plain") == tmp_path / "plain"
    assert resolve_checkpoint("policy.pt") == Path("policy.pt")
    for name in shipped_checkpoints():
        assert (
            resolve_checkpoint(name) == CHECKPOINTS_DIR / f"{name}.pt" and resolve_checkpoint(name).is_file()
        )
    listed = re.escape(str(shipped_checkpoints()))
    for call in (
        checkpoint_info,
        lambda name: load_helsa_policy(name),
        lambda name: export_policy(name, tmp_path / "p.pt"),
    ):
        with pytest.raises(
            ValueError, match=rf"checkpoint = 'nope' is not a shipped checkpoint \(shipped: {listed}\)"
        ):
            call("nope")
    for key in ("checkpoint", "resume"):
        with pytest.raises(ValueError, match=rf"^{key} = 'nope' is not a shipped checkpoint"):
            validate(load_config([f"{key}=nope"]))
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("where", ["replace", "write"])
def test_crash_during_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch, trained, where):
    net, opt = trained
    path = tmp_path / "last.pt"
    save_checkpoint(path, modules={"net": net}, optimizers={"opt": opt}, counters={"frames": 1})
    before = path.read_bytes()

    def boom(*args, **kwargs):
        if where == "write":
            args[1].write(b"half a checkpoint")
        raise OSError("simulated crash")

    if where == "replace":
        monkeypatch.setattr(os, "replace", boom)
    else:
        monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError, match="simulated crash"):
        save_checkpoint(path, modules={"net": net}, optimizers={"opt": opt}, counters={"frames": 2})
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]  # no temporary file left
    assert path.read_bytes() == before
    assert load_checkpoint(path, {"net": make_net()}, {})["counters"] == {"frames": 1}


def test_missing_corrupt_and_foreign_files_raise_naming_them(tmp_path, trained):
    net, opt = trained
    missing = tmp_path / "nope.pt"
    with pytest.raises(ValueError, match="nope.pt.*no such file"):
        load_checkpoint(missing, {"net": net}, {})
    good = save_checkpoint(tmp_path / "good.pt", modules={"net": net}, optimizers={}, counters={})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(2048))
    for path in (truncated, garbage):
        with pytest.raises(ValueError, match=f"{path.name} is unreadable"):
            load_checkpoint(path, {"net": net}, {})
        with pytest.raises(ValueError, match=path.name):
            checkpoint_info(path)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": net.state_dict()}, foreign)
    with pytest.raises(ValueError, match="foreign.pt is not a HELSA checkpoint"):
        load_checkpoint(foreign, {"net": net}, {})


def test_incompatible_checkpoint_changes_nothing(tmp_path, trained):
    net, opt = trained
    path = save_checkpoint(tmp_path / "c.pt", modules={"net": net}, optimizers={"opt": opt}, counters={})

    def snapshot(module, optimizer):
        return (
            [p.detach().clone() for p in module.parameters()],
            {k: {n: t.clone() for n, t in s.items()} for k, s in optimizer.state_dict()["state"].items()},
        )

    def unchanged(module, optimizer, before):
        params, state = before
        assert all(torch.equal(a, b) for a, b in zip(module.parameters(), params))
        now = optimizer.state_dict()["state"]
        assert now.keys() == state.keys()
        assert all(torch.equal(now[k][n], state[k][n]) for k in state for n in state[k])

    wider = make_net(hidden=16, seed=5)  # every weight shape differs
    wider_opt = make_opt(wider)
    train(wider, wider_opt, steps=1)
    before = snapshot(wider, wider_opt)
    with pytest.raises(
        ValueError, match=r"c\.pt does not fit[\s\S]*shape \(8, 4\) in the checkpoint, \(16, 4\)"
    ):
        load_checkpoint(path, {"net": wider}, {"opt": wider_opt})
    unchanged(wider, wider_opt, before)

    # the module fits but the optimizer does not: the module must not be loaded either
    same = make_net(seed=6)
    other_opt = torch.optim.RMSprop([{"params": [same[0].weight]}, {"params": [same[2].weight]}])
    before = snapshot(same, other_opt)
    with pytest.raises(ValueError, match="parameter groups"):
        load_checkpoint(path, {"net": same}, {"opt": other_opt})
    unchanged(same, other_opt, before)

    with pytest.raises(ValueError, match="no module 'critic'"):
        load_checkpoint(path, {"critic": same}, {})
    extra_layer = nn.Sequential(*make_net(seed=6), nn.Linear(2, 2))
    with pytest.raises(ValueError, match="keys missing from the checkpoint"):
        load_checkpoint(path, {"net": extra_layer}, {})
    with pytest.raises(ValueError, match="no replay buffer 'upper'"):
        load_checkpoint(path, {"net": same}, {}, {"upper": make_buffer()})
    unchanged(same, other_opt, before)


def test_replay_buffer_kind_and_capacity_must_match(tmp_path):
    path = save_checkpoint(
        tmp_path / "c.pt", modules={}, optimizers={}, counters={}, replay_buffers={"upper": filled_buffer()}
    )
    small = make_buffer(capacity=32)
    with pytest.raises(ValueError, match="holds 64 items, this one 32"):
        load_checkpoint(path, {}, {}, {"upper": small})
    assert len(small) == 0
    with pytest.raises(ValueError, match="TensorDictPrioritizedReplayBuffer, not a ReplayBuffer"):
        load_checkpoint(path, {}, {}, {"upper": PlainReplayBuffer(storage=LazyTensorStorage(64))})


def test_restored_buffer_keeps_writing_where_it_stopped(tmp_path):
    rb = filled_buffer()
    path = save_checkpoint(
        tmp_path / "c.pt", modules={}, optimizers={}, counters={}, replay_buffers={"rb": rb}
    )
    rb2 = make_buffer()
    load_checkpoint(path, {}, {}, {"rb": rb2})
    new = TensorDict({"obs": torch.full((3, 3), 7.0), "td_error": torch.ones(3)}, [3])
    assert torch.equal(rb.extend(new.clone()), rb2.extend(new.clone()))
    assert len(rb2) == 43 and torch.equal(rb2[40:43]["obs"], new["obs"])


def test_save_refuses_what_a_safe_load_could_not_read(tmp_path, trained):
    net, opt = trained
    for extra in ({"value": np.float64(1.0)}, {"obj": object()}, {1.5: "key"}):
        with pytest.raises(TypeError):
            save_checkpoint(tmp_path / "c.pt", modules={"net": net}, optimizers={}, counters={}, extra=extra)
    with pytest.raises(TypeError, match="counters"):
        save_checkpoint(tmp_path / "c.pt", modules={"net": net}, optimizers={}, counters={"frames": 1.5})
    with pytest.raises(TypeError, match="modules"):
        save_checkpoint(tmp_path / "c.pt", modules={"net": opt}, optimizers={}, counters={})
    assert list(tmp_path.iterdir()) == []


def test_mt19937_generator_state_round_trips(tmp_path):
    gen = np.random.Generator(np.random.MT19937(4))
    path = save_checkpoint(tmp_path / "c.pt", modules={}, optimizers={}, counters={}, np_generator=gen)
    expected = gen.random(3)
    other = np.random.Generator(np.random.MT19937(0))
    load_checkpoint(path, {}, {}, np_generator=other)
    assert np.array_equal(other.random(3), expected)
    with pytest.raises(ValueError, match="PCG64"):
        load_checkpoint(path, {}, {}, np_generator=np.random.default_rng(0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_modules_optimizer_and_rng_round_trip(tmp_path):
    net = make_net().cuda()
    opt = make_opt(net)
    net(torch.randn(16, 4, device="cuda")).pow(2).mean().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "c.pt", modules={"net": net}, optimizers={"opt": opt}, counters={})
    expected = torch.rand(3, device="cuda").tolist()
    net2 = make_net(seed=1).cuda()
    opt2 = make_opt(net2)
    torch.cuda.manual_seed_all(99)
    load_checkpoint(path, {"net": net2}, {"opt": opt2})  # read on the CPU, copied onto the GPU params
    assert torch.rand(3, device="cuda").tolist() == expected
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), net2.parameters()))
    assert all(s["square_avg"].is_cuda for s in opt2.state_dict()["state"].values())
