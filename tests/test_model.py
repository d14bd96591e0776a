"""Networks and RSSM of mtd.model: shapes, dtypes, the task conditioning, gradients."""

import pytest
import torch

from mtd.model import observe_loop
from mtd.model.nets import MLP, Decoder, DeferredLinear, Encoder, GRUCell, init_weights
from mtd.model.precision import resolve_precision
from mtd.model.rssm import RSSM, sample_index, sample_onehot, uniform

try:
    from model_helpers import fresh_python, small_world_model
except ImportError:  # tests imported as a package
    from tests.model_helpers import fresh_python, small_world_model


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _rssm(seed=0, **kw):
    torch.manual_seed(seed)
    args = dict(deter=16, hidden=12, stoch=4, classes=5, embed=10, num_tasks=3, num_actions=6)
    args.update(kw)
    r = RSSM(**args)
    init_weights(r)
    r.reset_split()
    return r


def _inputs(B=3, L=7, K=3, A=6, E=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    embed = torch.randn(B, L, E, generator=g)
    action = torch.randint(0, A, (B, L), generator=g)
    first = torch.zeros(B, L, dtype=torch.bool)
    first[:, 0] = True
    first[1, 3] = True
    task = torch.eye(K)[torch.randint(0, K, (B,), generator=g)][:, None].expand(B, L, K)
    return embed, action, first, task


def test_the_gru_is_normalised_whatever_model_norm_says():
    """DreamerV2 builds ``GRUCell(deter, norm=True)`` whatever its RSSM's ``norm``; so do we,
    while ``norm: none`` drops the other LayerNorms."""
    for norm in ("layer", "none"):
        r = _rssm(norm=norm)
        assert isinstance(r.gru.norm, torch.nn.LayerNorm) and r.gru.norm.normalized_shape == (48,)
        assert isinstance(r.img_in_norm, torch.nn.LayerNorm) == (norm == "layer")
        assert isinstance(r.post_norm, torch.nn.LayerNorm) == (norm == "layer")


def test_dreamerv2_encoder_decoder_shapes():
    enc = Encoder((64, 64, 3), 48, (4, 4, 4, 4))
    assert enc.out_dim == 1536  # 2 x 2 x 384
    assert [m.out_channels for m in enc.modules() if isinstance(m, torch.nn.Conv2d)] == \
        [48, 96, 192, 384]
    x = torch.rand(2, 3, 64, 64) - 0.5
    assert enc(x).shape == (2, 1536)
    dec = Decoder(2048, (64, 64, 3), 48, (5, 5, 6, 6))
    assert dec.width == 1536 and dec.first.out_features == 5 * 5 * 192
    assert [m.out_channels for m in dec.modules()
            if isinstance(m, torch.nn.ConvTranspose2d)] == [96, 48, 3]
    assert dec(torch.randn(2, 2048)).shape == (2, 3, 64, 64)


@pytest.mark.parametrize("norm", ["layer", "none"])
def test_decoder_first_layer_is_the_transposed_convolution_on_1x1(norm):
    """The first layer is DreamerV2's ConvTranspose2d on the 1x1 input, bias included: one
    per channel (``first_bias``, 8 here, not 5 x 5 x 8). The whole decoder equals the
    stock-module version."""
    torch.manual_seed(0)
    dec = Decoder(6, (64, 64, 3), 2, (5, 5, 6, 6), norm=norm)
    init_weights(dec)
    assert dec.first.bias is None and dec.first_bias.shape == (8,)
    feat = torch.randn(3, 6)
    conv = torch.nn.ConvTranspose2d(dec.width, 2 * 2 ** 2, 5, stride=2)
    # weight[(i, j, o), c] of the linear layer == conv.weight[c, o, i, j]
    with torch.no_grad():
        dec.first_bias.normal_()
        conv.weight.copy_(dec.first.weight.view(5, 5, -1, dec.width).permute(3, 2, 0, 1))
        conv.bias.copy_(dec.first_bias)
    want = dec.net(conv(dec.linear(feat)[:, :, None, None]))
    torch.testing.assert_close(dec(feat), want, atol=1e-5, rtol=1e-5)


def test_image_size_must_fit_kernels():
    with pytest.raises(ValueError, match="decoder kernels"):
        Decoder(8, (32, 32, 3), 4, (5, 5, 6, 6))
    with pytest.raises(ValueError, match="too small"):
        Encoder((16, 16, 3), 4, (4, 4, 4, 4))
    enc = Encoder((32, 32, 3), 4, (4, 4, 4))
    dec = Decoder(8, (32, 32, 3), 4, (5, 6, 6))
    assert enc(torch.zeros(1, 3, 32, 32)).shape == (1, enc.out_dim)
    assert dec(torch.zeros(1, 8)).shape == (1, 3, 32, 32)


def test_mlp_and_gru_shapes():
    mlp = MLP(7, 3, layers=2, units=5)
    assert mlp(torch.randn(4, 6, 7)).shape == (4, 6, 3)
    gru = GRUCell(5, 8)
    h = gru(torch.randn(4, 5), torch.zeros(4, 8))
    assert h.shape == (4, 8) and h.dtype == torch.float32
    # update gate biased by -1: from h = 0, h' = sigmoid(u - 1) * cand stays small
    assert h.abs().max() < 1


def test_gru_state_stays_float32_under_bf16_autocast():
    gru = GRUCell(5, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        h = gru(torch.randn(4, 5), torch.zeros(4, 8))
    assert h.dtype == torch.float32


def test_observe_shapes_dtypes_and_straight_through():
    r = _rssm()
    embed, action, first, task = _inputs()
    noise = uniform((7, 3, 4), torch.Generator().manual_seed(1))
    h, z, logits = r.observe(embed, action, first, task, noise)
    assert h.shape == (3, 7, 16) and z.shape == (3, 7, 20) and logits.shape == (3, 7, 4, 5)
    assert h.dtype == z.dtype == torch.float32
    zz = z.detach().view(3, 7, 4, 5)
    assert torch.all(zz.sum(-1).round() == 1)  # one-hot forward values
    assert set(zz.round().unique().tolist()) <= {0.0, 1.0}
    assert z.requires_grad  # straight-through gradient
    prior = r.prior_logits(h)
    assert prior.shape == (3, 7, 4, 5)


def test_posterior_depends_on_task_prior_does_not():
    r = _rssm()
    embed, action, first, task = _inputs()
    other = torch.roll(task, 1, dims=-1)  # a different label for every window
    noise = uniform((7, 3, 4), torch.Generator().manual_seed(1))
    with torch.no_grad():
        h1, _, post1 = r.observe(embed, action, first, task, noise)
        prior1 = r.prior_logits(h1)
        h2, _, post2 = r.observe(embed, action, first, other, noise)
        # the posterior at the first step sees the same h (zero state) but another task
        assert not torch.allclose(post1[:, 0], post2[:, 0])
        # the task reaches h only through the posterior's z: h differs from step 1 on
        assert torch.equal(h1[:, 0], h2[:, 0]) and not torch.allclose(h1[:, 1:], h2[:, 1:])
        # the prior is a function of h alone: nothing of the last observe's task stays behind
        assert torch.equal(r.prior_logits(h1), prior1)
    import inspect
    assert list(inspect.signature(r.prior_logits).parameters) == ["h"]
    assert r.post_task.in_features == 3  # the posterior's task input
    assert r.prior_hidden.in_features == 16  # the prior's input is h only (deter)


def test_observe_resets_state_at_is_first():
    r = _rssm()
    embed, action, first, task = _inputs()
    noise = uniform((7, 3, 4), torch.Generator().manual_seed(1))
    with torch.no_grad():
        h, z, post = r.observe(embed, action, first, task, noise)
        # window 1 restarts at step 3: its steps 3.. equal a fresh sequence from step 3
        h2, _, post2 = r.observe(embed[1:2, 3:], action[1:2, 3:], first[1:2, 3:], task[1:2, 3:],
                                 noise[3:, 1:2])
    torch.testing.assert_close(h[1:2, 3:], h2)
    torch.testing.assert_close(post[1:2, 3:], post2)


@pytest.mark.parametrize("fused_loop", [False, True])
def test_every_window_starts_with_a_zero_state_and_action(fused_loop, monkeypatch):
    # DreamerV2 marks is_first[0] of every sampled sequence: a window from inside an episode
    # (is_first[0] False) starts like an episode start, its stored previous action unused
    monkeypatch.setattr(observe_loop, "_ENABLED", fused_loop)
    r = _rssm()
    embed, action, first, task = _inputs()
    noise = uniform((7, 3, 4), torch.Generator().manual_seed(1))
    inside = first.clone()
    inside[:, 0] = False
    other = action.clone()
    other[:, 0] = (action[:, 0] + 1) % 6
    embed.requires_grad_(True)  # autograd on: the fused loop where it applies
    h1, z1, p1 = r.observe(embed, action, first, task, noise)
    h2, z2, p2 = r.observe(embed, other, inside, task, noise)
    for a, b in ((h1, h2), (z1, z2), (p1, p2)):
        assert torch.equal(a.detach(), b.detach())
    # later actions still matter: action[t] led to step t
    other[:, 1] = (action[:, 1] + 1) % 6
    h3, _, _ = r.observe(embed, other, inside, task, noise)
    assert torch.equal(h3[:, 0].detach(), h1[:, 0].detach())
    assert not torch.allclose(h3[:, 1].detach(), h1[:, 1].detach())


def test_deferred_linear_gives_the_same_gradients_as_autograd(monkeypatch):
    # the reference loop of PyTorch ops (the fused loop is tested in test_observe_loop.py)
    monkeypatch.setattr(observe_loop, "_ENABLED", False)
    r = _rssm()
    embed, action, first, task = _inputs()
    embed.requires_grad_(True)
    noise = uniform((7, 3, 4), torch.Generator().manual_seed(1))

    def grads(defer):
        r.zero_grad()
        embed.grad = None
        if not defer:
            r.loop_linears = lambda dtype: {}
        h, z, logits = r.observe(embed, action, first, task, noise)
        if not defer:
            del r.loop_linears
        w = torch.linspace(-1, 1, z.shape[-1])
        (h.square().sum() + (z * w).sum() + logits.square().mean()).backward()
        return {n: p.grad.clone() for n, p in r.named_parameters() if p.grad is not None}, \
            embed.grad.clone()

    a, ea = grads(True)
    b, eb = grads(False)
    assert sorted(a) == sorted(b) and "gru.linear.weight" in a and "post_h.weight" in a
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ea, eb)


def test_deferred_linear_under_bf16():
    torch.manual_seed(0)
    lin = torch.nn.Linear(6, 4)
    x = torch.randn(5, 3, 6, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        d = DeferredLinear(lin, torch.bfloat16)
        out = torch.stack([d(x[:, t]) for t in range(3)])
    assert out.dtype == torch.bfloat16
    out.float().sum().backward()
    assert lin.weight.grad.dtype == torch.float32 and x.grad.dtype == torch.float32
    want = x.detach().sum((0, 1))  # d/dW sum(W x) = sum over rows of x, for every output
    torch.testing.assert_close(lin.weight.grad, want.expand(4, 6), atol=0.1, rtol=0.02)


def test_deferred_linear_packed_weights_equal_the_plain_products(monkeypatch):
    """bf16 loops of <= PACK_ROWS rows multiply with oneDNN-packed weights: the same outputs
    and gradients as the plain bf16 products (to bf16 rounding), and both packings made."""
    from mtd.model import nets

    if not nets._packing_available():
        pytest.skip("this PyTorch has no oneDNN weight packing")
    torch.manual_seed(0)
    lin = torch.nn.Linear(64, 96)
    x = torch.randn(16, 4, 64)

    def run(packed):
        monkeypatch.setattr(nets, "_PACKING", packed)
        lin.zero_grad()
        xi = x.clone().requires_grad_()
        d = DeferredLinear(lin, torch.bfloat16)
        out = torch.stack([d(xi[:, t]) for t in range(4)])
        (out.float() * torch.linspace(-1, 1, 96)).sum().backward()
        return d, out.float(), xi.grad, lin.weight.grad.clone(), lin.bias.grad.clone()

    d, *got = run(True)
    assert sorted(d.packed) == ["t", "w"]
    d_plain, *want = run(False)
    assert not d_plain.packed
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=2e-2, rtol=1e-2)


@pytest.mark.parametrize("value,on", [("0", False), ("no", False), (" False ", False),
                                      ("1", True), (None, True)])
def test_packed_linear_switch_reads_the_environment(monkeypatch, value, on):
    """docs/model.md: ``MTD_PACKED_LINEAR=0`` turns the oneDNN-packed products off."""
    from mtd.model import nets

    monkeypatch.setattr(nets, "_PACKING", None)
    monkeypatch.delenv("MTD_PACKED_LINEAR", raising=False)
    available = nets._packing_available()
    monkeypatch.setattr(nets, "_PACKING", None)
    if value is not None:
        monkeypatch.setenv("MTD_PACKED_LINEAR", value)
    assert nets._packing_available() is (on and available)
    d = DeferredLinear(torch.nn.Linear(8, 8), torch.bfloat16)
    d(torch.randn(4, 8, requires_grad=True)).float().sum().backward()
    assert bool(d.packed) is (on and available)


def test_sampling_is_categorical_and_mode():
    logits = torch.log(torch.tensor([0.1, 0.6, 0.3])).expand(20000, 3)
    u = uniform((20000,), torch.Generator().manual_seed(0))
    idx = sample_index(logits, u)
    freq = torch.bincount(idx, minlength=3).float() / 20000
    torch.testing.assert_close(freq, torch.tensor([0.1, 0.6, 0.3]), atol=0.015, rtol=0)
    assert sample_index(logits[:2], None).tolist() == [1, 1]
    oh = sample_onehot(logits[:5].bfloat16(), u[:5])
    assert oh.dtype == torch.float32 and torch.all(oh.sum(-1) == 1)


def test_world_model_loss_terms_and_dtypes():
    cfg, wm, data, noise = small_world_model(4, 6)
    loss, metrics, (h, z) = wm.loss(data, noise, cfg)
    assert loss.dim() == 0 and loss.dtype == torch.float32 and loss.requires_grad
    for k in ("image_loss", "reward_loss", "cont_loss", "task_loss", "kl_loss", "kl",
              "task_accuracy", "post_entropy", "prior_entropy"):
        assert torch.isfinite(metrics[k]), k
    assert h.shape == (4, 6, cfg.model.deter)
    assert z.shape == (4, 6, cfg.model.stoch * cfg.model.classes)
    loss.backward()
    assert all(p.grad is not None for n, p in wm.named_parameters()), \
        [n for n, p in wm.named_parameters() if p.grad is None]


def test_precision_resolution():
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu).dtype is None
    bf = resolve_precision("bf16", cpu)
    assert bf.dtype is torch.bfloat16 and bf.channels_last
    with pytest.raises(ValueError, match="CUDA"):
        resolve_precision("fp16", cpu)
    auto = resolve_precision("auto", cpu)
    assert auto.name in ("fp32", "bf16")


def test_auto_on_cuda_takes_bf16_only_where_the_gpu_has_it(monkeypatch):
    """PyTorch's is_bf16_supported() counts emulation by default (a T4 or V100 says yes);
    ``auto`` asks for hardware bf16 and takes fp16 with loss scaling otherwise. Resolved for
    a CUDA device without a GPU: only the answer of the check is faked."""
    from mtd.model import precision

    asked = []

    def supported(including_emulation=True):
        asked.append(including_emulation)
        return including_emulation  # an emulating, pre-Ampere GPU

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", supported)
    got = precision.resolve_precision("auto", torch.device("cuda"))
    assert got.name == "fp16" and got.needs_scaler and asked == [False]
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: True)
    assert precision.resolve_precision("auto", torch.device("cuda")).name == "bf16"


def _assert_bf16_gradients_close(mod, x, g, want):
    """Under bf16 autocast: bf16 output, float32 input/weight/bias gradients within 2 % of
    ``want`` (the float32 ones)."""
    mod.zero_grad()
    xi = x.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = mod(xi)
    assert y.dtype is torch.bfloat16
    y.float().backward(g)
    for got, ref in zip((xi.grad, mod.weight.grad, mod.bias.grad), want):
        assert got.dtype is torch.float32 and ((got - ref).norm() / ref.norm()).item() < 2e-2


def test_patch_conv_equals_conv2d(monkeypatch):
    from mtd.model.nets import PatchConv2d

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(6, 8, 4, stride=2)
    patch = PatchConv2d(6, 8, 4, stride=2)
    patch.load_state_dict(conv.state_dict())
    x = torch.randn(3, 6, 6, 6)
    torch.testing.assert_close(patch(x), conv(x), atol=1e-5, rtol=1e-5)
    xc = x.contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(patch(xc), conv(x), atol=1e-5, rtol=1e-5)
    g = torch.randn(3, 8, 2, 2)
    grads = []
    for mod, inp in ((conv, x), (patch, x), (patch, xc)):
        mod.zero_grad()
        xi = inp.clone().requires_grad_()
        mod(xi).backward(g)
        grads.append((xi.grad, mod.weight.grad.clone(), mod.bias.grad.clone()))
    for got in grads[1:]:
        for a, b in zip(grads[0], got):
            torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-5)
    _assert_bf16_gradients_close(patch, x, g, grads[0])
    with monkeypatch.context() as mp:  # under torch.compile: plain ops for the compiler
        mp.setattr(torch.compiler, "is_compiling", lambda: True)
        mp.setattr("mtd.model.nets._PatchConvFn.apply", None)  # must not be taken
        torch.testing.assert_close(patch(xc), conv(x), atol=1e-5, rtol=1e-5)
    enc = Encoder((64, 64, 3), 4, (4, 4, 4, 4))
    assert isinstance(enc.net[-3], PatchConv2d)  # only the last (2x2 output) layer
    assert sum(isinstance(m, PatchConv2d) for m in enc.modules()) == 1


def test_patch_conv_takes_an_empty_batch_and_refuses_what_it_would_ignore():
    """An empty batch failed (p[0, 0, 0] and view(..., -1) of no elements); padding and
    dilation were ignored silently (other output shapes than Conv2d's), groups failed in a
    product."""
    from mtd.model.nets import PatchConv2d

    patch = PatchConv2d(6, 8, 4, stride=2)
    for compiling in (False, True):
        x = torch.randn(0, 6, 6, 6, requires_grad=True)
        y = patch._forward_plain(x) if compiling else patch(x)
        y.sum().backward()
        assert y.shape == (0, 8, 2, 2) and x.grad.shape == x.shape
    for kwargs in ({"padding": 1}, {"dilation": 2}, {"groups": 2}, {"padding": "same"}):
        with pytest.raises(ValueError, match="PatchConv2d takes padding 0, dilation 1 and groups"):
            PatchConv2d(6, 8, 4, **kwargs)


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("size,kernel,stride,out", [
    (7, 4, 2, 5), (5, 5, 2, 5), (4, (4, 3), (2, 1), 5),
    (7, 6, 2, 3), (6, (4, 3), (2, 1), 2), (7, (4, 6), (2, 3), 1),
    (7, 5, 2, 3)])  # few channels: sub-pixel forward where the kernel is a stride multiple
def test_conv_transpose_gradients_equal_the_stock_module(channels_last, size, kernel, stride,
                                                         out, monkeypatch):
    from mtd.model import nets
    from mtd.model.nets import ConvTranspose2d

    torch.manual_seed(0)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    ref = torch.nn.ConvTranspose2d(6, out, kernel, stride=stride)
    ours = ConvTranspose2d(6, out, kernel, stride=stride)
    ours.load_state_dict(ref.state_dict())
    assert list(ours.state_dict()) == ["weight", "bias"]
    x = torch.randn(3, 6, size, size).contiguous(memory_format=fmt)
    g = torch.randn_like(ref(x))
    windows = []  # which backward ran: the window products for inputs of <= 25 pixels
    real = nets._window_backward
    monkeypatch.setattr(nets, "_window_backward", lambda *a: windows.append(1) or real(*a))
    subpixel = []  # which forward ran: one stride-1 convolution for few output channels
    real_sub = nets._subpixel_forward
    monkeypatch.setattr(nets, "_subpixel_forward", lambda *a: subpixel.append(1) or real_sub(*a))
    small = size * size <= nets.WINDOW_PIXELS
    kh, kw = (kernel, kernel) if isinstance(kernel, int) else kernel
    sh, sw = (stride, stride) if isinstance(stride, int) else stride
    takes_subpixel = not small and out <= nets.SUBPIXEL_CHANNELS and kh % sh == kw % sw == 0
    grads = []
    for mod in (ref, ours):
        xi = x.clone().requires_grad_()
        y = mod(xi)
        y.backward(g)
        grads.append((y.detach(), xi.grad, mod.weight.grad, mod.bias.grad))
    assert len(windows) == small
    assert len(subpixel) == takes_subpixel
    for a, b in zip(*grads):
        torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-5)
    forwards = []  # which forward ran under bf16: the product + overlap-add for <= 25 pixels
    real_forward = nets._window_forward
    monkeypatch.setattr(nets, "_window_forward",
                        lambda *a: forwards.append(1) or real_forward(*a))
    _assert_bf16_gradients_close(ours, x, g, grads[0][1:])
    assert len(forwards) == small
    assert len(subpixel) == 2 * takes_subpixel
    with torch.autocast("cpu", dtype=torch.bfloat16):
        yb = ours(x.clone().requires_grad_())
    want = grads[0][0]
    assert yb.dtype is torch.bfloat16 and yb.shape == want.shape
    assert ((yb.float() - want).norm() / want.norm()).item() < 1e-2
    # without autograd: the stock forward
    with torch.no_grad():
        torch.testing.assert_close(ours(x), grads[0][0], atol=1e-5, rtol=1e-5)
    dec = Decoder(32, (64, 64, 3), 4, (5, 5, 6, 6))
    assert sum(isinstance(m, ConvTranspose2d) for m in dec.modules()) == 3


@pytest.mark.parametrize("layers", [0, 2])
def test_mlp_on_prefix_equals_the_mlp_on_the_sliced_input(layers):
    torch.manual_seed(0)
    mlp = MLP(12, 3, layers, 16)
    x = torch.randn(2, 5, 12 + 4)
    x[..., 12:] = torch.eye(4)[torch.randint(0, 4, (2, 5))]  # e.g. a task one-hot
    assert torch.allclose(mlp.on_prefix(x, 12), mlp(x[..., :12]), atol=1e-6)


def test_wide_linear_under_bf16_takes_the_transposed_copy_and_matches_nn_linear(monkeypatch):
    from mtd.model import nets

    torch.manual_seed(0)
    lin = nets.Linear(nets.WIDE_INPUT + 6, 24)
    ref = torch.nn.Linear(nets.WIDE_INPUT + 6, 24)
    ref.load_state_dict(lin.state_dict())
    x = torch.randn(3, 70, nets.WIDE_INPUT + 6, requires_grad=True)
    dy = torch.randn(3, 70, 24)
    calls = []
    real = nets.fused.transposed
    monkeypatch.setattr(nets.fused, "transposed", lambda t: calls.append(t.shape) or real(t))

    def grads(mod, bf16):
        mod.zero_grad()
        x.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = mod(x)
        y.float().backward(dy)
        return y.detach().float(), x.grad.clone(), mod.weight.grad.clone(), mod.bias.grad.clone()

    for bf16 in (False, True):
        calls.clear()
        got, want = grads(lin, bf16), grads(ref, bf16)
        assert calls == ([(210, 24)] if bf16 else [])  # the custom backward only under bf16
        for a, b in zip(got, want):
            assert a.dtype == b.dtype
            tol = dict(atol=0.05, rtol=0.02) if bf16 else dict(atol=1e-6, rtol=1e-5)
            torch.testing.assert_close(a, b, **tol)
    assert lin.weight.grad.dtype == torch.float32
    # narrow layers keep PyTorch's backward
    calls.clear()
    small = nets.Linear(64, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        small(torch.randn(5, 64)).float().sum().backward()
    assert calls == [] and small.weight.grad is not None


def _fault_rounds(setup: str, rounds: int) -> list[int]:
    """Minor page faults of ``rounds`` rounds of allocating, touching and freeing 64 MiB, in
    a fresh interpreter after ``setup``."""
    code = (
        "import ctypes, resource, torch\n" + setup +
        "def faults():\n"
        "    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "    x = torch.empty(64 << 20, dtype=torch.uint8)\n"
        "    x.fill_(1)\n"
        "    del x\n"
        "    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0\n"
        f"print(*[faults() for _ in range({rounds})])\n")
    return [int(v) for v in fresh_python(code).split()]


def test_keep_freed_memory_reuses_freed_blocks_without_page_faults():
    """After keep_freed_memory a freed 64 MiB block is reused from the heap: once the heap
    has settled, allocating and touching it again costs no page faults. The first round maps
    the block; a small allocation that lands above a freed block can make the heap grow by
    one more block, and it did up to four more, after which the blocks alternate and nothing
    faults. How many depends on the heap's layout, which any change to what the interpreter
    imports moves: 2026-12-13, 25 runs: 1, 2 or 3 rounds mapped, always among the first four;
    2026-12-14, after an unrelated change to the env modules: 5 in every run from the test,
    1 or 2 run by hand. So the bound is the one that separates the two settings: fewer than
    the old setting's 8, then quiet.
    The setting before the 2026-12-13 fix (a trim threshold of 1 << 34, which ctypes masks
    to 0: trim at every free) faults in each of the first 8 rounds (until a small allocation
    above the freed block stops the trimming: 9 rounds here)."""
    rounds = _fault_rounds("from mtd.model.precision import keep_freed_memory\n"
                           "assert keep_freed_memory()\n", 16)
    mapped = [r > 10_000 for r in rounds]  # the block faulted in afresh (16k 4-KiB pages)
    assert mapped[0] and sum(mapped) < 8 and sum(rounds[8:]) < 1000, rounds
    old = _fault_rounds("libc = ctypes.CDLL('libc.so.6')\n"
                        "libc.mallopt(-3, 1 << 30)\n"
                        "libc.mallopt(-1, 1 << 34)\n", 8)
    assert min(old) > 10_000, old


def test_small_output_conv_weight_gradient_from_windows_matches_nn_conv2d():
    from mtd.model import nets

    torch.manual_seed(0)
    conv = nets.Conv2d(24, 40, 4, stride=2)
    ref = torch.nn.Conv2d(24, 40, 4, stride=2)
    ref.load_state_dict(conv.state_dict())
    nets.set_conv_memory_format(torch.channels_last, conv, ref)
    for size, custom in ((14, True), (15, True), (31, False)):  # 6x6, 6x6, 14x14 outputs
        x = torch.randn(10, 24, size, size).contiguous(memory_format=torch.channels_last)
        x.requires_grad_(True)
        out = []
        for mod in (conv, ref):
            mod.zero_grad()
            x.grad = None
            with torch.autocast("cpu", dtype=torch.bfloat16):
                y = mod(x)
            y.float().backward(torch.ones_like(y, dtype=torch.float32) * torch.linspace(
                -1, 1, y.shape[1])[None, :, None, None])
            out.append((y.detach().float(), x.grad.clone(), mod.weight.grad.clone(),
                        mod.bias.grad.clone(), type(y.grad_fn).__name__))
        assert ("Conv2dFn" in out[0][4]) == custom
        for a, b in zip(out[0][:4], out[1][:4]):
            assert a.dtype == b.dtype and a.shape == b.shape
            torch.testing.assert_close(a, b, atol=0.05, rtol=0.02)
    # float32: the stock module's path
    x = torch.randn(3, 24, 14, 14, requires_grad=True)
    assert "Conv2dFn" not in type(conv(x).grad_fn).__name__


def _small_rssm(seed=0):
    from mtd.model.nets import init_weights
    from mtd.model.rssm import RSSM

    torch.manual_seed(seed)
    r = RSSM(deter=16, hidden=12, stoch=4, classes=5, embed=10, num_tasks=3, num_actions=6)
    init_weights(r)
    r.reset_split()
    return r


def test_the_prior_is_linear_layernorm_elu_linear_of_h(one_thread):
    """R1, R2 (design 7 / rssm docstring: prior p(z | h) = MLP(h) with one hidden layer,
    LayerNorm + ELU as everywhere in DreamerV2)."""
    import torch.nn.functional as F

    r = _small_rssm()
    with torch.no_grad():
        for p in (r.prior_norm.weight, r.prior_norm.bias, r.prior_hidden.bias):
            p.add_(0.3 * torch.randn_like(p))
        h = 2 * torch.randn(5, 16)
        x = F.linear(h, r.prior_hidden.weight, r.prior_hidden.bias)
        x = F.elu(F.layer_norm(x, (12,), r.prior_norm.weight, r.prior_norm.bias, 1e-3))
        want = F.linear(x, r.prior_out.weight, r.prior_out.bias).view(5, 4, 5)
        torch.testing.assert_close(r.prior_logits(h), want, atol=1e-5, rtol=1e-5)


def test_split_layers_take_the_glorot_bound_of_the_concatenated_layer(one_thread):
    """R5 (RSSM.reset_split: Glorot fans of the single layer over [z, a] and [h, embed, task])."""
    r = _small_rssm()
    for parts, fan_in in (((r.img_in_stoch.weight, r.img_in_action.weight), 20 + 6),
                          ((r.post_h.weight, r.post_embed.weight, r.post_task.weight),
                           16 + 10 + 3)):
        bound = (6.0 / (fan_in + 12)) ** 0.5
        top = max(w.abs().max().item() for w in parts)
        assert 0.9 * bound < top <= bound, (top, bound)


def test_mlp_is_linear_layernorm_act_blocks_then_a_linear_output(one_thread):
    """N3 (LayerNorm dropped), N4 (activation not model.act): nets.MLP's documented
    ``layers x (Linear -> LayerNorm -> act) -> Linear``."""
    import torch.nn.functional as F

    from mtd.model.nets import MLP, init_weights

    torch.manual_seed(0)
    for act, fn in (("elu", F.elu), ("silu", F.silu)):
        mlp = MLP(7, 3, layers=2, units=5, act=act, norm="layer")
        init_weights(mlp)
        sd = {k: v.detach() for k, v in mlp.state_dict().items()}
        with torch.no_grad():
            for k in sd:
                if k.startswith("body.1.") or k.startswith("body.4."):
                    sd[k] = sd[k] + 0.3 * torch.randn_like(sd[k])
            mlp.load_state_dict(sd)
            x = 2 * torch.randn(4, 7)
            y = x
            for lin, ln in (("body.0", "body.1"), ("body.3", "body.4")):
                y = F.linear(y, sd[f"{lin}.weight"], sd[f"{lin}.bias"])
                y = fn(F.layer_norm(y, (5,), sd[f"{ln}.weight"], sd[f"{ln}.bias"], 1e-3))
            want = F.linear(y, sd["out.weight"], sd["out.bias"])
            torch.testing.assert_close(mlp(x), want, atol=1e-5, rtol=1e-5)


def test_gru_cell_is_dreamerv2s_with_update_bias_minus_one_and_keras_epsilon(one_thread):
    """N1 (update bias default), N2 (concat order), N8 (LayerNorm epsilon): nets.GRUCell's
    documented ``LN(W [x, h] + b)`` (eps 1e-3), ``tanh(sigmoid(r) * c)``,
    ``u = sigmoid(update - 1)``, ``h' = u * cand + (1 - u) * h``. The existing tests pass
    -1 explicitly, or compare the fused loop with this same module (N1, N8 died there only by
    the bf16 tolerance)."""
    import torch.nn.functional as F

    from mtd.model.nets import GRUCell

    torch.manual_seed(0)
    gru = GRUCell(5, 8)
    with torch.no_grad():
        gru.norm.weight.mul_(0.05)  # small LayerNorm outputs: the epsilon and bias show
        gru.norm.bias.copy_(0.1 * torch.randn(24))
        x, h = torch.randn(4, 5), torch.randn(4, 8)
        parts = F.layer_norm(F.linear(torch.cat([x, h], -1), gru.linear.weight, gru.linear.bias),
                             (24,), gru.norm.weight, gru.norm.bias, 1e-3)
        r, c, u = parts.chunk(3, -1)
        cand, u = torch.tanh(torch.sigmoid(r) * c), torch.sigmoid(u - 1.0)
        torch.testing.assert_close(gru(x, h), u * cand + (1 - u) * h, atol=1e-6, rtol=1e-5)


def test_init_weights_zeroes_every_bias(one_thread):
    """N7 (nets docstring: Glorot-uniform weights, zero biases, Keras' defaults)."""
    from mtd.model.nets import MLP, init_weights

    torch.manual_seed(0)
    mlp = MLP(7, 3, layers=2, units=5)
    init_weights(mlp)
    biases = [m.bias for m in mlp.modules() if isinstance(m, torch.nn.Linear)]
    assert len(biases) == 3 and all(torch.equal(b, torch.zeros_like(b)) for b in biases)
