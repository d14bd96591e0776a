"""mtd.model.kernel_cache: the numba kernels are compiled in child processes, so every process
runs them from numba's cache; its signature table covers what training and acting pass."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mtd.config import apply_overrides, load_config
from mtd.model import Agent, kernel_cache, random_batch

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

MODULES = ("image_kernels", "layout_kernels", "ln_elu_kernels", "loop_kernels", "onehot_kernels",
           "step_kernels")


def _cached_dispatchers():
    """``(module, name) -> dispatcher`` for every numba kernel with ``cache=True``."""
    import importlib

    from numba.core.caching import FunctionCache

    out = {}
    for m in MODULES:
        mod = importlib.import_module(f"mtd.model.{m}")
        for name, d in vars(mod).items():
            if getattr(d, "py_func", None) is not None and d.py_func.__module__ == mod.__name__ \
                    and isinstance(getattr(d, "_cache", None), FunctionCache):
                out[(m, name)] = d
    return out


def test_table_lists_every_cached_kernel():
    assert set(_cached_dispatchers()) == set(kernel_cache.kernels())


def test_training_and_acting_pass_only_listed_signatures(monkeypatch):
    """Updates and acting of the test preset in bf16 and float32, with every size threshold
    of the fused kernels lowered so that all of them apply (their types do not depend on
    sizes); every signature any kernel holds in this process (these and earlier tests' calls)
    must be in the table, or that kernel would compile in process."""
    from mtd.model import fused

    monkeypatch.setattr(fused, "MIN_ELEMENTS", 1)
    obs = {"image": np.zeros((3, 64, 64, 3), np.uint8), "task": np.eye(4, dtype=np.float32)[:3],
           "is_first": np.ones(3, bool)}
    for precision in ("bf16", "fp32"):
        cfg = apply_overrides(load_config("test"), [f"run.precision={precision}"])
        agent = Agent(cfg, 4, 5, (64, 64, 3), seed=0)
        agent.train_step(random_batch(cfg.replay.batch, cfg.replay.length, 4, 5, seed=0))
        state = None
        for greedy in (False, True):
            _, state = agent.policy(obs, state, greedy=greedy)
    listed = {(m, k, kernel_cache.parse(s)) for m, ks in kernel_cache.SIGNATURES.items()
              for k, sigs in ks.items() for s in sigs}
    used = {(m, k, tuple(sig)) for (m, k), d in _cached_dispatchers().items()
            for sig in d.overloads}
    assert {(m, k) for m, k, _ in used} >= {("ln_elu_kernels", "backward"),
                                            ("loop_kernels", "gru_back"),
                                            ("step_kernels", "sample_bf16"),
                                            ("step_kernels", "gru_gates"),
                                            ("onehot_kernels", "gather_add"),
                                            ("onehot_kernels", "scatter_rows")}
    assert used - listed == set()


def test_parse_and_cli_errors():
    from numba import types

    assert kernel_cache.parse("h2 f1 s i t") == (types.Array(types.uint16, 2, "C"),
                                                 types.Array(types.float32, 1, "C"),
                                                 types.float32, types.int64, types.boolean)
    with pytest.raises(ValueError, match="bad kernel signature token 'x3'"):
        kernel_cache.parse("h2 x3")
    out = subprocess.run([sys.executable, "-m", "mtd.model.kernel_cache", "ln_elu_kernels.nope"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "unknown kernel 'ln_elu_kernels.nope'; valid:" in out.stderr
    assert "ln_elu_kernels.backward" in out.stderr


def test_groups_keep_each_kernel_whole_and_balance_signatures():
    todo = kernel_cache.kernels()
    parts = kernel_cache.groups(todo, 2)
    assert sorted(k for p in parts for k in p) == sorted(todo)
    loads = [sum(len(kernel_cache.SIGNATURES[m][k]) for m, k in p) for p in parts]
    assert len(parts) == 2 and max(loads) - min(loads) <= 2
    assert kernel_cache.groups(todo[:1], 4) == [todo[:1]]


def test_ensure_compiles_in_children_then_loads_and_falls_back_with_a_warning(tmp_path):
    """In a fresh interpreter with an empty numba cache and a table of one cheap kernel:
    ``ensure`` fills the cache from a child process and this process then loads the kernel
    (a cache hit, no compile); a signature the children cannot add leaves a warning and the
    kernel still runs; ``MTD_NUMBA_PRECOMPILE=0`` starts no child."""
    code = textwrap.dedent("""
        import json, warnings
        import numpy as np
        from mtd.model import kernel_cache as kc
        out = {}
        kc.SIGNATURES = {"image_kernels": {"preprocess_bf16": ("b2 h2",)}}
        out["before"] = kc.missing()
        kc.ensure()
        out["after"] = kc.missing()
        from mtd.model import image_kernels as ik
        img, bits = np.arange(12, dtype=np.uint8).reshape(2, 6), np.zeros((2, 6), np.uint16)
        ik.preprocess_bf16(img, bits)
        d = ik.preprocess_bf16.stats
        out["hits"], out["misses"] = sum(d.cache_hits.values()), sum(d.cache_misses.values())
        kc._DONE = False  # a signature the children's table lacks
        kc.SIGNATURES = {"image_kernels": {"preprocess_bf16": ("b2 h2", "b2 f2")}}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            kc.ensure()
        out["warnings"] = [str(w.message) for w in caught]
        out["lock"] = (kc._cache_dir() / "mtd-precompile.lock").exists()
        print(json.dumps(out))
    """)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    env.pop("MTD_NUMBA_PRECOMPILE", None)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env=env)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["before"] == ["image_kernels.preprocess_bf16(b2 h2)"]
    assert out["after"] == []
    assert (out["hits"], out["misses"]) == (1, 0)
    assert out["lock"]
    assert len(out["warnings"]) == 1
    assert "still lacks image_kernels.preprocess_bf16(b2 f2)" in out["warnings"][0]

    off = dict(env, MTD_NUMBA_PRECOMPILE="0", NUMBA_CACHE_DIR=str(tmp_path / "off"))
    code_off = ("from mtd.model import kernel_cache as kc\n"
                "kc.SIGNATURES = {'image_kernels': {'nll_bf16': ('h2 b2 f1',)}}\n"
                "kc.ensure(); print(len(kc.missing()))")
    run = subprocess.run([sys.executable, "-c", code_off], capture_output=True, text=True,
                         timeout=120, env=off)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split()[-1] == "1"


def test_processes_starting_together_compile_once(tmp_path):
    """Two fresh interpreters on one empty cache (as Ray actors starting together): the file
    lock lets one of them compile, the other finds the kernel cached, and both load it."""
    code = textwrap.dedent("""
        import json
        import numpy as np
        from mtd.model import kernel_cache as kc
        kc.SIGNATURES = {"image_kernels": {"preprocess_bf16": ("b2 h2",)}}
        kc.ensure()
        from mtd.model import image_kernels as ik
        ik.preprocess_bf16(np.zeros((2, 6), np.uint8), np.zeros((2, 6), np.uint16))
        d = ik.preprocess_bf16.stats
        print(json.dumps([kc.missing(), sum(d.cache_hits.values()),
                          sum(d.cache_misses.values())]))
    """)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), MTD_NUMBA_PRECOMPILE_LOG="1")
    env.pop("MTD_NUMBA_PRECOMPILE", None)
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=300))
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], [e[-2000:] for _, e in outs]
    assert [json.loads(o.strip().splitlines()[-1]) for o, _ in outs] == [[[], 1, 0]] * 2
    compiled = [e.count("mtd: compiled the numba kernels image_kernels.preprocess_bf16")
                for _, e in outs]
    assert sorted(compiled) == [0, 1]
