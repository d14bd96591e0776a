"""The sample-to-insert rate limiter holds updates at 1 / train_every of env steps."""

import numpy as np
import pytest

from mtd.runtime.limiter import RateLimiter


def test_prefill_is_not_limited_and_learner_waits_for_it():
    lim = RateLimiter(train_every=5, prefill=100, budget=1000)
    assert lim.sample_allowance() == 0  # not ready
    lim.ready = True
    assert lim.sample_allowance() == 0  # no steps past prefill yet
    assert lim.grant_inserts(100) == 100
    assert lim.sample_allowance() == 0
    assert lim.grant_inserts(10) == 10
    assert lim.sample_allowance() == 2  # (110 - 100) // 5
    assert lim.grant_updates(5) == 2 and lim.updates == 2
    assert lim.grant_updates(1) == 0


def test_inserts_wait_when_learner_falls_behind():
    lim = RateLimiter(train_every=5, prefill=0, budget=10_000, tolerance=0.05, min_buffer=4)
    lim.ready = True
    granted = lim.grant_inserts(10_000)
    # the learner has 0 updates: at most buffer (4) updates of lead -> (4 + 1) * 5 - 1 steps
    assert granted == 24 and lim.target_updates() == 4
    assert lim.insert_allowance() == 0
    lim.grant_updates(1)
    assert lim.insert_allowance() == 5


def test_budget_caps_inserts_and_final_updates():
    lim = RateLimiter(train_every=4, prefill=10, budget=50)
    assert lim.grant_inserts(1000) == 50
    assert lim.insert_allowance() == 0
    assert lim.final_updates == 10
    lim.ready = True
    assert not lim.done
    assert lim.grant_updates(100) == 10
    assert lim.done and lim.achieved_ratio() == pytest.approx(0.25)


def test_simulated_run_stays_within_tolerance():
    """Random speeds of actors and learner: the ratio never drifts past the tolerance."""
    rng = np.random.default_rng(0)
    lim = RateLimiter(train_every=5, prefill=500, budget=60_000, tolerance=0.05)
    lim.ready = True
    worst = 0.0
    while not lim.done:
        if rng.random() < 0.5:
            lim.grant_inserts(int(rng.integers(1, 64)))
        else:
            lim.grant_updates(int(rng.integers(1, 4)))
        target = lim.target_updates()
        assert lim.updates <= target  # the learner never runs ahead
        if target >= 200:
            worst = max(worst, (target - lim.updates) / target)
    assert worst <= 0.05
    assert lim.updates == (60_000 - 500) // 5
    assert lim.achieved_ratio() == pytest.approx(1 / 5, rel=0.01)


def test_bad_arguments():
    with pytest.raises(ValueError, match="train_every"):
        RateLimiter(train_every=0, prefill=0, budget=10)
    with pytest.raises(ValueError, match="budget"):
        RateLimiter(train_every=1, prefill=0, budget=0)
    with pytest.raises(ValueError, match="tolerance"):
        RateLimiter(train_every=1, prefill=0, budget=10, tolerance=0)


def test_the_insert_buffer_grows_with_the_tolerance():
    """LM2: the buffer is max(min_buffer, tolerance * U*) (limiter docstring): a configured
    tolerance is not ignored in favour of min_buffer."""
    lim = RateLimiter(train_every=1, prefill=0, budget=100_000, tolerance=0.1, min_buffer=4,
                      inserts=2000, updates=2000, ready=True)
    assert lim.buffer() == 200
    assert lim.insert_allowance() == 200
    lim2 = RateLimiter(train_every=1, prefill=0, budget=100_000, tolerance=0.01, min_buffer=4,
                       inserts=2000, updates=2000, ready=True)
    assert lim2.insert_allowance() == 20


def test_no_update_is_granted_before_the_replay_is_ready():
    """LM5: "the learner waits when data is missing" (design 8): past the prefill, but with
    no episode in replay yet (not ready), no update may be granted."""
    lim = RateLimiter(train_every=1, prefill=0, budget=100)
    assert lim.grant_inserts(10) == 10
    assert lim.target_updates() == 10
    assert lim.sample_allowance() == 0 and lim.grant_updates(5) == 0 and lim.updates == 0
    lim.ready = True
    assert lim.sample_allowance() == 10


def test_final_updates_follow_the_steps_granted_past_the_budget():
    """LM6: final_updates is the target at max(budget, inserts): the coordinator rounds a
    grant up to whole actor units, so inserts may pass the budget (limiter docstring)."""
    lim = RateLimiter(train_every=4, prefill=10, budget=50, ready=True)
    lim.inserts = 54  # as Coordinator.acquire_steps adds a rounded-up grant
    assert lim.final_updates == 11
    assert lim.grant_updates(100) == 11
    assert lim.done


def test_a_grant_that_crosses_the_prefill_stops_at_the_buffer():
    """Ready during the prefill (the first episodes reported), the allowance was the whole
    budget: one grant of 901 steps put the learner 180 updates behind where the buffer allows 9.
    Now it is the rest of the prefill and the buffer, as after the prefill."""
    lim = RateLimiter(train_every=5, prefill=100, budget=1000, inserts=99, ready=True)
    assert lim.insert_allowance() == 1 + (lim.buffer() + 1) * 5 - 1 == 25
    assert lim.grant_inserts(10_000) == 25
    assert lim.target_updates() - lim.updates == lim.buffer()  # behind by the buffer, no more
    assert lim.insert_allowance() == 0
    lim.ready = False  # not ready: inserts are not limited (Reverb's min_size_to_sample)
    assert lim.insert_allowance() == 1000 - 124

