"""The coordinator actor: the rate limiter, the newest weights, episode stats and the stop flag.

One small async actor that every other actor talks to:

* env actors ``await acquire_steps(n)`` before stepping (it returns the steps granted, 0 when
  the run is over) and ``report_episodes(lines)`` after finishing episodes; one that starts
  while ``expects_weights()`` waits for the learned weights before its first step;
* the learner ``await acquire_updates(n)`` before each update, ``set_ready()`` once replay can
  be sampled, ``publish(version, [weights_ref])`` after ``ray.put`` of new weights, and
  ``restore(updates)`` after a restart from a checkpoint;
* env actors keep one ``latest(version, have_epoch=epoch)`` call in flight, a long poll: it
  answers when weights newer than the ones they hold are published (or the run stops): a
  higher version, or any version of a later learner epoch (a restored learner's weights
  replace its dead predecessor's, although their versions are lower), so the coordinator sees
  one call per actor per broadcast rather than one per env step, and the actor looks at the
  call with a zero timeout between steps, so picking up weights never stalls stepping;
  ``latest(version, timeout=0)`` answers at once;
* the driver polls ``status()`` and ``drain_episodes()`` and calls ``stop()``.

Waiting is bounded: a blocked call wakes up at least every second to re-check the stop flag.
Memory is bounded: the coordinator keeps one weights reference (older ones are released) and
the episode lines until the driver drains them (the driver drains every poll).
"""

from __future__ import annotations

import asyncio
import time

from mtd.runtime.limiter import RateLimiter


class Coordinator:
    def __init__(self, train_every: int, prefill: int, budget: int, tolerance: float,
                 inserts: int = 0, updates: int = 0):
        self.limiter = RateLimiter(train_every, prefill, budget, tolerance,
                                   inserts=inserts, updates=updates)
        self._cond = asyncio.Condition()
        self._stopped = False
        self._weights = None  # [ObjectRef] (a list so Ray does not resolve it)
        self._version = 0
        self._weights_epoch = 0  # the learner epoch that published self._weights
        self._episodes: list[dict] = []
        self._episodes_total = 0
        self._learner_wait = 0.0
        self._learner_info: dict = {}
        self._started = time.time()
        self._published = asyncio.Event()  # set and replaced on every publish and on stop
        self._long_polls = 0  # latest() calls without a timeout (the env actors')
        self._epoch = 0  # one more per restore(): the learner incarnation grants belong to

    async def _wait_for(self, predicate) -> None:
        async with self._cond:
            while not predicate() and not self._stopped:
                try:
                    await asyncio.wait_for(self._cond.wait(), timeout=1.0)
                except asyncio.TimeoutError:
                    pass

    async def _notify(self) -> None:
        async with self._cond:
            self._cond.notify_all()

    async def acquire_steps(self, n: int, unit: int = 1) -> int:
        """Grants up to ``n`` env steps in multiples of ``unit`` (an actor's env count), waiting
        while the learner is behind; 0: stop. A grant may pass the allowance, and the budget,
        by less than ``unit`` steps."""
        lim = self.limiter
        await self._wait_for(lambda: lim.insert_allowance() > 0 or lim.inserts >= lim.budget)
        if self._stopped or lim.inserts >= lim.budget:
            return 0
        allowed = min(n, lim.insert_allowance())
        granted = -(-allowed // unit) * unit
        lim.inserts += granted
        await self._notify()
        return granted

    async def acquire_updates(self, n: int = 1, epoch: int | None = None) -> int:
        """Grants up to ``n`` updates, waiting for env steps; 0: the run is over or stopped.
        ``epoch`` is what the caller's :meth:`restore` returned: a call still waiting from a
        learner that died and was restored since gets 0 (it would count an update that no
        learner takes)."""
        lim = self.limiter
        t0 = time.perf_counter()
        await self._wait_for(lambda: lim.sample_allowance() > 0 or lim.done)
        self._learner_wait += time.perf_counter() - t0
        if self._stopped or (epoch is not None and epoch != self._epoch):
            return 0
        granted = lim.grant_updates(n)
        await self._notify()
        return granted

    async def return_updates(self, n: int, epoch: int | None = None) -> None:
        """Takes back ``n`` granted updates that the learner did not train (a stop reached it
        while it waited for the batch), so that the run's update count stays its checkpoint's;
        a dead learner's epoch returns nothing (its restore has set the count)."""
        if epoch is not None and epoch != self._epoch:
            return
        self.limiter.updates -= max(0, min(int(n), self.limiter.updates))
        await self._notify()

    async def set_ready(self) -> None:
        self.limiter.ready = True
        await self._notify()

    async def restore(self, updates: int) -> int:
        """A (re)started learner resumes from its checkpoint's update count; returns its epoch
        for :meth:`acquire_updates`. The weights its predecessor published died with it (their
        owner), so they are dropped, and the new learner's first publish is accepted even
        below the last published version, and env actors polling with an older ``have_epoch``
        take it at once."""
        self._epoch += 1
        self.limiter.updates = int(updates)
        self._weights = None
        self._version = min(self._version, int(updates))
        await self._notify()
        return self._epoch

    def expects_weights(self) -> bool:
        """Whether learned weights exist or are on their way (updates were taken, by this run or
        by the checkpoint a learner restores), so an env actor without them should wait."""
        return self.limiter.updates > 0 and not self._stopped

    def _wake_pollers(self) -> None:
        self._published.set()
        self._published = asyncio.Event()

    async def publish(self, version: int, weights: list, epoch: int | None = None) -> None:
        """New weights at ``version`` from the learner of ``epoch`` (what :meth:`restore`
        returned it; None: the current one). A dead learner's publish that arrives after its
        successor's restore is dropped: stamped with the new epoch it would shadow the
        restored learner's weights until their versions passed it."""
        if epoch is not None and epoch != self._epoch:
            return
        if version >= self._version:
            self._version, self._weights = int(version), weights
            self._weights_epoch = self._epoch
            self._wake_pollers()

    def _newer(self, have_version: int, have_epoch: int | None) -> bool:
        if self._weights is None:
            return False
        return self._version > have_version or (
            have_epoch is not None and self._weights_epoch != have_epoch)

    async def latest(self, have_version: int, timeout: float | None = None,
                     have_epoch: int | None = None):
        """``[version, [ref], epoch]`` once weights newer than the caller's exist: a version
        above ``have_version``, or, when ``have_epoch`` (the epoch of the caller's weights) is
        given, weights of another learner epoch. A learner restored from its checkpoint
        publishes versions below its dead predecessor's last ones, and an actor holding those
        (a branch of training the restart threw away) must switch at once, not when the new
        learner's versions pass them (before the fifteenth session it waited up to
        ``checkpoint_every`` updates). None when the run stops first or ``timeout`` seconds
        (None: no limit) pass without them. (A list: Ray's msgpack serializer hands tuples to
        pickle.)"""
        self._long_polls += timeout is None
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._newer(have_version, have_epoch):
            left = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
            if self._stopped or left <= 0:
                return None
            try:  # wakes on publish or stop, and every second to re-check
                await asyncio.wait_for(self._published.wait(), timeout=left)
            except asyncio.TimeoutError:
                pass
        return [self._version, self._weights, self._weights_epoch]

    async def report_episodes(self, lines: list[dict]) -> None:
        """Stats lines of finished episodes: an env actor's (each sent to a shard just
        before) or the evaluation actor's (``mode: "eval"``, never in replay). The first env
        actor's line makes the limiter *ready* (replay has data to sample), whether or not the
        learner is up: until then env steps are not limited, and a learner slow to start (a
        GPU to wait for, a big model to build) let the env actors spend the budget at random.
        An eval line does not: on a resume with an empty replay and env steps ahead of the
        checkpoint, it would have held the env actors while the learner waited for data."""
        # the steps granted so far, at most the budget: the final grant, rounded up to an
        # actor's env count, passes a budget that is not a multiple of it by fewer steps than
        # that, and every line stamped after it (episodes of all the actors' last chunks,
        # ended within the budget) was cut from the scores as ending past it
        for line in lines:
            line["env_step"] = min(self.limiter.inserts, self.limiter.budget)
        self._episodes.extend(lines)
        self._episodes_total += len(lines)
        if not self.limiter.ready and any(line.get("mode") != "eval" for line in lines):
            await self.set_ready()

    def report_learner(self, info: dict) -> None:
        self._learner_info = dict(info)

    def drain_episodes(self) -> list[dict]:
        out, self._episodes = self._episodes, []
        return out

    async def stop(self) -> None:
        self._stopped = True
        self._wake_pollers()
        await self._notify()

    def status(self) -> dict:
        lim = self.limiter
        return {
            "env_steps": lim.inserts, "updates": lim.updates, "budget": lim.budget,
            "final_updates": lim.final_updates, "ready": lim.ready, "done": lim.done,
            "ratio": lim.achieved_ratio(), "target_ratio": 1.0 / lim.train_every,
            "version": self._version, "episodes": self._episodes_total,
            "stopped": self._stopped, "learner_wait_s": self._learner_wait,
            "learner": self._learner_info, "uptime_s": time.time() - self._started,
            "weights_long_polls": self._long_polls,
        }
