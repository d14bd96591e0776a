"""The coordinator's weights long poll, driven directly on an event loop (no Ray)."""

import asyncio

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
        assert answers == [[10, ["w10"]]] * 3
        # an actor that already holds version 10 waits for the next one
        waiting = asyncio.create_task(c.latest(10))
        await asyncio.sleep(0.05)
        assert not waiting.done()
        await c.publish(5, ["stale"])  # an older version is ignored and wakes nobody for good
        await asyncio.sleep(0.05)
        assert not waiting.done()
        await c.publish(20, ["w20"])
        assert await asyncio.wait_for(waiting, timeout=5) == [20, ["w20"]]
        assert await c.latest(0, timeout=0) == [20, ["w20"]]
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
        await c.publish(60, ["from the killed learner"])
        await c.restore(40)  # the restart resumes from an older checkpoint
        assert await c.latest(0, timeout=0) is None  # the dead learner's weights are gone
        waiting = asyncio.create_task(c.latest(0))
        await c.publish(40, ["restored"])  # accepted although below the last version, 60
        assert await asyncio.wait_for(waiting, timeout=5) == [40, ["restored"]]
        assert c.status()["updates"] == 40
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
