"""Task assignment, the rule both multi-task envs share (design section 3).

The first task of an episode is drawn from the assignment distribution; when the assigned task
is completed, the next one is drawn uniformly from the tasks not yet completed; a task
completed while another is assigned is completed all the same and can no longer be assigned.
When every task is completed nothing is left to assign and the assignment stays as it was.
"""

from __future__ import annotations

from typing import Sequence

import operator

import numpy as np

__all__ = ["TaskAssignment", "check_action", "check_count", "check_distribution", "check_pair",
           "check_seed"]


def check_action(action, n: int) -> int:
    """``action`` as an int in ``[0, n)``; anything else (a float, a negative index, a
    number past the last action) is refused before the env changes."""
    try:
        a = operator.index(action)
    except TypeError:
        raise ValueError(f"action must be an integer in [0, {n}), got {action!r} "
                         f"({type(action).__name__})") from None
    if not 0 <= a < n:
        raise ValueError(f"action must be an integer in [0, {n}), got {a}")
    return a


def check_count(name: str, value, low: int, high: int | None = None, what: str = "") -> int:
    """``value`` as an int in ``[low, high]`` (no upper bound for None); a float (even 2.0, as
    ``int()`` would silently cut 2.7 to 2), a bool or a number out of range is refused with a
    ValueError naming ``name`` and what is valid (``what``: the unit, e.g. "steps")."""
    valid = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"
    valid += f" ({what})" if what else ""
    try:
        if isinstance(value, (bool, np.bool_)):
            raise TypeError
        n = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be {valid}, got {value!r} "
                         f"({type(value).__name__})") from None
    if n < low or (high is not None and n > high):
        raise ValueError(f"{name} must be {valid}, got {n}")
    return n


def check_pair(name: str, value, low: int, what: str) -> tuple[int, int]:
    """``value`` as (width, height), two ints >= ``low`` (``what``: the unit, e.g. "pixels");
    a float (64.9 was cut to 64), a string, a bool, a single number or a value below ``low``
    is refused with a ValueError naming ``name`` and what is valid."""
    try:
        if isinstance(value, (str, bytes)):
            raise TypeError
        pair = tuple(value)
    except TypeError:
        pair = ()
    try:
        if len(pair) != 2:
            raise ValueError
        return tuple(check_count(name, v, low) for v in pair)
    except ValueError:
        raise ValueError(f"{name} must be (width, height) in {what}, two integers >= {low}, "
                         f"got {value!r}") from None


def check_seed(seed) -> int | None:
    """``seed`` as None or an int >= 0 (NumPy integers too); a float, a string, a bool or a
    negative number is refused with a ValueError (gymnasium raised its own error type at the
    first reset, after the env had been built)."""
    if seed is None:
        return None
    try:
        if isinstance(seed, (bool, np.bool_)):
            raise TypeError
        n = operator.index(seed)
    except TypeError:
        n = None
    if n is None or n < 0:
        raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")
    return n


def check_distribution(p: Sequence[float] | None, k: int) -> np.ndarray:
    """A valid probability vector over ``k`` tasks, uniform when ``p`` is None."""
    if p is None:
        return np.full(k, 1.0 / k)
    try:  # 'uniform' or {1: 2} failed inside NumPy, naming no argument
        arr = np.asarray(p, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    with np.errstate(over="ignore"):
        if (arr is None or arr.shape != (k,) or not np.all(np.isfinite(arr)) or np.any(arr < 0)
                or not 0 < arr.sum() < np.inf):  # 22 x 1e308 summed to inf: all-zero weights
            raise ValueError(f"assignment must be {k} non-negative finite weights with a "
                             f"positive finite sum, got {p!r}")
    return arr / arr.sum()


def check_can_step(started: bool, done: bool) -> None:
    """The RuntimeError of a ``step()`` before the first ``reset()`` or after the episode's end."""
    if not started:
        raise RuntimeError("step() called before reset()")
    if done:
        raise RuntimeError("step() called on a finished episode; call reset() first")


class TaskAssignment:
    """Which task is assigned and which are completed, for one episode at a time."""

    def __init__(self, num_tasks: int, distribution: Sequence[float] | None = None):
        self.num_tasks = num_tasks
        self.distribution = check_distribution(distribution, num_tasks)
        self.completed = np.zeros(num_tasks, bool)
        self.assigned = 0
        self._eye = np.eye(num_tasks, dtype=np.uint8)

    def reset(self, rng: np.random.Generator) -> int:
        """A new episode: nothing completed, the first task drawn; returns it."""
        self.completed[:] = False
        self.assigned = int(rng.choice(self.num_tasks, p=self.distribution))
        return self.assigned

    def update(self, unlocked: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """Records a step on which the tasks in ``unlocked`` (K bool, cumulative or not) are
        done; returns ``(completed_now, acted_under)``: the tasks completed on this step and
        the task the step's action was taken under (the assignment before any reassignment)."""
        completed_now = np.asarray(unlocked, bool) & ~self.completed
        self.completed |= completed_now
        acted_under = self.assigned
        if completed_now[acted_under] and not self.all_done:
            open_tasks = np.flatnonzero(~self.completed)
            self.assigned = int(open_tasks[rng.integers(len(open_tasks))])
        return completed_now, acted_under

    @property
    def all_done(self) -> bool:
        return bool(self.completed.all())

    def onehot(self) -> np.ndarray:
        """uint8 one-hot of the task assigned now (a fresh array)."""
        return self._eye[self.assigned].copy()
