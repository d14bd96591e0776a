"""Compiles the numba kernels of :mod:`mtd.model` in child processes when numba's on-disk
cache lacks them, so that every process runs them from the cache and computes the same bits.

**Why.** A process that compiles a ``parallel=True`` kernel runs different machine code from
one that loads the same kernel from numba's cache, and with fast-math ``reassoc`` the two sum
rows in different orders (docs/model.md, "Same seed, first run after a compile"). numba
compiles the parallel loop body (the *gufunc*) as a library of its own, optimises it and adds
it to the process's JIT; it then links a copy into the kernel's library, whose module is
optimised again, and the cache stores that library. A loading process therefore runs the
twice-optimised copy, but in the compiling process the copy's weak symbol resolves to the
gufunc added first, the once-optimised one. Measured on the LayerNorm + ELU backward
(500 x 400, with ``pre``): the object code stored in the cache and the code compiled in the
process were byte-identical, yet ``pre``'s gradient differed between the compiling process
and every later one; a process that loaded the kernel and then compiled it again got the
compiling process's bits.

**What this module does.** :func:`ensure` runs once per process before the first kernel
module is imported (:mod:`mtd.model.fused` and :mod:`mtd.model.observe_loop` call it). It
checks numba's cache index for every signature in :data:`SIGNATURES`: the argument types the
model's code paths pass (float32 and bf16, training and acting, any preset;
``tests/test_kernel_cache.py`` checks that updates and acting pass no other). Where one is
missing, it runs ``python -m mtd.model.kernel_cache KERNEL ...`` (:func:`main`) in one child
process per CPU (up to 4), which compile them into the cache. It holds a file lock in the
cache folder meanwhile, so that processes starting together (Ray actors) compile once. The
calling process then loads the kernels like any other. Children that fail, or that leave a
signature uncached, leave the old behaviour (compile in process) with a warning.
``MTD_NUMBA_PRECOMPILE=0`` turns this off; ``MTD_NUMBA_PRECOMPILE_LOG=1`` prints to stderr
which kernels the children compiled and how long it took.

It reads numba's cache internals (``Dispatcher._cache``, the index of its cache file); with
a numba version that lacks them, :func:`missing` raises and :func:`ensure` warns and falls
back as above.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

__all__ = ["SIGNATURES", "ensure", "missing", "compile_all", "dispatchers", "kernels", "groups"]

# Argument types per kernel, one string per signature: ``<k><n>`` a C-contiguous writable
# array of n dimensions of kind k (h uint16 = bf16 bits, f float32, b uint8, w uint32,
# n int32), ``i`` int64, ``s`` a float32 scalar, ``t`` bool.
SIGNATURES: dict[str, dict[str, tuple[str, ...]]] = {
    "image_kernels": {
        "nll_bf16": ("h2 b2 f1",),
        "nll_f32": ("f2 b2 f1",),
        "nll_grad_bf16": ("h2 b2 f1 h2",),
        "nll_grad_f32": ("f2 b2 f1 f2",),
        "preprocess_bf16": ("b2 h2",),
    },
    "layout_kernels": {
        "overlap_add": ("h5 f1 h3 i i", "w5 f1 w3 i i"),
        "transpose": ("h2 h2", "f2 f2"),  # fused.transposed takes float32 too
        "windows": ("f4 f6 i i", "h4 h6 i i"),
    },
    "ln_elu_kernels": {
        "backward": ("h2 f1 h2 f1 f1 f1 f1 h2 f2 f2 f2",),
        "forward": ("h2 f1 f1 f1 s h2 f1 f1",),
    },
    "loop_kernels": {
        "gru": ("f2 i f1 f1 s s f3 f2 f3 f2 f2",
                "h2 i f1 f1 s s f3 f2 f3 f2 h2"),
        "gru_back": ("f3 f2 f2 f3 f2 i f1 f1 s f3 f2 f2 f2 f1 f1",
                     "f3 h2 f2 f3 f2 i f1 f1 s f3 f2 h2 f2 f1 f1"),
        "ln_elu_back": ("f2 f3 f2 f2 i f1 f1 f2 f1 f1",
                        "h2 f3 f2 f2 i f1 f1 h2 f1 f1"),
        "posterior_in": ("f2 f3 i f1 f1 s f3 f2 f2 f2",
                         "h2 f3 i f1 f1 s f3 f2 f2 h2"),
        "sample": ("f2 i f3 i t f2 f3 f3 f2 f3",
                   "h2 i f3 i t f2 f3 f3 h2 h3"),
        "sample_back": ("f3 f3 f2 f2 f3 i i f2",
                        "f3 f3 h2 f2 f3 i i h2"),
        "transition_back": ("f2 f3 f2 f2 i f1 f1 f2 f2 f2 f3 f2 f1 f1",
                            "h2 f3 f2 f2 i f1 f1 f2 f2 h2 f3 f2 f1 f1"),
        "transition_in": ("f2 f3 i f1 f1 s f3 f2 f2 f3 f2 f2",
                          "h2 f3 i f1 f1 s f3 f2 f2 f3 f2 h2"),
    },
    "onehot_kernels": {
        "gather_add": ("h2 n2 f2", "w2 n2 f2"),
        "outside": ("n2 i",),
        "scatter_rows": ("h2 n2 f2", "w2 n2 f2"),
    },
    "step_kernels": {
        "gru_gates": ("h2 f1 f1 s s f2 f2",),
        "sample_bf16": ("h3 f2 n2 h2",),
    },
}

ENV = "MTD_NUMBA_PRECOMPILE"
TIMEOUT_S = 900  # a cold compile of all kernels takes 37 s in two children on 2 idle cores
_DONE = False
_LOCK = threading.Lock()


def parse(sig: str) -> tuple:
    """One :data:`SIGNATURES` string -> a tuple of numba types."""
    from numba import types

    kinds = {"h": types.uint16, "f": types.float32, "b": types.uint8, "w": types.uint32,
             "n": types.int32}
    scalars = {"i": types.int64, "s": types.float32, "t": types.boolean}
    out = []
    for tok in sig.split():
        if tok in scalars:
            out.append(scalars[tok])
        elif len(tok) == 2 and tok[0] in kinds and tok[1].isdigit():
            out.append(types.Array(kinds[tok[0]], int(tok[1]), "C"))
        else:
            raise ValueError(f"bad kernel signature token {tok!r} in {sig!r}; valid: "
                             f"{', '.join(scalars)} or <{''.join(kinds)}><ndim>")
    return tuple(out)


Kernel = tuple[str, str]  # (module, kernel name), e.g. ("ln_elu_kernels", "backward")


def kernels() -> list[Kernel]:
    """Every kernel of :data:`SIGNATURES`."""
    return [(m, k) for m, ks in SIGNATURES.items() for k in ks]


def groups(todo: list[Kernel], n: int) -> list[list[Kernel]]:
    """The kernels ``todo`` in at most ``n`` groups of about equal signature counts. Each
    kernel stays in one group: numba keeps one index file per kernel, which two processes
    compiling its signatures at once could each overwrite."""
    out: list[list[Kernel]] = [[] for _ in range(max(1, n))]
    load = [0] * len(out)
    for m, k in sorted(todo, key=lambda mk: (-len(SIGNATURES[mk[0]][mk[1]]), mk)):
        i = load.index(min(load))
        out[i].append((m, k))
        load[i] += len(SIGNATURES[m][k])
    return [g for g in out if g]


def dispatchers(which: list[Kernel] | None = None):
    """``(kernel, signature string, dispatcher, types)`` for every signature of the kernels
    ``which`` (all of :data:`SIGNATURES` by default); imports the kernel modules, compiles
    nothing."""
    for module, name in kernels() if which is None else which:
        mod = importlib.import_module(f"mtd.model.{module}")
        for sig in SIGNATURES[module][name]:
            yield (module, name), sig, getattr(mod, name), parse(sig)


def _cached(dispatcher, sig: tuple) -> bool:
    cache = dispatcher._cache
    key = cache._index_key(sig, dispatcher.targetctx.codegen())
    data_name = cache._cache_file._load_index().get(key)
    return data_name is not None and os.path.exists(os.path.join(cache.cache_path, data_name))


def _uncached(which: list[Kernel] | None = None) -> list[tuple[Kernel, str]]:
    return [(kernel, sig) for kernel, sig, d, types in dispatchers(which)
            if not _cached(d, types)]


def missing(which: list[Kernel] | None = None) -> list[str]:
    """``module.kernel(signature)`` for each signature of the kernels ``which`` (all by
    default) that numba's cache does not hold."""
    return [f"{m}.{k}({sig})" for (m, k), sig in _uncached(which)]


def compile_all(which: list[Kernel] | None = None) -> int:
    """Compiles (or loads) every signature of the kernels ``which`` (all by default) into
    numba's cache; returns how many it compiled."""
    compiled = 0
    for _, _, d, types in dispatchers(which):
        before = sum(d.stats.cache_misses.values())
        d.compile(types)
        compiled += sum(d.stats.cache_misses.values()) - before
    return compiled


def _cache_dir() -> Path:
    from mtd.model import ln_elu_kernels

    return Path(ln_elu_kernels.forward._cache.cache_path)


def _workers() -> int:
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, 4))


def _compile_in_children(todo: list[Kernel]) -> None:
    """Compiles the kernels ``todo`` in child processes, one per CPU (up to 4), each a group
    of :func:`groups` (numba compiles in one thread: all 30 signatures from a cold cache took
    64 s in one child, 37 s in two, on 2 cores)."""
    root = str(Path(__file__).resolve().parents[2])  # the folder holding the mtd package
    env = dict(os.environ, **{ENV: "0"})
    if "NUMBA_CPU_FEATURES" not in env:  # this process's numba took the host's features
        env["MTD_NUMBA_WIDE"] = "0"  # (see mtd.numba_target), and so must the children's
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    t0 = time.monotonic()
    parts = groups(todo, _workers())
    procs = [subprocess.Popen([sys.executable, "-m", "mtd.model.kernel_cache",
                               *(f"{m}.{k}" for m, k in part)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for part in parts]
    errors = []
    for i, proc in enumerate(procs):
        try:
            out, _ = proc.communicate(timeout=max(1.0, TIMEOUT_S - (time.monotonic() - t0)))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            errors.append(f"child {i + 1} of {len(procs)} ran past {TIMEOUT_S} s")
            continue
        if proc.returncode != 0:
            errors.append(f"child {i + 1} of {len(procs)} exited {proc.returncode}: "
                          f"{out[-600:]}")
    if errors:
        raise RuntimeError("; ".join(errors))
    if os.environ.get("MTD_NUMBA_PRECOMPILE_LOG"):
        print(f"mtd: compiled the numba kernels {', '.join(f'{m}.{k}' for m, k in todo)} in "
              f"{len(procs)} child processes in {time.monotonic() - t0:.1f} s", file=sys.stderr)


def ensure() -> None:
    """Makes numba's cache hold every kernel signature before this process uses one (see the
    module docstring); a no-op after the first call and where ``MTD_NUMBA_PRECOMPILE`` is
    ``0`` / ``false`` / ``no``."""
    global _DONE
    if _DONE:
        return
    with _LOCK:
        if _DONE:
            return
        try:
            if os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "no"):
                _ensure()
        finally:
            _DONE = True


def _warn(what: str) -> None:
    warnings.warn(f"mtd: {what}; those kernels compile in this process, whose float32 sums "
                  "may then differ in the last bits from processes that load them from "
                  "numba's cache (docs/model.md)", stacklevel=4)


def _ensure() -> None:
    try:
        if not missing():
            return
    except Exception as exc:  # noqa: BLE001 - numba internals changed: compile in process
        _warn(f"cannot read numba's cache index ({type(exc).__name__}: {exc})")
        return
    lock = None
    try:
        import fcntl

        folder = _cache_dir()
        folder.mkdir(parents=True, exist_ok=True)
        lock = open(folder / "mtd-precompile.lock", "w")
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be compiling them now
        todo = sorted({kernel for kernel, _ in _uncached()})
        if todo:
            _compile_in_children(todo)
            left = missing()
            if left:
                _warn(f"numba's cache still lacks {', '.join(left)} after compiling them in "
                      "child processes")
    except Exception as exc:  # noqa: BLE001 - fall back to compiling in this process
        _warn(f"compiling the numba kernels in child processes failed ({type(exc).__name__}: "
              f"{' '.join(str(exc).split())[:600]})")
    finally:
        if lock is not None:
            lock.close()  # releases the flock


def main(argv: list[str] | None = None) -> None:
    """``python -m mtd.model.kernel_cache [module.kernel ...]``: compiles every signature of
    the kernels named (all by default) into numba's cache."""
    argv = sys.argv[1:] if argv is None else argv
    known = kernels()
    which = [tuple(a.split(".", 1)) for a in argv] or None
    bad = [a for a, w in zip(argv, which or []) if w not in known]
    if bad:
        raise SystemExit(f"unknown kernel {bad[0]!r}; valid: "
                         f"{', '.join(f'{m}.{k}' for m, k in known)}")
    n = compile_all(which)
    left = missing(which)
    if left:
        raise SystemExit(f"numba's cache still lacks {', '.join(left)} after compiling")
    print(f"{n} kernel signatures compiled into {_cache_dir()}")


if __name__ == "__main__":
    main()
