"""512-bit vectors for the numba kernels on AVX-512 CPUs (set up when :mod:`mtd` is imported).

LLVM tunes every AVX-512 Intel CPU to *prefer* 256-bit vectors (its ``prefer-256-bit``
tuning flag), so numba's loops use ymm registers even where zmm ones are faster. For the
LayerNorm + ELU, GRU-gate and sampling kernels of :mod:`mtd.model.fused` the wide vectors
are measured faster on the development machine (docs/model.md, "512-bit vectors"): one
thread, the forward over the paper encoder's 768,800 x 48 activation 54 -> 37 ms, over
48,320 x 400 3.7 -> 2.8 ms; a whole paper-size learner update ~5-8 % faster.

numba fixes its target features when its CPU target is first created (the first ``@njit``
of the process, which crafter's opensimplex already does at import), from the environment
variable ``NUMBA_CPU_FEATURES`` or else the host's features. :func:`prefer_wide_vectors`
therefore sets ``NUMBA_CPU_FEATURES`` to the host's features plus ``-prefer-256-bit``
before numba is imported, and only where all of these hold:

* the host CPU has AVX-512F (elsewhere the flag means nothing);
* ``NUMBA_CPU_FEATURES`` is not set already (the user's choice wins);
* numba has not been imported yet in this process (then it would not take effect, and a
  RuntimeWarning says so: that process's kernels are slower and round otherwise);
* ``MTD_NUMBA_WIDE`` is not ``0`` / ``false`` / ``no`` (the opt-out).

It changes code generation only: LLVM keeps IEEE semantics for code compiled without
``fastmath`` (crafter's world generation is bit-identical), and the fast-math kernels' sums
may round in another order. numba's on-disk cache is keyed by the feature string, so cached
kernels of the two settings do not mix.
"""

from __future__ import annotations

import os
import sys
import warnings

__all__ = ["prefer_wide_vectors"]

FLAG = "-prefer-256-bit"


def prefer_wide_vectors() -> bool:
    """Sets ``NUMBA_CPU_FEATURES`` as described in the module docstring; returns whether it
    did."""
    if os.environ.get("MTD_NUMBA_WIDE", "1").strip().lower() in ("0", "false", "no"):
        return False
    if "NUMBA_CPU_FEATURES" in os.environ:
        return False
    late = "numba" in sys.modules
    try:
        import llvmlite.binding as ll

        features = ll.get_host_cpu_features().flatten()
    except (ImportError, RuntimeError):  # no llvmlite (so no numba), or LLVM can't tell
        return False
    if "+avx512f" not in features.split(","):
        return False
    if late:  # e.g. `import crafter` (opensimplex) before `import mtd`
        warnings.warn("mtd: numba was imported before mtd, so its kernels use 256-bit vectors "
                      "in this process: ~5-8 % slower updates on this AVX-512 CPU, and float32 "
                      "sums that round otherwise than in processes that import mtd first "
                      "(another run with the same seed then differs); import mtd first, or "
                      "set MTD_NUMBA_WIDE=0 everywhere (docs/model.md, item 13)",
                      RuntimeWarning, stacklevel=3)
        return False
    os.environ["NUMBA_CPU_FEATURES"] = f"{features},{FLAG}"
    return True
