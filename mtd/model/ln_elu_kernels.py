"""numba kernels of :mod:`mtd.model.fused`: LayerNorm + ELU over the rows of bf16 arrays.

Arrays are the raw bits of bf16 tensors (uint16, rows x channels, C-contiguous); statistics,
parameters and all arithmetic are float32, rounded to bf16 once at the output. Imported on
first use; numba compiles the kernels once (~7 s) and caches them beside this file.

Each parallel work item takes :data:`BLOCK` rows and keeps a row's values in small float32
buffers (bf16 -> float32 is a 16-bit shift of the bits; float32 -> bf16 rounds to nearest
even). ``exp`` and ``expm1`` come from one range reduction, ``2^k (1 + expm1(f))`` with a
degree-6 series for ``expm1(f)`` on ``|f| <= ln2 / 2`` (``2^k`` built from its exponent bits),
accurate to float32 rounding for small negative inputs too (see :func:`exp_parts`). Every
inner loop is branch-free, so LLVM vectorises it. The backward recomputes the normalised
input from the saved mean and inverse deviation and writes per-block partial sums of the
parameter gradients (``dgamma``, ``dbeta``: blocks x C), which the caller adds up in
float32."""

import numpy as np
from numba import njit, prange

BLOCK = 128  # rows per parallel work item
FAST = {"reassoc", "contract", "arcp"}  # vectorise reductions; keep NaN/inf semantics

f32, u32 = np.float32, np.uint32


@njit(inline="always", fastmath=FAST)
def exp_parts(t, qb, sb, c):
    """For u = min(t, 0): stores q and the bits of s = 2^k with exp(u) = s (1 + q), i.e.
    ``k = round(u / ln 2)``, ``f = u - k ln 2`` in [-ln2/2, ln2/2], ``q = expm1(f)`` (Taylor,
    degree 6, relative error < 2e-7). Then ``exp(u) = s q + s`` and
    ``expm1(u) = s q + (s - 1)``, both without cancellation (``s - 1`` is exact)."""
    u = max(min(t, f32(0.0)), f32(-87.0))
    k = np.floor(u * f32(1.4426950408889634) + f32(0.5))
    f = u - k * f32(0.6931471805599453)
    qb[c] = f * (f32(1.0) + f * (f32(0.5) + f * (f32(1 / 6) + f * (f32(1 / 24) + f * (
        f32(1 / 120) + f * f32(1 / 720))))))
    sb[c] = (np.int32(k) + np.int32(127)) << np.int32(23)


@njit(inline="always")
def to_bf16(u):
    """float32 bits -> bf16 bits, rounded to nearest even. Branch-free (so it vectorises):
    NaNs reaching here are quiet (bit 22 set, as every NaN that arithmetic produces), so the
    rounding carry cannot turn one into infinity."""
    return np.uint16((u + u32(0x7FFF) + ((u >> u32(16)) & u32(1))) >> u32(16))


@njit(inline="always")
def row_scratch(C):
    """A parallel work item's row buffers: the input bits and their float32 view, and
    :func:`exp_parts`' ``q`` and ``s`` (as int32 bits and their float32 view)."""
    xb = np.empty(C, u32)
    qb = np.empty(C, f32)
    sb = np.empty(C, np.int32)
    return xb, xb.view(f32), qb, sb, sb.view(f32)


@njit(inline="always", fastmath=FAST)
def load_row_stats(x, r, xb, xf, eps):
    """Loads row ``r`` of the bf16 bits ``x`` into ``xb`` (as float32, view ``xf``) and returns
    its LayerNorm mean and inverse standard deviation (two passes, float32)."""
    C = x.shape[1]
    for c in range(C):
        xb[c] = u32(x[r, c]) << u32(16)
    return row_stats(xf, C, eps)


@njit(inline="always", fastmath=FAST)
def row_stats(xf, C, eps):
    """LayerNorm mean and inverse standard deviation of the float32 row ``xf[:C]`` (two
    passes)."""
    s = f32(0.0)
    for c in range(C):
        s += xf[c]
    m = s / f32(C)
    v = f32(0.0)
    for c in range(C):
        d = xf[c] - m
        v += d * d
    return m, f32(1.0) / np.sqrt(v / f32(C) + eps)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def forward(x, pre, gamma, beta, eps, y, mean, rstd):
    """``y = ELU(LayerNorm(x + pre))`` over rows: x, y (rows, C) bf16 bits, ``pre`` (C,) a
    float32 bias added first (the bias of the layer before, zeros for none), mean and rstd
    (rows,) saved for the backward. A work item loads its block of rows first, then takes
    their statistics and outputs row by row (~1.3x faster at 48 channels than loading,
    normalising and writing one row at a time, the same elsewhere; bit-identical)."""
    rows, C = x.shape
    for b in prange((rows + BLOCK - 1) // BLOCK):
        r0 = b * BLOCK
        n = min(rows, r0 + BLOCK) - r0
        xb = np.empty((BLOCK, C), u32)
        xf = xb.view(f32)
        _, _, qb, sb, sf = row_scratch(C)
        ob = np.empty(C, f32)
        ou = ob.view(u32)
        for i in range(n):
            for c in range(C):
                xb[i, c] = u32(x[r0 + i, c]) << u32(16)
        for i in range(n):
            for c in range(C):
                xf[i, c] += pre[c]
            m, rs = row_stats(xf[i], C, eps)
            mean[r0 + i] = m
            rstd[r0 + i] = rs
            for c in range(C):
                t = (xf[i, c] - m) * rs * gamma[c] + beta[c]
                exp_parts(t, qb, sb, c)
                e = sf[c] * qb[c] + (sf[c] - f32(1.0))
                ob[c] = e if t <= f32(0.0) else t  # ELU; NaN stays NaN
                y[r0 + i, c] = to_bf16(ou[c])


@njit(inline="always", fastmath=FAST)
def ln_elu_grad_row(g, xh, gamma, beta, rs, du, dgamma, dbeta, qb, sb, sf):
    """One row of the backward of ``ELU(LayerNorm(u))``: from the output gradient ``g`` and
    the normalised input ``xh = (u - mean) rstd`` (float32 rows of C), the input gradient
    into ``du``; the row's parameter gradients added into ``dgamma``, ``dbeta``."""
    C = xh.shape[0]
    for c in range(C):
        exp_parts(xh[c] * gamma[c] + beta[c], qb, sb, c)
    s1 = f32(0.0)
    s2 = f32(0.0)
    for c in range(C):
        y = xh[c] * gamma[c] + beta[c]
        gy = g[c] if y > f32(0.0) else g[c] * (sf[c] * qb[c] + sf[c])  # dELU/dy
        dbeta[c] += gy
        dgamma[c] += gy * xh[c]
        gg = gy * gamma[c]
        du[c] = gg
        s1 += gg
        s2 += gg * xh[c]
    a, b = s1 / f32(C), s2 / f32(C)
    for c in range(C):
        du[c] = rs * (du[c] - a - xh[c] * b)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def backward(x, pre, dy, gamma, beta, mean, rstd, dx, dgamma, dbeta, dpre):
    """Gradients of :func:`forward`: dx (rows, C) bf16 bits, and per block of rows the
    float32 partial sums of the parameters' gradients dgamma, dbeta and of ``pre``'s, dpre
    (blocks, C): the sum of the input gradient before its rounding."""
    rows, C = x.shape
    for b in prange((rows + BLOCK - 1) // BLOCK):
        xb, xf, qb, sb, sf = row_scratch(C)
        gb = np.empty(C, u32)
        gf = gb.view(f32)
        xh = np.empty(C, f32)
        ob = np.empty(C, f32)
        ou = ob.view(u32)
        dg = np.zeros(C, f32)
        db = np.zeros(C, f32)
        dp = np.zeros(C, f32)
        for r in range(b * BLOCK, min(rows, (b + 1) * BLOCK)):
            m, rs = mean[r], rstd[r]
            for c in range(C):
                xb[c] = u32(x[r, c]) << u32(16)
                gb[c] = u32(dy[r, c]) << u32(16)
                xh[c] = (xf[c] + pre[c] - m) * rs
            ln_elu_grad_row(gf, xh, gamma, beta, rs, ob, dg, db, qb, sb, sf)
            for c in range(C):
                dp[c] += ob[c]
                dx[r, c] = to_bf16(ou[c])
        dgamma[b, :] = dg
        dbeta[b, :] = db
        dpre[b, :] = dp
