"""numba kernels of :mod:`mtd.model.fused` for the steps of a rollout without autograd (the
imagination, acting): DreamerV2's GRU gates after the recurrent product, and inverse-CDF
sampling of categoricals (their indices, and the one-hots where asked).

Inputs are the raw bits of bf16 tensors (uint16, C-contiguous rows); all arithmetic is
float32. ``exp`` comes from :func:`mtd.model.ln_elu_kernels.exp_parts` (one range reduction,
branch-free, so the loops vectorise): ``sigmoid(t) = 1 / (1 + e)`` or ``e / (1 + e)`` with
``e = exp(-|t|)``, and ``tanh(|t|) = -m / (m + 2)`` with ``m = expm1(-2|t|)``, accurate near
zero too. Imported on first use; compiled once and cached beside this file."""

import numpy as np
from numba import njit, prange

from mtd.model.ln_elu_kernels import FAST, exp_parts, load_row_stats, row_scratch

BLOCK = 32  # rows per parallel work item

f32, u32 = np.float32, np.uint32


@njit(inline="always", fastmath=FAST)
def gates(xh, gamma, beta, ub, D, tb, qb, sb, sf):
    """DreamerV2's GRU gates from one normalised row ``xh`` (3D,) of the LayerNorm over the
    gate pre-activations: ``tb[:D]`` = sigmoid(reset), ``tb[D:2D]`` = tanh(sigmoid(reset) *
    cand), ``tb[2D:]`` = sigmoid(update + ub) (``qb``, ``sb``/``sf``: exp scratch, 3D)."""
    C = 3 * D
    for c in range(C):
        y = xh[c] * gamma[c] + beta[c]
        y = y + ub if c >= 2 * D else y
        tb[c] = y
        exp_parts(-abs(y), qb, sb, c)  # exp(-|y|) = s q + s
    for c in range(C):
        y = tb[c]
        e = sf[c] * qb[c] + sf[c]
        sg = (f32(1.0) if y >= f32(0.0) else e) / (f32(1.0) + e)
        tb[c] = y if (c >= D and c < 2 * D) else sg  # the candidate stays raw here
    for c in range(D):  # candidate: tanh(reset * cand), via expm1(-2 |x|)
        x = tb[c] * tb[D + c]
        exp_parts(f32(-2.0) * abs(x), qb, sb, c)
    for c in range(D):
        x = tb[c] * tb[D + c]
        em = sf[c] * qb[c] + (sf[c] - f32(1.0))  # expm1(-2|x|), in (-1, 0]
        th = -em / (em + f32(2.0))
        th = th if x >= f32(0.0) else -th
        tb[D + c] = x if x != x else th  # NaN stays NaN


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def gru_gates(parts, gamma, beta, eps, update_bias, h, out):
    """``out = lerp(h, tanh(sigmoid(r) * c), sigmoid(u + update_bias))`` with
    ``r, c, u = split(LayerNorm(parts))``: parts (N, 3D) bf16 bits, gamma/beta (3D,) and
    h, out (N, D) float32."""
    rows, C = parts.shape
    D = C // 3
    for b in prange((rows + BLOCK - 1) // BLOCK):
        xb, xf, qb, sb, sf = row_scratch(C)
        tb = np.empty(C, f32)
        for r in range(b * BLOCK, min(rows, (b + 1) * BLOCK)):
            m, rs = load_row_stats(parts, r, xb, xf, eps)
            for c in range(C):
                xf[c] = (xf[c] - m) * rs
            gates(xf, gamma, beta, update_bias, D, tb, qb, sb, sf)
            for c in range(D):
                hv = h[r, c]
                out[r, c] = hv + tb[2 * D + c] * (tb[D + c] - hv)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def sample_bf16(logits, u, index, out):
    """Samples by inverting the categorical CDF: logits (N, S, C) bf16 bits, u (N, S) float32
    uniforms; index (N, S) int32 gets #{c: cdf_c < u}, clamped to C - 1 (cdf the running sum
    of softmax(logits) in float32), and out (N, S * C) bf16 bits the one-hot of it (1.0 at
    the index) unless out has no rows (then only the indices are written). Each pass (load,
    maxima, exponentials, sums and search) runs over all S categoricals of a row before the next:
    at the paper's 32 x 32, 0.72-1.02 against 1.4-1.6 ms for 755 rows one categorical at a
    time (docs/model.md, item 26), bit-identical."""
    rows, S, C = logits.shape
    one = np.uint16(0x3F80)  # bf16 1.0
    for b in prange((rows + BLOCK - 1) // BLOCK):
        xb, xf, qb, sb, sf = row_scratch(S * C)
        mx = np.empty(S, f32)
        for r in range(b * BLOCK, min(rows, (b + 1) * BLOCK)):
            for k in range(S):
                for c in range(C):
                    xb[k * C + c] = u32(logits[r, k, c]) << u32(16)
            for k in range(S):
                m = f32(-np.inf)
                for c in range(C):
                    m = max(m, xf[k * C + c])
                mx[k] = m
            for k in range(S):
                for c in range(C):
                    exp_parts(xf[k * C + c] - mx[k], qb, sb, k * C + c)
            for e in range(S * C):
                xf[e] = sf[e] * qb[e] + sf[e]  # exp(logit - max), over the loaded logits
            for k in range(S):
                tot = f32(0.0)
                for c in range(C):
                    tot += xf[k * C + c]
                thresh = u[r, k] * tot
                run = f32(0.0)
                idx = 0
                for c in range(C):
                    run += xf[k * C + c]
                    idx += 1 if run < thresh else 0
                idx = min(idx, C - 1)
                index[r, k] = idx
                if out.shape[0] > 0:
                    for c in range(C):
                        out[r, k * C + c] = one if c == idx else np.uint16(0)
