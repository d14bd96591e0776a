"""numba kernels of :mod:`mtd.model.observe_loop`: the elementwise work of one step of the
RSSM's posterior loop, forward and backward, in float32.

A paper-size step multiplies 16 rows by four weights and does the rest on (16, 1024)-sized
arrays: with PyTorch ops and autograd that rest is ~60 op calls forward and ~80 backward per
step, slower than the products themselves. Here it is four kernels each way. Every kernel
takes the step index ``t`` and reads and writes whole-loop arrays in place, so that nothing
is sliced or stacked per step. All arrays are float32 and C-contiguous; ``(B, L, .)`` arrays
are indexed ``[row, t]``. Kernels are single-threaded (16 rows are too few to split) and their
inner loops branch-free, so that LLVM vectorises them; ``exp`` is
:func:`mtd.model.ln_elu_kernels.exp_parts`. Imported on first use, compiled once and cached
beside this file.

Notation: ``x^ = (u - mean) rstd`` (LayerNorm), ``y = x^ gamma + beta``; ELU(y) is
``expm1(y)`` for y <= 0; the GRU's gates follow :class:`mtd.model.nets.GRUCell`.
"""

import numpy as np
from numba import njit, prange, types
from numba.extending import overload

from mtd.model.ln_elu_kernels import FAST, exp_parts, ln_elu_grad_row, row_stats, to_bf16
from mtd.model.step_kernels import gates

f32 = np.float32


def load(src, dst):
    """``dst[:] = src`` into a float32 row from a float32 row or a bf16 one (its uint16 bits):
    the products' outputs come in their compute dtype."""
    dst[:] = src


def store(src, dst):
    """``dst[:] = src`` from a float32 row into a float32 row or a bf16 one (rounded to
    nearest even): the products' inputs go out in their compute dtype."""
    dst[:] = src


@overload(load, fastmath=FAST)
def _load(src, dst):
    if src.dtype == types.uint16:
        def impl(src, dst):
            bits = dst.view(np.uint32)
            for c in range(src.shape[0]):
                bits[c] = np.uint32(src[c]) << np.uint32(16)
        return impl

    def copy(src, dst):
        for c in range(src.shape[0]):
            dst[c] = src[c]
    return copy


@overload(store, fastmath=FAST)
def _store(src, dst):
    if dst.dtype == types.uint16:
        def impl(src, dst):
            bits = src.view(np.uint32)
            for c in range(src.shape[0]):
                dst[c] = to_bf16(bits[c])
        return impl

    def copy(src, dst):
        for c in range(src.shape[0]):
            dst[c] = src[c]
    return copy


@njit(inline="always", fastmath=FAST)
def _add_ln_elu_row(p, add, u, gamma, beta, eps, out, qb, sb, sf):
    """``u = p + add`` (the product's row, in its dtype, and a float32 row), then
    ``out = ELU(LayerNorm(u))``; returns u's (mean, rstd)."""
    n = u.shape[0]
    load(p, u)
    for c in range(n):
        u[c] += add[c]
    m, rs = row_stats(u, n, eps)
    for c in range(n):
        y = (u[c] - m) * rs * gamma[c] + beta[c]
        exp_parts(y, qb, sb, c)
        e = sf[c] * qb[c] + (sf[c] - f32(1.0))
        out[c] = e if y <= f32(0.0) else y
    return m, rs


@njit(inline="always", fastmath=FAST)
def _ln_elu_back_row(g, u, m, rs, gamma, beta, du, pg, pb, xh, qb, sb, sf):
    """Input gradient ``du`` of ``ELU(LayerNorm(u))`` for the output gradient ``g`` of one
    row; the row's parameter gradients into ``pg``, ``pb``."""
    for c in range(u.shape[0]):
        xh[c] = (u[c] - m) * rs
        pg[c] = f32(0.0)
        pb[c] = f32(0.0)
    ln_elu_grad_row(g, xh, gamma, beta, rs, du, pg, pb, qb, sb, sf)


@njit(inline="always", fastmath=FAST)
def _add_rows(pg, pb, dgamma, dbeta):
    """Adds the per-row parameter gradients (B, C) into the loop's sums (C,); serial after a
    parallel loop over rows (no shared writes inside it)."""
    for r in range(pg.shape[0]):
        for c in range(pg.shape[1]):
            dgamma[c] += pg[r, c]
            dbeta[c] += pb[r, c]


@njit(inline="always")
def _scratch(n):
    qb = np.empty(n, f32)
    sb = np.empty(n, np.int32)
    return qb, sb, sb.view(f32)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def transition_in(p, a, t, gamma, beta, eps, u_save, mean, rstd, hs, keep, cat):
    """The GRU's input ``cat`` (B, H + D) = ``[ELU(LN(p + a[:, t])), h_{t-1} keep[:, t]]``;
    p (B, H) is the product ``W_z z_{t-1} + b``, a (B, L, H) the action inputs, hs (B, L, D)
    the states so far (h_{-1} = 0); saves ``u = p + a`` and its statistics at ``[:, t]``."""
    B, H = p.shape
    D = cat.shape[1] - H
    for r in prange(B):
        qb, sb, sf = _scratch(H)
        x, hp = np.empty(H, f32), np.empty(D, f32)
        m, rs = _add_ln_elu_row(p[r], a[r, t], u_save[r, t], gamma, beta, eps, x, qb, sb, sf)
        mean[r, t] = m
        rstd[r, t] = rs
        store(x, cat[r, :H])
        _h_prev(hs, keep, r, t, hp)
        store(hp, cat[r, H:])


@njit(inline="always")
def _h_prev(hs, keep, r, t, out):
    """``h_{t-1} keep[r, t]`` of row r (zero at t = 0) into ``out``."""
    if t > 0:
        k = keep[r, t]
        for c in range(out.shape[0]):
            out[c] = hs[r, t - 1, c] * k
    else:
        for c in range(out.shape[0]):
            out[c] = f32(0.0)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def posterior_in(p, post, t, gamma, beta, eps, u_save, mean, rstd, out):
    """``out = ELU(LN(p + post[:, t]))`` (B, H); p (B, H) the product ``W_h h_t``, post
    (B, L, H) the posterior's precomputed input; saves ``u`` and its statistics at [:, t]."""
    B, H = p.shape
    for r in prange(B):
        qb, sb, sf = _scratch(H)
        x = np.empty(H, f32)
        m, rs = _add_ln_elu_row(p[r], post[r, t], u_save[r, t], gamma, beta, eps, x, qb, sb,
                                sf)
        mean[r, t] = m
        rstd[r, t] = rs
        store(x, out[r])


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def gru(parts, t, gamma, beta, eps, ub, hs, keep, xh_save, rstd, h_out):
    """``hs[:, t] = lerp(h_prev, tanh(r c), u)`` with ``r, c, u`` from LayerNorm(parts):
    parts (B, 3D) the GRU's product; also into h_out (B, D), the next product's input; saves
    the normalised parts xh_save (B, L, 3D) and rstd (B, L)."""
    B, C = parts.shape
    D = C // 3
    for r in prange(B):
        qb, sb, sf = _scratch(C)
        tb, hp = np.empty(C, f32), np.empty(D, f32)
        xh = xh_save[r, t]
        load(parts[r], xh)
        m, rs = row_stats(xh, C, eps)
        rstd[r, t] = rs
        for c in range(C):
            xh[c] = (xh[c] - m) * rs
        gates(xh, gamma, beta, ub, D, tb, qb, sb, sf)
        _h_prev(hs, keep, r, t, hp)
        h = hs[r, t]
        for c in range(D):
            h[c] = hp[c] + tb[2 * D + c] * (tb[D + c] - hp[c])
        store(h, h_out[r])


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def sample(logits, C, noise, t, use_noise, keep, probs, zs, z_next, logits_out):
    """Straight-through one-hot samples of the logits (B, S C), C classes, at the uniforms
    noise (L, B, S) (index ``#{cdf < u}``, clamped; the mode if not ``use_noise``):
    ``zs[:, t]`` (B, L, S C) = ``(onehot + p) - p`` as the reference computes it; probs
    (B, L, S C) the softmax, saved; z_next (B, S C) the next step's product input
    ``z keep[:, t + 1]``; the logits copied into ``logits_out[:, t]`` (B, L, S C)."""
    B, Z = logits.shape
    S = Z // C
    L = zs.shape[1]
    for r in prange(B):
        qb, sb, sf = _scratch(C)
        e, x, zn = np.empty(C, f32), np.empty(Z, f32), np.empty(Z, f32)
        logits_out[r, t] = logits[r]
        load(logits[r], x)
        k = keep[r, t + 1] if t + 1 < L else f32(0.0)
        for s in range(S):
            base = s * C
            mx = x[base]
            arg = 0
            for c in range(C):
                arg = c if x[base + c] > mx else arg
                mx = max(mx, x[base + c])
            tot = f32(0.0)
            for c in range(C):
                exp_parts(x[base + c] - mx, qb, sb, c)
                e[c] = sf[c] * qb[c] + sf[c]
                tot += e[c]
            inv = f32(1.0) / tot
            if use_noise:
                u = noise[t, r, s]
                run = f32(0.0)
                idx = 0
                for c in range(C):
                    run += e[c] * inv
                    idx += 1 if run < u else 0
                arg = min(idx, C - 1)
            for c in range(C):
                p = e[c] * inv
                probs[r, t, base + c] = p
                z = ((f32(1.0) if c == arg else f32(0.0)) + p) - p
                zs[r, t, base + c] = z
                zn[base + c] = z * k
        store(zn, z_next[r])


# -- backward, one step, in reverse order ------------------------------------------------------

@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def sample_back(glog, gz, gz_prod, keep, probs, t, C, out):
    """``out`` (B, Z): the gradient of the step's logits, ``glog[:, t]`` (B, L, Z) plus the
    softmax backward of the gradient reaching ``z_t``: ``gz[:, t]`` (B, L, Z) and, through the
    next step's product input, ``gz_prod keep[:, t + 1]`` (gz_prod (B, Z) that product's input
    gradient; not read at the last step)."""
    B, L, Z = gz.shape
    S = Z // C
    for r in prange(B):
        g, o = np.empty(Z, f32), np.empty(Z, f32)
        if t + 1 < L:
            load(gz_prod[r], g)
            k = keep[r, t + 1]
            for c in range(Z):
                g[c] = gz[r, t, c] + g[c] * k
        else:
            for c in range(Z):
                g[c] = gz[r, t, c]
        for s in range(S):
            base = s * C
            dot = f32(0.0)
            for c in range(base, base + C):
                dot += g[c] * probs[r, t, c]
            for c in range(base, base + C):
                o[c] = glog[r, t, c] + probs[r, t, c] * (g[c] - dot)
        store(o, out[r])


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def ln_elu_back(g, u_save, mean, rstd, t, gamma, beta, du, dgamma, dbeta):
    """``du`` (B, H): input gradient of ``ELU(LN(u[:, t]))`` for the output gradient g (B, H);
    parameter gradients added into dgamma, dbeta (H,)."""
    B, H = g.shape
    pg, pb = np.empty((B, H), f32), np.empty((B, H), f32)
    for r in prange(B):
        qb, sb, sf = _scratch(H)
        xh, gr, o = np.empty(H, f32), np.empty(H, f32), np.empty(H, f32)
        load(g[r], gr)
        _ln_elu_back_row(gr, u_save[r, t], mean[r, t], rstd[r, t], gamma, beta, o,
                         pg[r], pb[r], xh, qb, sb, sf)
        store(o, du[r])
    _add_rows(pg, pb, dgamma, dbeta)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def gru_back(gh_out, gh_prod, gh_next, xh_save, rstd, t, gamma, beta, ub, hs, keep,
             dparts, dh_prev, dgamma, dbeta):
    """Backward of :func:`gru` at step t. The gradient reaching ``h_t``: ``gh_out[:, t]``
    (B, L, D), ``gh_prod`` (B, D) through the posterior's product, ``gh_next`` (B, D) through
    step t + 1. Writes the parts' gradient dparts (B, 3D) and ``dh_prev`` (B, D), the direct
    part of h_{t-1}'s gradient (before the reset mask); parameter gradients into
    dgamma, dbeta (3D,)."""
    B, C = dparts.shape
    D = C // 3
    pg, pb = np.empty((B, C), f32), np.empty((B, C), f32)
    for r in prange(B):
        qb, sb, sf = _scratch(C)
        tb, dy, hp, g = np.empty(C, f32), np.empty(C, f32), np.empty(D, f32), np.empty(D, f32)
        xh = xh_save[r, t]
        gates(xh, gamma, beta, ub, D, tb, qb, sb, sf)
        _h_prev(hs, keep, r, t, hp)
        load(gh_prod[r], g)
        for c in range(D):
            gc = gh_out[r, t, c] + g[c] + gh_next[r, c]
            sr, th, su = tb[c], tb[D + c], tb[2 * D + c]
            dh_prev[r, c] = gc * (f32(1.0) - su)
            dx = gc * su * (f32(1.0) - th * th)  # x = sr * cand, th = tanh(x)
            y = xh[D + c] * gamma[D + c] + beta[D + c]  # the candidate's pre-activation
            dy[D + c] = dx * sr
            dy[c] = dx * y * sr * (f32(1.0) - sr)
            dy[2 * D + c] = gc * (th - hp[c]) * su * (f32(1.0) - su)
        s1 = f32(0.0)
        s2 = f32(0.0)
        for c in range(C):
            pb[r, c] = dy[c]
            pg[r, c] = dy[c] * xh[c]
            gg = dy[c] * gamma[c]
            dy[c] = gg
            s1 += gg
            s2 += gg * xh[c]
        a, b = s1 / f32(C), s2 / f32(C)
        rs = rstd[r, t]
        for c in range(C):
            dy[c] = rs * (dy[c] - a - xh[c] * b)
        store(dy, dparts[r])
    _add_rows(pg, pb, dgamma, dbeta)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def transition_back(gcat, u_save, mean, rstd, t, gamma, beta, dh_prev, keep, du, ga, gh_next,
                    dgamma, dbeta):
    """Backward of :func:`transition_in` at step t from the GRU input's gradient gcat
    (B, H + D): ``du`` (B, H) and ``ga[:, t]`` (B, L, H) the gradient of ``p + a``; gh_next
    (B, D) = ``(dh_prev + gcat[:, H:]) keep[:, t]``, what reaches h_{t-1} from this step;
    parameter gradients into dgamma, dbeta (H,)."""
    B, H = du.shape
    D = gh_next.shape[1]
    pg, pb = np.empty((B, H), f32), np.empty((B, H), f32)
    for r in prange(B):
        qb, sb, sf = _scratch(H)
        xh, gr, o = np.empty(H, f32), np.empty(H + D, f32), np.empty(H, f32)
        load(gcat[r], gr)
        _ln_elu_back_row(gr[:H], u_save[r, t], mean[r, t], rstd[r, t], gamma, beta, o,
                         pg[r], pb[r], xh, qb, sb, sf)
        for c in range(H):
            ga[r, t, c] = o[c]
        store(o, du[r])
        k = keep[r, t] if t > 0 else f32(0.0)
        for c in range(D):
            gh_next[r, c] = (dh_prev[r, c] + gr[H + c]) * k
    _add_rows(pg, pb, dgamma, dbeta)
