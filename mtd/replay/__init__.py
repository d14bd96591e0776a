"""Multi-task replay (design sections 5-6): the task taxonomy, relabeling and the replay shard.

Plain NumPy; no Ray. :mod:`mtd.replay.taxonomy` classifies tasks at a time index into the six
variations and reads strategies; :func:`relabel` turns an episode window into training targets
for one task label; :class:`ReplayShard` stores finished episodes (optionally on disk) and
samples relabeled batches under a strategy.
"""

from mtd.replay.relabel import STEP_KEYS, relabel
from mtd.replay.shard import NoCandidateError, ReplayShard
from mtd.replay.taxonomy import (STRATEGIES, VARIATIONS, Timing, candidates, parse_strategy,
                                 timings, training_strategy)

__all__ = [
    "ReplayShard",
    "NoCandidateError",
    "relabel",
    "STEP_KEYS",
    "parse_strategy",
    "training_strategy",
    "STRATEGIES",
    "VARIATIONS",
    "Timing",
    "timings",
    "candidates",
]
