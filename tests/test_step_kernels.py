"""The rollout kernels of mtd.model.fused (GRU gates, one-hot sampling) against the PyTorch
ops they replace, and the imagination with and without them."""

import pytest
import torch
from torch import nn

from mtd.config import apply_overrides, load_config
from mtd.model import Agent, fused
from mtd.model.behavior import imagine
from mtd.model.nets import GRUCell, OneHotStates
from mtd.model.rssm import sample_onehot

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _torch_gates(parts, norm, update_bias, h):
    p = norm(parts.float())
    r, c, u = p.chunk(3, -1)
    return torch.lerp(h, torch.tanh(torch.sigmoid(r) * c), torch.sigmoid(u + update_bias))


@pytest.mark.parametrize("rows,D,scale", [(300, 64, 1.0), (70, 1024, 3.0), (33, 200, 30.0)])
def test_gru_gates_match_the_pytorch_ops(rows, D, scale):
    g = torch.Generator().manual_seed(rows)
    parts = (torch.randn(rows, 3 * D, generator=g) * scale).bfloat16()
    h = torch.randn(rows, D, generator=g)
    norm = nn.LayerNorm(3 * D, eps=1e-3)
    with torch.no_grad():
        norm.weight.copy_(torch.rand(3 * D, generator=g) * scale + 0.1)
        norm.bias.copy_(torch.randn(3 * D, generator=g) * scale)
        want = _torch_gates(parts, norm, -1.0, h)
        got = fused.gru_gates(parts, norm, -1.0, h)
    assert got.dtype == torch.float32 and got.shape == h.shape
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_gru_gates_propagate_nan_and_refuse_autograd_or_other_inputs():
    norm = nn.LayerNorm(3 * 32, eps=1e-3)
    parts = torch.randn(4, 96).bfloat16()
    h = torch.randn(4, 32)
    h[1, 3] = float("nan")
    with torch.no_grad():
        out = fused.gru_gates(parts, norm, -1.0, h)
    assert out.isnan().sum().item() == 1 and out[1, 3].isnan()
    with pytest.raises(ValueError, match="without autograd"):
        fused.gru_gates(parts, norm, -1.0, h)  # grad enabled
    with torch.no_grad(), pytest.raises(ValueError, match="bf16"):
        fused.gru_gates(parts.float(), norm, -1.0, h)
    with torch.no_grad(), pytest.raises(ValueError, match="LayerNorm over 96"):
        fused.gru_gates(parts, nn.LayerNorm(32), -1.0, h)
    # an h of other rows: the kernel wrote parts' rows into a buffer shaped as h (past its end,
    # or leaving rows of uninitialised memory)
    for other in (torch.randn(1, 32), torch.randn(40, 32), torch.randn(4, 1, 32)):
        with torch.no_grad(), pytest.raises(ValueError, match="h \\(N, D\\)"):
            fused.gru_gates(parts, norm, -1.0, other)


def test_gru_cell_takes_the_kernel_only_without_autograd(monkeypatch):
    monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)
    calls = []
    real = fused.gru_gates
    monkeypatch.setattr("mtd.model.nets.gru_gates", lambda *a: calls.append(1) or real(*a))
    torch.manual_seed(0)
    cell = GRUCell(24, 32)
    x, h = torch.randn(5, 24), torch.randn(5, 32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with torch.no_grad():
            fast = cell(x, h)
        assert len(calls) == 1
        slow = cell(x, h)  # autograd on: PyTorch ops
    assert len(calls) == 1
    torch.testing.assert_close(fast, slow.detach(), atol=2e-6, rtol=1e-5)


def test_sampler_matches_inverse_cdf_sampling():
    g = torch.Generator().manual_seed(0)
    logits = (torch.randn(500, 32, 32, generator=g) * 2).bfloat16()
    u = torch.rand(500, 32, generator=g)
    u[0, :4] = torch.tensor([0.0, 1e-9, 0.99999994, 0.5])  # edges of [0, 1)
    with torch.no_grad():
        got = fused.sample_onehot_bf16(logits, u)
    want = sample_onehot(logits, u).flatten(1)
    assert got.dtype == torch.bfloat16 and got.shape == (500, 1024)
    assert bool((got.float().view(500, 32, 32).sum(-1) == 1).all())
    # same class except where u lies within a float32 rounding of a CDF step
    differ = (got.float() != want).view(500, 32, 32).any(-1)
    assert int(differ.sum()) <= 2, int(differ.sum())
    # the sampled frequencies follow softmax(logits)
    one = torch.tensor([[[0.0, 1.0, 2.0, -1.0]]]).bfloat16().expand(20000, 1, 4).contiguous()
    with torch.no_grad():
        freq = fused.sample_onehot_bf16(one, torch.rand(20000, 1, generator=g)).float().mean(0)
    torch.testing.assert_close(freq, torch.softmax(one[0, 0].float(), -1), atol=0.015, rtol=0)
    with pytest.raises(ValueError, match="uniforms"):
        with torch.no_grad():
            fused.sample_onehot_bf16(logits, u[:, :3])


def _rollout_start(seed: int, N: int = 40):
    """A bf16 test-preset agent and N random start states (h, z) with task labels."""
    cfg = apply_overrides(load_config("test"), ["run.precision=bf16"])
    agent = Agent(cfg, 4, 5, (64, 64, 3), seed=0)
    m = cfg.model
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(N, m.deter, generator=g)
    z = nn.functional.one_hot(torch.randint(0, m.classes, (N, m.stoch), generator=g),
                              m.classes).float().flatten(1)
    task = nn.functional.one_hot(torch.randint(0, 4, (N,), generator=g), 4).float()
    return agent, m, N, h, z, task


def test_imagination_with_and_without_the_rollout_kernels(monkeypatch):
    agent, m, N, h, z, task = _rollout_start(1)

    def run():
        with agent.precision.autocast():
            return imagine(agent.wm, agent.actor, h, z, task, 6,
                           torch.Generator().manual_seed(2), torch.bfloat16)

    calls = []
    real = fused.sample_index_bf16
    monkeypatch.setattr("mtd.model.rssm.sample_index_bf16",
                        lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)
    inp_fast, act_fast = run()
    assert len(calls) == 6
    monkeypatch.setattr(fused, "_AVAILABLE", False)
    inp_slow, act_slow = run()
    assert len(calls) == 6
    assert isinstance(inp_fast, OneHotStates) and isinstance(inp_slow, OneHotStates)
    inp_fast, inp_slow = inp_fast.full(), inp_slow.full()
    assert inp_fast.dtype == inp_slow.dtype == torch.bfloat16
    # The first step matches to bf16 rounding of h, so its samples agree but for a logit
    # within a rounding of a CDF step (1 of these 320 categoricals with this seed, 0 with
    # seeds 2-4); later the rollouts part (sampling is chaotic), so the rest agrees in
    # distribution: most actions and classes equal.
    D, Z = m.deter, m.stoch * m.classes
    torch.testing.assert_close(inp_fast[1, :, :D].float(), inp_slow[1, :, :D].float(),
                               atol=1e-2, rtol=1e-2)
    z1f, z1s = (x[1, :, D:D + Z].view(N, m.stoch, m.classes) for x in (inp_fast, inp_slow))
    assert (z1f != z1s).any(-1).float().mean().item() <= 0.02
    assert torch.equal(inp_fast[1, :, D + Z:], inp_slow[1, :, D + Z:])  # the task labels
    assert torch.equal(act_fast[0], act_slow[0])
    assert (act_fast == act_slow).float().mean().item() > 0.9
    zf = inp_fast[1:, :, D:D + m.stoch * m.classes].float()
    zs = inp_slow[1:, :, D:D + m.stoch * m.classes].float()
    assert (zf == zs).all(-1).float().mean().item() > 0.5 and (zf == zs).float().mean() > 0.9


def test_imagination_multiplies_with_packed_weights_under_bf16(monkeypatch):
    """The actor's and the GRU's weights are packed once per rollout (nets.PackedLinear); the
    rollout is the same as with the plain products (the same oneDNN kernels, so here equal
    to the bit), and float32 rollouts do not pack."""
    from mtd.model import nets

    agent, m, N, h, z, task = _rollout_start(3)
    monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)  # the one-hot states at this size too
    packs = []
    real = nets.PackedLinear.__init__
    monkeypatch.setattr(nets.PackedLinear, "__init__",
                        lambda self, layer, rows: packs.append(rows) or real(self, layer, rows))

    def run(precision, packing):
        monkeypatch.setattr(nets, "_PACKING", packing)
        with torch.no_grad(), precision.autocast():
            return imagine(agent.wm, agent.actor, h, z, task, 6,
                           torch.Generator().manual_seed(2), precision.dtype or torch.float32)

    inp_p, act_p = run(agent.precision, True)
    # the actor's layers after the first (a OneHotLinear) and its output, the GRU
    assert packs == [N] * (m.mlp_layers + 1)
    inp_q, act_q = run(agent.precision, False)
    assert len(packs) == m.mlp_layers + 1
    torch.testing.assert_close(inp_p.full().float(), inp_q.full().float(), atol=2e-2,
                               rtol=2e-2)
    assert (act_p == act_q).float().mean().item() > 0.9
    fp32 = Agent(apply_overrides(load_config("test"), ["run.precision=fp32"]), 4, 5,
                 (64, 64, 3), seed=0).precision
    run(fp32, True)
    assert len(packs) == m.mlp_layers + 1  # no autocast: plain float32 products
    monkeypatch.setenv("MTD_ONEHOT_GATHER", "0")  # the one-hot states as one tensor
    run(agent.precision, True)
    assert packs[m.mlp_layers + 1:] == [N] * (m.mlp_layers + 2)  # every actor layer, the GRU
