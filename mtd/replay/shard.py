"""A replay shard: finished episodes in, relabeled training windows out (design sections 4-6).

>>> shard = ReplayShard(capacity_steps=1_000_000, directory="runs/x/replay/0", seed=0)
>>> eid = shard.add(record)                                  # doctest: +SKIP
>>> batch = shard.sample(16, 50, "cpa")                      # doctest: +SKIP
>>> batch["image"].shape, batch["label"].shape               # doctest: +SKIP
((16, 50, 64, 64, 3), (16,))

Storage: each episode's record arrays are stored once (copied on :meth:`ReplayShard.add`,
read-only; on :meth:`ReplayShard.add_encoded` and on reload the decoded arrays, each its own
buffer, as :func:`mtd.records.decode` makes them), next
to its per-task first-assignment and completion indices
(:func:`mtd.replay.taxonomy.event_indices`, computed once at insert).
Sampling reads only the windows it returns.

Sampling: a window start s of an episode with N entries is drawn uniformly over all valid
``(episode, s)`` pairs of the shard, ``s`` in ``[0, max(N - L, 0)]`` (full windows inside the
episode; padding only for episodes shorter than L), so longer episodes are drawn
proportionally more often; or, with ``prioritize_ends`` (DreamerV2's replay), an episode
uniformly and then ``s = min(u, max(N - L, 0))`` for ``u`` uniform in ``[0, N]``, so every
episode is drawn equally often and its last window (the one holding its end) gets ``L + 1``
of the ``N + 1`` shares. The label is drawn uniformly over the strategy's candidates at t = s;
a pair without candidates is redrawn (:mod:`mtd.replay.sampler`). After
:data:`~mtd.replay.sampler.MAX_ROUNDS` rounds of redraws the remaining windows are drawn exactly
from the enumerated pairs that have candidates (the same distribution), and if there are none
the call raises ``ValueError``.

Capacity: beyond ``capacity_steps`` env steps (T = N - 1 of each episode, design section 4;
DreamerV2 counts the same) the oldest episodes are evicted (their files deleted). The newest
episode is always kept, so a single episode longer than the capacity makes the shard exceed
it until the next insert.

The shard is not thread-safe (a Ray actor runs one method at a time).
"""

from __future__ import annotations

import operator
import warnings
from pathlib import Path
from typing import Mapping

import numpy as np

from mtd.records import REQUIRED, RecordError, decode, validate
from mtd.replay import storage
from mtd.replay.relabel import STEP_KEYS, empty_batch, fill_row, finish_batch
from mtd.replay.sampler import draw, pairs_with_candidates, start_counts
from mtd.replay.taxonomy import (PAST_COMPLETED, VARIATIONS, StrategySpec, allowed_table,
                                 event_indices, parse_strategy, strategy_name)

__all__ = ["ReplayShard", "NoCandidateError"]


class NoCandidateError(ValueError):
    """The strategy has no candidate task at any window start of the shard's episodes."""


class _Episode:
    """One stored episode: its read-only record arrays and taxonomy indices."""

    __slots__ = ("id", "arrays", "policy_version", "path", "nbytes", "key")

    def __init__(self, eid: int, arrays: dict, policy_version: int, path: Path | None,
                 key: int | None):
        self.id = eid
        self.arrays = arrays
        self.policy_version = policy_version
        self.path = path
        self.key = key
        self.nbytes = sum(arr.nbytes for arr in arrays.values())


def _owned(arr: np.ndarray) -> np.ndarray:
    """A read-only C-contiguous copy of ``arr``."""
    out = np.array(arr, order="C", copy=True)
    out.flags.writeable = False
    return out


def _kept(arr: np.ndarray) -> np.ndarray:
    """A decoded (read-only) view kept as is when aligned, else copied aligned."""
    if arr.flags.aligned and arr.flags.c_contiguous:
        return arr
    return _owned(arr)


def _check_count(name: str, value, optional: bool = False) -> None:
    """``value`` must be a positive integer (bools are not), or None when ``optional``."""
    if optional and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer{' or None' if optional else ''}, "
                         f"got {value!r}")


SPARSE = 0.05
"""Below this share of window starts with a candidate (as the last exact enumeration for a
strategy and L found), :meth:`ReplayShard.sample` draws from the enumeration at once."""


class ReplayShard:
    """Finished episodes of one K, sampled as relabeled windows.

    Args:
        capacity_steps: the most env steps kept (N - 1 per episode of N entries); oldest
            episodes are evicted beyond it.
        directory: if given, every added episode is written there (one ``.mtde`` file per
            episode, atomically) and the episodes already there are reloaded in id order; ids
            continue after the largest file id. Unreadable files are skipped with a warning.
        seed: seed of the shard's ``np.random.Generator``; the same seed and the same inserts
            give the same samples.
        num_actions: if given, an episode with an action outside ``[0, num_actions)`` is
            refused (a reloaded file skipped): the learner refuses every batch holding one.
        num_tasks, image_shape: if given, the K and image shape of the run's env: episodes
            of others are refused and reloaded files of others skipped. Without them the
            first episode stored or reloaded sets them, so one stray file of another env
            with the lowest id made a reopened shard skip every good file and refuse every
            new episode.
    """

    def __init__(self, capacity_steps: int, directory: str | Path | None = None, seed: int = 0,
                 num_actions: int | None = None, num_tasks: int | None = None,
                 image_shape=None):
        _check_count("capacity_steps", capacity_steps)
        _check_count("num_actions", num_actions, optional=True)
        _check_count("num_tasks", num_tasks, optional=True)
        if image_shape is not None:
            try:
                image_shape = tuple(operator.index(n) for n in image_shape)
            except TypeError:
                image_shape = ()
            if len(image_shape) != 3 or min(image_shape) < 1:
                raise ValueError("image_shape must be (H, W, C) of positive integers or None")
        if (num_tasks is None) != (image_shape is None):
            raise ValueError("give num_tasks and image_shape together, or neither")
        self.capacity_steps = int(capacity_steps)
        self.num_actions = None if num_actions is None else int(num_actions)
        self.directory = None if directory is None else Path(directory)
        self._rng = np.random.default_rng(seed)
        self._k: int | None = None if num_tasks is None else int(num_tasks)
        self._image_shape: tuple[int, ...] | None = image_shape
        self._eps: list[_Episode | None] = []
        self._lo = 0  # episodes before _lo are evicted (None) until the next compaction
        self._lens = np.zeros(0, np.int64)
        self._a = self._c = np.zeros((0, self._k or 0), np.int64)
        self._num_steps = 0
        self._nbytes = 0
        self._next_id = 0
        self._keys: dict[int, int] = {}  # episode_key -> id of the stored episodes that have one
        self._generation = 0  # bumped on every insert / eviction
        self._exact_cache: tuple | None = None
        # (strategy, L) -> {episode id: its window starts with a candidate}: the exact
        # fallback's enumeration, kept per episode so that an insert costs only its episode
        self._candidate_starts: tuple = (None, {})
        self._sparse = False  # the last enumeration found candidates at < SPARSE of starts
        self._starts_cache: tuple = (None, None)  # (generation, L, starts per episode, cumsum)
        self.reset_stats()
        self._lifetime = {"inserted": 0, "evicted": 0, "skipped_files": 0}
        if self.directory is not None:
            self._load()

    # -- properties -----------------------------------------------------------------------

    @property
    def num_steps(self) -> int:
        """Env steps stored (sum of T = N - 1 over episodes, one fewer than their entries)."""
        return self._num_steps

    @property
    def num_episodes(self) -> int:
        return len(self._eps) - self._lo

    @property
    def num_tasks(self) -> int | None:
        """K of the shard's episodes: the constructor's ``num_tasks``, else the first
        episode's (None until then)."""
        return self._k

    @property
    def image_shape(self) -> tuple[int, ...] | None:
        """(H, W, 3) of the shard's images: the constructor's ``image_shape``, else the first
        episode's (None until then)."""
        return self._image_shape

    @property
    def nbytes(self) -> int:
        """Bytes of the stored record arrays."""
        return self._nbytes

    def episode_ids(self) -> list[int]:
        """Ids of the stored episodes, oldest first."""
        return [ep.id for ep in self._eps[self._lo:]]

    def episode(self, episode_id: int) -> dict:
        """The stored record of an episode (read-only arrays), e.g. to audit a sample."""
        ids = self._ids()
        pos = int(np.searchsorted(ids, episode_id))
        if pos >= len(ids) or ids[pos] != episode_id:
            held = f"{ids[0]}..{ids[-1]}" if len(ids) else "none"
            raise KeyError(f"episode {episode_id} is not in this shard (evicted or never added); "
                           f"stored ids: {held}")
        ep = self._eps[self._lo + pos]
        record = dict(ep.arrays)
        if ep.policy_version >= 0:
            record["policy_version"] = np.array(ep.policy_version, np.int64)
        if ep.key is not None:
            record["episode_key"] = np.array(ep.key, np.int64)
        return record

    # -- insert ---------------------------------------------------------------------------

    def add(self, record: Mapping[str, np.ndarray]) -> int:
        """Validates and stores a finished episode; returns its id (0, 1, 2, ...).

        A record with an ``episode_key`` that a stored episode has (from this process or from
        the files reloaded at start) is not stored again: its id is returned. That makes a
        retried send idempotent, e.g. Ray re-running an ``add`` whose first run wrote the file
        but died before replying. Records without a key are always stored.

        Raises:
            RecordError: invalid record (names the field), or a K or image shape other than
                the shard's. Nothing stored changes.
            OSError: the episode file could not be written (nothing stored changes).
        """
        return self._add(record, None)

    def add_encoded(self, data: bytes) -> int:
        """:meth:`add` for a record encoded with :func:`mtd.records.encode` (what the Ray env
        actors send): decoded, validated, written to disk as the same bytes, and the decoded
        read-only arrays kept (:func:`mtd.records.decode` copies each out of ``data``). Raises as :meth:`add`; corrupt or truncated bytes
        raise :class:`RecordError`."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"add_encoded takes the bytes of mtd.records.encode(record), got "
                            f"{type(data).__name__}; use add() for a dict of arrays")
        data = bytes(data)  # the exact bytes the episode file gets
        return self._add(decode(data), data)

    def _add(self, record: Mapping[str, np.ndarray], data: bytes | None) -> int:
        validate(record)
        self._check_compatible(record, "record")
        episode_key = _key(record)
        if episode_key is not None and episode_key in self._keys:  # a retried add: stored
            return self._keys[episode_key]
        eid = self._next_id
        path = None
        if self.directory is not None:
            path = (storage.write_episode(self.directory, eid, record) if data is None
                    else storage.write_encoded(self.directory, eid, data))
        keep = _owned if data is None else _kept
        arrays = {key: keep(record[key]) for key in REQUIRED}
        self._next_id = eid + 1
        self._insert(eid, arrays, _version(record), path, episode_key)
        return eid

    def _check_compatible(self, record: Mapping[str, np.ndarray], what: str) -> None:
        """A validated record's actions against ``num_actions``, its K and images against
        the stored episodes'."""
        if self.num_actions is not None and record["action"].max() >= self.num_actions:
            i = int(np.argmax(record["action"] >= self.num_actions))
            raise RecordError(f"{what} has action {int(record['action'][i])} at index {i} (field "
                              f"'action'); this shard holds actions in [0, {self.num_actions})")
        if self._k is None:
            return
        k, image_shape = record["task_reward"].shape[1], record["image"].shape[1:]
        if k != self._k:
            raise RecordError(f"{what} has K={k} tasks but this shard holds episodes with "
                              f"K={self._k}; a shard holds one K")
        if tuple(image_shape) != self._image_shape:
            raise RecordError(f"{what} has images of shape {tuple(image_shape)} but this shard "
                              f"holds images of shape {self._image_shape}")

    def _insert(self, eid: int, arrays: dict, policy_version: int, path: Path | None,
                key: int | None = None) -> None:
        k = arrays["task_reward"].shape[1]
        if self._k is None:
            self._k, self._image_shape = k, tuple(arrays["image"].shape[1:])
            self._a = self._c = np.zeros((0, k), np.int64)
            self._per_task = np.zeros(k, np.int64)
        a, c = event_indices(arrays["assigned"], arrays["task_completed"])
        if len(self._eps) == len(self._lens):
            self._compact(grow=True)
        pos = len(self._eps)
        ep = _Episode(eid, arrays, policy_version, path, key)
        self._eps.append(ep)
        if key is not None:
            self._keys[key] = eid
        self._lens[pos] = arrays["is_first"].shape[0]
        self._a[pos], self._c[pos] = a, c
        self._num_steps += int(self._lens[pos]) - 1  # env steps: the reset entry took none
        self._nbytes += ep.nbytes
        self._generation += 1
        self._lifetime["inserted"] += 1
        while self._num_steps > self.capacity_steps and self.num_episodes > 1:
            self._evict_oldest()

    def _evict_oldest(self) -> None:
        ep = self._eps[self._lo]
        self._eps[self._lo] = None
        self._num_steps -= int(self._lens[self._lo]) - 1
        self._nbytes -= ep.nbytes
        self._lo += 1
        self._generation += 1
        self._lifetime["evicted"] += 1
        if ep.key is not None and self._keys.get(ep.key) == ep.id:  # not a newer one's
            self._keys.pop(ep.key)
        if ep.path is not None:
            storage.delete_episode(ep.path)
        if self._lo > 64 and self._lo * 2 > len(self._eps):
            self._compact(grow=False)

    def _compact(self, grow: bool) -> None:
        """Drops evicted slots; with ``grow`` doubles the table capacity (amortised O(1))."""
        live = slice(self._lo, len(self._eps))
        n = live.stop - live.start
        cap = max(16, 2 * (n + 1)) if grow else max(len(self._lens), 16)
        lens = np.zeros(cap, np.int64)
        a = np.zeros((cap, self._k), np.int64)
        c = np.zeros((cap, self._k), np.int64)
        lens[:n], a[:n], c[:n] = self._lens[live], self._a[live], self._c[live]
        self._lens, self._a, self._c = lens, a, c
        self._eps = self._eps[live]
        self._lo = 0

    def _ids(self) -> np.ndarray:
        return np.fromiter((ep.id for ep in self._eps[self._lo:]), np.int64, self.num_episodes)

    # -- persistence ----------------------------------------------------------------------

    def _load(self) -> None:
        taken: list[int] = []
        files = storage.scan(self.directory, taken)
        for eid, path in files:
            try:
                record = storage.read_episode(path)
                self._check_compatible(record, f"episode file {path}")
            except (RecordError, OSError) as exc:
                self._lifetime["skipped_files"] += 1
                warnings.warn(f"replay: skipping unreadable episode file {path}: {exc}",
                              RuntimeWarning, stacklevel=3)
                continue
            arrays = {key: _kept(record[key]) for key in REQUIRED}
            self._insert(eid, arrays, _version(record), path, _key(record))
        if files or taken:
            self._next_id = max([eid for eid, _ in files] + taken) + 1

    # -- sampling -------------------------------------------------------------------------

    def sample(self, batch_size: int, length: int, strategy: StrategySpec = "nr",
               rng: np.random.Generator | None = None, prioritize_ends: bool = False) -> dict:
        """A batch of relabeled windows (see :mod:`mtd.replay.relabel` for the targets).

        Args:
            batch_size: B >= 1.
            length: L >= 1.
            strategy: a name, a ``+``-joined spec or a frozenset of abbreviations.
            rng: a generator to draw from instead of the shard's own.
            prioritize_ends: DreamerV2's window weighting (episodes equally likely, the last
                start of each with L + 1 shares; :mod:`mtd.replay.sampler`) instead of windows
                uniform over all (episode, start) pairs.

        Returns:
            ``image`` (B, L, H, W, 3) uint8, ``action`` (B, L) int64, ``task`` (B, L, K)
            float32, ``reward``, ``cont``, ``mask``, ``valid`` (B, L) float32, ``is_first``
            (B, L) bool, and (B,) int64 ``label``, ``start``, ``episode`` (id) and
            ``policy_version`` (-1 when the episode has none).

        Raises:
            ValueError: empty shard, bad arguments, or no window start in the shard has a
                candidate under ``strategy``.
        """
        batch_size = _positive("batch_size", batch_size)
        length = _positive("length", length)
        if not isinstance(prioritize_ends, (bool, np.bool_)):
            raise ValueError(f"prioritize_ends must be True or False, got {prioritize_ends!r}")
        variations = parse_strategy(strategy)  # also a frozenset: canonical spelling
        table = allowed_table(variations)
        if not table.any():
            raise ValueError("the empty strategy has no candidates; give at least one of "
                             f"{', '.join(VARIATIONS)}")
        if self.num_episodes == 0:
            raise ValueError("cannot sample from an empty replay shard; add episodes first")
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator (np.random.default_rng) or "
                             f"None for the shard's own, got {type(rng).__name__}")
        rng = self._rng if rng is None else rng
        lo, hi = self._lo, len(self._eps)
        lens, a_all, c_all = self._lens[lo:hi], self._a[lo:hi], self._c[lo:hi]
        if self._starts_cache[:2] != (self._generation, length):
            self._starts_cache = (self._generation, length) + start_counts(lens, length)
        counts, cum = self._starts_cache[2:]

        def exact():
            key = (self._generation, variations, length)
            if self._exact_cache is None or self._exact_cache[0] != key:
                pairs = self._pairs_with_candidates(table, (variations, length), lens,
                                                    a_all, c_all)
                self._exact_cache = (key,) + pairs
                self._sparse = pairs[0].size < SPARSE * cum[-1]
            if not self._exact_cache[1].size:
                spec = "+".join(v for v in VARIATIONS if v in variations)
                raise NoCandidateError(
                    f"strategy {strategy_name(variations)!r} ({spec}) has no candidate task at "
                    f"any window start (L={length}) of the {self.num_episodes} episodes "
                    f"({self.num_steps} steps) in this shard")
            return self._exact_cache[1:]

        # candidates at under SPARSE of the starts, as the last enumeration for this
        # strategy and L found: straight to it (the rejection rounds would mostly fail)
        rare = self._candidate_starts[0] == (variations, length) and self._sparse
        got = draw(rng, table, batch_size, counts, cum, a_all, c_all, exact,
                   lens if prioritize_ends else None, max_rounds=0 if rare else None)
        self._redraws += got.redraws
        self._fallbacks += int(got.fallback)
        return self._gather(got.episode, got.start, got.label, got.code, length)

    def _pairs_with_candidates(self, table, key, lens, a, c) -> tuple[np.ndarray, np.ndarray]:
        """:func:`pairs_with_candidates` of the live episodes, each episode's starts computed
        once for ``key`` (strategy, L) and kept while it stays. Redone for the whole shard
        after every insert, as in training between two batches, a strategy with rare
        candidates (a custom ``FaNc``, say) took 30 ms a batch at 100k steps against 0.5 ms
        for ``nr`` (a review, twenty-fourth session)."""
        if self._candidate_starts[0] != key:
            self._candidate_starts = (key, {})
        per = self._candidate_starts[1]
        live = [ep.id for ep in self._eps[self._lo:]]
        for gone in per.keys() - set(live):
            del per[gone]
        eps, starts = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
        for i, eid in enumerate(live):
            if eid not in per:
                per[eid] = pairs_with_candidates(table, key[1], lens[i:i + 1], a[i:i + 1],
                                                 c[i:i + 1])[1]
            eps.append(np.full(per[eid].size, i, np.int64))
            starts.append(per[eid])
        return np.concatenate(eps), np.concatenate(starts)

    def _gather(self, epi, start, label, code, length) -> dict:
        batch = len(epi)
        out = empty_batch(batch, length, self._image_shape, self._k)
        versions = np.empty(batch, np.int64)
        ids = np.empty(batch, np.int64)
        for row in range(batch):
            ep = self._eps[self._lo + epi[row]]
            fill_row(out, row, ep.arrays, int(start[row]), int(label[row]))
            versions[row], ids[row] = ep.policy_version, ep.id
        out = finish_batch(out, label, self._k)
        result = {key: out[key] for key in STEP_KEYS}
        result.update(label=label, start=start, episode=ids, policy_version=versions)
        self._samples += batch
        self._per_variation += np.bincount(code, minlength=PAST_COMPLETED)[:PAST_COMPLETED]
        self._per_task += np.bincount(label, minlength=self._k)
        return result

    # -- stats ----------------------------------------------------------------------------

    def stats(self) -> dict:
        """What the shard holds and what it has replayed since :meth:`reset_stats`.

        Keys: ``num_episodes``, ``num_steps``, ``capacity_steps``, ``nbytes``, ``samples``
        (windows sampled), ``per_variation`` {abbreviation: windows whose label had that
        variation at the window start}, ``per_task`` (K-list of label counts), ``redraws``
        (windows rejected for lack of candidates), ``fallbacks`` (calls that needed exact
        enumeration), and lifetime ``inserted``, ``evicted``, ``skipped_files``.
        """
        return {
            "num_episodes": self.num_episodes,
            "num_steps": self.num_steps,
            "capacity_steps": self.capacity_steps,
            "nbytes": self.nbytes,
            "samples": self._samples,
            "per_variation": {v: int(n) for v, n in zip(VARIATIONS, self._per_variation)},
            "per_task": [int(n) for n in self._per_task] if self._k else [],
            "redraws": self._redraws,
            "fallbacks": self._fallbacks,
            **self._lifetime,
        }

    def reset_stats(self) -> None:
        """Zeroes the sample counters of :meth:`stats` (not what the shard holds)."""
        self._samples = self._redraws = self._fallbacks = 0
        self._per_variation = np.zeros(PAST_COMPLETED, np.int64)
        self._per_task = np.zeros(self._k or 0, np.int64)

    def __repr__(self) -> str:
        return (f"ReplayShard({self.num_episodes} episodes, {self.num_steps}/"
                f"{self.capacity_steps} steps, K={self._k}, directory={self.directory})")


def _key(record: Mapping) -> int | None:
    value = record.get("episode_key")
    return None if value is None else int(value)


def _version(record: Mapping) -> int:
    value = record.get("policy_version")
    return -1 if value is None else int(value)


def _positive(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)
