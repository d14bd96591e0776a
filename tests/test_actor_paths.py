"""Paths of the env actor and the learner that a Ray test cannot reach on purpose (a dead
learner's weights, a shard emptied between a size poll and its sample, every shard empty
at a stop), run in-process on the real classes with ``mtd.runtime.actors.ray`` replaced by
a fake whose ``.remote()`` calls run at once. Counts and states only, no timings."""

import types

import numpy as np
import pytest

import mtd.runtime.actors as actors
from mtd.config import config_to_dict, load_config
from mtd.records import encode


class Ref:
    def __init__(self, thunk=None, exc=None):
        self.thunk, self.exc = thunk, exc


class LostError(Exception):
    pass


def _get(x, timeout=None):
    if isinstance(x, list):
        return [_get(v) for v in x]
    if x.exc is not None:
        raise x.exc
    return x.thunk()


class Remote:
    """``handle.method.remote(*a)`` -> a Ref of ``obj.method(*a)``."""

    def __init__(self, obj):
        self._obj = obj

    def __getattr__(self, name):
        fn = getattr(self._obj, name)
        return types.SimpleNamespace(remote=lambda *a, **k: Ref(lambda: fn(*a, **k)))


@pytest.fixture
def fake_ray(monkeypatch):
    """The fake Ray, and a clock that only ``time.sleep`` moves (returned: the sleeps)."""
    fake = types.SimpleNamespace(
        get=_get, wait=lambda refs, num_returns=1, timeout=None: (refs, []),
        put=lambda v: Ref(lambda: v), exceptions=types.SimpleNamespace(ObjectLostError=LostError),
        is_initialized=lambda: False,
        get_runtime_context=lambda: types.SimpleNamespace(get_node_id=lambda: "node"))
    monkeypatch.setattr(actors, "ray", fake)
    clock, sleeps = [0.0], []

    def sleep(s):
        if len(sleeps) > 1000:  # a loop that retries for ever fails here instead of hanging
            raise AssertionError("slept 1000 times: a retry loop without an end")
        sleeps.append(s)
        clock[0] += s

    monkeypatch.setattr(actors.time, "sleep", sleep)
    monkeypatch.setattr(actors.time, "monotonic", lambda: clock[0])
    return sleeps


def test_a_restarting_env_actor_waits_between_asks_for_a_dead_learners_weights(fake_ray):
    """While the coordinator still held a dead learner's weights, latest() answered them at
    once and the actor asked again at once: 20,000 asks a second until the learner's
    restart. Now it waits its one-second back-off between them."""
    from mtd.loop import env_spec

    class Coordinator:
        asks = 0

        def expects_weights(self):
            return self.asks < 4  # then the run's learner "restored from no checkpoint"

        def latest(self, version, timeout=None, have_epoch=None):
            self.asks += 1
            return [7, [Ref(exc=LostError("owner died"))], 1]

    cfg = load_config("tiny")
    coordinator = Coordinator()
    actor = actors.EnvActor(0, config_to_dict(cfg), env_spec(cfg), Remote(coordinator), [None],
                            seed=0)
    actor._wait_for_learned_weights()
    assert coordinator.asks == 4 and actor.policy is None
    assert fake_ray == [1.0, 1.0, 1.0]  # after each dead answer but the last, one second


class Shard:
    def __init__(self, episodes):
        self.episodes = episodes

    def size(self):
        return {"steps": 10 * self.episodes, "episodes": self.episodes}

    def sample(self, n, length):
        if not self.episodes:
            return [None, self.size()]
        return [encode({"image": np.zeros((n, length, 2), np.uint8)}), self.size()]


def _learner(shards, coordinator=None):
    """A Learner with its batch-gathering state only (no agent, no Ray)."""
    learner = actors.Learner.__new__(actors.Learner)
    learner.cfg = load_config("test")
    learner.shards = [Remote(s) for s in shards]
    learner.coordinator = Remote(coordinator) if coordinator is not None else None
    learner.rng = np.random.default_rng(0)
    learner._sizes, learner._size_key, learner._requests, learner._barren = None, "steps", 0, {}
    return learner


def test_a_shard_emptied_between_poll_and_sample_gives_no_short_batch(fake_ray):
    """Shard 1's directory is lost and it restarts empty after the size poll: its part came
    back None and the other's rows were trained on as the batch (5 of 8 rows)."""
    shards = [Shard(5), Shard(5)]
    learner = _learner(shards)
    pending = learner._request()
    assert [i for i, _ in pending] == [0, 1]
    shards[1].episodes = 0
    assert learner._gather(pending) is None  # the caller asks again
    batch = learner._gather(learner._request())  # the next request leaves shard 1 out
    assert batch["image"].shape[0] == learner.cfg.replay.batch


def test_a_stop_reaches_a_learner_whose_shards_are_all_empty(fake_ray):
    """Every shard answering empty (their directories lost) kept the learner retrying every
    0.1 s for ever, and a Ctrl-C never reached that loop: the driver waited on it. The update
    granted before the stop is handed back: it was counted as trained."""

    class Coordinator:
        grants = 0

        def status(self):
            return {"stopped": len(fake_ray) >= 3}  # a stop after the third retry

        def acquire_updates(self, n, epoch):
            self.grants += 1
            return 1

        def return_updates(self, n, epoch):
            self.grants -= n

        def set_ready(self):
            pass

    coordinator = Coordinator()
    learner = _learner([Shard(0), Shard(0)], coordinator)
    saved = []
    learner.agent = types.SimpleNamespace(updates=0)
    learner.publish = lambda: saved.append("publish")
    learner.checkpoint = lambda: saved.append("checkpoint")
    learner._wait_for_data = lambda: None
    learner._writer, learner._updates0, learner.epoch = None, 0, 0
    learner.wait_s = learner.train_s = 0.0
    learner.restored = False
    info = learner.run()
    # the one update granted before the stop was handed back (summary.json read 1)
    assert info["updates"] == 0 and coordinator.grants == 0
    assert saved == ["checkpoint", "publish"]  # the final checkpoint, as at any stop
    assert fake_ray == [0.1, 0.1, 0.1]


def test_an_env_actor_takes_new_weights_only_once_they_are_on_its_node(fake_ray, monkeypatch):
    """The design's "picked up without blocking stepping": the long poll was non-blocking,
    but the actor then fetched the announced weights (56 MB at paper size) with a blocking
    ray.get inside its stepping loop. Now it asks Ray to fetch them and steps on until they
    are local."""
    from mtd.loop import env_spec
    from mtd.model import Agent

    cfg = load_config("tiny")
    spec = env_spec(cfg)
    agent = Agent(cfg, spec["num_tasks"], spec["num_actions"], spec["image_shape"])
    agent.updates = 5
    weights = Ref(lambda: encode(agent.get_weights()))
    arrived = []

    class Coordinator:
        def latest(self, version, timeout=None, have_epoch=None):
            return [5, [weights], 1]

    def wait(refs, num_returns=1, timeout=None, fetch_local=True):
        ready = [r for r in refs if r is not weights or arrived]
        return ready, [r for r in refs if r not in ready]

    monkeypatch.setattr(actors.ray, "wait", wait)
    actor = actors.EnvActor(0, config_to_dict(cfg), spec, Remote(Coordinator()), [None], seed=0)
    actor._poll_weights()  # the long poll goes out
    actor._poll_weights()  # answered: the weights are on their way
    actor._poll_weights()
    assert actor.policy is None and actor.version == 0
    arrived.append(1)
    actor._poll_weights()
    assert actor.policy is not None and actor.version == 5 and actor.epoch == 1
    assert actor.policy.version == 5


@pytest.mark.parametrize("first_checkpoint", [4, 0])
def test_a_restarted_learner_purges_what_its_predecessor_logged_after_the_checkpoint(
        tmp_path, first_checkpoint):
    """A learner restarted from its checkpoint at update 4 (or from none, 0) logs 6, 8, ...
    again; the dead one had logged up to 8, and TensorBoard drew both histories over the same
    steps (zig-zag curves). Both of TensorBoard's loaders must show one history: the Python
    one (``--load_fast=false``) ignores a folder's first purge marker, so every writer marks."""
    from tensorboard.backend.event_processing import event_accumulator, plugin_event_accumulator
    from tensorboard.util import tensor_util

    def log(restored, updates0, steps):
        learner = actors.Learner.__new__(actors.Learner)
        learner.run_dir, learner._writer = tmp_path, None
        learner.restored, learner._updates0 = restored, updates0
        for step in steps:
            learner.writer.add_scalar("train/loss", float(10 * restored + step), step)
        learner.writer.close()

    log(False, 0, range(2, 9, 2))  # logged at 2, 4, 6, 8; killed
    log(first_checkpoint > 0, first_checkpoint, range(first_checkpoint + 2, 11, 2))
    kept = [(s, float(s)) for s in range(2, first_checkpoint + 1, 2)]
    want = kept + [(s, 10.0 * (first_checkpoint > 0) + s)
                   for s in range(first_checkpoint + 2, 11, 2)]
    path = str(tmp_path / "tb" / "learner")
    old = event_accumulator.EventAccumulator(path)
    old.Reload()
    assert [(e.step, e.value) for e in old.Scalars("train/loss")] == want
    new = plugin_event_accumulator.EventAccumulator(path)
    new.Reload()
    assert [(t.step, float(tensor_util.make_ndarray(t.tensor_proto)))
            for t in new.Tensors("train/loss")] == want
