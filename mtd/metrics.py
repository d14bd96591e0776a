"""Success rates and Crafter scores (design section 9, paper section 4.2).

* Success rate of task j: percent of episodes in which j was completed at least once.
* Crafter score: ``exp(mean_j ln(1 + s_j)) - 1`` with s_j in percent, over all K tasks.
* Overall score: the Crafter score of the success rates over all episodes.
* Assigned score: per task, among the episodes in which j was assigned at some point (some
  action was taken under assignment j), the percent in which j was completed while assigned
  (the completing action was taken under assignment j); then the Crafter score of those rates.
  A task never assigned in any episode has rate 0. An assignment seen only in an episode's
  last entry (made by the step that ended it, e.g. a completion on the step of death) had no
  action taken under it and does not count.

Everything in the project that reports a score goes through these functions.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np

__all__ = ["crafter_score", "episode_summary", "scores"]


def crafter_score(rates_percent: Sequence[float]) -> float:
    """Crafter's geometric mean of success rates (percent) with a 1 % offset."""
    rates = np.asarray(rates_percent, dtype=np.float64)
    if rates.ndim != 1 or rates.size == 0:
        raise ValueError(f"rates_percent must be a non-empty 1-D sequence, got shape {rates.shape}")
    if np.any(rates < 0) or np.any(rates > 100) or not np.all(np.isfinite(rates)):
        raise ValueError("rates_percent must lie in [0, 100] (percent, not fractions)")
    return float(np.exp(np.mean(np.log1p(rates))) - 1.0)


def episode_summary(record: Mapping[str, np.ndarray]) -> dict[str, np.ndarray | int | float]:
    """Per-task outcome of one episode record.

    Returns K-length bool arrays ``completed`` (at least once), ``assigned`` (assigned at some
    entry that has an action, i.e. all but the last) and ``completed_while_assigned``
    (completed on a transition whose action was taken under that assignment, i.e.
    ``task_completed[s, j]`` with ``assigned[s - 1] == j``), plus
    ``length`` (env steps) and ``reward`` (sum of the assigned-task rewards, the scalar reward
    the env returned).
    """
    completed_steps = np.asarray(record["task_completed"], bool)
    assigned = np.asarray(record["assigned"]).astype(np.int64)
    n, k = completed_steps.shape
    acted_under = assigned[:-1]  # the assignment under which the action into s+1 was taken
    was_assigned = np.zeros(k, bool)
    was_assigned[acted_under] = True  # not the last entry's: no action was taken under it
    into = completed_steps[1:]
    while_assigned = np.zeros(k, bool)
    if n > 1:
        hit = into[np.arange(n - 1), acted_under]
        while_assigned[acted_under[hit]] = True
        reward = float(np.asarray(record["task_reward"])[1:][np.arange(n - 1), acted_under].sum())
    else:
        reward = 0.0
    return {
        "completed": completed_steps.any(0),
        "assigned": was_assigned,
        "completed_while_assigned": while_assigned,
        "length": n - 1,
        "reward": reward,
    }


def scores(summaries: Iterable[Mapping[str, np.ndarray]]) -> dict:
    """Overall and Assigned success rates (percent, K-length) and Crafter scores.

    ``summaries`` are :func:`episode_summary` dicts (at least one). Also returns ``episodes``
    and ``assigned_counts`` (the Assigned denominators).
    """
    summaries = list(summaries)
    if not summaries:
        raise ValueError("scores() needs at least one episode summary")
    completed = np.stack([np.asarray(s["completed"], bool) for s in summaries])
    assigned = np.stack([np.asarray(s["assigned"], bool) for s in summaries])
    cwa = np.stack([np.asarray(s["completed_while_assigned"], bool) for s in summaries])
    overall = 100.0 * completed.mean(0)
    counts = assigned.sum(0)
    hits = (cwa & assigned).sum(0)
    assigned_rates = np.where(counts > 0, 100.0 * hits / np.maximum(counts, 1), 0.0)
    return {
        "episodes": len(summaries),
        "overall_rates": overall,
        "assigned_rates": assigned_rates,
        "assigned_counts": counts,
        "overall_score": crafter_score(overall),
        "assigned_score": crafter_score(assigned_rates),
    }
