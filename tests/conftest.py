"""Test-wide settings, applied before any test imports Ray.

Ray clusters started by the tests keep token authentication on (Ray 2.60's default for new
clusters): a random token for this test session, set before Ray reads its config.
"""

import os
import uuid

import pytest

os.environ.setdefault("RAY_AUTH_MODE", "token")
os.environ.setdefault("RAY_AUTH_TOKEN", uuid.uuid4().hex)
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.pop("RAY_ADDRESS", None)

# mtd first, before any test module imports crafter (whose opensimplex imports numba): numba
# fixes its vector width at its first kernel (mtd.numba_target). With tests/test_env.py
# collected first, this process's kernels ran 256-bit and the same-seed test, whose fresh
# interpreter imports mtd first, failed on the last bits.
import mtd  # noqa: E402,F401


@pytest.fixture
def one_thread():
    """One torch thread: tiny models run as fast on one, and a second intra-op thread stalls
    badly when the cores are shared (measured 40x slower under load, docs/model.md)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
