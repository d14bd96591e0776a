"""The coordinator's weights long poll, driven directly on an event loop (no Ray)."""

import asyncio

import pytest

from mtd.runtime.coordinator import Coordinator


def coordinator():
    return Coordinator(train_every=5, prefill=10, budget=100, tolerance=0.05)


def test_latest_waits_for_newer_weights_and_answers_each_poller_once():
    async def scenario():
        c = coordinator()
        assert await c.latest(0, timeout=0) is None  # nothing published: answers at once
        pollers = [asyncio.create_task(c.latest(0)) for _ in range(3)]
        await asyncio.sleep(0.05)
        assert not any(p.done() for p in pollers)  # a long poll: no answer yet
        await c.publish(10, ["w10"])
        answers = await asyncio.wait_for(asyncio.gather(*pollers), timeout=5)
        assert answers == [[10, ["w10"], 0]] * 3  # version, [ref], learner epoch
        # an actor that already holds version 10 waits for the next one
        waiting = asyncio.create_task(c.latest(10))
        await asyncio.sleep(0.05)
        assert not waiting.done()
        await c.publish(5, ["stale"])  # an older version is ignored and wakes nobody for good
        await asyncio.sleep(0.05)
        assert not waiting.done()
        await c.publish(20, ["w20"])
        assert await asyncio.wait_for(waiting, timeout=5) == [20, ["w20"], 0]
        assert await c.latest(0, timeout=0) == [20, ["w20"], 0]
        assert c.status()["weights_long_polls"] == 4  # the calls without a timeout
        return True

    assert asyncio.run(scenario())


def test_latest_returns_none_on_stop_and_after_its_timeout():
    async def scenario():
        c = coordinator()
        timed = await asyncio.wait_for(c.latest(0, timeout=0.1), timeout=5)
        assert timed is None
        waiting = asyncio.create_task(c.latest(0))
        await asyncio.sleep(0.05)
        await c.stop()
        assert await asyncio.wait_for(waiting, timeout=5) is None
        return True

    assert asyncio.run(scenario())


def test_a_restored_learner_replaces_the_dead_learners_weights():
    async def scenario():
        c = coordinator()
        first = await c.restore(0)
        await c.publish(60, ["from the killed learner"])
        assert await c.latest(0, timeout=0) == [60, ["from the killed learner"], first]
        second = await c.restore(40)  # the restart resumes from an older checkpoint
        assert await c.latest(0, timeout=0) is None  # the dead learner's weights are gone
        fresh = asyncio.create_task(c.latest(0))  # a new env actor, holding nothing
        # an env actor acting with the dead learner's version 60: the restored weights are
        # newer than its own although their version is lower (it used to wait for 61)
        holder = asyncio.create_task(c.latest(60, have_epoch=first))
        same_epoch = asyncio.create_task(c.latest(40, have_epoch=second))
        await c.publish(40, ["restored"])  # accepted although below the last version, 60
        restored = [40, ["restored"], second]
        assert await asyncio.wait_for(fresh, timeout=5) == restored
        assert await asyncio.wait_for(holder, timeout=5) == restored
        await asyncio.sleep(0.05)
        assert not same_epoch.done()  # holds these weights already: waits for newer ones
        await c.publish(45, ["next"])
        assert await asyncio.wait_for(same_epoch, timeout=5) == [45, ["next"], second]
        assert await c.latest(60, timeout=0, have_epoch=second) is None
        assert c.status()["updates"] == 40
        # the dead learner's last publish, arriving late, carries its own epoch: dropped (it
        # was stamped with the new epoch and shadowed the restored weights up to version 60)
        await c.publish(60, ["late, from the killed learner"], first)
        assert await c.latest(45, timeout=0, have_epoch=second) is None
        await c.publish(50, ["restored, later"], second)
        assert await c.latest(45, timeout=0, have_epoch=second) == [50, ["restored, later"],
                                                                      second]
        return True

    assert asyncio.run(scenario())


def test_env_actors_are_told_to_wait_for_weights_once_updates_exist():
    """expects_weights: False in a fresh run's prefill, True for a run resumed at (or grown
    past) a learned update count, False again when the learner restores from no checkpoint
    (updates 0) or the run stops."""
    async def scenario():
        fresh = coordinator()
        resumed = Coordinator(5, 10, 1000, 0.05, inserts=500, updates=98)
        seen = [fresh.expects_weights(), resumed.expects_weights()]
        await resumed.restore(0)  # no checkpoint after all: nothing learned to wait for
        seen.append(resumed.expects_weights())
        await resumed.restore(98)
        await resumed.stop()
        seen.append(resumed.expects_weights())
        return seen

    assert asyncio.run(scenario()) == [False, True, False, False]


def test_a_dead_learners_waiting_call_grants_nothing_after_a_restore():
    """A learner killed while its acquire_updates waits leaves the call running in the
    coordinator; once the restarted learner has restored, that call must not count an update
    no learner takes (the reviewer saw the limiter at 81 against a learner at 80)."""
    async def scenario():
        c = Coordinator(train_every=5, prefill=10, budget=1000, tolerance=0.05)
        old = await c.restore(0)
        await c.set_ready()
        waiting = asyncio.create_task(c.acquire_updates(1, old))  # no env steps yet: waits
        await asyncio.sleep(0.05)
        new = await c.restore(0)  # the learner died and its restart restored
        c.limiter.inserts = 10 + 5 * 3  # env steps for 3 updates arrive
        await c._notify()
        stale = await asyncio.wait_for(waiting, timeout=5)
        fresh = await c.acquire_updates(1, new)
        return old != new, stale, fresh, c.limiter.updates

    assert asyncio.run(scenario()) == (True, 0, 1, 1)


def test_updates_handed_back_leave_the_count_at_what_was_trained():
    """A learner that a stop reaches after its grant hands the update back: summary.json
    read one update above the checkpoint. A dead learner's epoch hands back nothing."""
    async def scenario():
        c = Coordinator(train_every=5, prefill=10, budget=1000, tolerance=0.05)
        old = await c.restore(0)
        await c.set_ready()
        c.limiter.inserts = 10 + 5 * 3
        granted = [await c.acquire_updates(1, old) for _ in range(2)]
        new = await c.restore(2)
        await c.return_updates(1, old)  # the dead learner's: ignored
        counts = [c.limiter.updates]
        granted.append(await c.acquire_updates(1, new))
        await c.return_updates(1, new)
        counts.append(c.limiter.updates)
        await c.return_updates(5, new)  # never below zero
        counts.append(c.limiter.updates)
        return granted, counts

    assert asyncio.run(scenario()) == ([1, 1, 1], [2, 2, 0])


def test_the_first_reported_episode_makes_the_limiter_ready_without_the_learner():
    """Env steps are unlimited only until replay holds data: a learner slow to start (a GPU to
    wait for) no longer lets the env actors spend the budget at random."""
    async def scenario():
        c = Coordinator(train_every=5, prefill=10, budget=10_000, tolerance=0.05)
        granted = [await c.acquire_steps(20)]  # nothing in replay yet: not limited
        # a greedy evaluation episode never enters replay: it makes nothing ready (on a
        # resume with an empty replay it held the env actors while the learner waited)
        await c.report_episodes([{"length": 12, "mode": "eval"}])
        assert not c.limiter.ready
        await c.report_episodes([{"length": 12}])
        granted += [await asyncio.wait_for(c.acquire_steps(8), timeout=5) for _ in range(2)]
        stalled = asyncio.create_task(c.acquire_steps(8))
        await asyncio.sleep(0.05)
        return granted, c.limiter.ready, stalled.done(), c.limiter.inserts

    # the learner may be 4 updates behind (then 5 are owed): prefill 10 + 5 * 5 - 1 = 34 steps
    assert asyncio.run(scenario()) == ([20, 8, 6], True, False, 34)


def test_grants_round_up_to_whole_actor_steps_and_may_pass_the_budget():
    """C3: a grant is a whole number of the actor's env steps, rounded up: with 10 steps left
    and 4 envs an actor gets 12 (rounding down gave 8, then 0 with 2 steps left: the actor
    quit and the budget was never reached)."""
    async def scenario():
        c = Coordinator(train_every=5, prefill=0, budget=10, tolerance=0.05)
        assert await c.acquire_steps(16, 4) == 12
        assert await c.acquire_steps(16, 4) == 0
        assert c.status()["env_steps"] == 12

    asyncio.run(scenario())


def test_episode_lines_carry_the_env_step_they_were_reported_at():
    """C6: stats.jsonl's env_step is the coordinator's insert count when the line came in."""
    async def scenario():
        c = Coordinator(train_every=5, prefill=10, budget=100, tolerance=0.05)
        await c.acquire_steps(8, 4)
        await c.report_episodes([{"length": 3, "env_step": -1}])
        await c.acquire_steps(4, 4)
        await c.report_episodes([{"length": 4}, {"length": 5, "mode": "eval"}])
        return c.drain_episodes()

    assert [line["env_step"] for line in asyncio.run(scenario())] == [8, 12, 12]


@pytest.mark.parametrize("budget", [1000, 1001, 1004])
def test_episodes_ended_within_a_budget_that_is_no_multiple_of_the_grant_unit_are_scored(budget):
    """One actor of 8 envs taking chunks of 16 x 8 steps, an episode every 40 steps: with a
    budget of 1001 the final grant reached 1008, and the episodes at 960 and 1000, reported
    after it, were stamped 1008 and cut from the scores (runlog.filter_stats)."""
    from mtd import runlog

    async def scenario():
        c = Coordinator(train_every=5, prefill=0, budget=budget, tolerance=0.5)
        taken, lines = 0, []
        while (granted := await c.acquire_steps(128, 8)) > 0:
            for _ in range(granted // 8):
                taken += 8
                if taken % 40 == 0:
                    line = {"length": 40, "reward": 0.0, "ended": taken}
                    await c.report_episodes([line])
                    lines.append(line)
                    c.limiter.updates = c.limiter.target_updates()  # a learner keeping up
        return taken, lines

    taken, lines = asyncio.run(scenario())
    assert taken == -(-budget // 8) * 8  # the grants pass the budget by less than 8
    assert all(line["env_step"] <= budget for line in lines)
    within = [line for line in lines if line["ended"] <= budget]
    assert runlog.filter_stats(lines, budget) == within == lines[:25]
