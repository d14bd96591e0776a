"""numba copies of tensors into another layout, where PyTorch's strided copy is slow.

Arrays are C-contiguous: the raw bits of 16-bit tensors (uint16, so bf16 and fp16 alike) or
float32; numba compiles each element type once (cached beside this file). Called through
:mod:`mtd.model.fused`.

* :func:`transpose`: a (R, C) matrix into (C, R), in 64 x 64 tiles. PyTorch's
  ``w.t().contiguous()`` of a bf16 matrix copies element by element across the rows
  (7.0 ms against 3.3 ms here for the paper GRU's 3072 x 2048 weight).
* :func:`windows`: the k x k windows of an NHWC image at stride s (the rows of
  :func:`mtd.model.nets._window_backward`'s window matrix).
* :func:`overlap_add`: the adjoint of :func:`windows`, k x k windows added up into an NHWC
  image at stride s (a transposed convolution after its product,
  :func:`mtd.model.nets._window_forward`), summed in float32 and rounded once.
"""

import numpy as np
from numba import njit, prange, types
from numba.extending import overload

from mtd.model.ln_elu_kernels import FAST, to_bf16

TILE = 64


@njit(parallel=True, cache=True, nogil=True)
def transpose(src, dst):
    """dst (C, R) = src (R, C)^T."""
    R, C = src.shape
    for bi in prange((R + TILE - 1) // TILE):
        i0 = bi * TILE
        i1 = min(R, i0 + TILE)
        for j0 in range(0, C, TILE):
            for j in range(j0, min(C, j0 + TILE)):
                for i in range(i0, i1):
                    dst[j, i] = src[i, j]


@njit(parallel=True, cache=True, nogil=True)
def windows(src, dst, sh, sw):
    """dst (N, H, W, kh, kw, C)[n, i, j, a, b] = src (N, OH, OW, C)[n, sh i + a, sw j + b]."""
    N, H, W, kh, kw, C = dst.shape
    for n in prange(N):
        for i in range(H):
            for j in range(W):
                for a in range(kh):
                    for b in range(kw):
                        for c in range(C):
                            dst[n, i, j, a, b, c] = src[n, sh * i + a, sw * j + b, c]


def widen(v):
    """float32 bits from the bits of a bf16 (uint16) or float32 (uint32) element."""
    return v


def narrow(u, dst):
    """float32 bits ``u`` as an element of ``dst``: bf16 bits (rounded to nearest even) for a
    uint16 array, unchanged for a uint32 one."""
    return u


@overload(widen)
def _widen(v):
    if v == types.uint16:
        return lambda v: np.uint32(v) << np.uint32(16)
    return lambda v: v


@overload(narrow)
def _narrow(u, dst):
    if dst.dtype == types.uint16:
        return lambda u, dst: to_bf16(u)
    return lambda u, dst: u


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def overlap_add(src, bias, dst, sh, sw):
    """dst (N, OH, OW * C)[n, y, x C + c] = bias[c] + the sum over the windows (i, j) with
    ``y = sh i + a``, ``x = sw j + b`` of src (N, H, W, kh, kw * C)[n, i, j, a, b C + c]. src
    and dst are the bits of bf16 (uint16) or float32 (uint32) arrays, bias float32; the sums
    are float32, one image at a time, the windows read in memory order (16.6 ms for the paper
    decoder's 800 x 5 x 5 windows of 5 x 5 x 96 bf16, against 31 ms row by row)."""
    N, H, W, kh, R = src.shape
    OH, OWC = dst.shape[1], dst.shape[2]
    C = bias.shape[0]
    for n in prange(N):
        acc = np.empty((OH, OWC), np.float32)
        bits = acc.view(np.uint32)
        tb = np.empty(R, np.uint32)
        tf = tb.view(np.float32)
        for y in range(OH):
            for x in range(OWC // C):
                for c in range(C):
                    acc[y, x * C + c] = bias[c]
        for i in range(H):
            for j in range(W):
                for a in range(kh):
                    for e in range(R):
                        tb[e] = widen(src[n, i, j, a, e])
                    for e in range(R):
                        acc[sh * i + a, sw * j * C + e] += tf[e]
        for y in range(OH):
            for e in range(OWC):
                dst[n, y, e] = narrow(bits[y, e], dst)
