"""LayerNorm + ELU for bf16 activations on CPU: float32 parameter gradients, in one pass.

Under CPU bf16 autocast, PyTorch (2.13) runs ``layer_norm`` on the bf16 input with float32
weights, and its backward then gets the weight and bias gradients badly wrong: they are sums
over all rows (pixels x images), and measured against float32 on the same input and output
gradient their relative error grows with the row count, 3 % at 1,000 rows, 22 % at 100,000
and 48-59 % at the 768,800 rows of the paper encoder's first layer (docs/model.md). The input
gradient is fine (bf16 rounding, 2e-3). Two ways out:

* :class:`mtd.model.nets.LayerNorm` normalises 16-bit CPU inputs in float32, the simple fix,
  used for small tensors (and whatever this module does not take);
* :func:`ln_elu` here: LayerNorm and the ELU after it in one compiled pass over the bf16 rows
  (numba, :mod:`mtd.model.ln_elu_kernels`), float32 statistics and arithmetic rounded once
  to bf16 at the output, and float32 parameter gradients reduced per block of 128 rows
  (relative error ~1e-7 against float32 at any row count). Against float32 LayerNorm + ELU
  in the same process it makes a paper-size update 1.30x faster, a laptop-size one 1.19x;
  it is also faster than PyTorch's (wrong) bf16 LayerNorm + ELU (~1.1x at both sizes).

Output and input gradient agree with the float32 formula to bf16 rounding (one rounding
instead of PyTorch's two); NaN propagates. :func:`norm_act` is the entry point: the fused
kernel for a contiguous bf16 CPU tensor of at least :data:`MIN_ELEMENTS` elements with an
``nn.LayerNorm`` (float32 parameters) followed by ``nn.ELU(alpha=1)``, outside
``torch.compile``; otherwise ``act(norm(x))``, so float32 and CUDA runs are plain PyTorch.
``MTD_FUSED_NORM=0`` in the environment turns the kernel off (float32 LayerNorm then).
The kernels' first use in a process with a cold numba cache compiles them (~7 s).

Two more kernels (:mod:`mtd.model.step_kernels`) serve rollouts without autograd, where
every step is a few products and many small elementwise passes over (N, 1024)-sized tensors
(the imagination: N = 755 start states at paper size): :func:`gru_gates` (the GRU's
LayerNorm, gates and update in one pass: 1.6 ms against 6.1 ms of PyTorch ops per paper-size
step) and :func:`sample_onehot_bf16` / :func:`sample_index_bf16` (the prior's one-hot samples
or their classes, 1.2 ms against 2.7 ms).
They are taken where :func:`rollout_fusable` holds; the training path with autograd and
float32 runs keep the PyTorch ops.

Linear layers whose input holds the one-hot z (:mod:`mtd.model.onehot_kernels`,
:class:`mtd.model.nets.OneHotLinear`): :func:`gather_add` adds the weight rows of the
classes instead of multiplying the one-hot block, :func:`scatter_rows` is its weight
gradient (docs/model.md, item 28).

Two layout copies (:mod:`mtd.model.layout_kernels`) stand in for strided ``contiguous()``
copies that PyTorch makes slowly: :func:`transposed` (a weight's transpose, for its packed
input-gradient product) and :func:`windows` (the window matrix of a transposed
convolution's gradient); :func:`overlap_add`, the adjoint of :func:`windows`, finishes a
transposed convolution computed as a product.
"""

from __future__ import annotations

import os
import threading
from types import SimpleNamespace

import numpy as np
import torch
from torch import nn

__all__ = ["norm_act", "ln_elu", "fusable", "fused_available", "rollout_fusable", "gru_gates",
           "sample_onehot_bf16", "sample_index_bf16", "onehot_fusable", "gather_add",
           "scatter_rows", "transposed", "windows", "overlap_add", "images_fusable",
           "preprocess_bf16", "image_nll", "MIN_ELEMENTS"]

MIN_ELEMENTS = 1 << 16  # smaller tensors take the float32 LayerNorm (launch costs dominate)
_LOCK = threading.Lock()  # one caller at a time into numba's thread pool
_KERNELS = None
_AVAILABLE: bool | None = None
_NUMBA: bool | None = None


def _kernels() -> SimpleNamespace:
    """numba and the kernel modules, imported on first use (after
    :func:`mtd.model.kernel_cache.ensure` has put them in numba's cache)."""
    global _KERNELS
    if _KERNELS is None:
        import numba

        from mtd.model import kernel_cache

        kernel_cache.ensure()
        from mtd.model import (image_kernels, layout_kernels, ln_elu_kernels, onehot_kernels,
                               step_kernels)

        _KERNELS = SimpleNamespace(numba=numba, ln_elu=ln_elu_kernels, step=step_kernels,
                                   layout=layout_kernels, image=image_kernels,
                                   onehot=onehot_kernels)
    return _KERNELS


def fused_available() -> bool:
    """Whether :func:`norm_act` may use the kernel: numba importable, ``MTD_FUSED_NORM`` not
    ``0``/``false``/``no``."""
    global _AVAILABLE
    if _AVAILABLE is None:
        on = os.environ.get("MTD_FUSED_NORM", "1").strip().lower() not in ("0", "false", "no")
        _AVAILABLE = on and numba_available()
    return _AVAILABLE


def numba_available() -> bool:
    """Whether numba imports (the layout copies below need nothing else)."""
    global _NUMBA
    if _NUMBA is None:
        try:
            import numba  # noqa: F401

            _NUMBA = True
        except ImportError:
            _NUMBA = False
    return _NUMBA


def _bits(t: torch.Tensor) -> np.ndarray:
    """A contiguous bf16 tensor's memory as a (rows, last dim) uint16 array (no copy)."""
    return _raw(t).reshape(-1, t.shape[-1])


def _run(kernel, *args):
    with _LOCK:
        match_threads()
        return kernel(*args)


def match_threads() -> None:
    """Gives numba's parallel kernels, in the calling thread, as many threads as PyTorch's
    intra-op pool (starting numba's thread pool first, see :func:`_launch_numba_pool`)."""
    numba = _kernels().numba
    want = torch.get_num_threads()
    _launch_numba_pool(numba, want)
    threads = max(1, min(want, numba.config.NUMBA_NUM_THREADS))
    if numba.get_num_threads() != threads:
        numba.set_num_threads(threads)


_POOL_STARTED = False


def _launch_numba_pool(numba, torch_threads: int) -> None:
    """Starts numba's thread pool once per process and puts PyTorch's thread count back.

    numba's OpenMP threading layer shares PyTorch's libgomp, and starting its pool sets
    OpenMP's thread count in the calling thread to ``NUMBA_NUM_THREADS`` (all cores), which is
    what PyTorch's ``get_num_threads`` reads and oneDNN and ATen then use: a learner given
    one CPU (``run.learner_cpus: 1``, or a test with one torch thread) silently ran its
    convolutions and products on two, beside the env actors on the same cores (two such
    processes side by side: 33-37 s per 100 tiny updates against 8 s alone)."""
    global _POOL_STARTED
    if _POOL_STARTED:
        return
    numba.get_num_threads()  # launches the pool
    if torch.get_num_threads() != torch_threads:
        torch.set_num_threads(torch_threads)
    _POOL_STARTED = True


class _LNELU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, eps, pre):
        rows, C = x.numel() // x.shape[-1], x.shape[-1]
        y = torch.empty_like(x, memory_format=torch.contiguous_format)
        mean, rstd = torch.empty(rows), torch.empty(rows)
        pre_ = torch.zeros(C) if pre is None else pre.detach()
        _run(_kernels().ln_elu.forward, _bits(x), pre_.numpy(), weight.detach().numpy(),
             bias.detach().numpy(), np.float32(eps), _bits(y), mean.numpy(), rstd.numpy())
        ctx.save_for_backward(x, weight, bias, mean, rstd, pre_)
        ctx.has_pre = pre is not None
        return y

    @staticmethod
    def backward(ctx, dy):
        from mtd.model.ln_elu_kernels import BLOCK

        x, weight, bias, mean, rstd, pre = ctx.saved_tensors
        dy = dy.to(torch.bfloat16).contiguous()  # the next layer's bf16 product gives bf16
        blocks, C = (mean.numel() + BLOCK - 1) // BLOCK, x.shape[-1]
        dx = torch.empty_like(x, memory_format=torch.contiguous_format)
        dgamma, dbeta, dpre = (torch.empty(blocks, C) for _ in range(3))
        _run(_kernels().ln_elu.backward, _bits(x), pre.numpy(), _bits(dy),
             weight.detach().numpy(), bias.detach().numpy(), mean.numpy(), rstd.numpy(),
             _bits(dx), dgamma.numpy(), dbeta.numpy(), dpre.numpy())
        return dx, dgamma.sum(0), dbeta.sum(0), None, dpre.sum(0) if ctx.has_pre else None


def ln_elu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float,
           pre: torch.Tensor | None = None) -> torch.Tensor:
    """``ELU(LayerNorm(x + pre))`` over the last dimension of a contiguous bf16 CPU tensor with
    float32 ``weight`` and ``bias`` (1-D, the size of the last dimension) and optionally a
    float32 ``pre``, the bias of the layer before (added in float32, its gradient summed from
    the float32 input gradient: that layer then needs no bias gradient of its own); bf16
    output, differentiable in all four."""
    if x.dtype != torch.bfloat16 or x.device.type != "cpu" or not x.is_contiguous():
        raise ValueError(f"ln_elu needs a contiguous bf16 CPU tensor, got {x.dtype} on "
                         f"{x.device.type} (contiguous: {x.is_contiguous()})")
    for name, p in (("weight", weight), ("bias", bias), ("pre", pre)):
        if p is None and name == "pre":
            continue
        if p.dtype != torch.float32 or p.device.type != "cpu" or p.shape != x.shape[-1:]:
            raise ValueError(f"ln_elu needs a float32 CPU {name} of shape "
                             f"({x.shape[-1]},), got {p.dtype} {tuple(p.shape)}")
    return _LNELU.apply(x, weight, bias, eps, pre)


def norm_act(norm: nn.Module, act: nn.Module, x: torch.Tensor,
             pre: torch.Tensor | None = None) -> torch.Tensor:
    """``act(norm(x + pre))`` (``pre`` a bias over the last dimension, or None); with the fused
    kernel where it applies (see the module docstring)."""
    if fusable(norm, act, x):
        return ln_elu(x, norm.weight, norm.bias, norm.eps, pre)
    return act(norm(x if pre is None else x + pre))


def fusable(norm: nn.Module, act: nn.Module, x: torch.Tensor) -> bool:
    """Whether :func:`norm_act` takes the fused kernel for ``act(norm(x))``."""
    return (isinstance(norm, nn.LayerNorm) and type(act) is nn.ELU and act.alpha == 1.0
            and x.dtype == torch.bfloat16 and x.device.type == "cpu"
            and x.numel() >= MIN_ELEMENTS and x.is_contiguous()
            and len(norm.normalized_shape) == 1 and norm.weight is not None
            and norm.bias is not None and norm.weight.dtype == torch.float32
            and fused_available() and not torch.compiler.is_compiling())


# -- rollout steps without autograd (imagination) ----------------------------------------------

def rollout_fusable(x: torch.Tensor) -> bool:
    """Whether the rollout kernels below take ``x``: a contiguous bf16 CPU tensor of at least
    :data:`MIN_ELEMENTS` elements, autograd off (they have no backward), kernels available."""
    return x.numel() >= MIN_ELEMENTS and fused_available() and _rollout_input(x)


def _rollout_input(x: torch.Tensor) -> bool:
    return (x.dtype == torch.bfloat16 and x.device.type == "cpu" and not torch.is_grad_enabled()
            and x.is_contiguous() and not torch.compiler.is_compiling())


def gru_gates(parts: torch.Tensor, norm: nn.LayerNorm, update_bias: float,
              h: torch.Tensor) -> torch.Tensor:
    """DreamerV2's GRU after its product, in one pass over the bf16 pre-activations:
    ``r, c, u = split(norm(parts))``, ``lerp(h, tanh(sigmoid(r) * c), sigmoid(u + update_bias))``
    in float32 (what :class:`mtd.model.nets.GRUCell` computes with PyTorch ops: one float32
    copy of ``parts``, a LayerNorm and five elementwise passes). parts (N, 3D) bf16, h (N, D);
    returns the new state (N, D) float32. No autograd (see :func:`rollout_fusable`)."""
    # h's shape in full: the kernel writes parts' N rows into a buffer shaped as h (fewer rows
    # wrote past its end; more left rows of uninitialised memory)
    if (not _rollout_input(parts) or parts.dim() != 2 or parts.shape[1] % 3
            or tuple(h.shape) != (parts.shape[0], parts.shape[1] // 3)):
        raise ValueError(f"gru_gates needs contiguous bf16 CPU pre-activations (N, 3D) without "
                         f"autograd and h (N, D); got {parts.dtype} {tuple(parts.shape)}, h "
                         f"{tuple(h.shape)}")
    if (norm.weight is None or norm.bias is None or norm.weight.dtype != torch.float32
            or tuple(norm.normalized_shape) != (parts.shape[1],)):
        raise ValueError(f"gru_gates needs a LayerNorm over {parts.shape[1]} with float32 "
                         f"weight and bias")
    h = h.float().contiguous()
    out = torch.empty_like(h)
    _run(_kernels().step.gru_gates, _bits(parts), norm.weight.detach().numpy(),
         norm.bias.detach().numpy(), np.float32(norm.eps), np.float32(update_bias), h.numpy(),
         out.numpy())
    return out


def sample_onehot_bf16(logits: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """One-hot samples of categorical bf16 ``logits`` (N, S, C) at the uniforms ``u`` (N, S),
    flattened to (N, S * C) bf16; see :func:`sample_index_bf16`."""
    return _sample_bf16(logits, u, onehot=True)[1]


def sample_index_bf16(logits: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The sampled classes of categorical bf16 ``logits`` (N, S, C) at the uniforms ``u``
    (N, S), as int32 indices (N, S), no one-hot: the inverse-CDF sampling of
    :func:`mtd.model.rssm.sample_index` (float32 softmax, index ``#{cdf < u}``) in one pass,
    without the float32 copy of the logits. The CDF is summed in float32 as there, though not
    in the same order of roundings, so a uniform within a float32 rounding of a CDF step may
    pick the neighbouring class. No autograd (see :func:`rollout_fusable`)."""
    return _sample_bf16(logits, u, onehot=False)[0]


def _sample_bf16(logits: torch.Tensor, u: torch.Tensor, onehot: bool):
    if not _rollout_input(logits) or logits.dim() != 3 or tuple(u.shape) != logits.shape[:2]:
        raise ValueError(f"sampling needs contiguous bf16 CPU logits (N, S, C) without "
                         f"autograd and uniforms (N, S); got {logits.dtype} "
                         f"{tuple(logits.shape)}, u {tuple(u.shape)}")
    n, s, c = logits.shape
    index = torch.empty(n, s, dtype=torch.int32)
    out = torch.empty(n if onehot else 0, s * c, dtype=torch.bfloat16)
    _run(_kernels().step.sample_bf16, _bits(logits).reshape(n, s, c),
         u.float().contiguous().numpy(), index.numpy(), _raw(out))
    return index, out


# -- linear layers on one-hot inputs -----------------------------------------------------------

def onehot_fusable(x: torch.Tensor) -> bool:
    """Whether :func:`gather_add` and :func:`scatter_rows` take ``x``'s dtype and device (CPU
    bf16 or float32, numba present, ``MTD_ONEHOT_GATHER`` not 0, outside ``torch.compile``)."""
    return (x.device.type == "cpu" and x.dtype in (torch.bfloat16, torch.float32)
            and numba_available() and not torch.compiler.is_compiling()
            and os.environ.get("MTD_ONEHOT_GATHER", "1").strip().lower()
            not in ("0", "false", "no"))


def _onehot_args(x: torch.Tensor, index: torch.Tensor, rows: int, what: str):
    """Checks and the raw arrays of :func:`gather_add` / :func:`scatter_rows`."""
    if (not onehot_fusable(x) or x.dim() != 2 or not x.is_contiguous() or index.dim() != 2
            or index.dtype != torch.int32 or index.shape[0] != x.shape[0]
            or index.shape[1] == 0 or rows % index.shape[1] or not index.is_contiguous()):
        raise ValueError(f"{what} needs a contiguous (R, O) bf16/float32 CPU tensor, int32 "
                         f"indices (R, S) and S C weight rows; got {x.dtype} "
                         f"{tuple(x.shape)}, indices {index.dtype} {tuple(index.shape)}, "
                         f"{rows} rows")
    classes = rows // index.shape[1]
    if _run(_kernels().onehot.outside, index.numpy(), classes):
        raise ValueError(f"{what}: indices must lie in [0, {classes}), got "
                         f"[{int(index.min())}, {int(index.max())}]")
    raw = _raw(x)
    return raw.view(np.uint32) if x.dtype == torch.float32 else raw


def gather_add(out: torch.Tensor, index: torch.Tensor, wz: torch.Tensor) -> torch.Tensor:
    """``out[r] += sum_s wz[s C + index[r, s]]`` in place and returned: out (R, O) contiguous
    bf16 or float32, index (R, S) int32 classes in [0, C), wz (S C, O) float32 (the one-hot
    block's weight columns, transposed). Equal to adding ``onehot(index) @ wz`` (S C
    multiply-adds per output for S reads), summed in float32 with one rounding. No autograd."""
    if wz.dim() != 2 or wz.dtype != torch.float32 or wz.shape[1] != out.shape[-1]:
        raise ValueError(f"gather_add needs float32 weight rows (S C, {out.shape[-1]}), got "
                         f"{wz.dtype} {tuple(wz.shape)}")
    raw = _onehot_args(out, index, wz.shape[0], "gather_add")
    _run(_kernels().onehot.gather_add, raw, index.numpy(), wz.contiguous().numpy())
    return out


def scatter_rows(g: torch.Tensor, index: torch.Tensor, rows: int) -> torch.Tensor:
    """The weight gradient of :func:`gather_add`'s rows: (rows, O) float32 with row ``s C + k``
    the sum of ``g[r]`` over the rows r whose categorical s is k (``onehot(index)^T @ g``).
    g (R, O) contiguous bf16 or float32, index (R, S) int32, ``rows`` = S C. Rows added in
    order, so the same bits at any thread count."""
    raw = _onehot_args(g, index, rows, "scatter_rows")
    out = torch.empty(rows, g.shape[1])
    _run(_kernels().onehot.scatter_rows, raw, index.numpy(), out.numpy())
    return out


# -- layout copies -----------------------------------------------------------------------------

def _raw(t: torch.Tensor) -> np.ndarray:
    """A contiguous CPU tensor's memory as a numpy array of its shape (16-bit types as uint16)."""
    if t.element_size() == 2 and t.dtype in (torch.bfloat16, torch.float16):
        return t.view(torch.int16).numpy().view(np.uint16)
    return t.numpy()


def _layout_copy(x: torch.Tensor) -> bool:
    return (x.device.type == "cpu" and x.dtype in (torch.bfloat16, torch.float16, torch.float32)
            and numba_available() and not torch.compiler.is_compiling())


def transposed(w: torch.Tensor) -> torch.Tensor:
    """``w.t().contiguous()`` of a 2-D tensor; by tiles in numba for CPU bf16/fp16/float32
    (PyTorch copies a transposed 16-bit matrix element by element: 7.0 ms against 3.3 ms for
    the paper GRU's 3072 x 2048 bf16 weight)."""
    if w.dim() != 2 or not _layout_copy(w):
        return w.t().contiguous()
    out = w.new_empty(w.shape[1], w.shape[0])
    _run(_kernels().layout.transpose, _raw(w.contiguous()), _raw(out))
    return out


def windows(x: torch.Tensor, size: tuple[int, int], kernel: tuple[int, int],
            stride: tuple[int, int]) -> torch.Tensor:
    """The ``kernel`` windows of an NHWC tensor x (N, OH, OW, C) at ``stride``, at the
    ``size`` = (H, W) grid of window origins: (N, H, W, kh, kw, C), element
    ``[n, i, j, a, b] = x[n, s_h i + a, s_w j + b]``. In numba for CPU bf16/fp16/float32
    (18.3 ms against 3.9 ms for the paper decoder's 5x5 grid of 5x5 windows over
    800 x 13 x 13 x 96 bf16, as a strided view's ``contiguous()``)."""
    N, OH, OW, C = x.shape
    (H, W), (kh, kw), (sh, sw) = size, kernel, stride
    if sh * (H - 1) + kh > OH or sw * (W - 1) + kw > OW:
        raise ValueError(f"windows {kernel} at stride {stride} on a {size} grid do not fit in "
                         f"{OH} x {OW}")
    if not _layout_copy(x):
        x = x.contiguous()
        return x.as_strided((N, H, W, kh, kw, C),
                            (OH * OW * C, sh * OW * C, sw * C, OW * C, C, 1)).contiguous()
    out = x.new_empty(N, H, W, kh, kw, C)
    _run(_kernels().layout.windows, _raw(x.contiguous()), _raw(out), sh, sw)
    return out


def overlap_add(win: torch.Tensor, stride: tuple[int, int],
                bias: torch.Tensor | None = None) -> torch.Tensor:
    """The adjoint of :func:`windows`: windows ``win`` (N, H, W, kh, kw, C) added up into an
    NHWC image (N, (H - 1) s_h + kh, (W - 1) s_w + kw, C), window (i, j) at
    ``(s_h i, s_w j)``, plus a per-channel ``bias`` (C,) if given; in ``win``'s dtype, summed
    in float32 (in numba for CPU bf16/float32, one rounding per output; else PyTorch adds,
    one per window). No autograd."""
    N, H, W, kh, kw, C = win.shape
    sh, sw = stride
    OH, OW = (H - 1) * sh + kh, (W - 1) * sw + kw
    if bias is not None and tuple(bias.shape) != (C,):
        raise ValueError(f"overlap_add: bias of shape ({C},) expected, got {tuple(bias.shape)}")
    out = win.new_empty(N, OH, OW, C)
    if _layout_copy(win) and win.dtype != torch.float16:
        b = torch.zeros(C) if bias is None else bias.detach().float().contiguous()
        src, dst = _raw(win.contiguous()), _raw(out)
        if win.dtype == torch.float32:  # the kernel takes float32 as its bits
            src, dst = src.view(np.uint32), dst.view(np.uint32)
        _run(_kernels().layout.overlap_add, src.reshape(N, H, W, kh, kw * C), b.numpy(),
             dst.reshape(N, OH, OW * C), sh, sw)
        return out
    out.zero_()
    for a in range(kh):
        for b in range(kw):
            out[:, a:a + sh * (H - 1) + 1:sh, b:b + sw * (W - 1) + 1:sw] += win[:, :, :, a, b]
    return out if bias is None else out + bias.to(out.dtype)


# -- images ------------------------------------------------------------------------------------

def images_fusable(image: torch.Tensor) -> bool:
    """Whether :func:`preprocess_bf16` / :func:`image_nll` take these uint8 CPU images."""
    return (image.dtype == torch.uint8 and image.device.type == "cpu" and image.dim() >= 3
            and numba_available() and not torch.compiler.is_compiling())


def _image_rows(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().reshape(-1, t.shape[-3] * t.shape[-2] * t.shape[-1])


def preprocess_bf16(image: torch.Tensor) -> torch.Tensor:
    """``bf16(image / 255 - 0.5)`` of uint8 images (..., H, W, C) in one pass (what autocast's
    cast of :func:`mtd.model.worldmodel.preprocess_images`' float32 gives, without the three
    float32 passes and the cast)."""
    if not images_fusable(image):
        raise ValueError(f"preprocess_bf16 needs uint8 CPU images (..., H, W, C), got "
                         f"{image.dtype} {tuple(image.shape)} on {image.device.type}")
    out = torch.empty(image.shape, dtype=torch.bfloat16)
    _run(_kernels().image.preprocess_bf16, _image_rows(image).numpy(), _raw(_image_rows(out)))
    return out


class _ImageNLL(torch.autograd.Function):
    @staticmethod
    def forward(ctx, mean, image):
        m, img = _image_rows(mean), _image_rows(image)
        out = torch.empty(img.shape[0])
        k = _kernels().image
        _run(k.nll_bf16 if m.dtype == torch.bfloat16 else k.nll_f32, _raw(m), img.numpy(),
             out.numpy())
        ctx.save_for_backward(m, img)
        ctx.mean_shape = mean.shape
        return out.view(mean.shape[:-3])

    @staticmethod
    def backward(ctx, g):
        m, img = ctx.saved_tensors
        out = torch.empty_like(m)
        k = _kernels().image
        _run(k.nll_grad_bf16 if m.dtype == torch.bfloat16 else k.nll_grad_f32, _raw(m),
             img.numpy(), g.float().contiguous().reshape(-1).numpy(), _raw(out))
        return out.view(ctx.mean_shape), None


def image_nll(mean: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """:func:`mtd.model.losses.image_nll` of image means (..., H, W, C), float32 or bf16,
    against uint8 images, the target ``image / 255 - 0.5`` formed on the fly: one pass
    forward, one backward (the gradient in the means' dtype), instead of a float32 target,
    a float32 copy of the means and four elementwise passes each way. Sums in float32."""
    if (not images_fusable(image) or mean.shape != image.shape or mean.device.type != "cpu"
            or mean.dtype not in (torch.float32, torch.bfloat16)):
        raise ValueError(f"image_nll needs float32/bf16 CPU means and uint8 CPU images of one "
                         f"shape, got {mean.dtype} {tuple(mean.shape)} and {image.dtype} "
                         f"{tuple(image.shape)}")
    return _ImageNLL.apply(mean, image)
