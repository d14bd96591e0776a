"""Network building blocks of MT-Dreamer, with DreamerV2's shapes (design section 7).

* :class:`MLP`: ``layers`` x (Linear -> LayerNorm -> act), then a linear output layer.
* :class:`Encoder`: 4 convolutions (kernel 4, stride 2, valid padding, channels
  ``depth * [1, 2, 4, 8]``), each followed by a LayerNorm over channels and the activation;
  64x64x3 images give 2 x 2 x 384 = 1536 features at depth 48.
* :class:`Decoder`: a linear layer to ``32 * depth`` features viewed as a 1x1 image, then
  transposed convolutions (kernels 5, 5, 6, 6, stride 2, channels 192, 96, 48, 3 at depth 48)
  to 64x64; the last layer has neither norm nor activation (it is the mean of a unit Gaussian).
* :class:`GRUCell`: DreamerV2's variant, one linear layer over ``[input, state]``, a LayerNorm
  over the three gate pre-activations (in float32), update gate biased by -1.

Initialisation follows Keras' defaults that DreamerV2 ran with: Glorot-uniform weights, zero
biases, LayerNorm epsilon 1e-3. Images are NCHW tensors; the fast path stores them
channels_last (NHWC in memory), where the channel LayerNorm is a free permute.
"""

from __future__ import annotations

import os
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from mtd.model import fused
from mtd.model.fused import gru_gates, norm_act, rollout_fusable

__all__ = ["MLP", "Encoder", "Decoder", "GRUCell", "ChannelNorm", "DeferredLinear", "Linear",
           "PackedLinear", "packable", "OneHotStates", "OneHotLinear", "activation",
           "conv_sizes", "decoder_size", "init_weights", "LN_EPS"]

LN_EPS = 1e-3  # Keras LayerNormalization's default epsilon (DreamerV2)


def activation(name: str) -> nn.Module:
    """The activation module named in ``model.act``."""
    return {"elu": nn.ELU, "relu": nn.ReLU, "silu": nn.SiLU}[name]()


def set_conv_memory_format(fmt: torch.memory_format, *modules: nn.Module) -> None:
    """Stores the weights of the (transposed) convolutions in ``modules`` in ``fmt``, in place:
    channels_last weights spare oneDNN a weight reorder on every call over channels_last
    activations. :class:`PatchConv2d` is left dense: it reshapes its weight into a matrix,
    which a channels_last weight would turn into a copy per call."""
    for mod in modules:
        for m in mod.modules():
            if type(m) in (nn.Conv2d, Conv2d, nn.ConvTranspose2d, ConvTranspose2d):
                m.weight.data = m.weight.data.contiguous(memory_format=fmt)


def init_weights(module: nn.Module) -> None:
    """Glorot-uniform weights and zero biases for every linear and (transposed) conv layer."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            # An embedding is the action part of a linear layer over a one-hot input.
            fan_in, fan_out = m.weight.shape
            bound = (6.0 / (fan_in + fan_out)) ** 0.5
            nn.init.uniform_(m.weight, -bound, bound)
    for m in module.modules():
        if isinstance(m, Decoder):
            m.reset_first()


class LayerNorm(nn.LayerNorm):
    """:class:`torch.nn.LayerNorm` that normalises 16-bit CPU inputs in float32.

    CPU autocast leaves ``layer_norm`` on a bf16 input in bf16, and PyTorch's backward of that
    mixed-type LayerNorm loses most of the weight and bias gradients once there are many rows
    (48-59 % relative error at 768,800 rows; :mod:`mtd.model.fused`). Where a gradient will
    be taken, such an input is cast up first (as CUDA autocast does), so the output and the
    gradients are float32; the next product casts back. Without autograd (acting, the
    imagination rollout) the bf16 forward is kept: it is accurate, and faster. Large LayerNorm
    + ELU pairs take the fused kernel of :func:`mtd.model.fused.norm_act` instead. Same
    parameters and state dict as nn.LayerNorm."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.dtype in (torch.bfloat16, torch.float16) and x.device.type == "cpu"
                and torch.is_grad_enabled()):
            return F.layer_norm(x.float(), self.normalized_shape, self.weight, self.bias,
                                self.eps)
        return super().forward(x)


WIDE_INPUT = 1536  # linear layers with at least this many inputs take _LinearFn (bf16 CPU)


class Linear(nn.Linear):
    """:class:`torch.nn.Linear` (same function, parameters and state dict) whose weight
    gradient under CPU bf16 autocast, for wide inputs, multiplies a transposed copy of the
    output gradient.

    Autograd computes ``dW = g^T x`` with ``g^T`` a transposed view, and oneDNN's bf16
    product over such a view runs at half speed: for the actor's first layer at paper size
    (10,570 x 400 gradient, 2070 inputs) 20.6 ms against 14.4 ms for
    :func:`mtd.model.fused.transposed` (2 ms) and a plain product; for 800 x 1536 x 2048 (the
    decoder's first layer) 4.8 against 2.9 ms. At 1024 inputs or fewer it does not pay
    (:data:`WIDE_INPUT`), nor in float32 (MKL takes the view at full speed; docs/model.md)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (self.in_features >= WIDE_INPUT and x.device.type == "cpu"
                and torch.is_grad_enabled() and self.weight.requires_grad
                and torch.is_autocast_enabled("cpu")
                and torch.get_autocast_dtype("cpu") == torch.bfloat16
                and fused.numba_available() and not torch.compiler.is_compiling()):
            x, weight, bias = _autocast_inputs(x, self.weight, self.bias)
            return _LinearFn.apply(x, weight, bias)
        return super().forward(x)


class _LinearFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        with torch.autocast("cpu", enabled=False):
            return F.linear(x, weight, bias)

    @staticmethod
    def backward(ctx, g):
        x, weight = ctx.saved_tensors
        g2 = g.reshape(-1, g.shape[-1]).to(weight.dtype)
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = (g2 @ weight).view(x.shape)
        if ctx.needs_input_grad[1]:
            gw = fused.transposed(g2) @ x.reshape(-1, x.shape[-1])
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = g2.sum(0)
        return gx, gw, gb


def norm_layer(kind: str, size: int) -> nn.Module:
    return LayerNorm(size, eps=LN_EPS) if kind == "layer" else nn.Identity()


class MLP(nn.Module):
    """``layers`` x (Linear -> norm -> act) -> Linear(out). Input (..., inp), output (..., out)."""

    def __init__(self, inp: int, out: int, layers: int, units: int, act: str = "elu",
                 norm: str = "layer"):
        super().__init__()
        body: list[nn.Module] = []
        for i in range(layers):
            body += [Linear(inp if i == 0 else units, units), norm_layer(norm, units),
                     activation(act)]
        self.body = nn.Sequential(*body)
        self.out = nn.Linear(units if layers else inp, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(run_layers(self.body, x))

    def packed(self, rows: int):
        """``self`` as a function for a rollout of ``rows``-row inputs without autograd, every
        linear layer a :class:`PackedLinear` (where :func:`packable` holds)."""
        body, out = self._packed_layers(rows, 0)
        return lambda x: out(run_layers(body, x))

    def _packed_layers(self, rows: int, start: int):
        """``body[start:]`` with every linear layer a :class:`PackedLinear`, and the output
        layer packed."""
        body = [PackedLinear(m, rows) if isinstance(m, nn.Linear) else m
                for m in self.body[start:]]
        return body, PackedLinear(self.out, rows)

    def on_prefix(self, x: torch.Tensor, width: int) -> torch.Tensor:
        """``self(x[..., :width])`` without the strided slice: the first layer's weight is
        padded with zero columns for the rest of ``x`` (which must be finite). A product over
        a row-strided view runs at half speed (oneDNN copies or takes a slow path: 32 ms
        against 13 ms for the reward head's first layer on 16 x 755 imagined states)."""
        first = self.body[0] if len(self.body) else self.out
        weight = F.pad(first.weight, (0, x.shape[-1] - width))
        y = F.linear(x, weight, first.bias)
        if not len(self.body):
            return y
        return self.out(run_layers(self.body[1:], y))

    def on_onehot(self, x: "OneHotStates", width: int | None = None, rows: int | None = None):
        """``self(x.full()[..., :width])`` (``width`` None: the whole input; either way the
        MLP's input size) without forming the one-hot block: the first layer is a
        :class:`OneHotLinear` (a product over the dense columns and S weight-row reads per
        categorical). ``rows``: a rollout without autograd on inputs of that many rows, the
        later layers packed as in :meth:`packed`; the function for it is returned (call it
        with the states), else the output. The states get no gradient."""
        first = self.body[0] if len(self.body) else self.out
        if first.in_features != (x.width if width is None else width):
            raise ValueError(f"on_onehot: the MLP reads {first.in_features} inputs, not "
                             f"{x.width if width is None else width} of the states' {x.width}")
        head = OneHotLinear(first, x.at, x.zdim, x.width, x.dense.dtype)
        if not len(self.body):  # the output layer is the first
            body, out = [], None
        elif rows is not None and packable(x.dense):
            body, out = self._packed_layers(rows, 1)
        else:
            body, out = list(self.body[1:]), self.out

        def apply(states: "OneHotStates") -> torch.Tensor:
            y = head(states)
            return y if out is None else out(run_layers(body, y))
        return apply if rows is not None else apply(x)


class OneHotStates:
    """Inputs ``x = [dense[..., :at], onehot(index), dense[..., at:]]`` of width
    ``dense.shape[-1] + stoch * classes`` with the one-hot block stored as its indices:
    dense (..., Dd) (e.g. ``[h, tau]``), index (..., stoch) int32 classes in [0, classes).
    The imagination's states ``[h, z, tau]`` (z: ``stoch`` one-hot categoricals), which the
    actor, critic and heads read through :meth:`MLP.on_onehot`. ``states[a:b]`` slices the
    leading dimension."""

    def __init__(self, dense: torch.Tensor, index: torch.Tensor, at: int, classes: int):
        if (index.shape[:-1] != dense.shape[:-1] or index.dtype != torch.int32
                or not 0 <= at <= dense.shape[-1]):
            raise ValueError(f"OneHotStates: dense {tuple(dense.shape)}, int32 index "
                             f"{tuple(index.shape)} {index.dtype} with one leading shape and "
                             f"0 <= at ({at}) <= {dense.shape[-1]} expected")
        self.dense, self.index, self.at, self.classes = dense, index, at, classes
        self.zdim = index.shape[-1] * classes
        self.width = dense.shape[-1] + self.zdim

    def __getitem__(self, key) -> "OneHotStates":
        return OneHotStates(self.dense[key], self.index[key], self.at, self.classes)

    @property
    def shape(self) -> torch.Size:
        return torch.Size((*self.dense.shape[:-1], self.width))

    def full(self) -> torch.Tensor:
        """The input as one tensor, in the dense part's dtype."""
        classes = torch.arange(self.classes, device=self.index.device)
        onehot = (self.index[..., None].long() == classes).flatten(-2)
        return torch.cat([self.dense[..., :self.at], onehot.to(self.dense.dtype),
                          self.dense[..., self.at:]], -1)


class OneHotLinear:
    """``layer(x[..., :layer.in_features])`` for :class:`OneHotStates` x of the given layout
    (one-hot block of ``zdim`` columns at ``at``, ``width`` columns in all): one product of
    the dense columns with the weight's other columns (zero columns for dense inputs past
    ``in_features``) plus, per categorical, one row of the one-hot block's transposed weight
    (:func:`mtd.model.fused.gather_add`), in ``dtype`` (the compute dtype: the weights are
    rounded to it as autocast would; sums in float32). With autograd on for the weight, the
    gradient of the dense columns is one product and that of the one-hot block a sum of
    output-gradient rows (:func:`mtd.model.fused.scatter_rows`); the input gets no gradient
    (the imagination's states are constants; a dense input that requires one is refused).
    Dense columns past ``in_features`` meet zero weights, so they must be finite (as for
    :meth:`MLP.on_prefix`). Weights are prepared once per object."""

    def __init__(self, layer: nn.Linear, at: int, zdim: int, width: int, dtype: torch.dtype):
        n_in = layer.in_features
        if not at + zdim <= n_in <= width:
            raise ValueError(f"OneHotLinear: a layer of {n_in} inputs cannot read {width} "
                             f"columns with the one-hot block at [{at}, {at + zdim})")
        self.layer, self.at, self.zdim, self.width, self.dtype = layer, at, zdim, width, dtype
        w = layer.weight.detach()
        self.w_dense = torch.cat([w[:, :at], w[:, at + zdim:],
                                  w.new_zeros(w.shape[0], width - n_in)], 1).to(dtype)
        self.wz = w[:, at:at + zdim].to(dtype).float().t().contiguous()
        self.bias = None if layer.bias is None else layer.bias.detach().to(dtype)

    def __call__(self, x: OneHotStates) -> torch.Tensor:
        lead = x.dense.shape[:-1]
        dense = x.dense.reshape(lead.numel(), x.dense.shape[-1]).to(self.dtype)  # Dd may be 0
        index = x.index.reshape(-1, x.index.shape[-1]).contiguous()
        lay = self.layer
        if torch.is_grad_enabled() and dense.requires_grad:
            raise ValueError("OneHotLinear gives its input no gradient; detach the states")
        if torch.is_grad_enabled() and (lay.weight.requires_grad or (
                lay.bias is not None and lay.bias.requires_grad)):
            y = _OneHotLinearFn.apply(dense, index, lay.weight, lay.bias, self)
        else:
            y = self.forward(dense, index)
        return y.view(*lead, y.shape[-1])

    def forward(self, dense: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        with torch.autocast(dense.device.type, enabled=False):
            y = F.linear(dense, self.w_dense, self.bias)
        return fused.gather_add(y.contiguous(), index, self.wz)


class _OneHotLinearFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, dense, index, weight, bias, lin: OneHotLinear):
        ctx.save_for_backward(dense, index)
        ctx.lin, ctx.has_bias = lin, bias is not None
        return lin.forward(dense, index)

    @staticmethod
    def backward(ctx, g):
        dense, index = ctx.saved_tensors
        lin: OneHotLinear = ctx.lin
        g = g.to(dense.dtype).contiguous()
        gw = gb = None
        if ctx.needs_input_grad[2]:
            gt = fused.transposed(g) if g.dtype == torch.bfloat16 else g.t()
            gd = (gt @ dense).float()  # (O, Dd)
            gz = fused.scatter_rows(g, index, lin.zdim).t()  # (O, zdim)
            rest = lin.layer.in_features - lin.at - lin.zdim
            gw = torch.cat([gd[:, :lin.at], gz, gd[:, lin.at:lin.at + rest]], 1)
        if ctx.has_bias and ctx.needs_input_grad[3]:
            gb = g.float().sum(0)
        return None, None, gw, gb, None


class ChannelNorm(nn.Module):
    """LayerNorm over the channels of an NCHW tensor at every pixel (Keras' LayerNormalization
    on NHWC images). Free under channels_last memory, where the permute is a view."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm = LayerNorm(channels, eps=LN_EPS)

    def forward(self, x: torch.Tensor, act: nn.Module | None = None,
                pre: torch.Tensor | None = None) -> torch.Tensor:
        """``act(LN(x + pre))`` with ``act`` (fused where :func:`mtd.model.fused.norm_act`
        can; ``pre`` a per-channel bias, the previous layer's, or None), or the LayerNorm
        alone."""
        x = x.permute(0, 2, 3, 1)
        if act is None:
            return self.norm(x if pre is None else x + pre).permute(0, 3, 1, 2)
        return norm_act(self.norm, act, x, pre).permute(0, 3, 1, 2)


def run_layers(layers: Sequence[nn.Module], x: torch.Tensor) -> torch.Tensor:
    """``layers(x)``, with every LayerNorm (or :class:`ChannelNorm`) that is followed by an
    activation applied together with it through :func:`mtd.model.fused.norm_act`."""
    mods = list(layers)
    i = 0
    while i < len(mods):
        mod = mods[i]
        nxt = mods[i + 1] if i + 1 < len(mods) else None
        if isinstance(nxt, ChannelNorm) and i + 2 < len(mods) and _folds_bias(mod, mods[i + 2], x):
            x, i = nxt(_without_bias(mod, x), mods[i + 2], pre=mod.bias), i + 3
        elif isinstance(mod, ChannelNorm) and nxt is not None:
            x, i = mod(x, nxt), i + 2
        elif isinstance(mod, nn.LayerNorm) and nxt is not None:
            x, i = norm_act(mod, nxt, x), i + 2
        else:
            x, i = mod(x), i + 1
    return x


FOLD_BIAS = True  # transposed convolutions leave their bias to the fused norm (_folds_bias)


def _folds_bias(mod: nn.Module, act: nn.Module, x: torch.Tensor) -> bool:
    """Whether convolution ``mod``, followed by a channel LayerNorm and ``act``, leaves its bias
    to the fused LayerNorm + ELU kernel (:func:`mtd.model.fused.ln_elu`'s ``pre``): under CPU
    bf16 autocast, where that kernel runs. The kernel adds the bias in float32 and sums its
    gradient from the float32 input gradient it computes anyway, which spares the convolution's
    backward a pass over its output gradient (``sum`` over 800 x 48 x 30 x 30 bf16: 12-14 ms
    at paper size). Should the kernel not apply after all, :func:`norm_act` adds the bias.
    Only :class:`ConvTranspose2d` does this: the encoder's convolutions gained nothing (oneDNN
    sums their bias gradient inside, within noise)."""
    return (FOLD_BIAS and type(mod) is ConvTranspose2d and mod.bias is not None
            and x.device.type == "cpu"
            and mod.padding_mode == "zeros" and type(act) is nn.ELU and act.alpha == 1.0
            and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16
            and fused.fused_available() and not torch.compiler.is_compiling())


def _without_bias(mod: "ConvTranspose2d", x: torch.Tensor) -> torch.Tensor:
    """``mod(x)`` without ``mod``'s bias."""
    return mod.forward(x, bias=False)


def conv_sizes(size: int, kernels: Sequence[int]) -> list[int]:
    """Spatial sizes after each stride-2 valid convolution: 64, (4,4,4,4) -> [31, 14, 6, 2]."""
    out = []
    for k in kernels:
        size = (size - k) // 2 + 1
        out.append(size)
    return out


def decoder_size(kernels: Sequence[int]) -> int:
    """Output size of the stride-2 transposed convolutions from 1x1: (5,5,6,6) -> 64."""
    size = 1
    for k in kernels:
        size = (size - 1) * 2 + k
    return size


_KERNEL_HINT = ("image sizes and fitting kernels: 64 -> encoder [4,4,4,4], decoder [5,5,6,6]; "
                "32 -> encoder [4,4,4], decoder [5,6,6]; 16 -> encoder [4,4], decoder [5,8]")


def _autocast_inputs(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None):
    """``x``, ``weight``, ``bias`` cast to the autocast dtype of ``x``'s device if autocast is
    on there (what autocast does for a convolution); for custom autograd Functions, whose
    bodies run with autocast off."""
    dev = x.device.type
    if not torch.is_autocast_enabled(dev):
        return x, weight, bias
    dtype = torch.get_autocast_dtype(dev)
    return x.to(dtype), weight.to(dtype), None if bias is None else bias.to(dtype)


class PatchConv2d(nn.Conv2d):
    """A valid-padding convolution computed as patches @ weight: the same function and
    parameters as :class:`torch.nn.Conv2d`, faster where the output has only a few pixels
    (the encoder's last layer, 6x6 -> 2x2: oneDNN's kernels are slow there, 2x in fp32
    and bf16, measured in docs/model.md). The backward adds the patch gradients of the few
    output pixels into the input gradient directly (13 ms against 55 ms for the backward of
    ``unfold`` at paper size). Groups 1, dilation 1, no padding."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if (self.padding not in ((0, 0), "valid") or self.dilation != (1, 1) or self.groups != 1
                or self.padding_mode != "zeros"):  # the patches ignored them silently
            raise ValueError(f"PatchConv2d takes padding 0, dilation 1 and groups 1, got padding "
                             f"{self.padding}, dilation {self.dilation}, groups {self.groups}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():  # plain ops for the compiler to fuse
            return self._forward_plain(x)
        x, weight, bias = _autocast_inputs(x, self.weight, self.bias)
        n = x.shape[0]
        ho, wo = ((x.shape[2 + i] - self.kernel_size[i]) // self.stride[i] + 1 for i in (0, 1))
        y = _PatchConvFn.apply(x, weight, bias, self)  # (N * Ho * Wo, out)
        return y.view(n, ho, wo, self.out_channels).permute(0, 3, 1, 2)  # NCHW view of NHWC

    def patches(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> the (N, Ho, Wo, C, kh, kw) view of its patches."""
        (kh, kw), (sh, sw) = self.kernel_size, self.stride
        return x.permute(0, 2, 3, 1).unfold(1, kh, sh).unfold(2, kw, sw)

    def _forward_plain(self, x: torch.Tensor) -> torch.Tensor:
        p = self.patches(x)
        n, ho, wo = p.shape[:3]
        y = F.linear(p.reshape(n * ho * wo, self.weight[0].numel()),
                     self.weight.reshape(self.out_channels, -1), self.bias)
        return y.view(n, ho, wo, self.out_channels).permute(0, 3, 1, 2)


class _PatchConvFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, mod: PatchConv2d):
        p = mod.patches(x)
        ctx.patch_shape, ctx.x_shape, ctx.stride = p.shape, x.shape, mod.stride
        ctx.has_bias = bias is not None
        p = p.reshape(-1, p.shape[3] * p.shape[4] * p.shape[5])  # also for an empty batch
        ctx.save_for_backward(p, weight)
        with torch.autocast(x.device.type, enabled=False):
            return F.linear(p, weight.reshape(weight.shape[0], -1), bias)

    @staticmethod
    def backward(ctx, g):
        p, weight = ctx.saved_tensors
        w2 = weight.reshape(weight.shape[0], -1)
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        gx = gw = gb = None
        if need_x:
            n, ho, wo, c, kh, kw = ctx.patch_shape
            sh, sw = ctx.stride
            gp = (g @ w2).view(n, ho, wo, c, kh, kw).permute(0, 1, 2, 4, 5, 3).contiguous()
            gx = g.new_zeros(n, ctx.x_shape[2], ctx.x_shape[3], c)  # NHWC
            for i in range(ho):
                for j in range(wo):
                    gx[:, i * sh:i * sh + kh, j * sw:j * sw + kw] += gp[:, i, j]
            gx = gx.permute(0, 3, 1, 2)
        if need_w:
            gw = (g.t() @ p).view(weight.shape)
        if need_b and ctx.has_bias:
            gb = g.sum(0)
        return gx, gw, gb, None


WINDOW_OUT_PIXELS = 36  # convolutions with at most this many output pixels take _Conv2dFn


class Conv2d(nn.Conv2d):
    """:class:`torch.nn.Conv2d` (same function, parameters and state dict) whose weight
    gradient under CPU bf16 autocast, for small outputs, is one matrix product over the
    input's windows.

    Output pixel (i, j) of a valid convolution saw the k x k window of the input at
    (s i, s j), so with those windows as one (N OH OW, k k C_in) matrix (a numba gather,
    :func:`mtd.model.fused.windows`) ``dW = g^T @ windows`` (``g^T`` as a transposed copy, see
    :class:`Linear`). For the paper encoder's third layer (96 -> 192, 14x14 -> 6x6, 800
    images) 23-27 ms against oneDNN's 41-43 ms; on its larger outputs oneDNN is faster
    (31x31 -> 14x14: 62 against 28 ms), and in float32 it is even (78 ms both), hence
    :data:`WINDOW_OUT_PIXELS` and bf16 only. The input gradient stays oneDNN's, asked
    without the bias gradient (for that layer 22 ms, against 63 ms with it), and the bias
    gradient is a float32 sum over the output gradient (~2 ms)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _conv_window_grad_applies(self, x):
            x, weight, bias = _autocast_inputs(x, self.weight, self.bias)
            return _Conv2dFn.apply(x, weight, bias, self)
        return super().forward(x)


def _conv_window_grad_applies(mod: nn.Conv2d, x: torch.Tensor) -> bool:
    if not (x.device.type == "cpu" and x.dim() == 4 and torch.is_grad_enabled()
            and mod.weight.requires_grad and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16
            and mod.padding_mode == "zeros" and tuple(mod.padding) == (0, 0)
            and tuple(mod.dilation) == (1, 1) and mod.groups == 1
            and fused.numba_available() and not torch.compiler.is_compiling()):
        return False
    (kh, kw), (sh, sw) = mod.kernel_size, mod.stride
    oh, ow = (x.shape[2] - kh) // sh + 1, (x.shape[3] - kw) // sw + 1
    return 0 < oh * ow <= WINDOW_OUT_PIXELS


def _conv_forward(ctx, x, weight, bias, mod: nn.Module, op) -> torch.Tensor:
    """The forward of the convolution Functions below: saves what their backward needs and
    runs ``op(x, weight, bias)`` with autocast off (the inputs come cast)."""
    ctx.save_for_backward(x, weight)
    ctx.mod, ctx.has_bias = mod, bias is not None
    with torch.autocast("cpu", enabled=False):
        return op(x, weight, bias)


class _Conv2dFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, mod: Conv2d):
        return _conv_forward(ctx, x, weight, bias, mod,
                             lambda x, w, b: F.conv2d(x, w, b, mod.stride))

    @staticmethod
    def backward(ctx, g):
        x, weight = ctx.saved_tensors
        mod: Conv2d = ctx.mod
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        gx = gw = gb = None
        if need_x:  # without the bias: oneDNN takes 63 ms for dx + db, 22 ms for dx alone
            gx = torch.ops.aten.convolution_backward(
                g, x, weight, None, list(mod.stride), [0, 0], [1, 1], False, [0, 0], 1,
                [True, False, False])[0]
        N, Co, OH, OW = g.shape
        g2 = g.permute(0, 2, 3, 1).reshape(N * OH * OW, Co)  # free for channels_last g
        if need_w:
            _, Ci, kh, kw = weight.shape
            windows = fused.windows(x.permute(0, 2, 3, 1), (OH, OW), (kh, kw), tuple(mod.stride))
            gw = (fused.transposed(g2) @ windows.view(N * OH * OW, kh * kw * Ci))
            gw = gw.view(Co, kh, kw, Ci).permute(0, 3, 1, 2)  # channels_last, as the weight
        if need_b and ctx.has_bias:
            gb = g2.sum(0, dtype=torch.float32).to(g.dtype)
        return gx, gw, gb, None


class ConvTranspose2d(nn.ConvTranspose2d):
    """:class:`torch.nn.ConvTranspose2d` (same function, parameters and state dict) whose
    backward on CPU takes the bias gradient as a plain sum over the output gradient.

    oneDNN's transposed-convolution backward with the bias gradient requested is much slower
    than without it: for the paper decoder's 96 -> 48 layer (800 images, 13x13 -> 30x30,
    bf16) 206-218 ms against 82-87 ms for the input and weight gradients alone plus 11-15 ms
    for ``sum`` over the output gradient; in float32 617 ms against 345 + 20 ms (docs/model.md).
    Autocast is applied here (the inputs are cast to its dtype) since the custom backward runs
    outside it. Other devices use the stock module."""

    def forward(self, x: torch.Tensor, output_size=None, bias: bool = True) -> torch.Tensor:
        """``bias=False`` leaves the bias out (for :func:`_folds_bias`)."""
        if (x.device.type != "cpu" or output_size is not None or self.padding_mode != "zeros"
                or not torch.is_grad_enabled() or torch.compiler.is_compiling()):
            if bias:
                return super().forward(x, output_size)
            return F.conv_transpose2d(x, self.weight, None, self.stride, self.padding,
                                      self.output_padding, self.groups, self.dilation)
        x, weight, b = _autocast_inputs(x, self.weight, self.bias if bias else None)
        return _ConvTransposeFn.apply(x, weight, b, self)


class _ConvTransposeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, mod: ConvTranspose2d):
        if _window_forward_applies(x, mod):
            return _conv_forward(ctx, x, weight, bias, mod, lambda x, w, b: _window_forward(
                x, w, b, mod.stride))
        if _subpixel_applies(mod):
            return _conv_forward(ctx, x, weight, bias, mod, lambda x, w, b: _subpixel_forward(
                x, w, b, mod.stride))
        return _conv_forward(ctx, x, weight, bias, mod, lambda x, w, b: F.conv_transpose2d(
            x, w, b, mod.stride, mod.padding, mod.output_padding, mod.groups, mod.dilation))

    @staticmethod
    def backward(ctx, g):
        x, weight = ctx.saved_tensors
        mod: ConvTranspose2d = ctx.mod
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        gx = gw = gb = None
        if (need_x or need_w) and _window_backward_applies(x, mod):
            gx, gw = _window_backward(g, x, weight, mod.stride, need_x, need_w)
        elif need_x or need_w:
            gx, gw, _ = torch.ops.aten.convolution_backward(
                g, x, weight, None, list(mod.stride), list(mod.padding), list(mod.dilation),
                True, list(mod.output_padding), mod.groups, [need_x, need_w, False])
        if need_b and ctx.has_bias:
            gb = g.sum((0, 2, 3))
        return gx, gw, gb, None


WINDOW_PIXELS = 25  # inputs of at most this many pixels take _window_backward


def _window_backward_applies(x: torch.Tensor, mod: nn.ConvTranspose2d) -> bool:
    return (x.shape[2] * x.shape[3] <= WINDOW_PIXELS and mod.groups == 1
            and tuple(mod.padding) == (0, 0) and tuple(mod.dilation) == (1, 1)
            and tuple(mod.output_padding) == (0, 0))


WINDOW_FORWARD_DTYPES = (torch.bfloat16, torch.float32)  # where _window_forward is faster


def _window_forward_applies(x: torch.Tensor, mod: nn.ConvTranspose2d) -> bool:
    return (x.dtype in WINDOW_FORWARD_DTYPES and _window_backward_applies(x, mod)
            and fused.numba_available())


def _window_forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                    stride) -> torch.Tensor:
    """An unpadded transposed convolution of a small input as one matrix product and an
    overlap-add: input pixel (i, j) writes the k x k window ``x[:, :, i, j] @ W`` at
    ``(s i, s j)`` of the output, so ``windows = X @ W`` with X the (N H W, C_in) pixels and W
    the (C_in, k k C_out) weight, then :func:`mtd.model.fused.overlap_add` adds the windows
    up (float32 sums, one rounding, as in :func:`_window_backward`'s adjoint). Returns the
    output channels_last. For the paper decoder's 5x5 -> 13x13 layer (192 -> 96, 800 images)
    27-37 ms against oneDNN's 46-55 ms in bf16, 96-104 against 103-109 ms in float32
    (docs/model.md, item 24). In bf16 the windows are rounded before they are added, so the
    output carries ~1.4x oneDNN's rounding error (relative 2.4e-3 against 1.7e-3, both
    against float32); in float32 it agrees with oneDNN to 6e-7."""
    N, Ci, H, W = x.shape
    _, Co, kh, kw = weight.shape
    xl = x.permute(0, 2, 3, 1).reshape(N * H * W, Ci)  # free for a channels_last x
    wm = weight.permute(0, 2, 3, 1).reshape(Ci, kh * kw * Co)
    windows = (xl @ wm).view(N, H, W, kh, kw, Co)
    return fused.overlap_add(windows, tuple(stride), bias).permute(0, 3, 1, 2)


SUBPIXEL_CHANNELS = 4  # transposed convolutions to at most this many channels: _subpixel_forward


def _subpixel_applies(mod: nn.ConvTranspose2d) -> bool:
    (kh, kw), (sh, sw) = mod.kernel_size, mod.stride
    return (mod.out_channels <= SUBPIXEL_CHANNELS and kh % sh == 0 and kw % sw == 0
            and mod.groups == 1 and tuple(mod.padding) == (0, 0)
            and tuple(mod.dilation) == (1, 1) and tuple(mod.output_padding) == (0, 0))


def _subpixel_forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                      stride) -> torch.Tensor:
    """An unpadded transposed convolution whose kernel is a multiple ``m`` of its stride ``s``
    as one stride-1 convolution to ``s * s`` times the channels and a depth-to-space copy:
    output pixel ``(s i + p, s j + q)`` takes the ``m x m`` taps ``W[..., p + s a, q + s b]``
    at input pixels ``(i - a, j - b)``, a convolution with padding ``m - 1`` per phase
    ``(p, q)``. The same products as oneDNN's transposed kernel in another order (float32
    sums, one rounding). oneDNN runs that kernel slowly for few output channels: the paper
    decoder's last layer (48 -> 3, 30x30 -> 64x64, 800 images) took 113 ms in bf16 against
    38 ms this way, 218-227 against 85-88 ms in float32 (AMD EPYC, docs/model.md, item 27);
    for 48 output channels (its 96 -> 48 layer) this way was slower (184 against 160 ms), hence
    :data:`SUBPIXEL_CHANNELS`. Only the forward: the backward keeps oneDNN's transposed
    kernels (the sub-pixel weight gradient was 10x slower). Returns the output channels_last."""
    N = x.shape[0]
    Ci, Co, kh, kw = weight.shape
    sh, sw = stride
    mh, mw = kh // sh, kw // sw
    # wsub[(p, q, c), ci, u, v] = W[ci, c, p + s (m - 1 - u), q + s (m - 1 - v)]
    wsub = (weight.view(Ci, Co, mh, sh, mw, sw).flip(2, 4).permute(3, 5, 1, 0, 2, 4)
            .reshape(sh * sw * Co, Ci, mh, mw).contiguous(memory_format=torch.channels_last))
    y = F.conv2d(x, wsub, None if bias is None else bias.repeat(sh * sw), 1, (mh - 1, mw - 1))
    Hp, Wp = y.shape[2:]
    out = (y.permute(0, 2, 3, 1).reshape(N, Hp, Wp, sh, sw, Co).permute(0, 1, 3, 2, 4, 5)
           .reshape(N, Hp * sh, Wp * sw, Co))
    return out.permute(0, 3, 1, 2)


def _window_backward(g: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, stride,
                     need_x: bool, need_w: bool):
    """Input and weight gradients of an unpadded transposed convolution on a small input as
    two matrix products. Input pixel (i, j) wrote the k x k window at (s i, s j) of the
    output, so the windows of the output gradient, gathered into one (N H W, k k C_out) matrix
    (:func:`mtd.model.fused.windows`), give ``dx = windows @ W^T`` and ``dW = x^T @ windows``
    with W the (C_in, k k C_out) weight. For the paper decoder's 5x5 -> 13x13 layer
    (192 -> 96, 800 images) this took 37 ms in bf16 against oneDNN's 72 ms, 151 against
    162 ms in float32; on its 13x13 -> 30x30 layer the window matrix is 9x the output
    gradient and oneDNN is 2x faster, hence :data:`WINDOW_PIXELS`."""
    N, Co, OH, OW = g.shape
    Ci, _, kh, kw = weight.shape
    H, W = x.shape[2:]
    sh, sw = stride
    gl = g.permute(0, 2, 3, 1).contiguous()  # NHWC; free for a channels_last gradient
    windows = fused.windows(gl, (H, W), (kh, kw), (sh, sw)).view(N * H * W, kh * kw * Co)
    wm = weight.permute(0, 2, 3, 1).reshape(Ci, kh * kw * Co)
    gx = gw = None
    if need_x:
        gx = (windows @ wm.t()).view(N, H, W, Ci).permute(0, 3, 1, 2)
    if need_w:  # x^T as a copy for a bf16 product (Linear's docstring): 19.0 -> 15.2 ms
        xl = x.permute(0, 2, 3, 1).reshape(N * H * W, Ci)
        xt = fused.transposed(xl) if xl.dtype == torch.bfloat16 else xl.t()
        gw = (xt @ windows).view(Ci, kh, kw, Co).permute(0, 3, 1, 2).contiguous()
    return gx, gw


class Encoder(nn.Module):
    """Images (N, 3, H, W) float in [-0.5, 0.5] -> embedding (N, out_dim)."""

    def __init__(self, image_shape: Sequence[int], depth: int, kernels: Sequence[int],
                 act: str = "elu", norm: str = "layer"):
        super().__init__()
        h, w, c = image_shape
        self.image_shape = (int(h), int(w), int(c))
        sizes_h, sizes_w = conv_sizes(h, kernels), conv_sizes(w, kernels)
        if min(sizes_h + sizes_w) < 1:
            raise ValueError(f"image shape {tuple(image_shape)} is too small for encoder kernels "
                             f"{list(kernels)} (sizes {sizes_h}); {_KERNEL_HINT}")
        layers: list[nn.Module] = []
        inp = c
        for i, k in enumerate(kernels):
            ch = depth * 2 ** i
            tiny = sizes_h[i] * sizes_w[i] <= 4  # DreamerV2's last layer: 2x2 outputs
            layers.append((PatchConv2d if tiny else Conv2d)(inp, ch, k, stride=2))
            if norm == "layer":
                layers.append(ChannelNorm(ch))
            layers.append(activation(act))
            inp = ch
        self.net = nn.Sequential(*layers)
        self.out_dim = inp * sizes_h[-1] * sizes_w[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return run_layers(self.net, x).flatten(1)


class Decoder(nn.Module):
    """Features (N, inp) -> image means (N, 3, H, W) (unit-variance Gaussian)."""

    def __init__(self, inp: int, image_shape: Sequence[int], depth: int,
                 kernels: Sequence[int], act: str = "elu", norm: str = "layer"):
        super().__init__()
        h, w, c = image_shape
        if h != w or decoder_size(kernels) != h:
            raise ValueError(f"decoder kernels {list(kernels)} give {decoder_size(kernels)}x"
                             f"{decoder_size(kernels)} images, not {h}x{w}; {_KERNEL_HINT}")
        n = len(kernels)
        self.width = depth * 2 ** (n + 1)  # 32 * depth for DreamerV2's four layers
        self.linear = Linear(inp, self.width)
        chans = [c if i == n - 1 else depth * 2 ** (n - i - 2) for i in range(n)]
        # The first transposed convolution sees a 1x1 image, so it is a linear map from
        # ``width`` to k*k*channels; computed as one matrix product (much faster than the
        # transposed-convolution kernel), with the output laid out as an NHWC image. Its bias
        # is the convolution's, one per channel (not one per output position).
        self.k0, self.c0 = kernels[0], chans[0]
        self.first = Linear(self.width, self.k0 * self.k0 * self.c0, bias=False)
        self.first_bias = nn.Parameter(torch.zeros(self.c0))
        layers: list[nn.Module] = []
        if n > 1:
            layers += self._post(chans[0], act, norm)
        for i in range(1, n):
            layers.append(ConvTranspose2d(chans[i - 1], chans[i], kernels[i], stride=2))
            if i < n - 1:
                layers += self._post(chans[i], act, norm)
        self.net = nn.Sequential(*layers)
        self.channels_last = False  # set by the agent's precision policy

    @staticmethod
    def _post(ch: int, act: str, norm: str) -> list[nn.Module]:
        return ([ChannelNorm(ch)] if norm == "layer" else []) + [activation(act)]

    def reset_first(self) -> None:
        """Glorot init of :attr:`first` with the fans of the transposed convolution it is."""
        fans = self.k0 * self.k0 * (self.width + self.c0)
        bound = (6.0 / fans) ** 0.5
        nn.init.uniform_(self.first.weight, -bound, bound)
        nn.init.zeros_(self.first_bias)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = self.first(self.linear(feat))
        x = x.unflatten(-1, (self.k0, self.k0, self.c0)).permute(0, 3, 1, 2)  # NCHW view
        if not self.channels_last:
            x = x.contiguous()
        mods = list(self.net)
        if len(mods) >= 2 and isinstance(mods[0], ChannelNorm):  # the bias inside the norm
            return run_layers(mods[2:], mods[0](x, mods[1], pre=self.first_bias))
        return run_layers(mods, x + self.first_bias.view(-1, 1, 1).to(x.dtype))


class GRUCell(nn.Module):
    """DreamerV2's GRU: ``parts = LN(W [x, h] + b)``; reset, candidate, update = split(parts);
    ``cand = tanh(sigmoid(reset) * cand)``; ``u = sigmoid(update - 1)``;
    ``h' = u * cand + (1 - u) * h``. The gate arithmetic and the state stay in float32 under
    autocast (only the matrix product runs in 16 bits). x (N, inp), h (N, size) -> (N, size)."""

    def __init__(self, inp: int, size: int, update_bias: float = -1.0):
        super().__init__()
        self.size = size
        self.update_bias = update_bias
        self.linear = nn.Linear(inp + size, 3 * size)
        self.norm = nn.LayerNorm(3 * size, eps=LN_EPS)  # always, as DreamerV2's RSSM builds it

    def forward(self, x: torch.Tensor, h: torch.Tensor, linear=None) -> torch.Tensor:
        """``linear`` replaces :attr:`linear` (a :class:`DeferredLinear` inside a loop)."""
        parts = (linear or self.linear)(torch.cat([x, h.to(x.dtype)], -1))
        if rollout_fusable(parts):
            return gru_gates(parts, self.norm, self.update_bias, h)  # same math, one pass
        parts = self.norm(parts.float())
        reset, cand, update = parts.chunk(3, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update + self.update_bias)
        return torch.lerp(h.float(), cand, update)  # update * cand + (1 - update) * h


def layer_norm_f32(norm: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Applies ``norm`` (LayerNorm or Identity) in float32."""
    if isinstance(norm, nn.LayerNorm):
        return F.layer_norm(x.float(), norm.normalized_shape, norm.weight, norm.bias, norm.eps)
    return x


PACK_ROWS = 64  # loops of at most this many rows multiply with packed bf16 weights
_PACKING: bool | None = None


def _packing_available() -> bool:
    """Whether this PyTorch has oneDNN's linear-weight packing ops (``MTD_PACKED_LINEAR=0``
    turns them off)."""
    global _PACKING
    if _PACKING is None:
        _PACKING = (os.environ.get("MTD_PACKED_LINEAR", "1").strip().lower()
                    not in ("0", "false", "no")
                    and torch.backends.mkldnn.is_available()
                    and hasattr(torch.ops.mkldnn, "_reorder_linear_weight")
                    and hasattr(torch.ops.mkldnn, "_linear_pointwise"))
    return _PACKING


class DeferredLinear:
    """A linear layer applied at every step of a loop, whose weight gradient is computed once.

    Plain autograd computes ``dW += g_t^T x_t`` at every step of a recurrence: for the GRU
    at batch 16 that is 50 thin products and 50 read-modify-writes of a 3072 x 2048 gradient.
    Here every step only saves ``(x_t, g_t)``; the backward of the first step (which autograd
    runs last, since every later step depends on it) computes ``dW = G^T X`` and
    ``db = sum G`` in one product over all steps. The gradient is the same sum.

    ``dtype`` is the compute dtype (the autocast dtype, or float32); the weight is cast once.
    Use a new instance for every forward pass; call it as ``lin(x)`` with x (N, in).
    """

    def __init__(self, layer: nn.Linear, dtype: torch.dtype):
        self.layer = layer
        self.weight = layer.weight.detach().to(dtype)
        self.bias = None if layer.bias is None else layer.bias.detach().to(dtype)
        self.pairs: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.calls = 0
        self.packed: dict[str, torch.Tensor] = {}  # oneDNN-packed W and W^T, see _product

    def _product(self, x: torch.Tensor, transposed: bool) -> torch.Tensor:
        """``x @ W^T (+ b)``, or ``x @ W`` for the input gradient. A bf16 CPU loop at a small
        batch multiplies with the weight reordered once into oneDNN's blocked layout (what
        ``torch.compile``'s CPU freezing does, through the same ops): oneDNN otherwise
        reorders the weight at every call. At the paper loop's 16 rows: the GRU's product
        316 us against 512 (forward) and 305 against 594 (input gradient), the 1024 x 1024
        ones 49 against 115 and 48 against 136; packing all four weights both ways (W^T
        transposed by :func:`mtd.model.fused.transposed`) ~9 ms per update, once
        (docs/model.md)."""
        if not (x.shape[0] <= PACK_ROWS and self.weight.dtype == torch.bfloat16
                and x.device.type == "cpu" and _packing_available()):
            if transposed:
                return x @ self.weight
            return F.linear(x, self.weight, self.bias)
        key = "t" if transposed else "w"
        if key not in self.packed:
            w = fused.transposed(self.weight) if transposed else self.weight
            self.packed[key] = torch.ops.mkldnn._reorder_linear_weight(w, x.shape[0])
        return torch.ops.mkldnn._linear_pointwise(
            x.contiguous(), self.packed[key], None if transposed else self.bias, "none", [], "")

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        index = self.calls
        self.calls += 1
        if self.layer.bias is None:
            return _DeferredLinearFn.apply(x, self.layer.weight, None, self, index)
        return _DeferredLinearFn.apply(x, self.layer.weight, self.layer.bias, self, index)


class PackedLinear:
    """``F.linear(x, W, b)`` without autograd with W cast to bf16 and reordered once into
    oneDNN's blocked layout, for a rollout that multiplies the same weight many times (the
    imagination: 15 steps of 755 rows at paper size). oneDNN otherwise reorders the weight at
    every call; for these rows that pays where the input width is not a multiple of the
    kernel's blocks or the weight is large: the actor's first layer (2070 -> 400) 1.42
    against 2.02 ms per call, the GRU (2048 -> 3072) 5.0 against 5.95 ms, 400 -> 400 0.14
    against 0.17 ms; packing costs 0.46, 1.37 and 0.16 ms once. (A 1024 -> 1024 product is
    slower packed, 1.41 against 0.91 ms, and stays plain.) :func:`packable` says where."""

    def __init__(self, layer: nn.Linear, rows: int):
        w = layer.weight.detach().to(torch.bfloat16)
        self.packed = torch.ops.mkldnn._reorder_linear_weight(w, rows)
        self.bias = None if layer.bias is None else layer.bias.detach().to(torch.bfloat16)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.mkldnn._linear_pointwise(x.to(torch.bfloat16).contiguous(),
                                                  self.packed, self.bias, "none", [], "")


def packable(x: torch.Tensor) -> bool:
    """Whether a rollout on ``x`` may use :class:`PackedLinear`: CPU under bf16 autocast,
    autograd off, oneDNN's packing ops present (``MTD_PACKED_LINEAR`` not 0)."""
    return (x.device.type == "cpu" and not torch.is_grad_enabled()
            and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16 and _packing_available()
            and not torch.compiler.is_compiling())


class _DeferredLinearFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, lin: DeferredLinear, index: int):
        xc = x.to(lin.weight.dtype)
        ctx.lin, ctx.index, ctx.x_dtype = lin, index, x.dtype
        ctx.save_for_backward(xc)
        return lin._product(xc, transposed=False)

    @staticmethod
    def backward(ctx, g):
        (xc,) = ctx.saved_tensors
        lin: DeferredLinear = ctx.lin
        g = g.to(lin.weight.dtype)
        gx = lin._product(g, transposed=True).to(ctx.x_dtype) if ctx.needs_input_grad[0] else None
        lin.pairs.append((xc, g))
        gw = gb = None
        if ctx.index == 0:  # the last backward of the loop: all pairs are in
            xs = torch.cat([p[0] for p in lin.pairs])
            gs = torch.cat([p[1] for p in lin.pairs])
            lin.pairs.clear()
            if gs.dtype == torch.float16:  # a sum over all steps of scaled gradients
                gs, xs = gs.float(), xs.float()  # can overflow fp16's range
            gw = (gs.t() @ xs).to(lin.layer.weight.dtype)
            if lin.layer.bias is not None:
                gb = gs.float().sum(0).to(lin.layer.bias.dtype)
        return gx, gw, gb, None, None
