"""The hand-differentiated posterior loop (mtd.model.observe_loop) against the reference loop
of PyTorch ops in RSSM.observe: outputs and every gradient, float32 and bf16, sampled and
modes, with resets inside the windows; where it applies and where it does not."""

import pytest
import torch

from mtd.model import observe_loop
from mtd.model.nets import init_weights
from mtd.model.rssm import RSSM

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

B, L, D, S, C, E, K, A = 4, 12, 64, 8, 8, 48, 5, 7


def _rssm(act="elu", norm="layer"):
    torch.manual_seed(0)
    r = RSSM(D, D, S, C, E, K, A, act=act, norm=norm)
    init_weights(r)
    r.reset_split()
    with torch.no_grad():  # away from the init's unit LayerNorm scales and zero biases
        for name, p in r.named_parameters():
            if "norm" in name or "bias" in name:
                p.add_(0.2 * torch.randn_like(p))
    return r


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    is_first = torch.zeros(B, L, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 5] = is_first[3, 9] = True  # resets inside two windows
    return dict(embed=torch.randn(B, L, E, generator=g, requires_grad=True),
                action=torch.randint(0, A, (B, L), generator=g), is_first=is_first,
                task=torch.nn.functional.one_hot(torch.randint(0, K, (B, L), generator=g),
                                                 K).float(),
                noise=torch.rand(L, B, S, generator=g),
                out_grads=(torch.randn(B, L, D, generator=g), torch.randn(B, L, S * C, generator=g),
                           torch.randn(B, L, S, C, generator=g)))


def _run(r, x, fused, bf16, modes=False, use=(True, True, True), monkeypatch=None):
    monkeypatch.setattr(observe_loop, "_ENABLED", fused)
    r.zero_grad(set_to_none=True)
    x["embed"].grad = None
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = r.observe(x["embed"], x["action"], x["is_first"], x["task"],
                        None if modes else x["noise"])
    loss = sum((o.float() * g).sum() for o, g, u in zip(out, x["out_grads"], use) if u)
    loss.backward()
    res = {"h": out[0].detach(), "z": out[1].detach(), "logits": out[2].detach().float(),
           "embed": x["embed"].grad.clone()}
    res.update({n: p.grad.clone() for n, p in r.named_parameters() if p.grad is not None})
    return res, out


def test_malformed_noise_is_refused_and_an_empty_batch_has_gradients(monkeypatch):
    """The fused loop read noise[t, r, s] from whatever it was given: (1, B, S) read past the
    array, (B, L, S) and (L, B, 1) gave finite z from the wrong uniforms (the reference loop
    raises on each). Its backward failed on B = 0 (a reshape of 0 elements with -1)."""
    r, x = _rssm(), _inputs()
    monkeypatch.setattr(observe_loop, "_ENABLED", True)
    for shape in ((1, B, S), (B, L, S), (L, B, 1), (L, B, S, 1)):
        with pytest.raises(ValueError, match=r"noise must be \(L, B, stoch\)"):
            r.observe(x["embed"], x["action"], x["is_first"], x["task"], torch.rand(shape))
    empty = {k: v[:0] if k != "noise" else v[:, :0] for k, v in x.items() if k != "out_grads"}
    empty["embed"] = empty["embed"].detach().requires_grad_()
    for fused_loop in (True, False):
        monkeypatch.setattr(observe_loop, "_ENABLED", fused_loop)
        r.zero_grad(set_to_none=True)
        out = r.observe(empty["embed"], empty["action"], empty["is_first"], empty["task"],
                        empty["noise"])
        sum(o.float().sum() for o in out).backward()
        assert out[0].shape == (0, L, D) and empty["embed"].grad.shape == (0, L, E)
        assert r.gru.linear.weight.grad is not None and not r.gru.linear.weight.grad.any()


def _rel(a, b):
    return ((a - b).norm() / a.norm().clamp_min(1e-12)).item()


@pytest.mark.parametrize("modes", [False, True])
def test_float32_loop_matches_the_reference_and_its_gradients(modes, monkeypatch):
    r, x = _rssm(), _inputs()
    want, _ = _run(r, x, False, False, modes, monkeypatch=monkeypatch)
    got, out = _run(r, x, True, False, modes, monkeypatch=monkeypatch)
    assert out[0].grad_fn is not None and "Observe" in type(out[0].grad_fn).__name__
    assert set(got) == set(want) and len(want) == 21  # 17 parameters (not the prior), embed, h z l
    for key in want:
        assert _rel(want[key], got[key]) < 2e-5, key
    # z is one-hot in value (the straight-through sum as the reference rounds it)
    assert torch.equal(got["z"].round(), want["z"].round())
    assert got["z"].round().sum(-1).eq(S).all()


def test_bf16_loop_agrees_within_bf16_rounding(monkeypatch):
    r, x = _rssm(), _inputs(1)
    want, _ = _run(r, x, False, True, monkeypatch=monkeypatch)
    got, out = _run(r, x, True, True, monkeypatch=monkeypatch)
    assert out[0].dtype == out[1].dtype == torch.float32 and out[2].dtype == torch.bfloat16
    worst = max(_rel(want[k], got[k]) for k in want)
    assert worst < 3e-2, worst
    # the sampled classes agree (the same uniforms; near-ties of the CDF aside)
    same = (got["z"].round() == want["z"].round()).float().mean().item()
    assert same > 0.99


def test_unused_outputs_and_resets(monkeypatch):
    """Gradients through h and the logits only (z's gradient is None in the backward), and a
    reset really cuts the dependence on the steps before it."""
    r, x = _rssm(), _inputs(2)
    want, _ = _run(r, x, False, False, use=(True, False, True), monkeypatch=monkeypatch)
    got, _ = _run(r, x, True, False, use=(True, False, True), monkeypatch=monkeypatch)
    for key in want:
        assert _rel(want[key], got[key]) < 2e-5, key
    # window 1 resets at step 5: its embeddings before step 5 do not affect h from step 5 on
    monkeypatch.setattr(observe_loop, "_ENABLED", True)
    embed = x["embed"].detach().clone().requires_grad_(True)
    h, _, _ = r.observe(embed, x["action"], x["is_first"], x["task"], x["noise"])
    h[1, 5:].sum().backward()
    assert embed.grad[1, :5].abs().max().item() == 0.0
    assert embed.grad[1, 5:].abs().max().item() > 0.0


def test_where_it_applies(monkeypatch):
    monkeypatch.setattr(observe_loop, "_ENABLED", True)
    r, x = _rssm(), _inputs()
    e = x["embed"]
    assert observe_loop.applies(r, e, torch.float32)
    assert observe_loop.applies(r, e, torch.bfloat16)
    assert not observe_loop.applies(r, e, torch.float16)
    assert not observe_loop.applies(_rssm(act="relu"), e, torch.float32)
    assert not observe_loop.applies(_rssm(norm="none"), e, torch.float32)
    monkeypatch.setattr(observe_loop, "_ENABLED", False)
    assert not observe_loop.applies(r, e, torch.float32)
    # without autograd (acting-style calls, metrics) the reference loop runs
    monkeypatch.setattr(observe_loop, "_ENABLED", True)
    with torch.no_grad():
        h, _, _ = r.observe(e, x["action"], x["is_first"], x["task"], x["noise"])
    assert h.grad_fn is None


def test_switch_from_the_environment(monkeypatch):
    monkeypatch.setattr(observe_loop, "_ENABLED", None)
    monkeypatch.setenv("MTD_FUSED_LOOP", "0")
    assert not observe_loop.enabled()
    monkeypatch.setattr(observe_loop, "_ENABLED", None)
    monkeypatch.setenv("MTD_FUSED_LOOP", "1")
    assert observe_loop.enabled()
