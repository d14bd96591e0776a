"""The replay shard: storage, eviction, sampling distribution, persistence (design sections 4-6)."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from mtd.records import REQUIRED, RecordError, encode
from mtd.replay import (STEP_KEYS, VARIATIONS, NoCandidateError, ReplayShard, candidates,
                        relabel)
from mtd.replay import sampler
from mtd.replay.taxonomy import allowed_table, event_indices
from mtd.replay import storage

try:
    from replay_helpers import chi2_critical, make_record, random_episode
except ImportError:  # tests imported as a package
    from tests.replay_helpers import chi2_critical, make_record, random_episode

DTYPES = {"image": np.uint8, "action": np.int64, "task": np.float32, "reward": np.float32,
          "cont": np.float32, "mask": np.float32, "valid": np.float32, "is_first": np.bool_,
          "label": np.int64, "start": np.int64, "episode": np.int64,
          "policy_version": np.int64}


def episodes(count, seed=0, k=5, max_steps=60, **kw):
    rng = np.random.default_rng(seed)
    return [random_episode(rng, k=k, max_steps=max_steps, **kw) for _ in range(count)]


def fixed_episode(assigned, completions, k, terminal=False, image_shape=(2, 2, 3)):
    """A record with the given ``assigned`` per entry and ``completions`` [(index, task)]."""
    n = len(assigned)
    completed = np.zeros((n, k), bool)
    for s, j in completions:
        completed[s, j] = True
    rows = {
        "image": [np.full(image_shape, s % 256, np.uint8) for s in range(n)],
        "action": [0] * n, "assigned": list(assigned),
        "task_reward": completed.astype(np.float32), "task_completed": completed,
        "is_first": [s == 0 for s in range(n)], "is_last": [False] * n,
        "is_terminal": [terminal and s == n - 1 for s in range(n)],
    }
    return make_record(rows)


def figure1_episode():
    return fixed_episode([0, 0, 0, 0, 2, 2, 3, 3, 3], [(2, 1), (4, 0), (6, 2)], k=5)


def assert_chi2(observed, expected):
    observed, expected = np.asarray(observed, float), np.asarray(expected, float)
    assert abs(observed.sum() - expected.sum()) < 1e-6 * expected.sum()
    stat = float(((observed - expected) ** 2 / expected).sum())
    assert stat < chi2_critical(len(observed) - 1), (stat, observed, expected)


# -- insert and eviction ----------------------------------------------------------------------

def test_add_ids_counts_and_copies():
    shard = ReplayShard(10_000)
    recs = episodes(5, policy_version=None)
    ids = [shard.add(rec) for rec in recs]
    assert ids == [0, 1, 2, 3, 4]
    assert shard.num_episodes == 5 and shard.episode_ids() == ids
    assert shard.num_steps == sum(len(r["is_first"]) - 1 for r in recs)  # env steps
    assert shard.num_tasks == 5 and shard.image_shape == (4, 4, 3)
    assert shard.nbytes == sum(a.nbytes for r in recs for a in r.values())
    stored = shard.episode(2)
    for key in recs[2]:
        np.testing.assert_array_equal(stored[key], recs[2][key])
        assert not stored[key].flags.writeable
    recs[2]["image"][:] = 0  # the caller's arrays are not the stored ones
    assert shard.episode(2)["image"].any()


def test_eviction_oldest_first_and_newest_kept():
    recs = episodes(40, seed=1)
    shard = ReplayShard(300)
    for i, rec in enumerate(recs):
        assert shard.add(rec) == i
        assert shard.num_steps <= 300 or shard.num_episodes == 1
        # What is kept is the longest suffix of inserts that fits.
        lengths = [len(r["is_first"]) - 1 for r in recs[: i + 1]]  # env steps
        keep = 1
        while keep < len(lengths) and sum(lengths[-keep - 1:]) <= 300:
            keep += 1
        assert shard.episode_ids() == list(range(i + 1 - keep, i + 1))
    assert shard.stats()["evicted"] == 40 - shard.num_episodes
    big = episodes(1, seed=2, max_steps=400, p_death=0.0, p_complete=0.0)[0]
    assert len(big["is_first"]) == 401
    eid = shard.add(big)
    assert shard.episode_ids() == [eid] and shard.num_steps == 400
    with pytest.raises(KeyError, match="episode 0 is not in this shard"):
        shard.episode(0)


def test_many_inserts_and_evictions_keep_tables_consistent():
    shard = ReplayShard(2_000, seed=4)
    rng = np.random.default_rng(5)
    for i in range(600):
        shard.add(random_episode(rng, k=3, max_steps=int(rng.integers(1, 50)), policy_version=i))
        if i % 50 == 0:
            shard.sample(4, 8, "all")
    assert shard.num_steps == sum(len(shard.episode(e)["is_first"]) - 1
                                  for e in shard.episode_ids())
    batch = shard.sample(64, 8, "cpa")
    for row in range(64):
        rec = shard.episode(int(batch["episode"][row]))
        version = int(batch["policy_version"][row])
        assert version == int(rec["policy_version"]) == batch["episode"][row]
        ref = relabel(rec, int(batch["start"][row]), 8, int(batch["label"][row]))
        for key in STEP_KEYS:
            np.testing.assert_array_equal(batch[key][row], ref[key])


def test_add_encoded_keeps_the_sent_bytes_and_equals_add(tmp_path):
    recs = episodes(4, seed=21)
    recs[1]["policy_version"] = np.asarray(7, np.int64)
    plain = ReplayShard_with(recs, seed=3)
    shard = ReplayShard(100_000, directory=tmp_path, seed=3)
    sent = [encode(rec) for rec in recs]
    assert [shard.add_encoded(data) for data in sent[:3]] == [0, 1, 2]
    assert shard.add_encoded(bytearray(sent[3])) == 3  # copied to immutable bytes first
    for i, data in enumerate(sent):  # the file is the bytes the actor sent
        assert (tmp_path / f"{i:012d}.mtde").read_bytes() == data
        got = shard.episode(i)
        assert set(got) == set(recs[i])
        for key in recs[i]:
            np.testing.assert_array_equal(got[key], recs[i][key])
            assert key not in REQUIRED or not got[key].flags.writeable
    assert shard.num_steps == plain.num_steps and shard.nbytes == plain.nbytes
    x, y = plain.sample(16, 10, "ac"), shard.sample(16, 10, "ac")
    for key in x:
        np.testing.assert_array_equal(x[key], y[key])
    reloaded = ReplayShard(100_000, directory=tmp_path, seed=3)
    assert reloaded.episode_ids() == [0, 1, 2, 3]


def test_add_encoded_refuses_bad_bytes_and_changes_nothing(tmp_path):
    shard = ReplayShard(10_000, directory=tmp_path)
    data = encode(episodes(1)[0])
    shard.add_encoded(data)
    before = (shard.episode_ids(), shard.num_steps, shard.stats(), sorted(os.listdir(tmp_path)))
    flipped = bytearray(data)
    flipped[-5] ^= 0xFF
    with pytest.raises(RecordError, match="checksum"):
        shard.add_encoded(bytes(flipped))
    with pytest.raises(RecordError, match="truncated"):
        shard.add_encoded(data[:6])
    bad = episodes(1, seed=3)[0]
    bad["assigned"] = bad["assigned"] + 100
    with pytest.raises(RecordError, match="assigned"):
        shard.add_encoded(encode(bad))
    with pytest.raises(TypeError, match="use add\\(\\) for a dict"):
        shard.add_encoded(episodes(1)[0])
    assert (shard.episode_ids(), shard.num_steps, shard.stats(),
            sorted(os.listdir(tmp_path))) == before


def test_an_episode_key_makes_a_retried_add_idempotent(tmp_path):
    """A record whose episode_key a stored episode has is not stored again (also after a
    reload from disk, as when Ray retries an add on a restarted shard); without a key, or
    once the keyed episode is evicted, a record is stored anew."""
    recs = episodes(3, seed=31, max_steps=40)
    for i, rec in enumerate(recs):
        rec["episode_key"] = np.asarray(1000 + i, np.int64)
    shard = ReplayShard(100_000, directory=tmp_path)
    assert [shard.add_encoded(encode(r)) for r in recs] == [0, 1, 2]
    assert shard.add_encoded(encode(recs[1])) == 1 and shard.add(recs[2]) == 2
    assert shard.num_episodes == 3 and shard.stats()["inserted"] == 3
    assert len(os.listdir(tmp_path)) == 3
    assert int(shard.episode(1)["episode_key"]) == 1001
    reopened = ReplayShard(100_000, directory=tmp_path)
    assert reopened.add_encoded(encode(recs[0])) == 0 and reopened.num_episodes == 3
    plain = {k: v for k, v in recs[0].items() if k != "episode_key"}
    assert reopened.add(plain) == 3 and reopened.add(plain) == 4  # no key: stored each time
    small = ReplayShard(recs[1]["is_first"].size + 1)  # holds one episode at a time
    assert small.add(recs[0]) == 0 and small.add(recs[1]) == 1  # evicts episode 0
    assert small.add(recs[0]) == 2  # its key left with it
    bad = dict(recs[0], episode_key=np.asarray([1, 2], np.int64))
    with pytest.raises(RecordError, match="'episode_key' must be a int64 scalar"):
        shard.add(bad)


def test_invalid_record_changes_nothing():
    shard = ReplayShard(10_000)
    shard.add(episodes(1)[0])
    before = (shard.episode_ids(), shard.num_steps, shard.stats())
    bad = episodes(1, seed=3)[0]
    bad["task_completed"] = bad["task_completed"].astype(np.uint8)
    with pytest.raises(RecordError, match="'task_completed' must have dtype bool"):
        shard.add(bad)
    with pytest.raises(RecordError, match="record must be a dict"):
        shard.add([1, 2])
    assert (shard.episode_ids(), shard.num_steps, shard.stats()) == before
    assert shard.add(episodes(1, seed=4)[0]) == 1


def test_one_k_and_one_image_shape_per_shard():
    shard = ReplayShard(10_000)
    shard.add(episodes(1, k=5)[0])
    with pytest.raises(RecordError, match="record has K=3 tasks but this shard holds episodes "
                                          "with K=5"):
        shard.add(episodes(1, k=3)[0])
    with pytest.raises(RecordError, match=r"images of shape \(8, 8, 3\) but this shard holds "
                                          r"images of shape \(4, 4, 3\)"):
        shard.add(episodes(1, image_shape=(8, 8, 3))[0])
    assert shard.num_episodes == 1


@pytest.mark.parametrize("capacity", [0, -5, 2.5, True, "10"])
def test_bad_capacity(capacity):
    with pytest.raises(ValueError, match="capacity_steps must be a positive integer"):
        ReplayShard(capacity)


# -- sampling ---------------------------------------------------------------------------------

def test_sample_keys_dtypes_and_rows_equal_relabel():
    shard = ReplayShard(100_000, seed=2)
    for i, rec in enumerate(episodes(30, seed=6, max_steps=80)):
        if i % 2:
            rec["policy_version"] = np.asarray(100 + i, np.int64)
        shard.add(rec)
    for strategy in ("nr", "fc", "cpa", "aa", "ac", "all", "PaFc+NaNc"):
        batch = shard.sample(32, 12, strategy)
        assert set(batch) == set(DTYPES)
        for key, dtype in DTYPES.items():
            assert batch[key].dtype == dtype, key
            assert batch[key].shape[0] == 32
        assert batch["image"].shape == (32, 12, 4, 4, 3) and batch["task"].shape == (32, 12, 5)
        for row in range(32):
            eid, s, j = (int(batch[key][row]) for key in ("episode", "start", "label"))
            rec = shard.episode(eid)
            n = len(rec["is_first"])
            assert 0 <= s <= max(n - 12, 0)
            assert j in candidates(strategy, rec["assigned"], rec["task_completed"], s)
            want_version = int(rec["policy_version"]) if "policy_version" in rec else -1
            assert batch["policy_version"][row] == want_version
            ref = relabel(rec, s, 12, j)
            for key in STEP_KEYS:
                np.testing.assert_array_equal(batch[key][row], ref[key])


def window_counts(seed, **kw):
    """Counts of the 25 (episode, start) pairs of episodes of 5, 12 and 30 entries (1, 3 and
    21 starts for L = 10) over 200 batches of 64 "all" windows."""
    shard = ReplayShard(1_000, seed=seed)
    for n in (5, 12, 30):
        shard.add(fixed_episode([0] * n, [], k=2))
    counts = np.zeros(25)
    offsets = {0: 0, 1: 1, 2: 4}
    for _ in range(200):
        batch = shard.sample(64, 10, "all", **kw)
        for e, s in zip(batch["episode"], batch["start"]):
            counts[offsets[int(e)] + int(s)] += 1
    return shard, counts


def test_windows_uniform_over_episode_start_pairs():
    # Lengths 5, 12, 30 with L = 10: 1, 3 and 21 valid starts; 25 pairs in all.
    shard, counts = window_counts(7)
    assert_chi2(counts, np.full(25, counts.sum() / 25))
    assert shard.stats()["redraws"] == 0


def prioritized_expectation(lens, length):
    """DreamerV2's window probabilities, written out: episode 1/E, then u uniform in [0, N]
    and s = min(u, max(N - L, 0))."""
    probs = []
    for n in lens:
        last = max(n - length, 0)
        p = np.zeros(last + 1)
        for u in range(n + 1):
            p[min(u, last)] += 1 / (n + 1) / len(lens)
        probs.append(p)
    return np.concatenate(probs)


@pytest.mark.parametrize("exact", [False, True])
def test_prioritize_ends_weights_episodes_equally_and_their_last_window(exact, monkeypatch):
    # Lengths 5, 12, 30 with L = 10: 1, 3 and 21 starts, as above, now each episode 1/3 and
    # its last start 1, 11/13 and 11/31 of it. exact: every window from the weighted
    # enumeration (no rejection rounds), which must give the same distribution.
    if exact:
        monkeypatch.setattr(sampler, "MAX_ROUNDS", 0)
    shard, counts = window_counts(17, prioritize_ends=True)
    expected = prioritized_expectation([5, 12, 30], 10)
    assert_chi2(counts, expected * counts.sum())
    assert shard.stats()["fallbacks"] == (200 if exact else 0)
    # against the uniform weighting the 30-entry episode's last window is 1/25 of all
    assert abs(counts[24] / counts.sum() - 11 / 93) < 0.02


def test_prioritize_ends_with_rejections_keeps_the_weights_of_accepted_windows():
    # fc: task 1 completes at entry 9 of a 12-entry episode, so with L = 4 starts 0..8 have a
    # candidate and the last start (8) is one of them; the other episode (no completion) has
    # none. Accepted windows follow the prioritized weights restricted to starts 0..8.
    shard = ReplayShard(1_000, seed=18)
    shard.add(fixed_episode([0] * 12, [(9, 1)], k=2))
    shard.add(fixed_episode([0] * 20, [], k=2))
    starts = np.concatenate([shard.sample(64, 4, "fc", prioritize_ends=True)["start"]
                             for _ in range(60)])
    assert set(starts.tolist()) <= set(range(9))
    weights = np.r_[np.ones(8), 5.0]  # u in [0, 12]: starts 0..7 once, 8 five times
    assert_chi2(np.bincount(starts, minlength=9), weights / weights.sum() * len(starts))
    assert shard.stats()["redraws"] > 0


def test_start_weights_sum_to_one_per_episode():
    rng = np.random.default_rng(3)
    lens = rng.integers(1, 80, size=40)
    for length in (1, 7, 50, 100):
        counts, _ = sampler.start_counts(lens, length)
        eps = np.repeat(np.arange(len(lens)), counts)
        starts = np.concatenate([np.arange(c) for c in counts])
        w = sampler.start_weights(lens, counts, eps, starts)
        np.testing.assert_allclose(np.bincount(eps, w), 1.0, rtol=1e-12)
        np.testing.assert_allclose(w, prioritized_expectation(lens, length) * len(lens))


@pytest.mark.parametrize("strategy", ["all", "fc", "aa"])
def test_labels_uniform_over_candidates(strategy):
    rec = figure1_episode()
    shard = ReplayShard(1_000, seed=8)
    shard.add(rec)
    cands = [candidates(strategy, rec["assigned"], rec["task_completed"], t) for t in range(9)]
    accepted = [t for t in range(9) if len(cands[t])]
    observed = np.zeros((9, 5))
    draws = 300
    for _ in range(draws):
        batch = shard.sample(32, 1, strategy)
        np.add.at(observed, (batch["start"], batch["label"]), 1)
    total = draws * 32
    expected = np.zeros((9, 5))
    for t in accepted:
        expected[t, cands[t]] = total / len(accepted) / len(cands[t])
    assert not observed[expected == 0].any()  # only candidates, only accepted starts
    assert_chi2(observed[expected > 0], expected[expected > 0])
    stats = shard.stats()
    assert stats["samples"] == total
    assert sum(stats["per_variation"].values()) == total == sum(stats["per_task"])
    assert stats["per_task"] == observed.sum(0).astype(int).tolist()
    # Rejected windows: starts without candidates (for fc, t = 6, 7, 8 of 9).
    rejected_share = stats["redraws"] / (stats["redraws"] + total)
    assert abs(rejected_share - (9 - len(accepted)) / 9) < 0.03


def test_per_variation_counts_follow_the_strategy():
    shard = ReplayShard(100_000, seed=9)
    for rec in episodes(20, seed=10):
        shard.add(rec)
    shard.sample(256, 10, "nr")
    per = shard.stats()["per_variation"]
    assert set(k for k, v in per.items() if v) <= {"PaNc", "PaFc"} and sum(per.values()) == 256
    shard.reset_stats()
    assert shard.stats()["samples"] == 0 and shard.stats()["num_episodes"] == 20
    shard.sample(256, 10, "fc")
    per = shard.stats()["per_variation"]
    assert set(k for k, v in per.items() if v) <= {"NaFc", "FaFc", "PaFc"}
    assert shard.stats()["per_task"] and len(shard.stats()["per_task"]) == 5


def test_rare_candidates_fall_back_to_exact_enumeration():
    # fc has candidates only at starts 0, 1, 2 (task 1 completes at 3) among 200 starts.
    rec = fixed_episode([0] * 200, [(3, 1)], k=2)
    shard = ReplayShard(1_000, seed=11)
    shard.add(rec)
    starts = np.concatenate([shard.sample(64, 1, "fc")["start"] for _ in range(20)])
    assert shard.stats()["fallbacks"] > 0
    assert set(starts.tolist()) <= {0, 1, 2}
    assert_chi2(np.bincount(starts, minlength=3), np.full(3, len(starts) / 3))


def test_rare_candidates_after_inserts_enumerate_only_the_new_episodes(monkeypatch):
    """With an insert between two batches, as in training, every fallback enumerated the
    whole shard again (30 ms a batch at 100k steps for a custom FaNc, 0.5 ms for nr): the
    enumeration is kept per episode now, evicted episodes leave it, and a strategy whose
    candidates are rare goes to it at once. The windows stay those with candidates."""
    from mtd.replay import shard as shard_module

    enumerated = []
    real = shard_module.pairs_with_candidates
    monkeypatch.setattr(shard_module, "pairs_with_candidates",
                        lambda table, length, lens, *rest: enumerated.append(len(lens))
                        or real(table, length, lens, *rest))
    shard = ReplayShard(4_000, seed=3)
    for _ in range(6):  # fc: starts 0 and 1 of 400 have a candidate (task 1 completes at 2)
        shard.add(fixed_episode([0] * 400, [(2, 1)], k=2))
    shard.sample(16, 1, "fc")
    assert enumerated == [1] * 6 and shard.stats()["fallbacks"] == 1
    starts = []
    for i in range(12):  # 12 more episodes: the capacity of 4,000 steps evicts the oldest
        shard.add(fixed_episode([0] * 400, [(2, 1)], k=2))
        enumerated.clear()
        starts += shard.sample(16, 1, "fc")["start"].tolist()
        assert enumerated == [1]  # the new episode alone
    assert shard.stats()["fallbacks"] == 13
    assert len(shard._candidate_starts[1]) == shard.num_episodes == 10
    assert set(starts) <= {0, 1}
    assert_chi2(np.bincount(starts, minlength=2), np.full(2, len(starts) / 2))
    enumerated.clear()
    shard.sample(16, 1, "nr")  # common candidates: rejection draws, no enumeration
    assert enumerated == []


def test_no_candidate_anywhere_is_a_clear_error():
    shard = ReplayShard(1_000)
    shard.add(fixed_episode([0, 0, 1, 1, 1], [(2, 0)], k=2))  # every task assigned
    with pytest.warns(UserWarning):
        with pytest.raises(ValueError, match=r"strategy 'NaNc' \(NaNc\) has no candidate task at "
                                             r"any window start \(L=3\) of the 1 episodes"):
            shard.sample(4, 3, "NaNc")
    with pytest.warns(UserWarning), \
            pytest.raises(ValueError, match=r"strategy 'NaNc' \(NaNc\) has no candidate"):
        shard.sample(4, 3, frozenset({"nanc"}))  # a set in lower case is named canonically too
    no_completion = ReplayShard_with([fixed_episode([0] * 6, [], k=2)])
    with pytest.raises(NoCandidateError, match="strategy 'fc'"):  # a ValueError
        no_completion.sample(2, 2, "fc")
    from mtd.replay import taxonomy

    taxonomy._WARNED.discard(frozenset())  # warned once per process: maybe by another test
    with pytest.warns(UserWarning, match="is empty"), \
            pytest.raises(ValueError, match="the empty strategy has no candidates"):
        shard.sample(2, 2, frozenset())


def ReplayShard_with(records, **kw):
    shard = ReplayShard(100_000, **kw)
    for rec in records:
        shard.add(rec)
    return shard


def test_sample_argument_errors():
    empty = ReplayShard(100)
    with pytest.raises(ValueError, match="prioritize_ends must be True or False, got 'yes'"):
        empty.sample(2, 2, "nr", prioritize_ends="yes")
    with pytest.raises(ValueError, match="cannot sample from an empty replay shard"):
        empty.sample(2, 2, "nr")
    shard = ReplayShard_with(episodes(2))
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="batch_size must be a positive integer"):
            shard.sample(bad, 2, "nr")
        with pytest.raises(ValueError, match="length must be a positive integer"):
            shard.sample(2, bad, "nr")
    with pytest.raises(ValueError, match="unknown strategy 'nope'.*valid names: nr"):
        shard.sample(2, 2, "nope")
    for bad in (1, np.random.RandomState(0)):
        with pytest.raises(ValueError, match="rng must be a numpy.random.Generator"):
            shard.sample(2, 2, "nr", rng=bad)


def test_same_seed_same_samples_and_external_rng():
    recs = episodes(15, seed=12)
    a, b, c = (ReplayShard_with(recs, seed=s) for s in (3, 3, 4))
    for strategy in ("nr", "fc", "all"):
        x, y, z = (sh.sample(8, 6, strategy) for sh in (a, b, c))
        for key in x:
            np.testing.assert_array_equal(x[key], y[key])
        assert not all(np.array_equal(x[key], z[key]) for key in ("start", "episode", "label"))
    own = a.sample(8, 6, "cpa")
    rng_x = a.sample(8, 6, "cpa", rng=np.random.default_rng(1))
    rng_y = b.sample(8, 6, "cpa", rng=np.random.default_rng(1))
    for key in rng_x:
        np.testing.assert_array_equal(rng_x[key], rng_y[key])
    np.testing.assert_array_equal(own["start"], b.sample(8, 6, "cpa")["start"])


# -- persistence ------------------------------------------------------------------------------

def test_persistence_round_trip(tmp_path):
    recs = episodes(12, seed=13)
    for i, rec in enumerate(recs[:6]):
        rec["policy_version"] = np.asarray(i * 10, np.int64)
    first = ReplayShard_with(recs, directory=tmp_path, seed=5)
    names = sorted(os.listdir(tmp_path))
    assert names == [f"{i:012d}.mtde" for i in range(12)]
    second = ReplayShard(100_000, directory=tmp_path, seed=5)
    assert second.episode_ids() == list(range(12))
    assert second.num_steps == first.num_steps and second.nbytes == first.nbytes
    for i, rec in enumerate(recs):
        got = second.episode(i)
        assert set(got) == set(rec)
        for key in rec:
            assert got[key].dtype == rec[key].dtype and got[key].shape == rec[key].shape
            np.testing.assert_array_equal(got[key], rec[key])
    x, y = first.sample(16, 10, "ac"), second.sample(16, 10, "ac")
    for key in x:
        np.testing.assert_array_equal(x[key], y[key])
    assert second.add(recs[0]) == 12 and os.path.exists(tmp_path / "000000000012.mtde")
    third = ReplayShard(100_000, directory=tmp_path)
    assert third.episode_ids() == list(range(13))


def test_eviction_deletes_files_and_capacity_applies_on_reload(tmp_path):
    recs = episodes(30, seed=14)
    shard = ReplayShard(400, directory=tmp_path)
    for rec in recs:
        shard.add(rec)
    kept = shard.episode_ids()
    assert kept[0] > 0
    assert sorted(os.listdir(tmp_path)) == [f"{i:012d}.mtde" for i in kept]
    small = ReplayShard(150, directory=tmp_path)
    assert small.num_steps <= 150 and small.episode_ids() == kept[-small.num_episodes:]
    assert sorted(os.listdir(tmp_path)) == [f"{i:012d}.mtde" for i in small.episode_ids()]
    assert small.add(recs[0]) == kept[-1] + 1


def test_an_evicted_file_that_cannot_be_deleted_warns_and_the_shard_reopens(tmp_path,
                                                                           monkeypatch):
    """unlink failing (permissions, I/O) after the episode left memory: the insert that
    evicted it succeeds with a warning, and a reopened shard comes back (it raised before)."""
    recs = episodes(12, seed=21)
    shard = ReplayShard(200, directory=tmp_path)
    real_unlink = os.unlink

    def refuse(path, *a, **kw):
        if str(path).endswith(".mtde"):
            raise PermissionError(1, "Operation not permitted", str(path))
        return real_unlink(path, *a, **kw)

    monkeypatch.setattr(storage.os, "unlink", refuse)
    with pytest.warns(RuntimeWarning, match="could not delete evicted episode file .*stays"):
        for rec in recs:
            shard.add(rec)
    kept = shard.episode_ids()
    assert kept[0] > 0 and shard.num_steps <= 200  # evicted in memory, capacity holds
    assert len(os.listdir(tmp_path)) == len(recs)  # every file is still there
    with pytest.warns(RuntimeWarning, match="could not delete"):
        reopened = ReplayShard(200, directory=tmp_path)
    assert reopened.episode_ids() == kept and reopened.num_steps == shard.num_steps
    monkeypatch.setattr(storage.os, "unlink", real_unlink)
    again = ReplayShard(200, directory=tmp_path)  # now the leftovers go
    assert again.episode_ids() == kept
    assert sorted(os.listdir(tmp_path)) == [f"{i:012d}.mtde" for i in kept]


def _write_three(tmp_path, **kw):
    recs = episodes(3, seed=15, **kw)
    ReplayShard_with(recs, directory=tmp_path)
    return recs


def _reload_expecting_skip(tmp_path, bad_name, match):
    with pytest.warns(RuntimeWarning, match=match) as caught:
        shard = ReplayShard(100_000, directory=tmp_path)
    assert any(bad_name in str(w.message) for w in caught)
    assert shard.stats()["skipped_files"] == 1
    return shard


def test_corrupt_file_is_skipped_with_a_warning(tmp_path):
    recs = _write_three(tmp_path)
    path = tmp_path / "000000000001.mtde"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    shard = _reload_expecting_skip(tmp_path, "000000000001.mtde", "checksum mismatch")
    assert shard.episode_ids() == [0, 2]
    np.testing.assert_array_equal(shard.episode(2)["image"], recs[2]["image"])
    assert path.exists()  # unreadable data is left for inspection, not deleted
    assert shard.add(recs[0]) == 3  # ids continue after the largest file, unreadable included


@pytest.mark.parametrize("keep", [0, 3, 100, -1])
def test_truncated_file_is_skipped_with_a_warning(tmp_path, keep):
    _write_three(tmp_path)
    path = tmp_path / "000000000002.mtde"
    data = path.read_bytes()
    path.write_bytes(data[: keep if keep >= 0 else len(data) - 1])
    shard = _reload_expecting_skip(tmp_path, "000000000002.mtde", "skipping unreadable episode "
                                                                  "file")
    assert shard.episode_ids() == [0, 1]


def test_a_shard_with_num_actions_refuses_and_skips_other_actions(tmp_path):
    # an action of 99 was stored and persisted; the learner then refused every batch with it
    good = episodes(2, seed=18)
    shard = ReplayShard(100_000, directory=tmp_path, num_actions=17)
    shard.add(good[0])
    bad = {key: value.copy() for key, value in good[1].items()}
    bad["action"][3] = 17
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(RecordError, match=r"record has action 17 at index 3 \(field 'action'\); "
                                          r"this shard holds actions in \[0, 17\)"):
        shard.add(bad)
    with pytest.raises(RecordError, match="has action 17"):
        shard.add_encoded(encode(bad))
    assert shard.episode_ids() == [0] and sorted(os.listdir(tmp_path)) == before
    bad["action"][3] = -1
    with pytest.raises(RecordError, match=r"'action' has action -1 at index 3"):
        ReplayShard(100).add(bad)  # negative actions without num_actions too
    bad["action"][3] = 40
    (tmp_path / "000000000001.mtde").write_bytes(encode(bad))
    with pytest.warns(RuntimeWarning, match="has action 40 at index 3"):
        reopened = ReplayShard(100_000, directory=tmp_path, num_actions=17)
    assert reopened.episode_ids() == [0] and reopened.stats()["skipped_files"] == 1
    assert ReplayShard(100_000, directory=tmp_path).episode_ids() == [0, 1]  # no bound given
    for wrong in (0, -2, 1.5, True, "17"):
        with pytest.raises(ValueError, match="num_actions must be a positive integer or None"):
            ReplayShard(100, num_actions=wrong)


def test_a_file_with_a_bytes_field_name_is_skipped(tmp_path):
    # a valid checksum around a record with a bytes key: its TypeError stopped every reopen
    import zlib

    import msgpack

    from mtd.records import _HEADER, _MAGIC, _VERSION, _default

    _write_three(tmp_path)
    record = dict(episodes(1, seed=19)[0])
    record[b"x"] = np.zeros(1)
    body = msgpack.packb(record, default=_default, use_bin_type=True)
    (tmp_path / "000000000003.mtde").write_bytes(
        _HEADER.pack(_MAGIC, _VERSION, zlib.crc32(body)) + body)
    # refused by decode (since the twenty-fourth session; validate's "non-string field name"
    # before), the file skipped as before
    refused = r"corrupt record bytes: record: map key b'x' is a bytes"
    shard = _reload_expecting_skip(tmp_path, "000000000003.mtde", refused)
    assert shard.episode_ids() == [0, 1, 2]
    with pytest.raises(RecordError, match=refused):
        shard.add_encoded((tmp_path / "000000000003.mtde").read_bytes())


def test_invalid_record_and_other_k_files_are_skipped(tmp_path):
    _write_three(tmp_path)
    bad = episodes(1, seed=16)[0]
    bad["assigned"] = np.full_like(bad["assigned"], 9)
    (tmp_path / "000000000003.mtde").write_bytes(encode(bad))
    shard = _reload_expecting_skip(tmp_path, "000000000003.mtde", "'assigned' has task 9 out")
    assert shard.episode_ids() == [0, 1, 2]
    os.unlink(tmp_path / "000000000003.mtde")
    (tmp_path / "000000000004.mtde").write_bytes(encode(episodes(1, seed=17, k=3)[0]))
    shard = _reload_expecting_skip(tmp_path, "000000000004.mtde", "K=3 tasks but this shard")
    assert shard.episode_ids() == [0, 1, 2]


def test_stray_temp_files_removed_and_foreign_files_ignored(tmp_path):
    _write_three(tmp_path)
    (tmp_path / ".tmp-000000000003-abc.part").write_bytes(b"half an episode")
    (tmp_path / "notes.txt").write_text("keep me")
    (tmp_path / "42.mtde").write_bytes(b"not twelve digits")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shard = ReplayShard(100_000, directory=tmp_path)
    assert shard.episode_ids() == [0, 1, 2]
    assert sorted(os.listdir(tmp_path)) == ["000000000000.mtde", "000000000001.mtde",
                                            "000000000002.mtde", "42.mtde", "notes.txt"]


def test_failed_write_leaves_no_file_and_changes_nothing(tmp_path, monkeypatch):
    shard = ReplayShard_with(episodes(2, seed=18), directory=tmp_path)

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(storage.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        shard.add(episodes(1, seed=19)[0])
    monkeypatch.undo()
    assert shard.episode_ids() == [0, 1]
    assert sorted(os.listdir(tmp_path)) == ["000000000000.mtde", "000000000001.mtde"]
    assert shard.add(episodes(1, seed=19)[0]) == 2


def test_reloaded_arrays_are_read_only_and_aligned(tmp_path):
    _write_three(tmp_path)
    shard = ReplayShard(100_000, directory=tmp_path)
    for key, arr in shard.episode(1).items():
        assert not arr.flags.writeable and arr.flags.aligned, key


def test_sampler_pairs_and_draw():
    rec = figure1_episode()
    table = allowed_table("fc")
    lens = np.array([9, 9])
    a, c = (np.stack([x, x]) for x in event_indices(rec["assigned"], rec["task_completed"]))
    eps, starts = sampler.pairs_with_candidates(table, 1, lens, a, c)
    assert eps.tolist() == [0] * 6 + [1] * 6 and starts.tolist() == [0, 1, 2, 3, 4, 5] * 2
    eps, starts = sampler.pairs_with_candidates(table, 4, lens, a, c)  # starts 0..5 of 0..5
    assert starts.tolist() == [0, 1, 2, 3, 4, 5] * 2
    counts, cum = sampler.start_counts(lens, 4)
    assert counts.tolist() == [6, 6] and cum.tolist() == [6, 12]
    # exact() is reached only when the rounds cannot fill the batch.
    calls = []

    def exact():
        calls.append(1)
        return sampler.pairs_with_candidates(table, 1, lens, a, c)

    got = sampler.draw(np.random.default_rng(0), table, 8, *sampler.start_counts(lens, 1), a, c,
                       exact)
    assert not calls and not got.fallback and set(got.start.tolist()) <= set(range(6))
    with pytest.warns(UserWarning, match="does not replay PaFc"):
        never = allowed_table("PaNc")  # T4 from index 6 on: PaNc only at 6, 7, 8
    got = sampler.draw(np.random.default_rng(0), never, 8, *sampler.start_counts(lens, 1), a, c,
                       lambda: sampler.pairs_with_candidates(never, 1, lens, a, c))
    assert set(got.start.tolist()) <= {6, 7, 8} and (got.label == 3).all()
    assert (got.code == VARIATIONS.index("PaNc")).all()


def test_module_exports():
    import mtd.replay as replay

    for name in ("ReplayShard", "relabel", "parse_strategy", "STRATEGIES", "VARIATIONS"):
        assert hasattr(replay, name)
    assert sampler.MAX_ROUNDS >= 16 and sampler.OVERDRAW >= 1


def test_a_shard_filled_exactly_to_its_capacity_evicts_nothing():
    """SH1: eviction happens *beyond* capacity_steps (shard docstring, design 8 "up to its
    capacity"), not when the shard is exactly full."""
    shard = ReplayShard(30)
    for _ in range(3):
        shard.add(fixed_episode([0] * 11, [], 3))  # 11 entries, 10 env steps each
    assert shard.num_steps == 30 and shard.episode_ids() == [0, 1, 2]
    assert shard.stats()["evicted"] == 0
    shard.add(fixed_episode([0], [], 3))  # a reset entry alone is no step: nothing goes
    assert shard.episode_ids() == [0, 1, 2, 3] and shard.num_steps == 30
    shard.add(fixed_episode([0, 0], [], 3))  # one step more: the oldest goes
    assert shard.episode_ids() == [1, 2, 3, 4] and shard.num_steps == 21
    assert shard.stats()["evicted"] == 1


def test_nbytes_counts_only_the_stored_episodes_after_evictions():
    """SH14: ``nbytes`` / stats()["nbytes"] are the bytes of the stored record arrays."""
    shard = ReplayShard(25)
    for i in range(6):
        shard.add(fixed_episode([0] * (5 + i), [], 3))
    assert shard.stats()["evicted"] > 0
    want = sum(shard.episode(e)[key].nbytes for e in shard.episode_ids() for key in REQUIRED)
    assert shard.nbytes == want and shard.stats()["nbytes"] == want


def test_deleting_an_episode_file_that_is_already_gone_is_silent(tmp_path):
    """ST4: storage.delete_episode docstring: "a file already gone is fine" (no warning)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        storage.delete_episode(tmp_path / "000000000003.mtde")


def test_a_directory_with_an_episode_files_name_is_ignored(tmp_path):
    """ST5: only *files* named like episodes are episodes; a directory of that name is left
    alone: no warning, no skipped file; ids continue after its number (they used to start at
    0, and once they reached 7 every insert failed on renaming over the directory)."""
    (tmp_path / storage.episode_path(tmp_path, 7).name).mkdir()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shard = ReplayShard(100, directory=tmp_path)
    assert shard.stats()["skipped_files"] == 0 and shard.num_episodes == 0
    assert shard.add(fixed_episode([0] * 4, [], 3)) == 8


def test_a_shard_told_its_k_keeps_its_episodes_beside_a_stray_file(tmp_path):
    """Without the run's K and image shape the first readable file set them: one stray file of
    another env with the lowest id made a reopened shard skip every good episode and refuse
    every new one."""
    good = episodes(3, seed=41, k=5, max_steps=30)
    for i, rec in enumerate(good, start=1):
        (tmp_path / f"{i:012d}.mtde").write_bytes(encode(rec))
    (tmp_path / "000000000000.mtde").write_bytes(encode(episodes(1, seed=42, k=4)[0]))
    shape = good[0]["image"].shape[1:]
    with pytest.warns(RuntimeWarning, match="000000000000.mtde.*K=4 tasks but this shard "
                                            "holds episodes with K=5"):
        shard = ReplayShard(100_000, directory=tmp_path, num_tasks=5, image_shape=shape)
    assert shard.episode_ids() == [1, 2, 3] and shard.num_tasks == 5
    assert shard.add(episodes(1, seed=43, k=5)[0]) == 4
    assert (tmp_path / "000000000000.mtde").exists()  # skipped, not deleted
    with pytest.raises(RecordError, match="K=4 tasks but this shard holds episodes with K=5"):
        ReplayShard(1000, num_tasks=5, image_shape=shape).add(episodes(1, seed=44, k=4)[0])
    with pytest.raises(RecordError, match="images of shape"):
        ReplayShard(1000, num_tasks=5, image_shape=(8, 8, 3)).add(good[0])
    for bad in ({"num_tasks": 5}, {"num_tasks": 0, "image_shape": shape},
                {"num_tasks": 5, "image_shape": (8, 8)}):
        with pytest.raises(ValueError):
            ReplayShard(1000, **bad)


def test_an_entry_with_an_episode_name_that_is_no_file_is_not_written_over(tmp_path):
    """A directory named 000000000001.mtde was not counted: the next id was its name, the
    rename failed, and every later insert failed on the same id."""
    shard = ReplayShard(100_000, directory=tmp_path)
    shard.add(episodes(1, seed=45)[0])
    (tmp_path / "000000000001.mtde").mkdir()
    reopened = ReplayShard(100_000, directory=tmp_path)
    assert reopened.add(episodes(1, seed=46)[0]) == 2
    assert reopened.episode_ids() == [0, 2] and (tmp_path / "000000000001.mtde").is_dir()


def test_only_the_writers_own_temp_names_are_removed(tmp_path):
    """Any .tmp-*.part file was deleted, a user's .tmp-notes.part among them."""
    _write_three(tmp_path)
    (tmp_path / ".tmp-notes.part").write_text("keep me")
    (tmp_path / ".tmp-000000000003-k2x_9qzr.part").write_bytes(b"half an episode")
    (tmp_path / ".tmp-000000000004-abcdefgh.part").mkdir()  # not a file: left alone
    ReplayShard(100_000, directory=tmp_path)
    left = sorted(os.listdir(tmp_path))
    assert ".tmp-notes.part" in left and ".tmp-000000000004-abcdefgh.part" in left
    assert ".tmp-000000000003-k2x_9qzr.part" not in left


def test_evicting_an_episode_keeps_a_newer_ones_key(tmp_path):
    """Two stored episodes with one key (a delete that failed once): evicting the older one
    dropped the key the newer one still has, and a retried send was stored twice."""
    recs = episodes(3, seed=47, max_steps=20)
    for rec in recs[:2]:
        rec["episode_key"] = np.asarray(7, np.int64)
    for i, rec in enumerate(recs):
        (tmp_path / f"{i:012d}.mtde").write_bytes(encode(rec))
    T = [int(r["is_first"].size) - 1 for r in recs]
    new = episodes(1, seed=48, max_steps=20)[0]
    t_new = int(new["is_first"].size) - 1
    shard = ReplayShard(max(sum(T), sum(T) + t_new - T[0]), directory=tmp_path)
    assert shard.episode_ids() == [0, 1, 2]
    shard.add(new)  # evicts episode 0 alone
    assert shard.episode_ids() == [1, 2, 3]
    assert shard.add(recs[1]) == 1  # the retried send is the stored one
