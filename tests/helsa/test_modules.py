"""Behaviour of the HELSA networks: encoder, two-stage communication, COMA critic, dueling Q, actors."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical, Composite
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MaskedCategorical

from helsa_torchrl.malloc import retain_freed_memory
from helsa_torchrl.modules import (
    CentralCritic,
    DuelingQNet,
    MeanComm,
    PairBiLSTM,
    ResidualEncoder,
    TwoStageAttention,
    lower_actor,
    lower_actor_module,
    lower_critic_module,
    neighbors_within,
    stack_options_obs,
    stack_primitive_obs,
    upper_qnet_module,
    upper_qvalue_actor,
)
from helsa_torchrl.modules import encoder as encoder_module

B, N, FOV, VIEW, A = 3, 4, 11, 5, 5


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def primitive_obs(*lead: int) -> dict[str, torch.Tensor]:
    return {
        "agents": (torch.rand(*lead, FOV, FOV) < 0.1).to(torch.uint8),
        "obstacles": (torch.rand(*lead, FOV, FOV) < 0.2).to(torch.uint8),
        "heuristic": (torch.rand(*lead, 4, FOV, FOV) < 0.5).to(torch.uint8),
    }


def options_obs(*lead: int) -> dict[str, torch.Tensor]:
    return {
        "agents": torch.randint(0, 30, (*lead, VIEW, VIEW), dtype=torch.int32),
        "targets": torch.randint(0, 30, (*lead, VIEW, VIEW), dtype=torch.int32),
        "heuristic": (torch.rand(*lead, 4, VIEW, VIEW) < 0.5).to(torch.uint8),
        "off_map": (torch.rand(*lead, VIEW, VIEW) < 0.2).to(torch.uint8),
        "came_from": torch.nn.functional.one_hot(torch.randint(0, 5, lead), 5).to(torch.int8),
    }


def random_action_mask(*lead: int) -> torch.Tensor:
    mask = torch.rand(*lead, A) < 0.5
    mask[..., 0] = True  # stay is always valid in the env
    return mask


# --- encoder ---------------------------------------------------------------------------------------


def test_stacking_channels_and_scaling():
    obs = primitive_obs(B, N)
    image = stack_primitive_obs(obs)
    assert image.shape == (B, N, 6, FOV, FOV) and image.dtype == torch.float32
    assert torch.equal(image[:, :, 0], obs["agents"].float())
    assert torch.equal(image[:, :, 1], obs["obstacles"].float())
    assert torch.equal(image[:, :, 2:], obs["heuristic"].float())
    up = options_obs(B, N)
    image = stack_options_obs(up)
    assert image.shape == (B, N, 7, VIEW, VIEW)
    assert torch.allclose(image[:, :, 0], torch.log1p(up["agents"].float()))
    assert torch.allclose(image[:, :, 1], torch.log1p(up["targets"].float()))
    assert torch.equal(image[:, :, 2:6], up["heuristic"].float())
    assert torch.equal(image[:, :, 6], up["off_map"].float())


def test_encoder_shapes_and_batch_independence():
    enc = ResidualEncoder(6).eval()
    image = stack_primitive_obs(primitive_obs(B, N))
    out = enc(image.to(torch.uint8))  # any dtype is cast inside
    assert out.shape == (B, N, 128)
    # each agent's encoding is its own: encoding one image alone gives the same row
    assert torch.allclose(out[1, 2], enc(image[1, 2]), atol=1e-5)
    enc.chunk = 5  # chunked evaluation is only a memory/speed detail
    assert torch.allclose(enc(image), out, atol=1e-5)
    up = ResidualEncoder(7, view=VIEW)
    assert up(stack_options_obs(options_obs(B, N))).shape == (B, N, 128)


@pytest.mark.parametrize(("in_channels", "view", "blocks"), [(6, FOV, 2), (7, VIEW, 1), (6, FOV, 0)])
def test_encoder_inference_path_equals_the_autograd_path_bit_for_bit(in_channels, view, blocks):
    """Without gradients the convs run fused on reordered weights; the values must not change at all
    (so evaluation moves the agents exactly as before), chunked or not, and after a weight update."""
    torch.manual_seed(0)
    enc = ResidualEncoder(in_channels, channels=16, blocks=blocks, view=view).eval()
    enc.chunk = 64
    for n in (1, 15, 16, 17, 37, 150):
        image = (torch.rand(n, in_channels, view, view) < 0.3).float()
        expected = enc(image).detach()  # grad enabled: the plain modules
        with torch.no_grad():
            assert torch.equal(enc(image), expected), n
    image = (torch.rand(40, in_channels, view, view) < 0.3).float()
    with torch.no_grad():
        before = enc(image)
        enc.stem.weight.mul_(0.5)  # an in-place update: the reordered copy must follow
        after = enc(image)
    assert not torch.equal(before, after)
    assert torch.equal(after, enc(image).detach())
    with torch.no_grad():
        enc.stem.weight.data.mul_(2.0)  # through .data (no version bump), as functional losses do
        assert torch.equal(enc(image), before)  # the old weights are back, and so are the values
    assert (enc in encoder_module._PACKED) == encoder_module._FUSED_OPS  # the fused path did run


def test_residual_block_skip_connection():
    enc = ResidualEncoder(6, channels=8, blocks=2).eval()
    x = torch.randn(5, 8, FOV, FOV)
    block = enc.blocks[0]
    assert not torch.allclose(block(x), x)
    with torch.no_grad():
        block.conv2.weight.zero_()
        block.conv2.bias.zero_()
    assert torch.equal(block(x), x)  # zero residual branch: the block is exactly the skip
    # with every block zeroed the encoder is stem -> (identity) -> head
    with torch.no_grad():
        for blk in enc.blocks:
            blk.conv2.weight.zero_()
            blk.conv2.bias.zero_()
    image = stack_primitive_obs(primitive_obs(2))
    h = enc.stem(image)
    expected = torch.relu(enc.fc(torch.relu(enc.squeeze(torch.relu(h))).flatten(1)))
    assert torch.allclose(enc(image), expected, atol=1e-6)


# --- communication --------------------------------------------------------------------------------


def brute_neighbors(pos, radius, k, mask=None):
    n = pos.shape[0]
    rows = []
    for i in range(n):
        cands = []
        for j in range(n):
            if j == i or (mask is not None and not (mask[i] and mask[j])):
                continue
            d = (pos[i] - pos[j]).abs().max().item()
            if d <= radius:
                cands.append((d, j))
        cands.sort()
        row = [j for _, j in cands[:k]]
        rows.append(row + [-1] * (k - len(row)))
    return torch.tensor(rows)


@pytest.mark.parametrize("floating", [False, True])
def test_neighbors_within_matches_brute_force(floating):
    for trial in range(20):
        n = 1 + trial % 9
        pos = torch.randint(0, 6, (2, n, 2))  # a small grid: many ties and duplicates
        if floating:
            pos = pos.float()
        mask = torch.rand(2, n) < 0.7 if trial % 2 else None
        for radius, k in [(0, 3), (1, 2), (2, 8), (10, 4)]:
            got = neighbors_within(pos, radius, k, mask)
            assert got.shape == (2, n, k)
            for b in range(2):
                want = brute_neighbors(pos[b], radius, k, None if mask is None else mask[b])
                assert torch.equal(got[b], want), (trial, radius, k)


def test_neighbors_within_grid_search_equals_the_dense_search():
    """From 256 agents on integer cells the K nearest come from an occupancy grid; it must give the
    dense pairwise search's answer exactly (order, ties, masks), and fall back to it on shared cells."""
    from helsa_torchrl.modules.comm import _neighbors_chunk, _neighbors_grid

    gen = torch.Generator().manual_seed(0)
    for trial in range(4):
        n = 260 + 40 * trial
        side = 40 if trial % 2 else 90  # crowded (many ties) or sparse
        cells = torch.randperm(side * side, generator=gen)[: 2 * n].reshape(2, n)
        pos = torch.stack([cells // side - 7, cells % side + 3], -1)  # any offset
        mask = torch.rand(2, n, generator=gen) < 0.8 if trial % 3 else None
        for radius, k in [(5, 8), (1.5, 12)]:
            got = neighbors_within(pos, radius, k, mask)
            dense = _neighbors_chunk(pos, radius, k, mask)
            assert torch.equal(got, dense), (trial, radius, k)
            assert _neighbors_grid(pos[0], radius, k, None if mask is None else mask[0]) is not None
    pos[0, 1] = pos[0, 0]  # two agents on one cell: the grid declines, the dense search answers
    assert _neighbors_grid(pos[0], 5, 8, None) is None
    assert torch.equal(neighbors_within(pos, 5, 8), _neighbors_chunk(pos, 5, 8, None))


def test_pair_bilstm_matches_torch_lstm():
    pair = PairBiLSTM(16, 8)
    h = torch.randn(10, 16)
    recv, send = torch.randint(0, 10, (30,)), torch.randint(0, 10, (30,))
    _, (h_n, _) = pair.lstm(torch.stack([h[recv], h[send]], dim=1))  # sequences (h_i, h_j)
    assert torch.allclose(pair(h, recv, send), torch.cat([h_n[0], h_n[1]], dim=-1), atol=1e-6)


def comm_setup(n=6, k=4, dim=16):
    comm = TwoStageAttention(dim, max_neighbors=k).eval()
    with torch.no_grad():
        comm.hard_fc.bias.copy_(torch.tensor([-5.0, 5.0]))  # keep edges unless a test cuts them
    h = torch.randn(B, n, dim)
    pos = torch.randint(0, 3, (B, n, 2))
    return comm, h, pos


def test_comm_shapes_and_merge():
    comm, h, pos = comm_setup(n=N)
    nbrs = neighbors_within(pos, 2, 4)
    out = comm(h, nbrs)
    assert out.shape == (B, N, 32) and torch.equal(out[..., :16], h)
    summed = TwoStageAttention(16, 4, merge="sum")
    summed.load_state_dict(comm.state_dict())
    summed.eval()
    assert torch.allclose(summed(h, nbrs), h + out[..., 16:], atol=1e-6)


def test_masked_agents_neither_receive_nor_send():
    comm, h, pos = comm_setup()
    mask = torch.ones(B, 6, dtype=torch.bool)
    mask[:, 2] = False
    nbrs = neighbors_within(pos, 2, 4)  # built without the mask: the module must enforce it
    out = comm(h, nbrs, mask)
    # receives nothing: its output is the no-neighbour output [h_i, 0]
    lonely = comm(h, torch.full_like(nbrs, -1))
    assert torch.equal(out[:, 2], lonely[:, 2]) and torch.equal(out[:, 2, 16:], torch.zeros(B, 16))
    # sends nothing: changing its embedding changes no one else's output
    h2 = h.clone()
    h2[:, 2] += 10 * torch.randn(B, 16)
    out2 = comm(h2, nbrs, mask)
    assert torch.allclose(out2[:, [0, 1, 3, 4, 5]], out[:, [0, 1, 3, 4, 5]])
    # control: the same change to an active agent does reach its neighbours
    mask_all = torch.ones_like(mask)
    assert not torch.allclose(comm(h2, nbrs, mask_all), comm(h, nbrs, mask_all))
    assert (nbrs == 2).any()


def test_permutation_equivariance():
    comm, h, pos = comm_setup(n=7, k=6)
    comm.hard_fc.reset_parameters()  # a mix of cut and kept edges
    nbrs = neighbors_within(pos, 1, 6)  # K = n - 1: no truncation, so no tie order matters
    out = comm(h, nbrs)
    gates = comm.attend(h, nbrs)[2]
    assert 0 < gates.sum() < (nbrs >= 0).sum()  # some edges kept, some cut
    perm = torch.randperm(7)
    out_p = comm(h[:, perm], neighbors_within(pos[:, perm], 1, 6))
    assert torch.allclose(out_p, out[:, perm], atol=1e-5)


def test_agents_without_neighbours_neither_change_nor_get_messages():
    """The attention runs its per-agent projections only on agents at an end of an edge: agents out
    of everyone's range get message 0, and adding such agents leaves the others' outputs exactly
    (bit for bit) as they were, whatever their number."""
    torch.manual_seed(3)
    comm = TwoStageAttention(16, max_neighbors=4).eval()
    comm.hard_fc.reset_parameters()
    crowd = torch.cartesian_prod(torch.arange(4), torch.arange(5)) * 2  # 20 agents (>= 16: the subset)
    far = torch.tensor([[50, 50], [60, 0], [0, 70]])
    c = crowd.shape[0]
    h = torch.randn(c + 3, 16)
    with torch.no_grad():
        alone = comm(h[None, :c], neighbors_within(crowd[None], 2, 4))[0]
        both = torch.cat([crowd, far])[None]
        out = comm(h[None], neighbors_within(both, 2, 4))[0]
        message, weights, gates = comm.attend(h[None], neighbors_within(both, 2, 4))
    assert torch.equal(out[:c], alone)
    assert torch.equal(out[c:], torch.cat([h[c:], torch.zeros(3, 16)], -1))  # concat [h_i, m_i = 0]
    assert not message[0, c:].any() and not gates[0, c:].any() and not weights[0, c:].any()
    assert gates[0, :c].sum() > 0  # the crowd does talk
    # with gradients (training) the full batch is projected: the same values up to rounding
    torch.testing.assert_close(comm(h[None], neighbors_within(both, 2, 4))[0], out, atol=1e-6, rtol=0)


def test_hard_gate_cuts_edges():
    comm = TwoStageAttention(16, max_neighbors=2).eval()
    h = torch.randn(1, 3, 16)
    nbrs = torch.tensor([[[1, 2], [0, -1], [0, -1]]])  # agent 0 hears 1 and 2

    def force(cut_first: bool):
        def hook(_module, _inputs, logits):
            forced = torch.tensor([-5.0, 5.0]).expand_as(logits).clone()  # keep every edge
            if cut_first:
                forced[0] = torch.tensor([5.0, -5.0])  # edges are row-major: edge 0 is (0 <- 1)
            return forced

        return comm.hard_fc.register_forward_hook(hook)

    h1 = h.clone()
    h1[0, 1] += 3 * torch.randn(16)
    handle = force(cut_first=False)
    assert not torch.allclose(comm(h1, nbrs)[0, 0], comm(h, nbrs)[0, 0])  # kept edge carries h_1
    handle.remove()
    handle = force(cut_first=True)
    _, weights, gates = comm.attend(h, nbrs)
    assert gates[0, 0].tolist() == [0.0, 1.0] and weights[0, 0].tolist() == [0.0, 1.0]
    assert torch.equal(comm(h1, nbrs)[0, 0], comm(h, nbrs)[0, 0])  # the cut edge carries nothing
    h2 = h.clone()
    h2[0, 2] += 3 * torch.randn(16)
    assert not torch.allclose(comm(h2, nbrs)[0, 0], comm(h, nbrs)[0, 0])  # the kept one still does
    handle.remove()


def test_soft_weights_and_training_gates():
    comm, h, pos = comm_setup()
    nbrs = neighbors_within(pos, 2, 4)
    _, weights, gates = comm.attend(h, nbrs)
    has_edge = (gates > 0).any(-1)
    assert torch.allclose(weights.sum(-1)[has_edge], torch.ones(int(has_edge.sum())))
    comm.train()
    comm.hard_fc.reset_parameters()
    h = h.requires_grad_()
    message, weights, gates = comm.attend(h, nbrs)
    assert set(gates.unique().round(decimals=4).tolist()) <= {0.0, 1.0}  # sampled, but hard
    message.sum().backward()  # straight-through: the gate logits get gradients
    assert comm.hard_fc.weight.grad.abs().sum() > 0
    assert comm.pair.lstm.weight_hh_l0.grad.abs().sum() > 0


# --- critic ---------------------------------------------------------------------------------------


def test_critic_shape_and_own_action_independence():
    critic = CentralCritic(feature_dim=12, n_actions=A, max_neighbors=3)
    feats = torch.randn(B, N, 12)
    actions = torch.randint(0, A, (B, N))
    nbrs = neighbors_within(torch.randint(0, 3, (B, N, 2)), 5, 3)  # everyone hears everyone
    q = critic(feats, actions, nbrs)
    assert q.shape == (B, N, A)
    for i, a in itertools.product(range(N), range(A)):
        changed = actions.clone()
        changed[:, i] = a
        q2 = critic(feats, changed, nbrs)
        assert torch.equal(q2[:, i], q[:, i])  # agent i's own action is not an input of its row
        if a != actions[0, i]:
            others = [j for j in range(N) if j != i]
            assert not torch.allclose(q2[0, others], q[0, others])  # the others' rows do see it
    one_hot = torch.nn.functional.one_hot(actions, A).float()
    assert torch.allclose(critic(feats, one_hot, nbrs), q)
    assert torch.allclose(critic(feats, actions.unsqueeze(-1), nbrs), q)  # (..., n, 1) indices


def test_critic_ignores_masked_agents_actions():
    critic = CentralCritic(feature_dim=12, n_actions=A, max_neighbors=3)
    feats = torch.randn(B, N, 12)
    actions = torch.randint(0, A, (B, N))
    mask = torch.tensor([True, False, True, True]).expand(B, N)
    nbrs = neighbors_within(torch.zeros(B, N, 2), 1, 3, mask)
    q = critic(feats, actions, nbrs, mask)
    changed = actions.clone()
    changed[:, 1] = (actions[:, 1] + 1) % A
    assert torch.equal(critic(feats, changed, nbrs, mask)[:, [0, 2, 3]], q[:, [0, 2, 3]])


# --- dueling --------------------------------------------------------------------------------------


def test_dueling_mean_advantage_is_zero():
    net = DuelingQNet()
    image = stack_options_obs(options_obs(B, N))
    q = net(image)
    value, advantage = net.streams(image)
    assert q.shape == (B, N, A) and value.shape == (B, N, 1)
    assert torch.allclose((q - value).mean(-1), torch.zeros(B, N), atol=1e-6)
    assert torch.allclose(q - value, advantage - advantage.mean(-1, keepdim=True), atol=1e-6)
    assert isinstance(net.encoder, ResidualEncoder) and len(net.encoder.blocks) == 2


# --- TensorDict actors ----------------------------------------------------------------------------


def lower_td(batch: int = B, with_mask: bool = True) -> TensorDict:
    agents = {
        "observation": TensorDict(primitive_obs(batch, N), [batch, N]),
        "action_mask": random_action_mask(batch, N),
        "position": torch.randint(0, 4, (batch, N, 2)),
    }
    if with_mask:
        agents["mask"] = torch.tensor([True, True, False, True]).expand(batch, N)
    return TensorDict({"agents": TensorDict(agents, [batch, N])}, [batch])


def test_actor_samples_only_valid_actions():
    actor = lower_actor()
    td = lower_td(batch=400)  # 400 x 4 draws over varied masks
    with set_exploration_type(ExplorationType.RANDOM):  # outside a collector the default is greedy
        out = actor(td)
    action, mask = out["agents", "action"], out["agents", "action_mask"]
    assert action.shape == (400, N)
    assert mask.gather(-1, action.unsqueeze(-1)).all()
    logits = out["agents", "logits"]
    assert torch.isinf(logits[~mask]).all() and torch.isfinite(logits[mask]).all()
    log_prob = out["agents", "action_log_prob"]
    assert log_prob.shape == (400, N) and torch.isfinite(log_prob).all()
    dist = MaskedCategorical(logits=logits, mask=mask)
    assert torch.allclose(log_prob, dist.log_prob(action), atol=1e-6)
    assert torch.isfinite(dist.entropy()).all()
    assert out["agents", "neighbors"].shape == (400, N, 8)
    # repeated draws on one state cover the valid actions and never an invalid one
    one = lower_td(batch=1)
    with set_exploration_type(ExplorationType.RANDOM):
        draws = actor(one.expand(100).clone())["agents", "action"]  # 100 draws on the same state
    seen = torch.zeros(N, A, dtype=torch.bool)
    seen[torch.arange(N).expand(100, N), draws] = True
    valid = one["agents", "action_mask"][0]
    assert not (seen & ~valid).any()
    assert torch.equal(seen, valid)  # ~uniform logits at init: 100 draws hit every valid action
    # deterministic mode (the default out of a collector) is the argmax of the masked logits
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = actor(td.clone())
    assert torch.equal(greedy["agents", "action"], greedy["agents", "logits"].argmax(-1))


def test_actor_without_agent_mask_key():
    out = lower_actor()(lower_td(with_mask=False))
    assert out["agents", "action_mask"].gather(-1, out["agents", "action"].unsqueeze(-1)).all()


def test_critic_module_keys():
    td = lower_td()
    td["agents", "action"] = torch.randint(0, A, (B, N))
    out = lower_critic_module()(td)
    assert out["agents", "state_action_value"].shape == (B, N, A)  # the key COMALoss reads
    assert out["agents", "critic_embedding"].shape == (B, N, 128)


def test_dueling_streams_read_the_flat_features():
    torch.manual_seed(0)
    net = DuelingQNet(extra=5)
    image = stack_options_obs(options_obs(B, N))
    came = torch.nn.functional.one_hot(torch.zeros(B, N, dtype=torch.long), 5).float()
    other = torch.nn.functional.one_hot(torch.full((B, N), 3), 5).float()
    assert not torch.allclose(net(image, came), net(image, other))
    assert net.value[0].in_features == 128 + 5
    with pytest.raises(ValueError, match="features must have 5 entries in the last dim, got None"):
        net(image)


def test_upper_qnet_module_reads_came_from():
    torch.manual_seed(0)
    qnet = upper_qnet_module()
    obs = options_obs(B, N)
    td = TensorDict({"agents": TensorDict({"observation": TensorDict(obs, [B, N])}, [B, N])}, [B])
    q = qnet(td.clone())["agents", "action_value"]
    obs["came_from"] = obs["came_from"].roll(1, dims=-1)  # every agent came from another direction
    td2 = TensorDict({"agents": TensorDict({"observation": TensorDict(obs, [B, N])}, [B, N])}, [B])
    q2 = qnet(td2)["agents", "action_value"]
    assert q.shape == (B, N, A) and (q - q2).abs().amax(-1).min() > 0


def test_upper_qvalue_actor_respects_action_mask():
    spec = Composite(
        {"agents": Composite({"action": Categorical(A, shape=(N,), dtype=torch.long)}, shape=(N,))}
    )
    actor = upper_qvalue_actor(spec)
    td = TensorDict(
        {
            "agents": TensorDict(
                {
                    "observation": TensorDict(options_obs(50, N), [50, N]),
                    "action_mask": random_action_mask(50, N),
                },
                [50, N],
            )
        },
        [50],
    )
    out = actor(td)
    action = out["agents", "action"]
    assert action.shape == (50, N)
    assert out["agents", "action_mask"].gather(-1, action.unsqueeze(-1)).all()
    q = out["agents", "action_value"].masked_fill(~out["agents", "action_mask"], -torch.inf)
    assert torch.equal(action, q.argmax(-1))


def test_retain_freed_memory_on_linux():
    import sys

    assert retain_freed_memory() is sys.platform.startswith("linux")


def test_modules_are_torch_modules():
    assert all(issubclass(cls, nn.Module) for cls in (ResidualEncoder, TwoStageAttention, CentralCritic))


# --- communication ablations (Table III) ------------------------------------------------------------


def test_mean_comm_is_the_mean_of_the_neighbours_messages():
    comm = MeanComm(16, max_neighbors=4)
    h = torch.randn(B, 6, 16)
    nbrs = neighbors_within(torch.randint(0, 3, (B, 6, 2)), 2, 4)
    out = comm(h, nbrs)
    assert out.shape == (B, 6, 32) and torch.equal(out[..., :16], h)
    values = torch.relu(comm.value(h))
    for b, i in itertools.product(range(B), range(6)):
        idx = [j for j in nbrs[b, i].tolist() if j >= 0]
        want = values[b, idx].mean(0) if idx else torch.zeros(16)
        assert torch.allclose(out[b, i, 16:], want, atol=1e-6), (b, i)
    summed = MeanComm(16, 4, merge="sum")
    summed.load_state_dict(comm.state_dict())
    assert torch.allclose(summed(h, nbrs), h + out[..., 16:], atol=1e-6)


def test_mean_comm_masks_and_permutations():
    comm = MeanComm(16, max_neighbors=6)
    h = torch.randn(B, 7, 16)
    pos = torch.randint(0, 3, (B, 7, 2))
    nbrs = neighbors_within(pos, 1, 6)
    mask = torch.ones(B, 7, dtype=torch.bool)
    mask[:, 3] = False
    out = comm(h, nbrs, mask)
    assert torch.equal(out[:, 3, 16:], torch.zeros(B, 16))  # a masked agent receives nothing
    h2 = h.clone()
    h2[:, 3] += 10.0
    assert torch.allclose(
        comm(h2, nbrs, mask)[:, [0, 1, 2, 4, 5, 6]], out[:, [0, 1, 2, 4, 5, 6]]
    )  # nor sends
    perm = torch.randperm(7)
    assert torch.allclose(
        comm(h[:, perm], neighbors_within(pos[:, perm], 1, 6)), comm(h, nbrs)[:, perm], atol=1e-6
    )


@pytest.mark.parametrize("mode", ["none", "mean", "attention"])
def test_actor_comm_modes(mode):
    module = lower_actor_module(channels=4, blocks=1, hidden=16, max_neighbors=3, comm=mode)
    names = [type(m).__name__ for m in module.modules()]
    assert ("TwoStageAttention" in names) == (mode == "attention")
    assert ("MeanComm" in names) == (mode == "mean")
    td = lower_td(with_mask=False)
    if mode == "none":  # no communication: positions are not even read
        del td["agents", "position"]
    out = lower_actor(module)(td)
    assert out["agents", "logits"].shape == (B, N, A)
    assert out["agents", "action_mask"].gather(-1, out["agents", "action"].unsqueeze(-1)).all()
    if mode == "none":  # each agent's logits depend on its own observation only
        td2 = td.clone()
        td2["agents", "observation", "agents"][:, 1:] = 1 - td2["agents", "observation", "agents"][:, 1:]
        assert torch.equal(
            module(td2)["agents", "logits"][:, 0], module(td.clone())["agents", "logits"][:, 0]
        )
    with pytest.raises(ValueError, match="comm"):
        lower_actor_module(comm="gossip")


def test_own_cell_skip_features_and_switch():
    from helsa_torchrl.modules.factories import own_cell_features

    obs = primitive_obs(B, N)
    feats = own_cell_features(obs["agents"], obs["obstacles"], obs["heuristic"])
    c = FOV // 2
    assert feats.shape == (B, N, 12)
    assert torch.equal(feats[..., :4], obs["heuristic"][..., :, c, c].float())
    assert torch.equal(feats[..., 4], obs["agents"][..., c - 1, c].float())  # the cell above
    assert torch.equal(feats[..., 11], obs["obstacles"][..., c, c + 1].float())  # the obstacle to the right
    plain = lower_actor_module(channels=4, blocks=1, hidden=16, max_neighbors=3)
    skip = lower_actor_module(channels=4, blocks=1, hidden=16, max_neighbors=3, own_cell_skip=True)
    assert "OwnCellSkip" not in {type(m).__name__ for m in plain.modules()}
    assert "OwnCellSkip" in {type(m).__name__ for m in skip.modules()}
    assert lower_actor(skip)(lower_td())["agents", "logits"].shape == (B, N, A)
    critic = lower_critic_module(channels=4, blocks=1, hidden=16, max_neighbors=3, own_cell_skip=True)
    td = lower_td()
    td["agents", "action"] = torch.randint(0, A, (B, N))
    assert critic(td)["agents", "state_action_value"].shape == (B, N, A)
