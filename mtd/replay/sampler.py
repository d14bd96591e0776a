"""Choosing replay windows and their labels (design section 6, steps 1-2).

The inputs are per-episode tables of a shard: ``lens`` (E,) entries per episode and the
taxonomy's event indices ``a``, ``c`` (E, K) (:func:`mtd.replay.taxonomy.event_indices`).

* Windows: for length L, episode e has ``counts[e] = max(N_e - L, 0) + 1`` starts; a window is
  uniform over all ``(e, s)`` pairs (inverse CDF over ``cum = cumsum(counts)``), or, with
  ``prioritize_ends`` (DreamerV2's replay, ``replay.prioritize_ends``), an episode uniform over
  the shard's episodes and then ``s = min(u, counts[e] - 1)`` for ``u`` uniform in
  ``[0, N_e]``: the last start gets ``N_e + 2 - counts[e]`` (``L + 1`` when ``N_e >= L``) of
  ``N_e + 1`` shares (:func:`start_weights`).
* Labels: uniform over the strategy's candidates at t = s; a window without candidates is
  rejected. Accepted i.i.d. draws follow the window weighting restricted to the pairs that
  have candidates.
* Rounds: each round draws 2x (first round) or :data:`OVERDRAW` x the missing windows and keeps
  the first accepted ones in draw order (still i.i.d. rejection sampling). After
  :data:`MAX_ROUNDS` rounds the rest come from the enumerated pairs with candidates
  (:func:`pairs_with_candidates`), drawn with the pairs' weights: the same distribution.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from mtd.replay.taxonomy import variation_codes

__all__ = ["MAX_ROUNDS", "OVERDRAW", "Draw", "start_counts", "start_weights", "draw_labels",
           "pairs_with_candidates", "draw"]

MAX_ROUNDS = 32
"""Rounds of rejection redraws before the exact enumeration of pairs with candidates."""
OVERDRAW = 4
"""Windows drawn per missing window in every redraw round after the first (2 in the first)."""


class Draw(NamedTuple):
    """B chosen windows: (B,) int64 ``episode`` (position in the tables), ``start``,
    ``label`` and ``code`` (the label's variation code at the start); ``redraws``, the
    windows a one-at-a-time sampler would have rejected; ``fallback``, whether the exact
    enumeration was used."""

    episode: np.ndarray
    start: np.ndarray
    label: np.ndarray
    code: np.ndarray
    redraws: int
    fallback: bool


def start_counts(lens: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    """(E,) valid starts per episode for windows of ``length`` and their cumulative sum."""
    counts = np.maximum(lens - length, 0) + 1
    return counts, np.cumsum(counts)


def start_weights(lens: np.ndarray, counts: np.ndarray, episode: np.ndarray,
                  start: np.ndarray) -> np.ndarray:
    """Probabilities of the windows ``(episode, start)`` under ``prioritize_ends`` up to the
    factor 1 / E: ``1 / (N_e + 1)`` for every start but the last, ``(N_e + 2 - counts[e]) /
    (N_e + 1)`` for the last (``(L + 1) / (N_e + 1)`` when ``N_e >= L``; 1 for an episode
    shorter than L, whose only start is 0)."""
    n = lens[episode].astype(np.float64)
    last = start == counts[episode] - 1
    return np.where(last, n + 2 - counts[episode], 1.0) / (n + 1)


def draw_labels(rng: np.random.Generator, table: np.ndarray, a: np.ndarray, c: np.ndarray,
                s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A uniform candidate label per window, or -1 when it has none.

    Args:
        table: (7,) bool from :func:`mtd.replay.taxonomy.allowed_table`.
        a, c: (P, K) event indices of the windows' episodes; s: (P,) starts.

    Returns:
        ``(label, code)``, each (P,) int64; ``code`` is the label's variation code (-1 if none).
    """
    codes = variation_codes(a, c, s[:, None])
    ok = table[codes]
    count = ok.sum(1)
    label = np.full(len(s), -1, np.int64)
    has = count > 0
    if has.any():
        rank = rng.integers(count[has])
        label[has] = (np.cumsum(ok[has], 1) > rank[:, None]).argmax(1)
    code = np.where(has, codes[np.arange(len(s)), np.maximum(label, 0)], -1)
    return label, code


def pairs_with_candidates(table: np.ndarray, length: int, lens: np.ndarray, a: np.ndarray,
                          c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every valid ``(episode position, start)`` pair with at least one candidate, as two
    (M,) int64 arrays (M may be 0). Costs O(total starts x K)."""
    eps, starts = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for i in range(len(lens)):
        s = np.arange(max(int(lens[i]) - length, 0) + 1)
        ok = table[variation_codes(a[i], c[i], s[:, None])].any(1)
        eps.append(np.full(int(ok.sum()), i, np.int64))
        starts.append(s[ok])
    return np.concatenate(eps), np.concatenate(starts)


def draw(rng: np.random.Generator, table: np.ndarray, batch: int, counts: np.ndarray,
         cum: np.ndarray, a: np.ndarray, c: np.ndarray,
         exact: Callable[[], tuple[np.ndarray, np.ndarray]],
         lens: np.ndarray | None = None, max_rounds: int | None = None) -> Draw:
    """Chooses ``batch`` windows and labels (see the module docstring).

    Args:
        counts, cum: from :func:`start_counts`; a, c: (E, K) event indices.
        exact: returns :func:`pairs_with_candidates` for this shard, strategy and L (the
            caller caches it, and raises when there are none); called only after
            :data:`MAX_ROUNDS` rounds.
        lens: (E,) episode lengths for ``prioritize_ends`` windows; None: uniform over pairs.
        max_rounds: rejection rounds before the enumeration (default :data:`MAX_ROUNDS`; 0
            where the caller knows candidates are rare: the same distribution either way).
    """
    epi = np.empty(batch, np.int64)
    start = np.empty(batch, np.int64)
    label = np.empty(batch, np.int64)
    code = np.empty(batch, np.int64)
    pending = np.arange(batch)
    redraws = 0
    for round_ in range(MAX_ROUNDS if max_rounds is None else max_rounds):
        m = pending.size * (2 if round_ == 0 else OVERDRAW)
        if lens is None:
            u = rng.integers(cum[-1], size=m)
            e = np.searchsorted(cum, u, side="right")
            s = u - (cum[e] - counts[e])
        else:
            e = rng.integers(len(lens), size=m)
            s = np.minimum(rng.integers(lens[e] + 1), counts[e] - 1)
        got_label, got_code = draw_labels(rng, table, a[e], c[e], s)
        idx = np.flatnonzero(got_label >= 0)[: pending.size]
        # Rejections a one-at-a-time sampler would have seen before its last acceptance.
        redraws += int((idx[-1] + 1 if idx.size == pending.size else m) - idx.size)
        rows, pending = pending[: idx.size], pending[idx.size:]
        epi[rows], start[rows] = e[idx], s[idx]
        label[rows], code[rows] = got_label[idx], got_code[idx]
        if not pending.size:
            return Draw(epi, start, label, code, redraws, False)
    eps, starts = exact()
    if lens is None:
        pick = rng.integers(eps.size, size=pending.size)
    else:
        cw = np.cumsum(start_weights(lens, counts, eps, starts))
        pick = np.minimum(np.searchsorted(cw, rng.random(pending.size) * cw[-1], side="right"),
                          eps.size - 1)
    e, s = eps[pick], starts[pick]
    got_label, got_code = draw_labels(rng, table, a[e], c[e], s)
    epi[pending], start[pending], label[pending], code[pending] = e, s, got_label, got_code
    return Draw(epi, start, label, code, redraws, True)
