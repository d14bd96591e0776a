"""mtd.model.fused: LayerNorm + ELU on bf16 CPU activations, against a float64 reference;
float32 LayerNorm for the rest; the bf16 networks' LayerNorm gradients against float32."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mtd.model import fused
from mtd.model.nets import LN_EPS, Encoder, LayerNorm, MLP
from mtd.model.precision import cpu_has_bf16

try:
    from model_helpers import fresh_python
except ImportError:  # tests imported as a package
    from tests.model_helpers import fresh_python

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _reference(x, w, b, dy):
    """float64 LayerNorm + ELU on the bf16 values: output and gradients."""
    x64 = x.detach().double().requires_grad_()
    w64, b64 = w.detach().double().requires_grad_(), b.detach().double().requires_grad_()
    y = F.elu(F.layer_norm(x64, x.shape[-1:], w64, b64, LN_EPS))
    y.backward(dy.double())
    return y.detach(), x64.grad, w64.grad, b64.grad


def _rel(a, ref):
    return float((a.double() - ref).norm() / ref.norm())


def _inputs(rows, C, seed=0, scale=3.0, shift=0.5):
    g = torch.Generator().manual_seed(seed)
    x = (torch.randn(rows, C, generator=g) * scale + shift).bfloat16().requires_grad_()
    w = (torch.rand(C, generator=g) + 0.5).requires_grad_()
    b = (torch.randn(C, generator=g) * 0.5).requires_grad_()
    dy = torch.randn(rows, C, generator=g).bfloat16()
    return x, w, b, dy


@pytest.mark.parametrize("rows,C", [(1000, 48), (300, 16), (257, 400), (129, 1024)])
def test_ln_elu_matches_float64_to_bf16_rounding(rows, C):
    x, w, b, dy = _inputs(rows, C)
    y = fused.ln_elu(x, w, b, LN_EPS)
    y.backward(dy)
    ry, rdx, rdw, rdb = _reference(x, w, b, dy)
    assert y.dtype == torch.bfloat16 and x.grad.dtype == torch.bfloat16
    assert w.grad.dtype == b.grad.dtype == torch.float32
    # one bf16 rounding of each output (at most half a step, 2^-8 relative) beyond float32
    # arithmetic (absolute 1e-5 where the affine map cancels to near zero)
    err = (y.detach().double() - ry).abs()
    assert bool((err <= 2.0 ** -8 * ry.abs() + 1e-5).all()), float((err / ry.abs()).max())
    assert _rel(x.grad, rdx) < 4e-3
    assert _rel(w.grad, rdw) < 1e-5 and _rel(b.grad, rdb) < 1e-5


def test_parameter_gradients_stay_float32_accurate_over_many_rows():
    # 200k rows: PyTorch's bf16 LayerNorm backward is ~30 % off here (module docstring)
    x, w, b, dy = _inputs(200_000, 48, seed=1)
    fused.ln_elu(x, w, b, LN_EPS).backward(dy)
    _, _, rdw, rdb = _reference(x, w, b, dy)
    assert _rel(w.grad, rdw) < 1e-5 and _rel(b.grad, rdb) < 1e-5


def test_elu_keeps_relative_accuracy_for_small_negative_inputs():
    # rows whose normalised values are tiny negatives, exp(t) - 1 would cancel
    t = -torch.logspace(-6, 1, 4096).double()
    x = torch.stack([t, -t], 1).repeat(1, 8).bfloat16()  # mean 0 per row
    w, b = torch.full((16,), 1.0), torch.zeros(16)
    y = fused.ln_elu(x, w, b, 0.0).double()
    ref = F.elu(F.layer_norm(x.double(), (16,), w.double(), b.double(), 0.0))
    neg = ref < 0
    assert neg.sum() > 1000
    assert float(((y - ref).abs() / ref.abs())[neg].max()) < 4e-3


def test_nan_propagates_and_inf_gives_nan():
    x, w, b, dy = _inputs(300, 48)
    x = x.detach().clone()
    x[5, 3] = float("nan")
    x[7, 0] = float("inf")
    x.requires_grad_()
    y = fused.ln_elu(x, w, b, LN_EPS)
    y.backward(dy)
    assert torch.isnan(y[5]).all() and torch.isnan(y[7]).all()
    assert torch.isfinite(y[[0, 1, 2, 6, 8]]).all()
    assert torch.isnan(x.grad[5]).all() and torch.isfinite(x.grad[0]).all()


def test_ln_elu_refuses_what_it_cannot_take():
    w, b = torch.ones(8), torch.zeros(8)
    with pytest.raises(ValueError, match="contiguous bf16 CPU tensor"):
        fused.ln_elu(torch.randn(4, 8), w, b, 1e-3)
    with pytest.raises(ValueError, match="contiguous bf16 CPU tensor"):
        fused.ln_elu(torch.randn(8, 4).bfloat16().t(), w, b, 1e-3)
    with pytest.raises(ValueError, match=r"float32 CPU weight of shape \(8,\)"):
        fused.ln_elu(torch.randn(4, 8).bfloat16(), w.bfloat16(), b, 1e-3)
    with pytest.raises(ValueError, match=r"float32 CPU bias of shape \(8,\)"):
        fused.ln_elu(torch.randn(4, 8).bfloat16(), w, torch.zeros(9), 1e-3)


def _counting(monkeypatch):
    calls = []
    real = fused.ln_elu
    monkeypatch.setattr(fused, "ln_elu", lambda *a: calls.append(a[0].shape) or real(*a))
    return calls


def test_norm_act_takes_the_kernel_only_where_it_applies(monkeypatch):
    calls = _counting(monkeypatch)
    norm, elu = LayerNorm(48, eps=LN_EPS), nn.ELU()
    big = torch.randn(fused.MIN_ELEMENTS // 48 + 1, 48)
    # float32: plain PyTorch, bit for bit
    assert torch.equal(fused.norm_act(norm, elu, big), elu(F.layer_norm(big, (48,), None, None,
                                                                         LN_EPS)))
    fused.norm_act(norm, nn.ReLU(), big.bfloat16())  # other activation
    fused.norm_act(norm, elu, big.bfloat16()[:100])  # below MIN_ELEMENTS
    fused.norm_act(norm, elu, big.bfloat16().t().contiguous().t())  # not row-contiguous
    assert calls == []
    out = fused.norm_act(norm, elu, big.bfloat16())
    assert calls == [big.shape] and out.dtype == torch.bfloat16
    monkeypatch.setattr(fused, "_AVAILABLE", False)  # MTD_FUSED_NORM=0
    out = fused.norm_act(norm, elu, big.bfloat16())
    assert len(calls) == 1 and out.dtype == torch.float32  # the float32 LayerNorm


def test_fused_available_reads_the_environment(monkeypatch):
    for value, want in (("0", False), ("no", False), ("1", True)):
        monkeypatch.setenv("MTD_FUSED_NORM", value)
        monkeypatch.setattr(fused, "_AVAILABLE", None)
        assert fused.fused_available() is want


def test_layer_norm_module_runs_16_bit_cpu_inputs_in_float32():
    norm = LayerNorm(400, eps=LN_EPS)
    x, w, b, dy = _inputs(20_000, 400, seed=2)
    with torch.no_grad():
        norm.weight.copy_(w)
        norm.bias.copy_(b)
    with torch.autocast("cpu", torch.bfloat16):
        y = norm(x)
    assert y.dtype == torch.float32
    y.backward(dy.float())
    x64 = x.detach().double().requires_grad_()
    w64, b64 = w.detach().double().requires_grad_(), b.detach().double().requires_grad_()
    F.layer_norm(x64, (400,), w64, b64, LN_EPS).backward(dy.double())
    assert _rel(norm.weight.grad, w64.grad) < 1e-5 and _rel(norm.bias.grad, b64.grad) < 1e-5


def _param_grads(module, x, dy, precision):
    module.zero_grad(set_to_none=True)
    with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"):
        out = module(x)
    out.float().backward(dy)
    return {n: p.grad.clone() for n, p in module.named_parameters()}


@pytest.mark.skipif(not cpu_has_bf16(), reason="no bf16 matrix instructions on this CPU")
@pytest.mark.parametrize("min_elements", [fused.MIN_ELEMENTS, 1 << 40])  # kernel / float32 LN
def test_bf16_networks_layer_norm_gradients_agree_with_float32(monkeypatch, min_elements):
    # the quantity the fix is about: LayerNorm weight and bias gradients of a bf16 encoder
    # and MLP against the same modules in float32, same input and output gradient
    monkeypatch.setattr(fused, "MIN_ELEMENTS", min_elements)
    torch.manual_seed(0)
    enc = Encoder((64, 64, 3), 8, [4, 4, 4, 4]).to(memory_format=torch.channels_last)
    mlp = MLP(64, 8, 2, 400)
    images = (torch.rand(96, 3, 64, 64) - 0.5).contiguous(memory_format=torch.channels_last)
    feats = torch.randn(4096, 64)
    for module, x, out in ((enc, images, enc.out_dim), (mlp, feats, 8)):
        dy = torch.randn(x.shape[0], out)
        ref = _param_grads(module, x, dy, "fp32")
        got = _param_grads(module, x, dy, "bf16")
        norms = [f"{name}.{p}" for name, m in module.named_modules()
                 if isinstance(m, nn.LayerNorm) for p in ("weight", "bias")]
        assert len(norms) == (8 if module is enc else 4)
        worst = max(_rel(got[n], ref[n].double()) for n in norms)
        print(type(module).__name__, min_elements, f"worst LayerNorm gradient error {worst:.2e}")
        assert worst < 0.03, (type(module).__name__, worst)


def test_ln_elu_with_a_pre_bias_matches_float64():
    # ELU(LN(x + pre)): pre is the bias of the layer before, added in float32; its gradient
    # is the float32 column sum of the input gradient
    x, w, b, dy = _inputs(3000, 48, seed=2)
    pre = (torch.randn(48, generator=torch.Generator().manual_seed(3)) * 2).requires_grad_()
    y = fused.ln_elu(x, w, b, LN_EPS, pre)
    y.backward(dy)
    x64 = x.detach().double().requires_grad_()
    p64 = pre.detach().double().requires_grad_()
    w64, b64 = w.detach().double().requires_grad_(), b.detach().double().requires_grad_()
    ry = F.elu(F.layer_norm(x64 + p64, (48,), w64, b64, LN_EPS))
    ry.backward(dy.double())
    err = (y.detach().double() - ry.detach()).abs()
    assert bool((err <= 2.0 ** -8 * ry.detach().abs() + 1e-5).all())
    assert pre.grad.dtype == torch.float32 and pre.grad.shape == (48,)
    assert _rel(pre.grad, p64.grad) < 1e-5  # summed in float32 before the bf16 rounding
    assert _rel(x.grad, x64.grad) < 4e-3
    assert _rel(w.grad, w64.grad) < 1e-5 and _rel(b.grad, b64.grad) < 1e-5
    with pytest.raises(ValueError, match=r"float32 CPU pre of shape \(48,\)"):
        fused.ln_elu(x.detach(), w, b, LN_EPS, torch.zeros(47))


@pytest.mark.skipif(not cpu_has_bf16(), reason="no bf16 matrix instructions on this CPU")
def test_decoder_leaves_transposed_convolution_biases_to_the_fused_norm(monkeypatch):
    """Under bf16 the decoder's transposed convolutions run without their bias and the fused
    LayerNorm + ELU adds it: the same function and gradients as with the bias in the
    convolution (to bf16 rounding), and no separate bias sum in the backward."""
    from mtd.model import nets

    torch.manual_seed(0)
    dec = nets.Decoder(64, (64, 64, 3), 8, [5, 5, 6, 6])
    nets.init_weights(dec)
    dec.channels_last = True  # as the fast path runs it
    nets.set_conv_memory_format(torch.channels_last, dec)
    with torch.no_grad():
        for name, p in dec.named_parameters():
            if "bias" in name:
                p.add_(0.5 * torch.randn_like(p))
    feat, dy = torch.randn(128, 64), torch.randn(128, 3, 64, 64)

    def run(fold):
        monkeypatch.setattr(nets, "FOLD_BIAS", fold)
        return _param_grads(dec, feat, dy, "bf16")

    calls = []
    real = fused.ln_elu
    monkeypatch.setattr(fused, "ln_elu", lambda *a: calls.append(a[4] is not None) or real(*a))
    plain = run(False)
    assert calls == [True, False, False]  # the first layer's per-channel bias always
    calls.clear()
    folded = run(True)
    assert calls == [True, True, True]  # and the two inner transposed convolutions' biases
    ref = _param_grads(dec, feat, dy, "fp32")
    for name in ref:  # both as close to float32 as each other (bf16 rounding)
        assert _rel(folded[name], ref[name].double()) < 0.03, name
        assert _rel(plain[name], ref[name].double()) < 0.03, name
    for name in ("first_bias", "net.2.bias", "net.5.bias"):  # the biases in the norm
        assert _rel(folded[name], plain[name].double()) < 0.02, name
    # where the kernel does not take the tensor after all, norm_act adds the bias itself
    monkeypatch.setattr(fused, "MIN_ELEMENTS", 1 << 40)
    calls.clear()
    unfused = run(True)
    assert calls == []
    for name in ref:
        assert _rel(unfused[name], ref[name].double()) < 0.03, name


@pytest.mark.parametrize("threads", [1, 2])
def test_kernels_leave_torch_thread_count_alone(threads):
    """The first numba kernel starts numba's OpenMP pool, which set OpenMP's thread count (what
    torch and oneDNN use) to all cores: a one-thread learner then ran on two. In a fresh
    interpreter, the count set before stays, and numba's kernels use it too."""
    code = (
        "import torch, mtd, numba\n"
        f"torch.set_num_threads({threads})\n"
        "from mtd.model import fused\n"
        "x = torch.randn(100_000, 64).bfloat16()\n"
        "fused.ln_elu(x, torch.ones(64), torch.zeros(64), 1e-3)\n"
        "print(torch.get_num_threads(), numba.get_num_threads(),\n"
        "      numba.config.NUMBA_NUM_THREADS)\n")
    torch_threads, numba_threads, numba_max = map(int, fresh_python(code).split())
    assert torch_threads == threads
    assert numba_threads == min(threads, numba_max)
