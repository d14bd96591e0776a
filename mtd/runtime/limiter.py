"""The sample-to-insert rate limiter (Reverb's ``SampleToInsertRatio``, dreamerv3's
``SamplesPerInsert``), as a plain object with its own tests.

It holds the learner at one update per ``train_every`` aggregate env steps after ``prefill``:

* target updates after I env steps: ``U*(I) = floor((I - prefill) / train_every)`` (0 before
  prefill is done);
* the learner may take an update only while ``updates < U*(inserts)`` (it waits for data, it
  never runs ahead of the ratio);
* env steps may be granted only while the learner is at most ``error_buffer(I)`` updates behind
  the target (``U*(I) - updates <= buffer``), where the buffer is
  ``max(min_buffer, tolerance * U*(I))``; before the learner is *ready* (the replay holds data
  to sample), inserts are not limited, as Reverb's ``min_size_to_sample``;
* nothing is granted past the step ``budget``.

So over a run the achieved ratio ``updates / (inserts - prefill)`` stays within ``tolerance``
of ``1 / train_every`` once ``U*`` exceeds ``min_buffer / tolerance``, and equals it at the end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class RateLimiter:
    train_every: int
    prefill: int
    budget: int
    tolerance: float = 0.05
    min_buffer: int = 4
    inserts: int = 0  # env steps granted
    updates: int = 0  # learner updates granted
    ready: bool = False  # replay holds data: the first episode reported, or the learner says so

    def __post_init__(self):
        if self.train_every < 1:
            raise ValueError(f"train_every must be >= 1, got {self.train_every}")
        if self.prefill < 0 or self.budget < 1:
            raise ValueError(f"prefill must be >= 0 and budget >= 1, got {self.prefill}, "
                             f"{self.budget}")
        if not 0 < self.tolerance < 1:
            raise ValueError(f"tolerance must lie in (0, 1), got {self.tolerance}")

    def target_updates(self, inserts: int | None = None) -> int:
        inserts = self.inserts if inserts is None else inserts
        return max(0, (inserts - self.prefill) // self.train_every)

    @property
    def final_updates(self) -> int:
        """Updates the run ends with: the target at the budget (or at the steps granted, which
        may pass the budget by less than one grant unit)."""
        return self.target_updates(max(self.budget, self.inserts))

    def buffer(self) -> int:
        return max(self.min_buffer, math.floor(self.tolerance * self.target_updates()))

    def insert_allowance(self) -> int:
        """Env steps that may be granted now (0: wait, or the budget is spent)."""
        left = self.budget - self.inserts
        if left <= 0:
            return 0
        if not self.ready:
            return left
        # largest I with floor((I - prefill) / train_every) - updates <= buffer (in prefill
        # too: the rest of the prefill and the buffer, not the whole budget in one grant)
        limit = self.prefill + (self.updates + self.buffer() + 1) * self.train_every - 1
        return max(0, min(left, limit - self.inserts))

    def sample_allowance(self) -> int:
        """Updates that may be taken now (0: wait for more env steps)."""
        if not self.ready:
            return 0
        return max(0, self.target_updates() - self.updates)

    def grant_inserts(self, n: int) -> int:
        n = max(0, min(int(n), self.insert_allowance()))
        self.inserts += n
        return n

    def grant_updates(self, n: int) -> int:
        n = max(0, min(int(n), self.sample_allowance()))
        self.updates += n
        return n

    @property
    def done(self) -> bool:
        """Budget spent and the learner at its final update count."""
        return self.inserts >= self.budget and self.updates >= self.final_updates

    def achieved_ratio(self) -> float:
        """updates / (inserts - prefill): compare with 1 / train_every."""
        steps = self.inserts - self.prefill
        return self.updates / steps if steps > 0 else 0.0
