"""The RSSM's posterior loop over time as one autograd function with a hand-written backward.

:meth:`mtd.model.rssm.RSSM.observe` runs, at every one of the L steps of a batch of windows,
four matrix products on B rows (B = 16 at paper size: the GRU's 2048 -> 3072 and three
1024 -> 1024) and between them LayerNorm + ELU twice, the GRU's LayerNorm and gates, a softmax
and a straight-through sample. With PyTorch ops and autograd that is ~140 op calls per step
(~16,000 per update, forward and backward) whose launch costs exceed the products' time.
:func:`observe` computes the same function with the products as before
(:class:`mtd.model.nets.DeferredLinear`'s, oneDNN-packed bf16 weights at small batches, one
``G^T X`` weight gradient per layer for the whole loop) and everything else in four numba
kernels per step each way (:mod:`mtd.model.loop_kernels`, float32). Measured at paper size
(B 16, L 50, forward + backward): docs/model.md, item 17.

Precision follows the reference path: the products run in the compute dtype (bf16 under CPU
autocast, else float32), everything between them in float32; the state ``h``, the samples
``z`` and their gradients are float32, the logits come out in the compute dtype. One
difference in rounding: the posterior's pre-activation ``W_h h + post_in`` is summed in
float32 here, where the reference adds the two bf16 terms in bf16.

It applies (:func:`applies`) to a CPU RSSM with LayerNorm and ELU(1) (DreamerV2's), float32
or bf16 compute, with autograd on, numba importable, outside ``torch.compile``;
``MTD_FUSED_LOOP=0`` turns it off. Elsewhere the reference loop of PyTorch ops runs.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import nn

from mtd.model import fused
from mtd.model.nets import WIDE_INPUT

__all__ = ["applies", "observe", "enabled"]

_ENABLED: bool | None = None
_KERNELS = None


def enabled() -> bool:
    """numba importable and ``MTD_FUSED_LOOP`` not ``0``/``false``/``no``."""
    global _ENABLED
    if _ENABLED is None:
        on = os.environ.get("MTD_FUSED_LOOP", "1").strip().lower() not in ("0", "false", "no")
        _ENABLED = on and fused.numba_available()
    return _ENABLED


def _k():
    global _KERNELS
    if _KERNELS is None:
        from mtd.model import kernel_cache

        kernel_cache.ensure()
        from mtd.model import loop_kernels

        _KERNELS = loop_kernels
    return _KERNELS


def applies(rssm: nn.Module, embed: torch.Tensor, dtype: torch.dtype) -> bool:
    """Whether :func:`observe` computes ``rssm``'s loop for inputs like ``embed`` at compute
    dtype ``dtype``."""
    norms = (rssm.img_in_norm, rssm.post_norm, rssm.gru.norm)
    return (enabled() and embed.device.type == "cpu" and dtype in (torch.float32, torch.bfloat16)
            and all(isinstance(n, nn.LayerNorm) and n.weight is not None and n.bias is not None
                    for n in norms)
            and type(rssm.act) is nn.ELU and rssm.act.alpha == 1.0
            and rssm.img_in_stoch.bias is not None and rssm.gru.linear.bias is not None
            and rssm.post_h.bias is None and rssm.post_out.bias is not None
            and all(p.dtype == torch.float32 for p in rssm.parameters())
            and not torch.compiler.is_compiling())


def observe(rssm: nn.Module, post_in: torch.Tensor, a_in: torch.Tensor, keep: torch.Tensor,
            noise: torch.Tensor | None, dtype: torch.dtype):
    """The posterior loop of :meth:`mtd.model.rssm.RSSM.observe`.

    post_in (B, L, hidden): the posterior's first-layer input from embedding and task;
    a_in (B, L, hidden) float32: the action input (zero at resets); keep (B, L): 0 where a
    window resets (state and previous action set to zero), else 1; noise (L, B, stoch)
    uniforms, or None for the posterior modes; ``dtype`` the products' compute dtype.
    Returns h (B, L, deter) and z (B, L, zdim) float32 (z with straight-through gradients)
    and the logits (B, L, stoch, classes) in ``dtype``.
    """
    B, L = post_in.shape[:2]
    if noise is not None and tuple(noise.shape) != (L, B, rssm.stoch):  # the kernels index it
        raise ValueError(f"noise must be (L, B, stoch) = {(L, B, rssm.stoch)} uniforms, got "
                         f"{tuple(noise.shape)}")
    norms = (rssm.img_in_norm, rssm.gru.norm, rssm.post_norm)
    spec = dict(rssm=rssm, keep=keep.detach().float().contiguous(), dtype=dtype,
                noise=None if noise is None else noise.detach().float().contiguous(),
                eps=tuple(np.float32(n.eps) for n in norms))
    return _ObserveFn.apply(
        post_in, a_in, rssm.img_in_stoch.weight, rssm.img_in_stoch.bias,
        rssm.img_in_norm.weight, rssm.img_in_norm.bias, rssm.gru.linear.weight,
        rssm.gru.linear.bias, rssm.gru.norm.weight, rssm.gru.norm.bias, rssm.post_h.weight,
        rssm.post_norm.weight, rssm.post_norm.bias, rssm.post_out.weight, rssm.post_out.bias,
        spec)


def _params(*ps: torch.Tensor) -> list[np.ndarray]:
    return [p.detach().numpy() for p in ps]


_raw = fused._raw  # a contiguous tensor's memory as numpy (bf16 as its uint16 bits)


class _ObserveFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, post_in, a_in, wz, bz, g1, b1, wg, bg, gg, gb, wph, g2, b2, wpo, bpo,
                spec):
        rssm, dt, keep, noise = spec["rssm"], spec["dtype"], spec["keep"], spec["noise"]
        e1, eg, e2 = spec["eps"]
        ub = np.float32(rssm.gru.update_bias)
        k, run = _k(), fused._run  # _run: one caller at a time, PyTorch's thread count
        B, L, H = a_in.shape
        D, Z, S, C = rssm.deter, rssm.zdim, rssm.stoch, rssm.classes
        lins = rssm.loop_linears(dt)
        lz, lg_, lph, lpo = (lins[n] for n in ("img_in_stoch", "gru", "post_h", "post_out"))
        with torch.autocast("cpu", enabled=False):
            a = a_in.detach().float().contiguous()
            post = post_in.detach().float().contiguous()
            U1, U2 = torch.empty(B, L, H), torch.empty(B, L, H)
            M1, R1, M2, R2, RG = (torch.empty(B, L) for _ in range(5))
            XH, P = torch.empty(B, L, 3 * D), torch.empty(B, L, Z)
            hs, zs = torch.empty(B, L, D), torch.empty(B, L, Z)
            lgs = torch.empty(B, L, S, C, dtype=dt)
            # the products' inputs, per step, in the compute dtype; each is also the X of its
            # layer's weight gradient G^T X
            Xz, Xg = torch.empty(L, B, Z, dtype=dt), torch.empty(L, B, H + D, dtype=dt)
            Xph, Xpo = torch.empty(L, B, D, dtype=dt), torch.empty(L, B, H, dtype=dt)
            Xz[0].zero_()
            zlast = torch.empty(B, Z, dtype=dt)  # the last step's z_next, unused
            (a_n, post_n, keep_n, U1n, U2n, M1n, R1n, M2n, R2n, RGn, XHn, Pn, hs_n, zs_n, lgs_n,
             Xz_n, Xg_n, Xph_n, Xpo_n, zlast_n) = (
                _raw(x) for x in (a, post, keep, U1, U2, M1, R1, M2, R2, RG, XH, P, hs, zs,
                                  lgs.view(B, L, Z), Xz, Xg, Xph, Xpo, zlast))
            g1n, b1n, ggn, gbn, g2n, b2n = _params(g1, b1, gg, gb, g2, b2)
            noise_n = (noise if noise is not None else torch.zeros(1, 1, 1)).numpy()
            for t in range(L):
                p1 = _raw(lz._product(Xz[t], False))
                run(k.transition_in, p1, a_n, t, g1n, b1n, e1, U1n, M1n, R1n, hs_n, keep_n,
                    Xg_n[t])
                parts = _raw(lg_._product(Xg[t], False))
                run(k.gru, parts, t, ggn, gbn, eg, ub, hs_n, keep_n, XHn, RGn, Xph_n[t])
                p3 = _raw(lph._product(Xph[t], False))
                run(k.posterior_in, p3, post_n, t, g2n, b2n, e2, U2n, M2n, R2n, Xpo_n[t])
                logits = _raw(lpo._product(Xpo[t], False))
                run(k.sample, logits, C, noise_n, t, noise is not None, keep_n, Pn, zs_n,
                    Xz_n[t + 1] if t + 1 < L else zlast_n, lgs_n)
        ctx.save_for_backward(hs)
        ctx.spec, ctx.lins = spec, (lz, lg_, lph, lpo)
        ctx.saved = (keep, U1, M1, R1, U2, M2, R2, XH, RG, P, Xz, Xg, Xph, Xpo)
        ctx.dtypes = (post_in.dtype, a_in.dtype)
        return hs, zs, lgs

    @staticmethod
    def backward(ctx, gh_out, gz_out, glog):
        (hs,) = ctx.saved_tensors
        keep, U1, M1, R1, U2, M2, R2, XH, RG, P, Xz, Xg, Xph, Xpo = ctx.saved
        lz, lg_, lph, lpo = ctx.lins
        rssm, dt = ctx.spec["rssm"], ctx.spec["dtype"]
        ub = np.float32(rssm.gru.update_bias)
        k, run = _k(), fused._run
        B, L, D = hs.shape
        H, Z, C = U1.shape[2], P.shape[2], rssm.classes
        with torch.autocast("cpu", enabled=False):
            gh = torch.zeros(B, L, D) if gh_out is None else gh_out.float().contiguous()
            gz = torch.zeros(B, L, Z) if gz_out is None else gz_out.float().contiguous()
            gl = (torch.zeros(B, L, Z) if glog is None
                  else glog.float().contiguous().view(B, L, Z))
            # the gradients at the products' outputs, per step: the G of G^T X
            Gpo, Gph = torch.empty(L, B, Z, dtype=dt), torch.empty(L, B, H, dtype=dt)
            Gg, Gz = torch.empty(L, B, 3 * D, dtype=dt), torch.empty(L, B, H, dtype=dt)
            ga, dhp, gh_next = torch.empty(B, L, H), torch.empty(B, D), torch.zeros(B, D)
            dg1, db1, dg2, db2 = (torch.zeros(H) for _ in range(4))
            dgg, dbg = torch.zeros(3 * D), torch.zeros(3 * D)
            (gh_n, gz_n, gl_n, ga_n, dhp_n, ghx_n, keep_n, U1n, M1n, R1n, U2n, M2n, R2n, XHn,
             RGn, Pn, hs_n, Gpo_n, Gph_n, Gg_n, Gz_n, dg1n, db1n, dg2n, db2n, dggn, dbgn) = (
                _raw(x) for x in (gh, gz, gl, ga, dhp, gh_next, keep, U1, M1, R1, U2, M2, R2,
                                  XH, RG, P, hs, Gpo, Gph, Gg, Gz, dg1, db1, dg2, db2, dgg,
                                  dbg))
            g1n, b1n, ggn, gbn, g2n, b2n = _params(rssm.img_in_norm.weight,
                                                   rssm.img_in_norm.bias, rssm.gru.norm.weight,
                                                   rssm.gru.norm.bias, rssm.post_norm.weight,
                                                   rssm.post_norm.bias)
            gz_prod = Gpo_n[0]  # not read at the last step
            for t in reversed(range(L)):
                run(k.sample_back, gl_n, gz_n, gz_prod, keep_n, Pn, t, C, Gpo_n[t])
                gx2 = _raw(lpo._product(Gpo[t], True))
                run(k.ln_elu_back, gx2, U2n, M2n, R2n, t, g2n, b2n, Gph_n[t], dg2n, db2n)
                gh_post = _raw(lph._product(Gph[t], True))
                run(k.gru_back, gh_n, gh_post, ghx_n, XHn, RGn, t, ggn, gbn, ub, hs_n, keep_n,
                    Gg_n[t], dhp_n, dggn, dbgn)
                gcat = _raw(lg_._product(Gg[t], True))
                run(k.transition_back, gcat, U1n, M1n, R1n, t, g1n, b1n, dhp_n, keep_n, Gz_n[t],
                    ga_n, ghx_n, dg1n, db1n)
                if t > 0:
                    gz_prod = _raw(lz._product(Gz[t], True))

            def weight_grad(G, X):
                G, X = G.reshape(L * B, G.shape[-1]), X.reshape(L * B, X.shape[-1])  # B = 0
                # a transposed copy where the bf16 product over G^T's view is slow (nets.Linear)
                wide = G.dtype == torch.bfloat16 and X.shape[1] >= WIDE_INPUT
                return ((fused.transposed(G) if wide else G.t()) @ X).float()

            def bias_grad(G):
                return G.reshape(L * B, G.shape[-1]).float().sum(0)

            grads = (Gph.transpose(0, 1).to(ctx.dtypes[0]), ga.to(ctx.dtypes[1]),
                     weight_grad(Gz, Xz), bias_grad(Gz), dg1, db1,
                     weight_grad(Gg, Xg), bias_grad(Gg), dgg, dbg,
                     weight_grad(Gph, Xph), dg2, db2,
                     weight_grad(Gpo, Xpo), bias_grad(Gpo), None)
        return grads
