"""mtd.numba_target: numba's 512-bit vector preference, set when mtd is imported (each case
in a fresh interpreter, since numba fixes its target features once per process)."""

import json
import os
import subprocess
import sys

import pytest

from mtd.numba_target import FLAG

llvm = pytest.importorskip("llvmlite.binding")
pytest.importorskip("numba")

HOST = llvm.get_host_cpu_features().flatten()
WIDE_HOST = "+avx512f" in HOST.split(",")

PROBE = """
import json, os, sys
{before}
import mtd
import numba
from numba.core.registry import cpu_target
print(json.dumps({{"env": os.environ.get("NUMBA_CPU_FEATURES"),
                   "codegen": cpu_target.target_context.codegen()._tm_features}}))
"""


def _probe(before: str = "", **env) -> dict:
    full = {k: v for k, v in os.environ.items()
            if k not in ("NUMBA_CPU_FEATURES", "MTD_NUMBA_WIDE")}
    full.update(env)
    out = subprocess.run([sys.executable, "-c", PROBE.format(before=before)], env=full,
                         capture_output=True, text=True, timeout=120, check=True)
    return {**json.loads(out.stdout.strip().splitlines()[-1]), "stderr": out.stderr}


def test_wide_vectors_on_avx512_hosts_only():
    got = _probe()
    if WIDE_HOST:
        assert got["env"] == f"{HOST},{FLAG}"
        assert got["codegen"].split(",")[-1] == FLAG  # numba compiles with it
    else:
        assert got["env"] is None
        assert FLAG not in got["codegen"].split(",")


def test_opt_out_and_user_choice_win():
    assert _probe(MTD_NUMBA_WIDE="0")["env"] is None
    assert FLAG not in _probe(MTD_NUMBA_WIDE="no")["codegen"].split(",")
    user = _probe(NUMBA_CPU_FEATURES=HOST)
    assert user["env"] == HOST and FLAG not in user["codegen"].split(",")


def test_too_late_once_numba_is_imported_and_said_so():
    """`import crafter` (opensimplex's numba) before `import mtd`: 256-bit kernels, slower and
    rounding otherwise than every process that imports mtd first (the same-seed test failed
    when pytest collected tests/test_env.py, which imports crafter first, before the others);
    a warning says so, and only where the wide vectors were due."""
    got = _probe(before="import numba")
    assert got["env"] is None and FLAG not in got["codegen"].split(",")
    assert ("numba was imported before mtd" in got["stderr"]) is WIDE_HOST, got["stderr"]
    quiet = _probe(before="import numba", MTD_NUMBA_WIDE="0")
    assert "numba was imported before mtd" not in quiet["stderr"]


@pytest.mark.skipif(not WIDE_HOST, reason="needs an AVX-512 host")
def test_this_test_process_has_it():
    """The suite's own kernels (tests/test_fused.py, test_step_kernels.py) run with it: mtd is
    imported before numba here too."""
    from numba.core.registry import cpu_target

    assert cpu_target.target_context.codegen()._tm_features.split(",")[-1] == FLAG
