"""MT-Dreamer on Ray: multi-task replay relabeling for model-based RL on Multi-Task Crafter.

Importing :mod:`mtd` registers ``mtd/MultiTaskCrafter-v0`` with gymnasium. The learning core
(:mod:`mtd.envs`, :mod:`mtd.records`, :mod:`mtd.replay`, :mod:`mtd.model`, :mod:`mtd.metrics`)
never imports Ray; :mod:`mtd.runtime` holds every Ray actor. On AVX-512 CPUs it also lets
numba use 512-bit vectors (:mod:`mtd.numba_target`).
"""

from mtd.numba_target import prefer_wide_vectors as _prefer_wide_vectors

_prefer_wide_vectors()  # before anything imports numba (crafter's opensimplex does)

import gymnasium as _gym  # noqa: E402

from mtd.tasks import TASKS  # noqa: E402

__version__ = "0.1.0"
__all__ = ["TASKS", "__version__"]

if "mtd/MultiTaskCrafter-v0" not in _gym.registry:
    _gym.register(id="mtd/MultiTaskCrafter-v0", entry_point="mtd.envs:MultiTaskCrafter")
