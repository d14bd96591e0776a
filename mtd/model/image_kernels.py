"""numba passes over the uint8 images of a batch: the encoder's input and the image loss.

``x = image / 255 - 0.5`` in float32 as :func:`mtd.model.worldmodel.preprocess_images`; the
image NLL ``0.5 * sum (mean - x)^2`` per image (float32 sums) and its gradient
``(mean - x) * g``. Images are (N, P) uint8 rows (P = H * W * 3, NHWC); means and gradients
float32 or the raw bits of bf16 (uint16). Called through :mod:`mtd.model.fused`.
"""

import numpy as np
from numba import njit, prange

from mtd.model.ln_elu_kernels import FAST, to_bf16

f32, u32 = np.float32, np.uint32


@njit(inline="always")
def pixel(image, n, i):
    return f32(image[n, i]) / f32(255.0) - f32(0.5)


@njit(parallel=True, cache=True, nogil=True)
def preprocess_bf16(image, out):
    """out (N, P) bf16 bits = bf16(image / 255 - 0.5), rounded once from float32."""
    N, P = image.shape
    for n in prange(N):
        ob = np.empty(P, f32)
        ou = ob.view(u32)
        for i in range(P):
            ob[i] = pixel(image, n, i)
        for i in range(P):
            out[n, i] = to_bf16(ou[i])


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def nll_bf16(mean, image, out):
    """out (N,) = 0.5 sum_i (mean - x)^2 with mean (N, P) bf16 bits."""
    N, P = image.shape
    for n in prange(N):
        mb = np.empty(P, u32)
        mf = mb.view(f32)
        for i in range(P):
            mb[i] = u32(mean[n, i]) << u32(16)
        s = f32(0.0)
        for i in range(P):
            d = mf[i] - pixel(image, n, i)
            s += d * d
        out[n] = f32(0.5) * s


@njit(parallel=True, fastmath=FAST, cache=True, nogil=True)
def nll_f32(mean, image, out):
    """out (N,) = 0.5 sum_i (mean - x)^2 with mean (N, P) float32."""
    N, P = image.shape
    for n in prange(N):
        s = f32(0.0)
        for i in range(P):
            d = mean[n, i] - pixel(image, n, i)
            s += d * d
        out[n] = f32(0.5) * s


@njit(parallel=True, cache=True, nogil=True)
def nll_grad_bf16(mean, image, g, out):
    """out (N, P) bf16 bits = bf16((mean - x) * g[n]) with mean (N, P) bf16 bits."""
    N, P = image.shape
    for n in prange(N):
        mb = np.empty(P, u32)
        mf = mb.view(f32)
        ob = np.empty(P, f32)
        ou = ob.view(u32)
        for i in range(P):
            mb[i] = u32(mean[n, i]) << u32(16)
        for i in range(P):
            ob[i] = (mf[i] - pixel(image, n, i)) * g[n]
        for i in range(P):
            out[n, i] = to_bf16(ou[i])


@njit(parallel=True, cache=True, nogil=True)
def nll_grad_f32(mean, image, g, out):
    """out (N, P) = (mean - x) * g[n] with mean (N, P) float32."""
    N, P = image.shape
    for n in prange(N):
        for i in range(P):
            out[n, i] = (mean[n, i] - pixel(image, n, i)) * g[n]
