"""numba copies of tensors into another layout, where PyTorch's strided copy is slow.

Arrays are C-contiguous: the raw bits of 16-bit tensors (uint16, so bf16 and fp16 alike) or
float32; numba compiles each element type once (cached beside this file). Called through
:mod:`mtd.model.fused`.

* :func:`transpose`: a (R, C) matrix into (C, R), in 64 x 64 tiles. PyTorch's
  ``w.t().contiguous()`` of a bf16 matrix copies element by element across the rows
  (7.0 ms against 3.3 ms here for the paper GRU's 3072 x 2048 weight).
* :func:`windows`: the k x k windows of an NHWC image at stride s (the rows of
  :func:`mtd.model.nets._window_backward`'s window matrix).
"""

from numba import njit, prange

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
