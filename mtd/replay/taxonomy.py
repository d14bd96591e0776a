"""The task taxonomy of paper section 3.2 and the replay strategies of Table 1 (design section 5).

For an episode and a time index t every task j has two timings, each PAST, FUTURE or NEVER:

* assignment, from ``a_j = min{s : assigned[s] == j}``: PAST if ``a_j <= t`` (the task
  assigned at t is PAST-assigned), FUTURE if ``a_j > t``, NEVER if j is never assigned;
* completion, from ``c_j``, the s with ``task_completed[s, j]``: PAST if ``c_j <= t`` (a
  completion at index t happened on the transition into t, before the decision at t),
  FUTURE if ``c_j > t``, NEVER if j is never completed.

Past-completed tasks are never replayed, which leaves the six *variations* of
:data:`VARIATIONS`. A *strategy* is a set of variations; :data:`STRATEGIES` names the six of
Table 1 and :func:`parse_strategy` reads those names or any custom ``+``-joined set.

Everything the taxonomy needs from an episode is its per-task first-assignment and completion
indices (:func:`event_indices`, computed once per episode); a task's variation at any t is then
one vectorised comparison over the K tasks (:func:`variation_codes`).
"""

from __future__ import annotations

import enum
import warnings
from functools import lru_cache
from typing import Iterable, Union

import numpy as np

__all__ = [
    "Timing",
    "VARIATIONS",
    "STRATEGIES",
    "STRATEGY_NAMES",
    "NEVER_INDEX",
    "PAST_COMPLETED",
    "parse_strategy",
    "strategy_name",
    "event_indices",
    "timings",
    "variation_codes",
    "allowed_table",
    "candidates",
]


class Timing(enum.IntEnum):
    """When, relative to a time index t, a task is assigned or completed."""

    PAST = 0
    FUTURE = 1
    NEVER = 2


VARIATIONS: tuple[str, ...] = ("NaNc", "FaNc", "NaFc", "FaFc", "PaNc", "PaFc")
"""The six replayable variations in Table 1's column order (assignment, then completion)."""

STRATEGIES: dict[str, frozenset[str]] = {
    "nr": frozenset({"PaNc", "PaFc"}),
    "fc": frozenset({"NaFc", "FaFc", "PaFc"}),
    "cpa": frozenset({"NaFc", "FaFc", "PaNc", "PaFc"}),
    "aa": frozenset({"FaNc", "FaFc", "PaNc", "PaFc"}),
    "ac": frozenset({"FaNc", "NaFc", "FaFc", "PaNc", "PaFc"}),
    "all": frozenset(VARIATIONS),
}
"""The named strategies of paper Table 1, name -> set of variation abbreviations."""

STRATEGY_NAMES: dict[str, str] = {
    "nr": "No Relabel",
    "fc": "Future Completed",
    "cpa": "Completed or Past Assigned",
    "aa": "All Assigned",
    "ac": "All Assigned or Completed",
    "all": "All Tasks",
}

NEVER_INDEX = np.iinfo(np.int64).max
"""Sentinel index of :func:`event_indices` for a task never assigned / never completed."""

PAST_COMPLETED = len(VARIATIONS)
"""Code :func:`variation_codes` gives a past-completed task (not a variation; never replayed)."""

_ABBR = {"P": Timing.PAST, "F": Timing.FUTURE, "N": Timing.NEVER}
# (assignment timing, completion timing) -> variation code; past completed -> PAST_COMPLETED.
_CODE = np.full((3, 3), PAST_COMPLETED, np.int8)
for _i, _v in enumerate(VARIATIONS):
    _CODE[_ABBR[_v[0]], _ABBR[_v[2]]] = _i
_CODE_FLAT = _CODE.reshape(-1)
_LOOKUP = {v.lower(): v for v in VARIATIONS}

StrategySpec = Union[str, Iterable[str]]


def _valid_text() -> str:
    names = ", ".join(f"{n} ({STRATEGY_NAMES[n]})" for n in STRATEGIES)
    return (f"valid names: {names}; or abbreviations joined by '+' from "
            f"{', '.join(VARIATIONS)} (e.g. 'PaFc+NaFc')")


def parse_strategy(spec: StrategySpec) -> frozenset[str]:
    """A strategy name, a ``+``-joined set of abbreviations, or an iterable of abbreviations
    -> the frozenset of variation abbreviations it replays.

    Names and abbreviations are case-insensitive (``"CPA"``, ``"pafc+nafc"``); spaces around
    tokens are ignored; the empty string is the empty strategy. All 64 subsets of
    :data:`VARIATIONS` are accepted. A set without ``PaFc`` (the assigned task completed later,
    which the paper always replays) is allowed with a :class:`UserWarning`.

    Raises:
        ValueError: unknown name or abbreviation; the message lists the valid ones.
    """
    if isinstance(spec, str):
        key = spec.strip().lower()
        if key in STRATEGIES:
            return STRATEGIES[key]
        tokens = [tok.strip() for tok in spec.strip().split("+")] if key else []
    elif isinstance(spec, Iterable):
        tokens = list(spec)
        if not all(isinstance(tok, str) for tok in tokens):
            raise ValueError(f"strategy {spec!r} must hold abbreviation strings; {_valid_text()}")
        tokens = [tok.strip() for tok in tokens]
    else:
        raise ValueError(f"strategy must be a name, a '+'-joined string or a set of "
                         f"abbreviations, got {type(spec).__name__}; {_valid_text()}")
    if "" in tokens:  # 'PaFc++NaFc', a leading or trailing '+'; '' in a set
        where = "between '+' signs" if isinstance(spec, str) else "in the set"
        raise ValueError(f"unknown strategy {spec!r}: an empty name {where}; {_valid_text()}")
    named = sorted({tok for tok in tokens if tok.lower() in STRATEGIES})
    if named:  # a name inside a '+' set or a set of abbreviations is not unknown, just misplaced
        parts = "; ".join(f"{tok!r} is "
                          + "+".join(v for v in VARIATIONS if v in STRATEGIES[tok.lower()])
                          for tok in named)
        raise ValueError(f"strategy {spec!r}: the strategy name(s) "
                         f"{', '.join(map(repr, named))} cannot go in a '+' set or a set of "
                         f"variations; write the variations instead ({parts}); {_valid_text()}")
    unknown = sorted({tok for tok in tokens if tok.lower() not in _LOOKUP})
    if unknown:
        raise ValueError(f"unknown strategy {spec!r}: {', '.join(map(repr, unknown))} "
                         f"{'is' if len(unknown) == 1 else 'are'} not a strategy name or "
                         f"variation; {_valid_text()}")
    result = frozenset(_LOOKUP[tok.lower()] for tok in tokens)
    if "PaFc" not in result:
        _warn_without_pafc(result, stacklevel=3)
    return result


def training_strategy(spec: StrategySpec) -> frozenset[str]:
    """:func:`parse_strategy` for a run that trains: the empty set (``''``, ``' '``, ``[]``)
    is refused, since no window has a candidate task under it and the run would fail at its
    first sample, after the prefill.

    Raises:
        ValueError: as :func:`parse_strategy`, or the strategy is empty.
    """
    if not isinstance(spec, str) and isinstance(spec, Iterable):
        spec = list(spec)  # read once
    if (not spec.strip()) if isinstance(spec, str) else spec == []:  # refused, not warned
        raise ValueError(f"strategy {spec!r} is empty: it replays no window, so a run has "
                         f"nothing to train on; {_valid_text()}")
    return parse_strategy(spec)


_WARNED: set[frozenset[str]] = set()  # sets without PaFc already warned about


def _warn_without_pafc(strategy: frozenset[str], stacklevel: int) -> None:
    _WARNED.add(strategy)
    what = "is empty and replays nothing" if not strategy else "does not replay PaFc"
    spec_text = "+".join(v for v in VARIATIONS if v in strategy) or "''"
    warnings.warn(f"custom strategy {spec_text} {what}: every strategy of the paper "
                  "includes PaFc (the assigned task, completed later)", UserWarning,
                  stacklevel=stacklevel)


def strategy_name(strategy: frozenset[str]) -> str:
    """The Table 1 name of a strategy set, else its canonical ``+``-joined spec (Table order)."""
    for name, variations in STRATEGIES.items():
        if variations == strategy:
            return name
    return "+".join(v for v in VARIATIONS if v in strategy)


@lru_cache(maxsize=128)
def _allowed(strategy: frozenset[str]) -> np.ndarray:
    table = np.zeros(PAST_COMPLETED + 1, bool)
    for i, v in enumerate(VARIATIONS):
        table[i] = v in strategy
    table.flags.writeable = False
    return table


def allowed_table(strategy: StrategySpec) -> np.ndarray:
    """(7,) bool: ``table[code]`` says whether a :func:`variation_codes` code is replayed.

    The last entry (``PAST_COMPLETED``) is always False.
    A frozenset is taken as already parsed; one without ``PaFc`` that
    :func:`parse_strategy` has not warned about is warned about here, once per process.
    """
    if not isinstance(strategy, frozenset):
        strategy = parse_strategy(strategy)
    elif not strategy <= frozenset(VARIATIONS):
        strategy = parse_strategy(strategy)  # raises, naming the unknown ones
    elif "PaFc" not in strategy and strategy not in _WARNED:
        _warn_without_pafc(strategy, stacklevel=3)
    return _allowed(strategy)


def event_indices(assigned: np.ndarray, completed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First assignment and completion index per task of one episode.

    Args:
        assigned: (N,) int, the task assigned at each index.
        completed: (N, K) bool, ``task_completed`` (each task completes at most once).

    Returns:
        ``(a, c)``, each (K,) int64; :data:`NEVER_INDEX` for a task never assigned / completed.
        When a task is (wrongly) completed more than once, the first completion counts.
    """
    assigned = np.asarray(assigned)
    completed = np.asarray(completed)
    if completed.ndim != 2 or not (completed.dtype == np.bool_
                                   or np.isin(completed, (0, 1)).all()):
        raise ValueError(f"completed must be an (N, K) bool array, got shape {completed.shape} "
                         f"and dtype {completed.dtype}")
    completed = completed.astype(bool, copy=False)
    n, k = completed.shape
    if assigned.shape != (n,):
        raise ValueError(f"assigned must have shape ({n},) to match completed {completed.shape}, "
                         f"got {assigned.shape}")
    if n and (not np.issubdtype(assigned.dtype, np.integer) or assigned.min() < 0
              or assigned.max() >= k):
        raise ValueError(f"assigned must hold task indices in [0, {k}), got dtype "
                         f"{assigned.dtype} and values {assigned.min()} to {assigned.max()}")
    a = np.full(k, NEVER_INDEX, np.int64)
    # The first index per task: np.unique's return_index is the first occurrence by definition
    # (a reversed scatter relied on the last write winning, which NumPy does not guarantee
    # for repeated indices).
    tasks, first = np.unique(assigned.astype(np.int64), return_index=True)
    a[tasks] = first
    any_c = completed.any(0)
    c = np.where(any_c, completed.argmax(0), NEVER_INDEX).astype(np.int64)
    return a, c


def _timing_codes(index: np.ndarray, t) -> np.ndarray:
    """Timing (as int8 codes) of event indices against t (broadcasting)."""
    return np.where(index <= t, np.int8(Timing.PAST),
                    np.where(index == NEVER_INDEX, np.int8(Timing.NEVER), np.int8(Timing.FUTURE)))


def variation_codes(a: np.ndarray, c: np.ndarray, t) -> np.ndarray:
    """Variation code of every task at t: an index into :data:`VARIATIONS`, or
    :data:`PAST_COMPLETED`.

    Args:
        a, c: (..., K) int64 event indices from :func:`event_indices`.
        t: scalar or array broadcastable against ``a`` (e.g. (B, 1) for B windows).

    Returns:
        (..., K) int8.
    """
    return _CODE_FLAT[_timing_codes(a, t) * 3 + _timing_codes(c, t)]


def _check_t(t, n: int) -> int:
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 0 <= t < n:
        raise ValueError(f"time index t must be an integer in [0, {n}), got {t!r}")
    return int(t)


def timings(assigned: np.ndarray, completed: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Assignment and completion timing of every task at index t (design section 5).

    Args:
        assigned: (N,) int, the episode's ``assigned``.
        completed: (N, K) bool, the episode's ``task_completed``.
        t: time index in [0, N).

    Returns:
        ``(assignment, completion)``: two (K,) object arrays of :class:`Timing` members (an
        ``IntEnum``, so ``arr == Timing.PAST`` and ``arr.astype(int)`` work as expected).
    """
    a, c = event_indices(assigned, completed)  # checks both
    t = _check_t(t, len(assigned))
    members = np.array(list(Timing), dtype=object)
    return members[_timing_codes(a, t)], members[_timing_codes(c, t)]


def candidates(strategy: StrategySpec, assigned: np.ndarray, completed: np.ndarray,
               t: int) -> np.ndarray:
    """Sorted task indices whose variation at t is in the strategy.

    Args:
        strategy: a name (``"cpa"``), a spec (``"PaFc+NaFc"``) or a frozenset of abbreviations.
        assigned: (N,) int; completed: (N, K) bool; t: time index in [0, N).

    Returns:
        (C,) int64, possibly empty.
    """
    table = allowed_table(strategy)
    a, c = event_indices(assigned, completed)  # checks both
    t = _check_t(t, len(assigned))
    return np.flatnonzero(table[variation_codes(a, c, t)]).astype(np.int64)
