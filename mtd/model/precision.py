"""Precision policy: which device, autocast dtype and memory format the learner uses.

``run.precision: auto`` (the default) picks the fast path where it helps:

* CUDA: bf16 autocast (fp16 autocast with loss scaling where the GPU lacks bf16) and
  channels_last convolutions;
* CPU with AMX or AVX-512-BF16 (``/proc/cpuinfo`` flags ``amx_bf16`` / ``avx512_bf16``):
  bf16 autocast and channels_last (oneDNN runs bf16 products on AMX tiles), for models with
  ``model.deter >= 256`` (the laptop and paper presets). Tiny models (the test preset) stay
  float32: there casts and per-op overheads outweigh the faster products, and oneDNN's
  one-time bf16 kernel generation costs seconds (measured in docs/model.md);
* any other CPU: float32 (bf16 without hardware support is slower than float32).

``fp32``, ``bf16`` and ``fp16`` force a choice (``fp16`` needs CUDA). Under autocast only
matrix products and convolutions run in 16 bits; the GRU state and gates, LayerNorms of the
recurrent state, all sampling, log-probabilities, losses and optimiser state stay float32.
The other LayerNorms take 16-bit CPU inputs with float32 parameter gradients (PyTorch's own
bf16 LayerNorm backward gets those wrong): :mod:`mtd.model.fused`.
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass

import torch

__all__ = ["Precision", "resolve_precision", "cpu_has_bf16", "resolve_device",
           "keep_freed_memory"]


@functools.lru_cache(maxsize=1)
def keep_freed_memory() -> bool:
    """Stops glibc from returning large freed blocks to the OS (process-wide, once).

    PyTorch's CPU allocator does not cache: every activation above glibc's mmap threshold is
    a fresh mmap, and its first touch page-faults 4 KiB at a time; a paper-size update
    allocated ~1.2 GB that way (~300k minor faults per update). With the mmap threshold at
    1 GiB and trimming off, freed blocks stay in the heap and are reused: a few faults per
    update once the heap has reached its peak. The price: the process keeps its peak heap
    resident. Returns whether the call took effect (False off glibc).

    (``mallopt`` takes a C int: until 2026-12-13 the trim threshold passed here was
    ``1 << 34``, which ctypes masks to 0, i.e. trim at every free, and updates still
    page-faulted 35k-300k times each; -1 is glibc's "never trim".)
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        ok = libc.mallopt(m_mmap_threshold, 1 << 30) == 1
        ok = libc.mallopt(m_trim_threshold, -1) == 1 and ok  # -1: never trim
        return ok
    except (OSError, AttributeError):
        return False


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when the CPU has native bf16 matrix instructions (AMX-BF16 or AVX512-BF16)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"amx_bf16", "avx512_bf16"})
    except OSError:
        pass
    try:  # non-Linux: ask oneDNN
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:
        return False


def resolve_device(name: str | torch.device | None) -> torch.device:
    """``auto``/None -> cuda when available else cpu; otherwise the named device."""
    if name is None or str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(name)!r} requested but CUDA is not available")
    return device


@dataclass(frozen=True)
class Precision:
    """A resolved precision policy. ``dtype`` None means float32 without autocast."""

    name: str  # "fp32", "bf16" or "fp16"
    device: torch.device
    dtype: torch.dtype | None
    channels_last: bool

    @property
    def needs_scaler(self) -> bool:
        return self.dtype is torch.float16

    def autocast(self):
        """Context manager for the forward passes (a no-op for fp32)."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.dtype)

    @property
    def memory_format(self) -> torch.memory_format:
        return torch.channels_last if self.channels_last else torch.contiguous_format


BF16_MIN_DETER = 256  # auto picks bf16 on CPU from this GRU size up


def cuda_has_bf16() -> bool:
    """Whether the current GPU does bf16 in hardware (Ampere and later). PyTorch's own check
    counts emulation by default, which would put a T4 or V100 on slow emulated bf16 instead
    of fp16 with loss scaling."""
    try:
        return torch.cuda.is_bf16_supported(including_emulation=False)
    except TypeError:  # a PyTorch without the argument (before 2.3): no emulation counted
        return torch.cuda.is_bf16_supported()


def resolve_precision(name: str, device: torch.device, model=None) -> Precision:
    """Maps ``run.precision``, the device and (for ``auto`` on CPU) the model config
    (:class:`mtd.config.ModelConfig`, None: assume large) to a :class:`Precision`."""
    if name not in ("auto", "fp32", "bf16", "fp16"):
        raise ValueError(f"unknown precision {name!r}; valid: auto, fp32, bf16, fp16")
    if name == "auto":
        if device.type == "cuda":
            name = "bf16" if cuda_has_bf16() else "fp16"
        elif (device.type == "cpu" and cpu_has_bf16()
              and (model is None or model.deter >= BF16_MIN_DETER)):
            name = "bf16"
        else:
            name = "fp32"
    if name == "fp16" and device.type != "cuda":
        raise ValueError("precision 'fp16' needs a CUDA device; use 'bf16' or 'fp32' on CPU")
    dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[name]
    return Precision(name=name, device=device, dtype=dtype, channels_last=dtype is not None)
