"""numba kernels of :mod:`mtd.model.fused`: LayerNorm + ELU over the rows of bf16 arrays.

Arrays are the raw bits of bf16 tensors (uint16, rows x channels, C-contiguous); statistics,
parameters and all arithmetic are float32, rounded to bf16 once at the output. Imported on
first use; numba compiles the kernels once (~7 s) and caches them beside this file.

Each parallel work item takes :data:`BLOCK` rows and keeps a row's values in small float32
buffers (bf16 -> float32 is a 16-bit shift of the bits; float32 -> bf16 rounds to nearest
even). ``exp`` is computed as ``2^k * p(f)`` with ``k = round(t / ln 2)`` and a degree-6
polynomial on ``f in [-1/2, 1/2]`` (relative error < 1e-6; ``2^k`` is built from its exponent
bits); ``exp(t) - 1`` switches to its Taylor series above ``t = -1/4``, where the subtraction
would cancel. The backward recomputes the normalised input from the saved mean and inverse
deviation and writes per-block partial sums of the parameter gradients (``dgamma``,
``dbeta``: blocks x C), which the caller adds up in float32."""

import numpy as np
from numba import njit, prange

BLOCK = 128  # rows per parallel work item
FAST = {"reassoc", "contract", "arcp"}  # vectorise reductions; keep NaN/inf semantics

f32, u32 = np.float32, np.uint32


@njit(inline="always", fastmath=FAST)
def exp_parts(t, pb, eb, c):
    # exp(min(t, 0)) = 2^k * p(f): k = round(t / ln 2), f in [-1/2, 1/2], p of degree 6.
    z = max(min(t, f32(0.0)), f32(-87.0)) * f32(1.4426950408889634)
    k = np.floor(z + f32(0.5))
    f = z - k
    pb[c] = f32(1.0) + f * (f32(0.69314718) + f * (f32(0.24022651) + f * (
        f32(0.05550411) + f * (f32(0.00961813) + f * (f32(0.00133336) + f * f32(
            0.00015404))))))
    eb[c] = (np.int32(k) + np.int32(127)) << np.int32(23)


@njit(inline="always", fastmath=FAST)
def elu_from(t, e):
    # t > 0: t; t <= 0: exp(t) - 1 (Taylor near 0, where exp(t) - 1 cancels); NaN: t.
    small = t * (f32(1.0) + t * (f32(0.5) + t * (f32(1 / 6) + t * (f32(1 / 24) + t * (
        f32(1 / 120) + t * f32(1 / 720))))))
    neg = small if t > f32(-0.25) else e - f32(1.0)
    return neg if t <= f32(0.0) else t


@njit(inline="always")
def to_bf16(u):
    # round to nearest even; NaN stays a (quiet) NaN
    r = (u + u32(0x7FFF) + ((u >> u32(16)) & u32(1))) >> u32(16)
    return np.uint16((u >> u32(16)) | u32(0x40)) if (u & u32(0x7FFFFFFF)) > u32(
        0x7F800000) else np.uint16(r)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def forward(x, gamma, beta, eps, y, mean, rstd):
    rows, C = x.shape
    for b in prange((rows + BLOCK - 1) // BLOCK):
        xb = np.empty(C, u32)
        xf = xb.view(f32)
        ob = np.empty(C, f32)
        ou = ob.view(u32)
        pb = np.empty(C, f32)
        eb = np.empty(C, np.int32)
        ef = eb.view(f32)
        for r in range(b * BLOCK, min(rows, (b + 1) * BLOCK)):
            s = f32(0.0)
            for c in range(C):
                xb[c] = u32(x[r, c]) << u32(16)
                s += xf[c]
            m = s / f32(C)
            v = f32(0.0)
            for c in range(C):
                d = xf[c] - m
                v += d * d
            rs = f32(1.0) / np.sqrt(v / f32(C) + eps)
            mean[r] = m
            rstd[r] = rs
            for c in range(C):
                t = (xf[c] - m) * rs * gamma[c] + beta[c]
                exp_parts(t, pb, eb, c)
                ob[c] = elu_from(t, pb[c] * ef[c])
                y[r, c] = to_bf16(ou[c])


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def backward(x, dy, gamma, beta, mean, rstd, dx, dgamma, dbeta):
    rows, C = x.shape
    for b in prange((rows + BLOCK - 1) // BLOCK):
        xb = np.empty(C, u32)
        xf = xb.view(f32)
        gb = np.empty(C, u32)
        gf = gb.view(f32)
        xh = np.empty(C, f32)
        tb = np.empty(C, f32)
        pb = np.empty(C, f32)
        eb = np.empty(C, np.int32)
        ef = eb.view(f32)
        ob = np.empty(C, f32)
        ou = ob.view(u32)
        dg = np.zeros(C, f32)
        db = np.zeros(C, f32)
        for r in range(b * BLOCK, min(rows, (b + 1) * BLOCK)):
            m, rs = mean[r], rstd[r]
            for c in range(C):
                xb[c] = u32(x[r, c]) << u32(16)
                gb[c] = u32(dy[r, c]) << u32(16)
                xh[c] = (xf[c] - m) * rs
                t = xh[c] * gamma[c] + beta[c]
                tb[c] = t
                exp_parts(t, pb, eb, c)
            s1 = f32(0.0)
            s2 = f32(0.0)
            for c in range(C):
                g = gf[c] if tb[c] > f32(0.0) else gf[c] * (pb[c] * ef[c])  # dELU/dt
                db[c] += g
                dg[c] += g * xh[c]
                gg = g * gamma[c]
                ob[c] = gg
                s1 += gg
                s2 += gg * xh[c]
            a, bb = s1 / f32(C), s2 / f32(C)
            for c in range(C):
                ob[c] = rs * (ob[c] - a - xh[c] * bb)
                dx[r, c] = to_bf16(ou[c])
        dgamma[b, :] = dg
        dbeta[b, :] = db
