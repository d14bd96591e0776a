"""Linear layers on one-hot inputs (mtd.model.nets.OneHotLinear, the kernels of
mtd.model.onehot_kernels) against the same layers on the one-hot tensor, and the imagination
that keeps its states that way (mtd.model.behavior, docs/model.md item 28)."""

import pytest
import torch
from torch import nn

from mtd.config import apply_overrides, load_config
from mtd.model import Agent, fused
from mtd.model.behavior import imagine, onehot_index
from mtd.model.nets import MLP, OneHotLinear, OneHotStates

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

D, S, C, K = 10, 4, 3, 5


def _states(lead=(3, 6), seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    dense = torch.randn(*lead, D + K, generator=g)
    dense[..., D:] = torch.eye(K)[torch.randint(0, K, lead, generator=g)]
    index = torch.randint(0, C, (*lead, S), generator=g, dtype=torch.int32)
    return OneHotStates(dense.to(dtype), index, D, C)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_gather_add_and_scatter_rows_equal_products_with_the_one_hot(dtype):
    g = torch.Generator().manual_seed(1)
    R, O = 777, 37  # rows not a multiple of the kernels' blocks
    index = torch.randint(0, C, (R, S), generator=g, dtype=torch.int32)
    onehot = nn.functional.one_hot(index.long(), C).float().flatten(1)  # (R, S C)
    wz = torch.randn(S * C, O, generator=g)
    base = torch.randn(R, O, generator=g).to(dtype)
    got = fused.gather_add(base.clone(), index, wz)
    want = base.float() + onehot @ wz
    assert got.dtype == dtype
    tol = 1e-5 if dtype == torch.float32 else 8e-3  # one bf16 rounding of the float32 sum
    torch.testing.assert_close(got.float(), want, atol=tol, rtol=tol)
    grad = torch.randn(R, O, generator=g).to(dtype)
    rows = fused.scatter_rows(grad, index, S * C)
    assert rows.dtype == torch.float32 and rows.shape == (S * C, O)
    torch.testing.assert_close(rows, onehot.t() @ grad.float(), atol=1e-4, rtol=1e-5)
    # the same bits at one and two threads (rows added in order; one row per work item)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert torch.equal(fused.scatter_rows(grad, index, S * C), rows)
        assert torch.equal(fused.gather_add(base.clone(), index, wz), got)
    finally:
        torch.set_num_threads(threads)


def test_gather_add_refuses_bad_inputs_and_leaves_the_output_alone():
    out = torch.zeros(4, 6)
    index = torch.zeros(4, S, dtype=torch.int32)
    wz = torch.ones(S * C, 6)
    index[2, 1] = C  # a class past the block
    with pytest.raises(ValueError, match=rf"indices must lie in \[0, {C}\), got \[0, {C}\]"):
        fused.gather_add(out, index, wz)
    assert bool((out == 0).all())
    with pytest.raises(ValueError, match="int32 indices"):
        fused.gather_add(out, index.long(), wz)
    with pytest.raises(ValueError, match="float32 weight rows"):
        fused.gather_add(out, index.clamp(max=0), wz.double())
    with pytest.raises(ValueError, match="bf16/float32"):
        fused.scatter_rows(torch.zeros(4, 6, dtype=torch.float16), index.clamp(max=0), S * C)


@pytest.mark.parametrize("layers", [0, 2])
@pytest.mark.parametrize("prefix", [False, True])  # the heads read [h, z] of [h, z, tau]
def test_mlp_on_one_hot_states_equals_the_mlp_on_the_tensor(layers, prefix):
    torch.manual_seed(0)
    width = D + S * C if prefix else None
    mlp = MLP(D + S * C + (0 if prefix else K), 7, layers, 16)
    states = _states()
    full = states.full()
    assert full.shape == states.shape == (3, 6, D + S * C + K)
    x = full[..., :width] if prefix else full
    want = mlp(x)
    g = torch.randn_like(want)
    want.backward(g)
    want_grads = [p.grad.clone() for p in mlp.parameters()]
    mlp.zero_grad()
    got = mlp.on_onehot(states, width)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    got.backward(g)
    for p, w in zip(mlp.parameters(), want_grads):
        torch.testing.assert_close(p.grad, w, atol=1e-5, rtol=1e-5)
    # bf16 states under autocast: bf16 output, float32 gradients within 2 %
    mlp.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        gotb = mlp.on_onehot(_states(dtype=torch.bfloat16), width)
    assert gotb.dtype == torch.bfloat16
    assert ((gotb.float() - want).norm() / want.norm()).item() < 2e-2
    gotb.float().backward(g)
    for p, w in zip(mlp.parameters(), want_grads):
        assert p.grad.dtype == torch.float32
        assert ((p.grad - w).norm() / w.norm()).item() < 2e-2
    with torch.no_grad():  # a rollout's function, without autograd
        step = mlp.on_onehot(states[0], width, rows=6)
        torch.testing.assert_close(step(states[1]), want[1].detach(), atol=1e-5, rtol=1e-5)


def test_one_hot_linear_with_no_dense_columns_and_gather_add_with_no_block():
    """States that are only the one-hot block (no dense part: OneHotStates takes them) failed
    at reshape(-1, 0); gather_add with S = 0 raised ZeroDivisionError inside numba."""
    torch.manual_seed(2)
    index = torch.randint(0, C, (7, S), dtype=torch.int32)
    states = OneHotStates(torch.zeros(7, 0), index, 0, C)
    lin = nn.Linear(S * C, 5)
    got = OneHotLinear(lin, 0, S * C, states.width, torch.float32)(states)
    torch.testing.assert_close(got, lin(states.full()), atol=1e-5, rtol=1e-5)
    from mtd.model import fused

    if fused.onehot_fusable(torch.zeros(2, 3)):
        with pytest.raises(ValueError, match="int32 indices \\(R, S\\)"):
            fused.gather_add(torch.zeros(3, 4), torch.zeros(3, 0, dtype=torch.int32),
                             torch.zeros(0, 4))


@pytest.mark.parametrize("at,n_in,bias", [
    (0, S * C + 6, True),  # the block first, the layer reads dense columns after it
    (D, D + S * C + 2, False),  # a prefix into the columns after the block, no bias
])
def test_one_hot_linear_layouts_equal_nn_linear_with_gradients(at, n_in, bias):
    torch.manual_seed(1)
    dense = torch.randn(9, D + K)
    index = torch.randint(0, C, (9, S), dtype=torch.int32)
    states = OneHotStates(dense, index, at, C)
    lin = nn.Linear(n_in, 6, bias=bias)
    want = lin(states.full()[:, :n_in])
    g = torch.randn_like(want)
    want.backward(g)
    want_grads = [p.grad.clone() for p in lin.parameters()]
    lin.zero_grad()
    got = OneHotLinear(lin, at, S * C, states.width, torch.float32)(states)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    got.backward(g)
    for p, w in zip(lin.parameters(), want_grads):
        torch.testing.assert_close(p.grad, w, atol=1e-5, rtol=1e-5)
    if bias:  # a frozen weight: the bias still gets its gradient
        lin.weight.requires_grad_(False)
        lin.weight.grad = None
        lin.bias.grad = None
        OneHotLinear(lin, at, S * C, states.width, torch.float32)(states).backward(g)
        assert lin.weight.grad is None
        torch.testing.assert_close(lin.bias.grad, want_grads[1], atol=1e-5, rtol=1e-5)


def test_one_hot_layers_refuse_an_input_gradient_and_a_width_mismatch():
    mlp = MLP(D + S * C + K, 3, 1, 8)
    states = _states()
    grad_states = OneHotStates(states.dense.requires_grad_(), states.index, D, C)
    with pytest.raises(ValueError, match="no gradient; detach the states"):
        mlp.on_onehot(grad_states)
    with pytest.raises(ValueError, match=r"reads 27 inputs, not 20 of the states' 27"):
        mlp.on_onehot(_states(), 20)


def test_networks_other_than_a_plain_mlp_keep_the_tensor(monkeypatch):
    """A subclass may override forward: the rollout keeps the tensor for such an actor, and
    the heads on one-hot states give any other network the one-hot tensor."""
    from mtd.model import behavior

    class Doubled(MLP):
        def forward(self, x):
            return 2 * super().forward(x)

    monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)
    agent, h, z, task = _start("fp32")
    actor = Doubled(agent.actor.body[0].in_features, 5, 1, 8)
    assert not behavior.onehot_applies(agent.wm, actor, h, torch.float32, None)
    assert behavior.onehot_applies(agent.wm, agent.actor, h, torch.float32, None)
    states = _states()
    net = Doubled(D + S * C + K, 5, 1, 8)
    with torch.no_grad():
        torch.testing.assert_close(behavior._heads(net, states), net(states.full()))


def test_one_hot_states_slice_and_refuse_a_bad_layout():
    states = _states()
    part = states[1:]
    assert part.dense.shape == (2, 6, D + K) and part.index.shape == (2, 6, S)
    assert torch.equal(part.full(), states.full()[1:])
    full = states.full()
    assert torch.equal(full[..., D:D + S * C].view(3, 6, S, C).argmax(-1).int(), states.index)
    with pytest.raises(ValueError, match="int32 index"):
        OneHotStates(states.dense, states.index.long(), D, C)
    with pytest.raises(ValueError, match="at"):
        OneHotStates(states.dense, states.index, D + K + 1, C)
    with pytest.raises(ValueError, match="a layer of 9 inputs cannot read"):
        OneHotLinear(nn.Linear(9, 4), D, S * C, D + S * C + K, torch.float32)


def test_onehot_index_takes_straight_through_samples_and_refuses_the_rest():
    probs = torch.softmax(torch.randn(5, S, C), -1)
    onehot = nn.functional.one_hot(torch.randint(0, C, (5, S)), C).float()
    z = (onehot + probs - probs).flatten(1)  # 1 to within a float32 rounding
    assert torch.equal(onehot_index(z, C), onehot.argmax(-1).int())
    assert onehot_index(probs.flatten(1), C) is None


def _start(precision: str, N: int = 40):
    cfg = apply_overrides(load_config("test"), [f"run.precision={precision}"])
    agent = Agent(cfg, 4, 5, (64, 64, 3), seed=0)
    m = cfg.model
    g = torch.Generator().manual_seed(5)
    h = torch.randn(N, m.deter, generator=g)
    z = nn.functional.one_hot(torch.randint(0, m.classes, (N, m.stoch), generator=g),
                              m.classes).float().flatten(1)
    task = nn.functional.one_hot(torch.randint(0, 4, (N,), generator=g), 4).float()
    return agent, h, z, task


def test_imagination_keeps_one_hot_states_and_equals_the_tensor_rollout(monkeypatch):
    """float32: the same actions and states to float32 rounding as the rollout on the one-hot
    tensor (``MTD_ONEHOT_GATHER=0``); a z that is not one-hot takes that rollout too."""
    agent, h, z, task = _start("fp32")
    assert 40 * agent.wm.rssm.zdim < fused.MIN_ELEMENTS
    states, _ = imagine(agent.wm, agent.actor, h, z, task, 2, None, torch.float32)
    assert isinstance(states, torch.Tensor)  # small: the tensor rollout
    monkeypatch.setattr(fused, "MIN_ELEMENTS", 0)

    def run(z):
        return imagine(agent.wm, agent.actor, h, z, task, 6, torch.Generator().manual_seed(2),
                       torch.float32)

    states, actions = run(z)
    assert isinstance(states, OneHotStates) and states.index.shape[:2] == (7, 40)
    monkeypatch.setenv("MTD_ONEHOT_GATHER", "0")
    tensor, actions_t = run(z)
    assert isinstance(tensor, torch.Tensor)
    assert torch.equal(actions, actions_t)
    torch.testing.assert_close(states.full(), tensor, atol=1e-5, rtol=1e-5)
    monkeypatch.delenv("MTD_ONEHOT_GATHER")
    soft = torch.softmax(torch.randn_like(z), -1)
    assert isinstance(run(soft)[0], torch.Tensor)
