"""numba kernels of :mod:`mtd.model.fused` for linear layers whose input holds one-hot
categoricals (the stochastic state z: ``stoch`` one-hots of ``classes`` classes).

A product ``W [.., onehot(k_1), .., onehot(k_S), ..]`` adds, per categorical s, column
``s C + k_s`` of W: with ``Wz`` the one-hot block's columns transposed (rows ``s C + k``),
``S`` row reads of ``Wz`` instead of ``S C`` multiply-adds per output. Arrays are C-contiguous:
the output and gradient as the bits of bf16 (uint16) or float32 (uint32) arrays (numba
compiles each once, cached beside this file), indices int32, ``Wz`` and the weight gradient
float32. Called through :mod:`mtd.model.fused` (:func:`mtd.model.fused.gather_add`,
:func:`mtd.model.fused.scatter_rows`)."""

import numpy as np
from numba import njit, prange

from mtd.model.layout_kernels import narrow, widen
from mtd.model.ln_elu_kernels import FAST

BLOCK = 32  # rows per parallel work item


@njit(parallel=True, cache=True, nogil=True)
def outside(index, C):
    """How many of the int32 indices lie outside [0, C) (the callers check before the kernels
    above, which read weight rows at them unchecked)."""
    bad = 0
    for r in prange(index.shape[0]):
        for s in range(index.shape[1]):
            k = index[r, s]
            bad += 1 if k < 0 or k >= C else 0
    return bad


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def gather_add(out, index, wz):
    """``out[r] += sum_s wz[s C + index[r, s]]``: out (R, O) bits, index (R, S) int32 in
    [0, C) (:func:`outside` checks them first), wz (S C, O) float32; float32 sums (the output
    first), one rounding."""
    R, O = out.shape
    S = index.shape[1]
    C = wz.shape[0] // S
    for b in prange((R + BLOCK - 1) // BLOCK):
        acc = np.empty(O, np.float32)
        bits = acc.view(np.uint32)
        for r in range(b * BLOCK, min(R, (b + 1) * BLOCK)):
            for o in range(O):
                bits[o] = widen(out[r, o])
            for s in range(S):
                row = s * C + index[r, s]
                for o in range(O):
                    acc[o] += wz[row, o]
            for o in range(O):
                out[r, o] = narrow(bits[o], out)


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def scatter_rows(g, index, out):
    """The adjoint of :func:`gather_add` for the weight: ``out[s C + k] = sum of g[r] over the
    rows r with index[r, s] = k``. g (R, O) bits, index (R, S) int32 in [0, C), out (S C, O)
    float32. One categorical per work item, rows added in order (the same bits at any thread
    count)."""
    R, O = g.shape
    S = index.shape[1]
    C = out.shape[0] // S
    for s in prange(S):
        tb = np.empty(O, np.uint32)
        tf = tb.view(np.float32)
        for k in range(C):
            for o in range(O):
                out[s * C + k, o] = np.float32(0.0)
        for r in range(R):
            for o in range(O):
                tb[o] = widen(g[r, o])
            row = s * C + index[r, s]
            for o in range(O):
                out[row, o] += tf[o]
